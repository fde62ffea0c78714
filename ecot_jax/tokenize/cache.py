"""The tokenizers of a dataset, fitted once and cached beside it: the text BPE, the action
tokenizer (the residual VQ, or the bins) and every step's action tokens.

    toks = prepare_tokenizers(cfg, ds, data_dir, out_dir)   # Tokenizers(text, action, action_codes, ...)
    text_dir, vq_dir = tokenizer_cache_paths(cfg, DATA/tokenizers, ds)

The cache (DATA/tokenizers, or OUT/tokenizers when the dataset's directory is read-only) is
keyed by the tokenizer settings and by the content they are fitted on (`ds.fingerprint()`:
the BPE by the instructions and reasoning.json, the VQ and its codes by the actions, episode
bounds and stats.json), so runs with the same settings on the same data share it, and a
dataset rewritten at the same path (regenerated, re-imported, its reasoning.json replaced)
gets tokenizers fitted on its new content, never stale codes; runs that start
together on one dataset (a sweep's parallel runs) take a file lock: the first fits, the others
load what it wrote. In a multi-process job every process takes part (orbax saves are
collective) and barriers order the steps.
"""

from __future__ import annotations

import dataclasses
import fcntl
import logging
import os
import shutil
from typing import Any

import jax
import numpy as np

from ecot_jax.config import Config, short_hash
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_dir, atomic_save_npy, atomic_write_json, replace_dir
from ecot_jax.parallel import barrier
from ecot_jax.tokenize.bins import BinTokenizer, normalize
from ecot_jax.tokenize.text import TextTokenizer, text_tokenizer_from_config
from ecot_jax.tokenize.vq import (VQTokenizer, format_gripper_accuracy, format_level0, gripper_dim_from_stats,
                                  successor_mask)

log = logging.getLogger("ecot_jax.tokenize.cache")


def _writable_dir(preferred: str, fallback: str) -> str:
    try:
        os.makedirs(preferred, exist_ok=True)
        probe = os.path.join(preferred, f".probe{os.getpid()}")
        open(probe, "w").close()
        os.remove(probe)
        return preferred
    except OSError:
        os.makedirs(fallback, exist_ok=True)
        return fallback


def tokenizer_cache_paths(cfg: Config, cache: str, ds) -> tuple[str, str]:
    """(text tokenizer dir, VQ dir or '') that `cfg` trains with on dataset `ds`, cached under
    `cache` (DATA/tokenizers): keyed by the tokenizer settings and by the content each is fitted
    on (`ds.fingerprint(text=True)` for the BPE, `ds.fingerprint()` for the VQ), so runs with
    the same settings on the same data share them and a changed dataset gets its own. A user's
    `tokenizer.text_path` / `tokenizer.vq_path` is used as it is."""
    tc = cfg.tokenizer
    codes = tc.vq_codes if tc.action == "vq" else tc.bins
    text_dir = tc.text_path or os.path.join(cache, f"text-v{tc.text_vocab}-c{codes}-d{ds.fingerprint(text=True)[:12]}")
    if tc.action != "vq":
        return text_dir, ""
    vq_keys = {k: v for k, v in dataclasses.asdict(tc).items() if k.startswith("vq_") and k != "vq_path"}
    return text_dir, tc.vq_path or os.path.join(cache, f"vq-{short_hash([vq_keys, cfg.data.chunk, ds.fingerprint()])}")


def action_codes_path(cfg: Config, cache: str, action_dir: str, ds) -> str:
    """Where the dataset's per-step VQ codes are cached: inside the VQ dir when the VQ was
    fitted on this dataset (that dir is keyed by the dataset's content), else, for a user's
    `tokenizer.vq_path`, in the dataset's cache keyed by that tokenizer (its config and its
    files' sizes and times) and by the dataset's content (`ds.fingerprint()`), so that one VQ
    shared by several datasets keeps each dataset's codes apart, a changed dataset gets new
    codes, and nothing is written into the user's directory."""
    if not cfg.tokenizer.vq_path:
        return os.path.join(action_dir, "action_codes.npy")
    src = os.path.abspath(cfg.tokenizer.vq_path)
    stamp = []
    for root, _dirs, files in os.walk(src):
        for f in sorted(files):
            st = os.stat(os.path.join(root, f))
            stamp.append([os.path.relpath(os.path.join(root, f), src), st.st_size, st.st_mtime_ns])
    return os.path.join(cache, f"codes-{short_hash([src, sorted(stamp), cfg.data.chunk, ds.fingerprint()])}.npy")


@dataclasses.dataclass
class Tokenizers:
    text: Any  # TextTokenizer
    action: Any  # VQTokenizer or BinTokenizer
    action_codes: np.ndarray  # int32[N, 7]: each step's action tokens
    text_dir: str
    action_dir: str


def prepare_tokenizers(cfg: Config, ds, data_dir: str, out_dir: str) -> Tokenizers:
    """Load or fit the text BPE and the action tokenizer; precompute every step's 7 action codes.

    Fitted tokenizers are cached in DATA_DIR/tokenizers (or OUT/tokenizers when the dataset
    directory is read-only), keyed by their settings and the dataset's content
    (`tokenizer_cache_paths`), so runs on one dataset share them.
    Independent runs that start together on one dataset (a sweep's parallel runs) take a file
    lock on the cache: the first fits, the others wait and load what it wrote.
    """
    cache = _writable_dir(os.path.join(data_dir, "tokenizers"), os.path.join(out_dir, "tokenizers"))
    if jax.process_count() > 1:  # one job: its processes coordinate with barriers instead
        return _prepare_tokenizers(cfg, ds, cache)
    with open(os.path.join(cache, ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return _prepare_tokenizers(cfg, ds, cache)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _prepare_tokenizers(cfg: Config, ds, cache: str) -> Tokenizers:
    tc = cfg.tokenizer
    first = jax.process_index() == 0

    # -- text ------------------------------------------------------------------------------
    text_dir, action_dir = tokenizer_cache_paths(cfg, cache, ds)
    if tc.text_path:
        try:  # a user's tokenizer.json gets exactly the action codes this config needs
            text = text_tokenizer_from_config(tc)
        except (FileNotFoundError, ValueError) as e:
            raise UserError(f"tokenizer.text_path={tc.text_path}: {e}") from None
    else:
        if not os.path.exists(os.path.join(text_dir, "tokenizer.json")) and first:
            log.info("fitting the text BPE (vocab %d) on the dataset's instructions and reasoning", tc.text_vocab)
            num_codes = tc.vq_codes if tc.action == "vq" else tc.bins
            tok = TextTokenizer.train(ds.texts(), vocab_size=tc.text_vocab, num_action_codes=num_codes)
            with atomic_dir(text_dir, keep_existing=True) as tmp:
                tok.save(tmp)
        barrier("text-tokenizer")
        text = TextTokenizer.load(text_dir)

    # -- actions ---------------------------------------------------------------------------
    if tc.action == "vq":
        codes_file = action_codes_path(cfg, cache, action_dir, ds)
        if not os.path.exists(codes_file):
            # Every process takes part: orbax saves are collective in multi-process runs, and the
            # fit is deterministic, so all processes hold the same VQ.
            chunks = normalize(ds.action_chunks(chunk=cfg.data.chunk), ds.stats)
            if os.path.exists(os.path.join(action_dir, "vq_config.json")) or tc.vq_path:
                vq = VQTokenizer.load(action_dir)
            else:
                log.info("fitting the residual VQ action tokenizer on %d chunks (%d steps)", len(chunks), tc.vq_steps)
                vq, metrics = VQTokenizer.fit(chunks, tc, progress=first, gripper_dim=gripper_dim_from_stats(ds.stats),
                                              successor=successor_mask(ds.step_episode))
                # the processes of a multi-process job save collectively: under one agreed name
                tmp = action_dir + f".tmp{os.getpid()}" if jax.process_count() == 1 else action_dir + ".tmp"
                if first:
                    shutil.rmtree(tmp, ignore_errors=True)
                barrier("vq-tmp")
                vq.save(tmp)
                if first:
                    atomic_write_json(os.path.join(tmp, "metrics.json"), metrics, indent=1)
                    replace_dir(tmp, action_dir)
                log.info("VQ held-out l1 %.4f, gripper sign accuracy %s; %s", metrics.get("l1", float("nan")),
                         format_gripper_accuracy(metrics), format_level0(metrics))
                barrier("vq-saved")
            codes = dataset_action_codes(vq, "vq", ds, ds.stats, cfg.data.chunk)
            if first:
                atomic_save_npy(codes_file, codes)
        barrier("vq-tokenizer")
        action = VQTokenizer.load(action_dir)
        action_codes = np.load(codes_file)
    elif tc.action == "bins":
        action = BinTokenizer(ds.stats, n_bins=tc.bins)
        action_codes = dataset_action_codes(action, "bins", ds, ds.stats, cfg.data.chunk)
    else:
        raise UserError(f"tokenizer.action={tc.action!r}: valid values are 'vq' and 'bins'")
    if len(action_codes) != len(ds):
        what = codes_file if tc.action == "vq" else action_dir
        raise UserError(f"action codes ({len(action_codes)}) do not match the dataset ({len(ds)} steps); "
                        f"delete {what} to compute them again")
    return Tokenizers(text=text, action=action, action_codes=action_codes, text_dir=text_dir, action_dir=action_dir)


def dataset_action_codes(action_tokenizer, kind: str, ds, stats: dict, chunk: int) -> np.ndarray:
    """Every step's action tokens int32[N, 7] under an action tokenizer (`kind` vq: the step's
    chunk, normalised with `stats`, a run's statistics; bins: the step's action, whose
    tokenizer holds its statistics)."""
    if kind == "vq":
        return np.asarray(action_tokenizer.encode(normalize(ds.action_chunks(chunk=chunk), stats)), np.int32)
    return np.asarray(action_tokenizer.encode(np.asarray(ds.actions)), np.int32)
