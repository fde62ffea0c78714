"""The on-disk demonstration dataset: a writer (`DatasetWriter`) and a reader (`open_dataset`).

Format (version 1)::

    DIR/
      shards/00000/images.npy     u8[T, H, W, 3]   one shard = a group of whole episodes
      shards/00000/actions.npy    f32[T, 7]        raw actions (LIBERO convention)
      shards/00000/proprio.npy    f32[T, 8]
      shards/00000/episodes.json  per episode: file_path, demo_id, task, instruction, length,
                                  extra, and its reasoning in the LIBERO layout
      shards/info_extra.json      values given to `writer.set_info` (kept across resumes)
      index.json                  shard list with step/episode offsets
      stats.json                  action/proprio statistics (q01, q99, mean, std, min, max, mask)
      reasoning.json              all reasoning, ECoT-Lite LIBERO layout:
                                  {file_path: {demo_id: {step: {"plan": {"0": ...}, ...}}}}
      info.json                   counts and extra info; written last = the dataset is complete

Why numpy memory maps plus JSON: the loader needs random access to single steps (uniform
sampling over all steps) at thousands of samples per second on one core, and the dataset must
be readable without tensorflow. `.npy` files are opened with `np.load(mmap_mode="r")` (no
parse, no copy: the OS pages in only the images that are touched), while the small metadata
(episodes, reasoning) is plain JSON any tool can read. RLDS/TFRecord (sequential, compressed
records, tensorflow to read) stays the exchange format, handled by `ecot_jax.data.convert`.

Atomicity and resume: each shard is written into `shards/.tmp-NNNNN-PID/` and renamed into
place when complete, so after an interruption every `shards/NNNNN` is whole; temporary
folders are removed on resume (`DatasetWriter(dir, resume=True)`, see `writer.done_keys`).
The top-level files are written to temporary names and renamed; `info.json` comes last, so
`open_dataset` refuses a dataset whose writer was never closed.

Steps without reasoning are kept: they are simply absent from reasoning.json
(`ds.reasoning(i)` is None, `ds.has_reasoning[i]` is False).

Opening checks everything cheaply, before any work, so that a damaged dataset is refused with
one line (`DatasetError`: "dataset DIR cannot be read: FILE: what is wrong; what was
expected") and never fails, or trains on garbage, once training has started: every JSON file
parses; index.json, info.json and each episodes.json agree on steps, episodes and shards;
each shard's arrays have the dtype and shape index.json implies (read from the .npy headers:
image contents are never read) and hold all their bytes; actions and proprio are finite;
stats.json has every statistic, finite; reasoning.json is {file_path: {demo_id: {step:
record}}} with every record one that `reasoning_from_json` accepts (records are still parsed
only when asked for). `ds.fingerprint()` hashes what the tokenizers are fitted on (their
caches are keyed by it: `ecot_jax.tokenize.cache`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from dataclasses import replace
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from ecot_jax.data import schema
from ecot_jax.data.validate import ACTION_DIM, PROPRIO_DIM, DatasetChecker, is_int  # noqa: F401 (dims re-exported)
from ecot_jax.errors import DatasetError
from ecot_jax.fsutil import atomic_dir, atomic_write_json

log = logging.getLogger(__name__)

FORMAT = "ecot_jax.store"
VERSION = 1
# Which action dims are normalised with the percentiles (all but the gripper, as OpenVLA).
ACTION_MASK = (True,) * 6 + (False,)
_SHARD_RE = re.compile(r"^\d{5}$")


# --------------------------------------------------------------------------------------
# Small file helpers
# --------------------------------------------------------------------------------------


def _save_npy(path: str, arr: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _read_json(path: str) -> Any:
    """A JSON file's value; a file that is not JSON is a `DatasetError` naming it."""
    with open(path, "rb") as f:
        raw = f.read()
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e}); the file is damaged or truncated") from None


# --------------------------------------------------------------------------------------
# Statistics and normalisation (OpenVLA's 1st/99th percentile scheme)
# --------------------------------------------------------------------------------------


MIN_ACTION_RANGE = 0.02  # narrowest normalisation range per dimension, in raw action units (1 mm / 10 mrad)


def normalization_range(stats: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) per dimension that normalisation maps to [-1, 1]: [q01, q99], widened about its
    centre to at least `stats["min_range"]` when the stats give one, so that a dimension the
    data never moves (the expert's roll and pitch) stays near 0 instead of stretching rounding
    noise over [-1, 1]. Stats without the key (datasets written before it) normalise as before.
    `stats` is one section (`ds.stats["action"]`) or the whole stats dict (its "action")."""
    s = stats["action"] if "q01" not in stats and "action" in stats else stats
    q01, q99 = np.asarray(s["q01"], np.float64), np.asarray(s["q99"], np.float64)
    half = np.maximum((q99 - q01) / 2.0, float(s.get("min_range", 0.0)) / 2.0)
    mid = (q01 + q99) / 2.0
    return mid - half, mid + half


def compute_stats(values: np.ndarray, mask: Sequence[bool], min_range: Optional[float] = None) -> dict:
    """Per-dimension q01, q99, mean, std, min, max of `values[N, D]`, plus the given mask (and
    `min_range`, the narrowest normalisation range: `tokenize.bins.normalization_range`)."""
    v = np.asarray(values, np.float64)
    if v.ndim != 2 or len(v) == 0:
        raise ValueError(f"compute_stats needs a non-empty [N, D] array, got shape {v.shape}")
    q01, q99 = np.quantile(v, [0.01, 0.99], axis=0)
    out = {"q01": q01.tolist(), "q99": q99.tolist(), "mean": v.mean(0).tolist(), "std": v.std(0).tolist(),
           "min": v.min(0).tolist(), "max": v.max(0).tolist(), "mask": [bool(m) for m in mask]}
    if min_range is not None:
        out["min_range"] = float(min_range)
    return out


def normalize(x: np.ndarray, stats: dict) -> np.ndarray:
    """Map masked dims to [-1, 1] with the 1st/99th percentiles (clipped); others unchanged.

    `stats` is one section of `ds.stats` (e.g. `ds.stats["action"]`); `x[..., D]`. The same
    map as `tokenize.bins.normalize`, in numpy.
    """
    x = np.asarray(x, np.float32)
    lo, hi = (np.asarray(v, np.float32) for v in normalization_range(stats))
    mask = np.asarray(stats["mask"], bool)
    y = np.clip(2.0 * (x - lo) / (hi - lo + 1e-8) - 1.0, -1.0, 1.0)
    return np.where(mask, y, x).astype(np.float32)


def unnormalize(y: np.ndarray, stats: dict) -> np.ndarray:
    """Inverse of `normalize` (inside the percentile range)."""
    y = np.asarray(y, np.float32)
    lo, hi = (np.asarray(v, np.float32) for v in normalization_range(stats))
    mask = np.asarray(stats["mask"], bool)
    x = 0.5 * (y + 1.0) * (hi - lo + 1e-8) + lo
    return np.where(mask, x, y).astype(np.float32)


# --------------------------------------------------------------------------------------
# Reasoning <-> LIBERO JSON (task kept as an extra "task" key so nothing is lost)
# --------------------------------------------------------------------------------------


def reasoning_to_json(record: "schema.ReasoningRecord") -> dict:
    d = dict(schema.to_libero_json(record))
    if getattr(record, "task", None) is not None and "task" not in d:
        d["task"] = record.task
    return d


def reasoning_from_json(d: dict) -> "schema.ReasoningRecord":
    rec = schema.from_libero_json(d)
    if d.get("task") is not None and getattr(rec, "task", None) is None:
        rec = replace(rec, task=d["task"])
    return rec


def _check_boxes(record, h: int, w: int, where: str) -> None:
    for name, box in record.bboxes:
        x1, y1, x2, y2 = box
        if not (0 <= x1 <= x2 <= w and 0 <= y1 <= y2 <= h):
            raise ValueError(f"{where}: box {name!r} {list(box)} is not inside the {w}x{h} image "
                             f"(need 0 <= x1 <= x2 <= {w}, 0 <= y1 <= y2 <= {h}); clip it when annotating")


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------


def _image_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        return int(image_size), int(image_size)
    h, w = image_size
    return int(h), int(w)


class DatasetWriter:
    """Writes episodes into a dataset directory, one atomic shard at a time.

    writer = DatasetWriter(dir, image_size=64)             # new dataset (dir absent or empty)
    writer = DatasetWriter(dir, resume=True)               # continue an interrupted one
    writer.done_keys                                       # {(task, demo_id)} already on disk
    writer.add_episode(images, actions, proprio, instruction, task, reasoning, file_path, demo_id)
    writer.set_info("per_task", {...}); writer.close()

    Episodes are buffered and flushed as a shard once `shard_mb` MB of images are buffered,
    on `flush()`, and on `close()`. `close()` writes index/stats/reasoning/info.
    """

    def __init__(self, path: str, image_size=None, resume: bool = False, overwrite: bool = False,
                 shard_mb: float = 256.0):
        self.path = os.path.abspath(path)
        self.shards_dir = os.path.join(self.path, "shards")
        self._shard_bytes = max(1, int(shard_mb * 2**20))
        self._buffer: list[dict] = []
        self._buffer_bytes = 0
        self._closed = False
        self._info_extra: dict = {}
        self._keys: set[tuple[str, int]] = set()  # (file_path, demo_id) of every accepted episode
        self._done: set[tuple[str, int]] = set()  # (task, demo_id) in completed shards
        self._shards: list[dict] = []  # name, steps, episodes (in order)
        self._finalised_on_disk = os.path.exists(os.path.join(self.path, "info.json"))

        exists = os.path.isdir(self.path) and bool(os.listdir(self.path))
        if exists and not resume:
            if not overwrite:
                raise FileExistsError(f"dataset directory {self.path} is not empty; pass resume=True to continue "
                                      f"it, overwrite=True to replace it, or choose another directory")
            shutil.rmtree(self.path)
            exists = False
        os.makedirs(self.shards_dir, exist_ok=True)

        hw = None if image_size is None else _image_hw(image_size)
        if exists:
            self._load_existing()
            if self._shards:
                shape = np.load(os.path.join(self.shards_dir, self._shards[0]["name"], "images.npy"),
                                mmap_mode="r").shape[1:3]
                disk_hw = (int(shape[0]), int(shape[1]))
                if hw is not None and hw != disk_hw:
                    raise ValueError(f"image_size {hw} does not match the existing dataset's {disk_hw} in {self.path}")
                hw = disk_hw
        if hw is None:
            raise ValueError("DatasetWriter needs image_size (an int or (H, W)) for a new dataset")
        if not (hw[0] > 0 and hw[1] > 0):
            raise ValueError(f"image_size must be positive, got {hw}")
        self.image_hw = hw

    # -- resume ----------------------------------------------------------------------
    def _load_existing(self) -> None:
        for name in sorted(os.listdir(self.shards_dir)):
            full = os.path.join(self.shards_dir, name)
            if name.startswith(".tmp-"):
                log.info("removing incomplete shard %s", full)
                shutil.rmtree(full, ignore_errors=True)
                continue
            if not (_SHARD_RE.match(name) and os.path.isdir(full)):
                continue
            meta = _read_json(os.path.join(full, "episodes.json"))
            eps = meta["episodes"]
            self._shards.append({"name": name, "steps": int(meta["num_steps"]), "episodes": len(eps)})
            for ep in eps:
                self._keys.add((ep["file_path"], int(ep["demo_id"])))
                self._done.add((ep["task"], int(ep["demo_id"])))
        names = [s["name"] for s in self._shards]
        if names != [f"{i:05d}" for i in range(len(names))]:
            raise ValueError(f"shards in {self.shards_dir} are not numbered 00000.. without gaps: {names}")
        extra = os.path.join(self.shards_dir, "info_extra.json")
        if os.path.exists(extra):
            self._info_extra = _read_json(extra)
        if self._shards:
            log.info("resuming %s: %d shards, %d episodes on disk", self.path, len(self._shards), len(self._done))

    @property
    def done_keys(self) -> set[tuple[str, int]]:
        """(task, demo_id) of the episodes in completed shards (durable on disk)."""
        return set(self._done)

    @property
    def num_episodes(self) -> int:
        return len(self._keys)

    # -- adding ----------------------------------------------------------------------
    def add_episode(self, images: np.ndarray, actions: np.ndarray, proprio: np.ndarray, instruction: str,
                    task: str, reasoning: Optional[Sequence[Optional["schema.ReasoningRecord"]]] = None,
                    file_path: str = "", demo_id: int = 0, extra: Optional[dict] = None) -> None:
        """Buffer one episode (copied); flushes a shard when enough is buffered."""
        if self._closed:
            raise RuntimeError("DatasetWriter is closed")
        images = np.asarray(images)
        actions = np.asarray(actions, np.float32)
        proprio = np.asarray(proprio, np.float32)
        t = len(images)
        h, w = self.image_hw
        where = f"episode (file_path={file_path!r}, demo_id={demo_id})"
        if images.dtype != np.uint8 or images.shape != (t, h, w, 3) or t == 0:
            raise ValueError(f"{where}: images must be uint8[T, {h}, {w}, 3] with T > 0, got "
                             f"{images.dtype}{list(images.shape)}")
        if actions.shape != (t, ACTION_DIM):
            raise ValueError(f"{where}: actions must be float32[{t}, {ACTION_DIM}], got {list(actions.shape)}")
        if proprio.shape != (t, PROPRIO_DIM):
            raise ValueError(f"{where}: proprio must be float32[{t}, {PROPRIO_DIM}], got {list(proprio.shape)}")
        if not (np.isfinite(actions).all() and np.isfinite(proprio).all()):
            raise ValueError(f"{where}: actions/proprio contain NaN or inf")
        if reasoning is None:
            reasoning = [None] * t
        if len(reasoning) != t:
            raise ValueError(f"{where}: reasoning must have one entry (record or None) per step: "
                             f"got {len(reasoning)} for {t} steps")
        if not isinstance(instruction, str) or not isinstance(task, str) or not isinstance(file_path, str):
            raise TypeError(f"{where}: instruction, task and file_path must be str")
        key = (file_path, int(demo_id))
        if key in self._keys:
            raise ValueError(f"{where}: an episode with this (file_path, demo_id) was already added; "
                             f"reasoning.json is keyed by them, so they must be unique")
        reason_json = {}
        for i, rec in enumerate(reasoning):
            if rec is None:
                continue
            if not isinstance(rec, schema.ReasoningRecord):
                raise TypeError(f"{where} step {i}: reasoning entries must be ReasoningRecord or None, "
                                f"got {type(rec).__name__}")
            _check_boxes(rec, h, w, f"{where} step {i}")
            reason_json[str(i)] = reasoning_to_json(rec)
        extra = dict(extra or {})
        json.dumps(extra)  # fail now, not at flush time, if it cannot be stored
        self._keys.add(key)
        self._buffer.append({"images": np.ascontiguousarray(images).copy(), "actions": actions.copy(),
                             "proprio": proprio.copy(),
                             "meta": {"file_path": file_path, "demo_id": int(demo_id), "task": task,
                                      "instruction": instruction, "length": t, "extra": extra,
                                      "reasoning": reason_json}})
        self._buffer_bytes += images.nbytes
        if self._buffer_bytes >= self._shard_bytes:
            self.flush()

    def set_info(self, key: str, value: Any) -> None:
        """Record an extra JSON value in info.json (e.g. per-task kept/dropped counts)."""
        if key in _RESERVED_INFO:
            raise ValueError(f"info key {key!r} is reserved; choose another (reserved: {sorted(_RESERVED_INFO)})")
        json.dumps(value)
        self._info_extra[str(key)] = value
        atomic_write_json(os.path.join(self.shards_dir, "info_extra.json"), self._info_extra, fsync=True)

    def flush(self) -> None:
        """Write the buffered episodes as one complete shard (atomic rename)."""
        if not self._buffer:
            return
        if self._finalised_on_disk:  # appending to a closed dataset: it is incomplete until close()
            for f in ("info.json",):
                p = os.path.join(self.path, f)
                if os.path.exists(p):
                    os.remove(p)
            self._finalised_on_disk = False
        name = f"{len(self._shards):05d}"
        steps = sum(e["meta"]["length"] for e in self._buffer)
        # the readers skip names starting with .tmp- (and the next writer removes them)
        with atomic_dir(os.path.join(self.shards_dir, name), tmp_prefix=f".tmp-{name}-") as tmp:
            _save_npy(os.path.join(tmp, "images.npy"), np.concatenate([e["images"] for e in self._buffer]))
            _save_npy(os.path.join(tmp, "actions.npy"), np.concatenate([e["actions"] for e in self._buffer]))
            _save_npy(os.path.join(tmp, "proprio.npy"), np.concatenate([e["proprio"] for e in self._buffer]))
            atomic_write_json(os.path.join(tmp, "episodes.json"),
                              {"format": FORMAT, "version": VERSION, "num_steps": steps,
                               "episodes": [e["meta"] for e in self._buffer]}, fsync=True)
        self._shards.append({"name": name, "steps": steps, "episodes": len(self._buffer)})
        for e in self._buffer:
            self._done.add((e["meta"]["task"], e["meta"]["demo_id"]))
        self._buffer, self._buffer_bytes = [], 0

    # -- finalising ------------------------------------------------------------------
    def close(self) -> None:
        """Flush, then write index.json, stats.json, reasoning.json and (last) info.json."""
        if self._closed:
            return
        self.flush()
        if not self._shards:
            raise ValueError(f"no episodes were written to {self.path}; nothing to finalise")
        shard_list, reasoning, tasks = [], {}, {}
        step_start = ep_start = 0
        actions, proprio = [], []
        n_reason = 0
        for s in self._shards:
            d = os.path.join(self.shards_dir, s["name"])
            meta = _read_json(os.path.join(d, "episodes.json"))
            for ep in meta["episodes"]:
                if ep["reasoning"]:
                    reasoning.setdefault(ep["file_path"], {})[str(ep["demo_id"])] = ep["reasoning"]
                    n_reason += len(ep["reasoning"])
                tasks[ep["task"]] = tasks.get(ep["task"], 0) + 1
            actions.append(np.load(os.path.join(d, "actions.npy")))
            proprio.append(np.load(os.path.join(d, "proprio.npy")))
            shard_list.append({"name": s["name"], "steps": s["steps"], "episodes": s["episodes"],
                               "step_start": step_start, "episode_start": ep_start})
            step_start += s["steps"]
            ep_start += s["episodes"]
        h, w = self.image_hw
        atomic_write_json(os.path.join(self.path, "index.json"),
                          {"format": FORMAT, "version": VERSION, "num_steps": step_start,
                           "num_episodes": ep_start, "image_shape": [h, w, 3], "shards": shard_list}, indent=1, fsync=True)
        acts = np.concatenate(actions)
        stats = {"action": compute_stats(acts, ACTION_MASK, min_range=MIN_ACTION_RANGE),
                 "proprio": compute_stats(np.concatenate(proprio), (True,) * PROPRIO_DIM),
                 "num_transitions": int(step_start), "num_trajectories": int(ep_start)}
        atomic_write_json(os.path.join(self.path, "stats.json"), stats, indent=1, fsync=True)
        atomic_write_json(os.path.join(self.path, "reasoning.json"), reasoning, fsync=True)
        info = {"format": FORMAT, "version": VERSION, "num_steps": step_start, "num_episodes": ep_start,
                "num_shards": len(shard_list), "image_size": [h, w], "steps_with_reasoning": n_reason,
                "episodes_per_task": dict(sorted(tasks.items()))}
        info.update(self._info_extra)
        atomic_write_json(os.path.join(self.path, "info.json"), info, indent=1, fsync=True)
        self._closed = True
        log.info("wrote dataset %s: %d steps, %d episodes, %d shards, %d steps with reasoning",
                 self.path, step_start, ep_start, len(shard_list), n_reason)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        # on error: completed shards stay on disk for resume=True; the buffer is dropped


_RESERVED_INFO = {"format", "version", "num_steps", "num_episodes", "num_shards", "image_size",
                  "steps_with_reasoning", "episodes_per_task"}


# --------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------


class ShardedArray:
    """A read-only concatenation of per-shard memory maps along axis 0 (no copy).

    Supports `a[i]`, `a[slice]`, `a[int_array]` (any order, repeats allowed), `len`, `shape`,
    `dtype`, and `np.asarray(a)` (which does copy everything into memory).
    """

    def __init__(self, parts: Sequence[np.ndarray]):
        self.parts = list(parts)
        lens = np.array([len(p) for p in self.parts], np.int64)
        self.starts = np.concatenate([[0], np.cumsum(lens)])
        self.shape = (int(self.starts[-1]),) + tuple(self.parts[0].shape[1:])
        self.dtype = self.parts[0].dtype
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx):
        if isinstance(idx, tuple):
            first, rest = idx[0], idx[1:]
            return self[first][(slice(None),) * (0 if np.isscalar(first) else 1) + rest] if rest else self[first]
        n = self.shape[0]
        if isinstance(idx, (int, np.integer)):
            i = int(idx) + (n if idx < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"index {idx} out of range for {n} steps")
            s = int(np.searchsorted(self.starts, i, side="right") - 1)
            return self.parts[s][i - self.starts[s]]
        if isinstance(idx, slice):
            idx = np.arange(n)[idx]
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64).reshape(-1)
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"index out of range for {n} steps")
        out = np.empty((len(idx),) + self.shape[1:], self.dtype)
        shard = np.searchsorted(self.starts, idx, side="right") - 1
        for s in np.unique(shard):
            sel = shard == s
            out[sel] = self.parts[s][idx[sel] - self.starts[s]]
        return out

    def __array__(self, dtype=None, copy=None):
        a = np.concatenate([np.asarray(p) for p in self.parts])
        return a if dtype is None else a.astype(dtype)


class Dataset:
    """A finalised dataset opened read-only (see the module docstring for the format).

    Attributes: `images` (u8[N,H,W,3]: a read-only `np.memmap` when the dataset has one shard,
    else a `ShardedArray` over the shards' memory maps, indexed the same way; no copy either way),
    `actions` (f32[N,7] raw), `proprio` (f32[N,8]),
    `episode_bounds` (int64[E,2] start/end step), `step_episode` (int32[N]), `step_in_episode`
    (int32[N]), `has_reasoning` (bool[N]), `episodes` (per-episode metadata dicts), `stats`, `info`.
    """

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        info_path = os.path.join(self.path, "info.json")
        if not os.path.exists(info_path):
            if os.path.isdir(os.path.join(self.path, "shards")):
                raise DatasetError(f"dataset {self.path} is incomplete (its writer was not closed): run the "
                                   f"command that wrote it again (`python -m ecot_jax.data.generate` resumes), "
                                   f"or resume it with DatasetWriter({self.path!r}, resume=True) and close() it")
            raise FileNotFoundError(f"no dataset at {self.path} (missing info.json)")
        # Everything is checked here, before any work: a damaged file is named now, never met
        # once training has started. Images are checked by their .npy headers only.
        check = DatasetChecker(self.path)
        self.info, _ = check.json_file("info.json")
        if not isinstance(self.info, dict):
            raise check.fail("info.json", f"expected an object, got {schema.json_type(self.info)}")
        fmt, version = self.info.get("format"), self.info.get("version", -1)
        if fmt != FORMAT or not is_int(version) or version > VERSION:
            raise DatasetError(f"{self.path} is not an {FORMAT} v{VERSION} dataset (info.json says "
                               f"format={fmt!r}, version={version!r})")
        index, _ = check.json_file("index.json")
        shards = check.index(index)
        self.image_shape = tuple(index["image_shape"])
        check.info_matches(self.info, index)
        self.stats, _ = check.json_file("stats.json")
        check.stats(self.stats, index)
        img_parts, act_parts, prop_parts = [], [], []
        self.episodes: list[dict] = []
        keys: set[tuple[str, int]] = set()
        for s in shards:
            rel = f"shards/{s['name']}"
            n = s["steps"]
            img_parts.append(check.array(f"{rel}/images.npy", np.uint8, (n,) + self.image_shape,
                                         "uint8 pixels [steps, H, W, 3], [H, W, 3] = index.json's image_shape"))
            act_parts.append(check.array(f"{rel}/actions.npy", np.float32, (n, ACTION_DIM),
                                         f"float32 actions [steps, {ACTION_DIM}]", finite=s["step_start"]))
            prop_parts.append(check.array(f"{rel}/proprio.npy", np.float32, (n, PROPRIO_DIM),
                                          f"float32 proprio [steps, {PROPRIO_DIM}]", finite=s["step_start"]))
            meta, _ = check.json_file(f"{rel}/episodes.json")
            for ep in check.episodes(f"{rel}/episodes.json", meta, s, keys):
                ep.pop("reasoning", None)  # reasoning.json is the source of truth (below)
                self.episodes.append(ep)
        self.images = img_parts[0] if len(img_parts) == 1 else ShardedArray(img_parts)
        self.actions = act_parts[0] if len(act_parts) == 1 else np.concatenate(act_parts)
        self.proprio = prop_parts[0] if len(prop_parts) == 1 else np.concatenate(prop_parts)
        lengths = np.array([ep["length"] for ep in self.episodes], np.int64)
        ends = np.cumsum(lengths)
        self.episode_bounds = np.stack([ends - lengths, ends], axis=1).astype(np.int64)
        n = int(ends[-1])
        self.step_episode = np.repeat(np.arange(len(lengths), dtype=np.int32), lengths)
        self.step_in_episode = (np.arange(n) - self.episode_bounds[self.step_episode, 0]).astype(np.int32)

        # reasoning.json (the LIBERO layout) is the source of truth for reasoning: a user may
        # replace it with another annotation file in the same layout. Its whole structure and
        # every record are checked here; records are parsed when first asked for.
        table, raw = check.json_file("reasoning.json")
        check.reasoning(table)
        self._reasoning_digest = hashlib.sha256(raw).hexdigest()
        self._fingerprints: dict[str, str] = {}
        self._reasoning_json: list[Optional[dict]] = [None] * n
        self._records: list[Any] = [None] * n
        self.has_reasoning = np.zeros(n, bool)
        beyond = []
        for e, ep in enumerate(self.episodes):
            steps = table.get(ep["file_path"], {}).get(str(ep["demo_id"]), {})
            start, length = int(self.episode_bounds[e, 0]), int(ep["length"])
            for k, v in steps.items():
                t = int(k)
                if t < length:
                    self._reasoning_json[start + t] = v
                    self.has_reasoning[start + t] = True
                else:
                    beyond.append((ep["file_path"], ep["demo_id"], t, length))
        if beyond:
            fp, demo, t, length = beyond[0]
            log.warning("%s: %d reasoning entries lie past the end of their episode and are ignored (e.g. "
                        "[%s][\"%s\"][\"%d\"] of an episode of %d steps): is this annotation file for other "
                        "episodes?", os.path.join(self.path, "reasoning.json"), len(beyond), json.dumps(fp), demo,
                        t, length)
        self._chunk_cache: dict[int, np.ndarray] = {}

    # -- content ---------------------------------------------------------------------
    def fingerprint(self, text: bool = False) -> str:
        """A hash (hex) of what the tokenizers are fitted on, so that their caches are keyed by
        the data and a changed dataset at the same path never meets stale codes.

        Actions (`text=False`, the action tokenizer and its codes): the actions' bytes, the
        episode bounds and stats.json (normalisation). Text (`text=True`, the BPE): the episodes'
        instructions, file paths, demo ids and lengths, and reasoning.json's bytes. Images and
        proprio are in neither: no tokenizer is fitted on them. Computed from what this object
        holds (reasoning.json as it was read when opened), once."""
        key = "text" if text else "actions"
        if key not in self._fingerprints:
            h = hashlib.sha256(f"{FORMAT} v{VERSION} {key} fingerprint 1\n".encode())
            if text:
                h.update(json.dumps([[ep["instruction"], ep["file_path"], ep["demo_id"], ep["length"]]
                                     for ep in self.episodes]).encode())
                h.update(self._reasoning_digest.encode())
            else:
                h.update(memoryview(np.ascontiguousarray(self.actions, np.float32)).cast("B"))
                h.update(np.ascontiguousarray(self.episode_bounds, np.int64).tobytes())
                h.update(json.dumps(self.stats, sort_keys=True).encode())
            self._fingerprints[key] = h.hexdigest()
        return self._fingerprints[key]

    # -- sizes -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    # -- per step --------------------------------------------------------------------
    def reasoning(self, i: int) -> Optional["schema.ReasoningRecord"]:
        """The step's ReasoningRecord, or None when the step has no reasoning (parsed once, cached)."""
        rec = self._records[i]
        if rec is None and self._reasoning_json[i] is not None:
            rec = self._records[i] = reasoning_from_json(self._reasoning_json[i])
            self._reasoning_json[i] = None  # keep one form in memory
        return rec

    def instruction(self, i: int) -> str:
        return self.episodes[self.step_episode[i]]["instruction"]

    def task(self, i: int) -> str:
        return self.episodes[self.step_episode[i]]["task"]

    def step(self, i: int) -> dict:
        """Everything about global step `i` (0 <= i < len(ds))."""
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"step {i} out of range: the dataset has {len(self)} steps")
        ep = self.episodes[self.step_episode[i]]
        return {"image": np.asarray(self.images[i]), "action": np.asarray(self.actions[i], np.float32),
                "proprio": np.asarray(self.proprio[i], np.float32), "instruction": ep["instruction"],
                "task": ep["task"], "episode": int(self.step_episode[i]), "step": int(self.step_in_episode[i]),
                "reasoning": self.reasoning(i), "file_path": ep["file_path"], "demo_id": int(ep["demo_id"])}

    # -- whole dataset ---------------------------------------------------------------
    def action_chunks(self, chunk: int = 10) -> np.ndarray:
        """Raw f32[N, chunk, 7]: the actions of steps i..i+chunk-1 of the same episode; past the
        episode end the 6 relative dims are 0 and the gripper repeats the episode's last value."""
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        if chunk not in self._chunk_cache:
            self._chunk_cache[chunk] = chunk_actions(np.asarray(self.actions), self.episode_bounds, chunk)
        return self._chunk_cache[chunk]

    def texts(self) -> list[str]:
        """All distinct instructions, then every step's rendered reasoning string (for BPE training)."""
        out = list(dict.fromkeys(ep["instruction"] for ep in self.episodes))
        out.extend(schema.render(self.reasoning(i)) for i in np.flatnonzero(self.has_reasoning))
        return out

    def episode_of(self, file_path: str, demo_id: int) -> int:
        for e, ep in enumerate(self.episodes):
            if ep["file_path"] == file_path and int(ep["demo_id"]) == int(demo_id):
                return e
        raise KeyError(f"no episode with file_path={file_path!r}, demo_id={demo_id}")

    def __repr__(self) -> str:
        return (f"Dataset({self.path!r}, steps={len(self)}, episodes={self.num_episodes}, "
                f"image={self.image_shape}, with_reasoning={int(self.has_reasoning.sum())})")


def chunk_actions(actions: np.ndarray, episode_bounds: np.ndarray, chunk: int) -> np.ndarray:
    """f32[N, chunk, 7] action chunks (see `Dataset.action_chunks`)."""
    n = len(actions)
    lengths = episode_bounds[:, 1] - episode_bounds[:, 0]
    ep_end = np.repeat(episode_bounds[:, 1], lengths)  # per step: its episode's end
    idx = np.arange(n)[:, None] + np.arange(chunk)[None, :]
    valid = idx < ep_end[:, None]
    out = np.asarray(actions, np.float32)[np.minimum(idx, ep_end[:, None] - 1)]  # gripper repeats the last
    out[..., :6] = np.where(valid[..., None], out[..., :6], np.float32(0.0))
    return out


def open_dataset(path: str) -> Dataset:
    """Open a finalised dataset directory for reading (no tensorflow needed).

    A missing directory or info.json raises FileNotFoundError; anything else that makes the
    directory unreadable as a dataset (an interrupted writer, a damaged or missing file, arrays
    whose dtype or shape disagree with index.json, NaN actions or statistics, a reasoning.json
    not in the LIBERO layout) raises `DatasetError`, one line naming the directory, the file
    (and the place in it) and the problem (see the module docstring)."""
    try:
        return Dataset(path)
    except DatasetError:
        raise
    except FileNotFoundError as e:
        if not os.path.exists(os.path.join(path, "info.json")):
            raise  # no dataset there at all
        raise DatasetError(f"dataset {os.path.abspath(path)} is damaged: {e}") from e
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        raise DatasetError(f"dataset {os.path.abspath(path)} cannot be read: {e}") from e


def iter_episodes(ds: Dataset) -> Iterable[dict]:
    """Yield each episode as a dict of whole-episode arrays and metadata (for export/inspection)."""
    for e, ep in enumerate(ds.episodes):
        s, t = (int(v) for v in ds.episode_bounds[e])
        yield {"images": np.asarray(ds.images[s:t]), "actions": np.asarray(ds.actions[s:t], np.float32),
               "proprio": np.asarray(ds.proprio[s:t], np.float32), "instruction": ep["instruction"],
               "task": ep["task"], "file_path": ep["file_path"], "demo_id": int(ep["demo_id"]),
               "extra": ep.get("extra", {}), "reasoning": [ds.reasoning(i) for i in range(s, t)]}
