"""Train a VLA with one of the seven ECoT-Lite recipes: `python -m ecot_jax.train --recipe R`.

    python -m ecot_jax.train --recipe pretrain                 # built-in default: tiny model, core suite
    python -m ecot_jax.train --recipe ecot --data DIR --out runs/ecot --set train.steps=2000
    python -m ecot_jax.train --recipe vla --out runs/vla --resume

With no `--data` the trainer generates (once, cached under $ECOT_CACHE or ~/.cache/ecot_jax)
a small demonstration set of `data.suite`, fits the text BPE and the action tokenizer if
they are missing, and trains. The flow: dataset -> tokenizers -> recipe layouts -> loader ->
a pure `train_step(state, batch, rng) -> (state, metrics)` jitted once per bucket length with
explicit shardings and donated state, on the mesh of `train.mesh` -> orbax checkpoints that
describe themselves (config, tokenizers, dataset statistics), so `rollout` needs only the path.

Outputs in OUT (default `runs/<recipe>`): `config.yaml`, `assets/` (text tokenizer, VQ,
stats.json), `checkpoints/<step>/`, `metrics.jsonl`, TensorBoard events in `tb/`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import math
import os
import time
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm import tqdm

from ecot_jax import recipes
from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import Config, RunSpec, check_values, vision_towers
from ecot_jax.data.default import ensure_default_dataset
from ecot_jax.data.loader import Loader
from ecot_jax.data.store import normalize, open_dataset
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_write_text
from ecot_jax.model.layers import uses_cudnn_attention, validate_model_config
from ecot_jax.model.tower_weights import load_pretrained, resolve_pretrained
from ecot_jax.model.vision import num_patches
from ecot_jax.model.vla import VLA, model_flops_per_token, padded_vocab
from ecot_jax.model.weights import is_prismatic, merge_params, prismatic_text_config, read_hf_config
from ecot_jax.parallel import (DEFAULT_INIT_TIMEOUT, batch_divisor, batch_sharding, bucket_sync,
                               check_same_config_everywhere, describe_mesh, host_local_to_global, make_mesh,
                               maybe_initialize_distributed, param_shardings, replicated)
from ecot_jax.recipes import KIND, NUM_ACTION_TOKENS, RECIPES
from ecot_jax.runs import (MetricsLog, check_resume_config, checkpoint_manager, lock_run, restore_train_state,
                           write_assets)
from ecot_jax.tokenize.cache import Tokenizers, dataset_action_codes, prepare_tokenizers

log = logging.getLogger("ecot_jax.train")

# Dense bf16 peak FLOP/s per chip, for the MFU estimate.
PEAK_FLOPS = {"H100": 989e12, "H200": 989e12, "A100": 312e12, "TPU v4": 275e12, "TPU v5": 459e12}


# ----------------------------------------------------------------------------------------
# Held-out teacher-forced metrics
# ----------------------------------------------------------------------------------------


HELDOUT_SEED = 12345  # the held-out samples and their layout draws: the same at every evaluation


class HeldoutEval:
    """Teacher-forced metrics of a run's parameters on held-out demonstrations: a fixed set of
    `n_samples` steps of the dataset at `path` (with replacement), laid out by `layout_fn` (the
    stage's recipe) with fixed draws, the actions tokenized with the run's tokenizer and
    statistics (`toks`, `stats`), so that evaluations at different steps (or of different
    checkpoints) compare the same samples. `__call__(params) -> {metric: value}`, token-weighted
    over the batches: `action_acc_l0` is the first action token's accuracy."""

    def __init__(self, path: str, cfg: Config, toks: Tokenizers, stats: dict, layout_fn, model: VLA, mesh,
                 n_samples: int, batch_size: int, drop_no_reasoning: bool = False):
        size = model.image_size
        if not os.path.isfile(os.path.join(path, "info.json")):
            raise UserError(f"data.heldout_path={path}: no dataset there (no info.json)")
        ds = open_dataset(path)
        if ds.image_shape[:2] != (size, size):
            raise UserError(f"data.heldout_path={path} has {ds.image_shape[0]}x{ds.image_shape[1]} images; the run "
                            f"trains on {size}x{size}: generate it with sim.image_size={size}")
        codes = dataset_action_codes(toks.action, cfg.tokenizer.action, ds, stats, cfg.data.chunk)
        chunks = normalize(ds.action_chunks(cfg.data.chunk), stats["action"])
        loader = Loader(ds, layout_fn, batch_size=batch_size, seed=HELDOUT_SEED, buckets=cfg.recipe.buckets,
                        max_len=cfg.recipe.max_len, action_codes=codes, normalized_chunks=chunks,
                        process_index=jax.process_index(), process_count=jax.process_count(), prefetch=0,
                        pad_id=toks.text.pad_id, chunk=cfg.data.chunk, drop_no_reasoning=drop_no_reasoning,
                        bucket_sync=bucket_sync if jax.process_count() > 1 else None)
        self.path = path
        self.n_batches = max(1, math.ceil(n_samples / batch_size))
        self.batches = [batch for _, batch in (next(loader) for _ in range(self.n_batches))]
        self.mesh = mesh
        self._fn = metrics_fn(model)

    def __call__(self, params) -> dict:
        sums: dict[str, float] = {}
        weights: dict[str, float] = {}
        for batch in self.batches:
            m = {k: float(v) for k, v in jax.device_get(self._fn(params, host_local_to_global(batch, self.mesh))).items()}
            for k, v in m.items():
                if k.endswith("_tokens"):  # counts add up
                    sums[k] = sums.get(k, 0.0) + v
                    continue
                # a batch's mean over its action (reasoning, loss) tokens weighs by their count
                w = m["loss_tokens"] if k == "loss" else m.get(f"{k.split('_')[0]}_tokens", 1.0)
                sums[k] = sums.get(k, 0.0) + v * w
                weights[k] = weights.get(k, 0.0) + w
        return {k: v / max(weights[k], 1e-9) if k in weights else v for k, v in sums.items()}


def check_reasoning_coverage(ds, recipe: str) -> None:
    """Refuse a reasoning recipe on a dataset without any reasoning (it would silently train a
    standard VLA: an annotation file that joined no episode, say); warn when most steps lack it."""
    if recipe not in recipes.REASONING_RECIPES:
        return
    n = int(np.asarray(ds.has_reasoning).sum())
    if n == 0:
        raise UserError(f"recipe {recipe} trains on reasoning, but no step of the dataset {ds.path} has any "
                        f"(did the annotation file match its episodes? convert's summary in info.json says "
                        f"how many did); use --recipe vla or thinking for a dataset without reasoning")
    if n < 0.5 * len(ds):
        log.warning("only %d of %d steps (%.0f%%) of %s have reasoning; recipe %s trains the others as plain "
                    "VLA samples (data.drop_no_reasoning=true leaves them out)", n, len(ds), 100 * n / len(ds),
                    ds.path, recipe)


# ----------------------------------------------------------------------------------------
# Train state and step
# ----------------------------------------------------------------------------------------


def make_optimizer(cfg: Config, steps: int):
    t = cfg.train
    # warmup of at least one step, and a decay of at least one step after it (a 1-step stage too)
    warmup = max(1, min(t.warmup_steps, max(steps - 1, 0)))
    if t.schedule == "cosine":
        sched = optax.warmup_cosine_decay_schedule(0.0, t.learning_rate, warmup, max(steps, warmup + 1),
                                                   end_value=t.learning_rate * t.end_lr_fraction)
    elif t.schedule == "constant":
        sched = optax.join_schedules([optax.linear_schedule(0.0, t.learning_rate, warmup),
                                      optax.constant_schedule(t.learning_rate)], [warmup])
    else:
        raise UserError(f"train.schedule={t.schedule!r}: valid values are 'cosine' and 'constant'")

    def decay_mask(params):  # no weight decay on norms and biases
        return jax.tree_util.tree_map(lambda p: p.ndim >= 2, params)
    tx = optax.chain(optax.clip_by_global_norm(t.grad_clip),
                     optax.adamw(sched, b1=0.9, b2=0.95, eps=1e-8, weight_decay=t.weight_decay, mask=decay_mask))
    return tx, sched


def loss_and_metrics(logits, tokens, loss_mask, kind, segment_ids=None):
    """Next-token cross-entropy over loss tokens, plus per-kind losses and teacher-forced accuracies.

    The loss is the mean over the batch's target tokens, whatever their arrangement in rows:
    with `segment_ids` (packed rows, data/packing.py) a position predicts the next only inside
    its own segment, and the action levels count from each segment's own marker, so a packed
    batch gives the metrics of the same samples unpacked."""

    logits = logits[:, :-1].astype(jnp.float32)
    targets = tokens[:, 1:]
    mask = loss_mask[:, 1:]
    if segment_ids is not None:
        mask = mask & (segment_ids[:, 1:] == segment_ids[:, :-1])
    mask = mask.astype(jnp.float32)
    kind = kind[:, 1:]
    logz = jax.nn.logsumexp(logits, axis=-1)
    tgt_logit = jnp.take_along_axis(logits, targets[..., None], axis=-1)[..., 0]
    nll = logz - tgt_logit
    correct = (jnp.argmax(logits, -1) == targets).astype(jnp.float32)
    n = jnp.maximum(mask.sum(), 1.0)
    loss = (nll * mask).sum() / n
    metrics = {"loss": loss, "loss_tokens": mask.sum()}
    for name, kinds in (("action", (KIND["action"],)), ("reasoning", (KIND["reasoning"],))):
        m = mask * jnp.isin(kind, jnp.asarray(kinds)).astype(jnp.float32)
        cnt = m.sum()
        metrics[f"{name}_loss"] = (nll * m).sum() / jnp.maximum(cnt, 1.0)
        metrics[f"{name}_acc"] = (correct * m).sum() / jnp.maximum(cnt, 1.0)
        metrics[f"{name}_tokens"] = cnt
    # Action accuracy per token position after the marker: with the VQ tokenizer the residual
    # level (0 = coarsest; the finer levels mostly encode the demonstrations' noise), with bins
    # the action dimension.

    is_act = kind == KIND["action"]
    count = jnp.cumsum(is_act.astype(jnp.int32), axis=1)
    if segment_ids is not None:  # the action tokens before each segment's start do not count
        seg = segment_ids[:, 1:]
        start = jnp.concatenate([jnp.ones_like(seg[:, :1], bool), seg[:, 1:] != seg[:, :-1]], axis=1)
        count = count - jax.lax.cummax(jnp.where(start, count - is_act, 0), axis=1)
    level = count - 1
    for k in range(NUM_ACTION_TOKENS):
        m = mask * (is_act & (level == k)).astype(jnp.float32)
        metrics[f"action_acc_l{k}"] = (correct * m).sum() / jnp.maximum(m.sum(), 1.0)
    return loss, metrics


class Trainer:
    """Owns the model (of the run's spec), mesh, optimizer and the jitted step of one training
    stage."""

    def __init__(self, cfg: Config, spec: RunSpec, steps: int, mesh, stage_start: int = 0):
        self.cfg = cfg
        self.spec = spec
        self.mesh = mesh
        self.stage_start = stage_start  # global step at which this stage's optimiser starts
        self.vocab = spec.vocab_size
        self.model = VLA(spec.model, vocab_size=self.vocab, image_size=spec.image_size)
        self.tx, self.schedule = make_optimizer(cfg, steps)
        s = spec.image_size
        dummy_img = jnp.zeros((1, s, s, 3), jnp.uint8)
        dummy_tok = jnp.zeros((1, 8), jnp.int32)
        self._init_args = (dummy_img, dummy_tok)
        abstract = jax.eval_shape(self.model.init, jax.random.PRNGKey(0), *self._init_args)
        self.param_shardings = param_shardings(abstract["params"], mesh, cfg.train.mesh)
        self.abstract_params = jax.tree_util.tree_map(
            lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
            nn.meta.unbox(abstract["params"]), self.param_shardings)
        self._step_fns: dict = {}

    # -- state -------------------------------------------------------------------------------
    def init_params(self, seed: int, keep_rows: Optional[int] = None):
        """Fresh parameters; with `model.init_from`, the LM's come from that Hugging Face
        checkpoint (embedding rows [0, keep_rows) copied, the rest new; see model.weights), and
        the towers' and projector's too when it is an OpenVLA / MiniVLA one; with
        `model.init_dinov2` / `model.init_siglip`, the towers' (model.tower_weights)."""

        def init(key):
            return nn.meta.unbox(self.model.init(key, *self._init_args))["params"]

        params = jax.jit(init, out_shardings=self.param_shardings)(jax.random.PRNGKey(seed))
        m = self.spec.model
        if not (m.init_from or m.init_dinov2 or m.init_siglip):
            return params

        keep = None
        if m.init_from:
            hf = read_hf_config(m.init_from)
            hf = prismatic_text_config(hf) if is_prismatic(hf) else hf
            keep = min(keep_rows or self.vocab, self.vocab, int(hf.get("vocab_size") or self.vocab))
        merged = {"params": params}
        for path, tree in load_pretrained(m, self.vocab, keep_rows=keep, seed=seed).items():
            merged = merge_params(merged, path, tree, what="/".join(path))  # now host numpy (checked)
            log.info("pretrained parameters loaded: %s", "/".join(path))
        merged = merged["params"]

        def place(value, sharding):  # every process holds the whole checkpoint: take its shards
            if isinstance(value, np.ndarray):
                return jax.make_array_from_callback(value.shape, sharding, lambda idx: value[idx])
            return value

        if keep is not None:
            log.info("model.init_from: %d of the LM's embedding rows kept", keep)
        return jax.tree_util.tree_map(place, merged, self.param_shardings)

    def init_state(self, params):
        opt_state = jax.jit(self.tx.init)(params)
        step = jax.device_put(jnp.zeros((), jnp.int32), replicated(self.mesh))
        return {"params": params, "opt_state": opt_state, "step": step}

    def abstract_state(self):
        """Shapes and shardings of the whole train state, without materialising it."""

        init = jax.jit(lambda p: self.init_state(p), in_shardings=(self.param_shardings,))
        compiled = init.lower(self.abstract_params).compile()
        shapes = jax.eval_shape(lambda p: self.init_state(p), self.abstract_params)
        shardings = compiled.output_shardings
        return jax.tree_util.tree_map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
                                      shapes, shardings)

    # -- step --------------------------------------------------------------------------------
    def step_fn(self, state_shardings, packed: bool = False):
        """The jitted train step (module-level `train_step` bound to this stage's model and
        optimiser), with explicit in/out shardings and the state donated; compiled once (per
        batch length). `packed`: for packed batches (data.packing), sharded along their group
        axis."""
        name = "packed" if packed else "step"
        if name not in self._step_fns:
            step = functools.partial(train_step, self.model, self.tx, self.schedule, self.cfg.train.grad_accum,
                                     self.stage_start)
            bs = {k: batch_sharding(self.mesh, nd) for k, nd in (PACKED_NDIM if packed else BATCH_NDIM).items()}
            self._step_fns[name] = jax.jit(step, in_shardings=(state_shardings, bs, replicated(self.mesh)),
                                           out_shardings=(state_shardings, replicated(self.mesh)),
                                           donate_argnums=(0,))
        return self._step_fns[name]


BATCH_NDIM = {"images": 4, "tokens": 2, "loss_mask": 2, "kind": 2}
# packed batches (data/packing.py): a leading group axis, sharded and split like the batch axis
PACKED_NDIM = {"images": 5, "tokens": 3, "loss_mask": 3, "kind": 3, "segment_ids": 3, "positions": 3,
               "image_slots": 3}


def batch_loss(model: VLA, params, batch: dict, rng=None):
    """(loss, metrics) of a batch, unpacked or packed (it has `segment_ids`); `rng` draws the
    training augmentation (None: as at inference)."""
    if "segment_ids" in batch:
        logits = model.apply({"params": params}, batch["images"], batch["tokens"], batch["segment_ids"],
                             batch["positions"], batch["image_slots"], crop_rng=rng, method=VLA.packed)
        flat = {k: batch[k].reshape(-1, batch[k].shape[-1]) for k in ("tokens", "loss_mask", "kind", "segment_ids")}
        return loss_and_metrics(logits, flat["tokens"], flat["loss_mask"], flat["kind"], flat["segment_ids"])
    logits = model.apply({"params": params}, batch["images"], batch["tokens"], batch["kind"] != 0, crop_rng=rng)
    return loss_and_metrics(logits, batch["tokens"], batch["loss_mask"], batch["kind"])


def metrics_fn(model: VLA):
    """jit(params, batch) -> the train step's teacher-forced metrics, without a gradient."""
    return jax.jit(lambda params, batch: batch_loss(model, params, batch)[1])


def train_step(model: VLA, tx, schedule, accum: int, stage_start: int, state: dict, batch: dict, rng):
    """One optimiser step: pure in (state, batch, rng) -> (state, metrics). `rng` draws the
    augmentation (model.crop_scale), per micro-batch under gradient accumulation (`accum`)."""
    params = state["params"]
    loss_fn = functools.partial(batch_loss, model)
    if accum == 1:
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, rng)
    else:
        micro = jax.tree_util.tree_map(lambda x: x.reshape(accum, x.shape[0] // accum, *x.shape[1:]), batch)
        micro["rng"] = jax.random.split(rng, accum)

        def body(carry, mb):
            g_acc, m_acc = carry
            mb = dict(mb)
            (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, mb.pop("rng"))
            return (jax.tree_util.tree_map(jnp.add, g_acc, g), jax.tree_util.tree_map(jnp.add, m_acc, m)), None

        zeros_g = jax.tree_util.tree_map(jnp.zeros_like, params)
        first = jax.tree_util.tree_map(lambda x: x[0], micro)
        m0 = jax.eval_shape(lambda: loss_fn(params, first)[1])
        zeros_m = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), m0)
        (grads, metrics), _ = jax.lax.scan(body, (zeros_g, zeros_m), micro)
        grads = jax.tree_util.tree_map(lambda g: g / accum, grads)
        metrics = jax.tree_util.tree_map(lambda m: m / accum, metrics)
    updates, opt_state = tx.update(grads, state["opt_state"], params)
    params = optax.apply_updates(params, updates)
    metrics["grad_norm"] = optax.tree.norm(grads)
    metrics["lr"] = schedule(state["step"] - stage_start)  # the optimiser's own count
    return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, metrics


# ----------------------------------------------------------------------------------------
# Main loop
# ----------------------------------------------------------------------------------------


def packing_groups(mesh, grad_accum: int) -> int:
    """This process's packing groups (data/packing.py): one per data*fsdp shard and micro-batch
    in all, so that a row gathers only its own device's (and micro-batch's) images."""
    groups = batch_divisor(mesh) * grad_accum
    if groups % jax.process_count():
        raise UserError(f"data.packing: the {groups} packing groups (data*fsdp={batch_divisor(mesh)} x "
                        f"train.grad_accum={grad_accum}) must divide among {jax.process_count()} processes; "
                        f"set data.packing=off")
    return groups // jax.process_count()


def peak_flops() -> Optional[float]:
    kind = jax.devices()[0].device_kind
    for k, v in PEAK_FLOPS.items():
        if k.lower() in kind.lower():
            return v
    return None


def train(cfg: Config, data_dir: Optional[str] = None, resume: bool = False,
          stop_after: Optional[int] = None) -> dict:
    """Run every stage of `cfg.recipe.name`; returns a summary (final metrics, paths).

    `stop_after` ends the run after that many global steps (used by tests to simulate an
    interruption; checkpoints are written as usual).
    """

    t_start = time.time()
    rname = cfg.recipe.name
    if rname not in RECIPES:
        raise UserError(f"recipe {rname!r} is not one of {', '.join(RECIPES)}")
    # Everything the config alone decides is checked before any data is built or anything written
    check_values(cfg)
    recipes.validate_recipe_config(cfg.recipe)
    validate_model_config(cfg.model)
    # the model's sizes, resolved: model.init_from's config.json gives the LM's (and a Prismatic one's
    # the towers' too), model.init_dinov2 / model.init_siglip's the towers'; read and checked here
    model_cfg = resolve_pretrained(cfg.model)
    validate_model_config(model_cfg)
    mesh = make_mesh(cfg.train.mesh)
    mult = recipes.batch_multiplier(rname)
    global_batch = cfg.train.batch_size * mult
    if global_batch % (batch_divisor(mesh) * cfg.train.grad_accum):
        raise UserError(f"train.batch_size={cfg.train.batch_size} (x{mult} for {rname}) must be divisible by "
                        f"data*fsdp={batch_divisor(mesh)} times train.grad_accum={cfg.train.grad_accum}")
    out = cfg.out or os.path.join("runs", rname)
    if os.path.exists(out) and not os.path.isdir(out):
        raise UserError(f"--out {out} is a file; give a directory for the run")
    cfg = cfg.replace(out=out)
    is_main = jax.process_index() == 0
    os.makedirs(out, exist_ok=True)
    run_lock = lock_run(out) if is_main else None  # held until train returns  # noqa: F841
    check_same_config_everywhere(cfg)

    if not (data_dir or cfg.data.path):  # the built-in default, with its held-out demonstrations
        data_dir = ensure_default_dataset(cfg)
        if not cfg.data.heldout_path:
            cfg = cfg.replace(data=dataclasses.replace(cfg.data, heldout_path=ensure_default_dataset(cfg, heldout=True)))
    data_dir = data_dir or cfg.data.path
    if not os.path.isdir(data_dir):
        raise UserError(f"--data {data_dir}: no such dataset directory")
    if cfg.data.heldout_path and not os.path.isfile(os.path.join(cfg.data.heldout_path, "info.json")):
        raise UserError(f"data.heldout_path={cfg.data.heldout_path}: no dataset there (no info.json); generate "
                        f"one, e.g. python -m ecot_jax.data.generate --seed 1 ... --out {cfg.data.heldout_path}")
    ds = open_dataset(data_dir)
    check_reasoning_coverage(ds, rname)
    cfg = cfg.replace(data=dataclasses.replace(cfg.data, path=os.path.abspath(data_dir)))
    img_h, img_w = ds.image_shape[:2]
    if img_h != img_w:
        raise UserError(f"dataset {data_dir} has {img_h}x{img_w} images; the model takes square images")
    if cfg.model.vision == "vit" and img_h % cfg.model.patch:
        raise UserError(f"dataset {data_dir} has {img_h}x{img_w} images, not a multiple of model.patch="
                        f"{cfg.model.patch}: the ViT's patches tile the image")
    if cfg.sim.image_size != img_h:
        log.info("dataset images are %dx%d: the model takes %d x %d images (sim.image_size=%d is the camera's "
                 "resolution when data is generated)", img_h, img_w, img_h, img_h, cfg.sim.image_size)
    if cfg.model.init_from:
        log.info("model.init_from=%s: LM sizes from its config.json (width %d, depth %d, heads %d/%d, mlp %d)",
                 cfg.model.init_from, model_cfg.width, model_cfg.depth, model_cfg.heads, model_cfg.kv_heads,
                 model_cfg.mlp)
        if not cfg.tokenizer.text_path:
            log.warning("model.init_from without tokenizer.text_path: the checkpoint's embedding rows are kept "
                        "for the ids of a BPE fitted on this dataset, which are not the checkpoint's tokens; set "
                        "tokenizer.text_path to the checkpoint's tokenizer.json to keep its vocabulary")
    for kind in vision_towers(model_cfg):
        t = getattr(model_cfg, kind)
        log.info("model.vision=%s: %s tower width %d, depth %d (the VLA uses %d blocks), heads %d, mlp %d, patch %d, "
                 "at %d x %d", model_cfg.vision, kind, t.width, t.depth, t.depth - 1, t.heads, t.mlp, t.patch,
                 t.image_size, t.image_size)

    # Everything that can refuse the run is checked before OUT is written to: a refused or
    # mismatched resume leaves an existing run's assets and config as they were.
    mngr = checkpoint_manager(out, cfg)
    start_step = 0
    latest = mngr.latest_step()
    if not resume and latest is not None:
        raise UserError(f"{out}/checkpoints already holds step {latest}; pass --resume to continue "
                        f"or choose another --out")
    if resume and latest is None:
        log.info("--resume: no checkpoint in %s/checkpoints, starting from scratch", out)
    if resume and latest is not None:
        start_step = int(latest)
        check_resume_config(out, cfg)

    try:
        toks = prepare_tokenizers(cfg, ds, data_dir, out)
    except FileNotFoundError as e:  # tokenizer.text_path / vq_path naming no tokenizer
        raise UserError(f"tokenizer: {e}") from None
    except ValueError as e:
        if not (cfg.tokenizer.text_path or cfg.tokenizer.vq_path):
            raise
        raise UserError(f"tokenizer (tokenizer.text_path / tokenizer.vq_path): {e}") from None
    spec = RunSpec(image_size=int(img_h), text_vocab=int(toks.text.vocab_size),
                   vocab_size=padded_vocab(toks.text.vocab_size), model=model_cfg)
    # --resume continues from the newest checkpoint that restores (a damaged newer step is warned
    # about and set aside: runs.restore_train_state); the train state's shapes and shardings are
    # every stage's, so any stage's trainer gives them
    state = None
    if start_step > 0:
        abstract = Trainer(cfg, spec, cfg.train.steps, mesh).abstract_state()
        start_step, state = restore_train_state(mngr, out, abstract)
        log.info("resuming from step %d", start_step)
    if is_main:
        write_assets(out, cfg, toks, ds, spec)
        log.info("dataset %s (%d steps, %d episodes); config saved to %s", data_dir, len(ds), ds.num_episodes,
                 os.path.join(out, "config.yaml"))

    stages = recipes.stages(rname, cfg.train, cfg.recipe)
    log.info("recipe %s: stages %s; global batch %d; mesh %s", rname, stages, global_batch, describe_mesh(mesh))

    mlog = MetricsLog(out, cfg, start_step, enabled=is_main, t_start=t_start)
    pf = peak_flops()
    n_img = num_patches(spec.model, spec.image_size)

    summary: dict = {"out": out, "recipe": rname, "stages": stages}
    stage_start = 0
    last_metrics: dict = {}
    last_heldout: dict = {}
    try:
        for stage_idx, (stage_name, stage_steps) in enumerate(stages):
            stage_end = stage_start + stage_steps
            if start_step >= stage_end and stage_idx < len(stages) - 1:
                stage_start = stage_end
                continue
            trainer = Trainer(cfg, spec, stage_steps, mesh, stage_start=stage_start)
            abstract = trainer.abstract_state()
            state_sh = jax.tree_util.tree_map(lambda a: a.sharding, abstract)
            if state is None:  # a fresh run (a resumed one restored its state above)
                state = trainer.init_state(trainer.init_params(cfg.train.seed, keep_rows=toks.text.bpe_vocab_size))
            if int(state["step"]) == stage_start and stage_idx > 0:
                # New stage (pretrain stage 2): parameters carry over, the optimiser starts fresh.
                log.info("stage %s: fresh optimiser from the previous stage's parameters", stage_name)
                fresh = trainer.init_state(state["params"])
                state = {"params": state["params"], "opt_state": fresh["opt_state"], "step": state["step"]}
            state = jax.device_put(state, state_sh)
            pack = recipes.packing(rname, cfg.data.packing, cudnn=uses_cudnn_attention(spec.model), stage=stage_name)
            pack_groups = packing_groups(mesh, cfg.train.grad_accum) if pack else 1
            step_fn = trainer.step_fn(state_sh, packed=pack)
            layout_fn = recipes.make_layout_fn(rname, toks.text, cfg.recipe, stage=stage_name)
            local_start = int(state["step"]) - stage_start
            loader = Loader(ds, layout_fn, batch_size=global_batch, seed=cfg.train.seed * 1000 + stage_idx,
                            buckets=cfg.recipe.buckets, max_len=cfg.recipe.max_len, action_codes=toks.action_codes,
                            process_index=jax.process_index(), process_count=jax.process_count(),
                            prefetch=cfg.data.prefetch, start_step=local_start,
                            drop_no_reasoning=recipes.drops_unannotated(cfg.data.drop_no_reasoning, rname, stage_name), pad_id=toks.text.pad_id,
                            chunk=cfg.data.chunk, group_steps=cfg.data.group_by_length,
                            bucket_sync=bucket_sync if jax.process_count() > 1 else None,
                            pack=pack, pack_groups=pack_groups, image_tokens=n_img, pack_length=cfg.data.pack_length)
            if pack and is_main:
                log.info("packing several samples per row (data.packing=%s), %d group(s) of rows", cfg.data.packing,
                         pack_groups * jax.process_count())
            heldout = None
            if cfg.data.heldout_path and remaining_steps(stage_steps, local_start, stop_after, stage_start) > 0:
                heldout = HeldoutEval(cfg.data.heldout_path, cfg, toks, ds.stats, layout_fn, trainer.model, mesh,
                                      cfg.train.eval_samples, global_batch,
                                      drop_no_reasoning=recipes.drops_unannotated(cfg.data.drop_no_reasoning, rname,
                                                                                  stage_name))
            eval_every = cfg.train.eval_every or cfg.train.ckpt_every
            remaining = remaining_steps(stage_steps, local_start, stop_after, stage_start)
            bar = tqdm(total=stage_steps, initial=local_start, desc=f"{rname}:{stage_name}", disable=not is_main,
                       dynamic_ncols=True, mininterval=2.0)
            it = iter(loader)
            t_last, n_last, tok_last, real_last = time.perf_counter(), 0, 0, 0
            for _ in range(remaining):
                lstep, batch = next(it)  # a sample too long for recipe.max_len: errors.LayoutError
                gstep = stage_start + lstep
                gbatch = host_local_to_global(batch, mesh)
                rng = jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), gstep)
                state, metrics = step_fn(state, gbatch, rng)
                n_last += 1
                packed = "segment_ids" in batch
                seq = batch["tokens"].shape[-1] if packed else n_img + batch["tokens"].shape[1]  # per row
                tok_last += (batch["tokens"].size * jax.process_count() if packed else global_batch * seq)
                real_last += (loader.last_info["real_tokens"] + (0 if packed else loader.local_batch_size * n_img)
                              ) * jax.process_count()
                done = gstep + 1
                logs = done % cfg.train.log_every == 0 or lstep + 1 == stage_steps
                rec = {"step": done, "stage": stage_name}
                if logs:
                    m = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    dt = (time.perf_counter() - t_last) / max(n_last, 1)
                    # tokens_per_s: the positions computed (pad too: MFU's); real_tokens_per_s: the
                    # samples' own image and text tokens
                    rec.update(**m, step_time=dt, samples_per_s=global_batch / dt, tokens_per_s=tok_last / n_last / dt,
                               real_tokens_per_s=real_last / n_last / dt, padding_fraction=loader.padding_fraction)
                    fpt = model_flops_per_token(spec.model, seq, trainer.vocab, spec.image_size)
                    if packed:  # a packed row holds several images: their ViT cost on its tokens
                        lm_fpt = model_flops_per_token(spec.model, seq, trainer.vocab)
                        fpt = lm_fpt + (fpt - lm_fpt) * loader.local_batch_size / loader.last_info["rows"]
                    if pf:
                        rec["mfu"] = rec["tokens_per_s"] * fpt / (pf * jax.device_count())
                if heldout is not None and (done % eval_every == 0 or lstep + 1 == stage_steps):
                    # in the same record as the step's training metrics (when it logs them); its
                    # time is left out of the step times
                    t_eval = time.perf_counter()
                    hm = last_heldout = heldout(state["params"])
                    t_last += time.perf_counter() - t_eval
                    rec.update({f"heldout_{k}": v for k, v in hm.items()})
                    if is_main:
                        log.info("step %d held-out (%s): %s, loss %.4f", done,
                                 os.path.basename(heldout.path.rstrip("/")), action_summary(hm), hm["loss"])
                if len(rec) > 2:
                    mlog.write(rec)
                if logs:
                    last_metrics = rec
                    # the headline action metric is the first action token's accuracy: the finer VQ
                    # levels are easy to predict and their average hides a policy that learned nothing
                    post = {"loss": f"{m['loss']:.3f}"}
                    if m.get("action_tokens", 1):
                        post["first_act"] = f"{m['action_acc_l0']:.2f}"
                    bar.set_postfix(post, refresh=False)
                    if is_main and (done % (cfg.train.log_every * 5) == 0 or lstep + 1 == stage_steps):
                        log.info("step %d %s loss %.4f (reasoning %.4f, action %.4f) %s reasoning acc %.3f | %.1f "
                                 "samples/s", done, stage_name, m["loss"], m["reasoning_loss"], m["action_loss"],
                                 action_summary(m), m["reasoning_acc"], rec["samples_per_s"])
                    t_last, n_last, tok_last, real_last = time.perf_counter(), 0, 0, 0
                if done % cfg.train.ckpt_every == 0 or lstep + 1 == stage_steps:
                    mngr.save(done, args=ocp.args.StandardSave(state))
                bar.update(1)
            bar.close()
            loader.close()
            stage_start = stage_end
            if stop_after is not None and int(state["step"]) >= stop_after:
                break
    except KeyboardInterrupt:
        # Ctrl-C: let a checkpoint that is being written finish (a second Ctrl-C abandons it;
        # the previous checkpoint stays intact either way), so that --resume loses no more
        # than the steps since it
        if is_main:
            log.warning("interrupted: finishing the checkpoint being saved, then stopping (resume with --resume)")
        mngr.wait_until_finished()
        raise
    mngr.wait_until_finished()
    mlog.close()
    summary["final_step"] = int(state["step"]) if state is not None else start_step
    # a resumed run that had already finished logs nothing new: report its last logged metrics
    summary["metrics"] = last_metrics or mlog.last
    if last_heldout:
        summary["heldout"] = last_heldout  # the last held-out teacher-forced metrics
    summary["checkpoint_dir"] = os.path.join(out, "checkpoints")
    summary["wall_time_s"] = time.time() - t_start  # this call's (a resumed run: since the resume)
    summary["run_wall_time_s"] = mlog.elapsed()  # the run's, over all its calls
    if is_main:
        atomic_write_text(os.path.join(out, "train_summary.json"), json.dumps(summary, indent=1, default=str))
    return summary


def action_summary(m: dict) -> str:
    """The action part of a log line: the first action token's accuracy (the headline) and all
    action tokens'; a stage without action tokens (pretrain's reasoning stage) says so."""
    if not m.get("action_tokens", 1):
        return "no action tokens in this stage"
    return f"first action token acc {m['action_acc_l0']:.3f} (all action tokens {m['action_acc']:.3f})"


def remaining_steps(stage_steps: int, local_start: int, stop_after: Optional[int], stage_start: int) -> int:
    """Steps a stage still runs in this call (`stop_after`: the global step to stop at)."""
    n = stage_steps - local_start
    return n if stop_after is None else min(n, max(0, stop_after - (stage_start + local_start)))


def build_parser():
    p = make_parser("python -m ecot_jax.train", "Train a VLA policy with an ECoT-Lite recipe.")
    p.add_argument("--recipe", default=None, choices=RECIPES, help="training recipe (default: recipe.name)")
    p.add_argument("--data", default=None, metavar="DIR", help="dataset dir (default: the cached built-in one)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in OUT")
    p.add_argument("--coordinator", default=None, help="multi-process: coordinator host:port")
    p.add_argument("--num-processes", type=int, default=None, help="multi-process: number of processes")
    p.add_argument("--process-id", type=int, default=None, help="multi-process: this process's id")
    p.add_argument("--init-timeout", type=float, default=DEFAULT_INIT_TIMEOUT, metavar="SECONDS",
                   help="multi-process: how long a process waits for the coordinator and the other processes "
                        "before it stops with an error")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # tests: simulate a kill
    return p


@main_wrapper
def main(argv=None):
    args = build_parser().parse_args(argv)

    maybe_initialize_distributed(args.coordinator, args.num_processes, args.process_id,
                                 init_timeout=args.init_timeout)
    extra = [f"recipe.name={args.recipe}"] if args.recipe else []
    cfg = resolve_config(args, extra, echo=True)
    summary = train(cfg, data_dir=args.data, resume=args.resume, stop_after=args.stop_after)
    m = summary.get("metrics", {})

    if jax.process_index() == 0:  # the other processes print only warnings
        held = summary.get("heldout") or {}
        print(f"done: {summary['final_step']} steps, loss {m.get('loss', float('nan')):.4f}, first action token acc "
              f"{m.get('action_acc_l0', float('nan')):.3f}"
              + (f" ({held['action_acc_l0']:.3f} held-out)" if "action_acc_l0" in held else "")
              + f"; checkpoints in {summary['checkpoint_dir']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
