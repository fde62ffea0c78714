"""Residual VQ-VAE action tokenizer (MiniVLA-style): a 10 x 7 chunk of normalised actions <-> 7 codes.

An MLP encoder maps the flattened chunk to a latent vector; a residual quantiser with
`vq_levels` codebooks of `vq_codes` entries quantises it level by level (each level
quantises what the previous levels left); an MLP decoder maps the summed code vectors back
to the chunk. Loss: L1 reconstruction + `vq_commitment` x commitment; the codebooks are
exponential moving averages (decay `vq_ema_decay`) of the residuals assigned to them, with
optional restarts of codes that fell out of use (`vq_dead_code_restart`; MiniVLA has none).

    vq, metrics = VQTokenizer.fit(chunks, cfg.tokenizer)   # chunks: float[N, 10, 7], normalised
    codes = vq.encode(chunks)                              # int32[N, 7], one jitted call
    chunks_back = vq.decode(codes)                         # float32[N, 10, 7]
    vq.save("out/vq"); vq = VQTokenizer.load("out/vq")

Command line: `python -m ecot_jax.tokenize.vq --data DIR_OR_NPY --out DIR [--set tokenizer.vq_steps=...]`
writes the VQ, `metrics.json` (held-out errors, codebook usage) and `action_stats.json`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from functools import partial
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm import tqdm

from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import Config, TokenizerConfig
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_write_json
from ecot_jax.tokenize.bins import compute_action_stats, normalize

CONFIG_FILE = "vq_config.json"
PARAMS_DIR = "params"
FORMAT_VERSION = 1
_STEPS_PER_CALL = 50  # optimiser steps fused into one jitted lax.scan call
_EVAL_BATCH = 8192  # chunks per jitted call when computing metrics

Params = dict  # {"encoder": [{"w","b"}...], "decoder": [...], "codebooks": f32[L, K, D]}


# --------------------------------------------------------------------------------------
# Model: pure functions of (params, inputs)
# --------------------------------------------------------------------------------------


def _dense_init(key, n_in: int, n_out: int) -> dict:
    # Orthogonal weights, zero biases (VQ-BeT's / MiniVLA's `weights_init_encoder`).
    return {"w": jax.nn.initializers.orthogonal()(key, (n_in, n_out), jnp.float32),
            "b": jnp.zeros((n_out,), jnp.float32)}


def _mlp_init(key, sizes: list[int]) -> list[dict]:
    keys = jax.random.split(key, len(sizes) - 1)
    return [_dense_init(k, a, b) for k, a, b in zip(keys, sizes[:-1], sizes[1:])]


def _mlp(layers: list[dict], x: jax.Array) -> jax.Array:
    for i, layer in enumerate(layers):
        x = x @ layer["w"] + layer["b"]
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def init_params(key: jax.Array, cfg: TokenizerConfig, chunk_len: int = 10, action_dim: int = 7) -> Params:
    """Random parameters: encoder/decoder MLPs (two hidden layers of `vq_hidden`) and codebooks."""
    k_enc, k_dec, k_cb = jax.random.split(key, 3)
    n_in, h, d = chunk_len * action_dim, cfg.vq_hidden, cfg.vq_latent
    return {"encoder": _mlp_init(k_enc, [n_in, h, h, d]),
            "decoder": _mlp_init(k_dec, [d, h, h, n_in]),
            "codebooks": jax.random.normal(k_cb, (cfg.vq_levels, cfg.vq_codes, d), jnp.float32)}


def _nearest(codebook: jax.Array, x: jax.Array) -> jax.Array:
    """Index of the nearest codebook row for each row of x (squared L2)."""
    d2 = (jnp.sum(codebook * codebook, -1)[None, :] - 2.0 * (x @ codebook.T))
    return jnp.argmin(d2, axis=-1).astype(jnp.int32)


def quantize(codebooks: jax.Array, z: jax.Array):
    """Residual quantisation of latents z[N, D] -> (quantized[N, D], codes int32[N, L], residuals[N, L, D]).

    `residuals[:, l]` is the input of level l (what levels < l left unexplained).
    """
    residual, quantized = z, jnp.zeros_like(z)
    codes, residuals = [], []
    for level in range(codebooks.shape[0]):
        idx = _nearest(codebooks[level], residual)
        q = codebooks[level][idx]
        residuals.append(residual)
        codes.append(idx)
        quantized = quantized + q
        residual = residual - q
    return quantized, jnp.stack(codes, 1), jnp.stack(residuals, 1)


def _check_chunks(chunks, shape: tuple[int, int]) -> jax.Array:
    chunks = jnp.asarray(chunks, jnp.float32)
    if chunks.ndim != 3 or tuple(chunks.shape[1:]) != tuple(shape):
        raise ValueError(f"expected action chunks of shape [N, {shape[0]}, {shape[1]}], got {tuple(chunks.shape)}")
    return chunks


@jax.jit
def encode_chunks(params: Params, chunks: jax.Array) -> jax.Array:
    """Normalised chunks [N, T, A] -> codes int32[N, L] (pure; usable inside other jitted code)."""
    z = _mlp(params["encoder"], chunks.reshape(chunks.shape[0], -1))
    return quantize(params["codebooks"], z)[1]


def _decode_latent(params: Params, quantized: jax.Array, chunk_shape) -> jax.Array:
    return _mlp(params["decoder"], quantized).reshape((quantized.shape[0],) + tuple(chunk_shape))


@partial(jax.jit, static_argnames="chunk_shape")
def decode_codes(params: Params, codes: jax.Array, chunk_shape: tuple[int, int] = (10, 7)) -> jax.Array:
    """Codes int32[N, L] -> normalised chunks float32[N, T, A] (codes are clipped to the codebook)."""
    cb = params["codebooks"]
    codes = jnp.clip(jnp.asarray(codes, jnp.int32), 0, cb.shape[1] - 1)
    quantized = jnp.sum(cb[jnp.arange(cb.shape[0])[None, :], codes], axis=1)
    return _decode_latent(params, quantized, chunk_shape)


@partial(jax.jit, static_argnames="chunk_shape")
def reconstruct(params: Params, chunks: jax.Array, chunk_shape: tuple[int, int] = (10, 7)):
    """(codes, reconstruction) of chunks in one pass."""
    z = _mlp(params["encoder"], chunks.reshape(chunks.shape[0], -1))
    quantized, codes, _ = quantize(params["codebooks"], z)
    return codes, _decode_latent(params, quantized, chunk_shape)


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------


def _optimizer(cfg: TokenizerConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.vq_lr)


def _trainable(params: Params) -> dict:
    return {"encoder": params["encoder"], "decoder": params["decoder"]}


def _loss_fn(trainable: dict, codebooks: jax.Array, x: jax.Array, commitment: float, commit_to: str):
    """L1 reconstruction + commitment * commitment error.

    commit_to="each_level" (MiniVLA / ResidualVQ): sum over levels of mean (level input - its
    code)^2; "final": mean (latent - summed codes)^2 (no pull towards any single level's codes).

    Returns (loss, (metrics, codes, residuals)); codes/residuals feed the EMA update.
    """
    n = x.shape[0]
    z = _mlp(trainable["encoder"], x.reshape(n, -1))
    cb = jax.lax.stop_gradient(codebooks)
    quantized, codes, residuals = quantize(cb, jax.lax.stop_gradient(z))
    # Straight-through: the decoder sees the codes, gradients flow to the encoder as if z.
    zq = z + jax.lax.stop_gradient(quantized - z)
    x_hat = _mlp(trainable["decoder"], zq).reshape(x.shape)
    recon = jnp.mean(jnp.abs(x - x_hat))
    # Level l's input is z minus the codes of levels < l; its commitment error is z minus levels <= l.
    if commit_to == "final":
        commit = jnp.mean((z - quantized) ** 2)
    else:
        picked = cb[jnp.arange(cb.shape[0])[None, :], codes]  # [N, L, D]
        commit = jnp.sum(jnp.mean((z[:, None, :] - jnp.cumsum(picked, axis=1)) ** 2, axis=(0, 2)))
    loss = recon + commitment * commit
    return loss, ({"loss": loss, "l1": recon, "commit": commit}, codes, residuals)


def _ema_update(state: dict, codes: jax.Array, residuals: jax.Array, key: jax.Array, cfg: TokenizerConfig):
    """EMA codebook update from the batch's level inputs, then (optionally) dead-code restarts.

    Returns (state, number of dead codes per level).
    """
    levels, k, _ = state["params"]["codebooks"].shape
    decay = cfg.vq_ema_decay
    # per-code counts and sums as one-hot contractions rather than scatter-adds: XLA:GPU's
    # scatter-add serialises on codes that many inputs share (openxla/xla#46225)
    onehot = jax.nn.one_hot(codes, k, dtype=jnp.float32)  # [N, L, K]
    counts = jnp.sum(onehot, axis=0)  # [L, K]
    sums = jnp.einsum("nlk,nld->lkd", onehot, residuals.astype(jnp.float32),
                      precision=jax.lax.Precision.HIGHEST)
    cluster = decay * state["ema_count"] + (1.0 - decay) * counts
    embed_sum = decay * state["ema_sum"] + (1.0 - decay) * sums
    total = jnp.sum(cluster, -1, keepdims=True)
    eps = 1e-5
    smoothed = (cluster + eps) / (total + k * eps) * total  # Laplace smoothing (VQ-VAE-2)
    codebooks = embed_sum / smoothed[..., None]
    if cfg.vq_dead_code_restart:
        thr = cfg.vq_dead_threshold
        dead = cluster < thr  # [L, K]
        pick = jax.random.randint(key, (levels, k), 0, residuals.shape[0])
        samples = residuals[pick, jnp.arange(levels)[:, None]]  # [L, K, D]: inputs of level l
        codebooks = jnp.where(dead[..., None], samples, codebooks)
        embed_sum = jnp.where(dead[..., None], samples * thr, embed_sum)
        cluster = jnp.where(dead, thr, cluster)
    else:
        dead = cluster < 1e-3
    params = dict(state["params"], codebooks=codebooks)
    return dict(state, params=params, ema_count=cluster, ema_sum=embed_sum), jnp.sum(dead, -1)


def init_codebooks_from_data(params: Params, x: jax.Array, key: jax.Array) -> Params:
    """Set each level's codebook to random level inputs of the batch x (data-dependent init)."""
    z = _mlp(params["encoder"], x.reshape(x.shape[0], -1))
    codebooks = params["codebooks"]
    levels, k, _ = codebooks.shape
    residual, new = z, []
    for level, lk in enumerate(jax.random.split(key, levels)):
        pick = jax.random.choice(lk, z.shape[0], (k,), replace=z.shape[0] < k)
        cb = residual[pick]
        new.append(cb)
        residual = residual - cb[_nearest(cb, residual)]
    return dict(params, codebooks=jnp.stack(new))


def init_train_state(key: jax.Array, cfg: TokenizerConfig, train_chunks: jax.Array) -> dict:
    """params (codebooks initialised from data), Adam state, EMA counts/sums, step."""
    k_init, k_cb, k_batch = jax.random.split(key, 3)
    chunk_len, action_dim = train_chunks.shape[1:]
    params = init_params(k_init, cfg, chunk_len, action_dim)
    idx = jax.random.randint(k_batch, (max(cfg.vq_batch, cfg.vq_codes),), 0, train_chunks.shape[0])
    params = init_codebooks_from_data(params, train_chunks[idx], k_cb)
    return dict(params=params, opt_state=_optimizer(cfg).init(_trainable(params)),
                ema_count=jnp.ones(params["codebooks"].shape[:2], jnp.float32),
                ema_sum=jnp.copy(params["codebooks"]), step=jnp.zeros((), jnp.int32))


def _train_step(state: dict, key: jax.Array, data: jax.Array, cfg: TokenizerConfig):
    k_batch, k_restart = jax.random.split(key)
    x = data[jax.random.randint(k_batch, (cfg.vq_batch,), 0, data.shape[0])]
    params = state["params"]
    trainable = _trainable(params)
    grads, (metrics, codes, residuals) = jax.grad(_loss_fn, has_aux=True)(
        trainable, params["codebooks"], x, cfg.vq_commitment, cfg.vq_commit_to)
    updates, opt_state = _optimizer(cfg).update(grads, state["opt_state"], trainable)
    trainable = optax.apply_updates(trainable, updates)
    state = dict(state, params=dict(params, **trainable), opt_state=opt_state, step=state["step"] + 1)
    # The codebooks are not learned by SGD: EMA of the residuals assigned to each code.
    state, dead = _ema_update(state, codes, residuals, k_restart, cfg)
    metrics["dead_codes"] = dead
    return state, metrics


@partial(jax.jit, static_argnames=("cfg", "n_steps"), donate_argnums=(0,))
def train_steps(state: dict, key: jax.Array, data: jax.Array, cfg: TokenizerConfig, n_steps: int):
    """`n_steps` optimiser steps in one call (lax.scan); returns (state, metrics of the last step)."""
    keys = jax.random.split(key, n_steps)
    state, metrics = jax.lax.scan(lambda s, k: _train_step(s, k, data, cfg), state, keys)
    return state, jax.tree.map(lambda m: m[-1], metrics)


def split_holdout(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, heldout_idx): a seeded random split; at least one of each when fraction > 0."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"vq_holdout must be in [0, 1), got {fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_hold = 0 if fraction == 0 else min(n - 1, max(1, int(round(fraction * n))))
    return np.sort(perm[n_hold:]), np.sort(perm[:n_hold])


def _check_cfg(cfg: TokenizerConfig) -> None:
    """Raise ValueError naming every invalid VQ setting and what is valid."""
    checks = [("vq_latent", cfg.vq_latent >= 1, ">= 1"), ("vq_hidden", cfg.vq_hidden >= 1, ">= 1"),
              ("vq_levels", cfg.vq_levels >= 1, ">= 1"), ("vq_codes", cfg.vq_codes >= 2, ">= 2"),
              ("vq_batch", cfg.vq_batch >= 1, ">= 1"), ("vq_steps", cfg.vq_steps >= 0, ">= 0"),
              ("vq_lr", cfg.vq_lr > 0, "> 0"), ("vq_ema_decay", 0.0 <= cfg.vq_ema_decay < 1.0, "in [0, 1)"),
              ("vq_commitment", cfg.vq_commitment >= 0, ">= 0"),
              ("vq_dead_threshold", cfg.vq_dead_threshold >= 0, ">= 0"),
              ("vq_commit_to", cfg.vq_commit_to in ("each_level", "final"), "each_level or final")]
    bad = [f"tokenizer.{name}={getattr(cfg, name)!r} (must be {want})" for name, ok, want in checks if not ok]
    if bad:
        raise ValueError("invalid VQ config: " + "; ".join(bad))


# --------------------------------------------------------------------------------------
# The tokenizer value
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class VQTokenizer:
    """Trained residual VQ: `params` pytree + the config and chunk shape it was built with."""

    params: Params
    config: TokenizerConfig
    chunk_len: int = 10
    action_dim: int = 7
    stats: Optional[Mapping[str, Any]] = None  # action stats of the data it was trained on, if known

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return (self.chunk_len, self.action_dim)

    @property
    def num_tokens(self) -> int:
        """Tokens per chunk (= vq_levels)."""
        return int(self.params["codebooks"].shape[0])

    @property
    def num_codes(self) -> int:
        return int(self.params["codebooks"].shape[1])

    @classmethod
    def init(cls, key: jax.Array, cfg: TokenizerConfig, chunk_len: int = 10, action_dim: int = 7) -> "VQTokenizer":
        """An untrained VQ (random weights and codebooks)."""
        _check_cfg(cfg)
        return cls(init_params(key, cfg, chunk_len, action_dim), cfg, chunk_len, action_dim)

    def encode(self, chunks) -> jax.Array:
        """Normalised chunks [N, T, A] -> codes int32[N, L] (one jitted call)."""
        return encode_chunks(self.params, _check_chunks(chunks, self.chunk_shape))

    def decode(self, codes) -> jax.Array:
        """Codes int32[N, L] -> normalised chunks float32[N, T, A] (one jitted call)."""
        codes = jnp.asarray(codes)
        if codes.ndim != 2 or codes.shape[1] != self.num_tokens:
            raise ValueError(f"expected codes of shape [N, {self.num_tokens}], got {tuple(codes.shape)}")
        return decode_codes(self.params, codes, self.chunk_shape)

    # -- training ----------------------------------------------------------------------
    @classmethod
    def fit(cls, chunks, cfg: TokenizerConfig, progress: bool = True,
            stats: Optional[Mapping[str, Any]] = None,
            gripper_dim: Optional[int] = -1, successor: Optional[np.ndarray] = None) -> tuple["VQTokenizer", dict]:
        """Train on normalised chunks [N, T, A]; returns (VQ, held-out metrics + training summary).
        `gripper_dim`: the action dimension whose sign is the gripper command (None: no gripper).
        `successor` (bool[N-1]: chunk i+1 is the next step's chunk in the same episode) adds
        `level0` metrics of how the first code partitions the data (`code_structure`)."""
        _check_cfg(cfg)
        chunks = np.asarray(chunks, np.float32)
        if chunks.ndim != 3:
            raise ValueError(f"expected action chunks of shape [N, T, A], got {chunks.shape}")
        if not np.all(np.isfinite(chunks)):
            raise ValueError("action chunks contain NaN or inf")
        if chunks.shape[0] < 2:
            raise ValueError(f"need at least 2 chunks to train a VQ, got {chunks.shape[0]}")
        train_idx, held_idx = split_holdout(chunks.shape[0], cfg.vq_holdout, cfg.vq_seed)
        train = jax.device_put(chunks[train_idx])
        key = jax.random.PRNGKey(cfg.vq_seed)
        k_init, k_train = jax.random.split(key)
        state = init_train_state(k_init, cfg, train)
        t0 = time.perf_counter()
        bar = None
        if progress:
            bar = tqdm(total=cfg.vq_steps, desc="vq", unit="step", dynamic_ncols=True)
        done, metrics, call = 0, {}, 0
        while done < cfg.vq_steps:
            n = min(_STEPS_PER_CALL, cfg.vq_steps - done)
            state, metrics = train_steps(state, jax.random.fold_in(k_train, call), train, cfg, n)
            done += n
            call += 1
            if bar is not None:
                m = jax.device_get(metrics)
                bar.update(n)
                bar.set_postfix(l1=f"{float(m['l1']):.4f}", commit=f"{float(m['commit']):.4f}",
                                dead=int(np.sum(m["dead_codes"])))
        jax.block_until_ready(state["params"])
        train_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        vq = cls(state["params"], cfg, int(chunks.shape[1]), int(chunks.shape[2]), stats)
        eval_chunks = chunks[held_idx] if len(held_idx) else chunks[train_idx]
        out = compute_metrics(vq, eval_chunks, gripper_dim=gripper_dim)
        out["split"] = "heldout" if len(held_idx) else "train"
        out["level0"] = code_structure(vq, chunks, successor)
        m = jax.device_get(metrics) if metrics else {}
        out["train"] = {"steps": cfg.vq_steps, "seconds": train_s,
                        "steps_per_s": cfg.vq_steps / train_s if train_s > 0 else None,
                        "n_train": int(len(train_idx)), "n_heldout": int(len(held_idx)),
                        "final_l1": float(m["l1"]) if m else None,
                        "final_commit": float(m["commit"]) if m else None,
                        "final_dead_codes": [int(v) for v in m["dead_codes"]] if m else None,
                        "dead_code_restart": cfg.vq_dead_code_restart}
        return vq, out

    # -- persistence -------------------------------------------------------------------
    def save(self, directory: str) -> None:
        """orbax params in `directory/params`, then `vq_config.json` (written last, atomically)."""

        directory = os.path.abspath(directory)
        os.makedirs(directory, exist_ok=True)
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(os.path.join(directory, PARAMS_DIR), self.params, force=True)
        ckptr.wait_until_finished()
        ckptr.close()
        meta = {"format_version": FORMAT_VERSION, "chunk_len": self.chunk_len, "action_dim": self.action_dim,
                "tokenizer": dataclasses.asdict(self.config),
                "stats": _plain(self.stats) if self.stats is not None else None}
        atomic_write_json(os.path.join(directory, CONFIG_FILE), meta, indent=1, newline=True)

    @classmethod
    def load(cls, directory: str) -> "VQTokenizer":
        """Load a directory written by `save` (or by the VQ command)."""

        directory = os.path.abspath(os.fspath(directory))
        cfg_path = os.path.join(directory, CONFIG_FILE)
        if not os.path.isfile(cfg_path):
            raise FileNotFoundError(f"no VQ tokenizer at {directory!r}: {CONFIG_FILE} is missing (train one with "
                                    f"`python -m ecot_jax.tokenize.vq --data DIR --out {directory}`)")
        with open(cfg_path) as f:
            meta = json.load(f)
        cfg = Config.from_dict({"tokenizer": meta["tokenizer"]}).tokenizer
        chunk_len, action_dim = int(meta["chunk_len"]), int(meta["action_dim"])
        abstract = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg, chunk_len, action_dim))
        # Restore onto this process's first device (a checkpoint written by another process or
        # machine names devices that may not exist here).
        local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=local), abstract)
        ckptr = ocp.StandardCheckpointer()
        params = ckptr.restore(os.path.join(directory, PARAMS_DIR), abstract)
        ckptr.close()
        return cls(params, cfg, chunk_len, action_dim, meta.get("stats"))


def _plain(x):
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)) or hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    return x


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------


def _reconstruct_all(vq: VQTokenizer, chunks: np.ndarray):
    """(codes, reconstruction) of all chunks, in fixed-size padded jitted calls."""
    n = chunks.shape[0]
    bs = min(_EVAL_BATCH, n)
    codes, recs = [], []
    for start in range(0, n, bs):
        part = chunks[start:start + bs]
        pad = bs - part.shape[0]
        if pad:
            part = np.concatenate([part, np.zeros((pad,) + part.shape[1:], part.dtype)])
        c, r = jax.device_get(reconstruct(vq.params, jnp.asarray(part), vq.chunk_shape))
        codes.append(c[: bs - pad])
        recs.append(r[: bs - pad])
    return np.concatenate(codes), np.concatenate(recs)


def compute_metrics(vq: VQTokenizer, heldout_chunks, gripper_dim: Optional[int] = -1) -> dict:
    """Reconstruction and codebook metrics on normalised chunks [N, T, A].

    l1/mse: mean absolute/squared error in normalised units (overall, per dimension);
    codebook_usage: fraction of each level's codes used; perplexity: exp(entropy) of each
    level's code histogram; gripper_sign_accuracy: fraction of steps whose gripper sign
    (> 0 = close) is reproduced, None where the actions have no gripper (gripper_dim=None).
    """
    x = np.asarray(_check_chunks(heldout_chunks, vq.chunk_shape))
    if x.shape[0] == 0:
        raise ValueError("compute_metrics needs at least one chunk")
    codes, rec = _reconstruct_all(vq, x)
    err = rec.astype(np.float64) - x
    k = vq.num_codes
    usage, perplexity = [], []
    for level in range(codes.shape[1]):
        hist = np.bincount(codes[:, level], minlength=k).astype(np.float64)
        p = hist / hist.sum()
        usage.append(float(np.mean(hist > 0)))
        nz = p[p > 0]
        perplexity.append(float(np.exp(-np.sum(nz * np.log(nz)))))
    g = None if gripper_dim is None else gripper_dim % x.shape[2]
    return {"n": int(x.shape[0]),
            "l1": float(np.mean(np.abs(err))), "mse": float(np.mean(err ** 2)),
            "l1_per_dim": np.mean(np.abs(err), axis=(0, 1)).tolist(),
            "mse_per_dim": np.mean(err ** 2, axis=(0, 1)).tolist(),
            "codebook_usage": usage, "perplexity": perplexity,
            "gripper_dim": None if g is None else int(g),
            "gripper_sign_accuracy": None if g is None else float(np.mean((rec[..., g] > 0) == (x[..., g] > 0)))}


def code_structure(vq: VQTokenizer, chunks, successor: Optional[np.ndarray] = None) -> dict:
    """How the first (coarsest) code partitions normalised chunks [N, T, A]: what decides
    whether a policy can predict it. A level 0 that gives nearly every chunk its own code
    (usage forced up by dead-code restarts on little data) makes the first token a hash of
    the chunk.

    codes_used, chunks_per_code: distinct level-0 codes and chunks per code; consecutive_share
    (with `successor`, bool[N-1]: chunk i+1 follows chunk i in its episode): how often the next
    step's chunk has the same level-0 code; l1_nearest_other: the L1 error when each chunk's
    level-0 code is replaced by the nearest other used code (the rest kept): whether a near
    miss still decodes to a nearby motion, against l1 (no miss) and l1_random_code (a random
    used code); l1_consecutive: the mean L1 between consecutive chunks, for scale."""
    x = np.asarray(_check_chunks(chunks, vq.chunk_shape))
    codes, rec = _reconstruct_all(vq, x)
    used = np.unique(codes[:, 0])
    cb = np.asarray(vq.params["codebooks"][0])[used]
    d = ((cb[:, None] - cb[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    pos = np.searchsorted(used, codes[:, 0])
    out = {"codes_used": int(len(used)), "chunks_per_code": float(len(x) / len(used)), "l1": float(np.mean(np.abs(rec - x)))}
    if len(used) > 1:
        near = codes.copy()
        near[:, 0] = used[d.argmin(1)][pos]
        rand = codes.copy()
        rand[:, 0] = used[np.random.default_rng(0).integers(0, len(used), len(x))]
        for name, c in (("l1_nearest_other", near), ("l1_random_code", rand)):
            out[name] = float(np.mean(np.abs(np.asarray(decode_codes(vq.params, jnp.asarray(c), vq.chunk_shape)) - x)))
    if successor is not None:
        succ = np.asarray(successor, bool)
        if succ.shape != (len(x) - 1,):
            raise ValueError(f"successor must be bool[N-1={len(x) - 1}], got shape {succ.shape}")
        if succ.any():
            out["consecutive_share"] = float(np.mean(codes[1:, 0][succ] == codes[:-1, 0][succ]))
            out["l1_consecutive"] = float(np.mean(np.abs(x[1:][succ] - x[:-1][succ])))
    return out


def synthetic_chunks(n: int, seed: int = 0, chunk_len: int = 10, action_dim: int = 7,
                     switch_prob: float = 0.5) -> np.ndarray:
    """Normalised test chunks [n, T, A]: smooth random curves plus a gripper that may switch sign.

    Dims 0..A-2: level + slope * s + curvature * s^2 over s in [-1, 1] (level U(-0.6, 0.6),
    slope N(0, 0.2), curvature N(0, 0.1)), clipped to [-1, 1]. Last dim: +/-1, flipping sign
    at a random step 1..T-1 with probability `switch_prob`.
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(-1.0, 1.0, chunk_len)[None, :, None]
    shape = (n, 1, action_dim - 1)
    smooth = (rng.uniform(-0.6, 0.6, shape) + rng.normal(0.0, 0.2, shape) * s
              + rng.normal(0.0, 0.1, shape) * (s * s - 1.0 / 3.0))
    smooth = np.clip(smooth, -1.0, 1.0)
    sign = rng.choice([-1.0, 1.0], (n, 1))
    switch_at = np.where(rng.uniform(size=(n, 1)) < switch_prob, rng.integers(1, chunk_len, (n, 1)), chunk_len)
    gripper = np.where(np.arange(chunk_len)[None, :] < switch_at, sign, -sign)
    return np.concatenate([smooth, gripper[..., None]], -1).astype(np.float32)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def gripper_dim_from_stats(stats: Mapping[str, Any]) -> Optional[int]:
    """The gripper's action dimension: the last one the stats leave unnormalised (its mask is
    False: the gripper's -1/+1 command); None when every dimension is normalised (no gripper)."""
    mask = np.asarray((stats["action"] if "action" in stats else stats).get("mask", []), bool)
    off = np.flatnonzero(~mask)
    return int(off[-1]) if off.size else None


def format_level0(metrics: Mapping[str, Any]) -> str:
    """One line on how the first code partitions the chunks (`code_structure`)."""
    m = metrics.get("level0") or {}
    if not m:
        return "level 0: n/a"
    share = f", consecutive chunks share it {100 * m['consecutive_share']:.0f}%" if "consecutive_share" in m else ""
    near = (f", a near miss decodes at l1 {m['l1_nearest_other']:.3f} (random code {m['l1_random_code']:.3f})"
            if "l1_nearest_other" in m else "")
    return f"level 0: {m['codes_used']} codes used, {m['chunks_per_code']:.1f} chunks per code{share}{near}"


def format_gripper_accuracy(metrics: Mapping[str, Any]) -> str:
    acc = metrics.get("gripper_sign_accuracy")
    return "n/a (no gripper dimension)" if acc is None else f"{acc:.4f}"


def load_training_chunks(data: str, chunk: int):
    """Raw chunks and their stats from a dataset dir (data.store) or a `.npy` of raw chunks [N, T, A].

    Returns (normalised chunks float32[N, T, A], stats, where the stats came from, successor
    mask bool[N-1] or None for a .npy).
    """

    if data.endswith(".npy"):
        if not os.path.isfile(data):
            raise UserError(f"--data {data}: file not found")
        try:
            raw = np.load(data)
        except (ValueError, OSError) as e:
            raise UserError(f"--data {data}: not a readable .npy file ({e})") from None
        if not isinstance(raw, np.ndarray) or not np.issubdtype(raw.dtype, np.number):
            raise UserError(f"--data {data}: expected a numeric array of raw action chunks [N, T, A]")
        if raw.ndim != 3 or 0 in raw.shape:
            raise UserError(f"--data {data}: expected raw action chunks [N, T, A], got shape {raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise UserError(f"--data {data}: contains NaN or inf")
        stats = compute_action_stats(raw)
        source, successor = "computed from the .npy", None
    elif os.path.isdir(data):
        raw, stats, successor = _dataset_chunks(data, chunk)
        source = "dataset"
    else:
        raise UserError(f"--data {data}: not a dataset directory or a .npy file of raw chunks [N, T, A]")
    return np.asarray(normalize(raw, stats), np.float32), stats, source, successor


def successor_mask(step_episode) -> np.ndarray:
    """bool[N-1]: step i+1 is the next step of step i's episode (steps stored in order)."""
    ep = np.asarray(step_episode)
    return ep[1:] == ep[:-1]


def _dataset_chunks(path: str, chunk: int):
    """Raw action chunks [N, chunk, 7], stats and successor mask of a dataset dir (data.store)."""

    try:
        from ecot_jax.data.store import open_dataset
    except ImportError as e:
        raise UserError(f"--data {path}: reading dataset directories needs ecot_jax.data.store ({e}); "
                        f"pass a .npy of raw chunks [N, T, A] instead") from None
    ds = open_dataset(path)
    return np.asarray(ds.action_chunks(chunk=chunk), np.float32), ds.stats, successor_mask(ds.step_episode)


def main(argv: Optional[list[str]] = None) -> int:
    p = make_parser("python -m ecot_jax.tokenize.vq", "Train the residual VQ-VAE action tokenizer and write "
                    "it, metrics.json and action_stats.json to --out.")
    p.add_argument("--data", metavar="DIR_OR_NPY", default=None,
                   help="dataset directory, or .npy of raw action chunks [N, T, A] (default: data.path)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    cfg = resolve_config(args)
    data = args.data or cfg.data.path
    if not data:
        raise UserError("no data: pass --data DIR_OR_NPY or --set data.path=DIR")
    if not args.out:
        raise UserError("--out DIR is required (where the VQ and metrics.json are written)")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UserError(f"--out {args.out} is a file; give a directory for the VQ tokenizer")
    if os.path.isdir(args.out) and os.listdir(args.out) and not os.path.exists(os.path.join(args.out, CONFIG_FILE)):
        raise UserError(f"--out {args.out} is not empty and holds no VQ tokenizer ({CONFIG_FILE}); choose an "
                        f"empty or new directory (an existing VQ directory is refitted in place)")
    try:
        _check_cfg(cfg.tokenizer)
    except ValueError as e:
        raise UserError(str(e)) from None
    chunks, stats, source, successor = load_training_chunks(data, cfg.data.chunk)
    if chunks.shape[0] < 2:
        raise UserError(f"--data {data}: only {chunks.shape[0]} chunks; need at least 2")
    g = gripper_dim_from_stats(stats)
    vq, metrics = VQTokenizer.fit(chunks, cfg.tokenizer, progress=not args.no_progress, stats=stats,
                                  gripper_dim=g, successor=successor)
    metrics["data"] = {"path": os.path.abspath(data), "n_chunks": int(chunks.shape[0]),
                       "chunk_shape": list(chunks.shape[1:]), "stats_source": source}
    vq.save(args.out)
    atomic_write_json(os.path.join(args.out, "action_stats.json"), _plain(stats), indent=1, newline=True)
    atomic_write_json(os.path.join(args.out, "metrics.json"), metrics, indent=1, newline=True)
    print(f"held-out l1 {metrics['l1']:.4f} mse {metrics['mse']:.5f} "
          f"usage[0] {metrics['codebook_usage'][0]:.2f} gripper sign acc {format_gripper_accuracy(metrics)}; "
          f"{format_level0(metrics)} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main_wrapper(main)())
