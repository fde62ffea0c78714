"""Markdown table of a `python -m ecot_jax.sim.check --json` result (for experiments/SUITE.md).

    python tools/suite_table.py check.json [--min 0.9]
    python tools/suite_table.py --ceiling EXPERT/results.json CHUNK/results.json [--min 0.9]

One row per task (scene, instruction, success per split), then per-split means and the tasks
under the threshold with their failed seeds. `--ceiling` sets two rollout evaluations side by
side (`rollout --policy expert` and `--policy expert-chunk`, same seeds): per task and split
the expert's success and the expert-chunk ceiling's, and each split's ceiling as a share of
the expert's; a task whose ceiling is below `--min` of its expert's is marked.
"""

from __future__ import annotations

import argparse
import json
import sys


def table(res: dict, threshold: float) -> str:
    splits = list(res["splits"])
    rows = {}
    for s in splits:
        for r in res["splits"][s]["tasks"]:
            rows.setdefault(r["name"], {"scene": r["scene"], "instruction": r["instruction"]})[s] = r
    out = ["| scene | instruction | " + " | ".join(splits) + " |", "|---|---|" + "---:|" * len(splits)]
    for name, r in rows.items():
        cells = []
        for s in splits:
            v = r.get(s)
            cell = f"{100 * v['expert_success']:.0f}" if v else "-"
            cells.append(f"**{cell}**" if v and v["expert_success"] < threshold else cell)
        out.append(f"| {r['scene']} | {r['instruction']} | " + " | ".join(cells) + " |")
    out.append("| **mean** | " + f"{len(rows)} tasks x {res['seeds']} seeds | "
               + " | ".join(f"{100 * res['splits'][s]['mean']:.1f}" for s in splits) + " |")
    out.append("")
    for s in splits:
        low = [r for r in res["splits"][s]["tasks"] if r["expert_success"] < threshold]
        out.append(f"- {s}: {sum(r['expert_success'] >= threshold for r in res['splits'][s]['tasks'])} of "
                   f"{len(res['splits'][s]['tasks'])} tasks at >= {100 * threshold:.0f}%"
                   + ("" if not low else "; below: " + "; ".join(
                       f"{r['instruction']} ({r['scene']}, {100 * r['expert_success']:.0f}%, failed seeds "
                       f"{', '.join(map(str, r.get('failed_seeds', [])[:8]))}{'...' if len(r.get('failed_seeds', [])) > 8 else ''})"
                       for r in low)))
    return "\n".join(out) + "\n"


def ceiling_table(expert: dict, chunk: dict, threshold: float) -> str:
    """The expert and expert-chunk evaluations side by side (see the module docstring)."""
    splits = [s for s in chunk["splits"] if s in expert["splits"]]
    tasks = sorted(set(chunk["splits"][splits[0]]["tasks"]) & set(expert["splits"][splits[0]]["tasks"]))
    head = " | ".join(f"{s}: expert | ceiling" for s in splits)
    out = [f"Ceiling: {chunk.get('action_tokenizer', '?')}; seeds {chunk['seed_start']}.."
           f"{chunk['seed_start'] + chunk['seeds'] - 1}", "",
           f"| task | {head} |", "|---|" + "---:|---:|" * len(splits)]
    for t in tasks:
        cells = []
        for s in splits:
            e, c = expert["splits"][s]["tasks"][t], chunk["splits"][s]["tasks"][t]
            pe, pc = e["successes"] / max(e["trials"], 1), c["successes"] / max(c["trials"], 1)
            mark = "**" if pc < threshold * pe else ""
            cells += [f"{100 * pe:.0f}", f"{mark}{100 * pc:.0f}{mark}"]
        out.append(f"| {t} | " + " | ".join(cells) + " |")
    means = []
    for s in splits:
        me, mc = expert["splits"][s]["mean"], chunk["splits"][s]["mean"]
        means += [f"{100 * me:.1f}", f"{100 * mc:.1f} ({100 * mc / max(me, 1e-9):.0f}% of it)"]
    out.append(f"| **mean** ({len(tasks)} tasks x {chunk['seeds']} seeds) | " + " | ".join(means) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("json", nargs="+", help="a sim.check --json file (or, with --ceiling, two results.json)")
    p.add_argument("--min", type=float, default=0.9, help="success threshold to highlight")
    p.add_argument("--ceiling", action="store_true",
                   help="two rollout results.json: --policy expert, then --policy expert-chunk")
    a = p.parse_args(argv)
    if a.ceiling:
        if len(a.json) != 2:
            print("error: --ceiling takes two results.json: the expert's, then the expert-chunk's", file=sys.stderr)
            return 2
        res = []
        for path in a.json:
            with open(path) as f:
                res.append(json.load(f))
        sys.stdout.write(ceiling_table(res[0], res[1], a.min))
        return 0
    if len(a.json) != 1:
        print("error: give one sim.check --json file (or --ceiling with two results.json)", file=sys.stderr)
        return 2
    a.json = a.json[0]
    with open(a.json) as f:
        res = json.load(f)
    if "splits" not in res:
        print(f"error: {a.json} has no 'splits' (not a sim.check --json file)", file=sys.stderr)
        return 2
    sys.stdout.write(table(res, a.min))
    return 0


if __name__ == "__main__":
    sys.exit(main())
