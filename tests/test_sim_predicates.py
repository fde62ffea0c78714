"""Each predicate true and false in constructed states (C MuJoCo settles them, MJX data via put_data)."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from ecot_jax.sim import predicates as P
from ecot_jax.sim.scenes import build_scene, get_scene
from ecot_jax.sim.tasks import Atom, get_suite


@pytest.fixture(scope="module")
def scenes():
    out = {}
    suite = get_suite("core")
    for sc in suite.scenes:
        tasks = suite.tasks_in_scene(sc)
        rel = [(a.args[0], a.args[1]) for t in tasks for a in t.goal if a.pred in ("on", "in")]
        cs = build_scene(get_scene(sc), rel)
        out[sc] = (cs, P.SceneIndex(cs), tasks)
    return out


def _state(cs, ix, objs=(), joints=(), steps=300):
    """objs: (name, x, y, z) placed upright; others stay parked. Settles with C MuJoCo."""
    m = cs.mj_model
    d = mujoco.MjData(m)
    for name, x, y, z in objs:
        a = ix.qadr(f"{name}_joint")
        d.qpos[a:a + 7] = [x, y, z, 1, 0, 0, 0]
    for j, q in joints:
        d.qpos[ix.qadr(j)] = q
    d.ctrl[6:8] = 0.085
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return mjx.put_data(m, d, impl="jax"), d


def _eval(ix, atom, dx):
    return bool(jax.jit(P.compile_atom(atom, ix))(dx))


def test_on_object_and_stack(scenes):
    cs, ix, _ = scenes["kitchen_table"]
    on = Atom("on", ("black_bowl_1", "plate_1"))
    dx, d = _state(cs, ix, [("plate_1", 0.0, 0.15, 0.9), ("black_bowl_1", 0.005, 0.15, 0.915)])
    assert _eval(ix, on, dx)
    assert not _eval(ix, Atom("on", ("plate_1", "black_bowl_1")), dx)  # z order matters
    dx, _ = _state(cs, ix, [("plate_1", 0.0, 0.15, 0.9), ("black_bowl_1", 0.0, -0.1, 0.9)])
    assert not _eval(ix, on, dx)  # apart
    dx, _ = _state(cs, ix, [("plate_1", 0.0, 0.15, 0.9), ("black_bowl_1", 0.0, 0.15, 0.96)], steps=1)
    assert not _eval(ix, on, dx)  # hovering: no contact
    st = Atom("on", ("black_bowl_1", "white_bowl_1"))
    dx, d = _state(cs, ix, [("white_bowl_1", 0.1, 0.0, 0.9), ("black_bowl_1", 0.1, 0.0, 0.955)])
    assert _eval(ix, st, dx)
    assert d.xpos[ix.body("black_bowl_1")][2] > 0.94  # rests on the walls, not inside
    dx, _ = _state(cs, ix, [("white_bowl_1", 0.1, 0.0, 0.9), ("black_bowl_1", -0.1, 0.0, 0.9)])
    assert not _eval(ix, st, dx)


def test_in_basket(scenes):
    cs, ix, _ = scenes["kitchen_table"]
    atom = Atom("in", ("ketchup_1", "basket_1_contain"))
    dx, _ = _state(cs, ix, [("basket_1", 0.0, 0.2, 0.9), ("ketchup_1", 0.0, 0.2, 0.915)])
    assert _eval(ix, atom, dx)
    dx, _ = _state(cs, ix, [("basket_1", 0.0, 0.2, 0.9), ("ketchup_1", 0.0, -0.1, 0.9)])
    assert not _eval(ix, atom, dx)


def test_drawer_open_close_and_in_drawer(scenes):
    cs, ix, _ = scenes["kitchen_cabinet"]
    top = "cabinet_1_top_drawer"
    j = f"{top}_joint"
    dx, _ = _state(cs, ix, joints=[(j, -0.15)], steps=2)
    assert _eval(ix, Atom("open", (top,)), dx) and not _eval(ix, Atom("close", (top,)), dx)
    dx, _ = _state(cs, ix, joints=[(j, 0.0)], steps=2)
    assert not _eval(ix, Atom("open", (top,)), dx) and _eval(ix, Atom("close", (top,)), dx)
    dx, _ = _state(cs, ix, joints=[(j, -0.10)], steps=2)  # half open: neither
    assert not _eval(ix, Atom("open", (top,)), dx) and not _eval(ix, Atom("close", (top,)), dx)
    # butter dropped at the drawer's drop site while open
    m = cs.mj_model
    d = mujoco.MjData(m)
    d.qpos[ix.qadr(j)] = -0.155
    mujoco.mj_forward(m, d)
    p = d.site_xpos[ix.site(f"{top}_drop")]
    inside = Atom("in", ("butter_1", top))
    dx, _ = _state(cs, ix, [("butter_1", p[0], p[1], p[2] + 0.005)], joints=[(j, -0.155)])
    assert _eval(ix, inside, dx)
    dx, _ = _state(cs, ix, [("butter_1", 0.0, -0.2, 0.9)], joints=[(j, -0.155)])
    assert not _eval(ix, inside, dx)


def test_on_region_cabinet_top(scenes):
    cs, ix, _ = scenes["kitchen_cabinet"]
    atom = Atom("on", ("black_bowl_1", "cabinet_1_top_region"))
    dx, _ = _state(cs, ix, [("black_bowl_1", -0.05, 0.32, 1.201)])
    assert _eval(ix, atom, dx)
    dx, _ = _state(cs, ix, [("black_bowl_1", -0.05, -0.1, 0.9)])
    assert not _eval(ix, atom, dx)


def test_knob_and_spatial(scenes):
    cs, ix, _ = scenes["kitchen_stove"]
    k = "stove_1_knob"
    dx, _ = _state(cs, ix, joints=[(f"{k}_joint", 0.6)], steps=2)
    assert _eval(ix, Atom("turnon", (k,)), dx) and not _eval(ix, Atom("turnoff", (k,)), dx)
    dx, _ = _state(cs, ix, joints=[(f"{k}_joint", -0.2)], steps=2)
    assert not _eval(ix, Atom("turnon", (k,)), dx) and _eval(ix, Atom("turnoff", (k,)), dx)
    dx, _ = _state(cs, ix, [("moka_pot_1", -0.1, -0.2, 0.9), ("red_mug_1", 0.1, 0.05, 0.9)], steps=2)
    assert _eval(ix, Atom("left_of", ("moka_pot_1", "red_mug_1")), dx)
    assert not _eval(ix, Atom("right_of", ("moka_pot_1", "red_mug_1")), dx)
    assert _eval(ix, Atom("front_of", ("red_mug_1", "moka_pot_1")), dx)
    assert _eval(ix, Atom("behind_of", ("moka_pot_1", "red_mug_1")), dx)
    assert not _eval(ix, Atom("up", ("moka_pot_1",)), dx)
    dx, _ = _state(cs, ix, [("moka_pot_1", -0.1, -0.2, 1.1)], steps=1)
    assert _eval(ix, Atom("up", ("moka_pot_1",)), dx)
    # moka pot on the burner region
    d = mujoco.MjData(cs.mj_model)
    mujoco.mj_forward(cs.mj_model, d)
    c = d.site_xpos[ix.site("stove_1_cook_region")]
    on = Atom("on", ("moka_pot_1", "stove_1_cook_region"))
    dx, _ = _state(cs, ix, [("moka_pot_1", c[0], c[1], 0.941)])
    assert _eval(ix, on, dx)
    dx, _ = _state(cs, ix, [("moka_pot_1", -0.1, -0.2, 0.9)])
    assert not _eval(ix, on, dx)


def test_goal_table_mixes_tasks(scenes):
    cs, ix, tasks = scenes["kitchen_stove"]
    g = P.GoalTable(tasks, ix)
    names = [t.instruction for t in tasks]
    on_i, off_i = names.index("turn on the stove"), names.index("turn off the stove")
    dx, _ = _state(cs, ix, joints=[("stove_1_knob_joint", 0.7)], steps=2)
    f = jax.jit(g.success)
    assert bool(f(dx, on_i)) and not bool(f(dx, off_i))
    batch = jax.tree.map(lambda x: np.stack([x, x]), dx)
    out = jax.jit(jax.vmap(g.success))(batch, np.array([on_i, off_i]))
    assert out.tolist() == [True, False]
    with pytest.raises(KeyError):
        P.compile_atom(Atom("open", ("stove_1_knob_nothing",)), ix)
