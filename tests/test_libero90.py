"""Tests of the libero90 suite: instructions, scenes, spatial references, and one scene's expert rollout."""

from __future__ import annotations

import collections
import os

import numpy as np
import pytest

from ecot_jax.sim import libero90
from ecot_jax.sim.scenes import build_scene, get_scene
from ecot_jax.sim.tasks import SPLITS, get_suite

REF = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference", "libero90_instructions.txt")


@pytest.fixture(scope="module")
def suite():
    return get_suite("libero90")


def _lines(path):
    with open(path) as f:
        return [ln.strip() for ln in f if ln.strip()]


def test_instructions_match_the_file(suite):
    got = collections.Counter(t.instruction for t in suite.tasks)
    packaged = _lines(libero90.INSTRUCTIONS_FILE)
    assert len(packaged) == 90 and len(suite.tasks) == 90
    assert got == collections.Counter(packaged)
    assert [t.instruction for t in suite.tasks] == packaged  # same order too
    if os.path.exists(REF):
        assert got == collections.Counter(_lines(REF))


def test_scene_grouping(suite):
    # LIBERO-90's 20 scenes: 10 kitchen (46 tasks), 6 living room (27), 4 study (17)
    assert len(suite.scenes) == 20
    n = collections.Counter(s.split("_scene")[0] for s in (t.scene for t in suite.tasks))
    assert n == {"kitchen": 46, "living_room": 27, "study": 17}
    # consecutive lines share a scene: each scene is one contiguous block of lines
    seq = [t.scene for t in suite.tasks]
    blocks = [s for i, s in enumerate(seq) if i == 0 or seq[i - 1] != s]
    assert len(blocks) == len(set(blocks)) == 20
    assert libero90.SCENE_OF_LINE[1] == "kitchen_scene10" and libero90.SCENE_OF_LINE[90] == "study_scene4"


def test_goal_objects_are_named_in_the_instruction(suite):
    """Each object a goal names carries a display name the instruction uses ("the bowl" for the
    only black bowl of kitchen_scene1 and the bowls of living_room_scene4)."""
    for t in suite.tasks:
        spec = get_scene(t.scene)
        disp = {it.name: it.display for it in spec.objects + spec.fixtures}
        for a in t.goal:
            for x in a.args:
                if x in disp and x in {it.name for it in spec.objects}:
                    d = disp[x]
                    ok = d in t.instruction or (d == "black bowl" and " bowl" in t.instruction)
                    ok |= d == "cream cheese" and "cream cheese" in t.instruction
                    assert ok, f"{t.name}: goal object {x} ({d!r}) is not named in the instruction"


def test_layouts_are_separated(suite):
    problems = [p for t in suite.tasks for p in libero90.layout_problems(t)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("scene", ["kitchen_scene10", "kitchen_scene9", "living_room_scene4", "study_scene1",
                                   "kitchen_scene6"])
def test_scenes_compile_small(suite, scene):
    tasks = suite.tasks_in_scene(scene)
    rel = [(a.args[0], a.args[1]) for t in tasks for a in t.goal if a.pred in ("on", "in")]
    cs = build_scene(get_scene(scene), rel)
    assert len(cs.object_names) <= 8
    assert cs.n_collision_geoms <= 60
    # every part a goal or a program names exists in the compiled scene
    for t in tasks:
        for p in t.program:
            assert p.target in cs.parts or p.target in cs.assets, (t.name, p.target)


def test_display_names_are_numbered(suite):
    from ecot_jax.sim.tasks import entity_displays

    d = entity_displays(get_scene("kitchen_scene2"))
    assert [d[f"black_bowl_{i}"] for i in (1, 2, 3)] == ["black bowl 1", "black bowl 2", "black bowl 3"]
    assert entity_displays(get_scene("kitchen_scene1"))["black_bowl_1"] == "black bowl"
    t = [t for t in suite.tasks if t.instruction == "put the black bowl at the front on the plate"][0]
    assert t.plan[0] == "move to the black bowl 3"


# Spatial references: instruction -> [(atom index, arg index, word)]; the named object must be
# the extreme one (along x for front/back, y for left/right; middle: the median along the row)
# among the same-named objects.
SPATIAL = {
    "put the butter at the back in the top drawer of the cabinet and close it": [(0, 0, "back")],
    "put the butter at the front in the top drawer of the cabinet and close it": [(0, 0, "front")],
    "put the black bowl at the back on the plate": [(0, 0, "back")],
    "put the black bowl at the front on the plate": [(0, 0, "front")],
    "put the middle black bowl on the plate": [(0, 0, "middle")],
    "put the middle black bowl on top of the cabinet": [(0, 0, "middle")],
    "stack the black bowl at the front on the black bowl in the middle": [(0, 0, "front"), (0, 1, "middle")],
    "stack the middle black bowl on the back black bowl": [(0, 0, "middle"), (0, 1, "back")],
    "put the right moka pot on the stove": [(0, 0, "right")],
    "pick up the black bowl on the left and put it in the tray": [(0, 0, "left")],
    "stack the left bowl on the right bowl and place them in the tray": [(0, 0, "left"), (0, 1, "right")],
    "stack the right bowl on the left bowl and place them in the tray": [(0, 0, "right"), (0, 1, "left")],
    "put the red mug on the left plate": [(0, 1, "left")],
    "put the red mug on the right plate": [(0, 1, "right")],
    "put the white mug on the left plate": [(0, 1, "left")],
    "put the yellow and white mug on the right plate": [(0, 1, "right")],
    "pick up the book in the middle and place it on the cabinet shelf": [(0, 0, "middle")],
    "pick up the book on the left and place it on top of the shelf": [(0, 0, "left")],
    "pick up the book on the right and place it on the cabinet shelf": [(0, 0, "right")],
    "pick up the book on the right and place it under the cabinet shelf": [(0, 0, "right")],
}


@pytest.fixture(scope="module")
def spatial_envs(suite):
    """Host-only envs (init_qpos needs no MJX compile of step) for the scenes with spatial references."""
    from ecot_jax.config import SimConfig
    from ecot_jax.sim.env import Env

    scenes = sorted({t.scene for t in suite.tasks if t.instruction in SPATIAL})
    return {s: Env("libero90", s, SimConfig(), distractors=True) for s in scenes}


def test_spatial_references_pick_the_intended_object(suite, spatial_envs):
    covered = set()
    for t in suite.tasks:
        if t.instruction not in SPATIAL:
            continue
        env = spatial_envs[t.scene]
        ti = env.tasks.index(t)
        assets = env.cs.assets
        for split in SPLITS:
            for seed in range(6):
                q = env.init_qpos(ti, seed, split)
                pos = {}
                for n in env.object_bodies:
                    adr = env.index.qadr(f"{n}_joint")
                    pos[n] = q[adr:adr + 3]
                for ai, gi, word in SPATIAL[t.instruction]:
                    obj = t.goal[ai].args[gi]
                    same = [n for n in t.objects if assets[n].display == assets[obj].display]
                    assert len(same) >= 2, (t.name, obj)
                    axis = 1 if word in ("left", "right") else 0
                    if word == "middle":  # the row's direction: the axis the objects spread along
                        spread = np.ptp(np.array([pos[n][:2] for n in same]), axis=0)
                        axis = int(np.argmax(spread))
                    vals = sorted(same, key=lambda n: pos[n][axis])
                    want = {"back": vals[0], "left": vals[0], "front": vals[-1], "right": vals[-1],
                            "middle": vals[len(vals) // 2]}[word]
                    assert obj == want, f"{t.name} [{split}, seed {seed}]: '{word}' names {obj}, expected {want}"
                    if word == "middle":
                        assert len(vals) == 3
                    covered.add(t.instruction)
    assert covered == set(SPATIAL)


def test_relative_goals_are_false_at_init(suite):
    """left_of / right_of / front_of goals never hold at the initial state (host positions, all splits)."""
    from ecot_jax.config import SimConfig
    from ecot_jax.sim.env import Env

    rel = [t for t in suite.tasks if any(a.pred in ("left_of", "right_of", "front_of") for a in t.goal)]
    assert len(rel) == 7
    envs = {}
    for t in rel:
        env = envs.setdefault(t.scene, Env("libero90", t.scene, SimConfig(), distractors=True))
        ti = env.tasks.index(t)
        bodies = {}
        for split in SPLITS:
            for seed in range(8):
                q, mocap = env.init_state(ti, seed, split)
                bodies.update(zip(env._mocap_fixtures, mocap))  # fixtures jitter +-1 cm
                for it in get_scene(t.scene).fixtures:
                    bodies.setdefault(it.name, np.array([it.pos[0], it.pos[1], 0.9]))
                for n in env.object_bodies:
                    adr = env.index.qadr(f"{n}_joint")
                    bodies[n] = q[adr:adr + 3]
                (a,) = t.goal
                pa, pb = bodies[a.args[0]], bodies[a.args[1]]
                holds = {"left_of": pa[1] < pb[1] - 0.02, "right_of": pa[1] > pb[1] + 0.02,
                         "front_of": pa[0] > pb[0] + 0.02}[a.pred]
                assert not holds, f"{t.name} [{split}, seed {seed}] starts solved"


# Every test run rolls out kitchen_scene1; ECOT_ALL_SCENES=1 rolls out all 20 scenes (about 19
# minutes on 2 CPU cores), so each of the 90 tasks is checked false at reset and solved by the
# expert (one seed, no noise). experiments/SUITE.md has the 50-seed, 3-split table.
ROLLOUT_SCENES = (list(get_suite("libero90").scenes) if os.environ.get("ECOT_ALL_SCENES") == "1"
                  else ["kitchen_scene1"])


def _expert_rollout(scene: str, steps: int):
    """One batched expert rollout of a scene (its tasks x seed 0, standard split, no noise),
    through the expert check's own jitted chunk of expert + env steps."""
    import jax

    from ecot_jax.config import SimConfig
    from ecot_jax.sim.check import CHUNK, make_chunk
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert

    env = make_env("libero90", scene, SimConfig(max_steps=steps))
    ex = make_expert(env, noise=0.0)
    n = len(env.tasks)
    state = env.settle(env.reset_host(np.arange(n), np.zeros(n, np.int32), "standard"), 5)
    at_reset = np.asarray(env.success(state))
    es = ex.init(state)
    chunk = make_chunk(env, ex)
    key = jax.random.PRNGKey(0)
    for i in range(-(-steps // CHUNK)):
        key, k = jax.random.split(key)
        state, es = chunk(state, es, k, np.int32(i * CHUNK))
    return env, at_reset, np.asarray(state.success)


@pytest.mark.parametrize("scene", ROLLOUT_SCENES)
def test_expert_solves_a_scene(scene):
    env, at_reset, success = _expert_rollout(scene, 260 if scene == "kitchen_scene1" else 400)
    assert not at_reset.any(), [t.instruction for t, s in zip(env.tasks, at_reset) if s]
    assert success.all(), [t.instruction for t, s in zip(env.tasks, success) if not s]


def test_every_goal_is_false_at_reset(suite):
    """Host-side check of all 90 tasks, every split, 3 seeds: at the initial state no task's goal
    holds. Joint atoms use LIBERO's thresholds; on/in need the object's origin over the target
    (region box in xy, or within 3 cm of the target object), which never holds at reset; relation
    atoms are covered by test_relative_goals_are_false_at_init."""
    import mujoco

    from ecot_jax.config import SimConfig
    from ecot_jax.sim import predicates as P
    from ecot_jax.sim.env import Env

    for scene in suite.scenes:
        env = Env("libero90", scene, SimConfig(), distractors=True)
        m = env.mj_model
        d = mujoco.MjData(m)
        for ti, t in enumerate(env.tasks):
            for split in SPLITS:
                for seed in range(3):
                    env.set_init(d, ti, seed, split)
                    mujoco.mj_forward(m, d)
                    vals = []
                    for a in t.goal:
                        if a.pred in ("open", "close", "turnon", "turnoff"):
                            part = env.cs.parts[a.args[0]]
                            q = d.qpos[env.index.qadr(part.joint)]
                            door = part.kind == "door"
                            vals.append({"open": q < (P.DOOR_OPEN if door else P.DRAWER_OPEN),
                                         "close": q > (P.DOOR_CLOSED if door else P.DRAWER_CLOSED),
                                         "turnon": q >= P.KNOB_ON, "turnoff": q < P.KNOB_OFF}[a.pred])
                        elif a.pred in ("on", "in"):
                            pa = d.xpos[env.index.body(a.args[0])]
                            tgt = a.args[1]
                            if env.index.is_object(tgt):
                                vals.append(np.linalg.norm(pa[:2] - d.xpos[env.index.body(tgt)][:2]) < P.ON_XY)
                            else:
                                part = env.cs.parts[tgt]
                                sid = env.index.site(part.region_site or part.site)
                                loc = d.site_xmat[sid].reshape(3, 3).T @ (pa - d.site_xpos[sid])
                                vals.append(bool(np.all(np.abs(loc[:2]) < m.site_size[sid][:2])))
                        else:
                            vals.append(False)
                    assert not all(vals), f"{t.name} [{split}, seed {seed}]: goal {t.goal} holds at reset"


def test_expert_leaves_drawers_straight_up():
    """Regression (kitchen_scene10): with a drawer pulled out at reset the expert first rises
    straight up and reaches over the first object at that height (descending on the way, a
    finger caught the open drawer's handle in the perturb split), and after any drawer push or
    pull it retreats straight up, so no sideways move with open fingers drags a drawer it has
    just closed (or opened)."""
    from ecot_jax.config import SimConfig
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert
    from ecot_jax.sim.scenes import TABLE_TOP

    env = make_env("libero90", "kitchen_scene10", SimConfig())
    ex = make_expert(env, 0.0)
    grip = ex._pt[("site", "grip_site")]
    tab = {k: np.asarray(v) for k, v in ex.tab.items()}
    for i, t in enumerate(env.tasks):
        assert tab["ref"][i, 0] == grip, t.name  # every task here starts with the top drawer out
        assert np.all(tab["off"][i, 0] == 0) and tab["zabs"][i, 0] >= TABLE_TOP + 0.3
        if t.program[0].kind == "pick_place":  # then over the object at that height before descending
            obj = ex._pt[("body", t.program[0].obj)]
            assert tab["ref"][i, 1] == obj and tab["zabs"][i, 1] == tab["zabs"][i, 0], t.name
        handle = ex._pt.get(("site", "cabinet_1_top_drawer_handle_site"))
        rows = [k for k in range(ex.n_ops[i]) if tab["ref"][i, k] == handle]
        if any(p.kind in ("open", "close") for p in t.program):
            assert len(rows) >= 3, t.name
            up, away = rows[-2], rows[-1]  # after the release: straight up, then away at that height
            assert np.all(tab["off"][i, up] == 0) and tab["zabs"][i, up] >= TABLE_TOP + 0.3, t.name
            assert tab["zabs"][i, away] == tab["zabs"][i, up] and abs(tab["off"][i, away][2]) < 1e-9, t.name
            assert np.linalg.norm(tab["off"][i, away][:2]) > 0.04, t.name
            assert np.all(tab["grip"][i, rows[-3:]] < 0), t.name  # fingers open throughout


def test_expert_pulls_doors_past_the_open_threshold():
    """Regression (kitchen_scene7): the expert let go of the microwave door at three quarters of
    its travel (-1.2 rad) and relied on the swing to pass the predicate's -1.3 rad; a short
    swing failed the task. Every door-opening pull now ends beyond the threshold."""
    from ecot_jax.config import SimConfig
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import JOINT_LE, make_expert
    from ecot_jax.sim.predicates import DOOR_OPEN

    env = make_env("libero90", "kitchen_scene7", SimConfig())
    ex = make_expert(env, 0.0)
    tab = {k: np.asarray(v) for k, v in ex.tab.items()}
    seen = 0
    for i, t in enumerate(env.tasks):
        if any(p.kind == "open" for p in t.program):
            rows = [k for k in range(ex.n_ops[i]) if tab["cond"][i, k] == JOINT_LE]
            assert rows, t.name
            assert all(tab["thr"][i, k] <= DOOR_OPEN - 0.05 for k in rows), (t.name, tab["thr"][i, rows])
            seen += 1
    assert seen >= 1


def test_fixtures_jitter_like_libero_and_distractors_come_from_the_suite(suite):
    """libero90's fixtures move +-1 cm (mocap bodies; 1.2x for a task-relevant fixture in
    perturb); perturb_distractors adds 1-2 of the suite's objects the scene lacks, clear of the
    rest; the other splits' envs leave the pool out."""
    import mujoco

    from ecot_jax.config import SimConfig
    from ecot_jax.sim.env import Env
    from ecot_jax.sim.tasks import FIXTURE_HALF, PERTURB_SCALE

    env = Env("libero90", "kitchen_scene1", SimConfig(), distractors=True)
    (cab,) = get_scene("kitchen_scene1").fixtures
    assert env._mocap_fixtures == (cab.name,)
    t = env.tasks.index(next(t for t in env.tasks if t.instruction == "open the top drawer of the cabinet"))
    d = mujoco.MjData(env.mj_model)
    for split, k in (("standard", 1.0), ("perturb", PERTURB_SCALE)):
        offs = []
        for seed in range(30):
            env.set_init(d, t, seed, split)
            mujoco.mj_forward(env.mj_model, d)
            xy = d.xpos[env.index.body(cab.name)][:2] - np.array(cab.pos)
            assert np.all(np.abs(xy) <= FIXTURE_HALF * k + 1e-6)
            offs.append(xy)
        assert np.ptp(np.array(offs), axis=0).min() > FIXTURE_HALF  # it does move
    kinds = {it.display for it in get_scene("kitchen_scene1").objects}
    for seed in range(10):
        q = env.init_qpos(0, seed, "perturb_distractors")
        on = [n for n in env.distractors if abs(q[env.index.qadr(f"{n}_joint") + 1]) < 0.6]
        assert 1 <= len(on) <= 2 and not {env.cs.assets[n].display for n in on} & kinds
        q = env.init_qpos(0, seed, "perturb")
        assert all(abs(q[env.index.qadr(f"{n}_joint") + 1]) >= 0.9 for n in env.distractors)  # parked
    plain = Env("libero90", "kitchen_scene1", SimConfig())
    assert plain.distractors == ()
    with pytest.raises(ValueError, match="needs the distractor pool"):
        plain.init_qpos(0, 0, "perturb_distractors")
