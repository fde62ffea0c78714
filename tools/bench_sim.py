"""Benchmark the MJX env: physics and control steps per second vs batch size.

    python tools/bench_sim.py --suite core --scene kitchen_table --batch 16 256 8192 --steps 50 [--json FILE]
    python tools/bench_sim.py --expert ...   # time expert + env steps (the check loop) instead of random actions

Each batch runs `--steps` control steps inside one jitted lax.scan (no host callbacks in
the hot loop), after a compile/warm-up call; control steps/s = batch * steps / seconds and
physics steps/s = control steps/s * substeps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecot_jax.config import SimConfig  # noqa: E402


def bench(env, batch: int, steps: int, use_expert: bool) -> dict:
    from ecot_jax.sim.expert import make_expert
    nt = len(env.tasks)
    ti = np.arange(batch) % nt
    state = env.reset(ti, np.arange(batch), "standard")
    ex = make_expert(env) if use_expert else None
    es = ex.init(state) if ex else None

    @jax.jit
    def run(state, es, key):
        def body(c, k):
            st, e = c
            if ex is not None:
                e, a, _ = ex.act(e, st, k)
            else:
                a = jax.random.uniform(k, (batch, 7), minval=-1.0, maxval=1.0) * 0.3
            return (env.step(st, a), e), None

        (state, es), _ = jax.lax.scan(body, (state, es), jax.random.split(key, steps))
        return state, es

    t0 = time.perf_counter()
    s1, e1 = run(state, es, jax.random.PRNGKey(0))
    jax.block_until_ready(s1.step)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    s2, _ = run(s1, e1, jax.random.PRNGKey(1))
    jax.block_until_ready(s2.step)
    dt = time.perf_counter() - t0
    cps = batch * steps / dt
    return {"batch": batch, "steps": steps, "seconds": dt, "compile_s": compile_s, "control_steps_per_s": cps,
            "physics_steps_per_s": cps * env.substeps, "substeps": env.substeps,
            "finite": bool(np.isfinite(np.asarray(s2.data.qpos)).all())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="core")
    p.add_argument("--scene", default=None, help="default: the suite's first scene")
    p.add_argument("--batch", type=int, nargs="+", default=[16, 256])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--expert", action="store_true", help="drive with the scripted expert")
    p.add_argument("--physics-dt", type=float, default=None)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.tasks import get_suite
    try:
        suite = get_suite(args.suite)
    except KeyError as e:
        print(f"error: {e.args[0]}", file=sys.stderr)
        return 2
    scene = args.scene or suite.scenes[0]
    if scene not in suite.scenes:
        print(f"error: --scene {scene!r} not in suite {args.suite}; valid: {', '.join(suite.scenes)}", file=sys.stderr)
        return 2
    cfg = SimConfig() if args.physics_dt is None else SimConfig(physics_dt=args.physics_dt)
    env = make_env(args.suite, scene, cfg)
    dev = jax.devices()[0]
    print(f"# {args.suite}/{scene} on {dev.platform} ({dev.device_kind}); ngeom {env.mj_model.ngeom}, "
          f"pairs {env.mj_model.npair}, nv {env.mj_model.nv}, substeps {env.substeps}", flush=True)
    print(f"{'batch':>7s} {'control/s':>12s} {'physics/s':>12s} {'compile_s':>9s}")
    rows = []
    for b in args.batch:
        r = bench(env, b, args.steps, args.expert)
        rows.append(r)
        print(f"{b:7d} {r['control_steps_per_s']:12.0f} {r['physics_steps_per_s']:12.0f} {r['compile_s']:9.1f}",
              flush=True)
    if args.json:
        out = {"suite": args.suite, "scene": scene, "device": f"{dev.platform}:{dev.device_kind}",
               "jax": jax.__version__, "expert": args.expert, "rows": rows}
        d = os.path.dirname(os.path.abspath(args.json))
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
