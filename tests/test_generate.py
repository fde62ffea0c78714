"""Demonstration generation end to end on CPU: one scene of the core suite, 2 demos per task,
generated with an interruption, resumed, stored, reloaded and checked step by step."""

import dataclasses
import json
import os

import numpy as np
import pytest

from ecot_jax.config import load_config
from ecot_jax.data import annotate, schema
from ecot_jax.data import generate as G
from ecot_jax.sim.tasks import get_suite

SCENE = "kitchen_stove"


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Generate with an interruption after the first wave, then resume; returns (dir, calls)."""
    out = str(tmp_path_factory.mktemp("gen") / "ds")
    cfg = load_config("tiny", overrides=["sim.image_size=64", "sim.max_steps=150", "data.gen_batch=3"])
    tasks = [t.name for t in get_suite("core").tasks_in_scene(SCENE)]
    calls = []
    real = G.rollout_wave

    def interrupted(*a, **k):
        calls.append(("first", list(zip(a[3].tolist(), a[4].tolist()))))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    G.rollout_wave = interrupted
    try:
        with pytest.raises(KeyboardInterrupt):
            G.generate_dataset("core", 2, out, cfg, tasks=tasks, progress=False)
    finally:
        G.rollout_wave = real
    partial = {"info": os.path.exists(os.path.join(out, "info.json"))}

    def counted(*a, **k):
        calls.append(("resume", list(zip(a[3].tolist(), a[4].tolist()))))
        return real(*a, **k)

    G.rollout_wave = counted
    try:
        gen = G.generate_dataset("core", 2, out, cfg, tasks=tasks, progress=False)
    finally:
        G.rollout_wave = real
    return out, calls, partial, gen, tasks, cfg


def test_resume_skips_finished_demos(generated):
    out, calls, partial, gen, tasks, _ = generated
    assert not partial["info"]  # the interrupted dataset is not complete
    resumed = [c for c in calls if c[0] == "resume"]
    assert len(resumed) == 1  # 3 of 6 demos were done: one wave of 3 remains
    done_first = set(calls[0][1])  # (task index, env seed) of the first, completed wave
    assert len(done_first) == 3
    assert not done_first & set(resumed[0][1])  # no finished demo was simulated again
    # a resume of a complete dataset simulates nothing
    from ecot_jax.data.store import open_dataset
    n_before = len(open_dataset(out))
    real = G.rollout_wave
    G.rollout_wave = lambda *a, **k: pytest.fail("resume of a complete dataset must not simulate")
    try:
        G.generate_dataset("core", 2, out, generated[5], tasks=tasks, progress=False)
    finally:
        G.rollout_wave = real
    assert len(open_dataset(out)) == n_before


def test_info_counts(generated):
    out, _, _, gen, tasks, _ = generated
    from ecot_jax.data.store import open_dataset
    ds = open_dataset(out)
    with open(os.path.join(out, "info.json")) as f:
        info = json.load(f)
    g = info["generation"]
    assert set(g["per_task"]) == set(tasks)
    for t in tasks:
        c = g["per_task"][t]
        assert c["kept"] + c["dropped"] == 2
    assert g["kept"] == ds.num_episodes == info["num_episodes"]
    assert g["kept_steps"] == len(ds)
    assert g["kept"] >= 4  # the expert solves these tasks
    assert g["params"]["suite"] == "core" and g["demo_seed_offset"] == G.DEMO_SEED_OFFSET
    lengths = ds.episode_bounds[:, 1] - ds.episode_bounds[:, 0]
    kept = g["demos"]["kept"]
    assert sorted(lengths.tolist()) == sorted(n for d in kept.values() for n in d.values())


def test_every_step_has_every_field(generated):
    out = generated[0]
    from ecot_jax.data.store import open_dataset
    ds = open_dataset(out)
    H = W = 64
    suite = get_suite("core")
    names = {t.name: t for t in suite.tasks}
    moves = set()
    for e, (s, t_end) in enumerate(ds.episode_bounds):
        ep = ds.step(int(s))
        task = names[ep["task"]]
        subtasks_seen = []
        for i in range(int(s), int(t_end)):
            st = ds.step(i)
            assert st["image"].shape == (H, W, 3) and st["image"].dtype == np.uint8
            assert st["action"].shape == (7,) and np.all(np.abs(st["action"]) <= 1.0)
            assert st["proprio"].shape == (8,)
            assert st["instruction"] == task.instruction
            r = st["reasoning"]
            assert isinstance(r, schema.ReasoningRecord)
            assert r.plan == task.plan
            assert r.subtask in task.plan
            assert r.subtask_reason and r.move_reason.endswith(f", thus the robot should {r.move}")
            assert annotate.is_move_label(r.move), r.move
            moves.add(r.move)
            assert r.gripper is None or (0 <= r.gripper[0] < W and 0 <= r.gripper[1] < H)
            assert r.bboxes, "some object is always visible"
            for name, (x1, y1, x2, y2) in r.bboxes:
                assert 0 <= x1 <= x2 < W and 0 <= y1 <= y2 < H, (name, (x1, y1, x2, y2))
            text = schema.render(r)
            assert schema.parse(text) == r and schema.render(schema.parse(text)) == text
            if not subtasks_seen or subtasks_seen[-1] != r.subtask:
                subtasks_seen.append(r.subtask)
        # subtasks follow the plan in order, starting with the first
        assert subtasks_seen == list(task.plan[:len(subtasks_seen)]) and len(subtasks_seen) >= 3
        assert st["reasoning"].move != ""  # the last step copies a label
    # real motion is labelled: the expert moves, grasps and releases
    assert any("close gripper" in m for m in moves) and any("open gripper" in m for m in moves)
    assert any(m.startswith("move ") for m in moves)


def test_images_change_and_images_show_objects(generated):
    from ecot_jax.data.store import open_dataset
    ds = open_dataset(generated[0])
    s, e = ds.episode_bounds[0]
    first, last = ds.images[int(s)].astype(int), ds.images[int(e) - 1].astype(int)
    assert np.abs(first - last).mean() > 0.5  # the scene changed over the episode
    assert ds.images[int(s)].std() > 5  # not a blank frame


def test_demo_seeds_disjoint_from_eval():
    cfg = load_config("tiny")
    evals = set(range(cfg.eval.seed_start, cfg.eval.seed_start + 1000))
    demos = {G.demo_seed(s, d) for s in range(3) for d in range(100)}
    assert not evals & demos and len(demos) == 300
    assert G.demo_seed(0, 0) == G.DEMO_SEED_OFFSET


def test_cli_user_errors(tmp_path, capsys):
    assert G.main(["--suite", "nope", "--demos-per-task", "1", "--out", str(tmp_path / "x")]) == 2
    assert "unknown suite" in capsys.readouterr().err
    assert G.main(["--suite", "core", "--split", "sideways", "--out", str(tmp_path / "y")]) == 2
    assert "sideways" in capsys.readouterr().err
    assert G.main(["--suite", "core", "--demos-per-task", "0", "--out", str(tmp_path / "z")]) == 2
    assert G.main(["--suite", "core", "--tasks", "no/such", "--out", str(tmp_path / "w")]) == 2
    assert "no/such" in capsys.readouterr().err
    # an unrelated, non-empty directory is not written into
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    assert G.main(["--suite", "core", "--demos-per-task", "1", "--out", str(other)]) == 2
    assert "not empty and holds no dataset (notes.txt)" in capsys.readouterr().err
    assert sorted(os.listdir(other)) == ["notes.txt"]
    assert G.main(["--suite", "core", "--demos-per-task", "1", "--out", str(other / "notes.txt")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_workers_give_the_same_episodes(generated, tmp_path):
    """Two scenes in two worker processes, merged: every demo there, identical to one process."""
    from ecot_jax.data.store import iter_episodes, open_dataset

    out_dir, _, _, _, _, cfg = generated
    tasks = [t.name for s in (SCENE, "kitchen_microwave") for t in get_suite("core").tasks_in_scene(s)]
    out = str(tmp_path / "par")
    gen = G.generate_dataset("core", 1, out, cfg, tasks=tasks, progress=False, workers=2)
    assert gen["workers"] == 2 and gen["kept"] + gen["dropped"] == len(tasks)
    assert not os.path.exists(os.path.join(out, ".parts"))
    ds = open_dataset(out)
    assert set(ds.info["episodes_per_task"]) | set(gen["demos"]["dropped"]) == set(tasks)
    single = {(e["task"], e["demo_id"]): e for e in iter_episodes(open_dataset(out_dir))}
    for e in iter_episodes(ds):
        if (e["task"], e["demo_id"]) in single:  # demo 0 of the stove tasks, made in one process before
            ref = single[(e["task"], e["demo_id"])]
            np.testing.assert_allclose(e["actions"], ref["actions"], atol=1e-5)
            assert e["extra"]["env_seed"] == ref["extra"]["env_seed"]
    # the parallel result resumes as a complete dataset: nothing is simulated again
    real = G.rollout_wave
    G.rollout_wave = lambda *a, **k: pytest.fail("a complete dataset must not simulate")
    try:
        G.generate_dataset("core", 1, out, cfg, tasks=tasks, progress=False, workers=2)
    finally:
        G.rollout_wave = real
    # an interrupted parallel run whose finished part was made with other settings is refused,
    # not merged into a dataset that claims the new ones
    import shutil

    from ecot_jax.errors import UserError

    stale = tmp_path / "stale"
    shutil.copytree(out_dir, stale / ".parts" / "k00_of_02")
    with pytest.raises(UserError, match="interrupted run with seed=0, this run has seed=7"):
        G.generate_dataset("core", 1, str(stale), cfg, tasks=tasks, progress=False, workers=2, seed=7)


def test_clean_labels_same_trajectory(generated, tmp_path):
    """sim.expert_labels=clean (the default) records the noiseless expert action of each step
    (DART-style): the episode (states, images) is the one `executed` gives, only the motion
    labels lose the noise, which is on position and yaw only (roll and pitch: none); bad
    values are refused by name."""
    from ecot_jax.data.store import iter_episodes, open_dataset

    out_dir, _, _, _, tasks, cfg = generated
    assert cfg.sim.expert_labels == "clean"
    exec_cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, expert_labels="executed"))
    out = str(tmp_path / "executed")
    G.generate_dataset("core", 1, out, exec_cfg, tasks=tasks[:1], progress=False)
    ref = {(e["task"], e["demo_id"]): e for e in iter_episodes(open_dataset(out_dir))}
    (r,) = list(iter_episodes(open_dataset(out)))
    ep = ref[(r["task"], r["demo_id"])]
    # the same episode up to float rounding (a batch of 1 here, of 3 there: other fusions)
    assert ep["proprio"].shape == r["proprio"].shape
    np.testing.assert_allclose(ep["proprio"], r["proprio"], atol=3e-3)
    assert np.mean(ep["images"] != r["images"]) < 0.02
    np.testing.assert_array_equal(ep["actions"][:, 6], r["actions"][:, 6])  # the gripper has no noise
    diff = ep["actions"][:, :6] - r["actions"][:, :6]
    noise = cfg.sim.expert_noise
    moved = diff[:, [0, 1, 2, 5]]  # the executed labels carry the noise where it is added
    assert 0.5 * noise < float(np.std(moved)) < 1.5 * noise
    # none on roll and pitch: what differs there is the clean label's response to the states'
    # float-rounding drift (proprio atol above), a small fraction of the noise
    assert float(np.std(diff[:, 3:5])) < 0.1 * noise and float(np.abs(diff[:, 3:5]).max()) < 0.5 * noise
    # the expert barely tilts: its roll and pitch corrections stay inside the narrowest
    # normalisation range, which maps them to about 0
    from ecot_jax.data.store import MIN_ACTION_RANGE
    assert float(np.abs(ep["actions"][:, 3:5]).max()) < MIN_ACTION_RANGE
    assert open_dataset(out_dir).info["generation"]["params"]["expert_labels"] == "clean"
    assert open_dataset(out).info["generation"]["params"]["expert_labels"] == "executed"
    bad = cfg.replace(sim=dataclasses.replace(cfg.sim, expert_labels="noisy"))
    with pytest.raises(ValueError, match="noisy.*executed, clean"):
        G.generate_dataset("core", 1, str(tmp_path / "bad"), bad, tasks=tasks[:1], progress=False)
