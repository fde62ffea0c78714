"""How much of a reasoning policy's text repeats between consecutive decisions of a rollout:
the acceptance of speculative decoding drafted from each env's previous decision
(`eval.speculate`, model/speculative.py), on a trained run, with every decision checked
against plain greedy decoding on the same images.

Each decision runs both decoders (plain, then speculative with the env's previous tokens as
the reference) and counts the tokens generated, the verify passes, and whether the tokens
differ. Reports tokens per verify pass (the plain loop: 1) and the time of each decoder.

    python tools/spec_acceptance.py --checkpoint runs/core_ecot --scene kitchen_stove --seeds 2 --speculate 4
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecot_jax.cli import main_wrapper  # noqa: E402
from ecot_jax.errors import UserError  # noqa: E402
from ecot_jax.eval.harness import SceneRunner, run_episodes  # noqa: E402
from ecot_jax.eval.policy import CheckpointPolicy  # noqa: E402


class Paired:
    """The speculative policy, with each decision also decoded plainly and compared."""

    def __init__(self, spec: CheckpointPolicy, plain: CheckpointPolicy):
        self.spec, self.plain = spec, plain
        self.chunk, self.uses_state = spec.chunk, False
        self.rows: list[dict] = []

    def reset_history(self):
        self.spec.reset_history()

    def __call__(self, images, instructions, rng):
        t0 = time.perf_counter()
        p = self.plain(images, instructions, rng)
        jax.block_until_ready(p.actions)
        t1 = time.perf_counter()
        s = self.spec(images, instructions, rng)
        jax.block_until_ready(s.actions)
        t2 = time.perf_counter()
        same = bool(np.array_equal(np.asarray(p.info["generated"]), np.asarray(s.info["generated"]))
                    and np.array_equal(p.actions, s.actions))
        self.rows.append(dict(tokens=int(np.max(s.info["tokens"])), steps=s.info["verify_steps"],
                              plain_s=t1 - t0, spec_s=t2 - t1, same=same))
        return s


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a trained reasoning run (e.g. recipe ecot)")
    p.add_argument("--scene", required=True, help="a scene of the run's suite")
    p.add_argument("--tasks", type=int, default=2, help="the scene's first N tasks")
    p.add_argument("--seeds", type=int, default=1, help="episodes per task (one wave: tasks x seeds envs)")
    p.add_argument("--speculate", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=0, help="episode length (0: the run's sim.max_steps)")
    args = p.parse_args(argv)
    if args.speculate < 1 or args.tasks < 1 or args.seeds < 1:
        raise UserError("--speculate, --tasks and --seeds must be >= 1")
    spec = CheckpointPolicy(args.checkpoint, mode="reason", speculate=args.speculate)
    plain = CheckpointPolicy(args.checkpoint, mode="reason")
    sim = spec.cfg.sim
    if args.max_steps:
        sim = dataclasses.replace(sim, max_steps=args.max_steps)
    runner = SceneRunner(spec.cfg.sim.suite, args.scene, sim)
    tix = np.repeat(np.arange(min(args.tasks, len(runner.env.tasks))), args.seeds).astype(np.int32)
    seeds = np.tile(np.arange(args.seeds), len(set(tix.tolist()))).astype(np.int32)
    pol = Paired(spec, plain)
    res = run_episodes(runner, pol, tix, seeds, "standard")
    rows = pol.rows[2:]  # the first two calls compile (plain, then speculative)
    spec_rows = [r for r in rows if r["steps"]]
    toks = sum(r["tokens"] - 1 for r in spec_rows)  # the prefill chooses token 0
    steps = sum(r["steps"] for r in spec_rows)
    print(f"{args.checkpoint} scene {args.scene}: {len(tix)} envs, {res['decisions']} decisions, "
          f"success {int(np.sum(res['success']))}/{len(tix)}")
    print(f"identical tokens and actions in {sum(r['same'] for r in pol.rows)}/{len(pol.rows)} decisions")
    if steps:
        print(f"speculate={args.speculate}: {toks / steps:.2f} tokens per verify pass (plain: 1) over "
              f"{len(spec_rows)} drafted decisions, {np.mean([r['tokens'] for r in spec_rows]):.1f} tokens "
              f"per decision (longest row)")
    print(f"median ms per decision: plain {1e3 * np.median([r['plain_s'] for r in rows]):.1f}, "
          f"speculative {1e3 * np.median([r['spec_s'] for r in rows]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
