"""Multi-process training on loopback (jax.distributed, fake CPU devices): same losses as one process."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, write_synthetic_dataset
from test_train import FAST

sys.path.insert(0, os.path.join(ROOT, "tools"))
from launch_local import free_port, launch  # noqa: E402

STEPS = 6


def _train_cmd(data, out, extra=()):
    cmd = [sys.executable, "-m", "ecot_jax.train", "--recipe", "ecot", "--data", data, "--out", out]
    for s in FAST + ["train.steps=%d" % STEPS, "train.ckpt_every=2", "model.dtype=float32", "train.mesh.data=4",
                     "train.mesh.fsdp=1", "train.keep_checkpoints=10"] + list(extra):
        cmd += ["--set", s]
    return cmd


def _losses(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return {r["step"]: r["loss"] for r in map(json.loads, f)}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("mh")
    data = write_synthetic_dataset(str(root / "ds"))
    # Reference: one process with 4 devices (also fits the tokenizers into the dataset dir).
    ref = str(root / "ref")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT)
    r = subprocess.run(_train_cmd(data, ref), capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    return root, data, _losses(ref)


def test_two_processes_match_one(setup):
    root, data, ref = setup
    out = str(root / "two")
    codes = launch(_train_cmd(data, out), n=2, devices_per_process=2, env_extra={"PYTHONPATH": ROOT},
                   timeout=900)
    assert codes == [0, 0]
    got = _losses(out)
    assert sorted(got) == sorted(ref) == list(range(1, STEPS + 1))
    for s in ref:
        assert abs(got[s] - ref[s]) < 1e-5, (s, got[s], ref[s])


def test_kill_one_process_then_resume(setup):
    root, data, ref = setup
    out = str(root / "killed")
    port = free_port()
    procs = []
    for i in range(2):
        env = dict(os.environ, PYTHONPATH=ROOT, ECOT_COORDINATOR=f"127.0.0.1:{port}", ECOT_NUM_PROCESSES="2",
                   ECOT_PROCESS_ID=str(i), JAX_PLATFORMS="cpu", ECOT_CPU_COLLECTIVES="1",
                   XLA_FLAGS="--xla_force_host_platform_device_count=2")
        procs.append(subprocess.Popen(_train_cmd(data, out), env=env, cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
    ck = os.path.join(out, "checkpoints")
    deadline = time.time() + 600
    while time.time() < deadline:
        steps = [int(s) for s in os.listdir(ck) if s.isdigit()] if os.path.isdir(ck) else []
        if steps and max(steps) >= 2:
            break
        if any(p.poll() is not None for p in procs):
            break
        time.sleep(0.05)
    os.killpg(procs[1].pid, signal.SIGKILL)  # one host dies mid-run
    time.sleep(1.0)
    for p in procs:  # its peer would block on the next collective: the cluster restarts the job
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    done_before = max(int(s) for s in os.listdir(ck) if s.isdigit())
    assert done_before < STEPS, "the kill came after the run had finished"
    codes = launch(_train_cmd(data, out) + ["--resume"], n=2, devices_per_process=2,
                   env_extra={"PYTHONPATH": ROOT}, timeout=900)
    assert codes == [0, 0]
    got = _losses(out)
    assert sorted(got) == list(range(1, STEPS + 1))
    for s in ref:
        assert abs(got[s] - ref[s]) < 1e-5, (s, got[s], ref[s])
