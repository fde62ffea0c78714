"""The checks a dataset directory passes when it is opened (`store.Dataset`), and the
statistics check that a run's copy of stats.json passes too (`runs.load_run`).

Every failure is one line naming the file (and the JSON path inside it) and what was expected;
nothing but the small arrays is read (the images' `.npy` headers only)."""

from __future__ import annotations

import json
import math
import os
import re
from typing import Any, Callable, Optional

import numpy as np

from ecot_jax.data import schema
from ecot_jax.errors import DatasetError

ACTION_DIM = 7  # the store format's action width: 6 relative motion dims + the gripper
PROPRIO_DIM = 8


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


_INT_KEY_RE = re.compile(r"-?[0-9]+\Z")
_STEP_KEY_RE = re.compile(r"[0-9]+\Z")
_STAT_LISTS = ("q01", "q99", "mean", "std", "min", "max")


def check_stats(stats: Any, fail: Callable[[str, str], Exception], index: Optional[dict] = None) -> None:
    """stats.json's structure (a dataset's, or the copy in a run's assets): 'action' and 'proprio'
    sections of q01/q99/mean/std/min/max lists of finite numbers and a boolean mask, q01 <= q99,
    a finite min_range >= 0; with `index` (index.json), counts that agree with it. `fail(where,
    problem)` makes the exception raised for the first problem."""
    if not isinstance(stats, dict):
        raise fail("stats.json", f"expected an object with 'action' and 'proprio' statistics, got "
                                 f"{schema.json_type(stats)}")
    for sec, dim in (("action", ACTION_DIM), ("proprio", PROPRIO_DIM)):
        where = f'stats.json["{sec}"]'
        s = stats.get(sec)
        if not isinstance(s, dict):
            raise fail(where, f"expected an object with {', '.join(_STAT_LISTS)} and mask, got {schema.json_type(s)}")
        for key in _STAT_LISTS + ("mask",):
            v = s.get(key)
            want = f"a list of {dim} {'booleans' if key == 'mask' else 'numbers'}"
            if key not in s:
                raise fail(f'{where}["{key}"]', f"missing; expected {want}")
            if not isinstance(v, list) or len(v) != dim:
                got = f"{len(v)} values" if isinstance(v, list) else f"{schema.json_type(v)} {v!r:.40}"
                raise fail(f'{where}["{key}"]', f"expected {want}, got {got}")
            for i, x in enumerate(v):
                ok = isinstance(x, bool) if key == "mask" else _is_number(x) and math.isfinite(x)
                if not ok:
                    raise fail(f'{where}["{key}"][{i}]',
                               f"is {x!r:.40}; expected {'a boolean' if key == 'mask' else 'a finite number'}")
        for i, (lo, hi) in enumerate(zip(s["q01"], s["q99"])):
            if lo > hi:
                raise fail(f'{where}["q01"][{i}]', f"is {lo} > q99 {hi}; expected q01 <= q99")
        if "min_range" in s and not (_is_number(s["min_range"]) and math.isfinite(s["min_range"])
                                     and s["min_range"] >= 0):
            raise fail(f'{where}["min_range"]', f"is {s['min_range']!r:.40}; expected a finite number >= 0")
    if index is not None:
        for key, ikey in (("num_transitions", "num_steps"), ("num_trajectories", "num_episodes")):
            if key in stats and stats[key] != index[ikey]:
                raise fail(f'stats.json["{key}"]', f"is {stats[key]!r:.40} but the dataset has {index[ikey]} "
                                                   f"(index.json): stats of another dataset?")


class DatasetChecker:
    """The checks `Dataset` makes when it opens a directory: each failure is a `DatasetError`
    of one line, "dataset DIR cannot be read: FILE: what is wrong; what was expected"."""

    def __init__(self, root: str):
        self.root = root

    def fail(self, where: str, problem: str) -> DatasetError:
        return DatasetError(f"dataset {self.root} cannot be read: {where}: {problem}")

    # -- files -----------------------------------------------------------------------------
    def json_file(self, rel: str) -> tuple[Any, bytes]:
        """(parsed JSON, its bytes) of DIR/rel."""
        path = os.path.join(self.root, rel)
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            raise self.fail(rel, "missing; every finished dataset has it (write the dataset again, or restore "
                                 "the file)") from None
        except OSError as e:
            raise self.fail(rel, f"cannot be read ({e.strerror or e})") from None
        try:
            return json.loads(raw), raw
        except json.JSONDecodeError as e:
            raise self.fail(rel, f"not valid JSON ({e.msg}: line {e.lineno} column {e.colno}); the file is "
                                 f"damaged or truncated") from None
        except UnicodeDecodeError as e:
            raise self.fail(rel, f"not valid JSON (not UTF-8 text: {e.reason} at byte {e.start})") from None
        except RecursionError:
            raise self.fail(rel, "not valid JSON (nested too deeply)") from None

    def array(self, rel: str, dtype, shape: tuple, desc: str, finite: Optional[int] = None) -> np.ndarray:
        """A read-only memory map of DIR/rel, after checking its .npy header (dtype, shape, the
        file holding all the data it promises); `finite` (the shard's first global step): every
        value must be finite (the whole array is read: only for the small arrays)."""
        path = os.path.join(self.root, rel)
        try:
            with open(path, "rb") as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    hshape, _fortran, hdtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    hshape, _fortran, hdtype = np.lib.format.read_array_header_2_0(f)
                else:
                    hshape = hdtype = None  # a newer header: np.load checks it below
                offset = f.tell()
                size = os.fstat(f.fileno()).st_size
        except FileNotFoundError:
            raise self.fail(rel, f"missing; expected {desc}") from None
        except (ValueError, OSError, EOFError) as e:
            raise self.fail(rel, f"not a .npy array ({e}); expected {desc}") from None
        if hdtype is not None:
            want = tuple(int(v) for v in shape)
            if hdtype.hasobject:
                raise self.fail(rel, f"holds Python objects ({hdtype}); expected {desc}")
            if hdtype != np.dtype(dtype):
                hint = ""
                if np.dtype(dtype) == np.uint8 and hdtype.kind == "f":
                    hint = ("; float images (e.g. in [0, 1]) are not accepted: store uint8 pixels, e.g. "
                            "(x * 255).round().astype(np.uint8)")
                raise self.fail(rel, f"holds {hdtype} values; expected {desc}{hint}")
            if tuple(hshape) != want:
                raise self.fail(rel, f"has shape {list(hshape)}; expected {list(want)} ({desc})")
            need = int(np.prod(hshape, dtype=np.int64)) * hdtype.itemsize
            if size - offset < need:
                raise self.fail(rel, f"is truncated: it holds {size - offset} bytes of data, its header "
                                     f"promises {need} ({hdtype}{list(hshape)})")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise self.fail(rel, f"not a readable .npy array ({e}); expected {desc}") from None
        if hdtype is None and (arr.dtype != np.dtype(dtype) or arr.shape != tuple(shape)):
            raise self.fail(rel, f"holds {arr.dtype}{list(arr.shape)}; expected {list(shape)} ({desc})")
        if finite is not None:
            ok = np.isfinite(arr).all(axis=tuple(range(1, arr.ndim)))
            if not ok.all():
                r = int(np.argmin(ok))
                values = ", ".join(f"{v:.4g}" for v in np.asarray(arr[r], np.float64).ravel())
                raise self.fail(rel, f"row {r} (step {finite + r} of the dataset) holds NaN or inf ([{values}]); "
                                     f"{int((~ok).sum())} of its {len(ok)} rows do; expected finite values")
        return arr

    # -- metadata --------------------------------------------------------------------------
    def _need_int(self, where: str, v: Any, minimum: int = 0) -> int:
        if not is_int(v) or v < minimum:
            raise self.fail(where, f"expected an integer >= {minimum}, got {schema.json_type(v)} {v!r:.60}")
        return v

    def index(self, index: Any) -> list[dict]:
        """The shard list of index.json (each with step_start), checked."""
        if not isinstance(index, dict):
            raise self.fail("index.json", f"expected an object, got {schema.json_type(index)}")
        for k in ("image_shape", "shards", "num_steps", "num_episodes"):
            if k not in index:
                raise self.fail("index.json", f"has no {k!r}; it has {', '.join(map(str, index)) or 'nothing'}")
        shape = index["image_shape"]
        if not (isinstance(shape, list) and len(shape) == 3 and all(is_int(v) and v > 0 for v in shape)
                and shape[2] == 3):
            raise self.fail('index.json["image_shape"]', f"expected [H, W, 3] of positive integers, got {shape!r:.60}")
        shards = index["shards"]
        if not isinstance(shards, list) or not shards:
            raise self.fail('index.json["shards"]', f"expected a non-empty list of shards, got {shards!r:.60}")
        steps = episodes = 0
        out = []
        for k, s in enumerate(shards):
            where = f'index.json["shards"][{k}]'
            if not isinstance(s, dict):
                raise self.fail(where, f"expected an object, got {schema.json_type(s)}")
            if s.get("name") != f"{k:05d}":
                raise self.fail(f'{where}["name"]', f"expected {f'{k:05d}'!r} (shards are numbered 00000.. in "
                                                    f"order), got {s.get('name')!r:.60}")
            n = self._need_int(f'{where}["steps"]', s.get("steps"), 1)
            e = self._need_int(f'{where}["episodes"]', s.get("episodes"), 1)
            for key, want in (("step_start", steps), ("episode_start", episodes)):
                if key in s and s[key] != want:
                    raise self.fail(f'{where}["{key}"]', f"is {s[key]!r:.60}; the shards before it hold {want}")
            out.append({"name": s["name"], "steps": n, "episodes": e, "step_start": steps})
            steps += n
            episodes += e
        for key, total in (("num_steps", steps), ("num_episodes", episodes)):
            if index[key] != total:
                raise self.fail(f'index.json["{key}"]', f"is {index[key]!r:.60} but its shards hold {total}")
        return out

    def info_matches(self, info: dict, index: dict) -> None:
        want = {"num_steps": index["num_steps"], "num_episodes": index["num_episodes"],
                "num_shards": len(index["shards"]), "image_size": list(index["image_shape"][:2])}
        for key, v in want.items():
            if key in info and info[key] != v:
                raise self.fail(f'info.json["{key}"]', f"is {info[key]!r:.60} but index.json says {v!r}")

    def stats(self, stats: Any, index: dict) -> None:
        check_stats(stats, self.fail, index)

    def episodes(self, rel: str, meta: Any, shard: dict, keys: set) -> list[dict]:
        """The episode dicts of one shard's episodes.json, checked against index.json."""
        if not isinstance(meta, dict) or not isinstance(meta.get("episodes"), list):
            raise self.fail(rel, f"expected an object with a list 'episodes', got {schema.json_type(meta)}")
        eps = meta["episodes"]
        if len(eps) != shard["episodes"]:
            raise self.fail(rel, f"holds {len(eps)} episodes, index.json says {shard['episodes']}")
        total = 0
        for j, ep in enumerate(eps):
            where = f'{rel}["episodes"][{j}]'
            if not isinstance(ep, dict):
                raise self.fail(where, f"expected an object, got {schema.json_type(ep)}")
            for key in ("file_path", "task", "instruction"):
                if not isinstance(ep.get(key), str):
                    raise self.fail(f'{where}["{key}"]', f"expected a string, got {schema.json_type(ep.get(key))}")
            if not is_int(ep.get("demo_id")):
                raise self.fail(f'{where}["demo_id"]', f"expected an integer, got {schema.json_type(ep.get('demo_id'))}")
            total += self._need_int(f'{where}["length"]', ep.get("length"), 1)
            if not isinstance(ep.setdefault("extra", {}), dict):
                raise self.fail(f'{where}["extra"]', f"expected an object, got {schema.json_type(ep['extra'])}")
            key = (ep["file_path"], ep["demo_id"])
            if key in keys:
                raise self.fail(where, f"a second episode with file_path={key[0]!r}, demo_id={key[1]}; reasoning.json "
                                       f"is keyed by them, so they must be unique")
            keys.add(key)
        if total != shard["steps"]:
            raise self.fail(rel, f"its episodes' lengths sum to {total} steps, the shard holds {shard['steps']} "
                                 f"(index.json)")
        if "num_steps" in meta and meta["num_steps"] != shard["steps"]:
            raise self.fail(f'{rel}["num_steps"]', f"is {meta['num_steps']!r:.40}, index.json says {shard['steps']}")
        return eps

    def reasoning(self, table: Any) -> None:
        """reasoning.json's whole structure {file_path: {demo_id: {step: record}}}, every record
        one that `reasoning_from_json` accepts."""
        if not isinstance(table, dict):
            raise self.fail("reasoning.json", f"expected an object mapping file paths to demos, got "
                                              f"{schema.json_type(table)}")

        def at(*keys: str) -> str:  # built only for a message
            return "reasoning.json" + "".join(f"[{json.dumps(k, ensure_ascii=False)}]" for k in keys)

        for fp, demos in table.items():
            if not isinstance(demos, dict):
                raise self.fail(at(fp), f"expected an object mapping demo ids to steps, got {schema.json_type(demos)}")
            for demo, steps in demos.items():
                if not _INT_KEY_RE.match(demo):
                    raise self.fail(at(fp, demo), f"demo id {demo!r:.40} is not an integer; expected keys like \"0\"")
                if not isinstance(steps, dict):
                    raise self.fail(at(fp, demo), f"expected an object mapping step numbers to reasoning records, "
                                                  f"got {schema.json_type(steps)}")
                for step, rec in steps.items():
                    if not _STEP_KEY_RE.match(step):
                        raise self.fail(at(fp, demo, step), f"step {step!r:.40} is not a step number; expected keys "
                                                            f"like \"0\", \"1\"")
                    try:
                        schema.check_libero_json(rec)
                    except schema.FieldError as e:
                        raise self.fail(at(fp, demo, step) + e.field, e.problem) from None
