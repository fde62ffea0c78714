"""The run directory: everything `train` writes and `rollout`, `sweep` and the tools read.

    RUN/config.yaml          the resolved config (also assets/config.yaml)
    RUN/assets/              text tokenizer, action tokenizer (vq/), stats.json, config.yaml
    RUN/checkpoints/STEP/    orbax: params, opt_state, step
    RUN/metrics.jsonl        training (and held-out) metrics, one line per logged step
    RUN/train_summary.json   the last call's summary
    RUN/.train.lock          held by the one trainer of the run

    write_assets(out, cfg, toks, ds)          # make OUT self-describing (atomically)
    mngr = checkpoint_manager(out, cfg)       # orbax, keeping train.keep_checkpoints
    check_resume_config(out, cfg)             # refuse a --resume that would continue another run
    run = load_run(RUN)                       # RunAssets: config, stats, text tokenizer, codec
    params = restore_params(run, step)        # the parameters alone, replicated for inference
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
from typing import Optional

import flax.linen as nn
import jax
import orbax.checkpoint as ocp
import yaml

from ecot_jax.config import Config, MeshConfig, RunSpec, flatten, resume_policy
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_dir, atomic_write_json, atomic_write_text
from ecot_jax.model.vla import abstract_params, padded_vocab
from ecot_jax.model.weights import lm_config_from_hf
from ecot_jax.parallel import make_mesh, param_shardings
from ecot_jax.tokenize.bins import BinTokenizer
from ecot_jax.tokenize.codec import ActionCodec
from ecot_jax.tokenize.text import TextTokenizer
from ecot_jax.tokenize.vq import VQTokenizer

log = logging.getLogger("ecot_jax.runs")

ASSETS = "assets"
SPEC_FILE = "run_spec.yaml"  # in assets/: the run's resolved model (config.RunSpec)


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
        with open(path) as f:
            saved = flatten(Config.from_yaml(f.read()).to_dict())
    except (ValueError, OSError, yaml.YAMLError) as e:  # written by an older version with other keys
        log.warning("cannot compare with the run's saved config %s (%s); not checked", path, e)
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


def load_run(run_dir: str, what: Optional[str] = None) -> RunAssets:
    """A training run's assets (config, stats, text tokenizer, action tokenizer); `what` names
    the run in errors (default: `run_dir`)."""
    what = what or run_dir
    assets = os.path.join(run_dir, ASSETS)
    if not os.path.isdir(assets):
        raise UserError(f"--checkpoint {what}: no assets/ directory (not a checkpoint written by ecot_jax.train)")
    with open(os.path.join(assets, "config.yaml")) as f:
        cfg = Config.from_yaml(f.read())
    with open(os.path.join(assets, "stats.json")) as f:
        stats = json.load(f)
    text = TextTokenizer.load(os.path.join(assets, "text"))
    if cfg.tokenizer.action == "vq":
        codec = ActionCodec.from_vq(VQTokenizer.load(os.path.join(assets, "vq")), stats)
    else:
        codec = ActionCodec.from_bins(BinTokenizer(stats, n_bins=cfg.tokenizer.bins))
    spec_path = os.path.join(assets, SPEC_FILE)
    if os.path.exists(spec_path):
        with open(spec_path) as f:
            spec = RunSpec.from_yaml(f.read())
    else:  # a run from before run specs: its config held the resolved values
        spec = RunSpec.of_config(cfg, text.vocab_size, padded_vocab(text.vocab_size))
    return RunAssets(os.path.abspath(run_dir), cfg, stats, text, codec, spec)


def checkpoint_steps(run_dir: str) -> list[int]:
    """The run's checkpoint steps, oldest first (none: [])."""
    ck = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(ck):
        return []
    return sorted(int(s) for s in os.listdir(ck) if s.isdigit())


def restore_params(run: RunAssets, step: int, mesh=None):
    """The parameters of checkpoint `step` alone (not the optimiser's state), restored onto
    `model.vla.abstract_params` of the run's model, replicated over `mesh` (default: every local
    device): what inference needs, on any device count."""

    spec = run.spec
    mesh = mesh if mesh is not None else make_mesh(MeshConfig(data=-1, fsdp=1))
    boxed = abstract_params(spec.model, spec.vocab_size, spec.image_size)["params"]
    shardings = param_shardings(boxed, mesh, MeshConfig(data=-1, fsdp=1))
    target = jax.tree_util.tree_map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
                                    nn.meta.unbox(boxed), shardings)
    item = {"params": target}
    mngr = ocp.CheckpointManager(os.path.join(run.run_dir, "checkpoints"))
    try:
        restored = mngr.restore(step, args=ocp.args.PyTreeRestore(
            item, restore_args=ocp.checkpoint_utils.construct_restore_args(item), partial_restore=True))
    finally:
        mngr.close()
    return restored["params"]
