"""The run directory (ecot_jax.runs): the resume check and its policy per key, one trainer per
run, the metrics log cut back on a resume, and restoring a run's parameters alone."""

import json
import os

import numpy as np
import pytest

from conftest import write_synthetic_dataset
from test_train import _cfg, data_dir  # noqa: F401 (data_dir: the synthetic dataset fixture)


def test_refused_or_mismatched_resume_leaves_the_run_intact(data_dir, tmp_path, caplog):
    """A run that is refused (no --resume, or --resume with another model/recipe/data) changes
    nothing in OUT; changed optimisation settings resume with a warning."""
    from ecot_jax.errors import UserError
    from ecot_jax.runs import ConfigMismatch, check_resume_config
    from ecot_jax.train import train

    cfg = _cfg(str(tmp_path / "run"), ["train.steps=2", "recipe.name=vla"])
    train(cfg, data_dir=data_dir)
    files = {}
    for root, _, names in os.walk(cfg.out):
        for n in names:
            path = os.path.join(root, n)
            files[path] = open(path, "rb").read()
    with pytest.raises(UserError, match="already holds step 2"):
        train(_cfg(cfg.out, ["train.steps=2", "recipe.name=ecot"]), data_dir=data_dir)
    with pytest.raises(ConfigMismatch, match=r"model.width: 64 in the run, 128 now"):
        train(_cfg(cfg.out, ["train.steps=2", "model.width=128"]), data_dir=data_dir, resume=True)
    with pytest.raises(ConfigMismatch, match=r"recipe.name: 'vla' in the run, 'ecot' now"):
        train(_cfg(cfg.out, ["train.steps=2", "recipe.name=ecot"]), data_dir=data_dir, resume=True)
    with pytest.raises(ConfigMismatch, match="data.path"):
        other = write_synthetic_dataset(str(tmp_path / "other"), seed=1)
        train(_cfg(cfg.out, ["train.steps=2"]), data_dir=other, resume=True)
    after = {}
    for root, _, names in os.walk(cfg.out):
        for n in names:
            path = os.path.join(root, n)
            after[path] = open(path, "rb").read()
    assert after == files
    saved = _cfg(cfg.out, ["train.steps=2", f"data.path={os.path.abspath(data_dir)}"])
    with caplog.at_level("WARNING", logger="ecot_jax.train"):
        check_resume_config(cfg.out, saved.replace(train=__import__("dataclasses").replace(saved.train, steps=5)))
    assert "train.steps 2 -> 5" in caplog.text
    with pytest.raises(ConfigMismatch, match="train.steps"):
        check_resume_config(cfg.out, saved.replace(train=__import__("dataclasses").replace(saved.train, steps=5)),
                            strict=True)


def test_a_second_trainer_on_one_run_is_refused(data_dir, tmp_path):
    from ecot_jax.errors import UserError
    from ecot_jax.runs import lock_run as _lock_run
    from ecot_jax.train import train

    out = tmp_path / "run"
    out.mkdir()
    held = _lock_run(str(out))  # another process training into OUT
    try:
        with pytest.raises(UserError, match="being trained by another process"):
            train(_cfg(str(out), ["train.steps=2"]), data_dir=data_dir, resume=True)
    finally:
        held.close()


def _tb_events(logdir):
    """(step, scalar tag or 'session_start') of every event in a run's TensorBoard files."""
    import glob
    import struct

    from tensorboardX.proto.event_pb2 import Event

    out = []
    for path in sorted(glob.glob(os.path.join(logdir, "events.out.tfevents.*"))):
        data = open(path, "rb").read()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            if ev.HasField("session_log"):
                out.append((ev.step, "session_start"))
            out += [(ev.step, v.tag) for v in ev.summary.value]
    return out


def test_resume_purges_tensorboard_events_after_the_checkpoint(tmp_path):
    """A resumed run's TensorBoard files tell TensorBoard to hide what the earlier run logged
    after the checkpoint (metrics.jsonl is cut back the same way)."""
    from ecot_jax.config import load_config
    from ecot_jax.runs import MetricsLog

    cfg = load_config(overrides=["train.tensorboard=true"])
    log1 = MetricsLog(str(tmp_path), cfg, resume_step=0, enabled=True)
    for step in (10, 20, 30):
        log1.write({"step": step, "loss": 1.0 / step})
    log1.close()
    first = _tb_events(str(tmp_path / "tb"))
    assert [s for s, t in first if t == "train/loss"] == [10, 20, 30]
    assert not any(t == "session_start" for _, t in first)
    log2 = MetricsLog(str(tmp_path), cfg, resume_step=20, enabled=True)  # resumed from checkpoint 20
    log2.write({"step": 30, "loss": 0.5})
    log2.close()
    events = _tb_events(str(tmp_path / "tb"))
    assert (21, "session_start") in events  # TensorBoard purges steps >= 21 of the earlier files
    with open(tmp_path / "metrics.jsonl") as f:
        assert [json.loads(line)["step"] for line in f] == [10, 20, 30]


def test_resume_policy_is_field_metadata():
    """Each config key's resume policy is its field's (or its section's) metadata."""
    from ecot_jax.config import key_specs, resume_policy

    assert resume_policy("train.log_every") == "free" and resume_policy("sim.max_steps") == "free"
    assert resume_policy("train.learning_rate") == "warn" and resume_policy("data.group_by_length") == "warn"
    assert resume_policy("model.width") == "refuse" and resume_policy("tokenizer.vq_codes") == "refuse"
    assert resume_policy("train.mesh.fsdp") == "free"  # the device layout, under a warn section
    specs = key_specs()
    assert specs["train.steps"]["ge"] == 1 and specs["sim.split"]["choices"] == ("standard", "perturb", "perturb_distractors")


def test_restore_params_reads_the_parameters_alone(data_dir, tmp_path):  # noqa: F811
    """load_run + restore_params: the run's spec (image size, vocabulary, model) and its
    parameters, without the optimiser's state, equal to what training saved."""
    import jax
    import orbax.checkpoint as ocp

    from ecot_jax.runs import checkpoint_steps, load_run, restore_params
    from ecot_jax.train import train

    cfg = _cfg(str(tmp_path / "run"), ["train.steps=2", "train.ckpt_every=2"])
    train(cfg, data_dir=data_dir)
    run = load_run(cfg.out)
    assert checkpoint_steps(cfg.out) == [2]
    assert run.spec.image_size == 32 and run.spec.vocab_size % 128 == 0 and run.spec.model.patch == 16
    params = restore_params(run, 2)
    full = ocp.CheckpointManager(os.path.join(cfg.out, "checkpoints")).restore(2)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(full["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
