"""Markdown table of a `python -m ecot_jax.sim.check --json` result (for experiments/SUITE.md).

    python tools/suite_table.py check.json [--min 0.9]

One row per task (scene, instruction, success per split), then per-split means and the tasks
under the threshold with their failed seeds.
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("json")
    p.add_argument("--min", type=float, default=0.9, help="success threshold to highlight")
    a = p.parse_args(argv)
    with open(a.json) as f:
        res = json.load(f)
    if "splits" not in res:
        print(f"error: {a.json} has no 'splits' (not a sim.check --json file)", file=sys.stderr)
        return 2
    sys.stdout.write(table(res, a.min))
    return 0


if __name__ == "__main__":
    sys.exit(main())
