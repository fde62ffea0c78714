"""Action normalisation (shared by every action tokenizer and the rollout) and OpenVLA-style bins.

Normalisation follows OpenVLA: each dimension whose `mask` entry is true is mapped with the
dataset's 1st/99th percentiles, `2 * (x - q01) / (q99 - q01) - 1`, and clipped to [-1, 1];
dimensions with a false mask (the gripper: already -1 open / +1 close) pass through, clipped
to [-1, 1]. Binning splits [-1, 1] into `n_bins` (256) equal bins, one token per dimension.

Stats may carry `min_range` (the store writes `MIN_ACTION_RANGE`): a dimension whose
percentile range is narrower is mapped with a range of that width centred on it, so that a
dimension the data never moves (the expert's roll and pitch) stays near 0 instead of
stretching rounding noise over [-1, 1]. Stats without the key normalise as before.

    stats = compute_action_stats(actions)            # {"action": {"q01": [...], ..., "mask": [...]}}
    codes = encode(normalize(actions, stats))        # int32, same shape, in [0, n_bins)
    actions_back = unnormalize(decode(codes), stats)  # within half a bin of the clipped input

Unlike OpenVLA's `np.digitize` over 256 edges (255 usable bins), the bins here are exactly
`n_bins` equal intervals, and a code decodes to its bin centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.data.store import MIN_ACTION_RANGE, normalization_range

STAT_KEYS = ("q01", "q99", "mean", "std", "min", "max", "mask")
_EPS = 1e-8
def _action_stats(stats: Mapping[str, Any]) -> Mapping[str, Any]:
    """Accept both the store's `{"action": {...}}` and the inner `{...}`."""
    if not isinstance(stats, Mapping):
        raise TypeError(f"stats must be a mapping like {{'action': {{'q01': [...], ...}}}}, got {type(stats).__name__}")
    inner = stats["action"] if "action" in stats else stats
    for k in ("q01", "q99"):
        if k not in inner:
            raise KeyError(f"action stats lack {k!r}; they hold {sorted(inner)} (expected {list(STAT_KEYS)})")
    return inner


def _stat_arrays(stats, dim: int):
    s = _action_stats(stats)
    lo, hi = normalization_range(s)
    q01 = jnp.asarray(lo, jnp.float32)
    q99 = jnp.asarray(hi, jnp.float32)
    mask = jnp.asarray(s["mask"] if "mask" in s else np.ones(q01.shape, bool), bool)
    if not (q01.shape == q99.shape == mask.shape == (dim,)):
        raise ValueError(f"action stats have q01 {q01.shape}, q99 {q99.shape}, mask {mask.shape} but the "
                         f"actions' last dimension is {dim}")
    return q01, q99, mask


def normalize(actions, stats) -> jax.Array:
    """Raw actions [..., D] -> normalised, clipped to [-1, 1] (masked dims by percentiles)."""
    actions = jnp.asarray(actions, jnp.float32)
    q01, q99, mask = _stat_arrays(stats, actions.shape[-1])
    scaled = 2.0 * (actions - q01) / (q99 - q01 + _EPS) - 1.0
    return jnp.clip(jnp.where(mask, scaled, actions), -1.0, 1.0)


def unnormalize(normalized, stats) -> jax.Array:
    """Normalised actions [..., D] in [-1, 1] -> raw units (inverse of `normalize` inside [q01, q99])."""
    normalized = jnp.asarray(normalized, jnp.float32)
    q01, q99, mask = _stat_arrays(stats, normalized.shape[-1])
    x = jnp.clip(normalized, -1.0, 1.0)
    raw = 0.5 * (x + 1.0) * (q99 - q01 + _EPS) + q01
    return jnp.where(mask, raw, x)


@partial(jax.jit, static_argnames="n_bins")
def encode(normalized, n_bins: int = 256) -> jax.Array:
    """Normalised values in [-1, 1] (clipped first) -> bin codes int32 in [0, n_bins)."""
    x = jnp.clip(jnp.asarray(normalized, jnp.float32), -1.0, 1.0)
    codes = jnp.floor((x + 1.0) * (0.5 * n_bins)).astype(jnp.int32)
    return jnp.clip(codes, 0, n_bins - 1)


@partial(jax.jit, static_argnames="n_bins")
def decode(codes, n_bins: int = 256) -> jax.Array:
    """Bin codes -> bin centres in [-1, 1] (codes outside [0, n_bins) are clipped)."""
    c = jnp.clip(jnp.asarray(codes, jnp.int32), 0, n_bins - 1).astype(jnp.float32)
    return (c + 0.5) * (2.0 / n_bins) - 1.0


def bin_width(n_bins: int = 256) -> float:
    """Width of one bin in normalised units."""
    return 2.0 / n_bins


def compute_action_stats(actions, mask: Optional[Any] = None, min_range: float = MIN_ACTION_RANGE) -> dict:
    """The store's stats format from raw actions [..., D]; default mask: every dim but the last.

    The last dimension is the gripper in our convention (DESIGN.md) and is not normalised.
    """
    a = np.asarray(actions, np.float64)
    if a.ndim < 1 or a.size == 0:
        raise ValueError(f"need a non-empty array of actions [..., D], got shape {a.shape}")
    a = a.reshape(-1, a.shape[-1])
    if not np.all(np.isfinite(a)):
        raise ValueError("actions contain NaN or inf; clean the data before computing statistics")
    d = a.shape[-1]
    if mask is None:
        mask = [True] * (d - 1) + [False]
    mask = [bool(m) for m in np.asarray(mask).reshape(-1)]
    if len(mask) != d:
        raise ValueError(f"mask has {len(mask)} entries but actions have {d} dims")
    f = lambda v: [float(x) for x in v]
    return {"action": {"q01": f(np.quantile(a, 0.01, axis=0)), "q99": f(np.quantile(a, 0.99, axis=0)),
                       "mean": f(a.mean(0)), "std": f(a.std(0)), "min": f(a.min(0)), "max": f(a.max(0)),
                       "mask": mask, "min_range": float(min_range)}}


@dataclass(frozen=True)
class BinTokenizer:
    """Raw actions <-> per-dimension bin codes, with the dataset's statistics baked in."""

    stats: Mapping[str, Any]
    n_bins: int = 256

    def __post_init__(self):
        _action_stats(self.stats)
        if not isinstance(self.n_bins, int) or self.n_bins < 2:
            raise ValueError(f"n_bins must be an int >= 2, got {self.n_bins!r}")

    def encode(self, actions) -> jax.Array:
        """Raw actions [..., D] -> int32 codes [..., D]."""
        return encode(normalize(actions, self.stats), n_bins=self.n_bins)

    def decode(self, codes) -> jax.Array:
        """Codes [..., D] -> raw actions [..., D] (bin centres, unnormalised)."""
        return unnormalize(decode(codes, n_bins=self.n_bins), self.stats)
