#!/usr/bin/env python3
"""Keep a sweep's finished work between device machines (see tools/gpu_carry.sh).

    python tools/gpu_carry.py STATE.tgz SNAPSHOT.tgz...   # merge each snapshot into STATE; list it

A snapshot is a results.tgz that tools/gpu_daemon.sh brought back (checkpoints and arrays left
out). STATE holds, under `sweep_runs/`, every run that finished its training (its
train_summary.json, assets and logs) with each mode's evaluation as far as it got (results.json
when finished, else the journal progress.jsonl), and the `references/` evaluations. Merging
keeps, per run and per evaluation, the most advanced copy: a finished evaluation over an
unfinished one, a longer journal over a shorter one, a later snapshot's copy over an earlier
one of the same standing. A run's sweep_record.json (all modes evaluated) comes with its run.
The device stages put STATE back under the sweep's output and resume: finished work is skipped,
a journal resumes where it stopped (the run is trained again first when its checkpoint stayed
behind: ecot_jax.sweep.run_one).
"""

from __future__ import annotations

import os
import shutil
import sys
import tarfile
import tempfile


def _standing(d: str) -> tuple[int, int]:
    """(finished, journal lines) of an evaluation directory."""
    if os.path.exists(os.path.join(d, "results.json")):
        return 1, 0
    j = os.path.join(d, "progress.jsonl")
    if not os.path.exists(j):
        return 0, 0
    with open(j) as f:
        return 0, sum(1 for _ in f)


def _runs(root: str) -> dict[str, str]:
    """Run name -> directory, for every trained run under `root` (any depth, `.../runs/NAME`)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        if "train_summary.json" in files and os.path.basename(os.path.dirname(dirpath)) == "runs":
            out[os.path.basename(dirpath)] = dirpath
    return out


def _references(root: str) -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(root):
        if os.path.basename(os.path.dirname(dirpath)) == "references" and (
                "results.json" in files or "progress.jsonl" in files):
            out[os.path.basename(dirpath)] = dirpath
    return out


def _merge_eval(src: str, dst: str) -> bool:
    if os.path.isdir(dst) and _standing(src) < _standing(dst):
        return False
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    return True


def merge(state: str, snapshots: list[str]) -> dict[str, list[str]]:
    acc = tempfile.mkdtemp()
    try:
        if os.path.exists(state):
            with tarfile.open(state) as t:
                t.extractall(acc, filter="data")
        runs_dir = os.path.join(acc, "sweep_runs", "runs")
        refs_dir = os.path.join(acc, "sweep_runs", "references")
        os.makedirs(runs_dir, exist_ok=True)
        os.makedirs(refs_dir, exist_ok=True)
        for snap in snapshots:
            tmp = tempfile.mkdtemp()
            try:
                with tarfile.open(snap) as t:
                    t.extractall(tmp, filter="data")
                for name, src in _runs(tmp).items():
                    dst = os.path.join(runs_dir, name)
                    os.makedirs(dst, exist_ok=True)
                    for entry in os.listdir(src):
                        s, d = os.path.join(src, entry), os.path.join(dst, entry)
                        if entry.startswith("eval_") and os.path.isdir(s):
                            _merge_eval(s, d)
                        elif os.path.isdir(s):
                            shutil.rmtree(d, ignore_errors=True)
                            shutil.copytree(s, d)
                        else:
                            shutil.copy2(s, d)
                for name, src in _references(tmp).items():
                    _merge_eval(src, os.path.join(refs_dir, name))
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(os.path.dirname(os.path.abspath(state)), exist_ok=True)
        with tarfile.open(state + ".tmp", "w:gz") as t:
            t.add(os.path.join(acc, "sweep_runs"), arcname="sweep_runs")
        os.replace(state + ".tmp", state)
        listing = {}
        for name in sorted(os.listdir(runs_dir)):
            d = os.path.join(runs_dir, name)
            listing[name] = [f"{e[5:]}:{'done' if _standing(os.path.join(d, e))[0] else 'partial'}"
                             for e in sorted(os.listdir(d)) if e.startswith("eval_")]
        for name in sorted(os.listdir(refs_dir)):
            listing[f"references/{name}"] = ["done" if _standing(os.path.join(refs_dir, name))[0] else "partial"]
        return listing
    finally:
        shutil.rmtree(acc, ignore_errors=True)


def main(argv: list[str]) -> int:
    if len(argv) < 1:
        print(__doc__, file=sys.stderr)
        return 2
    for name, evals in merge(argv[0], argv[1:]).items():
        print(f"{name}: {' '.join(evals) or 'trained, not evaluated'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
