"""Rollout harness: expert through the harness = expert alone, noop = 0, determinism, reasoning parses."""

import dataclasses
import json
import os

import numpy as np
import pytest

from conftest import write_synthetic_dataset
from test_train import FAST

SCENE_TASKS = ["kitchen_stove/turn_on_the_stove", "kitchen_stove/put_the_moka_pot_on_the_stove"]


def _cfg(extra=()):
    from ecot_jax.config import load_config

    return load_config(overrides=["sim.suite=core", "sim.image_size=32", "eval.seeds=2", "eval.split=standard",
                                  "eval.tasks=[" + ", ".join(SCENE_TASKS) + "]"] + list(extra))


def _direct_expert_successes(cfg):
    """An independent loop: reset, settle, expert every step, latched success."""
    import jax

    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert

    scene = SCENE_TASKS[0].split("/")[0]
    env = make_env("core", scene, cfg.sim)
    names = [t.name for t in env.tasks]
    tix = np.repeat([names.index(t) for t in SCENE_TASKS], cfg.eval.seeds).astype(np.int32)
    seeds = np.tile(np.arange(cfg.eval.seeds), len(SCENE_TASKS)).astype(np.int32)
    state = env.settle(env.reset(tix, seeds, "standard"))
    expert = make_expert(env, noise=0.0)
    es = expert.init(state)
    ok = np.zeros(len(tix), bool)
    key = jax.random.PRNGKey(0)
    for _ in range(cfg.sim.max_steps):
        key, k = jax.random.split(key)
        es, a, _ = expert.act(es, state, k)
        state = env.step(state, a)
        ok |= np.asarray(env.success(state))
        if ok.all():
            break
    out = {}
    for t, s in zip(tix, ok):
        out.setdefault(names[t], 0)
        out[names[t]] += int(s)
    return out


def test_expert_through_harness_matches_expert_alone(tmp_path):
    from ecot_jax.rollout import evaluate

    cfg = _cfg()
    res = evaluate(cfg.replace(eval=dataclasses.replace(cfg.eval, video=1)), policy_kind="expert", out=str(tmp_path),
                   progress=False)
    direct = _direct_expert_successes(cfg)
    got = {t: r["successes"] for t, r in res["splits"]["standard"]["tasks"].items()}
    assert got == direct
    assert sum(got.values()) > 0  # the expert solves these tasks
    assert os.path.exists(tmp_path / "results.json") and os.path.exists(tmp_path / "results.md")
    assert len(os.listdir(tmp_path / "videos")) == 1  # the expert's episodes can be watched too


def test_expert_chunk_without_a_tokenizer_is_the_expert(tmp_path):
    """The expert's plan of 10 actions on a copy of the state, run open loop, is the closed-loop
    expert (the simulator is deterministic and the copy is the state): the same successes as
    the expert, and the results say which action tokenizer the ceiling is for (none here)."""
    from ecot_jax.rollout import evaluate

    cfg = _cfg()
    chunked = evaluate(cfg, policy_kind="expert-chunk", out=str(tmp_path / "c"), progress=False)
    expert = evaluate(cfg, policy_kind="expert", out=str(tmp_path / "e"), progress=False)
    assert chunked["splits"]["standard"]["tasks"] == expert["splits"]["standard"]["tasks"]
    assert chunked["splits"]["standard"]["mean"] > 0
    assert chunked["action_tokenizer"].startswith("raw actions") and chunked["policy"] == "expert-chunk"
    assert chunked["timing"]["actions_per_decision"] == 10 and chunked["timing"]["control_hz_batch1"] is None


def test_noop_scores_zero(tmp_path):
    from ecot_jax.rollout import evaluate

    res = evaluate(_cfg(["sim.max_steps=30"]), policy_kind="noop", out=str(tmp_path), progress=False)
    s = res["splits"]["standard"]
    assert s["mean"] == 0.0 and s["episodes"] == 2 * len(SCENE_TASKS)
    with open(tmp_path / "results.json") as f:
        on_disk = json.load(f)
    assert on_disk["splits"]["standard"]["tasks"][SCENE_TASKS[0]] == {"successes": 0, "trials": 2}
    # every policy reports the same timing block and says what it was (no checkpoint, no mode)
    t = on_disk["timing"]
    for k in ("decisions_per_s_batched", "control_hz_batched", "control_hz_batch1", "decision_hz_batch1",
              "generated_tokens_per_decision", "wall_time_s", "first_calls_s"):
        assert k in t, k
    assert t["control_hz_batched"] == pytest.approx(10 * t["decisions_per_s_batched"])
    assert on_disk["checkpoint"] is None and on_disk["mode"] is None and on_disk["seeds"] == 2
    assert "policy noop; seeds 0..1" in (tmp_path / "results.md").read_text()


@pytest.fixture(scope="module")
def ecot_ckpt(tmp_path_factory):
    from ecot_jax.config import load_config
    from ecot_jax.train import train

    root = tmp_path_factory.mktemp("ro")
    data = write_synthetic_dataset(str(root / "ds"))
    # max_len large enough for the whole reasoning string (the model must see it to produce it)
    cfg = load_config(overrides=FAST + ["recipe.max_len=384", "recipe.buckets=[64, 128, 256, 384]",
                                        "train.steps=150", "train.learning_rate=3e-3", "recipe.name=ecot",
                                        "train.log_every=50", "train.ckpt_every=150", f"out={root / 'run'}"])
    train(cfg, data_dir=data)
    return str(root / "run"), data


def test_reasoning_mode_generates_parsable_reasoning(ecot_ckpt):
    import jax

    from ecot_jax.data import schema
    from ecot_jax.data.store import open_dataset
    from ecot_jax.eval.policy import CheckpointPolicy

    run, data = ecot_ckpt
    ds = open_dataset(data)
    pol = CheckpointPolicy(run, mode="reason", max_new_tokens=384)
    idx = [0, 40, 80, 120]
    imgs = np.stack([ds.step(i)["image"] for i in idx])
    out = pol(imgs, [ds.step(i)["instruction"] for i in idx], jax.random.PRNGKey(0))
    assert out.actions.shape == (4, 10, 7) and np.all(np.abs(out.actions) <= 1)
    texts = pol.texts(out.info["generated"], out.info["tokens"])
    parsed = 0
    for t in texts:
        reasoning = t.split("ACTION:")[0].strip()
        try:
            schema.parse(reasoning)
            parsed += 1
        except ValueError:
            pass
    assert parsed >= 3, texts


def test_speculative_policy_matches_plain(ecot_ckpt):
    """eval.speculate: a decision drafted from the env's previous one decodes the same tokens
    and actions as the plain policy, in fewer verify passes than tokens; a first decision (or
    one after reset_history) runs the plain loop."""
    import jax

    from ecot_jax.data.store import open_dataset
    from ecot_jax.eval.policy import CheckpointPolicy

    run, data = ecot_ckpt
    ds = open_dataset(data)
    plain = CheckpointPolicy(run, mode="reason", max_new_tokens=384)
    spec = CheckpointPolicy(run, mode="reason", max_new_tokens=384, speculate=4)
    assert CheckpointPolicy(run, mode="direct", speculate=4).speculate == 0  # reasoning only
    instr = [ds.step(i)["instruction"] for i in (0, 40)]
    for idx in ([0, 40], [1, 41]):  # consecutive steps of the same episodes
        imgs = np.stack([ds.step(i)["image"] for i in idx])
        a, b = (p(imgs, instr, jax.random.PRNGKey(0)) for p in (plain, spec))
        np.testing.assert_array_equal(np.asarray(a.info["generated"]), np.asarray(b.info["generated"]))
        np.testing.assert_array_equal(a.actions, b.actions)
    assert 0 < b.info["verify_steps"] < int(np.max(b.info["tokens"])) - 1
    spec.reset_history()
    assert spec(imgs, instr, jax.random.PRNGKey(0)).info["verify_steps"] == 0


def test_checkpoint_path_may_name_a_step(ecot_ckpt):
    from ecot_jax.errors import UserError
    from ecot_jax.eval.policy import CheckpointPolicy

    run, _ = ecot_ckpt
    assert CheckpointPolicy(os.path.join(run, "checkpoints", "150"), mode="direct").step == 150
    with pytest.raises(UserError, match="no step 7 in .*; steps there: 150"):
        CheckpointPolicy(os.path.join(run, "checkpoints", "7"), mode="direct")
    with pytest.raises(UserError, match="'latest' is not a checkpoint step"):
        CheckpointPolicy(os.path.join(run, "checkpoints", "latest"), mode="direct")


def test_checkpoint_rollout_is_deterministic(ecot_ckpt, tmp_path):
    from ecot_jax.rollout import evaluate

    run, _ = ecot_ckpt
    cfg = _cfg(["sim.max_steps=20", "eval.mode=direct"])
    with_video = cfg.replace(eval=dataclasses.replace(cfg.eval, video=1))
    a = evaluate(with_video, policy_kind="checkpoint", checkpoint=run, out=str(tmp_path / "a"), progress=False)
    b = evaluate(cfg, policy_kind="checkpoint", checkpoint=run, out=str(tmp_path / "b"), progress=False)
    assert a["splits"] == b["splits"]
    gifs = os.listdir(tmp_path / "a" / "videos")
    assert len(gifs) == 1 and gifs[0].endswith(".gif")
    from PIL import Image

    with Image.open(tmp_path / "a" / "videos" / gifs[0]) as gif:  # decisions at steps 0 and 10, then the end
        assert gif.n_frames == 3 and gif.info["duration"] == 500
    assert a["timing"]["decision_hz_batch1"] > 0 and a["timing"]["generated_tokens_per_decision"] == 7
    # batch-1 timing decides on the first rendered image (saved), and can be measured again later,
    # alone on the device: what a shared-device sweep does once its trainings are done
    from ecot_jax.eval.report import load_sample as _load_sample
    from ecot_jax.rollout import add_batch1_timing

    image, instruction = _load_sample(str(tmp_path / "b"))
    assert image.shape == (1, 32, 32, 3) and image.dtype == np.uint8 and image.any()
    assert instruction in {"turn on the stove", "put the moka pot on the stove"}
    assert b["timing"]["generated_tokens_batch1"] == 7
    again = add_batch1_timing(str(tmp_path / "b"), cfg)
    assert again["splits"] == b["splits"] and again["timing"]["decision_hz_batch1"] > 0
    assert again["timing"]["batch1_timing_s"] > 0
    # where the time went: restoring the policy, then each scene (its compilation and episodes)
    assert b["timing"]["setup_s"] > 0 and list(b["timing"]["scene_s"]) == ["kitchen_stove"]
    assert "- scene_s: kitchen_stove " in (tmp_path / "b" / "results.md").read_text()
    # of which the time until its first decision (building the scene, compiling, reset, settle)
    ready, total = b["timing"]["scene_ready_s"]["kitchen_stove"], b["timing"]["scene_s"]["kitchen_stove"]
    assert 0 < ready < total
    with open(tmp_path / "b" / "results.json") as f:
        assert json.load(f)["timing"]["batch1_timing_s"] == again["timing"]["batch1_timing_s"]
    # --resume after a finished evaluation: nothing runs again, its results stay as they are
    from ecot_jax.errors import UserError

    before = (tmp_path / "b" / "results.json").read_text()
    c = evaluate(cfg, policy_kind="checkpoint", checkpoint=run, out=str(tmp_path / "b"), progress=False,
                 batch1_timing=False, resume=True)
    assert c == json.loads(before) and (tmp_path / "b" / "results.json").read_text() == before
    assert c["splits"] == b["splits"] and c["timing"]["episodes"] == 4 and "resumed_episodes" not in c["timing"]
    # ... and a journal of other settings is not resumed
    with pytest.raises(UserError, match="other settings .*seeds: 2 there, 3 now"):
        evaluate(_cfg(["sim.max_steps=20", "eval.mode=direct", "eval.seeds=3"]), policy_kind="checkpoint",
                 checkpoint=run, out=str(tmp_path / "b"), progress=False, resume=True)


def test_expert_chunk_through_a_runs_tokenizer(ecot_ckpt, tmp_path, capsys):
    """`--policy expert-chunk --checkpoint RUN` passes the expert's plans through that run's VQ
    (its results name it and land beside the run's own evaluation); --data is for
    expert-chunk only, and not beside --checkpoint."""
    from ecot_jax.rollout import main

    run, data = ecot_ckpt
    args = ["--tasks", SCENE_TASKS[0], "--seeds", "1", "--set", "sim.max_steps=20"]
    assert main(["--policy", "expert-chunk", "--checkpoint", run] + args) == 0
    with open(os.path.join(run, "eval_expert_chunk", "results.json")) as f:
        res = json.load(f)
    assert res["policy"] == "expert-chunk" and res["action_tokenizer"].startswith("vq (7 levels x 32 codes, chunk 10)")
    assert res["checkpoint"] == run and res["splits"]["standard"]["episodes"] == 1
    capsys.readouterr()
    assert main(["--policy", "checkpoint", "--data", data] + args) == 2
    assert "--data is for --policy expert-chunk" in capsys.readouterr().err
    assert main(["--policy", "expert-chunk", "--data", data, "--checkpoint", run] + args) == 2
    assert "not both" in capsys.readouterr().err


def test_learning_curve_of_a_run(ecot_ckpt, tmp_path):
    """tools/learning_curve.py: every kept checkpoint's held-out teacher-forced accuracy (the
    first action token's among them) and success, in curve.json / .md / .png."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools"))
    from learning_curve import learning_curve

    run, data = ecot_ckpt
    out = str(tmp_path / "curve")
    curve = learning_curve(run, heldout=data, seeds=1, tasks=[SCENE_TASKS[0]], mode="direct", samples=32, out=out,
                           progress=False, overrides=["sim.max_steps=20"])
    (rec,) = curve["records"]  # the run keeps one checkpoint, at step 150
    assert rec["step"] == 150 and rec["teacher_forced_on"] == "heldout"
    assert 0.0 <= rec["tf_action_acc_l0"] <= 1.0 and rec["tf_action_tokens"] == 32 * 7
    assert rec["episodes"] == {"standard": 1} and 0.0 <= rec["success"]["standard"] <= 1.0
    for f in ("curve.json", "curve.md", "curve.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    assert "| 150 | main |" in open(os.path.join(out, "curve.md")).read()
    # the training run logged the same metrics as it went (train batches): they are in the curve
    assert curve["logged"] and all("action_acc_l0" in r for r in curve["logged"])


def test_resume_skips_recorded_waves(tmp_path):
    """An interrupted evaluation resumes from its journal: the recorded waves keep their results
    (here a made-up success that a no-op policy cannot score) and are not run again; a torn last
    line (an interruption mid-write) is dropped and its wave runs."""
    from ecot_jax.errors import UserError
    from ecot_jax.eval.journal import JOURNAL_FILE, WaveJournal, journal_key as _journal_key
    from ecot_jax.rollout import evaluate

    cfg = _cfg(["sim.max_steps=10", "eval.batch=2"])  # two waves: one per task, seeds 0 and 1
    key = _journal_key(cfg, {"suite": "core", "policy": "noop", "checkpoint": None, "step": None, "mode": None},
                       set(SCENE_TASKS))
    journal = tmp_path / JOURNAL_FILE
    journal.write_text(json.dumps({"key": key}) + "\n"
                       + json.dumps({"split": "standard", "scene": "kitchen_stove", "w0": 0, "success": [True, False]})
                       + "\n" + '{"split": "standard", "scene": "kitchen_stove", "w0": 2, "succ')
    res = evaluate(cfg, policy_kind="noop", out=str(tmp_path), progress=False, batch1_timing=False, resume=True)
    tasks = res["splits"]["standard"]["tasks"]
    assert tasks[SCENE_TASKS[0]] == {"successes": 1, "trials": 2}  # from the journal
    assert tasks[SCENE_TASKS[1]] == {"successes": 0, "trials": 2}  # run now
    assert res["timing"]["resumed_episodes"] == 2 and res["timing"]["episodes"] == 2
    lines = [json.loads(ln) for ln in journal.read_text().splitlines()]
    assert lines[0] == {"key": key} and [(r["w0"], r["success"]) for r in lines[1:-1]] == [(0, [True, False]),
                                                                                         (2, [False, False])]
    assert lines[-1] == {"finished": ["standard"]}
    # resuming the finished evaluation reruns nothing and leaves its results as they are
    results = (tmp_path / "results.json").read_text()
    again = evaluate(cfg, policy_kind="noop", out=str(tmp_path), progress=False, batch1_timing=False, resume=True)
    assert again == json.loads(results) and (tmp_path / "results.json").read_text() == results
    # more splits: the recorded split's waves are kept and only the new split's run
    two = evaluate(cfg.replace(eval=dataclasses.replace(cfg.eval, split="standard,perturb")), policy_kind="noop",
                   out=str(tmp_path), progress=False, batch1_timing=False, resume=True)
    assert list(two["splits"]) == ["standard", "perturb"] and two["splits"]["standard"] == res["splits"]["standard"]
    assert two["timing"]["resumed_episodes"] == 4 and two["timing"]["episodes"] == 4
    assert two["splits"]["perturb"]["episodes"] == 4
    # the sweep's "auto": a journal of other settings starts over instead of being refused
    other = dict(key, seeds=3)
    auto = WaveJournal(str(tmp_path), other, resume="auto")
    auto.close()
    assert auto.done == {} and journal.read_text() == json.dumps({"key": other}) + "\n"
    with pytest.raises(UserError, match="seeds: 3 there, 2 now"):
        WaveJournal(str(tmp_path), key, resume=True)
    wave = json.dumps({"split": "standard", "scene": "kitchen_stove", "w0": 0, "success": [True, True]})
    journal.write_text("\n".join([json.dumps({"key": key}), wave, "{torn", wave]) + "\n")
    auto = WaveJournal(str(tmp_path), key, resume="auto")  # a corrupt middle line: start over
    auto.close()
    assert auto.done == {} and journal.read_text() == json.dumps({"key": key}) + "\n"
    # without --resume the journal starts again; a journal that is not one is refused
    fresh = WaveJournal(str(tmp_path), key, resume=False)
    fresh.close()
    assert fresh.done == {} and journal.read_text() == json.dumps({"key": key}) + "\n"
    journal.write_text("not json\n")
    with pytest.raises(UserError, match="not an evaluation journal"):
        evaluate(cfg, policy_kind="noop", out=str(tmp_path), progress=False, batch1_timing=False, resume=True)


def test_warm_policy_compiles_what_the_waves_need(ecot_ckpt):
    """A parallel evaluation's parent compiles its workers' decoder programs ahead of them:
    every (batch, prefix) shape the waves call is compiled once, and the waves then compile
    nothing more."""
    import jax

    from ecot_jax.eval.harness import wave_instructions
    from ecot_jax.eval.policy import CheckpointPolicy, warm_policy
    from ecot_jax.sim.tasks import get_suite

    suite = get_suite("core")
    whole = wave_instructions(suite, SCENE_TASKS, 3)
    assert whole == [["turn on the stove"] * 3 + ["put the moka pot on the stove"] * 3]
    waves = wave_instructions(suite, SCENE_TASKS, 3, batch=5)
    assert [len(w) for w in waves] == [5, 1]
    pol = CheckpointPolicy(ecot_ckpt[0], mode="direct")
    shapes = warm_policy(pol, whole + waves)
    assert sorted(shapes) == sorted({pol.call_shape(w) for w in whole + waves})
    assert {b for b, _ in shapes} == {6, 1}  # batches round up to 2^k or 1.5 * 2^k: 6 and 5 share one
    n = pol.decoder.compiled_count()
    img = np.full((1, pol.image_size, pol.image_size, 3), 90, np.uint8)
    for w in whole + waves:
        pol(np.repeat(img, len(w), axis=0), w, jax.random.PRNGKey(1))
    assert pol.decoder.compiled_count() == n


def test_parallel_checkpoint_rollout_prewarms_the_workers_policy(ecot_ckpt, tmp_path, monkeypatch):
    """Two workers evaluate a checkpoint: the parent compiles their decoder program ahead of
    them (and then shares the device, so it must not preallocate), and reports where each
    worker's time went."""
    from ecot_jax.rollout import evaluate
    from ecot_jax.sim.tasks import get_suite

    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    tasks = SCENE_TASKS + [t.name for t in get_suite("core").tasks_in_scene("kitchen_microwave")]
    cfg = _cfg(["sim.max_steps=20", "eval.mode=direct", "eval.workers=2", "eval.tasks=[" + ", ".join(tasks) + "]"])
    res = evaluate(cfg, policy_kind="checkpoint", checkpoint=ecot_ckpt[0], out=str(tmp_path), progress=False)
    t = res["timing"]
    assert res["splits"]["standard"]["episodes"] == 2 * len(tasks) and t["workers"] == 2
    assert t["prewarm_shapes"] and all(b == 4 for b, _ in t["prewarm_shapes"])  # 2 tasks x 2 seeds per scene
    assert t["prewarm_s"] > 0 and t["decision_hz_batch1"] > 0
    assert sorted(sc for w in t["worker_s"] for sc in w["scene_s"]) == ["kitchen_microwave", "kitchen_stove"]
    assert os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert all(0 < w["scene_ready_s"][sc] < w["scene_s"][sc] for w in t["worker_s"] for sc in w["scene_s"])
    md = (tmp_path / "results.md").read_text()
    assert "- worker_s: setup " in md and " (first decision at " in md
    assert res["device"].startswith("cpu:") and "- device: cpu:" in md  # what the timings were measured on
    assert "compile_slots" not in t  # auto on the CPU: no limit (stepping needs the same cores)


def test_policy_batches_round_to_few_shapes_with_little_padding():
    from ecot_jax.eval.policy import round_batch

    assert [round_batch(n) for n in (0, 1, 2, 3, 4, 5, 7, 9, 13, 150, 200, 300, 385)] == \
        [1, 1, 2, 3, 4, 6, 8, 12, 16, 192, 256, 384, 512]
    for n in range(1, 3000):
        b = round_batch(n)
        assert n <= b < 1.5 * n or b == n, (n, b)
        assert b & (b - 1) == 0 or (b // 3) & (b // 3 - 1) == 0 and b % 3 == 0, (n, b)


def test_workers_sharing_a_device_do_not_preallocate():
    from ecot_jax.workers import shared_device_env

    assert shared_device_env({})["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert shared_device_env({"XLA_PYTHON_CLIENT_PREALLOCATE": "true"})["XLA_PYTHON_CLIENT_PREALLOCATE"] == "true"
    assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in shared_device_env({"XLA_PYTHON_CLIENT_MEM_FRACTION": ".2"})


@pytest.mark.parametrize("override, match", [
    ("eval.seeds=0", "eval.seeds"), ("eval.batch=-1", "eval.batch"), ("eval.video=-2", "eval.video"),
    ("eval.max_new_tokens=0", "max_new_tokens"), ("eval.mode=sideways", "sideways"),
    ("eval.split=upside", "upside"), ("eval.workers=0", "eval.workers"),
    ("eval.tasks=[kitchen_stove/fly]", r"--tasks: unknown task\(s\) \['kitchen_stove/fly'\] in the suite core"),
])
def test_bad_eval_settings_are_named(override, match, tmp_path):
    from ecot_jax.errors import UserError
    from ecot_jax.config import ConfigError
    from ecot_jax.rollout import evaluate

    with pytest.raises((UserError, ConfigError), match=match):
        evaluate(_cfg([override]), policy_kind="noop", out=str(tmp_path), progress=False)


def test_cli_checks_arguments_before_looking_for_a_checkpoint(tmp_path, monkeypatch, capsys):
    """With no training run yet, a bad argument is named first; good arguments then get the
    missing-checkpoint message (no simulation, no compilation)."""
    from ecot_jax.rollout import main

    monkeypatch.chdir(tmp_path)  # no runs/ here
    for argv, want in ((["--seeds", "0"], "eval.seeds=0"), (["--mode", "thinking:x"], "thinking:x"),
                       (["--split", "standard,sidewys"], "'sidewys'"), (["--seeds", "3"], "no checkpoint found")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert want in err, (argv, err)
        if want != "no checkpoint found":
            assert "no checkpoint" not in err
