"""VLA forward pass: causality, padding, image conditioning, loss, remat/scan equivalence, sizes."""

import io
import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import flax.linen as nn

from ecot_jax.config import ConfigError
from ecot_jax.model import (
    VLA, count_params, init_params, model_flops_per_token, param_breakdown, preset_model_config, token_loss)

VOCAB, IMAGE, B, L = 48, 32, 2, 10


@pytest.fixture(scope="module")
def f32():
    cfg = preset_model_config("tiny", dtype="float32")
    params = init_params(jax.random.PRNGKey(0), cfg, VOCAB, IMAGE)
    model = VLA(cfg, VOCAB, IMAGE)
    fwd = jax.jit(lambda p, im, t, m: model.apply(p, im, t, m))
    images = np.asarray(jax.random.randint(jax.random.PRNGKey(1), (B, IMAGE, IMAGE, 3), 0, 256), np.uint8)
    tokens = np.asarray(jax.random.randint(jax.random.PRNGKey(2), (B, L), 0, VOCAB), np.int32)
    mask = np.ones((B, L), bool)
    return dict(cfg=cfg, params=params, fwd=fwd, images=images, tokens=tokens, mask=mask,
                logits=np.asarray(fwd(params, images, tokens, mask)))


def test_shapes_and_dtype(f32):
    assert f32["logits"].shape == (B, L, VOCAB) and f32["logits"].dtype == np.float32
    assert np.all(np.isfinite(f32["logits"]))


def test_later_tokens_never_change_earlier_logits(f32):
    t = f32["tokens"].copy()
    t[:, 6] = (t[:, 6] + 1) % VOCAB
    out = np.asarray(f32["fwd"](f32["params"], f32["images"], t, f32["mask"]))
    np.testing.assert_allclose(out[:, :6], f32["logits"][:, :6], atol=1e-6)
    assert np.abs(out[:, 6:] - f32["logits"][:, 6:]).max() > 1e-4


def test_padding_does_not_change_results(f32):
    t, m = f32["tokens"].copy(), f32["mask"].copy()
    t[0, 7:] = 0  # row 0 has 7 valid tokens, then padding
    m[0, 7:] = False
    out = np.asarray(f32["fwd"](f32["params"], f32["images"], t, m))
    np.testing.assert_allclose(out[0, :7], f32["logits"][0, :7], atol=1e-5)
    np.testing.assert_allclose(out[1], f32["logits"][1], atol=1e-6)
    t2 = t.copy()
    t2[0, 7:] = 5  # the padding's content is irrelevant too
    out2 = np.asarray(f32["fwd"](f32["params"], f32["images"], t2, m))
    np.testing.assert_allclose(out2[0, :7], out[0, :7], atol=1e-6)


def test_images_condition_the_logits(f32):
    out = np.asarray(f32["fwd"](f32["params"], f32["images"][::-1], f32["tokens"], f32["mask"]))
    assert np.abs(out[0] - f32["logits"][0]).max() > 1e-4


def test_token_loss_matches_numpy(f32):
    logits = f32["logits"]
    loss_mask = np.zeros((B, L), bool)
    loss_mask[:, 4:] = True
    loss_mask[1, 8:] = False
    loss, metrics = token_loss(jnp.asarray(logits), jnp.asarray(f32["tokens"]), jnp.asarray(loss_mask))
    lg = logits.astype(np.float64)
    nll, hits = [], []
    for b in range(B):
        for t in range(1, L):
            if loss_mask[b, t]:
                row = lg[b, t - 1]
                lse = np.log(np.sum(np.exp(row - row.max()))) + row.max()
                nll.append(lse - row[f32["tokens"][b, t]])
                hits.append(np.argmax(row) == f32["tokens"][b, t])
    np.testing.assert_allclose(float(loss), np.mean(nll), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["accuracy"]), np.mean(hits), rtol=1e-6)
    assert int(metrics["tokens"]) == len(nll)


def _loss_and_grads(cfg, params, images, tokens):
    model = VLA(cfg, VOCAB, IMAGE)

    def loss_fn(p):
        return token_loss(model.apply(p, images, tokens), tokens, jnp.ones(tokens.shape, bool))[0]

    return jax.jit(jax.value_and_grad(loss_fn))(params)


def test_remat_policies_give_identical_gradients(f32):
    args = (nn.meta.unbox(f32["params"]), f32["images"], f32["tokens"])
    base_loss, base_g = _loss_and_grads(f32["cfg"], *args)
    for policy in ("save_dots", "save_dots_attn", "save_attn_out"):  # "full" saves nothing (jax's default)
        cfg = preset_model_config("tiny", dtype="float32", remat=policy)
        loss, g = _loss_and_grads(cfg, *args)
        np.testing.assert_allclose(float(loss), float(base_loss), rtol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(base_g)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_save_dots_attn_keeps_cudnn_attention_outputs():
    from ecot_jax.model.layers import save_dots_and_attention

    class Prim:  # what jax.checkpoint hands a policy: the primitive (by name here) and its operands
        def __init__(self, name):
            self.name = name

    assert save_dots_and_attention(Prim("dot_product_attention_fwd_wrapper"))
    assert not save_dots_and_attention(Prim("exp"))
    x = jnp.ones((2, 3))
    dn_plain, dn_batched = (((1,), (0,)), ((), ())), (((1,), (1,)), ((0,), (0,)))
    assert save_dots_and_attention(jax.lax.dot_general_p, x, x.T, dimension_numbers=dn_plain)
    assert not save_dots_and_attention(jax.lax.dot_general_p, x, x, dimension_numbers=dn_batched)


def test_unscanned_layers_equal_scanned(f32):
    cfg = preset_model_config("tiny", dtype="float32", scan_layers=False)
    p = nn.meta.unbox(f32["params"])["params"]
    unstack = lambda tree, n, prefix: {f"{prefix}_{i}": jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa
                                       for i in range(n)}
    lm = {k: v for k, v in p["lm"].items() if k != "layers"} | unstack(p["lm"]["layers"], cfg.depth, "layers")
    vis = {k: v for k, v in p["vision"].items() if k != "blocks"} | unstack(p["vision"]["blocks"], cfg.vit_depth,
                                                                            "blocks")
    converted = {"params": {"lm": lm, "vision": vis, "projector": p["projector"]}}
    fresh = jax.eval_shape(lambda: nn.meta.unbox(init_params(jax.random.PRNGKey(0), cfg, VOCAB, IMAGE)))
    assert jax.tree_util.tree_structure(fresh) == jax.tree_util.tree_structure(converted)
    out = VLA(cfg, VOCAB, IMAGE).apply(converted, f32["images"], f32["tokens"], f32["mask"])
    np.testing.assert_allclose(np.asarray(out), f32["logits"], atol=1e-5)


def test_bfloat16_compute_is_close_to_float32(f32):
    cfg = preset_model_config("tiny", dtype="bfloat16")  # bf16 compute, float32 params
    out = VLA(cfg, VOCAB, IMAGE).apply(f32["params"], f32["images"], f32["tokens"], f32["mask"])
    assert out.dtype == jnp.float32
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(nn.meta.unbox(f32["params"])))
    np.testing.assert_allclose(np.asarray(out), f32["logits"], atol=0.05)


def test_auto_dtype_is_float32_on_a_cpu_and_bfloat16_elsewhere(monkeypatch):
    """model.dtype=auto (the default): bfloat16 matmuls are emulated on a CPU, slower than float32."""
    from ecot_jax.model.layers import to_dtype

    assert preset_model_config("tiny").dtype == "auto"
    assert to_dtype("auto") == jnp.float32  # the tests run on the CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert to_dtype("auto") == jnp.bfloat16


def test_conv_stem(f32):
    """model.stem=conv: log2(patch) stride-2 convolutions give the same token grid as the patch
    embedding; its parameters carry logical names; a patch that is not a power of 2 is refused."""
    from ecot_jax.config import ConfigError
    from ecot_jax.model.vision import conv_stem_channels

    cfg = preset_model_config("tiny", stem="conv", patch=8)
    assert conv_stem_channels(cfg) == [16, 32, 64]
    params = init_params(jax.random.PRNGKey(0), cfg, VOCAB, 32)
    stem = params["params"]["vision"]["stem"]
    assert set(stem) == {"conv0", "conv1", "conv2", "proj"}
    imgs = jnp.zeros((2, 32, 32, 3), jnp.uint8)
    out = VLA(cfg, VOCAB, 32).apply(params, imgs, jnp.zeros((2, 5), jnp.int32))
    assert out.shape == (2, 5, VOCAB) and bool(jnp.all(jnp.isfinite(out)))
    assert VLA(cfg, VOCAB, 32).bind(params).num_image_tokens == 16
    boxes = jax.tree_util.tree_leaves(params, is_leaf=lambda x: isinstance(x, nn.Partitioned))
    assert all(isinstance(b, nn.Partitioned) for b in boxes)
    with pytest.raises(ConfigError, match="power of 2"):
        init_params(jax.random.PRNGKey(0), preset_model_config("tiny", stem="conv", patch=12), VOCAB, 36)


def test_random_crop_augmentation():
    """model.crop_scale < 1: training sees random crops of that share of the area, resized back;
    without a key (inference, held-out metrics) the centred crop; 1 leaves the image alone."""
    from ecot_jax.model.vision import crop_resize

    rng = np.random.default_rng(0)
    imgs = jnp.asarray(rng.uniform(-1, 1, (4, 16, 16, 3)), jnp.float32)
    np.testing.assert_allclose(np.asarray(crop_resize(imgs, 1.0)), np.asarray(imgs), atol=1e-6)
    a = np.asarray(crop_resize(imgs, 0.5, jax.random.PRNGKey(0)))
    b = np.asarray(crop_resize(imgs, 0.5, jax.random.PRNGKey(1)))
    c = np.asarray(crop_resize(imgs, 0.5))
    assert a.shape == imgs.shape and not np.allclose(a, b)
    np.testing.assert_allclose(c, np.asarray(crop_resize(imgs, 0.5)))  # centred: deterministic
    # the centred crop of a 16 x 16 image at scale 0.5 is its middle 11 x 11
    mid = jax.image.resize(imgs[:, 2:13, 2:13], imgs.shape, "bilinear")
    np.testing.assert_allclose(c, np.asarray(mid), atol=1e-6)
    cfg = preset_model_config("tiny", crop_scale=0.81)
    model = VLA(cfg, VOCAB, IMAGE)
    params = init_params(jax.random.PRNGKey(0), cfg, VOCAB, IMAGE)
    img = jnp.asarray(rng.integers(0, 255, (2, IMAGE, IMAGE, 3)), jnp.uint8)
    tok = jnp.zeros((2, 3), jnp.int32)
    t0, t1 = (model.apply(params, img, tok, crop_rng=jax.random.PRNGKey(k)) for k in (0, 1))
    assert not np.allclose(np.asarray(t0), np.asarray(t1))
    np.testing.assert_allclose(np.asarray(model.apply(params, img, tok)), np.asarray(model.apply(params, img, tok)))


def test_every_parameter_has_logical_names(f32):
    boxes = jax.tree_util.tree_leaves(f32["params"], is_leaf=lambda x: isinstance(x, nn.Partitioned))
    assert boxes and all(isinstance(b, nn.Partitioned) and len(b.names) == b.value.ndim for b in boxes)
    layer_boxes = [b for b in boxes if b.value.ndim >= 2 and b.names[0] == "layers"]
    assert len(layer_boxes) > 10


def test_counts_and_flops(f32):
    small = preset_model_config("small")
    c = param_breakdown(small, 4096, 128)
    total = sum(c.values())
    assert 25e6 < total < 35e6, c
    base = sum(param_breakdown(preset_model_config("base"), 4096, 128).values())
    assert 130e6 < base < 170e6
    mini = preset_model_config("minivla")
    lm = param_breakdown(mini, 151936, 224)["lm"]
    assert abs(lm - 357_898_112) < 1  # Qwen2.5-0.5B: 24 x (q/k/v with biases, o, SwiGLU, 2 norms) + norm
    cfg = preset_model_config("tiny")
    f = model_flops_per_token(cfg, 100)
    hd = cfg.width // cfg.heads
    n = cfg.depth * (2 * cfg.width * cfg.heads * hd + 2 * cfg.width * cfg.kv_heads * hd + 3 * cfg.width * cfg.mlp)
    assert f == 6 * n + 12 * cfg.depth * cfg.width * 100
    assert model_flops_per_token(cfg, 100, VOCAB, IMAGE) > f
    assert count_params(f32["params"]) == sum(param_breakdown(cfg, VOCAB, IMAGE).values())


def test_bad_config_and_inputs_raise_clear_errors(f32):
    with pytest.raises(ConfigError, match="kv_heads"):
        init_params(jax.random.PRNGKey(0), preset_model_config("tiny", kv_heads=3), VOCAB, IMAGE)
    with pytest.raises(ConfigError, match="remat"):
        init_params(jax.random.PRNGKey(0), preset_model_config("tiny", remat="most"), VOCAB, IMAGE)
    with pytest.raises(ConfigError, match="patch"):
        init_params(jax.random.PRNGKey(0), preset_model_config("tiny"), VOCAB, 36)  # patch 8 or 16 does not divide 36
    with pytest.raises(ValueError, match="images"):
        VLA(f32["cfg"], VOCAB, IMAGE).apply(f32["params"], f32["images"][:, :16, :16], f32["tokens"])


def test_presets_cli_prints_counts():
    from ecot_jax.model.__main__ import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["--presets", "--vocab", "4096", "--image-size", "128"]) == 0
    lines = buf.getvalue().strip().splitlines()
    assert [ln.split()[0] for ln in lines[1:]] == ["tiny", "small", "base", "minivla"]
    assert main([]) == 2  # nothing to do -> user error


def test_embedding_gradient_sums_repeated_ids_like_a_gather():
    # embed_lookup's backward pass sums each row's repeated ids before its scatter (padding and
    # thinking tokens repeat one id hundreds of times); it must equal the gather's gradient
    from ecot_jax.model.layers import embed_lookup, summed_scatter
    rng = np.random.RandomState(0)
    vocab, width = 41, 6
    table = jnp.asarray(rng.randn(vocab, width), jnp.float32)
    ids = rng.randint(0, vocab, (5, 64))
    ids[:, 8:50] = 7          # one id repeated in every row
    ids[2] = 40               # a row of a single id, the last row of the table
    ids = jnp.asarray(ids, jnp.int32)
    w = jnp.asarray(rng.randn(5, 64, width), jnp.float32)

    def loss(t, lookup):
        return jnp.sum(jnp.sin(lookup(t, ids)) * w)

    want = jax.grad(loss)(table, lambda t, i: jnp.take(t, i, axis=0))
    got = jax.jit(jax.grad(loss), static_argnums=1)(table, embed_lookup)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(embed_lookup(table, ids)), np.asarray(table[ids]))
    # the accelerators' path (a CPU keeps the plain scatter), called directly
    g = jnp.asarray(rng.randn(5, 64, width), jnp.float32)
    plain = jnp.zeros((vocab, width)).at[ids.reshape(-1)].add(g.reshape(-1, width))
    np.testing.assert_allclose(np.asarray(jax.jit(summed_scatter, static_argnums=2)(ids, g, vocab)),
                               np.asarray(plain), rtol=1e-5, atol=1e-5)
    # bf16 tables get bf16 gradients, summed in float32: 5 * 42 + 64 ones for id 7 and 40
    g16 = jax.grad(lambda t: jnp.sum(embed_lookup(t, ids).astype(jnp.float32)))(table.astype(jnp.bfloat16))
    assert g16.dtype == jnp.bfloat16
    assert float(g16[7, 0]) == float(np.sum(np.asarray(ids) == 7))
    assert float(g16[40, 0]) == float(np.sum(np.asarray(ids) == 40))
