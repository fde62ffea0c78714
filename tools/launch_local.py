"""Start N processes of a JAX program on this machine, as a multi-host job would run.

    python tools/launch_local.py -n 2 --devices-per-process 2 -- python -m ecot_jax.train --recipe vla

Each process gets a loopback coordinator address, its process id and the process count through
ECOT_COORDINATOR / ECOT_NUM_PROCESSES / ECOT_PROCESS_ID (read by
`ecot_jax.parallel.maybe_initialize_distributed`), and `--devices-per-process` fake CPU
devices (XLA_FLAGS=--xla_force_host_platform_device_count, JAX_PLATFORMS=cpu). Output of process
i is prefixed with `[i]`. If one process fails, the others are stopped and the launcher exits
with that process's code. Use it to check a multi-host configuration before paying for a cluster.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pump(stream, prefix: str, sink) -> None:
    for line in iter(stream.readline, ""):
        sink.write(f"{prefix}{line}")
        sink.flush()
    stream.close()


def launch(cmd: list[str], n: int, devices_per_process: int = 1, port: int | None = None,
           env_extra: dict | None = None, timeout: float | None = None, kill_process_after: tuple[int, float] | None = None
           ) -> list[int]:
    """Run `cmd` as `n` processes; returns their exit codes (in process order)."""
    port = port or free_port()
    procs = []
    threads = []
    for i in range(n):
        env = dict(os.environ)
        env.update(env_extra or {})
        env.update({
            "ECOT_COORDINATOR": f"127.0.0.1:{port}",
            "ECOT_NUM_PROCESSES": str(n),
            "ECOT_PROCESS_ID": str(i),
            "JAX_PLATFORMS": "cpu",
            "ECOT_CPU_COLLECTIVES": "1",
            "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices_per_process}",
            "PYTHONUNBUFFERED": "1",
        })
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
        t = threading.Thread(target=_pump, args=(p.stdout, f"[{i}] ", sys.stdout), daemon=True)
        t.start()
        procs.append(p)
        threads.append(t)
    start = time.time()
    codes: list[int | None] = [None] * n
    killed = False
    try:
        while any(c is None for c in codes):
            for i, p in enumerate(procs):
                if codes[i] is None and p.poll() is not None:
                    codes[i] = p.returncode
                    if p.returncode != 0 and not (kill_process_after and i == kill_process_after[0]):
                        # One failed: stop the others instead of leaving them waiting on a barrier.
                        for q in procs:
                            if q.poll() is None:
                                os.killpg(q.pid, signal.SIGTERM)
            if kill_process_after and not killed and time.time() - start > kill_process_after[1]:
                i = kill_process_after[0]
                if procs[i].poll() is None:
                    os.killpg(procs[i].pid, signal.SIGKILL)
                killed = True
                for q in procs:  # the survivors would wait for the dead peer forever
                    if q.poll() is None:
                        os.killpg(q.pid, signal.SIGKILL)
            if timeout and time.time() - start > timeout:
                for q in procs:
                    if q.poll() is None:
                        os.killpg(q.pid, signal.SIGKILL)
                raise TimeoutError(f"processes still running after {timeout} s")
            time.sleep(0.2)
    except KeyboardInterrupt:
        for q in procs:
            if q.poll() is None:
                os.killpg(q.pid, signal.SIGTERM)
        raise
    for t in threads:
        t.join(timeout=5)
    return [int(c) for c in codes]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("-n", "--num-processes", type=int, required=True)
    p.add_argument("--devices-per-process", type=int, default=1)
    p.add_argument("--port", type=int, default=None)
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- command ...")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd and args.cmd[0] == "--" else args.cmd
    if not cmd:
        p.error("give the command after --, e.g. -- python -m ecot_jax.train --recipe vla")
    if args.num_processes < 1:
        p.error(f"-n {args.num_processes}: need at least 1 process")
    if args.devices_per_process < 1:
        p.error(f"--devices-per-process {args.devices_per_process}: need at least 1 device per process")
    codes = launch(cmd, args.num_processes, args.devices_per_process, args.port)
    bad = [c for c in codes if c != 0]
    return bad[0] if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
