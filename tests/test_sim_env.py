"""Batched MJX env + scripted expert on the smallest core scene (one compile shared by all tests)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from ecot_jax.config import SimConfig
from ecot_jax.sim.env import NOOP, make_env
from ecot_jax.sim.expert import make_expert


@pytest.fixture(scope="module")
def env():
    return make_env("core", "kitchen_stove", SimConfig())


@pytest.fixture(scope="module")
def batch(env):
    """All tasks of the scene plus a distractors-split world, reset and settled."""
    nt = len(env.tasks)
    ti = np.arange(nt)
    s0 = env.reset(ti, np.arange(nt), "standard")
    s1 = env.settle(s0, 10)
    return ti, s0, s1


def test_reset_is_deterministic(env, batch):
    ti, s0, _ = batch
    again = env.reset(ti, np.arange(len(ti)), "standard")
    assert np.array_equal(np.asarray(s0.data.qpos), np.asarray(again.data.qpos))
    other = env.reset(ti, np.arange(len(ti)) + 7, "standard")
    assert not np.array_equal(np.asarray(s0.data.qpos), np.asarray(other.data.qpos))
    # host init and device state agree bit for bit
    assert np.array_equal(np.asarray(s0.data.qpos[0]), env.init_qpos(int(ti[0]), 0, "standard"))


def test_host_reset_matches_reset(env, batch):
    """reset_host (no compile) gives reset's state, and the same state after a step."""
    ti, s0, _ = batch
    h = env.reset_host(ti, np.arange(len(ti)), "standard")
    assert jax.tree.structure(h) == jax.tree.structure(s0)
    for a, b in zip(jax.tree.leaves(h), jax.tree.leaves(s0)):
        assert a.shape == b.shape and a.dtype == b.dtype
    for f in ("qpos", "qvel", "ctrl", "act", "qacc_warmstart", "time"):
        assert np.array_equal(np.asarray(getattr(h.data, f)), np.asarray(getattr(s0.data, f))), f
    for f in ("xpos", "xquat", "geom_xpos", "site_xpos"):
        assert np.allclose(np.asarray(getattr(h.data, f)), np.asarray(getattr(s0.data, f)), atol=1e-5), f
    a = jnp.tile(jnp.asarray(NOOP, jnp.float32), (len(ti), 1))
    h1, r1 = env.step(h, a), env.step(s0, a)
    for f in ("qpos", "qvel"):
        assert np.allclose(np.asarray(getattr(h1.data, f)), np.asarray(getattr(r1.data, f)), atol=1e-5), f
    assert np.array_equal(np.asarray(env.success(h1)), np.asarray(env.success(r1)))


def test_settle_objects_rest(env, batch):
    ti, s0, s1 = batch
    p0 = np.asarray(env.object_positions(s0))
    p1 = np.asarray(env.object_positions(s1))
    assert np.isfinite(p1).all()
    drift = np.linalg.norm(p1 - p0, axis=-1)
    assert drift.max() < 0.004, drift  # nothing falls, slides or sinks more than 4 mm
    # objects on the table stay on it (z of the bottom within 3 mm of the top)
    on_table = np.abs(p0[..., 2] - 0.9) < 0.002
    assert on_table.any() and (np.abs(p1[..., 2] - 0.9)[on_table] < 0.003).all()
    assert not np.asarray(s1.done).any() and (np.asarray(s1.step) == 0).all()


def test_queries(env, batch):
    ti, _, s1 = batch
    pr = np.asarray(env.proprio(s1))
    assert pr.shape == (len(ti), 8) and pr.dtype == np.float32
    assert np.allclose(pr[:, :3], [-0.25, 0.0, 1.15], atol=0.01)  # home grip point
    assert np.allclose(pr[:, 3:6], 0.0, atol=0.02) and (pr[:, 7] == -1).all() and (pr[:, 6] > 0.15).all()
    assert env.object_positions(s1).shape == (len(ti), len(env.object_names), 3)
    assert env.object_names == ("moka pot", "red mug", "plate")
    assert env.success(s1).shape == (len(ti),)
    with pytest.raises(RuntimeError, match="set_observer"):
        env.observe(s1)
    env.set_observer(lambda e, s: {"n": s.step.shape[0]})
    assert env.observe(s1) == {"n": len(ti)}
    env.set_observer(None)


def test_step_moves_gripper(env, batch):
    ti, _, s1 = batch
    a = np.tile(np.array(NOOP, np.float32), (len(ti), 1))
    a[:, 2] = 1.0  # up
    a[:, 5] = 0.4  # roll about world z (yaw)
    s2 = env.step(s1, jnp.asarray(a))
    d = np.asarray(env.proprio(s2)) - np.asarray(env.proprio(s1))
    assert (d[:, 2] > 0.02).all() and (d[:, 2] < 0.05).all()
    assert (d[:, 5] > 0.05).all() and (d[:, 5] < 0.2).all()  # the rotation servo lags (~45% per step)
    assert (np.asarray(s2.step) == 1).all()


def test_expert_solves_scene(env, batch):
    ti, _, s1 = batch
    ex = make_expert(env, noise=0.05)
    es = ex.init(s1)
    st = s1
    key = jax.random.PRNGKey(0)
    phases = []
    for _ in range(90):
        key, k = jax.random.split(key)
        es, a, ph = ex.act(es, st, k)
        assert a.shape == (len(ti), 7) and float(jnp.abs(a).max()) <= 1.0
        st = env.step(st, a)
        phases.append(np.asarray(ph))
        if bool(np.asarray(st.success).all()):
            break
    assert np.asarray(st.success).all(), [t.instruction for t, s in zip(env.tasks, np.asarray(st.success)) if not s]
    phases = np.stack(phases)
    assert (np.diff(phases, axis=0) >= 0).all() and phases.max() == 3
    assert ex.phases(0) == list(env.tasks[0].plan) and len(ex.phases(0)) == 4


def test_step_keeps_state_types(env, batch):
    """The state a step returns has the dtypes, weak types and shapes it was given, so a host loop
    over env.step / expert.act compiles once (a weak-typed field once made every loop compile
    twice, and the simulation benchmark timed that second compilation as steps)."""
    import jax.tree_util as tu
    _, s0, s1 = batch

    def sig(t):
        return [(x.dtype, x.weak_type, x.shape) for x in tu.tree_leaves(t)]

    assert sig(s1) == sig(s0)  # settle ran the jitted step
    out = jax.eval_shape(env.step, s1, jnp.zeros((s1.step.shape[0], 7)))
    assert sig(out) == sig(s1)
    ex = make_expert(env)
    es = ex.init(s1)
    es2, _, _ = jax.eval_shape(ex.act, es, s1, jax.random.PRNGKey(0))
    assert sig(es2) == sig(es)
