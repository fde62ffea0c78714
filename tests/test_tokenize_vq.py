"""Residual VQ-VAE action tokenizer: shapes, determinism, training lowers held-out error,
save/load, metrics, and the `python -m ecot_jax.tokenize.vq` command (tiny sizes)."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.cli import main_wrapper
from ecot_jax.config import load_config
from ecot_jax.tokenize import vq as vqlib
from ecot_jax.tokenize.bins import compute_action_stats, unnormalize
from ecot_jax.tokenize.vq import VQTokenizer, compute_metrics, synthetic_chunks

# Tiny sizes, given as CLI overrides so the CLI test reuses the fixture's compiled step.
TINY = ["tokenizer.vq_latent=32", "tokenizer.vq_hidden=32", "tokenizer.vq_codes=16", "tokenizer.vq_levels=3",
        "tokenizer.vq_batch=128", "tokenizer.vq_steps=200", "tokenizer.vq_holdout=0.2"]


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny", overrides=TINY).tokenizer


@pytest.fixture(scope="module")
def chunks():
    return synthetic_chunks(2000, seed=0)


@pytest.fixture(scope="module")
def fitted(cfg, chunks):
    return VQTokenizer.fit(chunks, cfg, progress=False)


def test_synthetic_chunks():
    x = synthetic_chunks(500, seed=3)
    assert x.shape == (500, 10, 7) and x.dtype == np.float32
    assert np.abs(x).max() <= 1.0
    assert set(np.unique(x[..., 6]).tolist()) == {-1.0, 1.0}
    switched = np.any(x[:, 1:, 6] != x[:, :1, 6], axis=1)
    assert 0.3 < switched.mean() < 0.7
    np.testing.assert_array_equal(x, synthetic_chunks(500, seed=3))


def test_shapes_and_ranges(fitted, chunks, cfg):
    vq, _ = fitted
    codes = vq.encode(chunks[:64])
    assert codes.shape == (64, cfg.vq_levels) and codes.dtype == jnp.int32
    assert int(codes.min()) >= 0 and int(codes.max()) < cfg.vq_codes
    rec = vq.decode(codes)
    assert rec.shape == (64, 10, 7) and rec.dtype == jnp.float32
    assert vq.num_tokens == cfg.vq_levels and vq.num_codes == cfg.vq_codes
    # Pure functions are usable inside other jitted code (e.g. a rollout).
    f = jax.jit(lambda p, x: vqlib.decode_codes(p, vqlib.encode_chunks(p, x), (10, 7)))
    np.testing.assert_allclose(np.asarray(f(vq.params, jnp.asarray(chunks[:64]))), np.asarray(rec), atol=1e-6)
    with pytest.raises(ValueError, match=r"\[N, 10, 7\]"):
        vq.encode(chunks[:4, :5])
    with pytest.raises(ValueError, match="codes of shape"):
        vq.decode(np.zeros((4, 2), np.int32))


def test_deterministic(fitted, chunks, cfg):
    vq, metrics = fitted
    a = np.asarray(vq.encode(chunks[:256]))
    np.testing.assert_array_equal(a, np.asarray(vq.encode(chunks[:256])))
    vq2, metrics2 = VQTokenizer.fit(chunks, cfg, progress=False)  # same seed, same result
    np.testing.assert_array_equal(a, np.asarray(vq2.encode(chunks[:256])))
    assert metrics2["l1"] == metrics["l1"]


def test_training_lowers_heldout_error(fitted, chunks, cfg):
    vq, metrics = fitted
    _, held_idx = vqlib.split_holdout(len(chunks), cfg.vq_holdout, cfg.vq_seed)
    held = chunks[held_idx]
    assert metrics["split"] == "heldout" and metrics["n"] == len(held_idx) == 400
    untrained = compute_metrics(VQTokenizer.init(jax.random.PRNGKey(0), cfg), held)
    assert metrics["l1"] < 0.8 * untrained["l1"]
    assert metrics["mse"] < untrained["mse"]
    # Baseline: predicting the training mean chunk.
    mean_chunk = np.mean(np.delete(chunks, held_idx, 0), axis=0)
    assert metrics["l1"] < np.mean(np.abs(held - mean_chunk))
    assert metrics["train"]["steps"] == cfg.vq_steps and metrics["train"]["final_l1"] > 0


def test_metrics_contents(fitted, chunks):
    vq, m = fitted
    for key in ("l1", "mse", "l1_per_dim", "mse_per_dim", "codebook_usage", "perplexity", "gripper_sign_accuracy"):
        assert key in m
    assert len(m["l1_per_dim"]) == 7 and len(m["codebook_usage"]) == vq.num_tokens
    assert all(0 < u <= 1 for u in m["codebook_usage"])
    assert all(1 <= p <= vq.num_codes for p in m["perplexity"])
    np.testing.assert_allclose(np.mean(m["l1_per_dim"]), m["l1"], rtol=1e-6)
    # A perfect reconstruction would score exactly: check the metric against a hand computation.
    x = chunks[:300]
    codes, rec = np.asarray(vq.encode(x)), np.asarray(vq.decode(vq.encode(x)))
    mm = compute_metrics(vq, x)
    assert mm["l1"] == pytest.approx(float(np.mean(np.abs(rec - x))), rel=1e-5)
    assert mm["gripper_sign_accuracy"] == pytest.approx(float(np.mean((rec[..., 6] > 0) == (x[..., 6] > 0))))
    assert mm["codebook_usage"][0] == pytest.approx(len(np.unique(codes[:, 0])) / vq.num_codes)
    # Actions with no gripper (stats that normalise every dimension): the gripper metric is
    # absent rather than read off a continuous dimension.
    six = compute_action_stats(np.random.default_rng(0).normal(0, 0.1, (500, 6)), mask=[True] * 6)
    assert vqlib.gripper_dim_from_stats(six) is None
    assert vqlib.gripper_dim_from_stats(compute_action_stats(np.zeros((4, 6)))) == 5  # default: the last
    none = compute_metrics(vq, x, gripper_dim=None)
    assert none["gripper_dim"] is None and none["gripper_sign_accuracy"] is None and none["l1"] == mm["l1"]
    assert vqlib.format_gripper_accuracy(none).startswith("n/a")


def test_save_load(fitted, chunks, tmp_path):
    vq, _ = fitted
    vq.save(str(tmp_path / "vq"))
    assert os.path.isfile(tmp_path / "vq" / "vq_config.json")
    vq2 = VQTokenizer.load(str(tmp_path / "vq"))
    assert vq2.config == vq.config and vq2.chunk_shape == (10, 7)
    c = vq.encode(chunks[:128])
    np.testing.assert_array_equal(np.asarray(vq2.encode(chunks[:128])), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(vq2.decode(c)), np.asarray(vq.decode(c)))
    vq.save(str(tmp_path / "vq"))  # overwriting an existing VQ works
    with pytest.raises(FileNotFoundError, match="vq_config.json"):
        VQTokenizer.load(str(tmp_path / "nothing"))


def test_level0_structure_metrics(cfg):
    """How the first code partitions the data: on chunks that change slowly along a line of
    motions, a level 0 without restarts gives far fewer codes than chunks, consecutive chunks
    mostly share their code, and a near miss (the nearest other code) decodes closer than a
    random one."""
    rng = np.random.default_rng(0)
    direction = rng.uniform(-1, 1, (1, 10, 7)).astype(np.float32)
    speed = np.linspace(-0.9, 0.9, 400, dtype=np.float32)[:, None, None]
    chunks = speed * direction + rng.normal(0, 0.01, (400, 10, 7)).astype(np.float32)
    successor = np.ones(399, bool)
    successor[[99, 199, 299]] = False  # four "episodes", each a slow change of speed
    c = dataclasses.replace(cfg, vq_dead_code_restart=False, vq_steps=200, vq_codes=64)
    _, m = VQTokenizer.fit(chunks, c, progress=False, successor=successor)
    l0 = m["level0"]
    assert l0["codes_used"] <= 40 and l0["chunks_per_code"] >= 10  # of 64 codes, 400 chunks
    assert l0["consecutive_share"] > 0.5
    assert l0["l1"] <= l0["l1_nearest_other"] <= l0["l1_random_code"] + 1e-6
    with pytest.raises(ValueError, match="successor must be bool"):
        VQTokenizer.fit(chunks, dataclasses.replace(c, vq_steps=1), progress=False, successor=successor[:10])


def test_no_restart_variant_runs(cfg, chunks):
    c = dataclasses.replace(cfg, vq_dead_code_restart=False, vq_steps=50)
    vq, m = VQTokenizer.fit(chunks[:500], c, progress=False)
    assert m["train"]["dead_code_restart"] is False and np.isfinite(m["l1"])
    c = dataclasses.replace(cfg, vq_commit_to="final", vq_steps=50)
    assert np.isfinite(VQTokenizer.fit(chunks[:500], c, progress=False)[1]["l1"])
    with pytest.raises(ValueError, match="vq_commit_to"):
        VQTokenizer.fit(chunks, dataclasses.replace(cfg, vq_commit_to="nope"))


def test_cli_on_npy(tmp_path, chunks, fitted, capsys):
    # Raw chunks: un-normalise the synthetic ones with made-up stats; the CLI computes its own.
    fake = compute_action_stats(np.concatenate([np.full((1, 7), -1.0), np.full((1, 7), 1.0)]) * 0.05)
    raw = np.asarray(unnormalize(chunks, fake))
    np.save(tmp_path / "chunks.npy", raw)
    argv = ["--data", str(tmp_path / "chunks.npy"), "--out", str(tmp_path / "out"), "--no-progress"]
    argv += sum((["--set", s] for s in TINY), [])
    rc = main_wrapper(vqlib.main)(argv)
    assert rc == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["data"]["n_chunks"] == 2000 and m["gripper_dim"] == 6 and m["split"] == "heldout"
    assert m["l1"] < 0.5 and 0 <= m["gripper_sign_accuracy"] <= 1
    stats = json.loads((tmp_path / "out" / "action_stats.json").read_text())
    assert stats["action"]["mask"] == [True] * 6 + [False]
    vq = VQTokenizer.load(str(tmp_path / "out"))
    assert vq.stats["action"]["mask"] == stats["action"]["mask"]
    assert vq.encode(chunks[:8]).shape == (8, 3)


def test_cli_bad_input(tmp_path, capsys):
    run = main_wrapper(vqlib.main)
    assert run(["--data", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "missing.npy" in capsys.readouterr().err
    np.save(tmp_path / "flat.npy", np.zeros((10, 7), np.float32))
    assert run(["--data", str(tmp_path / "flat.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "[N, T, A]" in capsys.readouterr().err
    assert run(["--data", str(tmp_path / "flat.npy")]) == 2
    assert "--out" in capsys.readouterr().err
    assert run(["--data", str(tmp_path / "flat.npy"), "--out", str(tmp_path / "o"),
                "--set", "tokenizer.vq_codes=1"]) == 2
    assert "vq_codes" in capsys.readouterr().err
    np.save(tmp_path / "empty.npy", np.zeros((0, 10, 7), np.float32))
    assert run(["--data", str(tmp_path / "empty.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "(0, 10, 7)" in capsys.readouterr().err
    (tmp_path / "text.npy").write_text("not an array")
    assert run(["--data", str(tmp_path / "text.npy"), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable .npy" in capsys.readouterr().err
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    np.save(tmp_path / "ok.npy", np.zeros((8, 10, 7), np.float32))
    assert run(["--data", str(tmp_path / "ok.npy"), "--out", str(tmp_path / "busy")]) == 2
    assert "holds no VQ tokenizer" in capsys.readouterr().err


def test_cli_on_dataset_dir(tmp_path, chunks, fitted):
    store = pytest.importorskip("ecot_jax.data.store")
    rng = np.random.default_rng(0)
    with store.DatasetWriter(str(tmp_path / "ds"), image_size=8) as w:
        for e in range(20):  # 20 x 100 steps = as many chunks as the fixture: the compiled step is reused
            acts = np.concatenate([rng.normal(0, 0.02, (100, 6)), np.where(np.arange(100) < 50, -1.0, 1.0)[:, None]],
                                  -1).astype(np.float32)
            w.add_episode(np.zeros((100, 8, 8, 3), np.uint8), acts, np.zeros((100, 8), np.float32),
                          instruction="pick up the bowl", task="t0", file_path="f", demo_id=e)
    argv = ["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "out"), "--no-progress"]
    argv += sum((["--set", s] for s in TINY), [])
    assert main_wrapper(vqlib.main)(argv) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["data"]["n_chunks"] == 2000 and m["data"]["stats_source"] == "dataset" and m["gripper_dim"] == 6
    ds = store.open_dataset(str(tmp_path / "ds"))
    assert VQTokenizer.load(str(tmp_path / "out")).stats == ds.stats
