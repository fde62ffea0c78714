"""Sweeps: plan parsing and errors, dry run, and a slice of experiments/smoke.yaml end to end."""

import json
import os
import re

import pytest
import yaml

from conftest import ROOT, write_synthetic_dataset
from test_train import FAST


def test_plan_from_smoke_yaml():
    from ecot_jax.sweep import _longest_first, estimate, load_plan

    plan = load_plan(os.path.join(ROOT, "experiments", "smoke.yaml"))
    recipes = {r["recipe"] for r in plan["runs"]}
    assert recipes == {"vla", "ecot", "pretrain", "cotrain", "dropout", "scaffold", "thinking"}
    modes = {m for r in plan["runs"] for m in r["modes"]}
    assert {"direct", "reason"} <= modes and any(m.startswith("thinking:") for m in modes)
    rows = estimate(plan)
    cot = next(r for r in rows if r["recipe"] == "cotrain")
    vla = next(r for r in rows if r["recipe"] == "vla")
    assert cot["train_samples"] == 2 * vla["train_samples"]
    for f in ("libero90_paper.yaml", "libero90_gpu.yaml"):
        p = load_plan(os.path.join(ROOT, "experiments", f))
        assert {r["recipe"] for r in p["runs"]} == recipes
    # parallel runs launch costliest first: two modes (one of them reasoning) before one cheap mode
    order = [r["name"] for r in _longest_first(plan)]
    assert sorted(order) == sorted(r["name"] for r in plan["runs"])
    assert order.index("dropout") < order.index("ecot") < order.index("vla")
    assert order.index("cotrain") < order.index("vla") and order.index("pretrain") < order.index("scaffold")


def test_plan_errors(tmp_path):
    from ecot_jax.errors import UserError
    from ecot_jax.sweep import load_plan

    bad = {"runs": [{"name": "a", "recipe": "vla", "modez": ["direct"]}]}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(bad))
    with pytest.raises(UserError, match="modes"):
        load_plan(str(p))
    p.write_text(yaml.safe_dump({"runs": [{"recipe": "vla", "set": {"train.stepz": 3}}]}))
    with pytest.raises(UserError, match="train.steps"):
        load_plan(str(p))
    p.write_text(yaml.safe_dump({"runs": [{"recipe": "vla", "modes": ["sideways"]}]}))
    with pytest.raises(UserError, match="sideways"):
        load_plan(str(p))
    # evaluation settings are checked up front, not after the first run has trained
    for ev, needle in (({"seeds": 0}, "eval.seeds=0"), ({"suite": "nosuch"}, "unknown suite 'nosuch'"),
                       ({"tasks": ["kitchen_stove/fly"]}, "kitchen_stove/fly")):
        p.write_text(yaml.safe_dump({"runs": [{"recipe": "vla"}], "eval": ev}))
        with pytest.raises(UserError, match=needle):
            load_plan(str(p))
    p.write_text(yaml.safe_dump({"grid": {"recipe": ["vla", "ecot"], "train.seed": [0, 1]}}))
    assert len(load_plan(str(p))["runs"]) == 4


@pytest.mark.parametrize("text, needle", [
    ("runs: {a: 1}\n", "runs must be a list"),
    ("runs: [vla, ecot]\n", "runs[0] must be a mapping"),
    ("runs:\n  - null\n", "runs[0] must be a mapping"),
    ("grid: [1, 2]\n", "grid must be a mapping"),
    ("set: [train.steps]\nruns: [{recipe: vla}]\n", "set must be a mapping"),
    ("sweep: 4\nruns: [{recipe: vla}]\n", "sweep must be a mapping"),
    ("eval: [1]\nruns: [{recipe: vla}]\n", "eval must be a mapping"),
    ("runs: [{recipe: vla, set: [1]}]\n", "run vla: set must be a mapping"),
    ("runs: [{recipe: vla, modes: [{a: 1}]}]\n", "modes must be a list of names"),
    ("runs: [{name: ../../escape, recipe: vla}]\n", "run name '../../escape'"),
    ("runs: [{recipe: vla\n", "not valid YAML"),
    ("runs: [{name: a, recipe: vlaa}]\n", "run a: unknown recipe 'vlaa'"),
])
def test_malformed_experiment_files_are_named(tmp_path, text, needle):
    from ecot_jax.errors import UserError
    from ecot_jax.sweep import load_plan

    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(UserError, match=re.escape(needle)):
        load_plan(str(p))


def test_single_names_where_lists_are_expected(tmp_path):
    """`modes: direct`, `splits: standard`, `tasks: one/task` mean one-item lists; a grid over
    modes names its runs by mode."""
    from ecot_jax.errors import UserError
    from ecot_jax.sweep import load_plan, main

    p = tmp_path / "one.yaml"
    p.write_text("eval: {splits: standard, tasks: kitchen_stove/turn_on_the_stove}\n"
                 "runs: [{recipe: dropout, modes: reason}]\n")
    plan = load_plan(str(p))
    assert plan["runs"][0]["modes"] == ["reason"] and plan["splits"] == ["standard"]
    assert plan["eval"]["tasks"] == ["kitchen_stove/turn_on_the_stove"]
    p.write_text("eval: {splits: all}\nruns: [{recipe: vla, modes: [direct, direct]}]\n")
    plan = load_plan(str(p))
    assert plan["splits"] == ["standard", "perturb", "perturb_distractors"] and plan["runs"][0]["modes"] == ["direct"]
    p.write_text("eval: {splits: [perturb, standard, perturb]}\nruns: [{recipe: vla}]\n")
    assert load_plan(str(p))["splits"] == ["perturb", "standard"]
    p.write_text("grid: {recipe: [dropout], modes: [direct, reason]}\n")
    runs = load_plan(str(p))["runs"]
    assert [(r["name"], r["modes"]) for r in runs] == [("dropout_direct", ["direct"]), ("dropout_reason", ["reason"])]
    with pytest.raises(SystemExit):  # --only needs at least one name
        main([str(p), "--only"])
    with pytest.raises(UserError, match="is a directory"):
        load_plan(str(tmp_path))


def test_stale_evaluations_are_detected(tmp_path):
    import json

    from ecot_jax.config import load_config
    from ecot_jax.sweep import _stale_eval

    plan = {"splits": ["standard"]}
    cfg = load_config(overrides=["eval.seeds=3", "eval.mode=direct", "eval.tasks=[kitchen_stove/turn_on_the_stove]"])
    res = {"suite": "core", "mode": "direct", "seeds": 3, "seed_start": 0,
           "splits": {"standard": {"tasks": {"kitchen_stove/turn_on_the_stove": {"successes": 1, "trials": 3}}}}}
    f = tmp_path / "results.json"
    f.write_text(json.dumps(res))
    assert _stale_eval(str(f), cfg, plan) == ""
    f.write_text(json.dumps(dict(res, seeds=2)))
    assert "seeds 2 -> 3" in _stale_eval(str(f), cfg, plan)
    f.write_text(json.dumps(res))
    assert "splits" in _stale_eval(str(f), cfg, {"splits": ["standard", "perturb"]})


def test_dry_run_prints_plan(capsys):
    from ecot_jax.sweep import main

    assert main([os.path.join(ROOT, "experiments", "smoke.yaml"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "7 runs" in out and "PFLOP" in out and "thinking:20" in out


def test_smoke_slice_produces_table_and_plot(tmp_path, capsys):
    """Two runs of smoke.yaml (on a small synthetic dataset): train, evaluate, report; then resume."""
    from ecot_jax.sweep import main

    data = write_synthetic_dataset(str(tmp_path / "ds"))
    with open(os.path.join(ROOT, "experiments", "smoke.yaml")) as f:
        spec = yaml.safe_load(f)
    spec["data"] = data
    spec["set"].update({k: v for k, v in (s.split("=", 1) for s in FAST)
                        if k not in ("recipe.max_len", "recipe.buckets", "recipe.think_min", "recipe.think_max")})
    spec["set"].update({"train.steps": 6, "recipe.reasoning_steps": 3, "sim.max_steps": 10, "sim.image_size": 32,
                        "recipe.buckets": "[32, 64, 128]", "recipe.max_len": 128})
    spec["eval"].update({"seeds": 1, "tasks": ["kitchen_stove/turn_on_the_stove"], "max_new_tokens": 40})
    exp = tmp_path / "smoke_slice.yaml"
    exp.write_text(yaml.safe_dump(spec))
    out = tmp_path / "out"
    # --train-only trains and stops: a checkpoint, no evaluation, no record, no report...
    assert main([str(exp), "--only", "vla", "--train-only", "--out", str(out)]) == 0
    vla = out / "runs" / "vla"
    assert (vla / "checkpoints").is_dir() and not (vla / "sweep_record.json").exists()
    assert not list(vla.glob("eval_*")) and not (out / "report.md").exists()
    trained = os.path.getmtime(vla / "train_summary.json")
    # ...and the full sweep then evaluates that run without training it again.
    assert main([str(exp), "--only", "vla", "dropout", "--out", str(out)]) == 0
    assert os.path.getmtime(vla / "train_summary.json") == trained
    md = (out / "report.md").read_text()
    assert "vla [direct]" in md and "dropout [reason]" in md and "paper 82.0" in md and "control Hz" in md
    assert (out / "report.csv").read_text().count("\n") == 1 + 2 * 3  # header + (split, average) x 3 columns
    assert (out / "report.png").stat().st_size > 1000
    # An interrupted / repeated sweep skips what is finished.
    mtime = os.path.getmtime(out / "runs" / "vla" / "train_summary.json")
    record = (vla / "sweep_record.json").read_text()
    assert main([str(exp), "--only", "vla", "--out", str(out)]) == 0
    assert os.path.getmtime(out / "runs" / "vla" / "train_summary.json") == mtime
    assert (vla / "sweep_record.json").read_text() == record  # the finished run keeps its own times
    # An evaluation interrupted after its last wave, before its results: the re-run resumes it
    # from its journal (the wave is not run again).
    ev_dir = vla / "eval_direct"
    done = json.loads((ev_dir / "results.json").read_text())
    lines = (ev_dir / "progress.jsonl").read_text().splitlines()
    assert json.loads(lines[-1]) == {"finished": spec["eval"]["splits"]}
    (ev_dir / "progress.jsonl").write_text("\n".join(lines[:-1]) + "\n")
    os.remove(ev_dir / "results.json")
    assert main([str(exp), "--only", "vla", "--out", str(out)]) == 0
    again = json.loads((ev_dir / "results.json").read_text())
    assert again["splits"] == done["splits"] and again["timing"]["resumed_episodes"] == 1
    assert again["timing"]["episodes"] == 0
    # evaluations without a batch-1 latency (a shared device defers it) get it measured afterwards
    import ecot_jax.sweep as sweep_mod

    rec_file = vla / "sweep_record.json"
    rec = json.loads(rec_file.read_text())
    for k in ("decision_latency_batch1_s", "decision_hz_batch1", "control_hz_batch1"):
        rec["evals"]["direct"]["timing"].pop(k)
    rec_file.write_text(json.dumps(rec))
    plan = sweep_mod.load_plan(str(exp))
    plan["runs"] = [r for r in plan["runs"] if r["name"] in ("vla", "dropout")]
    assert sweep_mod.retime_runs(plan, str(out)) == 1
    assert json.loads(rec_file.read_text())["evals"]["direct"]["timing"]["decision_hz_batch1"] > 0
    assert sweep_mod.retime_runs(plan, str(out)) == 0
    # --report-only rebuilds the table from the finished runs (the file's other runs are left out)
    os.remove(out / "report.md")
    assert main([str(exp), "--report-only", "--out", str(out)]) == 0
    assert "dropout [reason]" in (out / "report.md").read_text()
    assert os.path.getmtime(out / "runs" / "vla" / "train_summary.json") == mtime
    assert main([str(exp), "--report-only", "--out", str(tmp_path / "none")]) == 2
    assert "holds no runs yet" in capsys.readouterr().err
    # An edited file no longer describes the finished run: refused, naming what changed.
    spec["set"]["train.steps"] = 7
    exp.write_text(yaml.safe_dump(spec))
    capsys.readouterr()
    assert main([str(exp), "--only", "vla", "--out", str(out)]) == 2
    assert re.search(r"run vla: .* other settings than the file's \(train.steps: 6 in the run, 7 now",
                     capsys.readouterr().err)


def test_shared_device_schedule(tmp_path, monkeypatch):
    """On one shared device the runs train one at a time (each with the device to itself) while
    finished runs are evaluated beside the training; a run that fails gets one more try alone."""
    import subprocess

    from ecot_jax import sweep
    from ecot_jax.config import apply_override

    plan = sweep.load_plan(os.path.join(ROOT, "experiments", "smoke.yaml"))
    plan["runs"] = [r for r in plan["runs"] if r["name"] in ("vla", "ecot", "dropout")]
    for r in plan["runs"]:
        r["cfg"] = apply_override(apply_override(r["cfg"], "sweep.parallel_runs=3"), "sweep.gpus_per_run=0")
    live, events, retried = [], [], []

    class FakePopen:  # a subprocess that finishes after three polls
        def __init__(self, cmd, env=None, **kw):
            self.name = cmd[cmd.index("--only") + 1]
            self.kind = "train" if "--train-only" in cmd else "eval"
            self.polls, self.returncode = 0, None
            events.append((self.kind, self.name, [(p.kind, p.name) for p in live]))
            if "XLA_PYTHON_CLIENT_MEM_FRACTION" in env or self.name != "ecot":  # the retry alone: the whole device
                assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == ("0.5" if self.kind == "train" else "0.200")
            assert env["ECOT_PARENT_PID"] == str(os.getpid())  # the runs end with the sweep
            live.append(self)

        def wait(self):  # only the retry waits
            retried.append(self.name)
            live.remove(self)
            return 0

        def poll(self):
            self.polls += 1
            if self.polls >= 3 and self.returncode is None:
                self.returncode = 1 if (self.name, self.kind) == ("ecot", "eval") else 0
                live.remove(self)
            return self.returncode

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    monkeypatch.setattr(sweep.time, "sleep", lambda s: None)
    sweep._spawn_parallel(plan, type("A", (), {"train_only": False})(), str(tmp_path))
    trains = [e for e in events if e[0] == "train"]
    assert [e[1] for e in trains] == [r["name"] for r in sweep._longest_first(plan)]
    assert all(not any(k == "train" for k, _ in e[2]) for e in trains)  # never two trainings at once
    evals = [e for e in events if e[0] == "eval"]
    assert sorted(e[1] for e in evals) == ["dropout", "ecot", "ecot", "vla"]  # ecot's retry too
    assert any(any(k == "train" for k, _ in e[2]) for e in evals)  # evaluation beside a training
    assert retried == ["ecot"]


def test_report_averages_and_missing_values(tmp_path):
    """The paper's average only beside an average over all three splits; '-' for missing values."""
    import csv

    from ecot_jax.eval.report import build_report

    def res(splits, hz):
        return {"splits": {s: {"mean": m, "stderr": 0.1, "episodes": n, "tasks": {}} for s, (m, n) in splits.items()},
                "timing": {"control_hz_batch1": hz, "decision_hz_batch1": None}}

    all3 = {"standard": (0.9, 100), "perturb": (0.6, 50), "perturb_distractors": (0.3, 50)}
    recs = [{"name": "e", "recipe": "ecot", "train": {"metrics": {"action_acc": None}}, "evals": {
                "reason": res(all3, None), "direct": res({"standard": (0.5, 10)}, 12.0)}},
            {"name": "v", "recipe": "vla", "train": {}, "evals": {"direct": res({"perturb": (0.5, 40)}, float("nan"))}}]
    plan = {"name": "t", "path": "t.yaml", "splits": ["standard", "perturb", "perturb_distractors"]}
    build_report(plan, recs, str(tmp_path))
    md = (tmp_path / "report.md").read_text()
    avg = next(l for l in md.splitlines() if l.startswith("| average"))
    cells = [c.strip() for c in avg.strip("|").split("|")]
    assert cells[1] == "67.5 ± 3.3 (paper 76.6)"  # (90 + 30 + 15) / 200, all three splits
    assert cells[2] == "50.0 ± 15.8" and cells[3] == "50.0 ± 7.9"  # partial averages: no paper number
    assert "(full ECoT)" in md and "(standard VLA)" in md
    hz = next(l for l in md.splitlines() if l.startswith("| control Hz"))
    assert [c.strip() for c in hz.strip("|").split("|")][1:] == ["-", "12.0", "-"]
    rows = list(csv.DictReader(open(tmp_path / "report.csv")))
    av = [r for r in rows if r["split"] == "average"]
    assert [r["paper"] for r in av] == ["76.6", "", ""] and av[0]["episodes"] == "200"
    assert rows[0]["column"] == "full ECoT" and "tokens_per_decision" in rows[0]
    assert (tmp_path / "report.png").stat().st_size > 1000
