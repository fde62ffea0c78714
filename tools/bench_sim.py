"""Benchmark the MJX env: physics and control steps per second vs batch size.

    python tools/bench_sim.py --suite core --scene kitchen_table --batch 16 256 8192 --steps 50 [--json FILE]
    python tools/bench_sim.py --expert ...   # time expert + env steps (the check loop) instead of random actions
    python tools/bench_sim.py --opt solver=cg --opt iterations=3 ...   # MuJoCo option overrides
    python tools/bench_sim.py --profile DIR ...   # jax.profiler trace of the timed call + top kernels

Each batch runs `--steps` control steps inside one jitted lax.scan (no host callbacks in
the hot loop), after a compile/warm-up call; control steps/s = batch * steps / seconds and
physics steps/s = control steps/s * substeps.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecot_jax.config import SimConfig  # noqa: E402
from ecot_jax.fsutil import atomic_write_json  # noqa: E402
from ecot_jax.parallel import device_name  # noqa: E402
from bench_util import Compiles  # noqa: E402


def bench(env, batch: int, steps: int, use_expert: bool, profile: str | None = None) -> dict:
    from ecot_jax.sim.expert import make_expert
    nt = len(env.tasks)
    ti = np.arange(batch) % nt
    state = env.reset_host(ti, np.arange(batch), "standard")  # no compile: the scan steps first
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
    if profile:
        d = os.path.join(profile, f"b{batch}")
        with jax.profiler.trace(d, create_perfetto_trace=True):
            s2, _ = run(s1, e1, jax.random.PRNGKey(2))
            jax.block_until_ready(s2.step)
        from bench_util import summarize
        summarize(d, steps * env.substeps)
    with Compiles() as c:
        t0 = time.perf_counter()
        s2, _ = run(s1, e1, jax.random.PRNGKey(1))
        jax.block_until_ready(s2.step)
        dt = time.perf_counter() - t0
    c.check("the timed steps")  # e.g. a weak-typed state field makes the second call compile again
    cps = batch * steps / dt
    return {"batch": batch, "steps": steps, "seconds": dt, "compile_s": compile_s, "control_steps_per_s": cps,
            "physics_steps_per_s": cps * env.substeps, "substeps": env.substeps,
            "finite": bool(np.isfinite(np.asarray(s2.data.qpos)).all())}


def apply_opts(mj_model, opts: list[str]) -> None:
    """Set MuJoCo options from KEY=VALUE strings (solver=newton|cg, iterations=N, ls_iterations=N, ...)."""
    import mujoco
    enums = {"solver": mujoco.mjtSolver, "cone": mujoco.mjtCone, "integrator": mujoco.mjtIntegrator}
    for kv in opts:
        k, _, v = kv.partition("=")
        if not hasattr(mj_model.opt, k):
            raise SystemExit(f"error: --opt {kv!r}: MjOption has no field {k!r}")
        if k in enums:
            names = {n.lower().replace("mjsol_", "").replace("mjcone_", "").replace("mjint_", ""): getattr(enums[k], n)
                     for n in dir(enums[k]) if n.startswith("mj")}
            if v.lower() not in names:
                raise SystemExit(f"error: --opt {kv!r}: valid values: {', '.join(sorted(names))}")
            setattr(mj_model.opt, k, names[v.lower()])
        else:
            setattr(mj_model.opt, k, type(getattr(mj_model.opt, k))(float(v)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="core")
    p.add_argument("--scene", default=None, help="default: the suite's first scene")
    p.add_argument("--batch", type=int, nargs="+", default=[16, 256])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--expert", action="store_true", help="drive with the scripted expert")
    p.add_argument("--physics-dt", type=float, default=None)
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE",
                   help="override a MuJoCo option, e.g. solver=cg, iterations=3, ls_iterations=4")
    p.add_argument("--disable", action="append", default=[], metavar="FLAG",
                   help="set a MuJoCo disable flag, e.g. eulerdamp, warmstart, filterparent")
    p.add_argument("--profile", default=None, metavar="DIR", help="write a jax.profiler trace per batch here")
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
    if args.opt or args.disable:
        import mujoco
        from mujoco import mjx
        apply_opts(env.mj_model, args.opt)
        for fl in args.disable:
            name = f"mjDSBL_{fl.upper()}"
            if not hasattr(mujoco.mjtDisableBit, name):
                raise SystemExit(f"error: --disable {fl!r}: no such MuJoCo disable flag")
            env.mj_model.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, name))
        env.mjx_model = mjx.put_model(env.mj_model, impl="jax")
    dev = device_name()
    print(f"# {args.suite}/{scene} on {dev}; ngeom {env.mj_model.ngeom}, "
          f"pairs {env.mj_model.npair}, nv {env.mj_model.nv}, substeps {env.substeps}, "
          f"solver {int(env.mj_model.opt.solver)} it {env.mj_model.opt.iterations} ls {env.mj_model.opt.ls_iterations}"
          f"{' ' + ' '.join(args.opt + args.disable) if args.opt or args.disable else ''}", flush=True)
    print(f"{'batch':>7s} {'control/s':>12s} {'physics/s':>12s} {'compile_s':>9s}")
    rows = []
    for b in args.batch:
        r = bench(env, b, args.steps, args.expert, args.profile)
        rows.append(r)
        print(f"{b:7d} {r['control_steps_per_s']:12.0f} {r['physics_steps_per_s']:12.0f} {r['compile_s']:9.1f}",
              flush=True)
    if args.json:
        out = {"suite": args.suite, "scene": scene, "device": dev,
               "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "expert": args.expert, "opts": args.opt, "disable": args.disable,
               "rows": rows}
        atomic_write_json(args.json, out, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
