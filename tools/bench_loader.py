"""Benchmark the training loader: samples/s for a recipe's layouts (default vla), 64x64 images.

    python tools/bench_loader.py                           # synthetic 20k-step dataset, vla, batch 64
    python tools/bench_loader.py --recipe ecot --batch 128 --steps 50
    python tools/bench_loader.py --data DIR                # an existing dataset (random action codes)
    python tools/bench_loader.py --recipe none             # the loader's own cost (a fixed layout)

Measures `Loader.make_batch` on the calling thread (the work the background thread does; what
must keep up with the trainer) on steps never seen before ("cold": reasoning records are parsed
and tokenized for the first time) and on steps seen before ("warm": the caches hit, as after
the first epoch), then the iterator with the prefetch thread, and the padding fraction. Uses the real recipe layout with a BPE tokenizer trained on the dataset's texts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from ecot_jax.config import RecipeConfig  # noqa: E402
from ecot_jax.data import schema  # noqa: E402
from ecot_jax.data.loader import Loader  # noqa: E402
from ecot_jax.data.store import DatasetWriter, open_dataset  # noqa: E402

OBJECTS = ("black bowl", "plate", "ketchup", "cream cheese", "wine bottle", "cabinet")
MOVES = ("move left", "move right, close gripper", "move forward down", "stop", "move up, open gripper")


def synthetic_dataset(path: str, steps: int, image_size: int, episode_len: int, seed: int) -> None:
    """Random images/actions with templated reasoning on every step (about 20% left without)."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, image_size=image_size) as w:
        e = 0
        while e * episode_len < steps:
            t = episode_len
            a, b = rng.choice(len(OBJECTS), 2, replace=False)
            instr = f"put the {OBJECTS[a]} on the {OBJECTS[b]}"
            plan = (f"move to the {OBJECTS[a]}", f"grasp the {OBJECTS[a]}", f"move to the {OBJECTS[b]}",
                    f"place the {OBJECTS[a]}")
            recs = []
            for i in range(t):
                if rng.random() < 0.2:
                    recs.append(None)
                    continue
                k = min(3, 4 * i // t)
                x, y = (int(v) for v in rng.integers(0, image_size - 12, 2))
                recs.append(schema.ReasoningRecord(
                    plan=plan, subtask_reason=f"the {OBJECTS[a]} is not yet grasped", subtask=plan[k],
                    move_reason=f"the gripper is {i % 7} cm from the {OBJECTS[a]}", move=MOVES[i % len(MOVES)],
                    gripper=(x, y), bboxes=((OBJECTS[a], (x, y, x + 10, y + 9)),
                                            (OBJECTS[b], (y, x, y + 12, x + 11)))))
            w.add_episode(rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8),
                          rng.uniform(-1, 1, (t, 7)).astype(np.float32), np.zeros((t, 8), np.float32), instr,
                          f"task_{a}_{b}", recs, file_path=f"synthetic/task_{a}_{b}", demo_id=e)
            e += 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="dataset dir (default: a synthetic one in a temp dir)")
    p.add_argument("--n", type=int, default=20_000, help="synthetic dataset steps")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--recipe", default="vla", help="a recipe name, or 'none' for the loader alone")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=40, help="batches to time")
    p.add_argument("--vocab", type=int, default=1024)
    p.add_argument("--max-len", type=int, default=256)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = p.parse_args(argv)

    from ecot_jax import recipes
    from ecot_jax.tokenize.text import TextTokenizer

    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_loader_")
        args.data = os.path.join(tmp.name, "ds")
        t0 = time.perf_counter()
        synthetic_dataset(args.data, args.n, args.image_size, 100, 0)
        print(f"synthetic dataset: {args.n} steps of {args.image_size}x{args.image_size} in "
              f"{time.perf_counter() - t0:.1f}s")
    ds = open_dataset(args.data)
    t0 = time.perf_counter()
    tok = TextTokenizer.train(ds.texts(), vocab_size=args.vocab)
    t_tok = time.perf_counter() - t0
    codes = np.random.default_rng(0).integers(0, 256, (len(ds), 7)).astype(np.int32)
    rcfg = RecipeConfig(name="vla" if args.recipe == "none" else args.recipe, max_len=args.max_len,
                        buckets=tuple(b for b in (32, 64, 128, 256, 512) if b <= args.max_len))
    stage = "reasoning" if args.recipe == "pretrain" else None
    if args.recipe == "none":  # the loader alone: one fixed 40-token layout per sample
        fixed = recipes.Layout(np.arange(40, dtype=np.int32), np.ones(40, bool), np.ones(40, np.int8))
        layout_fn, batch = (lambda sample, rng: fixed), args.batch
    else:
        layout_fn = recipes.make_layout_fn(args.recipe, tok, rcfg, stage=stage)
        batch = args.batch * recipes.batch_multiplier(args.recipe)
    mk = lambda prefetch: Loader(ds, layout_fn, batch_size=batch, seed=0, buckets=rcfg.buckets,  # noqa: E731
                                 max_len=rcfg.max_len, action_codes=codes, prefetch=prefetch,
                                 pad_id=tok.pad_id)
    t0 = time.perf_counter()
    loader = mk(0)
    t_init = time.perf_counter() - t0

    # warm pass (layout caches, page cache), then the timed pass over fresh steps
    for s in range(args.steps):
        loader.make_batch(s)
    # wall time, and this thread's CPU time (samples per CPU-second: the 1-core rate even on a
    # machine shared with other work)
    t0, c0 = time.perf_counter(), time.thread_time()
    for s in range(args.steps, 2 * args.steps):
        loader.make_batch(s)
    cold = batch * args.steps / (time.perf_counter() - t0)  # steps never seen: caches miss
    cold_cpu = batch * args.steps / (time.thread_time() - c0)
    t0, c0 = time.perf_counter(), time.thread_time()
    for s in range(args.steps):
        loader.make_batch(s)
    warm = batch * args.steps / (time.perf_counter() - t0)  # the same steps again: caches hit
    warm_cpu = batch * args.steps / (time.thread_time() - c0)

    pre = mk(2)
    it = iter(pre)
    for _ in range(3):
        next(it)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        next(it)
    dt2 = time.perf_counter() - t0
    pre.close()
    res = {"recipe": args.recipe, "batch": batch, "image_size": int(ds.image_shape[0]), "dataset_steps": len(ds),
           "make_batch_samples_per_s_cold": round(cold, 1),
           "make_batch_samples_per_s_warm": round(warm, 1),
           "make_batch_samples_per_cpu_s_cold": round(cold_cpu, 1),
           "make_batch_samples_per_cpu_s_warm": round(warm_cpu, 1), "prefetch_samples_per_s": round(batch * args.steps / dt2, 1),
           "padding_fraction": round(pre.padding_fraction, 4), "loader_init_s": round(t_init, 3),
           "tokenizer_train_s": round(t_tok, 2), "cpu_count": os.cpu_count(),
           "load_average_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(res))
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(res, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
