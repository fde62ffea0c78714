"""Damaged run directories and bad start-up settings give a clear error (one line at the command
line, exit code 2) or, where an intact checkpoint will do, a warning and a fallback to it; never
a traceback or training on garbage (issue 32): damaged checkpoint steps (evaluation and
--resume fall back to the newest intact step), damaged assets (load_run names the file),
sweep names that would leave their folder, and a coordinator that never answers."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT
from test_train import FAST, _cfg, _losses, data_dir  # noqa: F401 (data_dir: the synthetic dataset fixture)


@pytest.fixture(scope="module")
def trained(data_dir, tmp_path_factory):  # noqa: F811
    """A tiny run with checkpoint steps 2 and 4 (trained once for the module); copy it before
    damaging it (`_copy`)."""
    from ecot_jax.train import train

    out = str(tmp_path_factory.mktemp("trained") / "run")
    train(_cfg(out, ["train.steps=4", "train.ckpt_every=2", "recipe.name=vla"]), data_dir=data_dir)
    return out


def _copy(run: str, tmp_path) -> str:
    dst = str(tmp_path / "run")
    shutil.copytree(run, dst, ignore=shutil.ignore_patterns(".train.lock"))
    return dst


def _files(d: str) -> list[str]:
    return sorted((os.path.join(r, n) for r, _, ns in os.walk(d) for n in ns), key=os.path.getsize)


def _damage_step(run: str, step: int, how: str) -> None:
    """Damage checkpoint `step` of `run`: truncate its largest file by half, empty its directory,
    remove its data files, or cut its OCDBT manifest."""
    d = os.path.join(run, "checkpoints", str(step))
    if how == "truncated":
        big = _files(d)[-1]
        with open(big, "r+b") as f:
            f.truncate(os.path.getsize(big) // 2)
    elif how == "empty":
        shutil.rmtree(d)
        os.mkdir(d)
    elif how == "partly removed":
        shutil.rmtree(os.path.join(d, "default", "d"))
    elif how == "manifest cut":
        m = os.path.join(d, "default", "manifest.ocdbt")
        with open(m, "r+b") as f:
            f.truncate(os.path.getsize(m) // 2)
    else:
        raise ValueError(how)


def _one_error_line(err: str) -> str:
    """The CLI's error: one line "error: ...", and no traceback on stderr."""
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert "Traceback" not in err and len(lines) == 1, err
    return lines[0]


# -- damaged checkpoint steps ------------------------------------------------------------


@pytest.mark.parametrize("how", ["truncated", "empty", "partly removed", "manifest cut"])
def test_evaluation_falls_back_to_the_newest_intact_step(trained, tmp_path, caplog, capfd, how):
    """load_run + the newest step: a damaged step 4 is warned about (its step and reason, one
    line) and step 2 is used; asking for step 4 itself is an error naming it."""
    from ecot_jax.errors import RunError
    from ecot_jax.eval.policy import CheckpointPolicy
    from ecot_jax.runs import intact_checkpoint, load_run, restore_newest_params, restore_params

    run_dir = _copy(trained, tmp_path)
    _damage_step(run_dir, 4, how)
    run = load_run(run_dir)
    with caplog.at_level("WARNING", logger="ecot_jax.runs"):
        step, params = restore_newest_params(run)
    assert step == 2
    ck = os.path.join(run_dir, "checkpoints")
    msgs = [r.getMessage() for r in caplog.records if r.name == "ecot_jax.runs"]
    assert len(msgs) == 1 and msgs[0].startswith(f"checkpoint step 4 in {ck} cannot be restored (")
    assert msgs[0].endswith("): using step 2") and "\n" not in msgs[0]
    np.testing.assert_array_equal(np.asarray(params["lm"]["embed_tokens"]),
                                  np.asarray(restore_params(run, 2)["lm"]["embed_tokens"]))
    with pytest.raises(RunError, match=f"checkpoint step 4 in {ck} cannot be restored") as e:
        restore_params(run, 4)
    assert "\n" not in str(e.value) and "the run's others: 2" in str(e.value)
    # the policy of `rollout --checkpoint RUN` takes step 2; RUN/checkpoints/4 is refused; a
    # parallel evaluation hands its workers step 2
    assert CheckpointPolicy(run_dir).step == 2
    assert intact_checkpoint(run_dir) == os.path.join(ck, "2")
    with pytest.raises(RunError, match=r"--checkpoint .*/checkpoints/4: checkpoint step 4 in .* cannot be restored"):
        CheckpointPolicy(os.path.join(ck, "4"))
    # the damage is found before orbax reads it: no torrent of asyncio tracebacks
    assert "Traceback" not in capfd.readouterr().err
    assert sorted(os.listdir(ck)) == ["2", "4"]  # evaluation moves nothing


def test_a_parallel_evaluation_checks_the_run_without_the_device(trained, tmp_path):
    """intact_checkpoint (a parallel evaluation's parent: it sets how its device is shared only
    later) checks the run and picks the step without starting a JAX backend."""
    run_dir = _copy(trained, tmp_path)
    _damage_step(run_dir, 4, "truncated")
    code = ("import sys; from ecot_jax.runs import intact_checkpoint; from jax._src import xla_bridge; "
            "print(intact_checkpoint(sys.argv[1])); assert not xla_bridge._backends, xla_bridge._backends")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", code, run_dir], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == os.path.join(run_dir, "checkpoints", "2")
    assert "checkpoint step 4 in" in p.stderr and "using step 2" in p.stderr


def test_no_restorable_step_is_one_line_from_the_cli(trained, tmp_path, capsys):
    from ecot_jax.rollout import main as rollout
    from ecot_jax.train import main as train_main

    run_dir = _copy(trained, tmp_path)
    _damage_step(run_dir, 4, "truncated")
    # an explicitly requested step that is damaged: an error naming it, not a fallback
    assert rollout(["--checkpoint", os.path.join(run_dir, "checkpoints", "4"), "--seeds", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "checkpoint step 4 in" in line and "cannot be restored" in line and "the run's others: 2" in line
    _damage_step(run_dir, 2, "empty")
    ck = os.path.join(run_dir, "checkpoints")
    assert rollout(["--checkpoint", run_dir, "--seeds", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: --checkpoint {run_dir}: no checkpoint step in {ck} can be restored (tried step 4: ")
    assert "; step 2: its directory is empty)" in line
    args = ["--resume", "--data", data_dir_of(run_dir), "--out", run_dir, "--set", "recipe.name=vla",
            "--set", "train.steps=4", "--set", "train.ckpt_every=2"] + [a for s in FAST for a in ("--set", s)]
    assert train_main(args) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: --resume {run_dir}: no checkpoint step in {ck} can be restored (tried step 4: ")
    assert line.endswith("to train the run from scratch, or train into another --out")
    assert sorted(os.listdir(ck)) == ["2", "4"]  # a refused resume moves nothing


def data_dir_of(run_dir: str) -> str:
    """The dataset a run trained on (its saved config's data.path)."""
    from ecot_jax.runs import read_run_config

    return read_run_config(run_dir).data.path


def test_resume_continues_from_the_fallback_step(trained, tmp_path, caplog):
    """--resume with a damaged newest step continues from the step before it: the step counter,
    data position and metrics log follow it (the steps after it reproduce the uninterrupted run's
    losses), and the damaged step is set aside, so that its step is saved again."""
    import orbax.checkpoint as ocp

    from ecot_jax.train import train

    run_dir = _copy(trained, tmp_path)
    _damage_step(run_dir, 4, "truncated")
    cfg = _cfg(run_dir, ["train.steps=4", "train.ckpt_every=2", "recipe.name=vla"])
    with caplog.at_level("WARNING", logger="ecot_jax.runs"):
        summary = train(cfg, data_dir=data_dir_of(run_dir), resume=True)
    ck = os.path.join(run_dir, "checkpoints")
    msgs = [r.getMessage() for r in caplog.records if "cannot be restored" in r.getMessage()]
    assert len(msgs) == 1 and msgs[0].startswith(f"checkpoint step 4 in {ck} cannot be restored (")
    assert msgs[0].endswith(f"): using step 2; the damaged step is kept as {ck}/.damaged-4")
    assert summary["final_step"] == 4
    assert sorted(os.listdir(ck)) == [".damaged-4", "2", "4"]
    def size(d):
        return sum(os.path.getsize(f) for f in _files(os.path.join(ck, d)))

    assert size(".damaged-4") < 0.9 * size("4")  # the truncated files set aside, a whole step written again
    state = ocp.CheckpointManager(ck).restore(4)  # step 4 saved again, intact
    assert int(state["step"]) == 4
    before, after = dict(_losses(trained)), _losses(run_dir)
    assert [s for s, _ in after] == [1, 2, 3, 4]  # steps 3 and 4 logged once, by the resumed run
    for s, loss in after:
        assert abs(loss - before[s]) < 1e-6, (s, loss, before[s])


# -- damaged assets ----------------------------------------------------------------------


def _edit_json(path, fn):
    with open(path) as f:
        d = json.load(f)
    fn(d)
    with open(path, "w") as f:
        json.dump(d, f)


DAMAGED_ASSETS = {
    "garbled stats": ("stats.json", lambda a: open(os.path.join(a, "stats.json"), "w").write('{"action": {"q01": [1,'),
                      "stats.json cannot be read (not valid JSON"),
    "NaN in stats": ("stats.json", lambda a: _edit_json(os.path.join(a, "stats.json"),
                                                         lambda d: d["action"]["q99"].__setitem__(2, float("nan"))),
                     '["action"]["q99"][2]: is nan; expected a finite number'),
    "stats of another shape": ("stats.json", lambda a: _edit_json(os.path.join(a, "stats.json"),
                                                                  lambda d: d["action"].__setitem__("q01", [0, 0])),
                               '["action"]["q01"]: expected a list of 7 numbers, got 2 values'),
    "stats without actions": ("stats.json", lambda a: open(os.path.join(a, "stats.json"), "w").write("[1, 2]"),
                              "expected an object with 'action' and 'proprio' statistics, got a list"),
    "garbled run spec": ("run_spec.yaml", lambda a: open(os.path.join(a, "run_spec.yaml"), "w").write("image_size: [3\n"),
                         "run_spec.yaml cannot be read (not valid YAML"),
    "run spec of another run": ("run_spec.yaml", lambda a: open(os.path.join(a, "run_spec.yaml"), "w").write(
        open(os.path.join(a, "run_spec.yaml")).read().replace("text_vocab:", "text_vocab: 7\nold_text_vocab:")),
        "run_spec.yaml cannot be read"),
    "garbled config": ("config.yaml", lambda a: open(os.path.join(a, "config.yaml"), "w").write("model: {width: 6\n"),
                       "config.yaml cannot be read (not valid YAML"),
    "config of another structure": ("config.yaml", lambda a: open(os.path.join(a, "config.yaml"), "w").write("- a\n"),
                                    "config.yaml cannot be read (Config YAML must be a mapping"),
    "missing tokenizer file": ("text/tokenizer.json", lambda a: os.remove(os.path.join(a, "text", "tokenizer.json")),
                               "text/tokenizer.json is missing"),
    "garbled tokenizer": ("text", lambda a: open(os.path.join(a, "text", "tokenizer.json"), "w").write("{no"),
                          "is not a valid Hugging Face tokenizer.json"),
    "damaged action tokenizer": ("vq", lambda a: shutil.rmtree(os.path.join(a, "vq", "params", "d")),
                                 "the run's action tokenizer"),
}


@pytest.mark.parametrize("kind", list(DAMAGED_ASSETS))
def test_damaged_assets_are_named(trained, tmp_path, kind):
    from ecot_jax.errors import RunError
    from ecot_jax.runs import load_run

    name, damage, needle = DAMAGED_ASSETS[kind]
    run_dir = _copy(trained, tmp_path)
    damage(os.path.join(run_dir, "assets"))
    with pytest.raises(RunError) as e:
        load_run(run_dir)
    msg = str(e.value)
    assert "\n" not in msg and os.path.join(run_dir, "assets", name) in msg and needle in msg, msg


def test_damaged_assets_from_the_cli(trained, tmp_path, capsys):
    """rollout --checkpoint and train --resume on a run with garbled assets: one line, exit 2."""
    from ecot_jax.errors import RunError
    from ecot_jax.rollout import main as rollout
    from ecot_jax.runs import check_resume_config

    run_dir = _copy(trained, tmp_path)
    assets = os.path.join(run_dir, "assets")
    DAMAGED_ASSETS["garbled stats"][1](assets)
    assert rollout(["--checkpoint", run_dir, "--seeds", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: --checkpoint {run_dir}: {assets}/stats.json cannot be read (not valid JSON")
    DAMAGED_ASSETS["garbled config"][1](assets)
    assert rollout(["--checkpoint", run_dir, "--seeds", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: --checkpoint {run_dir}: {assets}/config.yaml cannot be read (not valid YAML")
    # --resume compares with the saved config: a garbled one is an error, not "not checked"
    with pytest.raises(RunError, match="config.yaml cannot be read .*restore it, or delete it"):
        check_resume_config(run_dir, _cfg(run_dir))


# -- names that become paths -------------------------------------------------------------


@pytest.mark.parametrize("text, needle", [
    ("name: ../../x\nruns: [{recipe: vla}]\n", "name '../../x' is not a plain directory name inside runs/sweeps/"),
    ("name: /tmp/abs\nruns: [{recipe: vla}]\n", "name '/tmp/abs' is not a plain directory name"),
    ("name: a/b\nruns: [{recipe: vla}]\n", "name 'a/b' is not a plain directory name"),
    ("runs: [{name: ../up, recipe: vla}]\n", "run name '../up' is not a plain directory name inside OUT/runs/"),
    ("runs: [{name: /abs, recipe: vla}]\n", "run name '/abs' is not a plain directory name"),
    ("grid: {recipe: [vla], name: [x/y]}\n", "run name 'x/y' is not a plain directory name"),
])
def test_sweep_names_stay_inside_their_folder(tmp_path, capsys, text, needle):
    from ecot_jax.sweep import main

    p = tmp_path / "exp.yaml"
    p.write_text(text)
    assert main([str(p), "--dry-run"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert needle in line and "use letters, digits" in line
    assert not os.path.exists(os.path.join(ROOT, "runs", "sweeps", "a"))


# -- multi-process start -----------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_coordinator_is_one_line_in_time(capsys):
    from ecot_jax.errors import UserError
    from ecot_jax.parallel import maybe_initialize_distributed
    from ecot_jax.train import main

    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(UserError, match=rf"cannot reach the coordinator 127.0.0.1:{port} within 1 s \(process 1 of 2"):
        maybe_initialize_distributed(f"127.0.0.1:{port}", 2, 1, init_timeout=1)
    assert time.monotonic() - t0 < 5
    assert main(["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
                 "--init-timeout", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: cannot reach the coordinator 127.0.0.1:{port} within 1 s (process 1 of 2")
    assert line.endswith("start process 0 first, check the address, or raise --init-timeout")


@pytest.mark.parametrize("argv, needle", [
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "1"], "must be HOST:PORT"),
    (["--coordinator", "127.0.0.1:http", "--num-processes", "2", "--process-id", "1"],
     "the port 'http' must be a number in 1..65535"),
    (["--coordinator", "127.0.0.1:70000", "--num-processes", "2", "--process-id", "1"], "in 1..65535"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "--process-id 2 must lie in 0..1"),
    (["--process-id", "1"], "--process-id 1 needs --num-processes"),
    (["--num-processes", "2"], "needs --coordinator, --num-processes and --process-id"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "0", "--init-timeout", "0"],
     "--init-timeout 0.0 must be a positive number of seconds"),
])
def test_bad_multi_process_flags_are_named(capsys, argv, needle):
    from ecot_jax.train import main

    assert main(argv) == 2
    assert needle in _one_error_line(capsys.readouterr().err)


def test_coordinator_without_its_processes_stops_in_time():
    """Process 0 whose other processes never come: one line and exit 2 after --init-timeout
    (jax.distributed alone aborts after its own 5 minutes with a C++ stack trace)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "ecot_jax.train", "--coordinator", f"127.0.0.1:{port}",
                        "--num-processes", "2", "--process-id", "0", "--init-timeout", "2"],
                       capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    line = _one_error_line(p.stderr)
    assert line.startswith(f"error: the other processes did not all connect to the coordinator 127.0.0.1:{port} "
                           f"within 2 s (process 0 of 2)")
    assert "Check failure" not in p.stderr and time.monotonic() - t0 < 60
