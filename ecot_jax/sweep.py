"""Experiments as YAML: train and evaluate a grid of runs, then build the paper's table.

    python -m ecot_jax.sweep experiments/smoke.yaml                 # all runs, then the report
    python -m ecot_jax.sweep experiments/libero90_gpu.yaml --dry-run
    python -m ecot_jax.sweep experiments/smoke.yaml --only vla --out runs/sweeps/smoke
    python -m ecot_jax.sweep experiments/smoke.yaml --report-only   # the table of the runs done so far

An experiment file:

    name: smoke
    preset: tiny                      # base preset
    set: {train.steps: 60}            # overrides applied to every run (dotted keys)
    data: null                        # dataset dir shared by all runs (null: built-in default)
    eval: {seeds: 2, splits: [standard], suite: core, batch: 0}
    runs:                             # a list of runs ...
      - {name: vla, recipe: vla, modes: [direct]}
      - {name: ecot, recipe: ecot, modes: [reason], set: {train.steps: 80}}
    grid:                             # ... and/or a grid: the product of the lists
      recipe: [vla, dropout]
      train.seed: [0, 1]
      modes: [[direct]]

Each run trains (`ecot_jax.train.train`) into OUT/runs/NAME and is then evaluated for each of
its modes and the listed splits into OUT/runs/NAME/eval_MODE. A run whose outputs exist is
skipped, so an interrupted sweep resumes where it stopped (a half-trained run resumes from
its checkpoint, a half-evaluated one from its evaluation's journal, as `rollout --resume`).
With `sweep.parallel_runs: N` runs go to N subprocesses side by side, each given
`sweep.gpus_per_run` GPUs through CUDA_VISIBLE_DEVICES; with `gpus_per_run: 0` the runs
share every visible device: one trains at a time, with the device to itself, while up to N-1
finished runs are evaluated beside it (evaluation is mostly the host's work). A run that fails
gets one more try alone, resuming from its checkpoint.

Reports in OUT: `report.md` and `report.csv` (rows: splits; columns: recipe x mode; mean +/-
standard error, the paper's LIBERO-90 number beside ours where they correspond, and each
policy's control rate), and `report.png` (a bar plot).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import itertools
import json
import logging
import os
import re
import subprocess
import sys
import time
from typing import Any, Optional

from ecot_jax import recipes, workers
from ecot_jax.cli import main_wrapper
from ecot_jax.config import Config, ConfigError, apply_override, check_values, load_config, parse_splits, read_yaml_file
from ecot_jax.errors import UserError
from ecot_jax.data.generate import generate_dataset
from ecot_jax.eval.cost import estimate, print_cost
from ecot_jax.eval.report import build_report
from ecot_jax.eval.study import check_study, column_id, plot_paired, study_lines, update_results_file
from ecot_jax.fsutil import atomic_write_json, atomic_write_text
from ecot_jax.rollout import add_batch1_timing, evaluate
from ecot_jax.runs import ConfigMismatch, check_resume_config
from ecot_jax.sim.tasks import get_suite
from ecot_jax.train import train

log = logging.getLogger("ecot_jax.sweep")

RUN_KEYS = {"name", "recipe", "modes", "set", "preset"}
TOP_KEYS = {"name", "preset", "set", "data", "eval", "runs", "grid", "description", "sweep", "generate", "baseline",
            "claims", "budget_minutes"}
EVAL_KEYS = {"seeds", "seed_start", "splits", "suite", "batch", "tasks", "video", "max_new_tokens", "workers",
             "references", "reference_seeds"}
GENERATE_KEYS = {"suite", "demos_per_task", "seed", "workers"}


def _check_keys(d: dict, allowed: set, where: str) -> None:
    for k in d:
        if k not in allowed:
            near = difflib.get_close_matches(str(k), sorted(allowed), n=1, cutoff=0.0)
            raise UserError(f"{where}: unknown key {k!r}; valid keys: {', '.join(sorted(allowed))}"
                            + (f" (nearest: {near[0]})" if near else ""))


def _overrides(d: Optional[dict]) -> list[str]:
    out = []
    for k, v in (d or {}).items():
        if isinstance(v, (list, tuple)):
            v = "[" + ", ".join(str(x) for x in v) + "]"
        elif v is None:
            v = "null"
        out.append(f"{k}={v}")
    return out


def _mapping(value: Any, where: str) -> dict:
    """`value` as a dict (None -> {}); UserError if the YAML gave something else."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise UserError(f"{where} must be a mapping (key: value lines), got {type(value).__name__} {value!r}")
    return dict(value)


def _str_list(value: Any, where: str) -> Optional[list[str]]:
    """A list of strings; a single string is a one-item list (None stays None)."""
    if value is None:
        return None
    if isinstance(value, str):
        return [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, (str, int, float)) for v in value):
        raise UserError(f"{where} must be a list of names, e.g. [a, b], got {value!r}")
    return [str(v) for v in value]


_NAME_CHARS = "A-Za-z0-9_.,:=+-"  # a run's name is its directory under OUT/runs
_NAME_OK = re.compile(f"^[A-Za-z0-9][{_NAME_CHARS}]*$")


def _safe_name(name: str) -> str:
    """A generated run name as a directory name: other characters than _NAME_CHARS become '-'."""
    return re.sub(f"[^{_NAME_CHARS}]+", "-", name).strip("-.") or "run"


def check_name(name: str, where: str, what: str, folder: str) -> str:
    """`name`, which becomes a directory in `folder` (as errors describe it): a UserError naming
    it and what is valid when it would leave that folder or is not one plain directory name (a
    '/', '..', an absolute path, a leading '.' or '-', other characters than _NAME_CHARS)."""
    if not _NAME_OK.match(name) or ".." in name:
        raise UserError(f"{where}: {what} {name!r} is not a plain directory name inside {folder}; use letters, "
                        f"digits and _ . , : = + - (no '/', '..' or absolute path), starting with a letter or digit")
    return name


def load_plan(path: str) -> dict:
    """Parse an experiment file into {name, eval, data, runs: [{name, recipe, modes, cfg}]}."""
    try:
        spec = read_yaml_file(path, "experiment file") or {}
    except ConfigError as e:
        raise UserError(str(e)) from None
    if not isinstance(spec, dict):
        raise UserError(f"{path}: expected a mapping at the top level")
    _check_keys(spec, TOP_KEYS, path)
    # the sweep's name is its output directory runs/sweeps/NAME (without --out); the file's own
    # name stands in for a missing one
    plan_name = spec.get("name")
    if plan_name in (None, ""):
        plan_name = _safe_name(os.path.splitext(os.path.basename(path))[0])
    else:
        plan_name = check_name(str(plan_name), path, "name", "runs/sweeps/ (a sweep's name is its directory there)")
    for key in ("set", "sweep"):
        spec[key] = _mapping(spec.get(key), f"{path}: {key}")
    ev = _mapping(spec.get("eval"), f"{path}: eval")
    _check_keys(ev, EVAL_KEYS, f"{path}: eval")
    for key in ("splits", "tasks"):
        if key in ev:
            ev[key] = _str_list(ev[key], f"{path}: eval.{key}")
    runs_spec = spec.get("runs")
    if runs_spec is None:
        runs_spec = []
    if not isinstance(runs_spec, list):
        raise UserError(f"{path}: runs must be a list of runs (lines starting with '- '), each a mapping "
                        f"like {{name: vla, recipe: vla, modes: [direct]}}; got {type(runs_spec).__name__}")
    for i, r in enumerate(runs_spec):
        if not isinstance(r, dict):
            raise UserError(f"{path}: runs[{i}] must be a mapping like {{name: vla, recipe: vla, modes: [direct]}}, "
                            f"got {r!r}")
    runs_spec = [dict(r) for r in runs_spec]
    grid = _mapping(spec.get("grid"), f"{path}: grid")
    if grid:
        keys = list(grid)
        for combo in itertools.product(*[grid[k] if isinstance(grid[k], list) else [grid[k]] for k in keys]):
            run: dict[str, Any] = {"set": {}}
            for k, v in zip(keys, combo):
                if k in RUN_KEYS:
                    run[k] = v
                else:
                    run["set"][k] = v
            if "name" not in run:
                parts = [str(run.get("recipe", "run"))] + [f"{k.split('.')[-1]}{v}" for k, v in run["set"].items()]
                if "modes" in grid:  # a grid over modes: the mode tells the runs apart
                    parts += [str(m) for m in (_str_list(run.get("modes"), f"{path}: grid.modes") or [])]
                run["name"] = _safe_name("_".join(parts))
            runs_spec.append(run)
    if not runs_spec:
        raise UserError(f"{path}: no runs (give 'runs:' and/or 'grid:')")
    runs = []
    seen = set()
    for r in runs_spec:
        _check_keys(r, RUN_KEYS, f"{path}: run {r.get('name', '?')}")
        if "recipe" not in r:
            raise UserError(f"{path}: run {r.get('name', '?')} has no recipe")
        name = check_name(str(r.get("name") or r["recipe"]), path, "run name",
                          "OUT/runs/ (a run's name is its directory there)")
        if name in seen:
            raise UserError(f"{path}: two runs are named {name!r}; names must be unique")
        seen.add(name)
        r["set"] = _mapping(r.get("set"), f"{path}: run {name}: set")

        try:
            recipes.check_recipe_name(r["recipe"])
        except ConfigError as e:
            raise UserError(f"{path}: run {name}: {e}") from None
        try:
            cfg = load_config(preset=r.get("preset") or spec.get("preset") or "tiny",
                              overrides=_overrides(spec.get("set")) + _overrides(spec.get("sweep") and
                                                                                 {f"sweep.{k}": v for k, v in spec["sweep"].items()})
                              + _overrides(r.get("set")) + [f"recipe.name={r['recipe']}"])
        except ConfigError as e:
            raise UserError(f"{path}: run {name}: {e}") from None
        modes = _str_list(r.get("modes"), f"{path}: run {name}: modes") or [recipes.default_mode(r["recipe"])]
        for m in modes:
            try:
                recipes.parse_mode(m)
            except ValueError as e:
                raise UserError(f"{path}: run {name}: {e}") from None
        runs.append({"name": name, "recipe": r["recipe"], "modes": list(dict.fromkeys(modes)), "cfg": cfg})
    try:  # `all` is the three; each split once
        splits = list(parse_splits(",".join(str(s) for s in ev.get("splits") or ["standard"]), "eval.splits"))
    except ConfigError as e:
        raise UserError(f"{path}: {e}") from None
    plan = {"name": plan_name, "eval": ev, "splits": splits, "data": spec.get("data"), "runs": runs, "path": path}
    _check_evaluations(plan)
    plan["study"] = check_study(spec, [column_id(r["name"], m) for r in runs for m in r["modes"]], path)
    plan["generate"] = _generate_spec(spec, ev, path)
    budget = spec.get("budget_minutes")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, float)) or budget <= 0):
        raise UserError(f"{path}: budget_minutes {budget!r} must be a positive number (GPU minutes on one H100)")
    plan["budget_minutes"] = budget
    return plan


def _generate_spec(spec: dict, ev: dict, path: str) -> Optional[dict]:
    """The file's `generate:` mapping (the dataset `data:` names, made by the sweep when it is
    missing or unfinished), checked; None without one."""
    g = spec.get("generate")
    if g is None:
        return None
    g = _mapping(g, f"{path}: generate")
    _check_keys(g, GENERATE_KEYS, f"{path}: generate")
    if not spec.get("data"):
        raise UserError(f"{path}: generate: needs a `data:` directory to write the dataset to")
    out = {"suite": str(g.get("suite") or ev.get("suite") or "core"), "seed": g.get("seed", 0),
           "workers": g.get("workers", 1), "demos_per_task": g.get("demos_per_task")}
    for k, lo in (("demos_per_task", 1), ("seed", 0), ("workers", 1)):
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise UserError(f"{path}: generate.{k} {v!r} must be an integer >= {lo}")
    try:
        get_suite(out["suite"])
    except KeyError as e:
        raise UserError(f"{path}: generate.suite: {str(e).strip(chr(39) + chr(34))}") from None
    return out


def _check_evaluations(plan: dict) -> None:
    """Every run's evaluation settings, checked before anything trains: a bad seed count, suite
    or task name would otherwise surface only after the first run's training."""

    path = plan["path"]
    for run in plan["runs"]:
        for mode in run["modes"]:
            try:
                ecfg = _eval_cfg(run["cfg"], plan, mode)
                check_values(ecfg)
                get_suite(ecfg.sim.suite).check_task_names(ecfg.eval.tasks)
            except ConfigError as e:
                raise UserError(f"{path}: run {run['name']}: evaluation: {e}") from None


def _eval_cfg(cfg: Config, plan: dict, mode: str) -> Config:
    ev = plan["eval"]
    sets = [f"eval.mode={mode}", "eval.split=" + ",".join(plan["splits"])]
    for k in ("seeds", "seed_start", "batch", "video", "max_new_tokens", "workers"):
        if k in ev:
            sets.append(f"eval.{k}={ev[k]}")
    if "suite" in ev:
        sets.append(f"sim.suite={ev['suite']}")
    if ev.get("tasks"):
        sets.append("eval.tasks=[" + ", ".join(ev["tasks"]) + "]")

    for s in sets:
        cfg = apply_override(cfg, s)
    return cfg


def eval_dir_of(run_dir: str, mode: str) -> str:
    """Where a run's evaluation in `mode` lives: RUN/eval_MODE (`:` as `_`, e.g. eval_thinking_100)."""
    return os.path.join(run_dir, "eval_" + mode.replace(":", "_"))


def run_one(plan: dict, run: dict, out: str, train_only: bool = False, batch1_timing: bool = True) -> dict | None:
    """Train (or resume) one run, then evaluate each of its modes; skips finished parts.

    With `train_only`, stops after training (the checkpoint is what the caller wants) and writes
    no sweep record, so a later full sweep still evaluates the run. `batch1_timing=False` leaves
    the batch-1 latency to `retime_runs` (an evaluation beside a training would time the
    training's interference)."""

    run_dir = os.path.join(out, "runs", run["name"])
    cfg: Config = run["cfg"].replace(out=run_dir)
    summary_file = os.path.join(run_dir, "train_summary.json")
    t0 = time.time()
    did_work = False
    if os.path.isdir(os.path.join(run_dir, "assets")):  # trained (or begun) earlier: with these settings?

        try:
            data = plan.get("data")
            check_resume_config(run_dir, cfg if not data else cfg.replace(
                data=dataclasses.replace(cfg.data, path=os.path.abspath(data))),
                ignore_data_path=not data, strict=True)
        except ConfigMismatch as e:
            raise UserError(f"{plan['path']}: run {run['name']}: {run_dir} holds a run trained with other "
                            f"settings than the file's ({e.diffs}); delete {run_dir} to train it again, or "
                            f"use another --out") from None
    evals_left = [m for m in run["modes"] if not os.path.exists(os.path.join(eval_dir_of(run_dir, m), "results.json"))]
    if os.path.exists(summary_file) and not train_only and evals_left and \
            not os.path.isdir(os.path.join(run_dir, "checkpoints")):
        # carried from another machine (tools/gpu_carry.sh) without its checkpoint, with modes left to
        # evaluate: train it again (the same settings and seed; on the same card type with
        # deterministic XLA ops, the same weights), keeping the earlier summary beside it
        log.info("[%s] trained elsewhere, its checkpoint not here, %s left to evaluate: training again",
                 run["name"], ", ".join(evals_left))
        os.replace(summary_file, os.path.join(run_dir, "train_summary.earlier.json"))
    if os.path.exists(summary_file):
        log.info("[%s] trained already: skipping training", run["name"])
        with open(summary_file) as f:
            summary = json.load(f)
        # as long as it took where it trained, over all its calls (older summaries: the last call)
        train_time = float(summary.get("run_wall_time_s", summary.get("wall_time_s", 0.0)))
    else:
        resume = os.path.isdir(os.path.join(run_dir, "checkpoints"))
        summary = train(cfg, data_dir=plan.get("data"), resume=resume)
        did_work = True
        # a resumed run: its earlier calls' time too
        train_time = max(time.time() - t0, float(summary.get("run_wall_time_s", 0.0)))
    if train_only:
        return None
    t_eval = time.time()
    evals = {}
    for mode in run["modes"]:
        eval_dir = eval_dir_of(run_dir, mode)
        res_file = os.path.join(eval_dir, "results.json")
        ecfg = _eval_cfg(cfg, plan, mode)
        stale = os.path.exists(res_file) and _stale_eval(res_file, ecfg, plan)
        if stale:
            log.info("[%s] %s was evaluated with other settings (%s): evaluating again", run["name"], mode, stale)
        if os.path.exists(res_file) and not stale:
            log.info("[%s] %s evaluated already: skipping", run["name"], mode)
        else:
            did_work = True
            # an evaluation interrupted earlier (same settings) resumes from its journal
            evaluate(ecfg, policy_kind="checkpoint", checkpoint=run_dir, out=eval_dir, progress=False,
                     batch1_timing=batch1_timing, resume="auto")
        with open(res_file) as f:
            evals[mode] = json.load(f)
    rec_file = os.path.join(run_dir, "sweep_record.json")
    if not did_work and os.path.exists(rec_file):  # finished earlier: keep that run's own times
        with open(rec_file) as f:
            return json.load(f)
    eval_time = time.time() - t_eval
    record = {"name": run["name"], "recipe": run["recipe"], "train": summary, "evals": evals,
              "wall_time_s": train_time + eval_time, "train_time_s": train_time, "eval_time_s": eval_time}
    atomic_write_text(rec_file, json.dumps(record, indent=1, default=str))  # a kill mid-write leaves the old one
    return record


def retime_runs(plan: dict, out: str) -> int:
    """Measure the batch-1 latency of every finished evaluation that lacks it (those a shared
    device ran beside a training), one after another with the device to itself, and update the
    run's record. Returns how many were measured."""

    n = 0
    for run in plan["runs"]:
        run_dir = os.path.join(out, "runs", run["name"])
        rec_file = os.path.join(run_dir, "sweep_record.json")
        if not os.path.exists(rec_file):
            continue
        with open(rec_file) as f:
            record = json.load(f)
        changed = False
        for mode in run["modes"]:
            eval_dir = eval_dir_of(run_dir, mode)
            timing = record.get("evals", {}).get(mode, {}).get("timing", {})
            if "decision_latency_batch1_s" in timing or not os.path.exists(os.path.join(eval_dir, "results.json")):
                continue
            log.info("[%s] %s: batch-1 latency, alone on the device", run["name"], mode)
            record["evals"][mode] = add_batch1_timing(eval_dir, _eval_cfg(run["cfg"].replace(out=run_dir), plan, mode))
            changed = True
            n += 1
        if changed:
            atomic_write_json(rec_file, record, indent=1)
    return n


def _stale_eval(res_file: str, ecfg: Config, plan: dict) -> str:
    """'' if the results in `res_file` were produced with the evaluation settings `ecfg` and the
    plan's splits ask for, else what differs."""
    with open(res_file) as f:
        res = json.load(f)
    want = {"suite": ecfg.sim.suite, "mode": ecfg.eval.mode, "seeds": ecfg.eval.seeds,
            "seed_start": ecfg.eval.seed_start}
    # a setting the results do not record (None: an expert's mode) cannot differ
    diff = [f"{k} {res[k]!r} -> {v!r}" for k, v in want.items() if res.get(k) is not None and res[k] != v]
    if set(res.get("splits", {})) != set(plan["splits"]):
        diff.append(f"splits {sorted(res.get('splits', {}))} -> {sorted(plan['splits'])}")
    if ecfg.eval.tasks:
        done = {t for sp in res.get("splits", {}).values() for t in sp.get("tasks", {})}
        if done != set(ecfg.eval.tasks):
            diff.append(f"{len(done)} tasks -> {len(ecfg.eval.tasks)} other tasks")
    return "; ".join(diff)


def _longest_first(plan: dict) -> list[dict]:
    """The plan's runs, the costliest first, so that a pool of parallel runs ends together.

    Cost in units of the cheapest run's training: training samples, plus one per evaluation mode
    (compiling and stepping the scenes) and one more per reasoning mode (decoding the reasoning).
    Ties keep the file's order; the report keeps the file's order whatever the launch order.
    """
    rows = {r["name"]: r for r in estimate(plan)}
    least = max(1, min(r["train_samples"] for r in rows.values()))

    def cost(run):
        r = rows[run["name"]]
        return r["train_samples"] / least + len(run["modes"]) + sum(m == "reason" for m in run["modes"])

    return sorted(plan["runs"], key=cost, reverse=True)


def _spawn_parallel(plan: dict, args, out: str) -> None:
    """Run the pending runs in subprocesses, `sweep.parallel_runs` at a time.

    On disjoint GPUs (`sweep.gpus_per_run` >= 1) each subprocess trains and evaluates one run.
    On one shared device (`gpus_per_run: 0`) the runs train one at a time, each with the device
    to itself, while up to `parallel_runs - 1` finished runs are evaluated beside it. Four runs
    training side by side on one H200 got about 1,800 samples/s between them (2026-12-15), where
    one alone gets about 4,200; an evaluation spends most of its time compiling its scenes on the
    host's cores, so it overlaps a training better than another training does (the card still
    time-slices between the processes while they step). A run that fails gets one more try
    alone at the end, resuming from its checkpoint.
    """
    first_cfg: Config = plan["runs"][0]["cfg"]
    par = max(1, first_cfg.sweep.parallel_runs)
    shared = first_cfg.sweep.gpus_per_run == 0
    pending = _longest_first(plan)
    failed: list[dict] = []

    def command(run, train_only):
        # on a shared device the batch-1 latency is measured at the end, alone (retime_runs)
        return [sys.executable, "-m", "ecot_jax.sweep", plan["path"], "--only", run["name"], "--out", out,
                "--no-report", "--serial"] + (["--train-only"] if train_only else []) \
            + (["--no-batch1-timing"] if shared else [])

    def logfile(run):
        return open(os.path.join(out, f"{run['name']}.log"), "a")

    children: list = []

    def launch(run, env, train_only=False):
        # workers.popen: a run ends with the sweep, even when the sweep is killed
        with logfile(run) as logf:  # the child keeps its own copy of the descriptor
            p = workers.popen(command(run, train_only), env=env, stdout=logf, stderr=subprocess.STDOUT)
        children.append(p)
        return p

    def finished(p, run, what):
        if p.returncode != 0:
            log.error("run %s: %s exited with code %d (see %s)", run["name"], what, p.returncode,
                      os.path.join(out, f"{run['name']}.log"))
            failed.append(run)
            return False
        return True

    try:
        if shared:
            n_eval = max(1, par - 1)
            train_env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", XLA_PYTHON_CLIENT_MEM_FRACTION="0.5")
            eval_env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false",
                            XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.4 / n_eval:.3f}")
            training: Optional[tuple] = None
            to_eval: list[dict] = []
            evaluating: list[tuple] = []
            while pending or training or to_eval or evaluating:
                if training is None and pending:
                    run = pending.pop(0)
                    if os.path.exists(os.path.join(out, "runs", run["name"], "train_summary.json")):
                        to_eval.append(run)  # trained earlier: straight to evaluation
                    else:
                        log.info("training %s (alone on the device)", run["name"])
                        training = (launch(run, train_env, train_only=True), run)
                if not args.train_only:
                    while to_eval and len(evaluating) < n_eval:
                        run = to_eval.pop(0)
                        log.info("evaluating %s%s", run["name"], " beside the training" if training else "")
                        evaluating.append((launch(run, eval_env), run))
                else:
                    to_eval.clear()
                time.sleep(2)
                if training is not None and training[0].poll() is not None:
                    if finished(training[0], training[1], "training"):
                        to_eval.append(training[1])
                    training = None
                for item in list(evaluating):
                    if item[0].poll() is not None:
                        evaluating.remove(item)
                        finished(item[0], item[1], "evaluation")
        else:
            gpr = first_cfg.sweep.gpus_per_run
            active: list[tuple] = []
            free = list(range(par * gpr))
            while pending or active:
                while pending and len(free) >= gpr:
                    run = pending.pop(0)
                    gpus, free = free[:gpr], free[gpr:]
                    log.info("launching %s on GPU(s) %s", run["name"], gpus)
                    env = dict(os.environ, CUDA_VISIBLE_DEVICES=",".join(map(str, gpus)))
                    active.append((launch(run, env, train_only=args.train_only), gpus, run))
                time.sleep(2)
                for p, gpus, run in list(active):
                    if p.poll() is not None:
                        active.remove((p, gpus, run))
                        free += gpus
                        finished(p, run, "the run")
    except BaseException:  # Ctrl-C or an error: the runs stop with the sweep (a re-run resumes them)
        workers.stop_all(children)
        raise
    # one more try for each failed run, alone, with the whole device; it resumes where it stopped
    for run in failed:
        log.warning("retrying %s alone", run["name"])
        p = launch(run, None, args.train_only)
        try:
            rc = p.wait()
        except BaseException:
            workers.stop_all([p])
            raise
        if rc != 0:
            log.error("run %s failed again alone (code %d)", run["name"], rc)
    if shared and not args.train_only:
        retime_runs(plan, out)


@main_wrapper
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m ecot_jax.sweep", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("experiment", help="experiment YAML file (see experiments/)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these run names")
    p.add_argument("--dry-run", action="store_true", help="print the plan and estimated cost, run nothing")
    p.add_argument("--out", default=None, help="output dir (default runs/sweeps/<name>)")
    p.add_argument("--no-report", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--no-batch1-timing", action="store_true", help=argparse.SUPPRESS)  # shared-device children
    p.add_argument("--serial", action="store_true", help="ignore sweep.parallel_runs (run in this process)")
    p.add_argument("--train-only", action="store_true",
                   help="train the runs (or resume them) and stop: no evaluation, no report")
    p.add_argument("--report-only", action="store_true",
                   help="train and evaluate nothing: rebuild the report from the runs finished so far")
    p.add_argument("--results-md", default=None, metavar="FILE",
                   help="also put the report into FILE (e.g. experiments/RESULTS.md), replacing its earlier "
                        "version there (between the study's markers)")
    args = p.parse_args(argv)
    if args.report_only and (args.train_only or args.dry_run):
        raise UserError("--report-only cannot be combined with --train-only or --dry-run")
    plan = load_plan(args.experiment)
    if args.only:
        names = {r["name"] for r in plan["runs"]}
        bad = [n for n in args.only if n not in names]
        if bad:
            raise UserError(f"--only {bad}: no such run; runs in {args.experiment}: {', '.join(sorted(names))}")
        plan["runs"] = [r for r in plan["runs"] if r["name"] in args.only]
    out = args.out or os.path.join("runs", "sweeps", plan["name"])
    rows = estimate(plan)
    print(f"plan {plan['name']}: {len(rows)} runs -> {out}")
    print(f"{'run':24s} {'recipe':9s} {'model':8s} {'steps':>8s} {'samples':>10s} {'PFLOP':>8s} {'H100 min':>8s} "
          f"{'episodes':>9s}  modes")
    for r in rows:
        print(f"{r['name']:24s} {r['recipe']:9s} {r['model']:8s} {r['train_steps']:8d} {r['train_samples']:10d} "
              f"{r['train_pflop']:8.2f} {r['train_minutes_h100']:8.1f} {r['eval_episodes']:9d}  {','.join(r['modes'])}")
    print(f"total: {sum(r['train_samples'] for r in rows)} training samples, "
          f"{sum(r['train_pflop'] for r in rows):.2f} PFLOP of training (about "
          f"{sum(r['train_minutes_h100'] for r in rows):.1f} min on one H100 at the presets' measured MFU), "
          f"{sum(r['eval_episodes'] for r in rows)} evaluation episodes")
    print_cost(plan, rows)
    if args.dry_run:
        return 0
    if args.report_only:
        if not os.path.isdir(os.path.join(out, "runs")):
            raise UserError(f"--report-only: {out} holds no runs yet (no {os.path.join(out, 'runs')}); "
                            f"run the sweep first, or name its output with --out")
    elif plan.get("generate") and not args.report_only:
        g = plan["generate"]
        gen = generate_dataset(g["suite"], g["demos_per_task"], plan["data"], plan["runs"][0]["cfg"], seed=g["seed"],
                               workers=g["workers"], progress=False)
        log.info("data %s: %d demos (%d steps)", plan["data"], gen["kept"], gen["kept_steps"])
    elif plan.get("data") and not os.path.isdir(plan["data"]):
        raise UserError(f"{args.experiment}: data: {plan['data']} is not a directory; generate it first "
                        f"(python -m ecot_jax.data.generate --out {plan['data']} ...; see the file's comments) "
                        f"or set data: null for the built-in default")
    if not args.report_only:
        os.makedirs(out, exist_ok=True)
        with open(args.experiment) as src:
            atomic_write_text(os.path.join(out, "experiment.yaml"), src.read())
        first_cfg: Config = plan["runs"][0]["cfg"]
        if first_cfg.sweep.parallel_runs > 1 and not args.serial and len(plan["runs"]) > 1:
            _spawn_parallel(plan, args, out)
        else:
            for run in plan["runs"]:
                run_one(plan, run, out, train_only=args.train_only, batch1_timing=not args.no_batch1_timing)
    if args.no_report or args.train_only:
        return 0
    records = []
    for run in plan["runs"]:
        rec_file = os.path.join(out, "runs", run["name"], "sweep_record.json")
        if os.path.exists(rec_file):
            with open(rec_file) as f:
                records.append(json.load(f))
        else:
            log.warning("run %s has no record (failed?); left out of the report", run["name"])
    if args.report_only and not records:
        raise UserError(f"--report-only: no run in {os.path.join(out, 'runs')} has finished its evaluations yet")
    refs = run_references(plan, out, evaluate_missing=not args.report_only and not args.train_only)
    if records:
        lines = study_lines(plan, records, refs)
        if plot_paired(plan, records, os.path.join(out, "report_paired.png")):
            lines += ["", "![each column against the baseline](report_paired.png)"]
        rep = build_report(plan, records, out, extra_lines=lines)
        print(f"report: {rep['report']}")
        if args.results_md:
            with open(rep["report"]) as f:
                update_results_file(args.results_md, plan["name"], f.read().replace("# Sweep report:", "### Study:", 1))
            print(f"report also in {args.results_md} (section {plan['name']})")
    return 0


def run_references(plan: dict, out: str, evaluate_missing: bool = True) -> dict[str, dict]:
    """The file's reference policies (`eval.references`: the expert, the expert-chunk ceiling)
    on the same tasks, seeds and splits as the columns, in OUT/references/POLICY (resumable, like
    a run's evaluation); with `evaluate_missing=False`, only those evaluated already. The
    ceiling fits the dataset's VQ with the baseline run's tokenizer settings."""
    study = plan.get("study") or {}
    refs: dict[str, dict] = {}
    base = study.get("baseline")
    run = next((r for r in plan["runs"] if base and r["name"] == base.split("/")[0]), None)
    for pol in study.get("references") or []:
        d = os.path.join(out, "references", pol)
        res_file = os.path.join(d, "results.json")
        if run is None and not os.path.exists(res_file):
            log.warning("reference %s: the baseline run %s is not in this sweep: left out", pol, base)
            continue
        if run is not None:
            cfg = run["cfg"]
            if plan.get("data"):
                cfg = cfg.replace(data=dataclasses.replace(cfg.data, path=os.path.abspath(plan["data"])))
            ecfg = _eval_cfg(cfg, plan, base.split("/", 1)[1])
            if plan["eval"].get("reference_seeds"):
                ecfg = apply_override(ecfg, f"eval.seeds={plan['eval']['reference_seeds']}")
            stale = os.path.exists(res_file) and _stale_eval(res_file, ecfg, plan)
            if evaluate_missing and (stale or not os.path.exists(res_file)):
                evaluate(ecfg, policy_kind=pol, out=d, progress=False, batch1_timing=False, resume="auto")
        if os.path.exists(res_file):
            with open(res_file) as f:
                refs[pol] = json.load(f)
    return refs


if __name__ == "__main__":
    raise SystemExit(main())
