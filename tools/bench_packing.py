"""Sequence packing: padding, samples/s and tokens/s of the train step, packed against unpacked.

    python tools/bench_packing.py                                   # tiny, vla ecot dropout cotrain thinking
    python tools/bench_packing.py --recipes dropout --packing off on --steps 20
    python tools/bench_packing.py --recipes ecot --set data.pack_length=640            # longer packed rows
    python tools/bench_packing.py --preset small --batch 64 --steps 20 --json out.json   # a GPU

For each recipe and each `data.packing` value (off: unpacked), the same `--steps` batches of a
synthetic dataset (tools/bench_loader.py's: templated reasoning on about 80% of the steps,
random images and action codes) go through the preset's train step. Every program the batches
need (one per padded length) is compiled first, outside the timed region; then the settings
are timed in alternating rounds (`--rounds`) and each keeps its fastest, so that other load on
a shared machine weighs on all settings alike. Reported per row:

- `pad`: the fraction of the LM's positions (image and text tokens) that are padding, unpacked
  and packed counted alike (the loader's own `padding_fraction` counts text positions only
  when unpacked);
- `samples/s`, `tokens/s` (the samples' own image and text tokens per second) and
  `positions/s` (every position computed, padding included), from the fastest round;
- `programs`: the distinct batch shapes (compilations) the steps needed, and their compile time.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def setup(recipe: str, packing: str, ds, tok, preset: str, batch: int | None, steps: int, sets: tuple) -> dict:
    """One setting: its train step, state and the `steps` batches (on the device), with every
    program they need compiled (outside any timing)."""
    import jax

    from ecot_jax import recipes
    from ecot_jax.config import RunSpec, load_config
    from ecot_jax.data.loader import Loader
    from ecot_jax.model.layers import uses_cudnn_attention
    from ecot_jax.model.vision import num_patches
    from ecot_jax.model.vla import padded_vocab
    from ecot_jax.parallel import host_local_to_global, make_mesh
    from ecot_jax.train import Trainer, packing_groups

    size = int(ds.image_shape[0])
    over = [f"recipe.name={recipe}", f"sim.image_size={size}", f"data.packing={packing}"] + list(sets)
    if batch:
        over.append(f"train.batch_size={batch}")
    cfg = load_config(preset=preset, overrides=over)
    mesh = make_mesh(cfg.train.mesh)
    gb = cfg.train.batch_size * recipes.batch_multiplier(recipe)
    v = tok.vocab_size
    trainer = Trainer(cfg, RunSpec.of_config(cfg, v, padded_vocab(v)), steps + 10, mesh)
    state = trainer.init_state(trainer.init_params(0))
    pack = recipes.packing(recipe, cfg.data.packing, cudnn=uses_cudnn_attention(cfg.model),
                           stage="action" if recipe == "pretrain" else None)
    step_fn = trainer.step_fn(jax.tree_util.tree_map(lambda a: a.sharding, state), packed=pack)
    p = num_patches(cfg.model, size)
    stage = "action" if recipe == "pretrain" else None
    layout = recipes.make_layout_fn(recipe, tok, cfg.recipe, stage=stage)
    codes = np.random.default_rng(0).integers(0, 256, (len(ds), 7)).astype(np.int32) % cfg.tokenizer.vq_codes
    loader = Loader(ds, layout, batch_size=gb, seed=0, buckets=cfg.recipe.buckets, max_len=cfg.recipe.max_len,
                    action_codes=codes, prefetch=0, pad_id=tok.pad_id, chunk=cfg.data.chunk,
                    group_steps=cfg.data.group_by_length, pack=pack,
                    pack_groups=packing_groups(mesh, cfg.train.grad_accum) if pack else 1, image_tokens=p,
                    pack_length=cfg.data.pack_length)
    batches, real, positions = [], 0, 0
    for _ in range(steps):
        _, b = next(loader)
        info = loader.last_info
        batches.append(host_local_to_global(b, mesh))
        if pack:
            real += info["real_tokens"]
            positions += b["tokens"].size
        else:
            real += info["real_tokens"] + gb * p
            positions += gb * (p + b["tokens"].shape[1])
    key = jax.random.PRNGKey(0)
    shapes: dict = {}
    t0 = time.perf_counter()
    for b in batches:  # compile every shape the timed steps need
        if b["tokens"].shape not in shapes:
            shapes[b["tokens"].shape] = True
            state, m = step_fn(state, b, key)
            jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    state, m = step_fn(state, batches[0], key)  # one more: the first call of a shape may be slower
    jax.block_until_ready(m)
    return {"step_fn": step_fn, "state": state, "batches": batches, "key": key, "times": [],
            "row": {"recipe": recipe, "packing": pack, "preset": preset, "batch": gb, "steps": steps,
                    "image_tokens": p, "shapes": sorted(list(s) for s in shapes), "programs": len(shapes),
                    "compile_s": round(compile_s, 1), "pad": round(1 - real / positions, 4), "_real": real,
                    "_positions": positions, "sets": list(sets)}}


def time_round(s: dict) -> None:
    """Time the setting's steps once (no compilation allowed)."""
    import jax

    from bench_util import Compiles

    with Compiles() as c:
        t0 = time.perf_counter()
        for b in s["batches"]:
            s["state"], m = s["step_fn"](s["state"], b, s["key"])
        jax.block_until_ready(m)
        s["times"].append(time.perf_counter() - t0)
    c.check("the timed train steps")
    s["row"]["loss"] = float(m["loss"])


def bench_recipe(recipe: str, packings, ds, tok, preset, batch, steps, rounds, sets) -> list[dict]:
    """Every packing setting of a recipe, timed in alternating rounds (the machine's other load
    falls on all alike); each row keeps its fastest round."""
    from bench_util import run_info

    settings = [setup(recipe, k, ds, tok, preset, batch, steps, sets) for k in packings]
    for _ in range(rounds):
        for s in settings:
            time_round(s)
    rows = []
    for s in settings:
        r = dict(s["row"])
        dt = min(s["times"])
        real, positions = r.pop("_real"), r.pop("_positions")
        r.update(samples_per_s=round(r["batch"] * steps / dt, 1), tokens_per_s=round(real / dt, 1),
                 positions_per_s=round(positions / dt, 1), step_ms=round(1000 * dt / steps, 1),
                 round_s=[round(t, 2) for t in s["times"]], **run_info(),
                 load_average_1min=round(os.getloadavg()[0], 2))
        rows.append(r)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--recipes", nargs="+", default=["vla", "ecot", "dropout", "cotrain", "thinking"])
    p.add_argument("--packing", nargs="+", default=["off", "on"], help="data.packing values (auto, on, off)")
    p.add_argument("--batch", type=int, default=None, help="train.batch_size (default: the preset's)")
    p.add_argument("--steps", type=int, default=6, help="timed steps per round (the same samples in every setting)")
    p.add_argument("--rounds", type=int, default=3, help="timing rounds, alternating the settings (best kept)")
    p.add_argument("--data", default=None, help="dataset dir (default: a synthetic one of the preset's image size)")
    p.add_argument("--n", type=int, default=4000, help="synthetic dataset steps")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from bench_loader import synthetic_dataset
    from ecot_jax.config import load_config
    from ecot_jax.data.store import open_dataset
    from ecot_jax.tokenize.text import TextTokenizer

    cfg = load_config(preset=args.preset, overrides=list(args.set))
    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_packing_")
        args.data = os.path.join(tmp.name, "ds")
        synthetic_dataset(args.data, args.n, cfg.sim.image_size, 100, 0)
    ds = open_dataset(args.data)
    tok = TextTokenizer.train(ds.texts(), cfg.tokenizer.text_vocab, num_action_codes=cfg.tokenizer.vq_codes)
    from bench_util import collect
    rows = collect((row for r in args.recipes for row in bench_recipe(
        r, args.packing, ds, tok, args.preset, args.batch, args.steps, args.rounds, tuple(args.set))), args.json)
    print(f"\n{'recipe':9s} {'pack':>4s} {'pad':>6s} {'samples/s':>10s} {'tokens/s':>10s} {'positions/s':>11s} "
          f"{'step ms':>8s} {'programs':>8s}")
    for r in rows:
        print(f"{r['recipe']:9s} {'on' if r['packing'] else 'off':>4s} {r['pad']:6.3f} {r['samples_per_s']:10.1f} {r['tokens_per_s']:10.0f} "
              f"{r['positions_per_s']:11.0f} {r['step_ms']:8.1f} {r['programs']:8d}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
