"""Suite registry, task specs, scene compilation and host-side initial states (no MJX compile)."""

import mujoco
import numpy as np
import pytest

from ecot_jax.sim.scenes import build_scene, get_scene
from ecot_jax.sim.tasks import (Atom, Place, SPLITS, get_suite, make_task, register_suite, suite_names)

COLLIDABLE = {int(t) for t in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
              mujoco.mjtGeom.mjGEOM_PLANE)}


def _compiled(scene):
    suite = get_suite("core")
    rel = [(a.args[0], a.args[1]) for t in suite.tasks_in_scene(scene) for a in t.goal if a.pred in ("on", "in")]
    return build_scene(get_scene(scene), rel)


def test_core_suite_shape():
    s = get_suite("core")
    assert len(s.scenes) >= 3 and len(s.tasks) >= 12
    kinds = {p.kind for t in s.tasks for p in t.program}
    assert kinds >= {"pick_place", "open", "close", "turn_on", "turn_off"}
    preds = {a.pred for t in s.tasks for a in t.goal}
    assert preds >= {"on", "in", "open", "close", "turnon", "turnoff"}
    assert any(a.pred == "on" and a.args[1] in {o for t in s.tasks for o in t.objects} and "bowl" in a.args[1]
               for t in s.tasks for a in t.goal), "a stacking task (bowl on bowl)"
    assert len({t.name for t in s.tasks}) == len(s.tasks)
    for sc in s.scenes:
        assert all(t.scene == sc for t in s.tasks_in_scene(sc))
    assert "libero90" in suite_names()


def test_plan_is_phrases_per_primitive():
    t = get_suite("core").tasks[0]
    assert t.plan == ("move to the black bowl", "grasp the black bowl", "move the black bowl to the plate",
                      "release the black bowl")
    drawer = [t for t in get_suite("core").tasks if t.instruction == "open the top drawer of the cabinet"][0]
    assert drawer.plan[2] == "pull the top drawer of the cabinet open"


def test_register_suite_and_errors():
    t = make_task("put the white bowl on the plate", "kitchen_table",
                  [Place("white_bowl_1", 0.0, -0.1), Place("plate_1", 0.0, 0.15)],
                  [Atom("on", ("white_bowl_1", "plate_1"))], name="custom/t0")
    s = register_suite("test_custom", [t])
    assert get_suite("test_custom") is s and s.scenes == ("kitchen_table",)
    with pytest.raises(KeyError, match="valid suites"):
        get_suite("no_such_suite")
    with pytest.raises(ValueError, match="not in scene"):
        make_task("x", "kitchen_table", [Place("moka_pot_1", 0, 0)], [])
    with pytest.raises(ValueError, match="unknown predicate"):
        Atom("floating", ("a",))
    with pytest.raises(ValueError, match="duplicate"):
        register_suite("dup", [t, t])


@pytest.mark.parametrize("scene", ["kitchen_table", "kitchen_cabinet", "kitchen_stove"])
def test_scene_model_rules(scene):
    cs = _compiled(scene)
    m = cs.mj_model
    # MJX-friendly physics: Playground settings, camera, light, materials
    assert abs(m.opt.timestep - 0.005) < 1e-9 and m.opt.iterations == 5 and m.opt.ls_iterations == 8
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    assert cam >= 0 and abs(m.cam_fovy[cam] - 45) < 1e-6
    assert m.nlight >= 1 and m.nmat >= 1
    # contacts only through explicit pairs of collidable primitives
    assert (m.geom_contype == 0).all() and (m.geom_conaffinity == 0).all()
    for g1, g2 in zip(m.pair_geom1, m.pair_geom2):
        assert int(m.geom_type[g1]) in COLLIDABLE and int(m.geom_type[g2]) in COLLIDABLE
    assert m.npair <= 60 and cs.n_collision_geoms <= 40
    # the table top is at 0.90 m
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    assert abs(d.geom_xpos[g][2] + m.geom_size[g][2] - 0.90) < 1e-9
    # objects stand on an invisible plane at the table top that belongs to the table body (so a
    # region owned by the table sees the contact); no box-box pair involves the table's box,
    # which MJX's nearest-pairs culling would always keep at the expense of the pairs that matter
    gp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_plane")
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "table")
    assert m.geom_type[gp] == mujoco.mjtGeom.mjGEOM_PLANE and m.geom_bodyid[gp] == table
    assert abs(d.geom_xpos[gp][2] - 0.90) < 1e-9 and m.geom_group[gp] >= 3 and m.geom_rgba[gp][3] == 0
    assert g not in set(m.pair_geom1) | set(m.pair_geom2)
    objects = [a for a in cs.assets.values() if a.category == "object"]
    for a in objects:
        for bg in a.base_geoms:
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, bg)
            assert any({int(g1), int(g2)} == {gid, gp} for g1, g2 in zip(m.pair_geom1, m.pair_geom2)), bg
    # parked objects stand on that plane, out of the camera's view (|y| >= 1 m)
    for n, (x, y, z) in cs.park.items():
        assert abs(z - 0.90) < 1e-9 and abs(y) >= 1.0, n
    # closing fingers cannot pass through a 1 cm wall within one physics step: at the force
    # limit the damping caps the pad speed (kv=12 let a pad jump 12 mm per step through a
    # bowl's wall, so the fingers pinched one wall; the bowl slid away when released)
    for side in ("left", "right"):
        a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act_finger_{side}")
        kv = -m.actuator_biasprm[a][2]
        vmax = m.actuator_forcerange[a][1] / kv
        assert vmax * m.opt.timestep < 0.005, (kv, vmax)


def test_display_names_numbered():
    from ecot_jax.sim.assets import bowl
    from ecot_jax.sim.scenes import display_names
    a = [bowl("black_bowl_1", "black bowl"), bowl("black_bowl_2", "black bowl"), bowl("w", "white bowl")]
    assert display_names(a) == ("black bowl 1", "black bowl 2", "white bowl")


@pytest.fixture(scope="module")
def host_env():
    from ecot_jax.config import SimConfig
    from ecot_jax.sim import env as env_mod
    orig = env_mod.mjx.put_model
    env_mod.mjx.put_model = lambda m, impl=None: None  # host-only: skip the device model
    try:
        e = env_mod.Env("core", "kitchen_table", SimConfig(), distractors=True)
    finally:
        env_mod.mjx.put_model = orig
    return e


def test_init_deterministic_and_splits_differ(host_env):
    e = host_env
    for split in SPLITS:
        a = e.init_qpos(0, 3, split)
        b = e.init_qpos(0, 3, split)
        assert a.dtype == np.float32 and np.array_equal(a, b)
    assert not np.array_equal(e.init_qpos(0, 3, "standard"), e.init_qpos(0, 4, "standard"))
    # object xy spread grows from standard to perturb; perturb_distractors put more objects on the table
    def xy(split, seed):
        q = e.init_qpos(0, seed, split)
        adr = e.index.qadr("black_bowl_1_joint")
        return q[adr:adr + 2]

    std = np.std([xy("standard", s) for s in range(40)], axis=0)
    per = np.std([xy("perturb", s) for s in range(40)], axis=0)
    assert (per > 1.1 * std).all()  # the black bowl is task-relevant: a 1.2x box, often in its band
    t = e.tasks[0]
    assert t.is_relevant("black_bowl_1") and t.is_relevant("plate_1") and not t.is_relevant("white_bowl_1")
    for split in ("perturb", "perturb_distractors"):
        for seed in range(12):  # each draw puts a task-relevant object outside its standard box
            q = e.init_qpos(0, seed, split)
            outside = []
            for p, w in zip(t.init, t.regions(split)):
                a = e.index.qadr(f"{p.obj}_joint")
                dx, dy = abs(q[a] - p.x), abs(q[a + 1] - p.y)
                assert dx <= w.hx + 1e-6 and dy <= w.hy + 1e-6
                outside.append(dx > p.hx or dy > p.hy)
                if not t.is_relevant(p.obj):
                    assert w == p and not outside[-1]
            assert any(outside), (split, seed)

    def on_table(split, seed):
        q = e.init_qpos(0, seed, split)
        def placed(n):  # standing on the table top, not parked beside it (|y| >= 1 m)
            a = e.index.qadr(f"{n}_joint")
            return abs(q[a + 2] - 0.9) < 0.01 and abs(q[a + 1]) < 0.6

        return sum(placed(n) for n in e.object_bodies)

    n_std = on_table("standard", 0)
    n_dis = [on_table("perturb_distractors", s) for s in range(8)]
    assert n_std == len(e.tasks[0].objects)
    assert set(n_dis) == {n_std + 1, n_std + 2}  # 1-2 distractors, all from the pool
    pool = set(e.distractors)
    assert len(pool) == 3 and not pool & set(e.tasks[0].objects)
    scene_kinds = {it.display for it in get_scene("kitchen_table").objects}
    assert not {e.cs.assets[n].display for n in pool} & scene_kinds  # none of the scene's own kinds
    with pytest.raises(ValueError, match="unknown split"):
        e.init_qpos(0, 0, "hard")
