"""Benchmark helpers: count XLA compilations in a timed region; summarise a profiler trace.

    python tools/bench_util.py DIR [--top 30] [--per N]   # DIR holds a perfetto_trace.json.gz

    with Compiles() as c:      # a benchmark's timed call must not compile
        ...
    c.check("the timed steps")  # raises naming the count

The benchmarks call `summarize(DIR, per)` after tracing a timed call with
`jax.profiler.trace(DIR, create_perfetto_trace=True)`; `per` divides the event count (for
example by the number of physics steps traced). Only device events count when the trace has
a GPU/TPU process; otherwise every complete event does (CPU traces are mostly host Python).
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


def run_info() -> dict:
    """What a benchmark's numbers depend on beside its own arguments: the device (as
    results.json names it, e.g. 'gpu:NVIDIA H100 80GB HBM3'), the device count, jax's version
    and XLA_FLAGS. Every benchmark's JSON records these."""
    import jax

    from ecot_jax.parallel import device_name

    return {"device": device_name(), "devices": jax.device_count(), "jax": jax.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def collect(results, json_path: str | None = None) -> list[dict]:
    """Print each result of the iterable as a JSON line as it comes, then write them all to
    `json_path` (atomically) if given; returns the list."""
    rows = []
    for r in results:
        rows.append(r)
        print(json.dumps(r), flush=True)
    if json_path:
        from ecot_jax.fsutil import atomic_write_json
        atomic_write_json(json_path, rows, indent=1)
    return rows


class Compiles:
    """Counts backend compilations (jax.monitoring) while the block runs."""

    def __enter__(self):
        import jax

        self.n = 0
        self._cb = lambda name, secs, **kw: setattr(self, "n", self.n + (name == COMPILE_EVENT))
        jax.monitoring.register_event_duration_secs_listener(self._cb)
        return self

    def __exit__(self, *exc):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._cb)
        return False

    def check(self, what: str) -> None:
        if self.n:
            raise RuntimeError(f"{what} compiled {self.n} program(s) inside the timed region; the timing would "
                               "include compilation (do the arguments' types change between calls?)")

MATMUL_WORDS = ("gemm", "dot", "nvjet", "cutlass", "xmma", "cublas", "wgmma", "matmul")
ATTN_WORDS = ("flash", "fmha", "cudnn", "attention", "sdpa")


def category(name: str) -> str:
    n = name.lower()
    if any(w in n for w in ATTN_WORDS):
        return "attention"
    if any(w in n for w in MATMUL_WORDS):
        return "matmul"
    if "memcpy" in n or "memset" in n:
        return "copy"
    return "other"


def summarize(logdir: str, per: int = 1, top: int = 30) -> dict:
    files = glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not files:
        print(f"# no perfetto_trace.json.gz under {logdir}")
        return {}
    with gzip.open(max(files, key=os.path.getmtime), "rt") as f:
        tr = json.load(f)
    ev = tr["traceEvents"] if isinstance(tr, dict) else tr
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in ev
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {p for p, n in pname.items() if "GPU" in n or "TPU" in n}
    xs = [e for e in ev if e.get("ph") == "X" and (not dev or e["pid"] in dev)]
    if not xs:
        print("# the trace has no complete events")
        return {}
    agg: dict = {}
    for e in xs:
        a = agg.setdefault(e["name"], [0.0, 0])
        a[0] += float(e.get("dur", 0))
        a[1] += 1
    t0 = min(e["ts"] for e in xs)
    t1 = max(e["ts"] + e.get("dur", 0) for e in xs)
    busy = sum(v[0] for v in agg.values())
    cats: dict = {}
    for name, (us, _) in agg.items():
        c = category(name)
        cats[c] = cats.get(c, 0.0) + us
    print(f"# trace: {len(xs)} {'device ' if dev else ''}events ({len(xs) / max(per, 1):.0f} per unit), "
          f"busy {busy / 1e3:.1f} ms of {(t1 - t0) / 1e3:.1f} ms wall; by kind: "
          + ", ".join(f"{c} {100 * us / max(busy, 1e-9):.1f}%" for c, us in sorted(cats.items(), key=lambda kv: -kv[1])))
    for name, (us, n) in sorted(agg.items(), key=lambda kv: -kv[1][0])[:top]:
        print(f"#  {us / 1e3:9.2f} ms {100 * us / max(busy, 1e-9):5.1f}% {n:7d}x  {name[:110]}")
    return {"events": len(xs), "busy_ms": busy / 1e3, "wall_ms": (t1 - t0) / 1e3,
            "share": {c: us / max(busy, 1e-9) for c, us in cats.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dir")
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--per", type=int, default=1)
    a = p.parse_args(argv)
    return 0 if summarize(a.dir, a.per, a.top) else 1


if __name__ == "__main__":
    raise SystemExit(main())
