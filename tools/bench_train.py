"""Training throughput: step time, tokens/s and MFU per model preset and batch size.

    python tools/bench_train.py --presets tiny small --batch 16 64 --seq 256
    python tools/bench_train.py --presets minivla --batch 32 --seq 320 --mesh-fsdp -1   # FSDP over all GPUs
    python tools/bench_train.py --presets small --batch 64 --data DIR --recipe ecot     # real batches too
    python tools/bench_train.py --presets minivla --batch 32 --profile DIR              # + top kernels
    python tools/bench_train.py --presets minivla --set model.vision=vit ...            # minivla's ViT-B/16 instead

`minivla` is MiniVLA's fused backbone (DINOv2-L/14 reg4 + SigLIP so400m/14 at 224, Prismatic's
projector, Qwen2.5-0.5B); `--set model.vision=vit` gives the preset's shape before the
pretrained towers, and `--set model.dinov2.depth=3 ...` a reduced one (random weights either way).

Synthetic batches are random tokens of a fixed length (the model's cost alone); with `--data`
the same step also runs on batches from the loader (tokenizers fitted or cached as the
trainer does), and the gap between the two is the input pipeline's cost. MFU counts 6N
FLOPs per token plus attention (model.vla.model_flops_per_token) against the chip's dense
bf16 peak.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def bench(preset: str, batch: int, seq: int, steps: int, mesh_data: int, mesh_fsdp: int, remat: str | None,
          image_size: int, attention: str | None, data: str | None = None, recipe: str = "vla",
          profile: str | None = None, extra_sets: tuple[str, ...] = ()) -> dict:
    import jax

    from ecot_jax.config import RunSpec, load_config
    from ecot_jax.model.vision import num_patches
    from ecot_jax.model.vla import count_params, model_flops_per_token, padded_vocab
    from ecot_jax.parallel import host_local_to_global, make_mesh
    from ecot_jax.recipes import KIND
    from ecot_jax.train import Trainer, packing_groups, peak_flops

    sets = [f"train.batch_size={batch}", f"sim.image_size={image_size}",
            f"train.mesh.data={mesh_data}", f"train.mesh.fsdp={mesh_fsdp}", f"recipe.name={recipe}"]
    if remat:
        sets.append(f"model.remat={remat}")
    if attention:
        sets.append(f"model.attention={attention}")
    sets += list(extra_sets)
    cfg = load_config(preset=preset, overrides=sets)
    vocab = 4096
    mesh = make_mesh(cfg.train.mesh)
    trainer = Trainer(cfg, RunSpec.of_config(cfg, vocab, padded_vocab(vocab)), steps + 10, mesh)
    state = trainer.init_state(trainer.init_params(0))
    sh = jax.tree_util.tree_map(lambda a: a.sharding, state)
    step_fn = trainer.step_fn(sh)
    n_params = count_params(state["params"])
    rng = np.random.default_rng(0)
    kind = np.full((batch, seq), KIND["action"], np.int8)
    host = {"images": rng.integers(0, 255, (batch, image_size, image_size, 3), dtype=np.uint8),
            "tokens": rng.integers(0, vocab, (batch, seq), dtype=np.int32),
            "loss_mask": np.ones((batch, seq), bool), "kind": kind}
    gb = host_local_to_global(host, mesh)
    key = jax.random.PRNGKey(0)
    from bench_util import Compiles, run_info
    for _ in range(3):
        state, m = step_fn(state, gb, key)
    jax.block_until_ready(m)
    with Compiles() as c:
        t0 = time.perf_counter()
        for _ in range(steps):
            state, m = step_fn(state, gb, key)
        jax.block_until_ready(m)
        dt = (time.perf_counter() - t0) / steps
    c.check("the timed train steps")
    if profile:
        from bench_util import summarize
        d = os.path.join(profile, f"{preset}_b{batch}")
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(2):
                state, m = step_fn(state, gb, key)
            jax.block_until_ready(m)
        summarize(d, 2)
    n_img = num_patches(cfg.model, image_size)
    tokens = batch * (seq + n_img)
    fpt = model_flops_per_token(cfg.model, seq + n_img, trainer.vocab, image_size)
    pf = peak_flops()
    res = {"preset": preset, "sets": list(extra_sets), "vision": cfg.model.vision, "attention": cfg.model.attention, "params": n_params, "batch": batch, "seq": seq, "image_tokens": n_img,
           "mesh": f"{mesh.shape['data']}x{mesh.shape['fsdp']}", **run_info(), "remat": cfg.model.remat, "step_time_s": dt,
           "tokens_per_s": tokens / dt, "tokens_per_s_per_device": tokens / dt / jax.device_count(),
           "mfu": (tokens / dt * fpt / (pf * jax.device_count())) if pf else None}
    if data:
        from ecot_jax import recipes
        from ecot_jax.data.loader import Loader
        from ecot_jax.data.store import open_dataset
        from ecot_jax.tokenize.cache import prepare_tokenizers

        ds = open_dataset(data)
        toks = prepare_tokenizers(cfg, ds, data, "/tmp/bench_train_out")
        v = toks.text.vocab_size
        trainer2 = Trainer(cfg, RunSpec.of_config(cfg, v, padded_vocab(v)), steps + 10, mesh)
        state2 = trainer2.init_state(trainer2.init_params(0))
        from ecot_jax.model.layers import uses_cudnn_attention
        pack = recipes.packing(recipe, cfg.data.packing, cudnn=uses_cudnn_attention(cfg.model),
                           stage="action" if recipe == "pretrain" else None)  # data.packing
        fn2 = trainer2.step_fn(jax.tree_util.tree_map(lambda a: a.sharding, state2), packed=pack)
        layout = recipes.make_layout_fn(recipe, toks.text, cfg.recipe, stage="action" if recipe == "pretrain" else None)
        loader = Loader(ds, layout, batch_size=batch, seed=0, buckets=cfg.recipe.buckets, max_len=cfg.recipe.max_len,
                        action_codes=toks.action_codes, prefetch=4, pad_id=toks.text.pad_id,
                        chunk=cfg.data.chunk, group_steps=cfg.data.group_by_length, pack=pack,
                        pack_groups=packing_groups(mesh, cfg.train.grad_accum) if pack else 1, image_tokens=n_img,
                        pack_length=cfg.data.pack_length)
        it = iter(loader)
        for _ in range(3):
            _, b = next(it)
            state2, m = fn2(state2, host_local_to_global(b, mesh), key)
        jax.block_until_ready(m)
        t0 = time.perf_counter()
        ntok = 0
        for _ in range(steps):
            _, b = next(it)
            ntok += b["tokens"].size + (0 if pack else batch * n_img)  # positions (packed: images in the rows)
            state2, m = fn2(state2, host_local_to_global(b, mesh), key)
        jax.block_until_ready(m)
        dt2 = (time.perf_counter() - t0) / steps
        loader.close()
        res.update({"real_step_time_s": dt2, "real_tokens_per_s": ntok / steps / dt2, "real_packed": pack,
                    "real_padding_fraction": loader.padding_fraction})
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--presets", nargs="+", default=["tiny"])
    p.add_argument("--batch", nargs="+", type=int, default=[16])
    p.add_argument("--seq", type=int, default=128, help="text tokens per sample (image tokens come on top)")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--mesh-data", type=int, default=-1)
    p.add_argument("--mesh-fsdp", type=int, default=1)
    p.add_argument("--remat", default=None, help="model.remat override (none|full|save_dots|save_dots_attn|save_attn_out)")
    p.add_argument("--attention", default=None, help="model.attention override (xla|cudnn)")
    p.add_argument("--data", default=None, help="dataset dir: also time real batches from the loader")
    p.add_argument("--recipe", default="vla")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any other config override, e.g. model.scan_layers=false (repeatable)")
    p.add_argument("--profile", default=None, metavar="DIR", help="trace two steps per row into DIR and summarise")
    p.add_argument("--xla-flags", default=None, help="appended to XLA_FLAGS before jax starts")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.xla_flags:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + args.xla_flags).strip()
    if args.mesh_data == -1 and args.mesh_fsdp == -1:
        p.error("at most one of --mesh-data/--mesh-fsdp may be -1")
    from bench_util import collect
    rows = collect((bench(preset, b, args.seq, args.steps, args.mesh_data, args.mesh_fsdp, args.remat, args.image_size,
                          args.attention, args.data, args.recipe, args.profile, tuple(args.set))
                    for preset in args.presets for b in args.batch), args.json)
    print(f"\n{'preset':8s} {'params':>10s} {'batch':>5s} {'mesh':>5s} {'step ms':>8s} {'tok/s':>10s} {'MFU':>6s} "
          f"{'real ms':>8s}")
    for r in rows:
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] else "n/a"
        real = f"{1000 * r['real_step_time_s']:.1f}" if "real_step_time_s" in r else "-"
        print(f"{r['preset']:8s} {r['params']:10d} {r['batch']:5d} {r['mesh']:>5s} {1000 * r['step_time_s']:8.1f} "
              f"{r['tokens_per_s']:10.0f} {mfu:>6s} {real:>8s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
