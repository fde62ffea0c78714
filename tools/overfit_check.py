"""The single-task overfit check: a `tiny` `vla` trained on 10 demonstrations of one task must
replay it on evaluation seeds it never saw. Run it first, and again after any change to the
data, the tokenizers, the model or training: a pipeline that cannot overfit one task cannot
learn a suite (on 2 CPU cores it takes about 8 minutes).

    python tools/overfit_check.py                                  # kitchen_stove/turn_on_the_stove
    python tools/overfit_check.py --task kitchen_table/put_the_black_bowl_on_the_plate --steps 3000
    python tools/overfit_check.py --out /tmp/overfit --set model.patch=16    # try a change

Steps: generate `--demos` demonstrations of `--task` (the defaults: clean labels, noise in
execution only; demonstration seeds never overlap evaluation seeds) and `--heldout` more with
another seed; train `vla` for `--steps` steps (teacher-forced accuracy on the held-out
demonstrations logged as it goes); evaluate on `--seeds` seeds (0..N-1). Writes OUT/check.json
and exits 1 when the success is below `--min-success` (default 0.9), 0 otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DEFAULT_TASK = "kitchen_stove/turn_on_the_stove"


def overfit_check(task: str = DEFAULT_TASK, suite: str = "core", demos: int = 10, heldout: int = 3,
                  steps: int = 2000, seeds: int = 10, out: str = "runs/overfit_check", sets: tuple[str, ...] = (),
                  min_success: float = 0.9) -> dict:
    from ecot_jax.errors import UserError
    from ecot_jax.config import load_config
    from ecot_jax.data.generate import generate_dataset
    from ecot_jax.fsutil import atomic_write_text
    from ecot_jax.rollout import evaluate
    from ecot_jax.train import train

    cfg = load_config("tiny", overrides=[f"sim.suite={suite}", f"train.steps={steps}", "recipe.name=vla",
                                         f"eval.seeds={seeds}", f"eval.tasks=[{json.dumps(task)}]",
                                         "eval.split=standard", *sets])
    from ecot_jax.sim.tasks import get_suite

    try:
        get_suite(suite).check_task_names([task])
    except ValueError as e:
        raise UserError(f"--task: {e}") from None
    os.makedirs(out, exist_ok=True)
    times = {}
    data, held = os.path.join(out, "data"), os.path.join(out, "heldout")
    t0 = time.time()
    for path, n, seed in ((data, demos, 0), (held, heldout, 1)):
        if not os.path.exists(os.path.join(path, "info.json")):
            generate_dataset(suite, n, path, cfg, tasks=[task], seed=seed, progress=False)
    times["generate_s"] = time.time() - t0
    run = os.path.join(out, "run")
    t0 = time.time()
    cfg = cfg.replace(out=run, data=dataclasses.replace(cfg.data, heldout_path=held))
    summary = train(cfg, data_dir=data, resume=True)
    times["train_s"] = time.time() - t0
    t0 = time.time()
    res = evaluate(cfg.replace(out=None), policy_kind="checkpoint", checkpoint=run, out=os.path.join(run, "eval"),
                   progress=False)
    times["evaluate_s"] = time.time() - t0
    with open(os.path.join(run, "metrics.jsonl")) as f:
        held_l0 = [r["heldout_action_acc_l0"] for r in map(json.loads, f) if "heldout_action_acc_l0" in r]
    success = res["splits"]["standard"]["mean"]
    report = {"task": task, "suite": suite, "demos": demos, "steps": steps, "seeds": seeds, "sets": list(sets),
              "success": success, "episodes": res["splits"]["standard"]["episodes"],
              "heldout_first_token_acc": held_l0[-1] if held_l0 else None,
              "train_first_token_acc": summary["metrics"].get("action_acc_l0"), **times,
              "passed": success >= min_success, "min_success": min_success}
    atomic_write_text(os.path.join(out, "check.json"), json.dumps(report, indent=1))
    return report


def main(argv=None) -> int:
    from ecot_jax.cli import main_wrapper

    @main_wrapper
    def run(argv):
        p = argparse.ArgumentParser(prog="python tools/overfit_check.py", description=__doc__.split("\n\n")[0],
                                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("--task", default=DEFAULT_TASK)
        p.add_argument("--suite", default="core")
        p.add_argument("--demos", type=int, default=10, help="training demonstrations")
        p.add_argument("--heldout", type=int, default=3, help="held-out demonstrations (teacher-forced accuracy)")
        p.add_argument("--steps", type=int, default=2000)
        p.add_argument("--seeds", type=int, default=10, help="evaluation seeds")
        p.add_argument("--min-success", type=float, default=0.9)
        p.add_argument("--out", default="runs/overfit_check")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
        a = p.parse_args(argv)
        r = overfit_check(a.task, a.suite, a.demos, a.heldout, a.steps, a.seeds, a.out, tuple(a.set), a.min_success)
        print(f"{r['task']}: success {100 * r['success']:.0f}% on {r['episodes']} unseen seeds (need "
              f"{100 * r['min_success']:.0f}%); first action token {r['heldout_first_token_acc']:.3f} held-out, "
              f"{r['train_first_token_acc']:.3f} train; generate {r['generate_s']:.0f} s, train {r['train_s']:.0f} s, "
              f"evaluate {r['evaluate_s']:.0f} s -> {'PASS' if r['passed'] else 'FAIL'} ({a.out}/check.json)")
        return 0 if r["passed"] else 1

    return run(argv)


if __name__ == "__main__":
    raise SystemExit(main())
