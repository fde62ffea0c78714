"""The run directory: everything `train` writes and `rollout`, `sweep` and the tools read.

    RUN/config.yaml          the resolved config (also assets/config.yaml)
    RUN/assets/              text tokenizer, action tokenizer (vq/), stats.json, config.yaml
    RUN/checkpoints/STEP/    orbax: params, opt_state, step
    RUN/checkpoints/.damaged-STEP/   a step --resume could not restore, set aside (nothing is deleted)
    RUN/metrics.jsonl        training (and held-out) metrics, one line per logged step
    RUN/train_summary.json   the last call's summary
    RUN/.train.lock          held by the one trainer of the run

    write_assets(out, cfg, toks, ds)          # make OUT self-describing (atomically)
    mngr = checkpoint_manager(out, cfg)       # orbax, keeping train.keep_checkpoints
    check_resume_config(out, cfg)             # refuse a --resume that would continue another run
    run = load_run(RUN)                       # RunAssets: config, stats, text tokenizer, codec (checked)
    params = restore_params(run, step)        # the parameters alone, replicated for inference
    step, params = restore_newest_params(run) # ... of the newest step that restores
    step, state = restore_train_state(mngr, out, abstract)   # --resume: the newest intact train state
    path = intact_checkpoint(RUN)             # RUN/checkpoints/STEP that shows no damage (host only)

A damaged run is a one-line `errors.RunError` naming the file: garbled or structurally wrong
assets (config.yaml, run_spec.yaml, stats.json, the tokenizers), a requested checkpoint step
that cannot be restored, or no step that can. A damaged newest step is not fatal where the
newest intact one will do (evaluation, --resume): a warning names the step, the reason and the
step used instead, e.g. "checkpoint step 2000 in RUN/checkpoints cannot be restored (...):
using step 1000"; --resume also sets the damaged step aside (RUN/checkpoints/.damaged-2000:
moved, never deleted; move it back to try it again), since orbax would otherwise skip saving
that step again. Damage that shows without restoring (an empty step directory, a removed or
truncated file: `_step_problem`) is found before orbax reads the step; every process of a
multi-process run takes the same step.
"""

from __future__ import annotations

import dataclasses
import fcntl
import glob
import json
import logging
import os
import shutil
import time
from typing import Any, Callable, Optional

import flax.linen as nn
import jax
import orbax.checkpoint as ocp
import tensorstore as ts
import yaml

from ecot_jax.config import Config, MeshConfig, RunSpec, flatten, resume_policy
from ecot_jax.data.validate import check_stats
from ecot_jax.errors import RunError, UserError
from ecot_jax.fsutil import atomic_dir, atomic_write_json, atomic_write_text
from ecot_jax.model.vla import abstract_params, padded_vocab
from ecot_jax.model.weights import lm_config_from_hf
from ecot_jax.parallel import all_processes_agree, barrier, make_mesh, param_shardings
from ecot_jax.tokenize.bins import BinTokenizer
from ecot_jax.tokenize.codec import ActionCodec
from ecot_jax.tokenize.text import SPECIALS_FILE, TOKENIZER_FILE, TextTokenizer
from ecot_jax.tokenize.vq import CONFIG_FILE as VQ_CONFIG_FILE, PARAMS_DIR as VQ_PARAMS_DIR, VQTokenizer

log = logging.getLogger("ecot_jax.runs")

ASSETS = "assets"
SPEC_FILE = "run_spec.yaml"  # in assets/: the run's resolved model (config.RunSpec)
CHECKPOINTS = "checkpoints"
DAMAGED_PREFIX = ".damaged-"  # checkpoints/.damaged-STEP: a step --resume could not restore, kept aside
PARAMS_KEYS = b"params."  # the OCDBT keys of a checkpoint's parameters (what inference restores)


def write_assets(out: str, cfg: Config, toks, ds, spec: RunSpec) -> None:
    """Make OUT self-describing: config, run spec, text tokenizer, action tokenizer, dataset
    statistics (`toks`: tokenize.cache.Tokenizers). A reader finds the old assets/ or the new one."""
    with atomic_dir(os.path.join(out, ASSETS)) as tmp:
        atomic_write_text(os.path.join(tmp, SPEC_FILE), spec.to_yaml())
        toks.text.save(os.path.join(tmp, "text"))
        if cfg.tokenizer.action == "vq":  # a plain copy: no orbax save (collective) on one process
            shutil.copytree(toks.action_dir, os.path.join(tmp, "vq"), ignore=shutil.ignore_patterns("action_codes.npy*"))
        atomic_write_json(os.path.join(tmp, "stats.json"), ds.stats, indent=1)
        atomic_write_text(os.path.join(tmp, "config.yaml"), cfg.to_yaml())
    atomic_write_text(os.path.join(out, "config.yaml"), cfg.to_yaml())


def checkpoint_manager(out: str, cfg: Config):
    """OUT/checkpoints' orbax manager (keeps `train.keep_checkpoints`, async per the config)."""
    opts = ocp.CheckpointManagerOptions(max_to_keep=cfg.train.keep_checkpoints,
                                        enable_async_checkpointing=cfg.train.async_checkpoint, create=True)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(out, "checkpoints")), options=opts)


def lock_run(out: str):
    """An exclusive lock on OUT for this process's lifetime in train(): a second trainer on the
    same run (a second terminal, a sweep re-run beside a leftover child) is refused instead of
    writing the same checkpoints and metrics."""
    f = open(os.path.join(out, ".train.lock"), "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise UserError(f"{out} is being trained by another process (it holds {out}/.train.lock); wait for it "
                        f"or stop it before --resume") from None
    return f


class MetricsLog:
    """metrics.jsonl (truncated to the resume step) and TensorBoard, on process 0 only.

    Each record carries `elapsed_s`: the run's wall time over all its calls (a resume continues
    from the elapsed time logged at its checkpoint step; the steps it runs again count again)."""

    def __init__(self, out: str, cfg: Config, resume_step: int, enabled: bool, t_start: Optional[float] = None):
        self.enabled = enabled
        self.path = os.path.join(out, "metrics.jsonl")
        self.tb = None
        self.last: dict = {}  # the last record kept from an earlier run (a resume)
        self.t_start = time.time() if t_start is None else t_start
        self.base_s = 0.0  # the earlier calls' elapsed time, up to the resume step
        if not enabled:
            return
        if os.path.exists(self.path):
            keep = []
            with open(self.path) as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    if rec.get("step", 0) <= resume_step:
                        keep.append(line)
                        if "loss" in rec:  # a training record (not a held-out one alone)
                            self.last = rec
            atomic_write_text(self.path, "".join(keep))
            self.base_s = float(self.last.get("elapsed_s", 0.0))
        if cfg.train.tensorboard:
            try:
                from tensorboardX import SummaryWriter  # optional: a run logs without it

                # a resume hides the events an earlier run logged after this checkpoint (those
                # steps are logged again), as metrics.jsonl is cut back to it
                self.tb = SummaryWriter(os.path.join(out, "tb"), purge_step=resume_step + 1 if resume_step else None)
            except ImportError:
                log.warning("tensorboardX not installed: no TensorBoard events")

    def elapsed(self) -> float:
        """The run's wall time so far, over all its calls."""
        return self.base_s + time.time() - self.t_start

    def write(self, rec: dict) -> None:
        if not self.enabled:
            return
        rec = {**rec, "elapsed_s": self.elapsed()}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.tb is not None:
            for k, v in rec.items():
                if isinstance(v, (int, float)) and k != "step":
                    self.tb.add_scalar(f"{rec.get('stage', 'train')}/{k}", v, rec["step"])
            self.tb.flush()

    def close(self):
        if self.tb is not None:
            self.tb.close()


class ConfigMismatch(UserError):
    """A run directory's checkpoints were trained with a different config; `diffs` says how."""

    def __init__(self, msg: str, diffs: str):
        super().__init__(msg)
        self.diffs = diffs


def check_resume_config(out: str, cfg: Config, ignore_data_path: bool = False, strict: bool = False) -> None:
    """Refuse a --resume whose config would continue OUT's checkpoints as a different run
    (`ConfigMismatch` naming each differing key); warn about changed optimisation settings
    (`strict`: refuse those too). `ignore_data_path`: `cfg` names no dataset (the built-in
    default is resolved later)."""
    path = os.path.join(out, "assets", "config.yaml")
    if not os.path.exists(path):
        return  # a run from before the assets were written: nothing to compare with
    try:
        with open(path, encoding="utf-8") as f:
            raw = yaml.safe_load(f)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise RunError(f"--resume {out}: {path} cannot be read ({_asset_reason(e)}); the run's saved config is "
                       f"damaged: restore it, or delete it to resume without comparing the configs") from None
    if not isinstance(raw, dict):
        raise RunError(f"--resume {out}: {path} is not a config (a YAML mapping), it holds a "
                       f"{type(raw).__name__}; restore it, or delete it to resume without comparing the configs")
    try:
        saved = flatten(Config.from_dict(raw).to_dict())
    except (ValueError, TypeError, KeyError) as e:  # written by an older version with other keys
        log.warning("cannot compare with the run's saved config %s (%s); not checked", path, one_line(e))
        return
    now = flatten(cfg.to_dict())
    if ignore_data_path:
        now["data.path"] = saved.get("data.path")
    if cfg.model.init_from and not os.path.exists(os.path.join(out, ASSETS, SPEC_FILE)):
        # a run from before run specs: its saved config holds the sizes the checkpoint gave
        now.update({f"model.{k}": v for k, v in lm_config_from_hf(cfg.model.init_from).items()})
    # each key's resume policy is its field's metadata (config.opt): free keys (output, logging,
    # checkpointing, device layout, padding, evaluation) may differ; warn keys (optimisation and
    # batching, e.g. more train.steps) may differ with a warning; the rest (the model, the recipe,
    # the tokenizers, the data) would continue the checkpoints as another run, and are refused
    changed = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    changed = [k for k in changed if resume_policy(k) != "free"]
    bad = [k for k in changed if strict or resume_policy(k) != "warn"]
    if bad:
        diffs = "; ".join(f"{k}: {saved.get(k)!r} in the run, {now.get(k)!r} now" for k in bad)
        raise ConfigMismatch(f"--resume: {out} was trained with another config ({diffs}); resume with the run's "
                             f"own settings ({path}) or train into another --out", diffs)
    warn = [k for k in changed if resume_policy(k) == "warn"]
    if warn:
        log.warning("--resume with changed training settings (the loss curve will differ from an "
                    "uninterrupted run): %s", "; ".join(f"{k} {saved.get(k)!r} -> {now.get(k)!r}" for k in warn))


def split_checkpoint(path: str) -> tuple[str, Optional[int]]:
    """--checkpoint RUN | RUN/checkpoints | RUN/checkpoints/STEP -> (RUN, STEP or None: the latest)."""
    path = os.path.abspath(path)
    if os.path.basename(path) == "checkpoints":
        return os.path.dirname(path), None
    if os.path.basename(os.path.dirname(path)) == "checkpoints":
        step = os.path.basename(path)
        if not step.isdigit():
            raise UserError(f"--checkpoint {path}: {step!r} is not a checkpoint step; give the run directory, "
                            f"its checkpoints/ or checkpoints/STEP")
        return os.path.dirname(os.path.dirname(path)), int(step)
    return path, None


def latest_run(root: str = "runs") -> Optional[str]:
    """The most recently written training output under `root` (default `runs/`)."""
    cands = []
    for d in glob.glob(os.path.join(root, "*")):
        ck = os.path.join(d, "checkpoints")
        if os.path.isdir(os.path.join(d, "assets")) and os.path.isdir(ck):
            steps = [s for s in os.listdir(ck) if s.isdigit()]
            if steps:
                cands.append((max(os.path.getmtime(os.path.join(ck, s)) for s in steps), d))
    return max(cands)[1] if cands else None


@dataclasses.dataclass(frozen=True)
class RunAssets:
    """What a run's assets/ hold: everything inference needs beside the parameters."""

    run_dir: str
    cfg: Config  # the config the run trained with
    stats: dict  # the dataset's statistics (action normalisation)
    text: TextTokenizer
    codec: ActionCodec  # its action tokenizer: tokens <-> the actions executed
    spec: RunSpec  # its model: image size, vocabulary, sizes


def one_line(text: str, limit: int = 240) -> str:
    """`text` on one line (whitespace runs joined), at most `limit` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _asset_reason(e: BaseException) -> str:
    """Why an asset file cannot be read, in one line."""
    if isinstance(e, UnicodeDecodeError):
        return f"not UTF-8 text ({e.reason} at byte {e.start})"
    if isinstance(e, yaml.YAMLError):
        return one_line(f"not valid YAML: {e}")
    if isinstance(e, json.JSONDecodeError):
        return one_line(f"not valid JSON: {e}")
    return one_line(str(e) or type(e).__name__)


def _asset_error(what: str, path: str, e: BaseException) -> RunError:
    """The RunError of an asset file `path` of the run `what` that failed to read with `e`."""
    if isinstance(e, FileNotFoundError):
        return RunError(f"{what}: {path} is missing (the run's assets are incomplete; train writes them "
                        f"when it starts)")
    return RunError(f"{what}: {path} cannot be read ({_asset_reason(e)}); the run's assets are damaged")


def read_run_config(run_dir: str, what: Optional[str] = None) -> Config:
    """The config a run trained with (RUN/assets/config.yaml); a RunError naming the file when it
    is missing, garbled or no config."""
    return _read_asset(os.path.join(run_dir, ASSETS, "config.yaml"), what or run_dir, Config.from_yaml)


# what reading an asset file can raise when the file is garbled or has another structure
_ASSET_ERRORS = (OSError, ValueError, TypeError, KeyError, AttributeError, IndexError, yaml.YAMLError)


def _read_asset(path: str, what: str, parse: Callable[[str], Any]) -> Any:
    """`parse(text of path)`; a RunError naming the file when it is missing, garbled or wrong."""
    try:
        with open(path, encoding="utf-8") as f:
            return parse(f.read())
    except RunError:
        raise
    except _ASSET_ERRORS as e:  # ConfigError, JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise _asset_error(what, path, e) from None


def check_run_stats(stats: Any, path: str, what: str) -> dict:
    """The run's dataset statistics (assets/stats.json, the dataset's copied), checked as a
    dataset's are (`store.check_stats`); a RunError naming the file and the first problem."""

    def fail(where: str, problem: str) -> RunError:
        return RunError(f"{what}: {path}: {where.removeprefix('stats.json')}: {problem}; the run's statistics are "
                        f"damaged (train copies them from the dataset's stats.json)")

    check_stats(stats, fail)
    return stats


def check_run_assets(run_dir: str, what: Optional[str] = None) -> tuple[Config, dict, TextTokenizer, RunSpec]:
    """(config, stats, text tokenizer, run spec) of a run, each checked, and its action
    tokenizer's files checked, on the host alone (no device is touched: a parallel evaluation's
    parent checks the run before it sets how its device is shared): a file that is missing,
    garbled or of the wrong structure (or statistics that are not finite) is a one-line RunError
    naming it. `what` begins its errors (default: `run_dir`; the command line's "--checkpoint
    PATH")."""
    what = what or run_dir
    assets = os.path.join(run_dir, ASSETS)
    if not os.path.isdir(assets):
        raise RunError(f"{what}: no assets/ directory (not a checkpoint written by ecot_jax.train)")
    cfg = read_run_config(run_dir, what)
    stats_path = os.path.join(assets, "stats.json")
    stats = check_run_stats(_read_asset(stats_path, what, json.loads), stats_path, what)
    text_dir = os.path.join(assets, "text")
    for name in (TOKENIZER_FILE, SPECIALS_FILE):  # a user's tokenizer.json alone would load as another
        if not os.path.isfile(os.path.join(text_dir, name)):
            raise RunError(f"{what}: {os.path.join(text_dir, name)} is missing (the run's text tokenizer is "
                           f"incomplete); the run's assets are damaged")
    try:
        text = TextTokenizer.load(text_dir)
    except _ASSET_ERRORS as e:
        raise RunError(f"{what}: the run's text tokenizer {text_dir} cannot be loaded ({one_line(e)}); the run's "
                       f"assets are damaged") from None
    if cfg.tokenizer.action == "vq":
        vq_dir = os.path.join(assets, "vq")
        meta = _read_asset(os.path.join(vq_dir, VQ_CONFIG_FILE), what, json.loads)
        if not (isinstance(meta, dict) and all(k in meta for k in ("tokenizer", "chunk_len", "action_dim"))):
            raise RunError(f"{what}: {os.path.join(vq_dir, VQ_CONFIG_FILE)} is not a VQ tokenizer's config (it lacks "
                           f"tokenizer, chunk_len or action_dim); the run's assets are damaged")
        problem = _ocdbt_problem(os.path.join(vq_dir, VQ_PARAMS_DIR), vq_dir)  # orbax reads it in load_run
        if problem:
            raise RunError(f"{what}: the run's action tokenizer {vq_dir} cannot be loaded ({problem}); the run's "
                           f"assets are damaged")
    spec_path = os.path.join(assets, SPEC_FILE)
    if os.path.exists(spec_path):
        spec = _read_asset(spec_path, what, RunSpec.from_yaml)
        problem = None
        if spec.text_vocab != text.vocab_size:
            problem = f"text_vocab {spec.text_vocab}, but the run's text tokenizer has {text.vocab_size} ids"
        elif spec.vocab_size < spec.text_vocab:
            problem = f"vocab_size {spec.vocab_size} is smaller than text_vocab {spec.text_vocab}"
        elif spec.image_size < 1 or (spec.model.vision == "vit" and spec.image_size % max(spec.model.patch, 1)):
            problem = f"image_size {spec.image_size} is not a positive multiple of model.patch {spec.model.patch}"
        if problem:
            raise RunError(f"{what}: {spec_path} does not describe the run's model ({problem}); the run's assets "
                           f"are damaged")
    else:  # a run from before run specs: its config held the resolved values
        spec = RunSpec.of_config(cfg, text.vocab_size, padded_vocab(text.vocab_size))
    return cfg, stats, text, spec


def load_run(run_dir: str, what: Optional[str] = None) -> RunAssets:
    """A training run's assets (config, stats, text tokenizer, action tokenizer, run spec),
    each checked (`check_run_assets`): a damaged one is a one-line RunError naming its file.
    `what` begins its errors (default: `run_dir`; the command line's "--checkpoint PATH")."""
    what = what or run_dir
    cfg, stats, text, spec = check_run_assets(run_dir, what)
    if cfg.tokenizer.action == "vq":
        vq_dir = os.path.join(run_dir, ASSETS, "vq")
        try:
            vq = VQTokenizer.load(vq_dir)
        except UserError:
            raise
        except Exception as e:  # orbax and TensorStore raise bare Exceptions on damaged files
            raise RunError(f"{what}: the run's action tokenizer {vq_dir} cannot be loaded "
                           f"({_failure_reason(e, vq_dir)}); the run's assets are damaged") from None
        codec = ActionCodec.from_vq(vq, stats)
    else:
        codec = ActionCodec.from_bins(BinTokenizer(stats, n_bins=cfg.tokenizer.bins))
    return RunAssets(os.path.abspath(run_dir), cfg, stats, text, codec, spec)


def checkpoint_steps(run_dir: str) -> list[int]:
    """The run's checkpoint steps, oldest first (none: []); intact or not."""
    ck = os.path.join(run_dir, CHECKPOINTS)
    if not os.path.isdir(ck):
        return []
    return sorted(int(s) for s in os.listdir(ck) if s.isdigit())


# -- damaged checkpoints -------------------------------------------------------------------


def _step_problem(step_dir: str, prefix: bytes = b"") -> Optional[str]:
    """What is wrong with a checkpoint step's directory that shows without restoring it (None:
    nothing): an empty directory, no default/ item (the one item train saves), or an OCDBT
    store that is damaged (`_ocdbt_problem`; `prefix`: the arrays whose names begin so alone)."""
    if not os.path.isdir(step_dir):
        return "it is not a directory"
    names = sorted(os.listdir(step_dir))
    if not names:
        return "its directory is empty"
    item = os.path.join(step_dir, "default")
    if "default" not in names or not os.path.isdir(item):
        return f"its directory lacks the default/ item (it holds {', '.join(names[:4])}" \
               + (", ..." if len(names) > 4 else "") + ")"
    if not os.listdir(item):
        return "its default/ item is empty"
    return _ocdbt_problem(item, step_dir, prefix)


def _ocdbt_problem(item_dir: str, where: str, prefix: bytes = b"") -> Optional[str]:
    """An OCDBT item (orbax's default layout) whose store is damaged, as one line: a manifest
    or index that cannot be read, a value whose file is missing or shorter than the index says
    (a truncated or removed file); None when every value's last byte reads, or when it is no
    OCDBT store. Damage found here is not left to orbax, whose restore fails on many arrays at
    once and then prints a torrent of asyncio tracebacks from TensorStore's callbacks. A value
    whose bytes are garbled, not cut, is left to the restore. `prefix`: only the values whose
    keys begin so (b"params.": what inference restores; all when none does). Paths in the reason
    are relative to `where` (a directory above the item)."""
    if not os.path.isfile(os.path.join(item_dir, "manifest.ocdbt")):
        return None
    try:
        kv = ts.KvStore.open({"driver": "ocdbt", "base": "file://" + os.path.abspath(item_dir) + "/"}).result()
        keys = kv.list().result()
        if not keys:
            return "its default/ item holds no arrays"
        keys = [k for k in keys if k.startswith(prefix)] or keys
        for start in range(0, len(keys), 256):
            batch = keys[start:start + 256]
            # the last byte of each value: its file exists and is as long as the index says
            reads = [kv.read(k, byte_range=slice(-1, None)) for k in batch]
            for key, f in zip(batch, reads):
                try:
                    f.result()
                except ValueError:
                    try:
                        kv.read(key).result()  # a value too short for a suffix, or a damaged one
                    except ValueError as e:
                        return f"{key.decode(errors='replace')}: {_failure_reason(e, where)}"
    except Exception as e:  # the manifest or the index: TensorStore's ValueErrors with a status code
        return _failure_reason(e, where)
    return None


def _failure_reason(e: BaseException, where: str) -> str:
    """One line for an orbax / TensorStore restore failure: the root cause's message without
    TensorStore's spec dump, paths inside `where` made relative to it."""
    root = e
    while root.__cause__ is not None or (root.__context__ is not None and not root.__suppress_context__):
        root = root.__cause__ if root.__cause__ is not None else root.__context__
    text = str(root) or type(root).__name__
    if root is not e and len(text) < 20:  # a bare cause says less than its wrapper
        text = str(e) or text
    for cut in (" [tensorstore_spec", "See full TensorStore details", "tensorstore_spec="):
        text = text.split(cut)[0]
    where = os.path.abspath(where).rstrip("/")
    text = text.replace(where + "/", "")
    text = text.replace('Error opening "cast" driver: ', "").replace('Error opening "zarr" driver: ', "")
    return one_line(text.rstrip(" .:;"), 200)


def _is_fatal(e: BaseException) -> bool:
    """Failures that say nothing about the checkpoint (out of memory): never a fallback."""
    return isinstance(e, MemoryError) or "RESOURCE_EXHAUSTED" in str(e) or "Out of memory" in str(e)


def _try_restore(restore: Callable[[int], Any], step: int, step_dir: str,
                 prefix: bytes = b"") -> tuple[bool, Any, str]:
    """(True, restore(step), "") or (False, None, the reason it failed, in one line); damage that
    shows without restoring (`_step_problem` of the arrays `prefix` names) is not restored."""
    problem = _step_problem(step_dir, prefix)
    if problem:
        return False, None, problem
    try:
        return True, restore(step), ""
    except UserError:
        raise
    except Exception as e:  # orbax and TensorStore raise bare Exceptions and ValueErrors
        if _is_fatal(e):
            raise
        return False, None, _failure_reason(e, step_dir)


def _set_aside(ck: str, steps: list[int]) -> dict[int, str]:
    """Move the damaged `steps` of checkpoints dir `ck` to ck/.damaged-STEP (-2, -3, ... when
    taken) so that orbax saves those steps again (it skips a step whose directory exists) and
    lists them no more; nothing is deleted. Process 0 moves, every process learns the names."""
    taken = set(os.listdir(ck))
    dest: dict[int, str] = {}
    for s in steps:
        name, k = f"{DAMAGED_PREFIX}{s}", 2
        while name in taken:
            name, k = f"{DAMAGED_PREFIX}{s}-{k}", k + 1
        taken.add(name)
        dest[s] = os.path.join(ck, name)
    barrier("ecot_set_aside_named")
    if jax.process_index() == 0:
        for s, path in dest.items():
            os.rename(os.path.join(ck, str(s)), path)
    barrier("ecot_set_aside_done")
    return dest


def restore_newest(run_dir: str, restore: Callable[[int], Any], what: str, hint: str = "",
                   set_aside: bool = False, prefix: bytes = b"",
                   agree: Callable[[bool], bool] = all_processes_agree) -> tuple[int, Any]:
    """(step, restore(step)) for the run's newest checkpoint step that restores. Each newer step
    that fails is reported with a warning naming it, the reason, and the step used instead
    (`set_aside`: it is moved to checkpoints/.damaged-STEP, see `_set_aside`); every process
    takes the same step. No step, or none that restores: a RunError naming the run (`what`)
    and each step tried with its reason, then `hint`. `prefix`: the arrays `restore` reads (see
    `_ocdbt_problem`); `agree(ok)`: whether every process restored the step."""
    ck = os.path.join(run_dir, CHECKPOINTS)
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise RunError(f"{what}: no checkpoint steps in {ck}")
    failed: list[tuple[int, str]] = []
    for step in reversed(steps):
        ok, value, reason = _try_restore(restore, step, os.path.join(ck, str(step)), prefix)
        if agree(ok):
            break
        failed.append((step, reason or "it cannot be restored on another process"))
        value = None
    else:
        raise RunError(f"{what}: no checkpoint step in {ck} can be restored (tried "
                       + "; ".join(f"step {s}: {r}" for s, r in failed) + ")" + hint)
    kept = _set_aside(ck, [s for s, _ in failed]) if set_aside and failed else {}
    for s, reason in failed:
        log.warning("checkpoint step %d in %s cannot be restored (%s): using step %d%s", s, ck, reason, step,
                    f"; the damaged step is kept as {kept[s]}" if s in kept else "")
    return step, value


def intact_checkpoint(ckpt: str) -> str:
    """--checkpoint RUN (or RUN/checkpoints) as RUN/checkpoints/STEP of its newest step that shows
    no damage without being restored (`_step_problem`: empty, removed or truncated files; a
    newer one is warned about), after checking the run's assets (`check_run_assets`); a
    RUN/checkpoints/STEP stays as given. On the host alone (no device touched, one process):
    for a parent that hands one step to its workers, so that they neither warn each nor fail
    each."""
    run_dir, step = split_checkpoint(ckpt)
    check_run_assets(run_dir, f"--checkpoint {ckpt}")
    if step is None:
        step, _ = restore_newest(run_dir, lambda s: s, f"--checkpoint {ckpt}",
                                 hint="; evaluate another run, or train this one again", prefix=PARAMS_KEYS,
                                 agree=bool)
    return os.path.join(run_dir, CHECKPOINTS, str(step))


def _params_target(run: RunAssets, mesh) -> dict:
    """The restore target of a run's parameters: the run's model, replicated over `mesh`."""
    spec = run.spec
    boxed = abstract_params(spec.model, spec.vocab_size, spec.image_size)["params"]
    shardings = param_shardings(boxed, mesh, MeshConfig(data=-1, fsdp=1))
    target = jax.tree_util.tree_map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
                                    nn.meta.unbox(boxed), shardings)
    return {"params": target}


def _restore_step(ck: str, step: int, args):
    """orbax's restore of step `step` of checkpoints dir `ck`, by a manager of its own: a manager
    settles its item layout at its first restore, which a damaged step (one without its
    default/ item) gets wrong for every step after it, and for the saves of a trainer's."""
    mngr = ocp.CheckpointManager(ck, options=ocp.CheckpointManagerOptions(read_only=True, create=False))
    try:
        return mngr.restore(step, args=args)
    finally:
        mngr.close()


def _params_restorer(run: RunAssets, mesh) -> Callable[[int], Any]:
    """restore(step) -> the parameters of that step alone, replicated over `mesh`."""
    item = _params_target(run, mesh if mesh is not None else make_mesh(MeshConfig(data=-1, fsdp=1)))
    args = ocp.args.PyTreeRestore(item, restore_args=ocp.checkpoint_utils.construct_restore_args(item),
                                  partial_restore=True)
    ck = os.path.join(run.run_dir, CHECKPOINTS)
    return lambda step: _restore_step(ck, step, args)["params"]


def restore_params(run: RunAssets, step: int, mesh=None, what: Optional[str] = None):
    """The parameters of checkpoint `step` alone (not the optimiser's state), restored onto
    `model.vla.abstract_params` of the run's model, replicated over `mesh` (default: every local
    device): what inference needs, on any device count. A step that cannot be restored (it was
    asked for: no fallback) is a RunError naming it and the reason."""
    what = what or run.run_dir
    ck = os.path.join(run.run_dir, CHECKPOINTS)
    ok, params, reason = _try_restore(_params_restorer(run, mesh), step, os.path.join(ck, str(step)), PARAMS_KEYS)
    if not all_processes_agree(ok):
        others = [s for s in checkpoint_steps(run.run_dir) if s != step]
        raise RunError(f"{what}: checkpoint step {step} in {ck} cannot be restored "
                       f"({reason or 'it cannot be restored on another process'}); choose another step"
                       + (f" (the run's others: {', '.join(map(str, others))})" if others else "")
                       + ", or give the run directory to use its newest intact step")
    return params


def restore_newest_params(run: RunAssets, mesh=None, what: Optional[str] = None):
    """(step, parameters) of the run's newest checkpoint step that restores (see
    `restore_params`): a damaged newer step is skipped with a warning naming it and the step
    used; none that restores is a RunError naming each step tried."""
    return restore_newest(run.run_dir, _params_restorer(run, mesh), what or run.run_dir,
                          hint="; evaluate another run, or train this one again", prefix=PARAMS_KEYS)


def restore_train_state(mngr, out: str, abstract) -> tuple[int, dict]:
    """--resume: (step, train state) of OUT's newest checkpoint that restores onto `abstract`
    (the state's shapes and shardings) and holds the state of its own step. Training continues
    from that step (its data position, metrics log and step counter all follow it); each newer
    step that cannot be restored is warned about and set aside as checkpoints/.damaged-STEP
    (nothing is deleted: move it back to retry it), so that orbax saves that step again (it
    skips a step whose directory exists). `mngr` (OUT's orbax manager, which the restore leaves
    alone) is reloaded after."""

    ck = os.path.join(out, CHECKPOINTS)

    def restore(step: int) -> dict:
        state = _restore_step(ck, step, ocp.args.StandardRestore(abstract))
        if int(state["step"]) != step:
            raise ValueError(f"it holds the train state of step {int(state['step'])}")
        return state

    step, state = restore_newest(out, restore, f"--resume {out}", set_aside=True,
                                 hint=f"; move {ck} away (or delete it) to train the run from scratch, or train "
                                      f"into another --out")
    mngr.reload()
    return step, state
