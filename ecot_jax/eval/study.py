"""A study's statistics, for the sweep's report: each column against a baseline column, paired
by task with a bootstrap over tasks; the claims that an experiment file states before its run,
each judged by its interval; the reference policies (the expert and the expert-chunk ceiling)
on the same splits; and the report's section in a results file such as experiments/RESULTS.md.

Outcomes cluster by task (a policy solves a task or it does not), so the task is the unit here,
not the episode: a column's per-task success rate is averaged over the splits asked for, the
difference to the baseline taken per task, and the tasks resampled with replacement.

    cols = study_columns(records)                       # "vla/direct" -> that evaluation's results
    d = paired_difference(cols["ecot/reason"], cols["vla/direct"], splits)
    d["diff"], d["lo"], d["hi"], d["tasks"]             # mean difference and its 95% interval
    verdict(claim, d)                                   # "holds" | "contradicted" | "undecided"

A claim in an experiment file (`claims:`, a list):

    - {text: "Full ECoT beats the standard VLA", a: ecot/reason, b: vla/direct, relation: above}
    - {text: "Dropout matches ECoT", a: dropout/direct, b: ecot/reason, relation: equal, margin: 0.05}

`above`: holds when the interval of (a - b) lies above 0, contradicted when it lies below 0;
`below` the mirror; `equal`: holds when the interval lies inside +-margin, contradicted when it
lies wholly outside it; otherwise (or with too few tasks) undecided.
"""

from __future__ import annotations

import os
import re
from typing import Optional

import numpy as np

from ecot_jax.config import SPLIT_LABELS
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_file, atomic_write_text

BOOTSTRAP_SAMPLES = 10_000
LEVEL = 0.95
RELATIONS = ("above", "below", "equal")
CLAIM_KEYS = {"text", "a", "b", "relation", "margin"}
REFERENCE_POLICIES = ("expert", "expert-chunk")
REFERENCE_NAMES = {"expert": "expert (closed loop, the simulator's state)",
                   "expert-chunk": "ceiling (expert-chunk: the expert's chunks through the VQ)"}


def column_id(run: str, mode: str) -> str:
    """A study column's name: RUN/MODE (e.g. vla/direct, thinking/thinking:100)."""
    return f"{run}/{mode}"


def study_columns(records: list[dict]) -> dict[str, dict]:
    """RUN/MODE -> that evaluation's results (results.json), for the sweep's finished runs."""
    return {column_id(rec["name"], mode): res for rec in records for mode, res in rec["evals"].items()}


def task_rates(res: dict, splits: list[str]) -> Optional[dict[str, float]]:
    """Per task, the success rate averaged over `splits` (each split's rate weighted alike);
    None when a split is missing from `res` or the splits' task sets differ."""
    per: dict[str, list[float]] = {}
    for s in splits:
        sp = res.get("splits", {}).get(s)
        if sp is None or not sp.get("tasks"):
            return None
        for name, r in sp["tasks"].items():
            if r["trials"]:
                per.setdefault(name, []).append(r["successes"] / r["trials"])
    rates = {n: float(np.mean(v)) for n, v in per.items() if len(v) == len(splits)}
    return rates or None


def paired_difference(a: dict, b: dict, splits: list[str], samples: int = BOOTSTRAP_SAMPLES,
                      seed: int = 0, level: float = LEVEL) -> Optional[dict]:
    """Mean over tasks of (a's rate - b's rate) on `splits`, with a percentile bootstrap
    interval over tasks (`samples` resamples, fixed seed: the report is reproducible). None
    when either lacks a split or they share no task."""
    ra, rb = task_rates(a, splits), task_rates(b, splits)
    if ra is None or rb is None:
        return None
    common = sorted(set(ra) & set(rb))
    if not common:
        return None
    d = np.array([ra[t] - rb[t] for t in common])
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(samples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"diff": float(d.mean()), "lo": float(lo), "hi": float(hi), "tasks": len(common),
            "better": int((d > 0).sum()), "worse": int((d < 0).sum())}


def verdict(claim: dict, d: Optional[dict]) -> str:
    """`holds`, `contradicted` or `undecided` (see the module's docstring); `not measured`
    without both columns."""
    if d is None:
        return "not measured"
    if d["tasks"] < 2:
        return "undecided"
    lo, hi = d["lo"], d["hi"]
    rel = claim["relation"]
    if rel == "above":
        return "holds" if lo > 0 else "contradicted" if hi < 0 else "undecided"
    if rel == "below":
        return "holds" if hi < 0 else "contradicted" if lo > 0 else "undecided"
    m = float(claim.get("margin", 0.05))
    if -m <= lo and hi <= m:
        return "holds"
    return "contradicted" if lo > m or hi < -m else "undecided"


def _criterion(claim: dict) -> str:
    a, b = claim["a"], claim["b"]
    if claim["relation"] == "above":
        return f"interval of {a} - {b} above 0"
    if claim["relation"] == "below":
        return f"interval of {a} - {b} below 0"
    m = 100 * float(claim.get("margin", 0.05))
    return f"interval of {a} - {b} inside ±{m:.0f} points"


def check_study(spec: dict, columns: list[str], path: str) -> dict:
    """The study keys of an experiment file, checked before anything runs: `baseline` (a column,
    default the first `vla/direct`), `claims` and `eval.references`; returns them parsed."""
    where = f"{path}:"
    baseline = spec.get("baseline")
    if baseline is None:
        baseline = next((c for c in columns if c.endswith("/direct") and c.split("/")[0] == "vla"), None)
    elif baseline not in columns:
        raise UserError(f"{where} baseline: {baseline!r} is not a column of this file; its columns (RUN/MODE): "
                        f"{', '.join(columns)}")
    claims = spec.get("claims") or []
    if not isinstance(claims, list):
        raise UserError(f"{where} claims must be a list of mappings like {{text: ..., a: RUN/MODE, b: RUN/MODE, "
                        f"relation: above}}")
    out = []
    for i, c in enumerate(claims):
        if not isinstance(c, dict):
            raise UserError(f"{where} claims[{i}] must be a mapping, got {c!r}")
        bad = set(c) - CLAIM_KEYS
        if bad:
            raise UserError(f"{where} claims[{i}]: unknown key(s) {sorted(bad)}; valid: {', '.join(sorted(CLAIM_KEYS))}")
        for k in ("text", "a", "b", "relation"):
            if k not in c:
                raise UserError(f"{where} claims[{i}] has no {k!r}")
        for k in ("a", "b"):
            if c[k] not in columns:
                raise UserError(f"{where} claims[{i}] ({c['text']!r}): {k}: {c[k]!r} is not a column of this file; "
                                f"its columns (RUN/MODE): {', '.join(columns)}")
        if c["relation"] not in RELATIONS:
            raise UserError(f"{where} claims[{i}]: relation {c['relation']!r}; valid: {', '.join(RELATIONS)}")
        try:
            margin = float(c.get("margin", 0.05))
        except (TypeError, ValueError):
            raise UserError(f"{where} claims[{i}]: margin {c.get('margin')!r} is not a number") from None
        if not 0 < margin < 1:
            raise UserError(f"{where} claims[{i}]: margin {margin} must be in (0, 1) (a difference of rates)")
        out.append(dict(c, margin=margin))
    refs = (spec.get("eval") or {}).get("references") or []
    for r in refs:
        if r not in REFERENCE_POLICIES:
            raise UserError(f"{where} eval.references: {r!r}; valid: {', '.join(REFERENCE_POLICIES)}")
    if "expert-chunk" in refs and baseline is None:
        raise UserError(f"{where} eval.references: expert-chunk uses the baseline run's tokenizer; name a "
                        "`baseline:` column")
    return {"baseline": baseline, "claims": out, "references": list(refs)}


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}"


def _rate(res: dict, split: str) -> str:
    p = res.get("splits", {}).get(split)
    if p is None:
        return "-"
    se = p.get("stderr_tasks")
    return f"{100 * p['mean']:.1f}" + (f" ± {100 * se:.1f}" if se is not None else "")


def study_lines(plan: dict, records: list[dict], references: dict[str, dict]) -> list[str]:
    """The report's study sections (markdown lines): every column per split with the s.e. over
    tasks, each column against the baseline paired by task, the claims, the references."""
    study = plan.get("study") or {}
    splits = plan["splits"]
    cols = study_columns(records)
    base = study.get("baseline")
    names = [SPLIT_LABELS.get(s, s) for s in splits]
    out = ["", "## Per split (success %, mean ± standard error over tasks)", "",
           "| column | " + " | ".join(names) + " |", "|---|" + "---:|" * len(splits)]
    for c, res in cols.items():
        out.append(f"| {c} | " + " | ".join(_rate(res, s) for s in splits) + " |")
    for pol, res in references.items():
        out.append(f"| {REFERENCE_NAMES[pol]} | " + " | ".join(_rate(res, s) for s in splits) + " |")
    if base and base in cols:
        out += ["", f"## Against the baseline {base}, paired by task",
                "", f"Difference in success points (column - baseline), mean over the tasks both evaluated, "
                f"with a {100 * LEVEL:.0f}% percentile bootstrap interval over tasks ({BOOTSTRAP_SAMPLES:,} "
                "resamples); `average`: each task's rate averaged over the splits first. "
                "`tasks +/-`: tasks where the column did better / worse.", "",
                "| column | " + " | ".join(names) + " | average | tasks +/- |", "|---|" + "---:|" * (len(splits) + 2)]
        for c, res in cols.items():
            if c == base:
                continue
            cells = []
            for s in splits:
                d = paired_difference(res, cols[base], [s])
                cells.append("-" if d is None else f"{_pct(d['diff'])} [{_pct(d['lo'])}, {_pct(d['hi'])}]")
            d = paired_difference(res, cols[base], splits)
            avg = "-" if d is None else f"{_pct(d['diff'])} [{_pct(d['lo'])}, {_pct(d['hi'])}]"
            pm = "-" if d is None else f"{d['better']}/{d['worse']}"
            out.append(f"| {c} | " + " | ".join(cells) + f" | {avg} | {pm} |")
    claims = study.get("claims") or []
    if claims:
        out += ["", "## The paper's claims",
                "", "Each judged by the criterion the experiment file stated before the run, on each task's rate "
                f"averaged over {', '.join(names)}, paired by task, with the {100 * LEVEL:.0f}% interval above.", ""]
        for c in claims:
            d = paired_difference(cols[c["a"]], cols[c["b"]], splits) if c["a"] in cols and c["b"] in cols else None
            v = verdict(c, d)
            if d is None:
                why = f"{', '.join(x for x in (c['a'], c['b']) if x not in cols)} not evaluated yet"
            else:
                why = (f"{c['a']} - {c['b']} = {_pct(d['diff'])} points [{_pct(d['lo'])}, {_pct(d['hi'])}] "
                       f"over {d['tasks']} tasks; the criterion: {_criterion(c)}")
            out.append(f"- {c['text']}: **{v}** ({why}).")
    n_tasks = max((len((res.get("splits", {}).get(s) or {}).get("tasks", {})) for res in cols.values()
                   for s in splits), default=0)
    if n_tasks and n_tasks < 10:
        out += ["", f"Only {n_tasks} task(s): too few for the intervals over tasks to decide anything."]
    return out


def section_markers(name: str) -> tuple[str, str]:
    return f"<!-- study:{name} begin -->", f"<!-- study:{name} end -->"


def update_results_file(path: str, name: str, text: str) -> None:
    """Put `text` into `path` between the study's markers, replacing an earlier version of the
    section, or appended at the end (atomically: the file is whole or as before)."""
    begin, end = section_markers(name)
    old = ""
    if os.path.exists(path):
        with open(path) as f:
            old = f.read()
    block = f"{begin}\n{text.rstrip()}\n{end}"
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pat.search(old):
        new = pat.sub(lambda _: block, old, count=1)
    else:
        new = old.rstrip() + ("\n\n" if old.strip() else "") + block + "\n"
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    atomic_write_text(path, new)


def plot_paired(plan: dict, records: list[dict], path: str) -> Optional[str]:
    """Each column's difference to the baseline (the splits averaged per task) with its
    interval, as a horizontal forest plot; None without a baseline or other columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = (plan.get("study") or {}).get("baseline")
    cols = study_columns(records)
    if not base or base not in cols:
        return None
    rows = [(c, paired_difference(res, cols[base], plan["splits"])) for c, res in cols.items() if c != base]
    rows = [(c, d) for c, d in rows if d is not None]
    if not rows:
        return None
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(rows) + 1.2))
    y = np.arange(len(rows))[::-1]
    diffs = np.array([100 * d["diff"] for _, d in rows])
    err = np.array([[100 * (d["diff"] - d["lo"]), 100 * (d["hi"] - d["diff"])] for _, d in rows]).T
    ax.errorbar(diffs, y, xerr=err, fmt="o", capsize=3)
    ax.axvline(0, color="grey", lw=1)
    ax.set_yticks(y)
    ax.set_yticklabels([c for c, _ in rows], fontsize=8)
    ax.set_xlabel(f"success points vs {base} (paired by task, {100 * LEVEL:.0f}% bootstrap interval)")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path
