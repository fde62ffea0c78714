"""Trainer: every recipe trains, the model can learn, resume is exact, sharded == single device."""

import json
import os

import numpy as np
import pytest

from conftest import write_synthetic_dataset

FAST = ["model.preset=tiny", "sim.image_size=32", "model.patch=16", "train.batch_size=8", "train.log_every=1",
        "train.warmup_steps=5", "tokenizer.text_vocab=300", "tokenizer.vq_codes=32", "tokenizer.vq_latent=32",
        "tokenizer.vq_hidden=32", "tokenizer.vq_steps=150", "tokenizer.vq_batch=64", "recipe.max_len=128",
        "recipe.buckets=[32, 64, 128]", "recipe.think_min=4", "recipe.think_max=12", "train.tensorboard=false",
        "train.async_checkpoint=false", "data.prefetch=1"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_synthetic_dataset(str(tmp_path_factory.mktemp("synth") / "ds"))


def _cfg(out, extra=()):
    from ecot_jax.config import load_config

    return load_config(overrides=FAST + list(extra) + [f"out={out}"])


def _losses(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [(r["step"], r["loss"]) for r in map(json.loads, f) if "loss" in r]


@pytest.mark.parametrize("recipe", ["vla", "ecot", "pretrain", "cotrain", "dropout", "scaffold", "thinking"])
def test_every_recipe_trains_from_the_cli(recipe, data_dir, tmp_path):
    from ecot_jax.train import main

    out = str(tmp_path / recipe)
    args = ["--recipe", recipe, "--data", data_dir, "--out", out, "--set", "train.steps=4",
            "--set", "recipe.reasoning_steps=2"]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    losses = _losses(out)
    assert losses and all(np.isfinite(l) for _, l in losses)
    expected_steps = 6 if recipe == "pretrain" else 4
    assert losses[-1][0] == expected_steps
    assert os.path.isdir(os.path.join(out, "assets", "text"))
    assert os.path.exists(os.path.join(out, "assets", "stats.json"))
    assert os.path.exists(os.path.join(out, "config.yaml"))
    ck = os.listdir(os.path.join(out, "checkpoints"))
    assert str(expected_steps) in ck


@pytest.mark.parametrize("recipe", ["vla", "ecot"])
def test_model_learns_actions(recipe, data_dir, tmp_path):
    from ecot_jax.train import train

    cfg = _cfg(str(tmp_path / recipe), ["train.steps=300", "train.batch_size=16", "train.learning_rate=3e-3", f"recipe.name={recipe}",
                                        "train.ckpt_every=1000", "train.log_every=10"])
    train(cfg, data_dir=data_dir)
    with open(os.path.join(cfg.out, "metrics.jsonl")) as f:
        recs = [json.loads(l) for l in f]
    best = max(r["action_acc"] for r in recs[-3:])
    assert best >= 0.85, f"action accuracy only reached {best:.3f}"
    assert recs[-1]["loss"] < recs[0]["loss"]


def test_random_crops_with_gradient_accumulation(data_dir, tmp_path):
    """model.crop_scale < 1 draws its crops from the step's key, per micro-batch under
    train.grad_accum; the run trains (finite losses) and resumes on the same trajectory."""
    from ecot_jax.train import train

    extra = ["train.steps=4", "train.ckpt_every=2", "model.crop_scale=0.8", "train.grad_accum=2"]
    full = _cfg(str(tmp_path / "full"), extra)
    train(full, data_dir=data_dir)
    part = _cfg(str(tmp_path / "part"), extra)
    train(part, data_dir=data_dir, stop_after=3)
    train(part, data_dir=data_dir, resume=True)
    a, b = dict(_losses(full.out)), dict(_losses(part.out))
    assert sorted(a) == [1, 2, 3, 4] and all(np.isfinite(v) for v in a.values())
    assert all(abs(a[k] - b[k]) < 1e-6 for k in a)


def test_heldout_metrics_are_logged(data_dir, tmp_path):
    """data.heldout_path: teacher-forced metrics on held-out demonstrations every
    train.eval_every steps and at the end, beside the training metrics of the same step (or
    alone); the same fixed samples each time; a missing held-out dataset is refused first."""
    from ecot_jax.errors import UserError
    from ecot_jax.train import train

    held = write_synthetic_dataset(str(tmp_path / "held"), episodes_per_task=1, seed=1)
    cfg = _cfg(str(tmp_path / "run"), ["train.steps=5", "train.log_every=2", "train.eval_every=3",
                                       "train.eval_samples=12", f"data.heldout_path={held}"])
    summary = train(cfg, data_dir=data_dir)
    with open(os.path.join(cfg.out, "metrics.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    evals = {r["step"]: r for r in recs if "heldout_action_acc_l0" in r}
    assert sorted(evals) == [3, 5]  # every 3 steps and at the end
    assert "loss" not in evals[3] and "loss" in evals[5]  # step 5 also logs its training metrics
    r = evals[5]
    assert r["heldout_action_tokens"] == 16 * 7  # 12 samples, in whole batches of 8
    assert 0.0 <= r["heldout_action_acc_l0"] <= 1.0 and np.isfinite(r["heldout_loss"])
    assert summary["metrics"]["step"] == 5 and "loss" in summary["metrics"]
    bad = _cfg(str(tmp_path / "bad"), ["train.steps=2", f"data.heldout_path={tmp_path / 'nope'}"])
    with pytest.raises(UserError, match="data.heldout_path=.*nope: no dataset there"):
        train(bad, data_dir=data_dir)
    assert not os.path.exists(os.path.join(bad.out, "assets"))  # refused before anything was written


def test_action_accuracy_per_level():
    """action_acc_lK: teacher-forced accuracy of the K-th action token after the marker."""
    import jax.numpy as jnp

    from ecot_jax.recipes import KIND, NUM_ACTION_TOKENS
    from ecot_jax.train import loss_and_metrics

    B, V, n = 3, 16, NUM_ACTION_TOKENS
    L = 4 + n
    kind = np.full((B, L), KIND["prompt"], np.int32)
    kind[:, 3:3 + n] = KIND["action"]
    kind[:, -1] = KIND["eos"]
    tokens = np.random.default_rng(0).integers(0, V, (B, L)).astype(np.int32)
    loss_mask = (kind == KIND["action"]) | (kind == KIND["eos"])
    logits = np.zeros((B, L, V), np.float32)
    for t in range(L - 1):  # logits[:, t] predicts token t + 1
        right = tokens[:, t + 1]
        wrong = (right + 1) % V
        level = t + 1 - 3
        # level 0 always right, level 1 right in row 0 only, the others wrong
        pick = right if level == 0 else np.where(np.arange(B) == 0, right, wrong) if level == 1 else wrong
        logits[np.arange(B), t, pick] = 5.0
    _, m = loss_and_metrics(jnp.asarray(logits), jnp.asarray(tokens), jnp.asarray(loss_mask), jnp.asarray(kind))
    assert float(m["action_acc_l0"]) == pytest.approx(1.0)
    assert float(m["action_acc_l1"]) == pytest.approx(1 / 3)
    assert all(float(m[f"action_acc_l{k}"]) == 0.0 for k in range(2, n))
    assert float(m["action_acc"]) == pytest.approx(np.mean([float(m[f"action_acc_l{k}"]) for k in range(n)]))


def test_resume_gives_the_same_losses(data_dir, tmp_path):
    from ecot_jax.train import train

    extra = ["train.steps=8", "train.ckpt_every=4", "recipe.name=dropout"]
    full = _cfg(str(tmp_path / "full"), extra)
    train(full, data_dir=data_dir)
    part = _cfg(str(tmp_path / "part"), extra)
    first = train(part, data_dir=data_dir, stop_after=5)  # "interrupted" after step 5; last checkpoint at 4
    second = train(part, data_dir=data_dir, resume=True)
    a, b = dict(_losses(full.out)), dict(_losses(part.out))
    assert sorted(a) == sorted(b) == list(range(1, 9))
    for s in a:
        assert abs(a[s] - b[s]) < 1e-6, (s, a[s], b[s])
    # the run's wall time counts both calls: the resume continues from step 4's elapsed time
    with open(os.path.join(part.out, "metrics.jsonl")) as f:
        elapsed = [r["elapsed_s"] for r in map(json.loads, f)]
    assert all(x < y for x, y in zip(elapsed, elapsed[1:])) and elapsed[3] < first["run_wall_time_s"]
    assert second["run_wall_time_s"] > second["wall_time_s"] + elapsed[3] - 1e-6
    assert first["run_wall_time_s"] == pytest.approx(first["wall_time_s"], abs=1e-3)
    # Resuming a finished run trains nothing and reports the run's last metrics.
    again = train(part, data_dir=data_dir, resume=True)
    assert again["final_step"] == 8 and abs(again["metrics"]["loss"] - b[8]) < 1e-9


def test_one_step_schedules():
    """A 1-step stage (train.steps=1, or pretrain's stage of 1) has a valid schedule."""
    from ecot_jax.train import make_optimizer

    for sched in ("cosine", "constant"):
        cfg = _cfg("/tmp/unused", [f"train.schedule={sched}"])
        for steps in (1, 2, 3):
            _, lr = make_optimizer(cfg, steps)
            assert all(np.isfinite(float(lr(i))) for i in range(steps + 1))


def test_bad_inputs_exit_2(tmp_path, capsys):
    from ecot_jax.train import main

    assert main(["--set", "no.such.key=1"]) == 2
    assert "no.such.key" in capsys.readouterr().err
    assert main(["--data", str(tmp_path / "missing"), "--set", "train.steps=1"]) == 2
    assert "missing" in capsys.readouterr().err
    # a directory that is not a (complete) dataset, a file as --out, a directory as --config
    (tmp_path / "empty").mkdir()
    assert main(["--data", str(tmp_path / "empty"), "--out", str(tmp_path / "o1")]) == 2
    assert "no dataset at" in capsys.readouterr().err
    (tmp_path / "partial" / "shards").mkdir(parents=True)
    assert main(["--data", str(tmp_path / "partial"), "--out", str(tmp_path / "o2")]) == 2
    assert "is incomplete" in capsys.readouterr().err
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "info.json").write_text("{not json")
    assert main(["--data", str(tmp_path / "broken"), "--out", str(tmp_path / "o3")]) == 2
    assert "cannot be read" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main(["--out", str(tmp_path / "afile")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["--config", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


SHARDED = r'''
import json, sys
sys.path.insert(0, "tests")
from ecot_jax.config import load_config
from ecot_jax.train import train
from test_train import FAST
data, out, mesh = sys.argv[1], sys.argv[2], sys.argv[3]
d, f = mesh.split("x")
cfg = load_config(overrides=FAST + ["train.steps=3", "recipe.name=ecot", f"out={out}", f"train.mesh.data={d}",
                                    f"train.mesh.fsdp={f}", "train.mesh.shard_threshold=1", "model.dtype=float32"])
train(cfg, data_dir=data)
'''


def test_sharded_training_matches_single_device(data_dir, tmp_path):
    import subprocess, sys

    from conftest import ROOT

    results = {}
    for devices, mesh in ((1, "1x1"), (8, "4x2")):
        out = str(tmp_path / mesh)
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu",
                   PYTHONPATH=ROOT)
        # tokenizers are fitted once into the dataset dir, so both runs share them
        r = subprocess.run([sys.executable, "-c", SHARDED, data_dir, out, mesh], capture_output=True, text=True,
                           timeout=900, env=env, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-4000:]
        results[mesh] = dict(_losses(out))
    for s in results["1x1"]:
        assert abs(results["1x1"][s] - results["4x2"][s]) < 1e-5, (s, results)


def test_user_tokenizers_keep_each_datasets_codes(tmp_path):
    """A user's VQ (tokenizer.vq_path) shared by two datasets: each dataset gets its own codes,
    cached with the dataset, and nothing is written into the user's VQ directory; a user's
    tokenizer.json gets exactly the action codes the config asks for."""
    from ecot_jax.config import load_config
    from ecot_jax.data.store import open_dataset
    from ecot_jax.tokenize.bins import normalize
    from ecot_jax.tokenize.cache import prepare_tokenizers

    a = open_dataset(write_synthetic_dataset(str(tmp_path / "a"), episodes_per_task=1, steps=20, seed=0))
    b = open_dataset(write_synthetic_dataset(str(tmp_path / "b"), episodes_per_task=1, steps=20, seed=1))
    cfg = load_config(overrides=FAST + ["tokenizer.vq_steps=20", f"out={tmp_path / 'run'}"])
    ta = prepare_tokenizers(cfg, a, a.path, str(tmp_path / "run"))  # fits a VQ in a's cache
    user_vq = str(tmp_path / "user_vq")
    import shutil

    shutil.copytree(ta.action_dir, user_vq, ignore=shutil.ignore_patterns("action_codes.npy*"))
    before = sorted(os.listdir(user_vq))
    cfg_u = load_config(overrides=FAST + [f"tokenizer.vq_path={user_vq}", f"out={tmp_path / 'run'}"])
    ua = prepare_tokenizers(cfg_u, a, a.path, str(tmp_path / "run"))
    ub = prepare_tokenizers(cfg_u, b, b.path, str(tmp_path / "run"))
    assert sorted(os.listdir(user_vq)) == before
    for ds, toks in ((a, ua), (b, ub)):
        want = np.asarray(toks.action.encode(normalize(ds.action_chunks(chunk=cfg.data.chunk), ds.stats)))
        np.testing.assert_array_equal(toks.action_codes, want)
    np.testing.assert_array_equal(ua.action_codes, ta.action_codes)
    assert not np.array_equal(ua.action_codes, ub.action_codes)  # b's motions are not a's

    # a user's tokenizer.json: the action codes follow tokenizer.bins, not a default of 256
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers

    user = Tokenizer(models.BPE())
    user.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    user.train_from_iterator(a.texts(), trainers.BpeTrainer(vocab_size=300, show_progress=False))
    text_json = str(tmp_path / "tokenizer.json")
    user.save(text_json)
    cfg_t = load_config(overrides=FAST + ["tokenizer.action=bins", "tokenizer.bins=512",
                                          f"tokenizer.text_path={text_json}", f"out={tmp_path / 'run'}"])
    tt = prepare_tokenizers(cfg_t, a, a.path, str(tmp_path / "run"))
    assert tt.text.num_action_codes == 512 and int(tt.action_codes.max()) < 512


def test_log_line_names_a_stage_without_action_tokens():
    """pretrain's reasoning stage has no action tokens: its log says so rather than an accuracy of 0."""
    from ecot_jax.train import action_summary

    assert action_summary({"action_tokens": 0.0, "action_acc_l0": 0.0, "action_acc": 0.0}) == \
        "no action tokens in this stage"
    assert action_summary({"action_tokens": 112.0, "action_acc_l0": 0.25, "action_acc": 0.5}) == \
        "first action token acc 0.250 (all action tokens 0.500)"
