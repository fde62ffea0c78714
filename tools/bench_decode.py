"""Decode-latency benchmark of the VLA policy for each model preset (random weights).

For each preset: batch-1 latency and control rate (Hz) in direct mode (prompt + ACTION: ->
7 action tokens), full-reasoning mode (N reasoning tokens forced with `min_new_tokens`, then
ACTION: and 7 actions) and thinking mode (prompt + N thinking tokens + ACTION: in the
prefix); then decisions per second at larger batches. Beside each figure: the memory-bandwidth
floor = (all parameter bytes once for the prefill + LM parameter bytes per decode step) /
bandwidth.

    python tools/bench_decode.py --presets minivla --bandwidth 3.35e12 --out bench.json
    python tools/bench_decode.py --presets minivla --set model.vision=vit     # minivla's ViT-B/16 instead
    python tools/bench_decode.py --presets minivla --command-buffers --out cb.json   # XLA command buffers

With `--speculate K`, batch-1 reasoning is also timed with speculative decoding
(model/speculative.py: K drafted tokens verified per forward pass), drafted from the plain
decode's own output (a perfect draft: what a decision that repeats its predecessor's reasoning
gets), from that output with each token replaced at random with probability 1 - m for each m
of `--draft-match`, and from nothing (every draft wrong: the verify pass's overhead); each row
says whether its tokens equal the plain decode's and the tokens kept per verify pass.

    python tools/bench_decode.py --presets tiny --speculate 4 --draft-match 1,0.8,0.5,0 --batches ""

`minivla` is MiniVLA's fused backbone (DINOv2-L/14 reg4 + SigLIP so400m/14 at 224, Prismatic's
projector, Qwen2.5-0.5B); `--set model.KEY=VALUE` changes any model key of the presets (e.g.
model.dinov2.depth=3 for a reduced shape).

`--command-buffers` (off by default) appends COMMAND_BUFFER_FLAGS to XLA_FLAGS before the
backend starts, so XLA:GPU records each program's kernels, the decode step's loop included
(WHILE, CONDITIONAL), as CUDA graphs: one launch per step instead of one per kernel. The flags
are process-wide (the prefill is captured too); the JSON's xla_flags records them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench_util import run_info  # noqa: E402
from ecot_jax.errors import UserError  # noqa: E402
from ecot_jax.cli import main_wrapper  # noqa: E402
from ecot_jax.config import MODEL_PRESETS, PRESETS, load_config  # noqa: E402
from ecot_jax.fsutil import atomic_write_json  # noqa: E402
from ecot_jax.model import Decoder, SpeculativeDecoder, init_params, param_breakdown  # noqa: E402
from ecot_jax.model.layers import to_dtype  # noqa: E402


COMMAND_BUFFER_FLAGS = ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL "
                        "--xla_gpu_graph_min_graph_size=1")


def _ints(text: str, name: str, minimum: int = 1) -> list[int]:
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--{name} must be comma-separated integers, got {text!r}") from None
    if any(v < minimum for v in vals):
        raise UserError(f"--{name} values must be >= {minimum}, got {text!r}")
    return vals


def _time(fn, repeats: int) -> float:
    """Median seconds of `repeats` calls (after the compiling call)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_preset(name: str, args) -> list[dict]:
    whole = PRESETS.get(name, {})
    vocab = args.vocab or whole.get("tokenizer", {}).get("text_vocab", 2048) + 5 + 256
    image = args.image_size or whole.get("sim", {}).get("image_size", 128)
    cfg = load_config(preset=name, overrides=[f"model.attention={args.attention}"] + list(args.set)).model
    action_base, num_codes = vocab - 256, 256
    marker, eos, think = action_base - 2, action_base - 4, action_base - 1
    counts = param_breakdown(cfg, vocab, image)
    bytes_per = jnp.dtype(to_dtype(cfg.dtype)).itemsize  # model.dtype auto: float32 on a CPU
    all_bytes = sum(counts.values()) * bytes_per
    lm_bytes = (counts["lm"] + counts["embeddings"]) * bytes_per
    decs = {k: Decoder(cfg, vocab, image, action_base, num_codes, marker, eos, kv_segment=k)
            for k in args.kv_segment}
    dec = decs[args.kv_segment[0]]
    params = dec.prepare_params(jax.jit(lambda r: init_params(r, cfg, vocab, image))(jax.random.PRNGKey(0)))
    rng = np.random.default_rng(0)
    rows = []

    def run(mode: str, batch: int, n: int, dec=dec):
        prompt = rng.integers(0, action_base - 8, (batch, args.prompt_len)).astype(np.int32)
        if mode == "direct":
            prefix, max_new, min_new = np.concatenate([prompt, np.full((batch, 1), marker, np.int32)], 1), 8, 0
        elif mode == "reason":
            prefix, max_new, min_new = prompt, n + 8, n
        else:  # thinking:N
            prefix = np.concatenate([prompt, np.full((batch, n), think, np.int32),
                                     np.full((batch, 1), marker, np.int32)], 1)
            max_new, min_new = 8, 0
        lengths = np.full((batch,), prefix.shape[1], np.int32)
        images = jnp.asarray(rng.integers(0, 256, (batch, image, image, 3)).astype(np.uint8))
        prefix, lengths = jnp.asarray(prefix), jnp.asarray(lengths)
        key = jax.random.PRNGKey(1)
        fn = lambda: dec(params, images, prefix, lengths, key, max_new, 0.0, min_new)  # noqa: E731
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        generated = int(np.asarray(out.num_tokens).max())
        sec = _time(fn, args.repeats)
        steps = generated - 1  # decode-loop forward passes after the prefill
        floor = (all_bytes + steps * lm_bytes) / args.bandwidth
        row = dict(preset=name, mode=mode if mode != "think" else f"thinking:{n}", batch=batch,
                   prefix_len=int(prefix.shape[1]), generated=generated, latency_ms=sec * 1e3,
                   control_hz=1.0 / sec, decisions_per_s=batch / sec,
                   ms_per_token=(sec * 1e3 / generated), floor_ms=floor * 1e3, compile_s=first - sec,
                   params=sum(counts.values()), kv_segment=dec.kv_segment, vision=cfg.vision, sets=list(args.set))
        rows.append(row)
        print(f"{name:<8} {row['mode']:<13} B={batch:<5} prefix={row['prefix_len']:<4} gen={generated:<4} "
              f"{row['latency_ms']:9.2f} ms ({row['control_hz']:8.1f} Hz, {row['decisions_per_s']:9.1f} dec/s, "
              f"{row['ms_per_token']:.3f} ms/tok) floor {row['floor_ms']:.2f} ms  [compile {row['compile_s']:.1f}s]"
              + (f"  kv_segment={dec.kv_segment}" if mode == "reason" else ""),
              flush=True)

    run("direct", 1, 0)
    run("reason", 1, args.reasoning_tokens)
    if args.speculate:
        rows.extend(bench_speculative(name, args, cfg, vocab, image, params, (action_base, num_codes, marker, eos),
                                      all_bytes, lm_bytes, rng))
    for n in args.thinking:
        run("think", 1, n)
    for b in args.batches:
        run("direct", b, 0)
        if args.batched_reasoning:
            for d in decs.values():
                run("reason", b, args.reasoning_tokens, d)
    return rows


def bench_speculative(name, args, cfg, vocab, image, params, ids, all_bytes, lm_bytes, rng) -> list[dict]:
    """Batch-1 reasoning, plain and speculative (`--speculate`) on the same input: drafts with
    each `--draft-match` fraction of the plain output's tokens kept (1: the output itself)."""
    action_base, num_codes, marker, eos = ids
    k = args.speculate
    seg = args.kv_segment[0]
    plain = Decoder(cfg, vocab, image, action_base, num_codes, marker, eos, kv_segment=seg)
    spec = SpeculativeDecoder(cfg, vocab, image, action_base, num_codes, marker, eos, kv_segment=seg, speculate=k)
    n = args.reasoning_tokens
    prefix = jnp.asarray(rng.integers(0, action_base - 8, (1, args.prompt_len)).astype(np.int32))
    lengths = jnp.full((1,), args.prompt_len, jnp.int32)
    images = jnp.asarray(rng.integers(0, 256, (1, image, image, 3)).astype(np.uint8))
    key = jax.random.PRNGKey(1)
    ref = jax.tree_util.tree_map(np.asarray, plain(params, images, prefix, lengths, key, n + 8, 0.0, n))
    sec = _time(lambda: plain(params, images, prefix, lengths, key, n + 8, 0.0, n), args.repeats)
    generated = int(ref.num_tokens[0])
    rows = [dict(preset=name, mode="reason", speculate=0, draft_match=None, batch=1, generated=generated,
                 latency_ms=sec * 1e3, decisions_per_s=1.0 / sec, ms_per_token=sec * 1e3 / generated,
                 tokens_per_pass=1.0, identical=True, kv_segment=seg, sets=list(args.set),
                 floor_ms=(all_bytes + (generated - 1) * lm_bytes) / args.bandwidth * 1e3)]
    print(f"{name:<8} reason plain    B=1 gen={generated:<4} {sec * 1e3:9.2f} ms ({1 / sec:7.1f} dec/s, "
          f"{sec * 1e3 / generated:.3f} ms/tok)", flush=True)
    for m in args.draft_match:
        draft = ref.tokens.copy()
        wrong = rng.random(draft.shape) >= m
        draft[wrong] = (draft[wrong] + 1 + rng.integers(0, vocab - 1, int(wrong.sum()))) % vocab  # another id
        fn = lambda d=draft: spec(params, images, prefix, lengths, key, n + 8, 0.0, n, draft=d)  # noqa: E731
        t0 = time.perf_counter()
        out = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(fn()))
        first = time.perf_counter() - t0
        s = _time(fn, args.repeats)
        same = bool(np.array_equal(out.tokens, ref.tokens) and np.array_equal(out.codes, ref.codes))
        per_pass = (generated - 1) / max(int(out.steps), 1)
        row = dict(preset=name, mode="reason", speculate=k, draft_match=m, batch=1, generated=generated,
                   latency_ms=s * 1e3, decisions_per_s=1.0 / s, ms_per_token=s * 1e3 / generated,
                   verify_passes=int(out.steps), tokens_per_pass=per_pass, identical=same,
                   speedup=sec / s, compile_s=first - s, kv_segment=seg, sets=list(args.set))
        rows.append(row)
        print(f"{name:<8} reason spec k={k} match={m:<4} gen={generated:<4} {s * 1e3:9.2f} ms ({1 / s:7.1f} dec/s, "
              f"{s * 1e3 / generated:.3f} ms/tok) {per_pass:.2f} tok/pass over {int(out.steps)} passes, "
              f"x{sec / s:.2f} vs plain, identical={same}  [compile {first - s:.1f}s]", flush=True)
    return rows


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default=",".join(MODEL_PRESETS), help="comma-separated model presets")
    p.add_argument("--bandwidth", type=float, default=3.35e12, help="memory bandwidth, bytes/s (H100 SXM)")
    p.add_argument("--reasoning-tokens", type=int, default=300, help="forced reasoning length (paper: ~300)")
    p.add_argument("--thinking", default="100,200,300", help="thinking-token counts N")
    p.add_argument("--batches", default="64,256,1024", help="batch sizes for decisions per second")
    p.add_argument("--batched-reasoning", action="store_true", help="also time reasoning mode at each batch")
    p.add_argument("--prompt-len", type=int, default=32, help="prompt tokens (instruction) per row")
    p.add_argument("--vocab", type=int, default=0, help="vocabulary (default: the preset's)")
    p.add_argument("--image-size", type=int, default=0, help="image size (default: the preset's)")
    p.add_argument("--kv-segment", default="128",
                   help="decode-loop cache segments to compare in batched reasoning mode (comma-separated; "
                        "0 = one segment, the whole cache); the first also times batch 1")
    p.add_argument("--attention", default="xla", choices=["xla", "cudnn"], help="prefill attention kernel")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--set", action="append", default=[], metavar="model.KEY=VALUE",
                   help="a model key of every preset, e.g. model.vision=vit (repeatable)")
    p.add_argument("--speculate", type=int, default=0,
                   help="also time batch-1 reasoning with speculative decoding of K drafted tokens per pass")
    p.add_argument("--draft-match", default="1,0.8,0",
                   help="with --speculate: fractions of the plain output's tokens the drafts keep (comma-separated)")
    p.add_argument("--out", default=None, help="JSON file for the rows")
    p.add_argument("--command-buffers", action="store_true",
                   help="run with XLA command buffers (CUDA graphs) for whole programs, the decode loop included")
    p.add_argument("--xla-flags", default=None, help="appended to XLA_FLAGS before the backend starts")
    args = p.parse_args(argv)
    extra = " ".join(f for f in (COMMAND_BUFFER_FLAGS if args.command_buffers else "", args.xla_flags or "") if f)
    if extra:
        from jax._src import xla_bridge
        if xla_bridge.backends_are_initialized():
            raise UserError("--command-buffers / --xla-flags: the backend already started, so XLA_FLAGS would not "
                            "apply; pass them to a fresh process")
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + extra).strip()
    presets = [x for x in args.presets.split(",") if x]
    for name in presets:
        if name not in MODEL_PRESETS:
            raise UserError(f"unknown preset {name!r}; valid: {', '.join(MODEL_PRESETS)}")
    bad = [s for s in args.set if not s.startswith("model.")]
    if bad:
        raise UserError(f"--set takes model keys only (model.KEY=VALUE), got {', '.join(bad)}")
    args.thinking = _ints(args.thinking, "thinking") if args.thinking else []
    args.batches = _ints(args.batches, "batches") if args.batches else []
    args.kv_segment = _ints(args.kv_segment, "kv-segment", minimum=0)
    try:
        args.draft_match = [float(x) for x in args.draft_match.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--draft-match must be comma-separated fractions, got {args.draft_match!r}") from None
    if args.speculate < 0 or not all(0 <= m <= 1 for m in args.draft_match):
        raise UserError("--speculate must be >= 0 and --draft-match values in [0, 1]")
    if not args.kv_segment:
        raise UserError("--kv-segment needs at least one value (0: the whole cache)")
    if args.reasoning_tokens <= 0 or args.prompt_len <= 0 or args.repeats <= 0 or args.bandwidth <= 0:
        raise UserError("--reasoning-tokens, --prompt-len, --repeats and --bandwidth must be positive")
    print(f"devices: {jax.devices()}  jax {jax.__version__}", flush=True)
    rows = []
    for name in presets:
        rows.extend(bench_preset(name, args))
    if args.out:
        atomic_write_json(args.out, dict(**run_info(), bandwidth=args.bandwidth, rows=rows), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
