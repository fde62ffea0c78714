"""The paper's study: experiments/libero90_study.yaml's plan, cost and claims; the statistics
(paired by task, bootstrap over tasks, verdicts); carrying finished work between machines; and
a CPU slice of the study file end to end (train, evaluate on all three splits, the references,
the report and its section in a results file)."""

import io
import json
import os
import subprocess
import sys
import tarfile

import numpy as np
import pytest
import yaml

from conftest import ROOT, write_synthetic_dataset
from test_train import FAST

from ecot_jax.errors import UserError
from ecot_jax.eval.study import check_study, paired_difference, study_lines, update_results_file, verdict

STUDY = os.path.join(ROOT, "experiments", "libero90_study.yaml")
SPLITS3 = ["standard", "perturb", "perturb_distractors"]


def _res(rates: dict, splits=SPLITS3, trials: int = 10) -> dict:
    """A results.json-like record: per split, per task, `rates[task]` (a float or one per split)."""
    out = {"splits": {}}
    for i, s in enumerate(splits):
        tasks = {}
        for t, r in rates.items():
            r = r[i] if isinstance(r, (list, tuple)) else r
            tasks[t] = {"successes": int(round(r * trials)), "trials": trials}
        m = np.mean([v["successes"] / trials for v in tasks.values()])
        out["splits"][s] = {"mean": float(m), "stderr": 0.01, "stderr_tasks": 0.02, "episodes": trials * len(tasks),
                            "tasks": tasks}
    return out


def test_study_file_plan_cost_and_claims(capsys):
    from ecot_jax.sweep import load_plan, main

    plan = load_plan(STUDY)
    cols = {f"{r['name']}/{m}" for r in plan["runs"] for m in r["modes"]}
    # all nine of the paper's columns (dropout in both test modes, three thinking counts)
    assert cols == {"vla/direct", "ecot/reason", "pretrain/direct", "cotrain/direct", "dropout/direct",
                    "dropout/reason", "scaffold/direct", "thinking/thinking:100", "thinking/thinking:200",
                    "thinking/thinking:300"}
    assert plan["splits"] == SPLITS3 and plan["eval"]["seeds"] == 50
    assert plan["study"]["baseline"] == "vla/direct" and len(plan["study"]["claims"]) >= 10
    assert plan["study"]["references"] == ["expert", "expert-chunk"]
    by = {r["name"]: r["cfg"] for r in plan["runs"]}
    assert by["pretrain"].recipe.reasoning_steps * 2 == by["pretrain"].train.steps  # 1/2 + 1
    assert len({(c.train.steps, c.train.batch_size) for c in by.values()}) == 1  # cotrain doubles in the recipe
    assert plan["generate"] == {"suite": "libero90", "demos_per_task": 10, "seed": 0, "workers": 8}
    assert main([STUDY, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "GPU estimate (one H100)" in out and "budget 120 min" in out and "evaluation" in out


@pytest.mark.parametrize("edit, needle", [
    ({"claims": [{"text": "x", "a": "nope/direct", "b": "vla/direct", "relation": "above"}]}, "'nope/direct' is not a column"),
    ({"claims": [{"text": "x", "a": "vla/direct", "b": "vla/direct", "relation": "bigger"}]}, "relation 'bigger'"),
    ({"claims": [{"text": "x", "a": "vla/direct", "b": "vla/direct", "relation": "equal", "margin": 5}]},
     "margin 5.0 must be in (0, 1)"),
    ({"claims": [{"a": "vla/direct", "b": "vla/direct", "relation": "above"}]}, "has no 'text'"),
    ({"baseline": "vla/reason"}, "baseline: 'vla/reason' is not a column"),
    ({"eval": {"references": ["oracle"]}}, "eval.references: 'oracle'"),
])
def test_study_keys_are_checked(edit, needle):
    spec = {"eval": {}, **edit}
    with pytest.raises(UserError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        check_study(spec, ["vla/direct", "ecot/reason"], "f.yaml")


def test_paired_difference_and_verdicts():
    rng = np.random.default_rng(0)
    tasks = [f"t{i}" for i in range(40)]
    base = {t: float(rng.uniform(0.2, 0.6)) for t in tasks}
    better = _res({t: min(1.0, r + 0.3) for t, r in base.items()})
    same = _res(base)
    b = _res(base)
    d = paired_difference(better, b, SPLITS3)
    assert d["tasks"] == 40 and 0.25 < d["diff"] < 0.31 and 0 < d["lo"] <= d["diff"] <= d["hi"]
    assert d == paired_difference(better, b, SPLITS3)  # fixed seed: the same interval every time
    assert verdict({"relation": "above"}, d) == "holds"
    assert verdict({"relation": "below"}, d) == "contradicted"
    assert verdict({"relation": "equal", "margin": 0.05}, d) == "contradicted"
    z = paired_difference(same, b, SPLITS3)
    assert z["diff"] == 0 and z["lo"] == z["hi"] == 0
    assert verdict({"relation": "equal", "margin": 0.05}, z) == "holds"
    assert verdict({"relation": "above"}, z) == "undecided"
    # noisy differences around 0: undecided both ways
    noisy = _res({t: float(np.clip(r + rng.choice([-0.3, 0.3]), 0, 1)) for t, r in base.items()})
    n = paired_difference(noisy, b, SPLITS3)
    assert n["lo"] < 0 < n["hi"] and verdict({"relation": "above"}, n) == "undecided"
    # the task is the unit: an extra task only one side evaluated is left out; a missing split -> None
    extra = _res({**{t: base[t] for t in tasks}, "only_here": 1.0})
    assert paired_difference(extra, b, SPLITS3)["tasks"] == 40
    assert paired_difference(_res(base, splits=["standard"]), b, SPLITS3) is None
    assert verdict({"relation": "above"}, None) == "not measured"
    # per-split rates are averaged per task before the difference
    two = _res({"a": [1.0, 0.0, 0.5], "b": [0.5, 0.5, 0.5]})
    assert paired_difference(two, _res({"a": 0.5, "b": 0.5}), SPLITS3)["diff"] == 0


def test_study_lines_and_results_file(tmp_path):
    tasks = [f"t{i}" for i in range(12)]
    recs = [{"name": "vla", "recipe": "vla", "evals": {"direct": _res({t: 0.4 for t in tasks})}},
            {"name": "ecot", "recipe": "ecot", "evals": {"reason": _res({t: 0.8 for t in tasks})}}]
    plan = {"splits": SPLITS3, "study": {
        "baseline": "vla/direct", "references": ["expert"],
        "claims": [{"text": "ECoT beats VLA", "a": "ecot/reason", "b": "vla/direct", "relation": "above"},
                   {"text": "Dropout matches ECoT", "a": "dropout/direct", "b": "ecot/reason", "relation": "equal",
                    "margin": 0.05}]}}
    md = "\n".join(study_lines(plan, recs, {"expert": _res({t: 1.0 for t in tasks})}))
    assert "perturb + distractors" in md and "| ecot/reason | +40.0 [+40.0, +40.0]" in md
    assert "- ECoT beats VLA: **holds**" in md and "**not measured** (dropout/direct not evaluated yet)" in md
    assert "expert (closed loop" in md and "100.0" in md
    f = tmp_path / "RESULTS.md"
    f.write_text("# Results\n\nearlier text\n")
    update_results_file(str(f), "s", "### Study A\none")
    update_results_file(str(f), "s", "### Study A\ntwo")  # replaces its section, keeps the rest
    update_results_file(str(f), "other", "### B")
    text = f.read_text()
    assert text.startswith("# Results\n\nearlier text") and "two" in text and "one" not in text
    assert text.count("<!-- study:s begin -->") == 1 and "### B" in text


def _tgz(path, files: dict):
    with tarfile.open(path, "w:gz") as t:
        for name, content in files.items():
            data = content.encode()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))


def test_carry_keeps_the_most_advanced_work(tmp_path):
    """tools/gpu_carry.py: finished evaluations win over journals, longer journals over shorter;
    references are carried; a run that never finished training is not."""
    run = "out/sweep_runs/libero90_study/runs"
    _tgz(tmp_path / "a.tgz", {
        f"{run}/vla/train_summary.json": "{}", f"{run}/vla/eval_direct/progress.jsonl": "1\n2\n",
        f"{run}/ecot/train_summary.json": "{}", f"{run}/ecot/eval_reason/results.json": "{\"done\": 1}",
        f"{run}/half/assets/config.yaml": "x: 1",
        "out/sweep_runs/libero90_study/references/expert/progress.jsonl": "1\n"})
    _tgz(tmp_path / "b.tgz", {
        f"{run}/vla/train_summary.json": "{}", f"{run}/vla/eval_direct/progress.jsonl": "1\n2\n3\n",
        f"{run}/ecot/train_summary.json": "{}", f"{run}/ecot/eval_reason/progress.jsonl": "1\n"})
    state = tmp_path / "st" / "carried.tgz"
    cmd = [sys.executable, os.path.join(ROOT, "tools", "gpu_carry.py"), str(state)]
    out = subprocess.run(cmd + [str(tmp_path / "a.tgz"), str(tmp_path / "b.tgz")], capture_output=True,
                         text=True, check=True).stdout
    assert "vla: direct:partial" in out and "ecot: reason:done" in out and "half" not in out
    assert "references/expert: partial" in out
    with tarfile.open(state) as t:
        names = t.getnames()
        vla = t.extractfile("sweep_runs/runs/vla/eval_direct/progress.jsonl").read().decode()
    assert vla.count("\n") == 3 and "sweep_runs/runs/ecot/eval_reason/results.json" in names
    # merging again changes nothing
    again = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert again == out


def test_study_cpu_slice(tmp_path, capsys):
    """The study file on a CPU slice: two of its columns (tiny, a few steps) on one task x one
    seed of all three splits, the expert and the ceiling, the report with the paired table and
    the claims, its section in a results file; resumed, nothing is done again."""
    from ecot_jax.sweep import main

    with open(STUDY) as f:
        spec = yaml.safe_load(f)
    spec.pop("generate")
    spec["data"] = write_synthetic_dataset(str(tmp_path / "ds"))
    spec["preset"] = "tiny"
    spec["set"].update({k: v for k, v in (s.split("=", 1) for s in FAST)
                        if k not in ("recipe.max_len", "recipe.buckets", "recipe.think_min", "recipe.think_max")})
    spec["set"].update({"sim.suite": "core", "train.steps": 4, "recipe.reasoning_steps": 2, "sim.max_steps": 10,
                        "sim.image_size": 32, "recipe.buckets": "[32, 64, 128]", "recipe.max_len": 128,
                        "train.ckpt_every": 4, "tokenizer.vq_steps": 150})
    spec["eval"].update({"suite": "core", "seeds": 1, "tasks": ["kitchen_stove/turn_on_the_stove"], "workers": 1,
                         "max_new_tokens": 20, "reference_seeds": 1})
    exp = tmp_path / "study_slice.yaml"
    exp.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    results = tmp_path / "RESULTS.md"
    assert main([str(exp), "--only", "vla", "scaffold", "--out", str(out)]) == 0
    assert main([str(exp), "--report-only", "--out", str(out), "--results-md", str(results)]) == 0
    for ref in ("expert", "expert-chunk"):
        res = json.loads((out / "references" / ref / "results.json").read_text())
        assert sorted(res["splits"]) == sorted(SPLITS3)
    md = (out / "report.md").read_text()
    assert "## Against the baseline vla/direct, paired by task" in md and "| scaffold/direct |" in md
    assert "Full ECoT beats the standard VLA" in md and "**not measured**" in md  # ecot is not in the slice
    assert "ceiling (expert-chunk" in md and "perturb + distractors" in md and "too few" in md
    text = results.read_text()
    assert "<!-- study:libero90_study begin -->" in text and "### Study: libero90_study" in text
    before = {p: p.stat().st_mtime for p in out.rglob("results.json")}
    assert main([str(exp), "--only", "vla", "scaffold", "--out", str(out)]) == 0  # all done: nothing again
    assert before == {p: p.stat().st_mtime for p in out.rglob("results.json")}
    capsys.readouterr()

    # Another machine: what the device snapshot brings back (tools/gpu_pack.sh: no checkpoints,
    # no arrays), merged by tools/gpu_carry.py, put back at the same path. vla's evaluation was
    # cut off there after two of its waves: its run is trained again (no checkpoint came back)
    # and the evaluation resumes from the journal, to the same results.
    snap, state = tmp_path / "snap.tgz", tmp_path / "carried.tgz"
    subprocess.run(["bash", "-c", f'. "{ROOT}/tools/gpu_pack.sh" && pack_results "{tmp_path}" "{snap}"'], check=True)
    subprocess.run([sys.executable, os.path.join(ROOT, "tools", "gpu_carry.py"), str(state), str(snap)], check=True,
                   capture_output=True)
    done = json.loads((out / "runs" / "vla" / "eval_direct" / "results.json").read_text())
    os.rename(out, tmp_path / "first_machine")
    with tarfile.open(state) as t:
        t.extractall(tmp_path / "carried", filter="data")
    os.rename(tmp_path / "carried" / "sweep_runs", out)
    assert not (out / "runs" / "vla" / "checkpoints").exists()
    ev = out / "runs" / "vla" / "eval_direct"
    os.remove(ev / "results.json")
    os.remove(out / "runs" / "vla" / "sweep_record.json")
    journal = (ev / "progress.jsonl").read_text().splitlines()
    (ev / "progress.jsonl").write_text("\n".join(journal[:3]) + "\n")  # the key and two waves
    assert main([str(exp), "--only", "vla", "scaffold", "--out", str(out)]) == 0
    again = json.loads((ev / "results.json").read_text())
    assert again["splits"] == done["splits"] and again["timing"]["resumed_episodes"] == 2
    assert (out / "runs" / "vla" / "train_summary.earlier.json").exists()
