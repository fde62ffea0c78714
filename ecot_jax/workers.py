"""Spreading a suite's scenes over worker processes (sim.check, data.generate, rollout).

Each scene is its own MJX model, so its programs compile separately, and XLA compiles a
program on one CPU core: scenes in N processes compile about N times faster side by side.
Groups are whole scenes, so results do not depend on the grouping.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Callable, Optional, Sequence


PARENT_ENV = "ECOT_PARENT_PID"
SLOTS_ENV = "ECOT_COMPILE_SLOTS"  # a directory of lock files, shared by one parent's workers


class CompileSlots:
    """At most `n` of a parent's worker processes compiling at once (`n` <= 0: no limit).

    A slot is an exclusive `flock` on one of n files in a directory the parent made and named in
    $ECOT_COMPILE_SLOTS: the kernel releases it when its holder exits, even by SIGKILL, so a
    worker that dies never leaves the others waiting. Why limit compilation: on an accelerator,
    N scenes compiling side by side all become ready at about the same time, N times later, and
    the device idles until then; with a few at a time the first scenes step on the device while
    the later ones compile on the host."""

    def __init__(self, directory: Optional[str], n: int):
        self.dir, self.n = directory, int(n)
        self._fd: Optional[int] = None

    @classmethod
    def from_env(cls, n: int) -> "CompileSlots":
        return cls(os.environ.get(SLOTS_ENV), n)

    @property
    def active(self) -> bool:
        return bool(self.dir) and self.n > 0

    def acquire(self, poll_s: float = 0.2) -> float:
        """Wait for a slot (no-op when inactive or already held); returns the seconds waited."""
        if not self.active or self._fd is not None:
            return 0.0
        t0 = time.perf_counter()
        while not self._try_all():
            time.sleep(poll_s)
        return time.perf_counter() - t0

    def _try_all(self) -> bool:
        """Take the first free slot, if any (without waiting)."""
        import fcntl

        for i in range(self.n):
            fd = os.open(os.path.join(self.dir, f"slot{i}"), os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            self._fd = fd
            return True
        return False

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops its flock
            self._fd = None


def die_with_parent_if_asked() -> None:
    """In a process started by `popen` (every CLI calls this first, via cli.main_wrapper): on
    Linux, ask for SIGTERM when the parent dies, even by SIGKILL, so that no orphaned worker or
    training goes on writing into outputs that a re-run then writes too; and stop at once if the
    parent is already gone. The variable is removed, so that grandchildren are not affected."""
    pid = os.environ.pop(PARENT_ENV, None)
    if pid is None or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != pid:  # the parent died before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


def popen(cmd: Sequence[str], env: Optional[dict] = None, **kw) -> subprocess.Popen:
    """subprocess.Popen for the project's worker and run processes (ecot_jax CLIs): they end
    with their parent (see die_with_parent_if_asked). Not a preexec_fn: forking a multithreaded
    JAX process to run Python code before exec risks deadlocks."""
    env = dict(os.environ if env is None else env, **{PARENT_ENV: str(os.getpid())})
    return subprocess.Popen(list(cmd), env=env, **kw)


def stop_all(procs: Sequence[subprocess.Popen], grace_s: float = 8.0) -> None:
    """SIGINT to the running ones, `grace_s` seconds to save what they finished, then SIGKILL."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            p.kill()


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


def shared_device_env(env: Optional[dict] = None) -> dict:
    """The environment of processes that share one accelerator: JAX's allocator takes memory
    as it needs it instead of 75% of the card at start (which leaves the second process none),
    unless the user chose a setting."""
    env = dict(os.environ if env is None else env)
    if "XLA_PYTHON_CLIENT_PREALLOCATE" not in env and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def run_all(cmds: Sequence[Sequence[str]], grace_s: float = 8.0, on_start: Optional[Callable[[], object]] = None,
            **popen_kw) -> list[str]:
    """Run the commands side by side (sharing the device: `shared_device_env`) and wait;
    returns one message per command that failed. `on_start()` runs once all have started.

    On Ctrl-C (or `timeout -s INT`) the workers get SIGINT, `grace_s` seconds to save what they
    finished, then SIGKILL; the interruption is reported as a failure, not raised."""
    popen_kw["env"] = shared_device_env(popen_kw.get("env"))
    procs = [popen(c, **popen_kw) for c in cmds]
    if on_start is not None:
        on_start()
    failed = []
    try:
        for p, c in zip(procs, cmds):
            if p.wait() != 0:
                failed.append(f"exit {p.returncode}: {' '.join(c[-4:])}")
    except KeyboardInterrupt:
        stop_all(procs, grace_s)
        failed.append("interrupted")
    return failed
