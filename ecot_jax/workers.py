"""Spreading a suite's scenes over worker processes (sim.check, data.generate, rollout).

Each scene is its own MJX model, so its programs compile separately, and XLA compiles a
program on one CPU core: scenes in N processes compile about N times faster side by side.
Groups are whole scenes, so results do not depend on the grouping.
"""

from __future__ import annotations

import signal
import subprocess
from typing import Sequence


def balance(weights: dict[str, int], n: int) -> list[list[str]]:
    """Split the keys (scenes) into at most n groups of about equal total weight, largest first."""
    groups: list[list[str]] = [[] for _ in range(min(n, len(weights)))]
    load = [0] * len(groups)
    for s in sorted(weights, key=lambda s: -weights[s]):
        i = load.index(min(load))
        groups[i].append(s)
        load[i] += weights[s]
    return [g for g in groups if g]


def task_groups(tasks: Sequence, n: int) -> list[list[str]]:
    """Task names (of TaskSpecs with .name and .scene) in at most n groups of whole scenes."""
    by_scene: dict[str, list[str]] = {}
    for t in tasks:
        by_scene.setdefault(t.scene, []).append(t.name)
    return [[name for s in g for name in by_scene[s]] for g in balance({s: len(v) for s, v in by_scene.items()}, n)]


def run_all(cmds: Sequence[Sequence[str]], grace_s: float = 8.0, **popen) -> list[str]:
    """Run the commands side by side and wait; returns one message per command that failed.

    On Ctrl-C (or `timeout -s INT`) the workers get SIGINT, `grace_s` seconds to save what they
    finished, then SIGKILL; the interruption is reported as a failure, not raised."""
    procs = [subprocess.Popen(list(c), **popen) for c in cmds]
    failed = []
    try:
        for p, c in zip(procs, cmds):
            if p.wait() != 0:
                failed.append(f"exit {p.returncode}: {' '.join(c[-4:])}")
    except KeyboardInterrupt:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
        failed.append("interrupted")
    return failed
