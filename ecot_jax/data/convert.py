"""RLDS (TFDS) import and export for the dataset store, joined with ECoT annotation files.

    python -m ecot_jax.data.convert --from-rlds TFDS_DIR [--reasoning FILE.json] --out DIR
    python -m ecot_jax.data.convert --to-rlds DIR --out TFDS_DIR

Import reads an RLDS dataset with `tfds.builder_from_directory`: LIBERO's step fields
(`observation/image`, `observation/state` (8), `action` (7), `language_instruction`,
`is_first`/`is_last`, `episode_metadata/file_path` and optional `demo_id`) or Bridge's
(`observation/image_0`, `observation/state` (7, padded with a 0 to 8), `episode_id`). An
ECoT annotation file in the Bridge layout (`{file_path: {episode_id: {"reasoning", "features",
"metadata"}}}`) or the LIBERO layout (`{file_path: {demo_id: {step: {...}}}}`) is detected
automatically and joined on (file path, episode/demo id, step); the file path falls back to
its base name when the full path does not match. Steps without an entry keep no reasoning.

Export writes the store with TFDS itself (`tfds.dataset_builders.store_as_tfds_dataset`) in
the LIBERO field layout plus a `reasoning` step field (the rendered ECoT string, "" when
none) and `episode_metadata/{file_path, demo_id, task, extra}`, so export -> import gives
back every field. tensorflow is imported only inside these functions (the `rlds` extra).
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import replace
from typing import Any, Iterator, Optional

import numpy as np

from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.data import schema
from ecot_jax.data.store import PROPRIO_DIM, DatasetWriter, iter_episodes, open_dataset
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_dir

log = logging.getLogger(__name__)

EXPORT_NAME = "ecot_jax_dataset"
EXPORT_VERSION = "1.0.0"
IMAGE_KEYS = ("image", "image_0", "agentview_rgb", "rgb")
STATE_KEYS = ("state", "proprio")


def _tf():
    """(tensorflow, tensorflow_datasets), imported lazily; a UserError when missing."""
    try:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # only decoding here; silences its banner
        import tensorflow as tf
        import tensorflow_datasets as tfds
    except ImportError as e:
        raise UserError(f"RLDS import/export needs tensorflow ({e}): pip install 'ecot_jax[rlds]'") from None
    tfds.disable_progress_bar()
    try:  # keep TF off the accelerator and modest on threads; it only decodes here
        tf.config.set_visible_devices([], "GPU")
    except (RuntimeError, ValueError):
        pass
    return tf, tfds


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray) and v.ndim == 0:
        return _text(v.item())
    return str(v)


# --------------------------------------------------------------------------------------
# Annotation files
# --------------------------------------------------------------------------------------


def detect_layout(ann: dict) -> str:
    """'bridge' or 'libero' for an ECoT annotation dict (see the module docstring)."""
    if not isinstance(ann, dict) or not ann:
        raise UserError("the reasoning file must hold a non-empty JSON object keyed by file path")
    for fp, eps in ann.items():
        if not isinstance(eps, dict):
            raise UserError(f"reasoning file: entry {fp!r} must map episode/demo ids to episodes, got "
                            f"{type(eps).__name__}")
        for ep in eps.values():
            if not isinstance(ep, dict) or not ep:
                continue
            if {"reasoning", "features", "metadata"} & set(ep):
                return "bridge"
            first = next(iter(ep.values()))
            if all(str(k).lstrip("-").isdigit() for k in ep) and isinstance(first, dict) and (
                    {"plan", "subtask", "movement", "subtask_reasoning"} & set(first)):
                return "libero"
            raise UserError(f"reasoning file: cannot tell the layout from episode {fp!r}: its keys are "
                            f"{sorted(ep)[:6]}; expected Bridge ('reasoning', 'features', 'metadata') or "
                            f"LIBERO (step numbers -> {{'plan', 'subtask', ...}})")
    raise UserError("the reasoning file holds no episodes")


class AnnotationIndex:
    """Per-episode reasoning lookup over a Bridge- or LIBERO-layout annotation dict."""

    def __init__(self, ann: dict, layout: Optional[str] = None):
        self.ann = ann
        self.layout = layout or detect_layout(ann)
        by_base: dict[str, list[str]] = {}
        for fp in ann:
            by_base.setdefault(os.path.basename(str(fp)), []).append(fp)
        self._by_base = {b: v[0] for b, v in by_base.items() if len(v) == 1}
        self.matched_episodes = 0
        self.invalid_entries = 0
        self.clipped_boxes = 0

    def _episode(self, file_path: str, ep_key: str) -> Optional[dict]:
        eps = self.ann.get(file_path)
        if eps is None:
            base = self._by_base.get(os.path.basename(file_path))
            eps = self.ann.get(base) if base is not None else None
        if eps is None:
            return None
        return eps.get(ep_key)

    def records(self, file_path: str, ep_key: str, length: int, hw: tuple[int, int]) -> list:
        """One ReasoningRecord or None per step of the episode."""
        out: list = [None] * length
        entry = self._episode(file_path, ep_key)
        if not entry:
            return out
        if self.layout == "bridge":
            steps = entry.get("reasoning") or {}
            features = entry.get("features") or {}
        else:
            steps, features = entry, None
        found = False
        for k, v in steps.items():
            try:
                t = int(k)
            except (TypeError, ValueError):
                self.invalid_entries += 1
                continue
            if not 0 <= t < length:
                self.invalid_entries += 1
                continue
            try:
                rec = (schema.from_bridge_json(v, features, t) if self.layout == "bridge"
                       else schema.from_libero_json(v))
            except (ValueError, TypeError, KeyError) as e:
                self.invalid_entries += 1
                if self.invalid_entries <= 3:
                    log.warning("skipping reasoning of %s episode %s step %s: %s", file_path, ep_key, k, e)
                continue
            out[t] = self._clip(rec, hw)
            found = True
        self.matched_episodes += found
        return out

    def _clip(self, rec, hw):
        h, w = hw
        boxes, changed = [], False
        for name, (x1, y1, x2, y2) in rec.bboxes:
            nb = (min(max(x1, 0), w), min(max(y1, 0), h), min(max(x2, 0), w), min(max(y2, 0), h))
            nb = (min(nb[0], nb[2]), min(nb[1], nb[3]), max(nb[0], nb[2]), max(nb[1], nb[3]))
            changed |= nb != (x1, y1, x2, y2)
            boxes.append((name, nb))
        if changed:
            self.clipped_boxes += 1
            rec = replace(rec, bboxes=tuple(boxes))
        return rec


def load_annotations(path: str) -> AnnotationIndex:
    try:
        with open(path) as f:
            ann = json.load(f)
    except FileNotFoundError:
        raise UserError(f"reasoning file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise UserError(f"reasoning file {path} is not valid JSON: {e}") from None
    idx = AnnotationIndex(ann)
    log.info("reasoning file %s: %s layout, %d file paths", path, idx.layout, len(ann))
    return idx


# --------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------


def find_tfds_dir(path: str) -> str:
    """The folder holding dataset_info.json: `path` itself or the single one below it."""
    if not os.path.isdir(path):
        raise UserError(f"RLDS directory not found: {path}")
    if os.path.exists(os.path.join(path, "dataset_info.json")):
        return path
    found = []
    for root, dirs, files in os.walk(path):
        if root[len(path):].count(os.sep) > 3:
            dirs[:] = []
            continue
        if "dataset_info.json" in files:
            found.append(root)
    if not found:
        raise UserError(f"no TFDS dataset (dataset_info.json) in {path} or the 3 levels below it")
    if len(found) > 1:
        raise UserError(f"{path} holds several TFDS datasets; pass one of: {', '.join(sorted(found))}")
    return found[0]


def _pick(d: dict, keys, what: str, where: str):
    for k in keys:
        if k in d:
            return k
    raise UserError(f"{where}: no {what} field; looked for {', '.join(keys)}, found {', '.join(sorted(d))}")


def iter_rlds_episodes(tfds_dir: str, split: Optional[str] = None) -> Iterator[dict]:
    """Yield each RLDS episode as numpy: steps (nested dict of [T, ...] arrays) and metadata."""
    d = find_tfds_dir(tfds_dir)
    tf, tfds = _tf()
    try:
        builder = tfds.builder_from_directory(d)
    except Exception as e:  # noqa: BLE001 - TFDS raises many types for a bad folder
        raise UserError(f"cannot read the TFDS dataset in {d}: {e}") from None
    splits = [split] if split else sorted(builder.info.splits.keys(), key=lambda s: (s != "train", s))
    for s in splits:
        if s not in builder.info.splits:
            raise UserError(f"split {s!r} not in {d}; it has {', '.join(builder.info.splits.keys())}")
        for ep in builder.as_dataset(split=s, shuffle_files=False):
            # batch the nested steps dataset (a modest batch size: tf.data reserves it up front)
            parts = [tf.nest.map_structure(lambda t: t.numpy(), b) for b in ep["steps"].batch(1024)]
            if not parts:
                continue
            steps = parts[0] if len(parts) == 1 else tf.nest.map_structure(
                lambda *xs: np.concatenate(xs), *parts)
            yield {"steps": steps,
                   "meta": tf.nest.map_structure(lambda t: t.numpy(), dict(ep.get("episode_metadata", {}))),
                   "split": s}


def _task_name(file_path: str, instruction: str) -> str:
    if not file_path:
        return instruction
    stem = os.path.splitext(os.path.basename(file_path))[0]
    return stem[:-5] if stem.endswith("_demo") else stem


def import_rlds(tfds_dir: str, out: str, reasoning_file: Optional[str] = None, split: Optional[str] = None,
                overwrite: bool = False, max_episodes: Optional[int] = None, shard_mb: float = 256.0) -> dict:
    """Import an RLDS dataset (and optionally an ECoT annotation file) into a store at `out`.
    Returns a summary dict (also stored as info.json's `import`)."""
    _check_apart(tfds_dir, out)
    ann = load_annotations(reasoning_file) if reasoning_file else None
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"--out {out} is a file; give a directory for the dataset")
    if os.path.isdir(out) and os.listdir(out) and not overwrite:
        raise UserError(f"output directory {out} is not empty; choose another --out or pass --overwrite")
    writer = None
    counts: dict[str, int] = {}
    n_ep = n_steps = n_reason = 0
    proprio_dims = set()
    warned_order = False
    n_bad_field = n_first_dropped = 0
    first_file_path = None
    for e, ep in enumerate(iter_rlds_episodes(tfds_dir, split)):
        if max_episodes is not None and e >= max_episodes:
            break
        steps, meta = ep["steps"], ep["meta"]
        where = f"{tfds_dir} episode {e}"
        obs = steps.get("observation", {})
        image_key = _pick(obs, IMAGE_KEYS, "observation image", where)
        images = np.asarray(obs[image_key])
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise UserError(f"{where}: the image must be uint8[T, H, W, 3], got {images.dtype}{list(images.shape)}")
        t = len(images)
        actions = np.asarray(steps["action"], np.float32).reshape(t, -1)
        if actions.shape[1] != 7:
            raise UserError(f"{where}: actions must have 7 dims (LIBERO convention), got {actions.shape[1]}")
        skey = next((k for k in STATE_KEYS if k in obs), None)
        state = np.asarray(obs[skey], np.float32).reshape(t, -1) if skey else np.zeros((t, 0), np.float32)
        proprio_dims.add(state.shape[1])
        if state.shape[1] > PROPRIO_DIM:
            raise UserError(f"{where}: observation/{skey} has {state.shape[1]} dims; at most {PROPRIO_DIM} supported")
        proprio = np.zeros((t, PROPRIO_DIM), np.float32)
        proprio[:, :state.shape[1]] = state
        lang = steps.get("language_instruction")
        instruction = _text(lang[0]) if lang is not None and len(lang) else _text(meta.get("language_instruction", ""))
        file_path = _text(meta.get("file_path", ""))
        first_file_path = file_path if first_file_path is None else first_file_path
        raw_id = meta.get("demo_id", meta.get("episode_id"))
        occurrence = counts.get(file_path, 0)
        counts[file_path] = occurrence + 1
        if raw_id is None:
            # no demo_id/episode_id field (e.g. libero_90_no_noops): number the episodes of each
            # file in dataset order; joins with an annotation file are only as good as that order
            if ann is not None and not warned_order:
                log.warning("%s has no episode_metadata/demo_id or episode_id: joining reasoning by the "
                            "order of episodes within each file_path", tfds_dir)
                warned_order = True
            ep_key, demo_id = str(occurrence), occurrence
        else:
            ep_key = _text(raw_id)
            demo_id = int(ep_key) if ep_key.lstrip("-").isdigit() else occurrence
        bridge = image_key == "image_0"  # bridge_orig's camera: its episodes have no task names
        if "task" in meta:
            task = _text(meta["task"])
        else:
            task = instruction if bridge else _task_name(file_path, instruction)
        extra = json.loads(_text(meta["extra"])) if "extra" in meta and _text(meta["extra"]) else {}
        hw = images.shape[1:3]
        if ann is not None:
            records = ann.records(file_path, ep_key, t, hw)
        elif "reasoning" in steps:
            records = []
            for i, r in enumerate(steps["reasoning"]):
                text = _text(r)
                try:
                    records.append(schema.parse_any(text) if text else None)
                except ValueError as err:  # like an annotation file's bad entry: that step has none
                    if n_bad_field < 5:
                        log.warning("%s (file_path=%r, id=%s) step %d: skipping its reasoning field: %s",
                                    where, file_path, ep_key, i, err)
                    n_bad_field += 1
                    records.append(None)
        else:
            records = [None] * t
        if bridge and t > 1 and not np.any(actions[0]):
            # Bridge's reference loader drops step 0 (an all-zero action); reasoning stays
            # aligned with the steps it was annotated for
            images, actions, proprio, records = images[1:], actions[1:], proprio[1:], records[1:]
            t -= 1
            n_first_dropped += 1
        if writer is None:
            writer = DatasetWriter(out, image_size=hw, overwrite=overwrite, shard_mb=shard_mb)
        try:
            writer.add_episode(images, actions, proprio, instruction, task, records, file_path=file_path,
                               demo_id=demo_id, extra=extra)
        except (ValueError, TypeError) as err:
            raise UserError(f"{where} (file_path={file_path!r}, id={ep_key}): {err}") from None
        n_ep += 1
        n_steps += t
        n_reason += sum(r is not None for r in records)
    if writer is None:
        raise UserError(f"{tfds_dir} holds no episodes")
    summary = {"source": os.path.abspath(tfds_dir), "episodes": n_ep, "steps": n_steps,
               "steps_with_reasoning": n_reason, "proprio_dims": sorted(proprio_dims),
               "invalid_reasoning_fields": n_bad_field, "bridge_zero_first_steps_dropped": n_first_dropped}
    if ann is not None:
        summary.update(reasoning_file=os.path.abspath(reasoning_file), reasoning_layout=ann.layout,
                       episodes_with_reasoning=ann.matched_episodes, invalid_reasoning_entries=ann.invalid_entries,
                       records_with_clipped_boxes=ann.clipped_boxes)
    if ann is not None and ann.matched_episodes == 0:
        keys = list(ann.ann)[:2]
        log.warning("the reasoning file %s annotated none of the %d episodes: its keys (e.g. %s) match no "
                    "episode's file_path (e.g. %r) or base name, or their step entries are invalid (%d); "
                    "reasoning recipes will refuse this dataset", reasoning_file, n_ep,
                    ", ".join(repr(k) for k in keys), first_file_path, ann.invalid_entries)
    writer.set_info("import", summary)
    writer.close()
    log.info("imported %d episodes, %d steps (%d with reasoning) into %s", n_ep, n_steps, n_reason, out)
    return summary


# --------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------


def rlds_features(image_shape: tuple[int, int, int]):
    """The TFDS feature spec of an exported dataset (LIBERO fields + reasoning + metadata)."""
    _, tfds = _tf()
    f = tfds.features
    return f.FeaturesDict({
        "steps": f.Dataset({
            "observation": f.FeaturesDict({
                "image": f.Image(shape=tuple(image_shape), dtype=np.uint8, encoding_format="png"),
                "state": f.Tensor(shape=(PROPRIO_DIM,), dtype=np.float32),
            }),
            "action": f.Tensor(shape=(7,), dtype=np.float32),
            "language_instruction": f.Text(),
            "reasoning": f.Text(),
            "reward": f.Scalar(dtype=np.float32),
            "discount": f.Scalar(dtype=np.float32),
            "is_first": f.Scalar(dtype=np.bool_),
            "is_last": f.Scalar(dtype=np.bool_),
            "is_terminal": f.Scalar(dtype=np.bool_),
        }),
        "episode_metadata": f.FeaturesDict({
            "file_path": f.Text(),
            "demo_id": f.Scalar(dtype=np.int64),
            "task": f.Text(),
            "extra": f.Text(),
        }),
    })


def _rlds_examples(ds) -> Iterator[tuple[str, dict]]:
    for e, ep in enumerate(iter_episodes(ds)):
        t = len(ep["actions"])
        last = np.arange(t) == t - 1
        steps = [{"observation": {"image": ep["images"][i], "state": ep["proprio"][i]},
                  "action": ep["actions"][i], "language_instruction": ep["instruction"],
                  "reasoning": schema.render(ep["reasoning"][i]) if ep["reasoning"][i] is not None else "",
                  "reward": np.float32(last[i]), "discount": np.float32(1.0), "is_first": bool(i == 0),
                  "is_last": bool(last[i]), "is_terminal": bool(last[i])} for i in range(t)]
        yield f"{e:06d}", {"steps": steps, "episode_metadata": {
            "file_path": ep["file_path"], "demo_id": int(ep["demo_id"]), "task": ep["task"],
            "extra": json.dumps(ep["extra"], sort_keys=True)}}


def _check_apart(src: str, out: str) -> None:
    """Refuse an output that is the input, holds it or lies inside it: writing it (and
    --overwrite's removal) would destroy the data being read."""
    a, b = os.path.realpath(src), os.path.realpath(out)
    if a == b or a.startswith(b + os.sep) or b.startswith(a + os.sep):
        raise UserError(f"--out {out} overlaps the input {src}; write the output somewhere else")


_TFDS_NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")


def check_export_name(name: str) -> str:
    """`name` if it is a valid TFDS dataset name (a letter, then letters, digits and '_'; the
    name TFDS itself accepts, restricted to ASCII), else a UserError. The name becomes a folder
    under --out, so this also keeps the export inside --out: no '/', '..', absolute paths or
    spaces."""
    if not isinstance(name, str) or not _TFDS_NAME_RE.match(name):
        raise UserError(f"--name {name!r} is not a valid dataset name: it becomes the folder --out/NAME and the "
                        f"TFDS name, so use a letter then letters, digits or '_' (e.g. {EXPORT_NAME}); no path "
                        f"separators, '..', spaces or other characters")
    return name


def export_rlds(store_dir: str, out: str, name: str = EXPORT_NAME, overwrite: bool = False) -> str:
    """Write the store at `store_dir` as a TFDS/RLDS dataset under `out`; returns the folder that
    `tfds.builder_from_directory` opens (`out/NAME/1.0.0`; `name`: see `check_export_name`).
    Written to a temporary folder first."""
    check_export_name(name)
    try:
        ds = open_dataset(store_dir)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from None
    _check_apart(store_dir, out)
    _, tfds = _tf()
    out = os.path.abspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"--out {out} is a file; give a directory for the RLDS dataset")
    if os.path.exists(out) and os.listdir(out):
        if not overwrite:
            raise UserError(f"output {out} exists and is not empty; choose another --out or pass --overwrite")
    with atomic_dir(out) as tmp:  # an existing --out (with --overwrite) is replaced whole
        tfds.dataset_builders.store_as_tfds_dataset(
            name=name, version=EXPORT_VERSION, features=rlds_features(ds.image_shape),
            split_datasets={"train": _rlds_examples(ds)}, data_dir=tmp,
            description=f"ecot_jax dataset exported from {ds.path}", disable_shuffling=True)
    final = os.path.join(out, name, EXPORT_VERSION)
    log.info("exported %d episodes (%d steps) to %s", ds.num_episodes, len(ds), final)
    return final


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = make_parser("python -m ecot_jax.data.convert",
                    "Import an RLDS dataset (+ ECoT reasoning file) into the store, or export the store as RLDS.")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--from-rlds", metavar="TFDS_DIR", help="import this RLDS/TFDS dataset folder into --out")
    g.add_argument("--to-rlds", metavar="DIR", help="export this store dataset as RLDS into --out")
    p.add_argument("--reasoning", metavar="FILE.json", help="ECoT annotation file (Bridge or LIBERO layout) to join")
    p.add_argument("--split", default=None, help="RLDS split to import (default: all)")
    p.add_argument("--max-episodes", type=int, default=None, help="import only the first N episodes")
    p.add_argument("--name", default=EXPORT_NAME,
                   help="TFDS dataset name for --to-rlds (a letter, then letters, digits or '_'): written to OUT/NAME")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    args = p.parse_args(argv)
    resolve_config(args, echo=False)  # validates --config/--set like every tool
    if not args.out:
        raise UserError("--out DIR is required")
    if args.to_rlds:
        if args.reasoning:
            raise UserError("--reasoning only applies to --from-rlds (an exported store carries its reasoning)")
        check_export_name(args.name)  # before anything is read or written
        path = export_rlds(args.to_rlds, args.out, name=args.name, overwrite=args.overwrite)
        print(path)
    else:
        if args.max_episodes is not None and args.max_episodes < 1:
            raise UserError(f"--max-episodes must be >= 1, got {args.max_episodes}")
        summary = import_rlds(args.from_rlds, args.out, reasoning_file=args.reasoning, split=args.split,
                              overwrite=args.overwrite, max_episodes=args.max_episodes)
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
