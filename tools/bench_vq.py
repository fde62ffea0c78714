"""Benchmark the residual VQ action tokenizer: held-out error and codebook use, with and without
dead-code restarts (MiniVLA has none), on synthetic chunks or a dataset.

    python tools/bench_vq.py                                   # 100k synthetic chunks, default config
    python tools/bench_vq.py --data DIR_OR_NPY --set tokenizer.vq_steps=4000
    python tools/bench_vq.py --variant final:tokenizer.vq_commit_to=final --json out.json

The base config is the dataclass defaults (MiniVLA sizes: latent 512, 7 levels x 256 codes,
batch 1024, 2000 steps) plus `--set` overrides; each `--variant NAME:KEY=VAL,KEY=VAL` adds
a run on top of the base (default variants: `restart` and `no_restart`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecot_jax.config import Config, ConfigError, apply_override  # noqa: E402
from ecot_jax.fsutil import atomic_write_json  # noqa: E402
from ecot_jax.parallel import device_name  # noqa: E402
from ecot_jax.tokenize import vq as vqlib  # noqa: E402

DEFAULT_VARIANTS = ["restart:tokenizer.vq_dead_code_restart=true",
                    "no_restart:tokenizer.vq_dead_code_restart=false"]


def _parse_variant(text: str) -> tuple[str, list[str]]:
    if ":" not in text:
        raise SystemExit(f"error: --variant {text!r} must look like NAME:key=val[,key=val]")
    name, rest = text.split(":", 1)
    return name, [s for s in rest.split(",") if s]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="dataset dir or .npy of raw chunks [N, T, A] (default: synthetic)")
    p.add_argument("--n", type=int, default=100_000, help="synthetic chunks (train + held-out)")
    p.add_argument("--seed", type=int, default=0, help="synthetic data seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--variant", action="append", default=None, metavar="NAME:KEY=VAL,...")
    p.add_argument("--json", default=None, help="also write all results to this JSON file")
    p.add_argument("--progress", action="store_true")
    args = p.parse_args(argv)

    try:
        base = Config()
        for ov in args.overrides:
            base = apply_override(base, ov)
        variants = [_parse_variant(v) for v in (args.variant or DEFAULT_VARIANTS)]
        configs = []
        for name, ovs in variants:
            cfg = base
            for ov in ovs:
                cfg = apply_override(cfg, ov)
            configs.append((name, cfg))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    if args.data:
        chunks, stats, source, successor = vqlib.load_training_chunks(args.data, base.data.chunk)
        gripper_dim = vqlib.gripper_dim_from_stats(stats)
        data_desc = f"{args.data} ({source} stats), {chunks.shape[0]} chunks"
    else:
        chunks = vqlib.synthetic_chunks(args.n, seed=args.seed, chunk_len=base.data.chunk)
        gripper_dim, successor = -1, None
        data_desc = f"synthetic (seed {args.seed}), {chunks.shape[0]} chunks"
    print(f"device: {device_name()} x{jax.device_count()}; data: {data_desc}")

    results = {}
    for name, cfg in configs:
        t = cfg.tokenizer
        t0 = time.perf_counter()
        vq, m = vqlib.VQTokenizer.fit(chunks, t, progress=args.progress, gripper_dim=gripper_dim, successor=successor)
        wall = time.perf_counter() - t0
        # Encode/decode throughput: 4096 chunks, one jitted call each (after a warm-up call).
        batch = np.asarray(chunks[:4096])
        codes = jax.block_until_ready(vq.encode(batch))
        jax.block_until_ready(vq.decode(codes))
        t1 = time.perf_counter()
        for _ in range(10):
            codes = jax.block_until_ready(vq.encode(batch))
        enc_ms = (time.perf_counter() - t1) / 10 * 1e3
        t1 = time.perf_counter()
        for _ in range(10):
            jax.block_until_ready(vq.decode(codes))
        dec_ms = (time.perf_counter() - t1) / 10 * 1e3
        m.update(wall_s=wall, encode_4096_ms=enc_ms, decode_4096_ms=dec_ms,
                 config={k: getattr(t, k) for k in ("vq_latent", "vq_hidden", "vq_levels", "vq_codes", "vq_batch",
                                                     "vq_steps", "vq_commitment", "vq_commit_to",
                                                     "vq_dead_code_restart", "vq_dead_threshold", "vq_ema_decay")})
        results[name] = m
        usage = m["codebook_usage"]
        print(f"{name:>12}: held-out l1 {m['l1']:.4f}  mse {m['mse']:.5f}  usage L0 {usage[0]:.3f} "
              f"(min {min(usage):.3f})  perplexity L0 {m['perplexity'][0]:.1f}  gripper sign acc "
              f"{vqlib.format_gripper_accuracy(m)}  train {m['train']['seconds']:.1f}s "
              f"({m['train']['steps_per_s']:.0f} steps/s)  enc/dec 4096: {enc_ms:.2f}/{dec_ms:.2f} ms",
              flush=True)
        print(f"{'':>12}  l1 per dim {np.round(m['l1_per_dim'], 4).tolist()}", flush=True)
        print(f"{'':>12}  {vqlib.format_level0(m)}", flush=True)
    if args.json:
        atomic_write_json(args.json, {"device": device_name(), "data": data_desc, "results": results}, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
