"""The embedding's backward pass under repeated ids: XLA's gather gradient (one scatter-add
update per token) against `ecot_jax.model.layers.embed_lookup` (repeats summed per row first).

A batch like the `thinking` recipe's: B rows of L tokens, each row a random prompt, R copies of
one thinking id and padding to L (one pad id). On a GPU the plain scatter-add serialises on the
repeated ids (openxla/xla#46225); on a CPU both are cheap.

    python tools/bench_embed.py --batch 64 --length 512 --width 384 --repeat 200 --json out.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench_util import run_info  # noqa: E402
from ecot_jax.errors import UserError  # noqa: E402
from ecot_jax.cli import main_wrapper  # noqa: E402
from ecot_jax.fsutil import atomic_write_json  # noqa: E402
from ecot_jax.model.layers import embed_lookup  # noqa: E402


def _time(fn, *args, iters: int) -> float:
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--length", type=int, default=512)
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--vocab", type=int, default=2309)
    p.add_argument("--repeat", type=int, default=200, help="copies of one id per row (thinking tokens)")
    p.add_argument("--prompt", type=int, default=30, help="random ids at the start of each row")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--json", default="")
    args = p.parse_args(argv)
    if min(args.batch, args.length, args.width, args.vocab, args.iters) <= 0 or args.repeat < 0 or args.prompt < 0:
        raise UserError("--batch, --length, --width, --vocab and --iters must be positive; --repeat, --prompt >= 0")
    if args.prompt + args.repeat > args.length:
        raise UserError(f"--prompt {args.prompt} + --repeat {args.repeat} exceeds --length {args.length}")
    rng = np.random.RandomState(0)
    ids = np.zeros((args.batch, args.length), np.int32)  # 0: the pad id
    ids[:, :args.prompt] = rng.randint(3, args.vocab, (args.batch, args.prompt))
    ids[:, args.prompt:args.prompt + args.repeat] = 1  # the thinking id
    ids = jnp.asarray(ids)
    table = jnp.asarray(rng.randn(args.vocab, args.width) * 0.02, jnp.float32)
    g = jnp.asarray(rng.randn(args.batch, args.length, args.width), jnp.bfloat16)

    def grad_fn(lookup):
        def f(t, cot):
            _, vjp = jax.vjp(lambda t: lookup(t, ids).astype(jnp.bfloat16), t)
            return vjp(cot)[0]
        return jax.jit(f)

    gather = grad_fn(lambda t, i: jnp.take(t.astype(jnp.bfloat16), i, axis=0))  # the model before
    gather32 = grad_fn(lambda t, i: jnp.take(t, i, axis=0))
    summed = grad_fn(embed_lookup)  # on a CPU: the plain scatter (platform_dependent)
    err = float(jnp.max(jnp.abs(summed(table, g) - gather32(table, g))))
    res = {**run_info(), "batch": args.batch,
           "length": args.length, "width": args.width, "vocab": args.vocab, "repeat": args.repeat,
           "gather_bf16_ms": 1e3 * _time(gather, table, g, iters=args.iters),
           "gather_f32_ms": 1e3 * _time(gather32, table, g, iters=args.iters),
           "embed_lookup_ms": 1e3 * _time(summed, table, g, iters=args.iters),
           "max_abs_diff_vs_f32_gather": err}
    print(f"{res['device']} jax {res['jax']}: [{args.batch}x{args.length}] ids, width {args.width}, "
          f"{args.repeat} repeats per row + padding")
    for k in ("gather_bf16_ms", "gather_f32_ms", "embed_lookup_ms"):
        print(f"  {k:<18} {res[k]:10.3f} ms")
    print(f"  max |difference| against the f32 gather's gradient: {err:.2e}")
    if args.json:
        atomic_write_json(args.json, res, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main_wrapper(main)())
