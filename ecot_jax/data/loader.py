"""Deterministic, resumable, process-sharded training batches from a dataset store.

    loader = Loader(ds, layout_fn, batch_size=32, seed=0, buckets=(32, 64, 128), max_len=128,
                    action_codes=codes)            # codes: int32[N, 7] VQ codes of each step's chunk
    for step, batch in loader:                     # batch: images u8[B,H,W,3], tokens i32[B,L],
        ...                                        #        loss_mask bool[B,L], kind i8[B,L]
    loader.close()

Batch `s` is a pure function of (seed, s): the global batch's step indices come from
`np.random.default_rng([seed, s])` (uniform over the dataset's steps, without replacement
inside a batch), and sample `j` of the global batch is laid out with
`np.random.default_rng([seed, s, j])`. Process `p` of `P` builds rows `[p*B/P, (p+1)*B/P)` of
the global batch, so processes see disjoint samples and a restart at `start_step=s` yields
exactly the batches `s, s+1, ...` of an uninterrupted run, whatever the prefetch depth.

`normalized_chunks` defaults to the dataset's 10-step chunks (`ds.action_chunks`) normalised
with `store.normalize` and `ds.stats["action"]` (q01/q99 on all dims but the gripper).

With `group_steps=G > 1` (`data.group_by_length`), the G global batches of steps
`[qG, (q+1)G)` are pooled: the same samples with the same layout draws, sorted by layout length
(stably), cut into G batches of neighbouring lengths, and handed out in an order drawn from
`default_rng([seed, q, G])`. Each step then pads far less when a recipe mixes long and short
layouts (dropout, scaffold, cotrain); every sample is still seen exactly once per pool, so over
G steps the data are those of the ungrouped run, but each batch now averages its loss over
samples of similar length, which weighs short (action-only) samples' tokens more than a mixed
batch does. A pool is still a pure function of (seed, q): resuming mid-pool is exact.

Each layout is cut to `max_len` (dropping reasoning tokens from the end of the reasoning
part, then thinking tokens) and the batch is padded (token 0, kind "pad", no loss) to the
smallest bucket that holds its longest row. Batches are prepared `prefetch` ahead on a
background thread. Two hooks run on the consumer's thread, in `__next__`:
`bucket_sync(local_len) -> len` (multi-process: agree on one padded length, e.g. the max over
processes) and `device_put(batch) -> batch` (e.g. `parallel.host_local_to_global`).

With `pack=True` (`data.packing`), the same batch (the same samples, images in the same order,
the same layout draws) comes packed, several samples per row (`data/packing.py`): images
u8[G, B/G, H, W, 3] and tokens, loss_mask, kind, segment_ids, positions, image_slots [G, R, T]
with G = `pack_groups`, T = `image_tokens` + the unpacked batch's length (its bucket), or
`pack_length` if longer, and R the rows the samples need. `bucket_sync` then agrees on T and
on R. `padding_fraction` counts pad positions over all LM positions (image tokens are real
ones); unpacked it counts text positions only, as before.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from ecot_jax.data.packing import pack_layouts, pad_packed
from ecot_jax.data.store import Dataset, normalize

log = logging.getLogger(__name__)

KIND_PAD, KIND_THINKING, KIND_REASONING = 0, 2, 3
BATCH_KEYS = ("images", "tokens", "loss_mask", "kind")


def fit_length(tokens: np.ndarray, loss_mask: np.ndarray, kind: np.ndarray, max_len: int):
    """Cut a layout to at most `max_len` tokens: drop the last reasoning tokens first, then
    the last thinking tokens. Returns (tokens, loss_mask, kind, n_dropped)."""
    excess = len(tokens) - max_len
    if excess <= 0:
        return tokens, loss_mask, kind, 0
    droppable = int(np.isin(kind, (KIND_REASONING, KIND_THINKING)).sum())
    if droppable < excess:
        raise ValueError(f"a layout of {len(tokens)} tokens cannot fit recipe.max_len={max_len}: only "
                         f"{droppable} of its tokens are reasoning/thinking (which may be cut); the rest "
                         f"needs {len(tokens) - droppable} tokens, so raise recipe.max_len")
    keep = np.ones(len(tokens), bool)
    for k in (KIND_REASONING, KIND_THINKING):
        pos = np.flatnonzero(kind == k)
        cut = pos[len(pos) - min(excess, len(pos)):]
        keep[cut] = False
        excess -= len(cut)
        if excess <= 0:
            break
    return tokens[keep], loss_mask[keep], kind[keep], int((~keep).sum())


def pick_bucket(length: int, buckets: Sequence[int]) -> int:
    """Smallest bucket >= length (buckets sorted ascending)."""
    for b in buckets:
        if b >= length:
            return int(b)
    raise ValueError(f"length {length} exceeds the largest bucket {buckets[-1]}")


def pad_to(batch: dict, length: int) -> dict:
    """Pad the token arrays of a host batch on the right to `length` (no-op if already there)."""
    cur = batch["tokens"].shape[1]
    if length == cur:
        return batch
    if length < cur:
        raise ValueError(f"cannot pad a batch of length {cur} down to {length}")
    out = dict(batch)
    for k in ("tokens", "loss_mask", "kind"):
        a = batch[k]
        out[k] = np.concatenate([a, np.zeros((a.shape[0], length - cur), a.dtype)], axis=1)
    return out


class Loader:
    """Iterator of `(step, batch)`; see the module docstring."""

    def __init__(self, dataset: Dataset, layout_fn: Callable[[dict, np.random.Generator], Any],
                 batch_size: int, seed: int, buckets: Sequence[int], max_len: int,
                 action_codes: np.ndarray, normalized_chunks: Optional[np.ndarray] = None,
                 process_index: int = 0, process_count: int = 1, prefetch: int = 2, start_step: int = 0,
                 drop_no_reasoning: bool = False, chunk: int = 10, pad_id: int = 0,
                 bucket_sync: Optional[Callable[[int], int]] = None,
                 device_put: Optional[Callable[[dict], dict]] = None, stop_step: Optional[int] = None,
                 group_steps: int = 1, pack: bool = False, pack_groups: int = 1, image_tokens: int = 0,
                 pack_length: int = 0):
        n = len(dataset)
        if pack and (int(pack_groups) < 1 or (batch_size // max(process_count, 1)) % int(pack_groups)):
            raise ValueError(f"pack_groups={pack_groups} must be >= 1 and divide the local batch "
                             f"{batch_size // max(process_count, 1)} (data*fsdp shards per process x train.grad_accum)")
        if pack and int(image_tokens) < 0:
            raise ValueError(f"image_tokens must be >= 0, got {image_tokens}")
        if int(group_steps) < 1:
            raise ValueError(f"group_steps (data.group_by_length) must be >= 1 (1: no grouping), got {group_steps}")
        if batch_size < 1 or process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"need batch_size >= 1 and 0 <= process_index < process_count, got batch_size="
                             f"{batch_size}, process_index={process_index}, process_count={process_count}")
        if seed < 0 or start_step < 0:
            raise ValueError(f"seed and start_step must be >= 0, got seed={seed}, start_step={start_step}")
        if batch_size % process_count:
            raise ValueError(f"the global batch_size {batch_size} must be divisible by the number of "
                             f"processes {process_count}")
        action_codes = np.asarray(action_codes)
        if action_codes.ndim != 2 or len(action_codes) != n:
            raise ValueError(f"action_codes must be int[N={n}, codes], got shape {list(action_codes.shape)}")
        if normalized_chunks is None:
            normalized_chunks = normalize(dataset.action_chunks(chunk), dataset.stats["action"])
        normalized_chunks = np.asarray(normalized_chunks, np.float32)
        if normalized_chunks.shape[:2] != (n, chunk):
            raise ValueError(f"normalized_chunks must be f32[N={n}, {chunk}, 7], got {list(normalized_chunks.shape)}")
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        bs = sorted({int(b) for b in buckets if 0 < int(b) < max_len})
        self.buckets = tuple(bs + [int(max_len)])
        self.dataset = dataset
        self.layout_fn = layout_fn
        self.batch_size = int(batch_size)
        self.local_batch_size = self.batch_size // process_count
        self.seed = int(seed)
        self.max_len = int(max_len)
        self.action_codes = action_codes.astype(np.int32)
        self.normalized_chunks = normalized_chunks
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.pad_id = int(pad_id)
        self.bucket_sync, self.device_put = bucket_sync, device_put
        if drop_no_reasoning:
            self.candidates = np.flatnonzero(dataset.has_reasoning).astype(np.int64)
            if len(self.candidates) == 0:
                raise ValueError(f"data.drop_no_reasoning is set but no step of {dataset.path} has reasoning")
        else:
            self.candidates = np.arange(n, dtype=np.int64)
        self._instructions = [ep["instruction"] for ep in dataset.episodes]
        self.start_step = int(start_step)
        self.stop_step = stop_step
        self.prefetch = max(0, int(prefetch))
        self.group_steps = int(group_steps)
        self.pack, self.pack_groups, self.image_tokens = bool(pack), int(pack_groups), int(image_tokens)
        self.pack_length = int(pack_length)
        self._pool_cache: tuple[int, list] = (-1, [])
        # padding accounting over the batches handed out so far
        self._pad_tokens = 0
        self._all_tokens = 0
        self._truncated = 0
        self.last_info: dict = {}
        self._thread: Optional[threading.Thread] = None
        self._queue: Optional[queue.Queue] = None
        self._stop = threading.Event()
        self._next_step = self.start_step
        self._end: Any = None  # True after the last batch, or the worker's exception

    # -- pure pieces -----------------------------------------------------------------
    def global_indices(self, step: int) -> np.ndarray:
        """Dataset step indices of the whole global batch `step` (same on every process)."""
        rng = np.random.default_rng([self.seed, int(step)])
        m = len(self.candidates)
        pick = rng.choice(m, size=self.batch_size, replace=self.batch_size > m)
        return self.candidates[pick]

    def local_rows(self) -> range:
        b = self.local_batch_size
        return range(self.process_index * b, (self.process_index + 1) * b)

    def sample(self, i: int) -> dict:
        """The recipe sample of dataset step `i` (image, instruction, reasoning, codes, chunk)."""
        ds = self.dataset
        return {"image": ds.images[i], "instruction": ds.instruction(i), "reasoning": ds.reasoning(i),
                "action_codes": self.action_codes[i], "action_chunk": self.normalized_chunks[i],
                "episode": int(ds.step_episode[i]), "step": int(ds.step_in_episode[i])}

    def _layout(self, sample: dict, src_step: int, row: int):
        """`sample` laid out with the draw of global row `row` of batch `src_step`, cut to
        max_len: (tokens, loss_mask, kind, truncated?)."""
        lay = self.layout_fn(sample, np.random.default_rng([self.seed, int(src_step), int(row)]))
        tok, lm, kd = lay.tokens, lay.loss_mask, lay.kind
        if not (len(tok) == len(lm) == len(kd)):
            raise ValueError(f"layout of episode {sample['episode']}, step {sample['step']}: tokens/loss_mask/kind "
                             f"lengths differ ({len(tok)}, {len(lm)}, {len(kd)})")
        cut = False
        if len(tok) > self.max_len:
            tok, lm, kd, n_cut = fit_length(np.asarray(tok), np.asarray(lm), np.asarray(kd), self.max_len)
            cut = n_cut > 0
        return tok, lm, kd, cut

    def _pool(self, q: int) -> list:
        """The G global batches of pool q (see the module docstring): per batch, its rows as
        (dataset index, laid-out sample)."""
        if self._pool_cache[0] == q:
            return self._pool_cache[1]
        g, b = self.group_steps, self.batch_size
        entries = []
        for s in range(q * g, (q + 1) * g):
            for j, i in enumerate(self.global_indices(s).tolist()):
                entries.append((i, self._layout(self.sample(i), s, j)))  # images stay unread
        order = sorted(range(len(entries)), key=lambda e: len(entries[e][1][0]))  # stable
        batches = [[entries[e] for e in order[k * b:(k + 1) * b]] for k in range(g)]
        perm = np.random.default_rng([self.seed, int(q), g]).permutation(g)
        pool = [batches[k] for k in perm]
        self._pool_cache = (q, pool)
        return pool

    def make_batch(self, step: int) -> tuple[dict, dict]:
        """This process's host batch for global step `step`, and its info (lengths, padding)."""
        rows = self.local_rows()
        grouped = None
        if self.group_steps > 1:
            grouped = self._pool(step // self.group_steps)[step % self.group_steps][rows.start:rows.stop]
            local = np.asarray([i for i, _ in grouped], np.int64)
        else:
            local = self.global_indices(step)[rows.start:rows.stop]
        ds = self.dataset
        b = len(local)
        order = np.argsort(local, kind="stable")  # gather images in file order (memmap friendly)
        images = np.empty((b,) + tuple(ds.images.shape[1:]), np.uint8)
        images[order] = ds.images[local[order]]
        if grouped is not None:  # laid out when the pool was sorted
            laid = [lay for _, lay in grouped]
        else:
            codes = self.action_codes[local]
            chunks = self.normalized_chunks[local]
            episodes = ds.step_episode[local].tolist()
            steps_in = ds.step_in_episode[local].tolist()
            laid = [self._layout({"image": images[r], "instruction": self._instructions[episodes[r]],
                                  "reasoning": ds.reasoning(i), "action_codes": codes[r], "action_chunk": chunks[r],
                                  "episode": episodes[r], "step": steps_in[r]}, step, rows.start + r)
                    for r, i in enumerate(local.tolist())]
        truncated = sum(cut for *_, cut in laid)
        layouts = [(tok, lm, kd) for tok, lm, kd, _ in laid]
        longest = max(len(t) for t, _, _ in layouts)
        length = pick_bucket(longest, self.buckets)
        if self.pack:
            row = max(self.image_tokens + length, self.pack_length)
            arrays, pinfo = pack_layouts(layouts, self.image_tokens, row, self.pack_groups, self.pad_id)
            g = self.pack_groups
            batch = {"images": images.reshape((g, b // g) + images.shape[1:]), **arrays}
            info = {"step": int(step), "length": pinfo["length"], "longest": int(longest),
                    "real_tokens": pinfo["real_tokens"], "truncated": int(truncated), "indices": local,
                    "rows": g * pinfo["rows"], "group_rows": pinfo["rows"], "placement": pinfo["placement"],
                    "text_lengths": [len(t) for t, _, _ in layouts]}
            return batch, info
        tokens = np.full((b, length), self.pad_id, np.int32)
        loss_mask = np.zeros((b, length), bool)
        kind = np.zeros((b, length), np.int8)
        real = 0
        for r, (tok, lm, kd) in enumerate(layouts):
            n = len(tok)
            tokens[r, :n] = tok
            loss_mask[r, :n] = lm
            kind[r, :n] = kd
            real += n
        batch = {"images": images, "tokens": tokens, "loss_mask": loss_mask, "kind": kind}
        info = {"step": int(step), "length": length, "longest": int(longest), "real_tokens": int(real),
                "truncated": int(truncated), "indices": local}
        return batch, info

    # -- iteration -------------------------------------------------------------------
    def _worker(self) -> None:
        step = self.start_step
        try:
            while not self._stop.is_set() and (self.stop_step is None or step < self.stop_step):
                item = (step, *self.make_batch(step))
                while not self._stop.is_set():
                    try:
                        self._queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                step += 1
            self._queue.put(None)
        except BaseException as e:  # surface worker errors on the consumer's thread
            self._queue.put(e)

    def __iter__(self) -> Iterator[tuple[int, dict]]:
        return self

    def __next__(self) -> tuple[int, dict]:
        if self.prefetch == 0:
            if self.stop_step is not None and self._next_step >= self.stop_step:
                raise StopIteration
            item = (self._next_step, *self.make_batch(self._next_step))
        else:
            if self._end is not None:  # finished or failed earlier: say so again, never block
                if isinstance(self._end, BaseException):
                    raise self._end
                raise StopIteration
            if self._stop.is_set():
                raise RuntimeError("the loader was closed")
            if self._thread is None:
                self._queue = queue.Queue(maxsize=self.prefetch)
                self._thread = threading.Thread(target=self._worker, name="ecot-loader", daemon=True)
                self._thread.start()
            item = self._queue.get()
            if item is None:
                self._end = True
                raise StopIteration
            if isinstance(item, BaseException):
                self._end = item
                raise item
        step, batch, info = item
        self._next_step = step + 1
        if self.bucket_sync is not None:
            length = int(self.bucket_sync(info["length"]))
            if self.pack:
                rows = int(self.bucket_sync(info["group_rows"]))
                batch = pad_packed(batch, length, rows)
                info = dict(info, group_rows=rows, rows=rows * self.pack_groups)
            else:
                batch = pad_to(batch, length)
            info = dict(info, length=length)
        total = info["length"] * info.get("rows", self.local_batch_size)
        self._pad_tokens += total - info["real_tokens"]
        self._all_tokens += total
        self._truncated += info["truncated"]
        info["padding_fraction"] = 1.0 - info["real_tokens"] / total
        self.last_info = info
        if self.device_put is not None:
            batch = self.device_put(batch)
        return step, batch

    @property
    def padding_fraction(self) -> float:
        """Fraction of pad tokens over all batches handed out so far (0 before the first)."""
        return self._pad_tokens / self._all_tokens if self._all_tokens else 0.0

    @property
    def truncated_samples(self) -> int:
        return self._truncated

    def close(self) -> None:
        """Stop the background thread (the loader cannot be iterated afterwards)."""
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
                self._thread.join(timeout=0.05)

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self._stop.set()
        except Exception:
            pass
