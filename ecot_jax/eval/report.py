"""What an evaluation reports: per-task tallies and per-split means (`tally`, `split_summary`),
the merge of parts evaluated apart (`merge_results`: rollout's workers), results.json and
results.md (`write_results`), annotated videos (`write_videos`), the batch-1 timing sample,
and a study's report in the paper's table layout with its plot (`build_report`: the sweep's).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from typing import Optional

import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw

from ecot_jax import recipes
from ecot_jax.config import SPLIT_LABELS, SPLITS
from ecot_jax.data import schema
from ecot_jax.fsutil import atomic_file, atomic_savez, atomic_write_text

EXPERT_BATCH1 = {"decision_latency_batch1_s": None, "decision_hz_batch1": None, "control_hz_batch1": None}
SAMPLE_FILE = "timing_sample.npz"  # the first decision's image and instruction, for batch-1 timing


def tally(per_task: dict, task_names: list[str], success) -> None:
    for name, ok in zip(task_names, success):
        rec = per_task.setdefault(name, {"successes": 0, "trials": 0})
        rec["successes"] += int(ok)
        rec["trials"] += 1


def split_summary(per_task: dict) -> dict:
    """A split's record from its per-task tallies: the mean over its episodes, its binomial
    standard error over episodes (`stderr`), and `stderr_tasks`, the standard error of the mean
    of the tasks' success rates (outcomes cluster by task: with many tasks, the task is the
    statistical unit; None with one task)."""
    succ = sum(r["successes"] for r in per_task.values())
    trials = sum(r["trials"] for r in per_task.values())
    m = succ / max(trials, 1)
    return {"mean": m, "stderr": math.sqrt(m * (1 - m) / max(trials, 1)), "stderr_tasks": task_stderr(per_task),
            "episodes": trials, "tasks": dict(sorted(per_task.items()))}


def task_stderr(per_task: dict) -> Optional[float]:
    """The standard error of the mean of the tasks' success rates (None for fewer than 2 tasks)."""
    rates = [r["successes"] / r["trials"] for r in per_task.values() if r["trials"]]
    if len(rates) < 2:
        return None
    return float(np.std(rates, ddof=1) / math.sqrt(len(rates)))


def merge_results(parts: list[dict], wall: float) -> dict:
    """Merge the results.json of workers that evaluated disjoint task sets."""
    first = parts[0]
    results = {k: v for k, v in first.items() if k not in ("splits", "timing")}
    results["splits"] = {}
    for split in first["splits"]:
        tasks: dict = {}
        for p in parts:
            tasks.update(p["splits"][split]["tasks"])
        results["splits"][split] = split_summary(tasks)
    n = sum(p["timing"]["episodes"] for p in parts)
    timing = {"wall_time_s": wall, "episodes": n, "episodes_per_min": 60 * n / max(wall, 1e-9), "workers": len(parts)}
    ts = [p["timing"] for p in parts]
    # where each worker's time went: restoring the policy, then per scene (compilation + episodes),
    # of which the time until the scene's first decision (its programs' compilation, reset, settle)
    timing["worker_s"] = [{"setup_s": t.get("setup_s"), "scene_s": t.get("scene_s", {}),
                           "scene_ready_s": t.get("scene_ready_s", {}),
                           **({"compile_wait_s": t["compile_wait_s"]} if "compile_wait_s" in t else {})} for t in ts]
    if any("compile_slots" in t for t in ts):
        timing["compile_slots"] = max(t.get("compile_slots", 0) for t in ts)
    for k in ("decision_latency_batch1_s", "decision_hz_batch1", "control_hz_batch1", "actions_per_decision"):
        vals = [t[k] for t in ts if t.get(k) is not None]  # batch-1 latency: measured by the first worker only
        if vals:
            timing[k] = float(np.median(vals))
        elif any(k in t for t in ts):  # the expert: no image latency to report
            timing[k] = None
    if "decisions_per_s_batched" in ts[0]:  # the workers shared the device: their rates add up
        timing["decisions_per_s_batched"] = float(sum(t["decisions_per_s_batched"] for t in ts))
        timing["control_hz_batched"] = timing["decisions_per_s_batched"] * timing.get("actions_per_decision", 1)
        timing["first_calls_s"] = float(sum(t.get("first_calls_s", 0.0) for t in ts))
        w = [t["episodes"] for t in ts]
        timing["generated_tokens_per_decision"] = float(np.average([t["generated_tokens_per_decision"] for t in ts],
                                                                   weights=w))
    results["timing"] = timing
    return results


def save_sample(out: str, sample) -> None:
    """The first decision's image and instruction (what the batch-1 timing decides on)."""
    image, instruction = sample
    atomic_savez(os.path.join(out, SAMPLE_FILE), image=np.asarray(image, np.uint8), instruction=np.array(instruction))


def load_sample(out: str):
    path = os.path.join(out, SAMPLE_FILE)
    if not os.path.exists(path):
        return None
    with np.load(path) as z:
        return z["image"], str(z["instruction"])


def write_results(out: str, results: dict) -> None:
    atomic_write_text(os.path.join(out, "results.json"), json.dumps(results, indent=1, default=float))
    lines = [f"# Rollout results: {results.get('policy')} on {results['suite']}", ""]
    seeds = f"seeds {results['seed_start']}..{results['seed_start'] + results['seeds'] - 1}"
    if results.get("checkpoint"):
        lines += [f"checkpoint `{results['checkpoint']}` (step {results['step']}, recipe {results['recipe']}, "
                  f"mode {results['mode']}); {seeds}", ""]
    else:
        lines += [f"policy {results.get('policy')}; {seeds}", ""]
    lines += ["| split | success % | s.e. (episodes) | s.e. (tasks) | episodes |", "|---|---|---|---|---|"]
    for split, r in results["splits"].items():
        se_t = r.get("stderr_tasks")
        lines.append(f"| {split} | {100 * r['mean']:.1f} | {100 * r['stderr']:.1f} | "
                     f"{'-' if se_t is None else f'{100 * se_t:.1f}'} | {r['episodes']} |")
    lines += ["", "| task | " + " | ".join(results["splits"]) + " |", "|---|" + "---|" * len(results["splits"])]
    tasks = sorted({t for r in results["splits"].values() for t in r["tasks"]})
    for t in tasks:
        cells = []
        for r in results["splits"].values():
            rec = r["tasks"].get(t)
            cells.append(f"{rec['successes']}/{rec['trials']}" if rec else "-")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    dev = results.get("device")
    flags = f" (XLA_FLAGS `{results['xla_flags']}`)" if results.get("xla_flags") else ""
    lines += ["", "## Timing", ""] + ([f"- device: {dev}{flags}"] if dev else [])
    lines += [_timing_line(k, v) for k, v in results["timing"].items()]
    atomic_write_text(os.path.join(out, "results.md"), "\n".join(lines) + "\n")


def _timing_line(key: str, v) -> str:
    def seconds(d, ready=None, wait=None):  # {name: seconds}, with a scene's time to its first decision
        ready, wait = ready or {}, wait or {}
        return [f"{name} {t:.1f}" + (f" (first decision at {ready[name]:.1f})" if name in ready else "")
                + (f" after {wait[name]:.1f} waiting to compile" if wait.get(name, 0) >= 0.05 else "")
                for name, t in d.items()]

    def scenes(w):
        return seconds(w.get("scene_s", {}), w.get("scene_ready_s"), w.get("compile_wait_s"))

    if isinstance(v, float):
        return f"- {key}: {v:.4g}"
    if key in ("scene_s", "scene_ready_s", "compile_wait_s"):
        return f"- {key}: " + ", ".join(seconds(v))
    if key == "worker_s":  # per worker: its setup, then its scenes
        return f"- {key}: " + "; ".join(", ".join(seconds({"setup": w["setup_s"]} if w.get("setup_s") is not None else {})
                                                  + scenes(w)) for w in v)
    return f"- {key}: {v}"


def write_videos(out, split, scene, tix, seeds, res, n, runner, policy=None):
    """One GIF per episode (2 frames per second): a frame at each decision (the expert: every 10
    steps) and the final state, the reasoning (subtask, move) overlaid, boxes and the gripper
    point drawn; SUCCESS from the step the goal held."""
    vdir = os.path.join(out, "videos")
    os.makedirs(vdir, exist_ok=True)
    for e in range(n):
        frames = []
        for f_idx, (frame, texts) in enumerate(zip(res["frames"], res["overlays"])):
            img = Image.fromarray(frame[e]).resize((256, 256), Image.NEAREST)
            scale = 256 / frame.shape[1]
            canvas = Image.new("RGB", (256, 256 + 40), (0, 0, 0))
            canvas.paste(img, (0, 0))
            draw = ImageDraw.Draw(canvas)
            text = texts[e] if e < len(texts) else ""
            lines = []
            try:
                rec = schema.parse(text.split(" ACTION:")[0].strip()) if text else None
            except ValueError:
                rec = None
            if rec is not None:
                for name, (x1, y1, x2, y2) in rec.bboxes:
                    draw.rectangle([x1 * scale, y1 * scale, x2 * scale, y2 * scale], outline=(255, 255, 0))
                    draw.text((x1 * scale, max(0, y1 * scale - 10)), name, fill=(255, 255, 0))
                if rec.gripper:
                    gx, gy = rec.gripper
                    draw.ellipse([gx * scale - 3, gy * scale - 3, gx * scale + 3, gy * scale + 3], outline=(255, 0, 0))
                lines = [f"SUBTASK: {rec.subtask}", f"MOVE: {rec.move}"]
            elif text:
                lines = [text[:60]]
            step = res["frame_steps"][f_idx]
            won = 0 <= int(res["success_step"][e]) <= step
            lines.append(f"step {step} {'SUCCESS' if won else ''}")
            for li, line in enumerate(lines[:3]):
                draw.text((4, 258 + 12 * li), line[:64], fill=(255, 255, 255))
            frames.append(np.asarray(canvas))
        task = runner.env.tasks[int(tix[e])].name
        path = os.path.join(vdir, f"{split}_{task.replace('/', '__')}_seed{int(seeds[e])}.gif")
        imageio.mimsave(path, frames, duration=500, loop=0)  # ms per frame (imageio >= 2.28, Pillow)


# --------------------------------------------------------------------------------------
# A study's report (the sweep): the paper's table layout and a plot
# --------------------------------------------------------------------------------------

# PAPER.md, LIBERO-90 success (%): (recipe, mode) -> {split: value}.
PAPER = {
    ("ecot", "reason"): {"standard": 90.8, "perturb": 70.8, "perturb_distractors": 68.2, "average": 76.6},
    ("vla", "direct"): {"standard": 82.0, "perturb": 61.4, "perturb_distractors": 58.9, "average": 67.4},
    ("pretrain", "direct"): {"standard": 87.1, "perturb": 67.6, "perturb_distractors": 63.9, "average": 72.8},
    ("cotrain", "direct"): {"standard": 84.2, "perturb": 63.1, "perturb_distractors": 60.5, "average": 69.3},
    ("dropout", "direct"): {"standard": 89.4, "perturb": 70.8, "perturb_distractors": 69.1, "average": 76.4},
    ("scaffold", "direct"): {"standard": 84.1, "perturb": 65.4, "perturb_distractors": 61.3, "average": 70.3},
    ("thinking", "thinking:100"): {"standard": 79.5, "perturb": 58.3, "perturb_distractors": 54.0, "average": 63.9},
    ("thinking", "thinking:200"): {"standard": 79.8, "perturb": 56.8, "perturb_distractors": 54.4, "average": 63.7},
    ("thinking", "thinking:300"): {"standard": 78.9, "perturb": 57.2, "perturb_distractors": 54.0, "average": 63.4},
}
COLUMN_NAMES = {name: r.column for name, r in recipes.RECIPE_TABLE.items()}  # the paper's names


def _fmt(mean, se):
    return f"{100 * mean:.1f} ± {100 * se:.1f}"


def _num(v, fmt: str) -> str:
    """A number for the tables; '-' for a missing, None or NaN value."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    try:
        return format(float(v), fmt)
    except (TypeError, ValueError):
        return "-"


def _average(res: dict, splits: list[str]) -> Optional[tuple[float, float, int, bool]]:
    """Episode-weighted mean and its standard error over the splits present: (mean, se,
    episodes, all of the paper's three splits present), or None with no episodes."""
    ps = [res["splits"][s] for s in splits if s in res.get("splits", {})]
    n = sum(p["episodes"] for p in ps)
    if n == 0:
        return None
    mean = sum(p["mean"] * p["episodes"] for p in ps) / n
    full = set(SPLITS) <= {s for s in splits if s in res["splits"]}
    return mean, math.sqrt(mean * (1 - mean) / n), n, full


def build_report(plan: dict, records: list[dict], out: str, extra_lines: list[str] = ()) -> dict:
    """report.md, report.csv and report.png in the paper's table layout.

    Rows: the plan's splits, then the average over them (episode-weighted); the paper's average
    is shown beside ours only when all three splits were evaluated. `extra_lines` (markdown:
    the study's sections, eval.study) follow the tables."""
    splits = plan["splits"]
    cols = []
    for rec in records:
        for mode, res in rec["evals"].items():
            cols.append((rec, mode, res))
    header = ["variant"] + [f"{rec['name']} [{mode}]" + (f" ({COLUMN_NAMES[rec['recipe']]})"
                                                          if rec["recipe"] in COLUMN_NAMES else "")
                            for rec, mode, _ in cols]
    rows = []
    for split in splits + ["average"]:
        row = [SPLIT_LABELS.get(split, split)]
        for rec, mode, res in cols:
            paper = PAPER.get((rec["recipe"], mode), {}).get(split)
            if split == "average":
                avg = _average(res, splits)
                if avg is None:
                    row.append("-")
                    continue
                mean, se, _, full = avg
                paper = paper if full else None
            else:
                p = res["splits"].get(split)
                if p is None:
                    row.append("-")
                    continue
                mean, se = p["mean"], p["stderr"]
            row.append(_fmt(mean, se) + (f" (paper {paper:.1f})" if paper is not None else ""))
        rows.append(row)
    speed = ["control Hz (batch 1)"] + [_num(res["timing"].get("control_hz_batch1"), ".1f") for _, _, res in cols]
    dec = ["decision Hz (batch 1)"] + [_num(res["timing"].get("decision_hz_batch1"), ".2f") for _, _, res in cols]
    toks = ["tokens per decision"] + [_num(res["timing"].get("generated_tokens_per_decision"), ".0f")
                                      for _, _, res in cols]
    lines = [f"# Sweep report: {plan['name']}", "",
             f"Success % (mean ± standard error over tasks x seeds); the paper's LIBERO-90 number beside ours "
             f"where the recipe and test mode correspond (its average only beside an average over all three "
             f"splits). Experiment file: `{plan['path']}`.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows + [dec, speed, toks]:
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "| run | recipe | train steps | first action token acc (train batch) | held-out | "
              "all action tokens (train batch) | train wall s | total wall s |",
              "|---|---|---|---|---|---|---|---|"]
    for rec in records:
        tr = rec["train"] if isinstance(rec["train"], dict) else {}
        m, held = tr.get("metrics") or {}, tr.get("heldout") or {}
        lines.append(f"| {rec['name']} | {rec['recipe']} | {tr.get('final_step', '?')} | "
                     f"{_num(m.get('action_acc_l0'), '.3f')} | {_num(held.get('action_acc_l0'), '.3f')} | "
                     f"{_num(m.get('action_acc'), '.3f')} | "
                     f"{_num(rec.get('train_time_s', 0), '.0f')} | {_num(rec.get('wall_time_s', 0), '.0f')} |")
    lines += list(extra_lines)
    os.makedirs(out, exist_ok=True)
    atomic_write_text(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    buf = io.StringIO(newline="")  # the CSV, written whole (atomically) below
    w = csv.writer(buf)
    w.writerow(["run", "recipe", "column", "mode", "split", "mean", "stderr", "episodes", "paper",
                "control_hz_batch1", "decision_hz_batch1", "tokens_per_decision"])
    for rec, mode, res in cols:
        t = res["timing"]
        speeds = [_num(t.get("control_hz_batch1"), ".3f"), _num(t.get("decision_hz_batch1"), ".3f"),
                  _num(t.get("generated_tokens_per_decision"), ".1f")]
        name = COLUMN_NAMES.get(rec["recipe"], rec["recipe"])
        paper = PAPER.get((rec["recipe"], mode), {})
        for split in splits:
            p = res["splits"].get(split)
            if p is None:
                continue
            w.writerow([rec["name"], rec["recipe"], name, mode, split, f"{p['mean']:.4f}", f"{p['stderr']:.4f}",
                        p["episodes"], paper.get(split, "")] + speeds)
        avg = _average(res, splits)
        if avg is not None:
            mean, se, n, full = avg
            w.writerow([rec["name"], rec["recipe"], name, mode, "average", f"{mean:.4f}", f"{se:.4f}", n,
                        paper.get("average", "") if full else ""] + speeds)
    atomic_write_text(os.path.join(out, "report.csv"), buf.getvalue())
    _plot(cols, splits, os.path.join(out, "report.png"))
    return {"columns": len(cols), "report": os.path.join(out, "report.md")}


def _plot(cols, splits, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(cols) + 2), 4))
    width = 0.8 / max(len(splits), 1)
    x = np.arange(len(cols))
    for i, split in enumerate(splits):
        means = [100 * res["splits"].get(split, {}).get("mean", np.nan) for _, _, res in cols]
        ses = [100 * res["splits"].get(split, {}).get("stderr", 0) for _, _, res in cols]
        ax.bar(x + (i - (len(splits) - 1) / 2) * width, means, width, yerr=ses, label=split, capsize=2)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{rec['name']}\n{mode}\n{_num(res['timing'].get('control_hz_batch1'), '.0f')} Hz"
                        for rec, mode, res in cols], fontsize=7)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("success by recipe and test mode (control rate at batch 1 below)")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
