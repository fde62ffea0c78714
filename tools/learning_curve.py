"""Learning curves of a training run: each kept checkpoint's teacher-forced accuracy on
held-out demonstrations and its success in the simulator, against the training step.

    python tools/learning_curve.py runs/vla --heldout data/heldout --seeds 10
    python tools/learning_curve.py runs/vla --steps 500 1000 2000 --split standard,perturb --tasks T1 T2

For every checkpoint step under RUN/checkpoints (or those given with --steps):
- teacher-forced metrics (the training step's metrics, without a gradient) on a fixed set of
  `--samples` held-out steps (`--heldout DIR`, default the run's `data.heldout_path`; with
  neither, the run's own training data, marked as such), laid out by the recipe of the
  step's stage; `action_acc_l0` is the first action token's accuracy, the headline metric;
- success on `--seeds` evaluation seeds per task (`rollout`'s protocol and results), in one
  process, so the scenes compile once for all steps.

Writes OUT (default RUN/curve): `curve.json` (one record per step, plus the run's logged
training metrics), `curve.md` and `curve.png` (first-token accuracy, train and held-out, and
success against steps). Keep enough checkpoints when training (`--set
train.keep_checkpoints=20 --set train.ckpt_every=250`) to have a curve.

    python tools/learning_curve.py --compare runs/a runs/b runs/c --out cmp.png

compares runs without evaluating anything: the held-out first-token accuracy each logged
while training (`data.heldout_path`), one line per run, with the success of each run's latest
evaluation (RUN/eval/results.json) in the legend; `cmp.md` beside it tabulates both.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ecot_jax.fsutil import atomic_file  # noqa: E402

HEADLINE = "action_acc_l0"


def stage_of(step: int, stages: list[tuple[str, int]]) -> str:
    """The name of the training stage that global step `step` (a checkpoint after `step`
    optimiser steps) belongs to."""
    end = 0
    for name, n in stages:
        end += n
        if step <= end:
            return name
    return stages[-1][0]


def logged_metrics(run: str) -> list[dict]:
    """The run's metrics.jsonl records (training and held-out)."""
    path = os.path.join(run, "metrics.jsonl")
    out = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
    return out


def learning_curve(run: str, heldout: str | None = None, seeds: int = 10, seed_start: int = 0,
                   split: str = "standard", tasks: list[str] | None = None, steps: list[int] | None = None,
                   mode: str | None = None, samples: int = 256, out: str | None = None, success: bool = True,
                   progress: bool = True, overrides: list[str] | None = None) -> dict:
    """Evaluate the run's checkpoints (see the module docstring); returns the curve dict.
    `overrides` (`a.b=c`) change the evaluation's config (e.g. sim.max_steps=200)."""
    import dataclasses

    from ecot_jax import recipes
    from ecot_jax.errors import UserError
    from ecot_jax.fsutil import atomic_write_text
    from ecot_jax.eval.policy import CheckpointPolicy
    from ecot_jax.rollout import evaluate
    from ecot_jax.tokenize.cache import Tokenizers
    from ecot_jax.train import HeldoutEval

    policy = CheckpointPolicy(run, mode=mode)
    cfg = policy.cfg
    have = policy.steps()
    todo = have if not steps else steps
    missing = [s for s in todo if s not in have]
    if missing:
        raise UserError(f"--steps {missing}: not checkpoints of {run}; its steps: {', '.join(map(str, have))}")
    heldout = heldout or cfg.data.heldout_path
    source = "heldout" if heldout else "train"
    data = heldout or cfg.data.path
    out = out or os.path.join(policy.run_dir, "curve")
    os.makedirs(out, exist_ok=True)
    codec = policy.codec
    toks = Tokenizers(text=policy.text, action=codec.vq if codec.kind == "vq" else codec.bins_tok, action_codes=None,
                      text_dir="", action_dir="")
    stages = recipes.stages(cfg.recipe.name, cfg.train, cfg.recipe)
    mult = recipes.batch_multiplier(cfg.recipe.name)
    evals: dict[str, HeldoutEval] = {}
    ev = dataclasses.replace(cfg.eval, seeds=seeds, seed_start=seed_start, split=split,
                             tasks=tuple(tasks or cfg.eval.tasks), workers=1, video=0)
    ecfg = cfg.replace(eval=ev, out=None)
    from ecot_jax.config import apply_override, check_values

    for ov in overrides or []:
        ecfg = apply_override(ecfg, ov)
    check_values(ecfg)
    records = []
    for step in todo:
        t0 = time.perf_counter()
        policy.load_step(step)
        stage = stage_of(step, stages)
        if stage not in evals:
            layout_fn = recipes.make_layout_fn(cfg.recipe.name, policy.text, cfg.recipe,
                                               stage=stage if cfg.recipe.name == "pretrain" else None)
            evals[stage] = HeldoutEval(data, cfg, toks, policy.stats, layout_fn, policy.model, policy.mesh, samples,
                                       cfg.train.batch_size * mult)
        rec = {"step": step, "stage": stage, "teacher_forced_on": source,
               **{f"tf_{k}": v for k, v in evals[stage](policy.train_params).items()}}
        if success and (cfg.recipe.name != "pretrain" or stage == stages[-1][0]):
            res = evaluate(ecfg, "checkpoint", policy=policy, out=os.path.join(out, f"step_{step}"),
                           progress=progress, batch1_timing=False)
            rec["success"] = {s: r["mean"] for s, r in res["splits"].items()}
            rec["success_stderr"] = {s: r["stderr"] for s, r in res["splits"].items()}
            rec["success_stderr_tasks"] = {s: r.get("stderr_tasks") for s, r in res["splits"].items()}
            rec["episodes"] = {s: r["episodes"] for s, r in res["splits"].items()}
            # the task is the statistical unit: its success rates, for a clustered standard error
            rec["task_success"] = {s: {t: v["successes"] / max(v["trials"], 1) for t, v in r["tasks"].items()}
                                   for s, r in res["splits"].items()}
        rec["seconds"] = time.perf_counter() - t0
        records.append(rec)
        print(f"step {step}: first action token {rec['tf_' + HEADLINE]:.3f} ({source})"
              + (f", success {', '.join(f'{s} {100 * v:.1f}%' for s, v in rec['success'].items())}"
                 if "success" in rec else ""), flush=True)
    curve = {"run": policy.run_dir, "recipe": cfg.recipe.name, "mode": policy.mode, "teacher_forced_on": data,
             "teacher_forced_source": source, "samples": samples, "seeds": seeds, "seed_start": seed_start,
             "split": split, "tasks": list(ev.tasks), "records": records,
             "logged": [r for r in logged_metrics(policy.run_dir) if HEADLINE in r or f"heldout_{HEADLINE}" in r]}
    atomic_write_text(os.path.join(out, "curve.json"), json.dumps(curve, indent=1))
    atomic_write_text(os.path.join(out, "curve.md"), curve_markdown(curve))
    plot_curve(curve, os.path.join(out, "curve.png"))
    print(f"wrote {out}/curve.json, curve.md, curve.png")
    return curve


def curve_markdown(curve: dict) -> str:
    splits = sorted({s for r in curve["records"] for s in r.get("success", {})})
    lines = [f"# Learning curve: {curve['run']}", "",
             f"recipe {curve['recipe']}, mode {curve['mode']}; teacher-forced on {curve['teacher_forced_on']} "
             f"({curve['teacher_forced_source']}, {curve['samples']} samples); success on seeds "
             f"{curve['seed_start']}..{curve['seed_start'] + curve['seeds'] - 1}", "",
             "| step | stage | first action token | all action tokens | loss | "
             + " | ".join(f"success {s} (%, s.e. over tasks)" for s in splits) + " |",
             "|---|---|---|---|---|" + "---|" * len(splits)]
    for r in curve["records"]:
        cells = [f"{100 * r['success'][s]:.1f} ± {100 * (r.get('success_stderr_tasks', {}).get(s) or r['success_stderr'][s]):.1f}"
                 if s in r.get("success", {}) else "-" for s in splits]
        lines.append(f"| {r['step']} | {r['stage']} | {r.get('tf_action_acc_l0', math.nan):.3f} | "
                     f"{r.get('tf_action_acc', math.nan):.3f} | {r.get('tf_loss', math.nan):.3f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_curve(curve: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    logged = [r for r in curve["logged"] if HEADLINE in r]
    if logged:
        ax1.plot([r["step"] for r in logged], [r[HEADLINE] for r in logged], color="0.7", lw=1,
                 label="train batches (logged)")
    held = [r for r in curve["logged"] if f"heldout_{HEADLINE}" in r]
    if held:
        ax1.plot([r["step"] for r in held], [r[f"heldout_{HEADLINE}"] for r in held], "C1-", lw=1,
                 label="held-out (logged)")
    recs = curve["records"]
    ax1.plot([r["step"] for r in recs], [r.get(f"tf_{HEADLINE}", math.nan) for r in recs], "C0o-",
             label=f"checkpoints ({curve['teacher_forced_source']})")
    ax1.set_xlabel("step")
    ax1.set_ylabel("first action token accuracy")
    ax1.set_ylim(0, 1)
    ax1.legend(fontsize=8)
    for i, s in enumerate(sorted({s for r in recs for s in r.get("success", {})})):
        pts = [r for r in recs if s in r.get("success", {})]
        # error bars: the standard error over tasks (outcomes cluster by task), else over episodes
        err = [r.get("success_stderr_tasks", {}).get(s) or r["success_stderr"][s] for r in pts]
        ax2.errorbar([r["step"] for r in pts], [100 * r["success"][s] for r in pts],
                     yerr=[100 * e for e in err], fmt="o-", color=f"C{i}", label=s, capsize=3)
    ax2.set_xlabel("step")
    ax2.set_ylabel(f"success % ({curve['seeds']} seeds per task; s.e. over tasks)")
    ax2.set_ylim(0, 100)
    ax2.legend(fontsize=8)
    fig.suptitle(f"{os.path.basename(curve['run'].rstrip('/'))}: {curve['recipe']} ({curve['mode']})", fontsize=10)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def compare_runs(runs: list[str], out: str, metric: str = f"heldout_{HEADLINE}") -> list[dict]:
    """Overlay the logged held-out curves of several runs (see the module docstring); `out` is
    the plot's path (".png" is added when it has no image extension)."""
    if os.path.splitext(out)[1].lower() not in (".png", ".pdf", ".svg"):
        out += ".png"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ecot_jax.errors import UserError
    from ecot_jax.fsutil import atomic_write_text

    rows = []
    fig, ax = plt.subplots(figsize=(9, 4.2))
    colours = plt.get_cmap("tab20" if len(runs) > 10 else "tab10")
    for i, run in enumerate(runs):
        pts = [(r["step"], r[metric]) for r in logged_metrics(run) if metric in r]
        if not pts:
            raise UserError(f"{run}: its metrics.jsonl has no {metric} (train it with data.heldout_path set)")
        res_path = os.path.join(run, "eval", "results.json")
        succ = None
        if os.path.exists(res_path):
            with open(res_path) as f:
                succ = {s: r["mean"] for s, r in json.load(f)["splits"].items()}
        name = os.path.basename(run.rstrip("/"))
        label = name + (f" ({', '.join(f'{100 * v:.0f}%' for v in succ.values())})" if succ else "")
        ax.plot(*zip(*pts), "-", color=colours(i % colours.N), lw=1.5, label=label)
        rows.append({"run": run, "name": name, "final_step": pts[-1][0], "final": pts[-1][1],
                     "best": max(v for _, v in pts), "success": succ})
    ax.set_xlabel("step")
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, title="run (success)", title_fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    with atomic_file(out) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    lines = [f"| run | {metric} at the end (step) | best | success |", "|---|---|---|---|"]
    for r in rows:
        succ = ", ".join(f"{s} {100 * v:.0f}%" for s, v in r["success"].items()) if r["success"] else "-"
        lines.append(f"| {r['name']} | {r['final']:.3f} ({r['final_step']}) | {r['best']:.3f} | {succ} |")
    atomic_write_text(os.path.splitext(out)[0] + ".md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main(argv=None) -> int:
    from ecot_jax.cli import main_wrapper

    @main_wrapper
    def run(argv):
        p = argparse.ArgumentParser(prog="python tools/learning_curve.py", description=__doc__.split("\n")[0],
                                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("run", nargs="?", help="a training output directory (with checkpoints/ and assets/)")
        p.add_argument("--compare", nargs="+", default=None, metavar="RUN",
                       help="overlay these runs' logged held-out curves into --out (a .png) instead")
        p.add_argument("--heldout", default=None, metavar="DIR",
                       help="held-out demonstrations (default: the run's data.heldout_path, else its training data)")
        p.add_argument("--seeds", type=int, default=10, help="evaluation seeds per task (0: no success evaluation)")
        p.add_argument("--seed-start", type=int, default=0)
        p.add_argument("--split", default="standard", help="split(s), as rollout's --split")
        p.add_argument("--tasks", nargs="+", default=None, help="task names (default: the run's eval.tasks, else all)")
        p.add_argument("--steps", nargs="+", type=int, default=None, help="checkpoint steps (default: all kept)")
        p.add_argument("--mode", default=None, help="decoding mode (default: the recipe's own)")
        p.add_argument("--samples", type=int, default=256, help="held-out samples for the teacher-forced metrics")
        p.add_argument("--out", default=None, help="output directory (default: RUN/curve)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="change the evaluation's config, e.g. sim.max_steps=200 (repeatable)")
        a = p.parse_args(argv)
        from ecot_jax.errors import UserError

        if a.compare:
            compare_runs(a.compare, a.out or "compare.png")
            return 0
        if not a.run:
            raise UserError("give a training run directory, or --compare RUN...")
        if a.seeds < 0 or a.samples < 1:
            raise UserError(f"--seeds {a.seeds} must be >= 0 and --samples {a.samples} >= 1")
        if not os.path.isdir(os.path.join(a.run, "checkpoints")):
            raise UserError(f"{a.run}: no checkpoints/ directory (not a training run)")
        learning_curve(a.run, heldout=a.heldout, seeds=max(a.seeds, 1), seed_start=a.seed_start, split=a.split,
                       tasks=a.tasks, steps=a.steps, mode=a.mode, samples=a.samples, out=a.out,
                       success=a.seeds > 0, overrides=a.set)
        return 0

    return run(argv)


if __name__ == "__main__":
    raise SystemExit(main())
