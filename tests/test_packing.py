"""Sequence packing: placement accounting, the packed loader's samples and draws, segment
isolation, and per-sample losses/logits equal to the unpacked model's (data/packing.py)."""

import numpy as np
import pytest

from conftest import write_synthetic_dataset

IMAGE = 32  # tiny's 8-pixel patches: 16 image tokens per sample


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from ecot_jax.data.store import open_dataset

    return open_dataset(write_synthetic_dataset(str(tmp_path_factory.mktemp("pack") / "ds"), episodes_per_task=1,
                                                steps=20, image_size=IMAGE))


@pytest.fixture(scope="module")
def tok(ds):
    from ecot_jax.tokenize.text import TextTokenizer

    return TextTokenizer.train(ds.texts(), vocab_size=300, num_action_codes=32)


@pytest.fixture(scope="module")
def model(tok):
    """The tiny VLA, its parameters and a jitted packed / unpacked forward (shared: one compile
    per shape)."""
    import jax
    import jax.numpy as jnp

    from ecot_jax.config import load_config
    from ecot_jax.model.vla import VLA, padded_vocab

    cfg = load_config(overrides=[f"sim.image_size={IMAGE}"]).model
    vla = VLA(cfg, padded_vocab(tok.vocab_size), IMAGE)
    params = vla.init(jax.random.PRNGKey(0), jnp.zeros((1, IMAGE, IMAGE, 3), jnp.uint8), jnp.zeros((1, 8), jnp.int32))
    unpacked = jax.jit(lambda p, b: vla.apply(p, b["images"], b["tokens"], b["kind"] != 0))
    packed = jax.jit(lambda p, b: vla.apply(p, b["images"], b["tokens"], b["segment_ids"], b["positions"],
                                            b["image_slots"], method=VLA.packed))
    return vla, params, unpacked, packed


def _codes(ds):
    return (np.arange(len(ds) * 7).reshape(len(ds), 7) % 32).astype(np.int32)


def _loader(ds, layout_fn, **kw):
    from ecot_jax.data.loader import Loader

    args = dict(batch_size=8, seed=5, buckets=(32, 64, 128), max_len=128, action_codes=_codes(ds), prefetch=0)
    args.update(kw)
    return Loader(ds, layout_fn, **args)


def _layout_fn(recipe, tok):
    from ecot_jax import recipes
    from ecot_jax.config import RecipeConfig

    return recipes.make_layout_fn(recipe, tok, RecipeConfig(name=recipe, max_len=128, buckets=(32, 64, 128),
                                                            think_min=4, think_max=12))


def _segments(batch, info, p):
    """Per sample of a packed batch: its (tokens, loss_mask, kind) and image slots, read back."""
    out = []
    for (g, r, at), n in zip(info["placement"], info["text_lengths"]):
        out.append(tuple(batch[k][g, r, at + p:at + p + n] for k in ("tokens", "loss_mask", "kind"))
                   + (batch["image_slots"][g, r, at:at + p],))
    return out


def test_placement_accounting():
    """Every sample exactly once, contiguous, in its own group, positions restarting, its own
    image slots; rows no longer than asked, first-fit rows rounded up."""
    from ecot_jax.data.packing import pack_layouts, pad_packed, place, round_rows

    rng = np.random.default_rng(0)
    lens = rng.integers(3, 40, 12)
    lays = [(np.arange(1, n + 1, dtype=np.int32), np.ones(n, bool), np.full(n, 5, np.int8)) for n in lens]
    p, length = 4, 48
    arrays, info = pack_layouts(lays, p, length, groups=2)
    g, r, t = arrays["tokens"].shape
    need = max(len(place(list(p + lens[6 * k:6 * k + 6]), length)) for k in range(2))
    assert (g, t) == (2, length) and r == round_rows(need, 6) == need < 6  # 6 // 8 -> steps of 1 row
    assert info["real_tokens"] == int((arrays["segment_ids"] > 0).sum()) == sum(p + n for n in lens)
    seen = set()
    for i, ((gi, ri, at), n) in enumerate(zip(info["placement"], lens)):
        assert gi == i // 6  # a sample stays in its own group
        seg = arrays["segment_ids"][gi, ri, at:at + p + n]
        assert len(set(seg.tolist())) == 1 and seg[0] > 0
        assert (gi, ri, int(seg[0])) not in seen
        seen.add((gi, ri, int(seg[0])))
        np.testing.assert_array_equal(arrays["positions"][gi, ri, at:at + p + n], np.arange(p + n))
        np.testing.assert_array_equal(arrays["image_slots"][gi, ri, at:at + p], (i % 6) * p + np.arange(p))
        np.testing.assert_array_equal(arrays["tokens"][gi, ri, at + p:at + p + n], lays[i][0])
    assert (arrays["image_slots"] >= 0).sum() == 12 * p and (arrays["loss_mask"].sum() == lens.sum())
    assert round_rows(3, 64) == 8 and round_rows(9, 64) == 16 and round_rows(7, 7) == 7
    padded = pad_packed(arrays, length + 16, r + 2)  # multi-process sync: more rows and positions
    assert padded["tokens"].shape == (2, r + 2, length + 16)
    assert (padded["segment_ids"][:, r:] == 0).all() and (padded["image_slots"][..., length:] == -1).all()
    for k in arrays:
        np.testing.assert_array_equal(padded[k][:, :r, :length], arrays[k])
    with pytest.raises(ValueError, match="must divide into 5 packing groups"):
        pack_layouts(lays, p, length, groups=5)
    with pytest.raises(ValueError, match="does not fit a packed row of 20"):
        pack_layouts(lays, p, 20)


@pytest.mark.parametrize("recipe", ["dropout", "cotrain"])
def test_packed_loader_has_the_same_samples_and_draws(ds, tok, recipe):
    """The same indices, images (in order) and layouts per step as unpacked, only arranged in
    rows; resuming at a step gives the same packed batches; bucket sync pads packed arrays."""
    from ecot_jax.data.packing import pad_packed

    lf = _layout_fn(recipe, tok)
    p = (IMAGE // 8) ** 2
    plain = _loader(ds, lf)
    packed = _loader(ds, lf, pack=True, pack_groups=2, image_tokens=p)
    resumed = _loader(ds, lf, pack=True, pack_groups=2, image_tokens=p, start_step=2)
    seen_plain, seen_packed = [], []
    for step in range(4):
        b0, i0 = plain.make_batch(step)
        b1, i1 = packed.make_batch(step)
        np.testing.assert_array_equal(i0["indices"], i1["indices"])
        np.testing.assert_array_equal(b1["images"].reshape(b0["images"].shape), b0["images"])
        g, r, t = b1["tokens"].shape
        assert g == 2 and r <= 4 and t == p + b0["tokens"].shape[1]  # 2 groups of 4 samples; unpacked length
        for j, (t, lm, kd, slots) in enumerate(_segments(b1, i1, p)):
            n = int((b0["kind"][j] != 0).sum())
            np.testing.assert_array_equal(t, b0["tokens"][j, :n])
            np.testing.assert_array_equal(lm, b0["loss_mask"][j, :n])
            np.testing.assert_array_equal(kd, b0["kind"][j, :n])
            np.testing.assert_array_equal(slots, (j % 4) * p + np.arange(p))
        seen_plain += i0["indices"].tolist()
        segs = {(g, r, int(b1["segment_ids"][g, r, at])) for g, r, at in i1["placement"]}
        assert len(segs) == len(i1["indices"]) == int(b1["segment_ids"].max(-1).sum())  # each sample once
        seen_packed += i1["indices"].tolist()
        if step >= 2:
            b2, _ = resumed.make_batch(step)
            for k in b1:
                np.testing.assert_array_equal(b1[k], b2[k])
    assert sorted(seen_plain) == sorted(seen_packed)
    assert plain.make_batch(0)[1]["real_tokens"] + 8 * p == packed.make_batch(0)[1]["real_tokens"]
    synced = _loader(ds, lf, pack=True, pack_groups=2, image_tokens=p, bucket_sync=lambda n: n + 1)
    step, b = next(synced)  # another process's longer rows, and more of them
    ref, _ = packed.make_batch(0)
    assert b["tokens"].shape == (2, ref["tokens"].shape[1] + 1, ref["tokens"].shape[2] + 1)
    np.testing.assert_array_equal(b["image_slots"][..., -1], -1)
    np.testing.assert_array_equal(b["segment_ids"][:, -1], 0)
    assert synced.last_info["rows"] == 2 * b["tokens"].shape[1]
    assert 0 < synced.padding_fraction < 1
    np.testing.assert_array_equal(pad_packed(ref, ref["tokens"].shape[-1])["tokens"], ref["tokens"])
    with pytest.raises(ValueError, match="pack_groups=3 must be >= 1 and divide the local batch 8"):
        _loader(ds, lf, pack=True, pack_groups=3, image_tokens=p)


def _per_sample(logits_rows, tokens_rows, loss_rows):
    """Per sample: (loss = mean target nll, logits at its target-predicting positions)."""
    out = []
    for lg, tk, lm in zip(logits_rows, tokens_rows, loss_rows):
        lg = np.asarray(lg, np.float64)[:-1]
        tgt = np.flatnonzero(lm[1:])
        z = lg - lg.max(-1, keepdims=True)
        nll = np.log(np.exp(z).sum(-1)) - z[np.arange(len(z)), tk[1:]]
        out.append((nll[tgt].mean() if len(tgt) else 0.0, lg[tgt]))
    return out


@pytest.mark.parametrize("recipe", ["vla", "ecot", "dropout", "cotrain"])
def test_per_sample_losses_and_logits_equal_unpacked(ds, tok, model, recipe):
    import jax.numpy as jnp

    from ecot_jax.data.packing import unpack_logits
    from ecot_jax.train import loss_and_metrics

    vla, params, f_plain, f_packed = model
    p = vla.num_image_tokens
    lf = _layout_fn(recipe, tok)
    b0, _ = _loader(ds, lf).make_batch(1)
    # rows of P + 320 positions: several samples of every recipe per row
    b1, i1 = _loader(ds, lf, pack=True, pack_groups=2, image_tokens=p, buckets=(), max_len=320).make_batch(1)
    assert b1["tokens"].shape[1] < 4 and b1["segment_ids"].max() >= 2
    l0 = np.asarray(f_plain(params, b0))
    l1 = np.asarray(f_packed(params, b1))
    g, r, t = b1["tokens"].shape
    n = i1["text_lengths"]
    rows = unpack_logits(l1.reshape(g, r, t, -1), i1["placement"], p, n)
    a = _per_sample([l0[j, :k] for j, k in enumerate(n)], [b0["tokens"][j, :k] for j, k in enumerate(n)],
                    [b0["loss_mask"][j, :k] for j, k in enumerate(n)])
    b = _per_sample(rows, [b0["tokens"][j, :k] for j, k in enumerate(n)], [b0["loss_mask"][j, :k] for j, k in enumerate(n)])
    for (la, ga), (lb, gb) in zip(a, b):
        assert lb == pytest.approx(la, rel=1e-5, abs=1e-6)
        np.testing.assert_allclose(gb, ga, rtol=1e-4, atol=1e-5)
    # the batch metrics (the trainer's loss and per-level accuracies) agree too
    _, m0 = loss_and_metrics(jnp.asarray(l0), b0["tokens"], b0["loss_mask"], b0["kind"])
    flat = lambda k: b1[k].reshape(-1, t)  # noqa: E731
    _, m1 = loss_and_metrics(jnp.asarray(l1), flat("tokens"), flat("loss_mask"), flat("kind"), flat("segment_ids"))
    for k in m0:
        assert float(m1[k]) == pytest.approx(float(m0[k]), rel=1e-5, abs=1e-6), k


def test_segments_never_attend_across(ds, tok, model):
    """Changing one segment's text and image changes its logits only."""
    vla, params, _, f_packed = model
    p = vla.num_image_tokens
    b, info = _loader(ds, _layout_fn("dropout", tok), pack=True, pack_groups=1, image_tokens=p).make_batch(0)
    g, r, t = b["tokens"].shape
    base = np.asarray(f_packed(params, b)).reshape(g, r, t, -1)
    j = max(range(8), key=lambda j: (b["segment_ids"][tuple(info["placement"][j][:2])] > 0).sum()
            - info["text_lengths"][j])  # a sample sharing its row with others
    g0, r0, at = info["placement"][j]  # perturb it: its tokens and its image
    n = info["text_lengths"][j]
    bad = {k: v.copy() for k, v in b.items()}
    bad["tokens"][g0, r0, at + p:at + p + n] = (bad["tokens"][g0, r0, at + p:at + p + n] + 7) % 300
    bad["images"][g0, j] = 255 - bad["images"][g0, j]
    out = np.asarray(f_packed(params, bad)).reshape(g, r, t, -1)
    inside = np.zeros((g, r, t), bool)
    inside[g0, r0, at:at + p + n] = True
    assert np.abs(out - base)[inside].max() > 1e-3
    np.testing.assert_allclose(out[~inside], base[~inside], rtol=0, atol=1e-6)
    assert (b["segment_ids"][g0, r0] > 0).sum() > p + n  # the row holds other segments too


def test_packing_config():
    from ecot_jax import recipes
    from ecot_jax.config import load_config, resume_policy
    from ecot_jax.errors import ConfigError

    assert recipes.packing("vla", "on") and not recipes.packing("dropout", "off")
    assert recipes.packing("dropout", "auto") and not recipes.packing("vla", "auto")
    assert recipes.packing("pretrain", "auto", stage="reasoning") and not recipes.packing("pretrain", "auto",
                                                                                            stage="action")
    assert not recipes.packing("dropout", "auto", cudnn=True) and recipes.packing("dropout", "on", cudnn=True)
    with pytest.raises(ConfigError, match=r"data.packing='yes' is not valid; valid: auto, on, off"):
        load_config(overrides=["data.packing=yes"])
    with pytest.raises(ConfigError, match=r"data.pack_length=-1 must be >= 0"):
        load_config(overrides=["data.pack_length=-1"])
    assert resume_policy("data.packing") == resume_policy("data.pack_length") == "free"  # same samples: exact


def test_packed_training_matches_unpacked(tmp_path):
    """The trainer with packing (and gradient accumulation over packed groups) logs the losses
    of the unpacked run, and resumes exactly."""
    import json
    import os

    from test_train import FAST

    from ecot_jax.config import load_config
    from ecot_jax.train import train

    data = write_synthetic_dataset(str(tmp_path / "ds"), episodes_per_task=1, steps=20, image_size=IMAGE)

    def run(out, extra, stop=None, resume=False):
        cfg = load_config(overrides=FAST + ["recipe.name=dropout", "train.steps=2", "train.grad_accum=2",
                                            "data.heldout_path=null", f"out={out}"] + extra)
        train(cfg, data_dir=data, resume=resume, stop_after=stop)
        with open(os.path.join(out, "metrics.jsonl")) as f:
            return {r["step"]: (r["loss"], r["padding_fraction"]) for r in map(json.loads, f) if "loss" in r}

    a = run(str(tmp_path / "a"), ["data.packing=off"])
    run(str(tmp_path / "b"), ["data.packing=on"], stop=1)
    b = run(str(tmp_path / "b"), ["data.packing=on"], resume=True)
    assert sorted(a) == sorted(b) == [1, 2]
    for s in a:
        assert b[s][0] == pytest.approx(a[s][0], rel=1e-4), s
        assert b[s][1] != a[s][1]  # packed rows: other padding

