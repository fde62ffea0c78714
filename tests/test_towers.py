"""Pretrained vision towers: our DINOv2 / SigLIP hidden states equal independent numpy forwards
of transformers' models on tiny random checkpoints that the tests write; the OpenVLA / MiniVLA
(Prismatic, timm keys) layout imports into the fused backbone; one train step runs from them."""

import dataclasses
import json
import os

import flax.linen as nn
import jax
import numpy as np
import pytest
from PIL import Image
from safetensors.numpy import save_file
from scipy.special import erf

from ecot_jax.config import ConfigError, Dinov2Config, SiglipConfig, load_config
from ecot_jax.model.towers import PIXEL_MEAN, PIXEL_STD, bicubic_aa_weights, interpolate_pos_embed
from ecot_jax.model.tower_weights import (
    TIMM_TOWERS, load_pretrained, load_tower, prismatic_towers, resolve_pretrained, tower_states)
from ecot_jax.model.vla import VLA, abstract_params, preset_model_config
from ecot_jax.model.weights import merge_params
from test_weights import HF as QWEN, random_state as qwen_state

DINO = dict(model_type="dinov2_with_registers", hidden_size=32, num_hidden_layers=3, num_attention_heads=2,
            mlp_ratio=2, patch_size=14, image_size=42, num_register_tokens=2, layer_norm_eps=1e-6, hidden_act="gelu",
            qkv_bias=True, layerscale_value=1.0, use_swiglu_ffn=False, num_channels=3)
SIGLIP = dict(model_type="siglip_vision_model", hidden_size=24, intermediate_size=40, num_hidden_layers=3,
              num_attention_heads=2, patch_size=14, image_size=28, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
              num_channels=3)


# ------------------------------------------------------------------------------------------
# Tiny transformers checkpoints and their numpy forwards (float64)
# ------------------------------------------------------------------------------------------


def _r(rng, *shape, scale=0.2):
    return (scale * rng.standard_normal(shape)).astype(np.float32)


def _layer_tensors(rng, p, w, m, names):
    """One block's tensors under the checkpoint's names (q, k, v, o, norm1, norm2, fc1, fc2)."""
    q, k, v, o, n1, n2, f1, f2 = names
    sd = {}
    for n in (q, k, v, o):
        sd[p + n + ".weight"], sd[p + n + ".bias"] = _r(rng, w, w), _r(rng, w)
    for n in (n1, n2):
        sd[p + n + ".weight"], sd[p + n + ".bias"] = 1 + _r(rng, w), _r(rng, w)
    sd[p + f1 + ".weight"], sd[p + f1 + ".bias"] = _r(rng, m, w), _r(rng, m)
    sd[p + f2 + ".weight"], sd[p + f2 + ".bias"] = _r(rng, w, m), _r(rng, w)
    return sd


def dinov2_state(hf, seed=0):
    rng = np.random.default_rng(seed)
    w, p = hf["hidden_size"], hf["patch_size"]
    m, g = int(w * hf["mlp_ratio"]), hf["image_size"] // p
    sd = {"embeddings.cls_token": _r(rng, 1, 1, w), "embeddings.mask_token": np.zeros((1, w), np.float32),
          "embeddings.position_embeddings": _r(rng, 1, 1 + g * g, w),
          "embeddings.patch_embeddings.projection.weight": _r(rng, w, 3, p, p, scale=0.05),
          "embeddings.patch_embeddings.projection.bias": _r(rng, w),
          "layernorm.weight": 1 + _r(rng, w), "layernorm.bias": _r(rng, w)}
    for i in range(hf["num_hidden_layers"]):
        pre = f"encoder.layer.{i}."
        sd.update(_layer_tensors(rng, pre, w, m, ("attention.attention.query", "attention.attention.key",
                                                  "attention.attention.value", "attention.output.dense", "norm1",
                                                  "norm2", "mlp.fc1", "mlp.fc2")))
        sd[pre + "layer_scale1.lambda1"], sd[pre + "layer_scale2.lambda1"] = 1 + _r(rng, w), 1 + _r(rng, w)
    if hf["model_type"] == "dinov2_with_registers":
        sd["embeddings.register_tokens"] = _r(rng, 1, hf["num_register_tokens"], w)
    return sd


def siglip_state(hf, seed=0):
    rng = np.random.default_rng(seed)
    w, p, m, g = hf["hidden_size"], hf["patch_size"], hf["intermediate_size"], hf["image_size"] // hf["patch_size"]
    v = "vision_model."
    sd = {v + "embeddings.patch_embedding.weight": _r(rng, w, 3, p, p, scale=0.05),
          v + "embeddings.patch_embedding.bias": _r(rng, w), v + "embeddings.position_embedding.weight": _r(rng, g * g, w),
          v + "post_layernorm.weight": 1 + _r(rng, w), v + "post_layernorm.bias": _r(rng, w),
          v + "head.probe": _r(rng, 1, 1, w)}  # the pooling head: never read
    for i in range(hf["num_hidden_layers"]):
        sd.update(_layer_tensors(rng, v + f"encoder.layers.{i}.", w, m, (
            "self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.out_proj", "layer_norm1",
            "layer_norm2", "mlp.fc1", "mlp.fc2")))
    return sd


def _ln(x, g, name, eps):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * g[name + ".weight"] + g[name + ".bias"]


def _lin(x, g, name):
    return x @ g[name + ".weight"].T + g[name + ".bias"]


def _attn(x, g, names, heads):
    b, t, w = x.shape
    q, k, v = (_lin(x, g, n).reshape(b, t, heads, w // heads) for n in names)
    s = np.einsum("bthd,bshd->bhts", q, k) / np.sqrt(w // heads)
    pr = np.exp(s - s.max(-1, keepdims=True))
    pr /= pr.sum(-1, keepdims=True)
    return np.einsum("bhts,bshd->bthd", pr, v).reshape(b, t, w)


def _patches(pixels, weight, bias):
    """Conv2d(kernel = stride = p) on NCHW pixels -> [B, N, D] (row-major patches)."""
    b, c, hgt, _ = pixels.shape
    d, _, p, _ = weight.shape
    g = hgt // p
    x = pixels.reshape(b, c, g, p, g, p)
    return (np.einsum("bchpwq,dcpq->bhwd", x, weight) + bias).reshape(b, g * g, d)


def pil_resize_grid(pos, out):
    """[g*g, D] position embeddings resampled with PIL's antialiased bicubic (the reference torch's
    antialias=True path reproduces), one channel at a time."""
    g = int(round(np.sqrt(pos.shape[0])))
    grid = pos.reshape(g, g, -1).astype(np.float32)
    chans = [np.asarray(Image.fromarray(grid[..., d], mode="F").resize((out, out), Image.BICUBIC))
             for d in range(grid.shape[-1])]
    return np.stack(chans, -1).reshape(out * out, -1).astype(np.float64)


def torch_bicubic_grid(pos, out):
    """[g*g, D] resampled as torch's plain bicubic `interpolate(size, align_corners=False)` does it,
    output pixel by output pixel: source coordinate scale * (o + 0.5) - 0.5, the 4 x 4 neighbours
    (clamped to the border) weighted by Keys' kernel at a = -0.75."""
    g = int(round(np.sqrt(pos.shape[0])))
    grid, a, scale = pos.reshape(g, g, -1).astype(np.float64), -0.75, g / out

    def coeffs(t):
        near = lambda x: ((a + 2) * x - (a + 3)) * x * x + 1  # noqa: E731
        far = lambda x: ((a * x - 5 * a) * x + 8 * a) * x - 4 * a  # noqa: E731
        return [far(t + 1), near(t), near(1 - t), far(2 - t)]

    res = np.zeros((out, out, grid.shape[-1]))
    for oy in range(out):
        ry = scale * (oy + 0.5) - 0.5
        iy = int(np.floor(ry))
        for ox in range(out):
            rx = scale * (ox + 0.5) - 0.5
            ix = int(np.floor(rx))
            for i, cy in enumerate(coeffs(ry - iy)):
                for j, cx in enumerate(coeffs(rx - ix)):
                    res[oy, ox] += cy * cx * grid[min(max(iy - 1 + i, 0), g - 1), min(max(ix - 1 + j, 0), g - 1)]
    return res.reshape(out * out, -1)


def numpy_dinov2(sd, hf, pixels):
    """transformers Dinov2WithRegistersModel (or Dinov2Model) hidden_states (embeddings + each
    layer's output); positions resampled antialiased (with registers) or plainly (without)."""
    g = {k: v.astype(np.float64) for k, v in sd.items()}
    eps, heads = hf["layer_norm_eps"], hf["num_attention_heads"]
    x = _patches(pixels.astype(np.float64), g["embeddings.patch_embeddings.projection.weight"],
                 g["embeddings.patch_embeddings.projection.bias"])
    b, n, w = x.shape
    pos = g["embeddings.position_embeddings"][0]
    resample = pil_resize_grid if hf["model_type"] == "dinov2_with_registers" else torch_bicubic_grid
    patch_pos = pos[1:] if n == pos.shape[0] - 1 else resample(pos[1:], int(round(np.sqrt(n))))
    cls = np.broadcast_to(g["embeddings.cls_token"][0] + pos[0], (b, 1, w))
    prefix = [cls]
    if "embeddings.register_tokens" in g:
        prefix.append(np.broadcast_to(g["embeddings.register_tokens"], (b,) + g["embeddings.register_tokens"].shape[1:]))
    x = np.concatenate(prefix + [x + patch_pos], axis=1)
    states = [x]
    for i in range(hf["num_hidden_layers"]):
        p = f"encoder.layer.{i}."
        a = _attn(_ln(x, g, p + "norm1", eps), g, [p + f"attention.attention.{n}" for n in ("query", "key", "value")],
                  heads)
        x = x + _lin(a, g, p + "attention.output.dense") * g[p + "layer_scale1.lambda1"]
        h = _lin(_ln(x, g, p + "norm2", eps), g, p + "mlp.fc1")
        h = 0.5 * h * (1 + erf(h / np.sqrt(2)))
        x = x + _lin(h, g, p + "mlp.fc2") * g[p + "layer_scale2.lambda1"]
        states.append(x)
    return np.stack(states)


def numpy_siglip(sd, hf, pixels):
    """transformers SiglipVisionModel hidden_states (the last one before post_layernorm)."""
    g = {k[len("vision_model."):]: v.astype(np.float64) for k, v in sd.items()}
    eps, heads = hf["layer_norm_eps"], hf["num_attention_heads"]
    x = _patches(pixels.astype(np.float64), g["embeddings.patch_embedding.weight"], g["embeddings.patch_embedding.bias"])
    x = x + g["embeddings.position_embedding.weight"]
    states = [x]
    for i in range(hf["num_hidden_layers"]):
        p = f"encoder.layers.{i}."
        a = _attn(_ln(x, g, p + "layer_norm1", eps), g, [p + f"self_attn.{n}_proj" for n in "qkv"], heads)
        x = x + _lin(a, g, p + "self_attn.out_proj")
        h = _lin(_ln(x, g, p + "layer_norm2", eps), g, p + "mlp.fc1")
        h = 0.5 * h * (1 + np.tanh(np.sqrt(2 / np.pi) * (h + 0.044715 * h ** 3)))
        x = x + _lin(h, g, p + "mlp.fc2")
        states.append(x)
    return np.stack(states)


def write_checkpoint(d, config, sd):
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(config, f)
    save_file(sd, os.path.join(d, "model.safetensors"))
    return str(d)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("towers")
    dino, sig = dinov2_state(DINO, seed=1), siglip_state(SIGLIP, seed=2)
    return dict(dino_sd=dino, siglip_sd=sig, dino=write_checkpoint(root / "dinov2", DINO, dino),
                siglip=write_checkpoint(root / "siglip", SIGLIP, sig), root=root)


# ------------------------------------------------------------------------------------------
# Hidden states
# ------------------------------------------------------------------------------------------


def test_bicubic_resampling_matches_pil_and_torchs_plain_kernel():
    rng = np.random.default_rng(0)
    for a, b in ((37, 16), (3, 2), (2, 5), (4, 7)):
        pos = rng.standard_normal((a * a, 3))
        np.testing.assert_allclose(interpolate_pos_embed(pos, b), pil_resize_grid(pos, b), atol=1e-6)
        np.testing.assert_allclose(interpolate_pos_embed(pos, b, antialias=False), torch_bicubic_grid(pos, b),
                                   atol=1e-6)
    assert np.allclose(bicubic_aa_weights(37, 16).sum(1), 1.0)
    same = rng.standard_normal((9, 2)).astype(np.float32)
    assert interpolate_pos_embed(same, 3) is same


# the checkpoint's 3 x 3 positions, and resampled to 2 x 2 (Dinov2Model: plain bicubic, no registers)
@pytest.mark.parametrize("model_type,size", [("dinov2_with_registers", 42), ("dinov2_with_registers", 28),
                                             ("dinov2", 28)])
def test_dinov2_states_match_numpy_through_the_cli(ckpts, tmp_path, model_type, size):
    from ecot_jax.model.__main__ import main

    hf, sd, d = DINO, ckpts["dino_sd"], ckpts["dino"]
    if model_type == "dinov2":
        hf = {k: v for k, v in DINO.items() if k != "num_register_tokens"} | {"model_type": "dinov2"}
        sd = dinov2_state(hf, seed=4)
        d = write_checkpoint(tmp_path / "plain", hf, sd)
    pixels = np.random.default_rng(size).standard_normal((2, 3, size, size)).astype(np.float32)
    np.save(tmp_path / "p.npy", pixels)
    assert main(["--tower-states", d, "--pixels", str(tmp_path / "p.npy"), "--out", str(tmp_path / "s.npy")]) == 0
    got = np.load(tmp_path / "s.npy")
    ref = numpy_dinov2(sd, hf, pixels)
    n, prefix = (size // 14) ** 2, 1 + hf.get("num_register_tokens", 0)
    assert got.shape == ref.shape == (4, 2, prefix + n, 32)
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)


def test_siglip_states_match_numpy(ckpts):
    pixels = np.random.default_rng(5).standard_normal((2, 3, 28, 28)).astype(np.float32)
    got = tower_states(ckpts["siglip"], pixels)
    ref = numpy_siglip(ckpts["siglip_sd"], SIGLIP, pixels)
    assert got.shape == ref.shape == (4, 2, 4, 24)
    np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-4)
    with pytest.raises(ConfigError, match="takes 28 x 28 pixels, got 42 x 42"):
        tower_states(ckpts["siglip"], np.zeros((1, 3, 42, 42), np.float32))
    with pytest.raises(ConfigError, match="NCHW"):
        tower_states(ckpts["siglip"], np.zeros((1, 28, 28, 3), np.float32))


# ------------------------------------------------------------------------------------------
# The OpenVLA / MiniVLA layout
# ------------------------------------------------------------------------------------------


def to_timm(sd, hf, kind):
    """A transformers tower's tensors under timm's names (fused qkv; DINOv2's CLS position folded
    into its token, no_embed_class): how a Prismatic checkpoint stores them."""
    out = {}
    if kind == "dinov2":
        e = "embeddings."
        pos = sd[e + "position_embeddings"]
        out.update({"cls_token": sd[e + "cls_token"] + pos[:, :1], "reg_token": sd[e + "register_tokens"],
                    "pos_embed": pos[:, 1:], "patch_embed.proj.weight": sd[e + "patch_embeddings.projection.weight"],
                    "patch_embed.proj.bias": sd[e + "patch_embeddings.projection.bias"],
                    "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"]})
        names = dict(q="attention.attention.query", k="attention.attention.key", v="attention.attention.value",
                     o="attention.output.dense", n1="norm1", n2="norm2", layer="encoder.layer.{}.")
    else:
        sd = {k[len("vision_model."):]: v for k, v in sd.items()}
        out.update({"pos_embed": sd["embeddings.position_embedding.weight"][None],
                    "patch_embed.proj.weight": sd["embeddings.patch_embedding.weight"],
                    "patch_embed.proj.bias": sd["embeddings.patch_embedding.bias"],
                    "norm.weight": sd["post_layernorm.weight"], "norm.bias": sd["post_layernorm.bias"],
                    "attn_pool.latent": np.zeros((1, 1, hf["hidden_size"]), np.float32)})
        names = dict(q="self_attn.q_proj", k="self_attn.k_proj", v="self_attn.v_proj", o="self_attn.out_proj",
                     n1="layer_norm1", n2="layer_norm2", layer="encoder.layers.{}.")
    for i in range(hf["num_hidden_layers"]):
        p, b = names["layer"].format(i), f"blocks.{i}."
        for part in ("weight", "bias"):
            out[b + f"attn.qkv.{part}"] = np.concatenate([sd[p + names[n] + f".{part}"] for n in "qkv"])
            out[b + f"attn.proj.{part}"] = sd[p + names["o"] + f".{part}"]
            for ours, theirs in (("norm1", names["n1"]), ("norm2", names["n2"]), ("mlp.fc1", "mlp.fc1"),
                                 ("mlp.fc2", "mlp.fc2")):
                out[b + f"{ours}.{part}"] = sd[p + theirs + f".{part}"]
        if kind == "dinov2":
            out[b + "ls1.gamma"], out[b + "ls2.gamma"] = sd[p + "layer_scale1.lambda1"], sd[p + "layer_scale2.lambda1"]
    return out


def prismatic_checkpoint(d, dino_hf, dino_sd, sig_hf, sig_sd, seed=0):
    rng = np.random.default_rng(seed)
    dv, w = dino_hf["hidden_size"] + sig_hf["hidden_size"], QWEN["hidden_size"]
    sd = {f"vision_backbone.featurizer.{k}": v for k, v in to_timm(dino_sd, dino_hf, "dinov2").items()}
    sd.update({f"vision_backbone.fused_featurizer.{k}": v for k, v in to_timm(sig_sd, sig_hf, "siglip").items()})
    for name, (o, i) in (("fc1", (4 * dv, dv)), ("fc2", (w, 4 * dv)), ("fc3", (w, w))):
        sd[f"projector.{name}.weight"], sd[f"projector.{name}.bias"] = _r(rng, o, i), _r(rng, o)
    sd.update({f"language_model.{k}": v for k, v in qwen_state(QWEN, seed=seed).items()})
    sizes = [dict(width=dino_hf["hidden_size"], depth=dino_hf["num_hidden_layers"], heads=2,
                  mlp=int(dino_hf["hidden_size"] * dino_hf["mlp_ratio"]), patch=14,
                  registers=dino_hf["num_register_tokens"]),
             dict(width=sig_hf["hidden_size"], depth=sig_hf["num_hidden_layers"], heads=2,
                  mlp=sig_hf["intermediate_size"], patch=14)]
    config = {"model_type": "openvla", "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m",
                                                          "vit_so400m_patch14_siglip_224"],
              "tower_sizes": sizes, "image_sizes": [28, 28], "use_fused_vision_backbone": True,
              "timm_override_act_layers": [None, None], "llm_backbone_id": "qwen25-0_5b-extra",
              "text_config": {k: v for k, v in QWEN.items() if k != "model_type"}}
    return write_checkpoint(d, config, sd), sd


def test_prismatic_layout_imports_the_fused_backbone(ckpts):
    dino_hf = dict(DINO, image_size=28)
    dino_sd = dinov2_state(dino_hf, seed=3)
    d, sd = prismatic_checkpoint(ckpts["root"] / "minivla", dino_hf, dino_sd, SIGLIP, ckpts["siglip_sd"])
    base = preset_model_config("tiny", dtype="float32", init_from=d)
    cfg = resolve_pretrained(base)
    assert cfg.vision == "dinosiglip" and cfg.width == QWEN["hidden_size"] and cfg.depth == QWEN["num_hidden_layers"]
    assert cfg.dinov2 == Dinov2Config(width=32, depth=3, heads=2, mlp=64, patch=14, image_size=28, registers=2)
    assert cfg.siglip == SiglipConfig(width=24, depth=3, heads=2, mlp=40, patch=14, image_size=28)
    vocab = 64
    parts = load_pretrained(cfg, vocab)
    assert set(parts) == {("lm",), ("vision", "dinov2"), ("vision", "siglip"), ("projector",)}
    params = abstract_params(cfg, vocab, 28)  # every part comes from the checkpoint: no initialisation
    for path, tree in parts.items():
        params = merge_params(params, path, tree, "/".join(path))
    params = nn.meta.unbox(params)
    np.testing.assert_array_equal(params["params"]["lm"]["embed_tokens"][:50],
                                  sd["language_model.model.embed_tokens.weight"])

    images = np.random.default_rng(7).integers(0, 256, (2, 28, 28, 3), dtype=np.uint8)
    got = np.asarray(jax.jit(lambda p, im: VLA(cfg, vocab, 28).apply(p, im, method=VLA.encode_images))(params, images))

    def normalised(kind):
        x = (images / 255.0 - np.asarray(PIXEL_MEAN[kind])) / np.asarray(PIXEL_STD[kind])
        return x.transpose(0, 3, 1, 2)

    feats = np.concatenate([numpy_dinov2(dino_sd, dino_hf, normalised("dinov2"))[-2][:, 3:],  # 2nd-to-last block
                            numpy_siglip(ckpts["siglip_sd"], SIGLIP, normalised("siglip"))[-2]], axis=-1)
    g = {k: v.astype(np.float64) for k, v in sd.items()}
    gelu = lambda x: 0.5 * x * (1 + erf(x / np.sqrt(2)))  # noqa: E731
    ref = _lin(gelu(_lin(gelu(_lin(feats, g, "projector.fc1")), g, "projector.fc2")), g, "projector.fc3")
    assert got.shape == ref.shape == (2, 4, QWEN["hidden_size"])
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=1e-4)

    # unrolled layers take the same tensors, block by block
    flat = dataclasses.replace(cfg, scan_layers=False)
    abstract = abstract_params(flat, vocab, 28)
    tree = load_pretrained(flat, vocab)[("vision", "dinov2")]
    assert sorted(k for k in tree if k.startswith("blocks")) == ["blocks_0", "blocks_1"]  # depth - 1
    merge_params(abstract, ("vision", "dinov2"), tree, "vision/dinov2")


def test_real_timm_ids_give_minivla_sizes_and_unknown_ids_are_refused(tmp_path):
    hf = {"model_type": "openvla", "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m",
                                                      "vit_so400m_patch14_siglip_224"], "image_sizes": [224, 224]}
    (dk, _, d), (sk, _, s) = prismatic_towers(hf)
    assert (dk, sk) == ("dinov2", "siglip")
    mini = preset_model_config("minivla")
    assert mini.vision == "dinosiglip"
    assert dataclasses.replace(mini.dinov2, **d) == mini.dinov2 and dataclasses.replace(mini.siglip, **s) == mini.siglip
    assert TIMM_TOWERS["vit_so400m_patch14_siglip_224"][1]["mlp"] == 4304
    # a nested text_config is saved without transformers' defaults (Qwen2Config's here)
    from ecot_jax.model.weights import lm_config_from_hf

    text = dict(hidden_size=896, intermediate_size=4864, num_hidden_layers=24, num_attention_heads=14,
                num_key_value_heads=2, rope_theta=1e6, tie_word_embeddings=True)
    lm = lm_config_from_hf(dict(hf, llm_backbone_id="qwen25-0_5b-extra", text_config=text))
    assert all(getattr(mini, k) == v for k, v in lm.items()), lm
    with pytest.raises(ConfigError, match="timm tower 'vit_huge_patch14_clip_224' is not known; known: vit_large"):
        prismatic_towers(dict(hf, timm_model_ids=["vit_large_patch14_reg4_dinov2.lvd142m", "vit_huge_patch14_clip_224"]))
    with pytest.raises(ConfigError, match="2-layer projector"):
        prismatic_towers(dict(hf, timm_model_ids=["vit_so400m_patch14_siglip_224"]))


def test_every_tower_parameter_has_logical_names():
    """The towers' and the fused projector's parameters carry logical axes that parallel.py maps."""
    from ecot_jax.parallel import LOGICAL_RULES

    cfg = preset_model_config("tiny", vision="dinosiglip", dinov2=Dinov2Config(width=32, depth=3, heads=2, mlp=64,
                                                                               image_size=28, registers=2),
                              siglip=SiglipConfig(width=24, depth=3, heads=2, mlp=40, image_size=28))
    tree = abstract_params(cfg, 64, 32)["params"]
    known = {name for name, _ in LOGICAL_RULES}
    for part in (tree["vision"], tree["projector"]):
        boxes = jax.tree_util.tree_leaves(part, is_leaf=lambda x: isinstance(x, nn.Partitioned))
        assert boxes and all(isinstance(b, nn.Partitioned) and len(b.names) == len(b.value.shape) for b in boxes)
        assert {n for b in boxes for n in b.names if n is not None} <= known
    assert tree["vision"]["dinov2"]["blocks"]["fc1"]["kernel"].names == ("layers", "embed", "mlp")
    assert tree["projector"]["fc1"]["kernel"].value.shape == (56, 4 * 56)


# ------------------------------------------------------------------------------------------
# Config checks and errors
# ------------------------------------------------------------------------------------------


def test_config_checks_before_any_work(ckpts):
    for overrides, msg in ((["model.vision=dinosiglip", "model.dinov2.image_size=28"], "grids must match"),
                           (["model.vision=dinov2", "model.dinov2.image_size=30"], "not a multiple of model.dinov2.patch"),
                           ([f"model.init_dinov2={ckpts['dino']}"], "model.vision=vit has no dinov2 tower"),
                           (["model.vision=siglip", "model.siglip.heads=5"], "model.siglip.width=1152 is not divisible"),
                           (["model.vision=clip"], "model.vision='clip' is not valid; valid: vit, siglip")):
        with pytest.raises(ConfigError, match=msg):
            load_config(overrides=overrides)
    cfg = load_config(overrides=["model.vision=dinosiglip", "model.dinov2.image_size=28", "model.siglip.image_size=28",
                                 f"model.init_dinov2={ckpts['dino']}", f"model.init_siglip={ckpts['siglip']}"]).model
    got = resolve_pretrained(cfg)
    assert (got.dinov2.width, got.dinov2.registers, got.siglip.width, got.siglip.depth) == (32, 2, 24, 3)
    assert got.dinov2.image_size == 28  # ours: the checkpoint's 42 x 42 positions are resampled at import
    with pytest.raises(ConfigError, match="model.siglip.image_size=224, but the SigLIP checkpoint"):
        resolve_pretrained(dataclasses.replace(cfg, siglip=SiglipConfig()))
    with pytest.raises(ConfigError, match="not a SigLIP one"):
        resolve_pretrained(dataclasses.replace(cfg, init_siglip=ckpts["dino"]))
    from ecot_jax.model.tower_weights import dinov2_sizes_from_hf, siglip_sizes_from_hf

    with pytest.raises(ConfigError, match="use_swiglu_ffn"):
        dinov2_sizes_from_hf(dict(DINO, use_swiglu_ffn=True))
    # transformers leaves values equal to its defaults out of config.json
    short = {"model_type": "siglip", "vision_config": {"model_type": "siglip_vision_model", "patch_size": 16}}
    assert siglip_sizes_from_hf(short) == dict(width=768, depth=12, heads=12, mlp=3072, patch=16, image_size=224,
                                               eps=1e-6)
    assert dinov2_sizes_from_hf({"model_type": "dinov2_with_registers", "hidden_size": 1024, "num_hidden_layers": 24,
                                 "num_attention_heads": 16})["registers"] == 4


def test_train_refuses_a_bad_tower_checkpoint_before_any_work(ckpts, tmp_path):
    from ecot_jax.train import train

    out = tmp_path / "run"
    for src, msg in ((tmp_path / "nowhere", "no Hugging Face config.json"), (ckpts["siglip"], "not a DINOv2 one")):
        cfg = load_config(overrides=["model.vision=dinov2", f"model.init_dinov2={src}", f"out={out}"])
        with pytest.raises(ConfigError, match=msg):
            train(cfg, data_dir=str(tmp_path / "no_data"))
        assert not out.exists()  # refused before the run directory (or a dataset) was made


def test_shape_mismatch_names_the_tensor_and_both_shapes(ckpts, tmp_path):
    sd = dict(ckpts["dino_sd"])
    sd["encoder.layer.1.mlp.fc1.weight"] = sd["encoder.layer.1.mlp.fc1.weight"][:50]
    d = write_checkpoint(tmp_path / "bad", DINO, sd)
    cfg = resolve_pretrained(load_config(overrides=["model.vision=dinov2", "model.dinov2.image_size=28",
                                                    f"model.init_dinov2={d}"]).model)
    with pytest.raises(ConfigError, match=r"encoder.layer.1.mlp.fc1.weight has shape \(50, 32\), expected \(64, 32\)"):
        load_tower(d, cfg, "dinov2", blocks=2)
    wrong = dataclasses.replace(cfg, dinov2=dataclasses.replace(cfg.dinov2, width=48, heads=2))
    with pytest.raises(ConfigError, match="model.dinov2.width=48 but the checkpoint has 32"):
        load_tower(d, wrong, "dinov2", blocks=2)


# ------------------------------------------------------------------------------------------
# Training from the towers
# ------------------------------------------------------------------------------------------


def test_one_train_step_from_local_towers(ckpts):
    """model.vision=dinosiglip from two local transformers towers (the 32 x 32 images resized to the
    towers' 28 x 28), with remat: the trainer starts the towers from the checkpoints and a train
    step runs (the recipes differ in their token layouts only, which the towers never see)."""
    from ecot_jax.config import RunSpec
    from ecot_jax.model.tower_weights import hf_tower_params
    from ecot_jax.parallel import host_local_to_global, make_mesh
    from ecot_jax.recipes import KIND
    from ecot_jax.train import Trainer

    cfg = load_config(overrides=["sim.image_size=32", "model.dtype=float32", "model.vision=dinosiglip",
                                 "model.remat=full", "model.dinov2.image_size=28", "model.siglip.image_size=28",
                                 f"model.init_dinov2={ckpts['dino']}", f"model.init_siglip={ckpts['siglip']}",
                                 "train.batch_size=2"])
    spec = RunSpec(image_size=32, text_vocab=100, vocab_size=128, model=resolve_pretrained(cfg.model))
    mesh = make_mesh(cfg.train.mesh)
    trainer = Trainer(cfg, spec, 4, mesh)
    params = trainer.init_params(0)
    want = hf_tower_params(ckpts["siglip_sd"], spec.model, "siglip", blocks=2)
    np.testing.assert_array_equal(np.asarray(params["vision"]["siglip"]["blocks"]["fc1"]["kernel"]),
                                  want["blocks"]["fc1"]["kernel"])
    state = trainer.init_state(params)
    step = trainer.step_fn(jax.tree_util.tree_map(lambda a: a.sharding, state))
    rng = np.random.default_rng(0)
    batch = {"images": rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
             "tokens": rng.integers(0, 100, (2, 16), dtype=np.int32), "loss_mask": np.ones((2, 16), bool),
             "kind": np.full((2, 16), KIND["action"], np.int8)}
    for _ in range(2):  # the first step is the warmup's, at a learning rate of 0
        state, metrics = step(state, host_local_to_global(batch, mesh), jax.random.PRNGKey(0))
        assert np.isfinite(float(metrics["loss"]))
    moved = np.asarray(state["params"]["vision"]["dinov2"]["blocks"]["fc1"]["kernel"]) - \
        hf_tower_params(ckpts["dino_sd"], spec.model, "dinov2", blocks=2)["blocks"]["fc1"]["kernel"]
    assert 0 < np.abs(moved).max() < 0.1  # trained from the checkpoint's values
