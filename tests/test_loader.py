"""Loader: determinism, disjoint process slices, resume, chunk padding, buckets, truncation."""

from typing import NamedTuple

import numpy as np
import pytest

from ecot_jax.data import schema
from ecot_jax.data.loader import Loader, fit_length, pad_to
from ecot_jax.data.store import DatasetWriter, normalize, open_dataset

H = W = 8
LENGTHS = (6, 9, 3, 12, 5, 7)
BUCKETS = (8, 16, 24)
MAX_LEN = 32


class Layout(NamedTuple):
    tokens: np.ndarray
    loss_mask: np.ndarray
    kind: np.ndarray


def toy_layout(sample: dict, rng: np.random.Generator) -> Layout:
    """prompt (from the instruction) + a random number of reasoning tokens + 7 action codes + eos."""
    prompt = [3 + (ord(c) % 50) for c in sample["instruction"][:4]]
    k = int(rng.integers(0, 20)) if sample["reasoning"] is not None else 0
    reasoning = list(60 + rng.integers(0, 30, size=k))
    actions = list(100 + np.asarray(sample["action_codes"]))
    tokens = prompt + reasoning + [4] + actions + [2]
    kind = [1] * len(prompt) + [3] * k + [4] + [5] * 7 + [6]
    loss = [False] * len(prompt) + [True] * (k + 9)
    return Layout(np.array(tokens, np.int32), np.array(loss, bool), np.array(kind, np.int8))


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = str(tmp_path_factory.mktemp("loader") / "ds")
    rec = schema.ReasoningRecord(plan=("a",), subtask_reason="r", subtask="s", move_reason="m", move="stop",
                                 gripper=(1, 2), bboxes=())
    with DatasetWriter(path, image_size=H, shard_mb=0.0005) as w:  # several shards
        for e, t in enumerate(LENGTHS):
            w.add_episode(rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8),
                          rng.uniform(-1, 1, (t, 7)).astype(np.float32), np.zeros((t, 8), np.float32),
                          f"task {e}", f"t{e}", [rec if (i + e) % 2 else None for i in range(t)],
                          file_path=f"f{e}", demo_id=e)
    return open_dataset(path)


@pytest.fixture(scope="module")
def codes(ds):
    return (np.arange(len(ds) * 7).reshape(len(ds), 7) % 256).astype(np.int32)


def make(ds, codes, **kw):
    args = dict(layout_fn=toy_layout, batch_size=8, seed=3, buckets=BUCKETS, max_len=MAX_LEN, action_codes=codes,
                prefetch=0)
    args.update(kw)
    return Loader(ds, **args)


def take(loader, n):
    out = []
    for _ in range(n):
        step, batch = next(loader)
        out.append((step, batch, loader.last_info["indices"].copy()))
    loader.close()
    return out


def same(a, b):
    assert a[0] == b[0]
    for k in ("images", "tokens", "loss_mask", "kind"):
        np.testing.assert_array_equal(a[1][k], b[1][k])
    np.testing.assert_array_equal(a[2], b[2])


def test_batch_contents(ds, codes):
    loader = make(ds, codes)
    step, batch, idx = take(loader, 1)[0]
    assert step == 0 and set(batch) == {"images", "tokens", "loss_mask", "kind"}
    b, length = batch["tokens"].shape
    assert b == 8 and length in BUCKETS + (MAX_LEN,)
    assert batch["images"].shape == (8, H, W, 3) and batch["images"].dtype == np.uint8
    assert batch["tokens"].dtype == np.int32 and batch["loss_mask"].dtype == bool and batch["kind"].dtype == np.int8
    assert len(set(idx.tolist())) == 8  # no repeats inside a batch
    for r, i in enumerate(idx):
        np.testing.assert_array_equal(batch["images"][r], ds.images[i])
        n = int((batch["kind"][r] != 0).sum())
        # the row is the layout built with the rng of (seed, step, row), then padding
        lay = toy_layout(loader.sample(int(i)), np.random.default_rng([3, 0, r]))
        np.testing.assert_array_equal(batch["tokens"][r, :n], lay.tokens)
        np.testing.assert_array_equal(batch["loss_mask"][r, :n], lay.loss_mask)
        assert (batch["tokens"][r, n:] == 0).all() and not batch["loss_mask"][r, n:].any()
    longest = max(len(toy_layout(loader.sample(int(i)), np.random.default_rng([3, 0, r]))[0])
                  for r, i in enumerate(idx))
    assert length == min(x for x in BUCKETS + (MAX_LEN,) if x >= longest)
    assert 0 < loader.padding_fraction < 1
    assert loader.padding_fraction == pytest.approx(1 - (batch["kind"] != 0).sum() / batch["kind"].size)


def test_sample_fields_and_chunk_padding(ds, codes):
    loader = make(ds, codes)
    norm = normalize(ds.action_chunks(10), ds.stats["action"])
    e = 2  # episode of 3 steps: the chunk of its last step is 1 real action then padding
    start, end = ds.episode_bounds[e]
    s = loader.sample(int(end - 1))
    assert s["instruction"] == "task 2" and s["episode"] == e and s["step"] == end - 1 - start
    np.testing.assert_array_equal(s["action_codes"], codes[end - 1])
    assert s["action_chunk"].shape == (10, 7)
    np.testing.assert_array_equal(s["action_chunk"], norm[end - 1])
    raw = ds.action_chunks(10)[end - 1]
    np.testing.assert_array_equal(raw[1:, :6], 0)
    np.testing.assert_array_equal(raw[:, 6], ds.actions[end - 1, 6])
    np.testing.assert_array_equal(s["image"], ds.images[end - 1])
    assert (s["reasoning"] is None) == (not ds.has_reasoning[end - 1])


def test_deterministic_and_seed_dependent(ds, codes):
    a = take(make(ds, codes), 4)
    b = take(make(ds, codes, prefetch=3), 4)  # the background thread gives the same batches
    for x, y in zip(a, b):
        same(x, y)
    c = take(make(ds, codes, seed=4), 4)
    assert any(not np.array_equal(x[2], z[2]) for x, z in zip(a, c))
    assert [x[0] for x in a] == [0, 1, 2, 3]
    assert any(not np.array_equal(a[0][2], x[2]) for x in a[1:])  # batches differ across steps


def test_processes_take_disjoint_slices(ds, codes):
    full = take(make(ds, codes, batch_size=8), 3)
    parts = [take(make(ds, codes, batch_size=8, process_index=p, process_count=4), 3) for p in range(4)]
    for s in range(3):
        idx = [parts[p][s][2] for p in range(4)]
        assert all(len(i) == 2 for i in idx)
        np.testing.assert_array_equal(np.concatenate(idx), full[s][2])  # the global batch, in order
        assert len(set(np.concatenate(idx).tolist())) == 8  # disjoint
        for p in range(4):
            b = parts[p][s][1]
            n = b["tokens"].shape[1]
            rows = slice(2 * p, 2 * p + 2)
            np.testing.assert_array_equal(b["images"], full[s][1]["images"][rows])
            # same rows as the global batch (which may be padded further)
            np.testing.assert_array_equal(b["tokens"], full[s][1]["tokens"][rows, :n])
            assert (full[s][1]["kind"][rows, n:] == 0).all()
    with pytest.raises(ValueError, match="divisible"):
        make(ds, codes, batch_size=6, process_count=4)


def test_resume_from_step(ds, codes):
    fresh = take(make(ds, codes, prefetch=2), 6)
    resumed = take(make(ds, codes, prefetch=2, start_step=3), 3)
    for x, y in zip(fresh[3:], resumed):
        same(x, y)


def test_bucket_sync_and_device_put(ds, codes):
    seen = []
    loader = make(ds, codes, bucket_sync=lambda n: seen.append(n) or MAX_LEN,
                  device_put=lambda b: {k: ("put", v) for k, v in b.items()})
    step, batch = next(loader)
    assert seen and batch["tokens"][0] == "put" and batch["tokens"][1].shape == (8, MAX_LEN)
    assert loader.last_info["length"] == MAX_LEN


def test_drop_no_reasoning(ds, codes):
    loader = make(ds, codes, drop_no_reasoning=True, batch_size=16)
    for _ in range(3):
        next(loader)
        assert ds.has_reasoning[loader.last_info["indices"]].all()
    # with every step allowed, steps without reasoning are sampled too
    idx = np.concatenate([x[2] for x in take(make(ds, codes, batch_size=16), 3)])
    assert not ds.has_reasoning[idx].all()


def test_truncation_and_padding_helpers():
    kind = np.array([1, 1, 3, 3, 3, 3, 4, 5, 6], np.int8)
    tok = np.arange(9, dtype=np.int32)
    lm = kind > 1
    t, m, k, cut = fit_length(tok, lm, kind, 6)
    assert cut == 3 and list(t) == [0, 1, 2, 6, 7, 8] and list(k) == [1, 1, 3, 4, 5, 6]
    t, _, _, cut = fit_length(tok, lm, kind, 20)
    assert cut == 0 and len(t) == 9
    with pytest.raises(ValueError, match="raise recipe.max_len"):
        fit_length(tok, lm, kind, 4)
    b = {"images": np.zeros((2, 1, 1, 3), np.uint8), "tokens": np.ones((2, 3), np.int32),
         "loss_mask": np.ones((2, 3), bool), "kind": np.ones((2, 3), np.int8)}
    p = pad_to(b, 5)
    assert p["tokens"].shape == (2, 5) and not p["loss_mask"][:, 3:].any() and (p["kind"][:, 3:] == 0).all()


def test_long_layouts_are_truncated_from_reasoning(ds, codes):
    def long_layout(sample, rng):
        lay = toy_layout(sample, rng)
        n = 40
        return Layout(np.concatenate([lay.tokens[:2], np.full(n, 77, np.int32), lay.tokens[2:]]),
                      np.concatenate([lay.loss_mask[:2], np.ones(n, bool), lay.loss_mask[2:]]),
                      np.concatenate([lay.kind[:2], np.full(n, 3, np.int8), lay.kind[2:]]))

    loader = make(ds, codes, layout_fn=long_layout)
    _, batch = next(loader)
    assert batch["tokens"].shape == (8, MAX_LEN)
    assert loader.last_info["truncated"] == 8 and loader.truncated_samples == 8
    assert ((batch["kind"] == 5).sum(1) == 7).all() and ((batch["kind"] == 6).sum(1) == 1).all()


def test_worker_errors_surface(ds, codes):
    def broken(sample, rng):
        raise RuntimeError("layout exploded")

    loader = make(ds, codes, layout_fn=broken, prefetch=2)
    for _ in range(2):  # raised again, never a hang
        with pytest.raises(RuntimeError, match="layout exploded"):
            next(loader)
    loader.close()
    with pytest.raises(RuntimeError, match="closed"):
        next(make_closed(ds, codes))
    with pytest.raises(ValueError, match="action_codes"):
        make(ds, codes[:3])


def make_closed(ds, codes):
    loader = make(ds, codes, prefetch=2)
    loader.close()
    return loader


def test_stop_step_ends_iteration(ds, codes):
    loader = make(ds, codes, prefetch=2, start_step=2, stop_step=5)
    assert [s for s, _ in loader] == [2, 3, 4]
    with pytest.raises(StopIteration):
        next(loader)
    assert [s for s, _ in make(ds, codes, prefetch=0, start_step=2, stop_step=5)] == [2, 3, 4]


def test_with_the_real_recipe_layouts(ds, codes):
    """The loader drives recipes.make_layout_fn unchanged (cotrain: the caller doubles the batch)."""
    from ecot_jax import recipes
    from ecot_jax.config import RecipeConfig
    from ecot_jax.tokenize.text import TextTokenizer

    tok = TextTokenizer.train(ds.texts(), vocab_size=300)
    cfg = RecipeConfig(name="ecot", max_len=64, buckets=(16, 32, 64))
    for name in ("vla", "ecot", "cotrain"):
        fn = recipes.make_layout_fn(name, tok, cfg.__class__(**{**cfg.__dict__, "name": name}))
        bsz = 4 * recipes.batch_multiplier(name)
        loader = Loader(ds, fn, batch_size=bsz, seed=0, buckets=cfg.buckets, max_len=cfg.max_len, action_codes=codes,
                        prefetch=0, pad_id=tok.pad_id)
        _, batch = next(loader)
        assert batch["tokens"].shape[0] == bsz and batch["tokens"].shape[1] in (16, 32, 64)
        kinds = batch["kind"]
        n_act = (kinds == recipes.KIND["action"]).sum(1)
        assert ((kinds == recipes.KIND["eos"]).sum(1) == 1).all()
        if name == "cotrain":  # reasoning-only rows carry no actions
            assert set(n_act.tolist()) <= {0, 7}
            assert (kinds[n_act == 0] == recipes.KIND["reasoning"]).any(1).all()
        else:
            assert (n_act == 7).all()
        assert (batch["tokens"][kinds == recipes.KIND["pad"]] == tok.pad_id).all()
        if name == "ecot":
            has = ds.has_reasoning[loader.last_info["indices"]]
            assert ((kinds == recipes.KIND["reasoning"]).any(1) == has).all()


def test_group_by_length_pools_steps_sorts_and_resumes(ds, codes):
    g, n_steps = 4, 8
    plain = take(make(ds, codes), n_steps)
    grouped_loader = make(ds, codes, group_steps=g)
    grouped = take(grouped_loader, n_steps)

    def rows(batches, steps):
        out = []
        for s in steps:
            b = batches[s][1]
            for r in range(len(b["tokens"])):
                n = int(np.sum(b["kind"][r] != 0))
                out.append((tuple(b["tokens"][r, :n]), tuple(b["loss_mask"][r, :n]), b["images"][r].tobytes()))
        return sorted(out)

    # every pool holds exactly the samples (and layout draws) of the same steps ungrouped
    for q in range(n_steps // g):
        steps = range(q * g, (q + 1) * g)
        assert rows(grouped, steps) == rows(plain, steps)
    # and pads less: batches of neighbouring lengths
    def pad(batches):
        return sum(int(np.sum(b["kind"] == 0)) for _, b, _ in batches)
    assert pad(grouped) < pad(plain)
    lengths = [[int(np.sum(k != 0)) for k in b["kind"]] for _, b, _ in grouped[:g]]
    spans = sorted((min(x), max(x)) for x in lengths)
    assert all(hi1 <= lo2 for (_, hi1), (lo2, _) in zip(spans, spans[1:]))  # disjoint length ranges
    # resuming mid-pool gives the same batches
    resumed = take(make(ds, codes, group_steps=g, start_step=g + 1), n_steps - g - 1)
    assert len(resumed) == n_steps - g - 1
    for a, b in zip(resumed, grouped[g + 1:]):
        same(a, b)
    # processes still take disjoint slices of the same global batch
    parts = [take(make(ds, codes, group_steps=g, process_index=p, process_count=2), 2) for p in range(2)]
    for s in range(2):
        both = np.concatenate([parts[0][s][1]["tokens"][:, :8], parts[1][s][1]["tokens"][:, :8]])
        np.testing.assert_array_equal(both, grouped[s][1]["tokens"][:, :8])
    with pytest.raises(ValueError, match="group_steps"):
        make(ds, codes, group_steps=0)
