"""Check the scripted expert on every task of a suite: `python -m ecot_jax.sim.check`.

    python -m ecot_jax.sim.check --suite core [--split standard|perturb|perturb_distractors|all ...]
        [--seeds 20] [--seed-start 0] [--scenes ...] [--workers N] [--json FILE [--resume]]

For each scene, all tasks x seeds run in one batch: reset (on the host), `sim.settle_steps` no-op steps,
then up to `sim.max_steps` expert steps (lax.scan chunks; stops when every episode is done);
an episode succeeds as soon as its goal holds. Several splits reuse one compiled program per
scene. `--workers N` runs the scenes in N processes (XLA compiles each scene's program on one
core, so on a many-core GPU host this divides the wall time about N-fold) and merges their
results. Prints a table per split; `--json` writes, atomically,
{"suite", "seeds", "seed_start", "splits": {split: {"mean", "tasks": [{"name", "scene",
"instruction", "expert_success", "episodes", "failed_seeds"}]}}, "scenes_done", "complete",
"control_steps_per_s"} and, for one split, also that split's "split" and "tasks" at the top
level. The file is rewritten after every finished scene (workers write their own parts the
same way), so an interrupted or timed-out check keeps what it finished and exits with code 2
naming the missing scenes; `--resume` with the same --json skips the scenes already there.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
import zlib
from typing import Optional

import jax
import numpy as np

from ecot_jax import config
from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_write_json
from ecot_jax.sim.episode import closed_loop_program
from ecot_jax.sim.tasks import SPLITS, get_suite, suite_names, uses_pool
from ecot_jax.workers import balance, run_all

CHUNK = 20


def make_chunk(env, expert, settle: int = 0):
    """One jitted program per scene: CHUNK control steps of the expert from step t0 of the
    episode (`sim.episode.closed_loop_program`: steps t < settle are the settling no-ops, and an
    episode that is done keeps its result), fn(state, expert_state, key, t0) -> (state,
    expert_state); the initial states come from `env.reset_host` (no compile)."""
    program = closed_loop_program(env, lambda e, st, _key, k, _t: expert.act(e, st, k), CHUNK, settle=settle,
                                  freeze_done=True, step_inputs=lambda key: jax.random.split(key, CHUNK))

    def chunk(state, es, key, t0):
        (state, es), _ = program(state, es, key, t0)
        return state, es

    chunk.settle = int(settle)
    return chunk


def run_scene(env, expert, seeds: np.ndarray, split: str, key, max_steps: int, settle: int, chunk=None):
    """Run every task of env x seeds; returns (success bool[n_tasks, n_seeds], control steps, seconds).

    The first chunk (which compiles, unless `chunk` was compiled before) is not timed."""
    chunk = chunk or make_chunk(env, expert, settle)
    if getattr(chunk, "settle", settle) != settle:
        raise ValueError(f"chunk program was made for settle={chunk.settle}, not {settle}")
    nt = len(env.tasks)
    ti = np.repeat(np.arange(nt), len(seeds))
    sd = np.tile(seeds, nt)
    state = env.reset_host(ti, sd, split)
    es = expert.init(state)
    t, steps_timed, t0 = 0, 0, None
    while t < settle + max_steps:
        key, k = jax.random.split(key)
        state, es = chunk(state, es, k, np.int32(t))
        done = np.asarray(state.done | state.success)
        if t0 is None:
            t0 = time.perf_counter()
        else:
            steps_timed += CHUNK
        t += CHUNK
        if t > settle and done.all():
            break
    dt = time.perf_counter() - t0
    succ = np.asarray(state.success).reshape(nt, len(seeds))
    return succ, steps_timed * len(ti), dt


def parse_splits(values: list[str]) -> list[str]:
    """--split's values (each a split, `all`, or a comma-separated list), each split once."""
    try:
        return list(config.parse_splits(",".join(values), "--split"))
    except config.ConfigError as e:
        raise UserError(str(e)) from None


def merge(parts: list[dict], scenes: list[str]) -> dict:
    """Merge worker results (same suite, seeds and splits) into one, rows in `scenes` order."""
    first = parts[0]
    order = {s: i for i, s in enumerate(scenes)}
    out = {k: first[k] for k in ("suite", "seeds", "seed_start")}
    out["splits"] = {}
    for split in first["splits"]:
        rows, seen = [], set()
        for r in (r for p in parts for r in p["splits"][split]["tasks"]):
            if r["name"] not in seen:  # a scene in the merged file and in a stopped worker's part
                seen.add(r["name"])
                rows.append(r)
        rows.sort(key=lambda r: order.get(r["scene"], len(order)))  # stable: task order within a scene kept
        mean = float(np.mean([r["expert_success"] for r in rows])) if rows else float("nan")
        out["splits"][split] = {"mean": mean, "tasks": rows}
    done = {s for p in parts for s in p.get("scenes_done", [])}
    out["scenes_done"] = [s for s in scenes if s in done] + sorted(done - set(scenes))
    out["complete"] = all(s in done for s in scenes)
    steps = sum(p.get("control_steps", 0) for p in parts)
    secs = sum(p.get("timed_seconds", 0.0) for p in parts)
    out["control_steps"], out["timed_seconds"] = steps, secs
    out["control_steps_per_s"] = steps / secs if secs > 0 else 0.0
    out["platform"] = first.get("platform")
    return out


def _run_workers(argv_base: list[str], groups: list[list[str]], tmpdir: str) -> tuple[list[dict], list[str]]:
    """Run the groups in worker processes; returns (their results, failure messages).

    Each worker writes its JSON after every scene, so a worker that fails or is interrupted
    still contributes the scenes it finished."""
    paths = [os.path.join(tmpdir, f"part{i}.json") for i in range(len(groups))]
    for path in paths:
        if os.path.exists(path):
            os.remove(path)
    failed = run_all([[sys.executable, "-m", "ecot_jax.sim.check", *argv_base, "--workers", "1", "--quiet",
                       "--json", path, "--scenes", *g] for path, g in zip(paths, groups)])
    parts = []
    for path in paths:
        if os.path.exists(path):
            with open(path) as f:
                parts.append(json.load(f))
    return parts, failed


def print_table(res: dict) -> None:
    for split, sres in res["splits"].items():
        rows = sres["tasks"]
        w = max(len(r["instruction"]) for r in rows)
        print(f"## split {split}: {res['suite']}, seeds {res['seed_start']}..{res['seed_start'] + res['seeds'] - 1}")
        print(f"{'scene':18s} {'task':{w}s} success  episodes")
        for r in rows:
            print(f"{r['scene']:18s} {r['instruction']:{w}s} {r['expert_success']:7.2f}  {r['episodes']:8d}")
        low = [r for r in rows if r["expert_success"] < 0.9]
        print(f"mean success {sres['mean']:.3f}; tasks below 0.90: {len(low)} of {len(rows)}")
    print(f"control steps/s {res['control_steps_per_s']:.1f} ({res.get('platform')}, summed over workers)")


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = make_parser("python -m ecot_jax.sim.check", "Run the scripted expert on every task of a suite.")
    p.add_argument("--suite", default=None, help="suite name (default: sim.suite)")
    p.add_argument("--split", nargs="+", default=None,
                   help=f"one or more of {', '.join(SPLITS)} (or a comma-separated list), or all (default: sim.split)")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--scenes", nargs="+", default=None, metavar="SCENE", help="only these scenes")
    p.add_argument("--workers", type=int, default=1, help="processes to spread the scenes over")
    p.add_argument("--quiet", action="store_true", help="no table (workers)")
    p.add_argument("--resume", action="store_true",
                   help="continue the results in --json FILE: skip the scenes it already holds")
    args = p.parse_args(argv)
    cfg = resolve_config(args, echo=False)
    suite = args.suite or cfg.sim.suite
    splits = parse_splits(args.split or [cfg.sim.split])
    if args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    try:
        st = get_suite(suite)
    except KeyError:
        raise UserError(f"--suite {suite!r} is not valid; choose one of {', '.join(suite_names())}") from None
    scenes = args.scenes or list(st.scenes)
    for s in scenes:
        if s not in st.scenes:
            raise UserError(f"--scenes {s!r} is not a scene of {suite}; valid: {', '.join(st.scenes)}")

    prev: list[dict] = []
    if args.resume:
        if not args.json:
            raise UserError("--resume needs --json FILE (the results to continue)")
        want = {"suite": suite, "seeds": int(args.seeds), "seed_start": int(args.seed_start), "splits": splits}
        # the merged file, and the parts of workers that were stopped before their merge
        pdir = args.json + ".parts"
        paths = [args.json] + ([os.path.join(pdir, f) for f in sorted(os.listdir(pdir)) if f.endswith(".json")]
                               if os.path.isdir(pdir) else [])
        for path in paths:
            if not os.path.exists(path):
                continue
            with open(path) as f:
                old = json.load(f)
            have = {"suite": old.get("suite"), "seeds": old.get("seeds"), "seed_start": old.get("seed_start"),
                    "splits": list(old.get("splits", {}))}
            if have != want:
                k = next(k for k in want if want[k] != have[k])
                raise UserError(f"--resume: {path} has {k}={have[k]!r}, this run has {k}={want[k]!r}; "
                                f"use the same settings or another --json")
            prev.append(old)
        if prev:
            prev = [merge(prev, scenes)]
    done = set(prev[0].get("scenes_done", [])) if prev else set()
    todo = [s for s in scenes if s not in done]

    def finish(parts: list[dict]) -> dict:
        res = merge(parts, scenes)
        if len(splits) == 1:
            res["split"] = splits[0]
            res["tasks"] = res["splits"][splits[0]]["tasks"]
        if args.json:
            atomic_write_json(args.json, res, indent=1)
        return res

    failed: list[str] = []
    if not todo:
        parts = prev
    elif args.workers > 1 and len(todo) > 1:
        weights = {s: sum(1 for t in st.tasks if t.scene == s) for s in todo}
        base = _strip(argv, {"--json", "--scenes", "--workers", "--resume"})
        base += ["--suite", suite, "--split", *splits]
        tmp = (args.json + ".parts") if args.json else tempfile.mkdtemp(prefix="ecot_check_")
        os.makedirs(tmp, exist_ok=True)
        new, failed = _run_workers(base, balance(weights, args.workers), tmp)
        parts = prev + new
        if not failed:
            shutil.rmtree(tmp, ignore_errors=True)
    else:
        try:
            parts = prev + [_check(cfg, suite, splits, todo, args.seeds, args.seed_start,
                                   on_scene=(lambda r: finish(prev + [r])) if args.json else None)]
        except KeyboardInterrupt:
            if args.json:
                print(f"interrupted: finished scenes are in {args.json}; continue with --resume", file=sys.stderr)
            raise
    if not parts:
        raise UserError("no scene finished: " + "; ".join(failed))
    res = finish(parts)
    if not args.quiet:
        print_table(res)
    if failed or not res["complete"]:
        missing = [s for s in scenes if s not in res["scenes_done"]]
        raise UserError(f"{len(missing)} scene(s) not checked ({', '.join(missing)}): " + "; ".join(failed)
                        + (f"; the finished ones are in {args.json}, continue with --resume" if args.json else ""))
    return 0


def _strip(argv: list[str], opts: set[str]) -> list[str]:
    """argv without the given options and their values (values run to the next --option)."""
    out, skip = [], False
    for a in argv:
        if a.startswith("--"):
            name = a.split("=", 1)[0]
            skip = name in opts or name in ("--suite", "--split")
            if skip:
                if "=" in a:
                    skip = False
                continue
        elif skip:
            continue
        out.append(a)
    return out


def _check(cfg, suite: str, splits: list[str], scenes: list[str], n_seeds: int, seed_start: int,
           on_scene=None) -> dict:
    """Check `scenes`; after each one, `on_scene(results so far)` (to save partial results)."""
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert

    seeds = np.arange(seed_start, seed_start + n_seeds)
    rows = {s: [] for s in splits}
    total_steps, total_time = 0, 0.0
    done: list[str] = []
    res: dict = {}
    for scene in scenes:
        t0 = time.perf_counter()
        built: dict[bool, tuple] = {}  # the perturb_distractors split's env holds the distractor pool
        for split in splits:
            if uses_pool(split) not in built:
                env = make_env(suite, scene, cfg.sim, distractors=uses_pool(split))
                ex = make_expert(env)
                built[uses_pool(split)] = env, ex, make_chunk(env, ex, cfg.sim.settle_steps)
            env, ex, chunk = built[uses_pool(split)]
            # the key depends on (seed_start, scene, split) only, so any scene subset or worker
            # split reproduces the same episodes
            key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed_start), _h(scene)), _h(split))
            succ, n, dt = run_scene(env, ex, seeds, split, key, cfg.sim.max_steps, cfg.sim.settle_steps, chunk)
            total_steps += n
            total_time += dt
            for i, t in enumerate(env.tasks):
                rows[split].append({"name": t.name, "scene": scene, "instruction": t.instruction,
                                    "expert_success": float(succ[i].mean()), "episodes": int(succ.shape[1]),
                                    "failed_seeds": [int(s) for s in seeds[~succ[i]]]})
        print(f"# {scene}: {len(env.tasks)} tasks x {len(seeds)} seeds x {len(splits)} split(s) in "
              f"{time.perf_counter() - t0:.1f}s", file=sys.stderr, flush=True)
        done.append(scene)
        res = {"suite": suite, "seeds": int(n_seeds), "seed_start": int(seed_start),
               "splits": {s: {"mean": float(np.mean([r["expert_success"] for r in rows[s]])), "tasks": list(rows[s])}
                          for s in splits},
               "scenes_done": list(done), "control_steps": int(total_steps), "timed_seconds": float(total_time),
               "control_steps_per_s": float(total_steps / total_time) if total_time > 0 else 0.0,
               "platform": jax.devices()[0].platform}
        if on_scene is not None:
            on_scene(res)
    return res


def _h(s: str) -> int:
    return zlib.crc32(s.encode()) & 0x7FFFFFFF


if __name__ == "__main__":
    sys.exit(main())
