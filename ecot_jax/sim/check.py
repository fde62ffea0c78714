"""Check the scripted expert on every task of a suite: `python -m ecot_jax.sim.check`.

    python -m ecot_jax.sim.check --suite core [--split standard] [--seeds 20] [--seed-start 0] [--json FILE]

For each scene, all tasks x seeds run in one batch: reset, `sim.settle_steps` no-op steps,
then up to `sim.max_steps` expert steps (lax.scan chunks; stops when every episode is done);
an episode succeeds as soon as its goal holds. Prints a table; `--json` writes
{"suite", "split", "seeds", "seed_start", "tasks": [{"name", "scene", "instruction",
"expert_success", "episodes"}], "control_steps_per_s"} atomically.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from typing import Optional

import jax
import numpy as np

from ecot_jax.cli import UserError, main_wrapper, make_parser, resolve_config
from ecot_jax.sim.tasks import SPLITS, get_suite, suite_names

CHUNK = 20


def run_scene(env, expert, seeds: np.ndarray, split: str, key, max_steps: int, settle: int):
    """Run every task of env x seeds; returns (success bool[n_tasks, n_seeds], control steps, seconds)."""
    nt = len(env.tasks)
    ti = np.repeat(np.arange(nt), len(seeds))
    sd = np.tile(seeds, nt)
    state = env.reset(ti, sd, split)
    state = env.settle(state, settle)
    es = expert.init(state)

    @jax.jit
    def chunk(state, es, key):
        def body(c, k):
            st, e = c
            e, a, _ = expert.act(e, st, k)
            return (env.step(st, a), e), None

        (state, es), _ = jax.lax.scan(body, (state, es), jax.random.split(key, CHUNK))
        return state, es

    steps = 0
    t0 = None
    while steps < max_steps:
        key, k = jax.random.split(key)
        state, es = chunk(state, es, k)
        done = np.asarray(state.done | state.success)
        if t0 is None:  # exclude the first chunk (compilation) from the timing
            t0 = time.perf_counter()
            steps_timed = 0
        else:
            steps_timed += CHUNK
        steps += CHUNK
        if done.all():
            break
    dt = time.perf_counter() - t0
    succ = np.asarray(state.success).reshape(nt, len(seeds))
    return succ, steps_timed * len(ti), dt


def _write_json(path: str, obj) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".check_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = make_parser("python -m ecot_jax.sim.check", "Run the scripted expert on every task of a suite.")
    p.add_argument("--suite", default=None, help="suite name (default: sim.suite)")
    p.add_argument("--split", default=None, help=f"one of {', '.join(SPLITS)} (default: sim.split)")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--scenes", nargs="*", default=None, help="only these scenes")
    args = p.parse_args(argv)
    cfg = resolve_config(args, echo=False)
    suite = args.suite or cfg.sim.suite
    split = args.split or cfg.sim.split
    if split not in SPLITS:
        raise UserError(f"--split {split!r} is not valid; choose one of {', '.join(SPLITS)}")
    if args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    try:
        st = get_suite(suite)
    except KeyError:
        raise UserError(f"--suite {suite!r} is not valid; choose one of {', '.join(suite_names())}") from None
    scenes = args.scenes or list(st.scenes)
    for s in scenes:
        if s not in st.scenes:
            raise UserError(f"--scenes {s!r} is not a scene of {suite}; valid: {', '.join(st.scenes)}")
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert

    seeds = np.arange(args.seed_start, args.seed_start + args.seeds)
    rows = []
    total_steps, total_time = 0, 0.0
    key = jax.random.PRNGKey(args.seed_start)
    for scene in scenes:
        t0 = time.perf_counter()
        env = make_env(suite, scene, cfg.sim)
        ex = make_expert(env)
        key, k = jax.random.split(key)
        succ, n, dt = run_scene(env, ex, seeds, split, k, cfg.sim.max_steps, cfg.sim.settle_steps)
        total_steps += n
        total_time += dt
        for i, t in enumerate(env.tasks):
            rows.append({"name": t.name, "scene": scene, "instruction": t.instruction,
                         "expert_success": float(succ[i].mean()), "episodes": int(succ.shape[1])})
        print(f"# {scene}: {len(env.tasks)} tasks x {len(seeds)} seeds in {time.perf_counter() - t0:.1f}s",
              file=sys.stderr, flush=True)
    rate = total_steps / total_time if total_time > 0 else 0.0
    w = max(len(r["instruction"]) for r in rows)
    print(f"{'scene':18s} {'task':{w}s} success  episodes")
    for r in rows:
        print(f"{r['scene']:18s} {r['instruction']:{w}s} {r['expert_success']:7.2f}  {r['episodes']:8d}")
    print(f"mean success {np.mean([r['expert_success'] for r in rows]):.3f}; "
          f"control steps/s {rate:.1f} ({jax.devices()[0].platform})")
    out = {"suite": suite, "split": split, "seeds": int(args.seeds), "seed_start": int(args.seed_start),
           "tasks": rows, "control_steps_per_s": float(rate)}
    if args.json:
        _write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
