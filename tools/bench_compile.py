"""Where a scene's time to its first decision goes: build, trace and lower, XLA compile, run.

    python tools/bench_compile.py --suite libero90 --scene kitchen_scene1 --batch 8 [--json FILE]
    python tools/bench_compile.py --suite libero90 --scene kitchen_scene1 living_room_scene2 --batch 256

For each scene: the time to build it (MuJoCo model, MJX model, renderer), then, for the two
programs a rollout compiles per scene (`SceneRunner`'s chunk of control steps and its renderer),
the time to trace and lower (`jit(...).lower`, Python), to compile (`.compile`, XLA), and one
call of the compiled program. In a many-scene rollout this is what each worker does before its
first decision (the policy's programs are shared across scenes through the compilation cache).
XLA's persistent compilation cache is not used here (this tool does not enable it), so every
compile is cold.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def bench_scene(suite: str, scene: str, batch: int, chunk: int) -> dict:
    from ecot_jax.config import SimConfig
    from ecot_jax.eval.harness import SceneRunner

    runner, build_s = _timed(lambda: SceneRunner(suite, scene, SimConfig(suite=suite)))
    n_tasks = len(runner.env.tasks)
    state = runner.env.reset_host(np.arange(batch) % n_tasks, np.arange(batch), "standard")
    actions = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (batch, chunk, 7)).astype(np.float32))
    ok = jnp.zeros((batch,), bool)
    programs = {
        "chunk": (runner._run_chunk, (state, actions, ok, np.int32(chunk))),
        "render": (runner.render, (state,)),
    }
    row = {"scene": scene, "batch": batch, "chunk_steps": chunk, "tasks": n_tasks, "build_s": build_s}
    for name, (fn, args) in programs.items():
        lowered, lower_s = _timed(lambda: fn.lower(*args))
        compiled, compile_s = _timed(lowered.compile)
        _, run_s = _timed(lambda: jax.block_until_ready(compiled(*args)))
        row[name] = {"lower_s": lower_s, "compile_s": compile_s, "run_s": run_s,
                     "hlo_chars": len(lowered.as_text())}
    row["total_s"] = build_s + sum(row[n]["lower_s"] + row[n]["compile_s"] for n in programs)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero90")
    p.add_argument("--scene", nargs="+", default=["kitchen_scene1"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--chunk", type=int, default=10, help="control steps per chunk (the VQ chunk: 10)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.batch < 1 or args.chunk < 1:
        p.error(f"--batch and --chunk must be >= 1, got {args.batch} and {args.chunk}")
    from ecot_jax.fsutil import atomic_write_json
    from ecot_jax.parallel import device_name  # results.json's device string
    from ecot_jax.sim.tasks import get_suite

    known = get_suite(args.suite).scenes
    bad = [s for s in args.scene if s not in known]
    if bad:
        p.error(f"--scene {', '.join(bad)}: not a scene of suite {args.suite}; its scenes: {', '.join(known)}")
    rows = [bench_scene(args.suite, s, args.batch, args.chunk) for s in args.scene]
    res = {"device": device_name(), "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}
    if args.json:
        atomic_write_json(args.json, res, indent=1)
    print(f"device {res['device']}, jax {res['jax']}, batch {args.batch}, chunk {args.chunk}")
    print(f"{'scene':24s} {'build':>6s} | {'chunk: lower':>12s} {'compile':>8s} {'run':>6s} | "
          f"{'render: lower':>13s} {'compile':>8s} {'run':>6s} | {'total':>6s}")
    for r in rows:
        c, g = r["chunk"], r["render"]
        print(f"{r['scene']:24s} {r['build_s']:6.1f} | {c['lower_s']:12.1f} {c['compile_s']:8.1f} {c['run_s']:6.2f} | "
              f"{g['lower_s']:13.1f} {g['compile_s']:8.1f} {g['run_s']:6.2f} | {r['total_s']:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
