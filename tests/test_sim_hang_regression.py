"""Regression test for the jax 0.10.x run-time hang of a jitted vmap(mjx.step) at batch >= 16.

Runs in a subprocess with a timeout: 50 calls of a jitted, vmapped physics step at batch 16
on a core scene must all return (the hang showed after a few calls and never returned).
"""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import time, numpy as np, jax, jax.numpy as jnp
    from mujoco import mjx
    from ecot_jax.sim.env import make_env
    env = make_env("core", "kitchen_table", distractors=True)
    B = 16
    st = env.reset(np.arange(B) % len(env.tasks), np.arange(B), "perturb_distractors")
    step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
    d = st.data
    for i in range(50):
        d = step(env.mjx_model, d)
        jax.block_until_ready(d.qpos)
    assert np.isfinite(np.asarray(d.qpos)).all()
    print("OK", jax.__version__, float(d.time[0]))
""")


def test_batched_mjx_step_does_not_hang():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]),
               JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=root, env=env, capture_output=True, text=True,
                           timeout=900)
    except subprocess.TimeoutExpired:
        raise AssertionError("50 batched mjx.step calls did not finish in 900 s: the jax/MJX hang is back "
                             "(pin jax < 0.10 on the CPU)") from None
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OK" in r.stdout
