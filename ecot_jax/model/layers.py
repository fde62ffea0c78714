"""Shared building blocks of the VLA: partitioned dense layers, norms, rotary positions,
attention and rematerialisation policies.

Every parameter carries logical axis names (`nn.with_logical_partitioning`); `parallel.py`
maps them to mesh axes. Parameters are stored in `param_dtype` and cast to the compute
`dtype` at use; norms, softmax and rotary maths run in float32.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn
from jax.ad_checkpoint import checkpoint_name

from ecot_jax.config import REMAT_POLICIES, ConfigError, ModelConfig, check_model_sizes

Dtype = Any

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}

# Axis names used by this package (parallel.LOGICAL_RULES maps them to mesh axes).
BATCH, LENGTH, EMBED, MLP, HEADS, KV_HEADS, HEAD_DIM, VOCAB = (
    "batch", "length", "embed", "mlp", "heads", "kv_heads", "head_dim", "vocab")


def to_dtype(name: str) -> Dtype:
    """The jnp dtype of a config dtype name; `auto` (model.dtype's default) is float32 on a CPU,
    where bfloat16 matmuls are slower (emulated), and bfloat16 on accelerators."""
    if name == "auto":
        return jnp.float32 if jax.default_backend() == "cpu" else jnp.bfloat16
    if name not in DTYPES:
        raise ConfigError(f"model dtype {name!r} is not supported; valid: auto, {', '.join(DTYPES)}")
    return DTYPES[name]


def _segment_sums_per_row(ids: jax.Array, g: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per row of `ids` [B, L]: sort the ids and sum `g` [B, L, D] over each run of equal ids
    (a segmented scan). Returns the sorted ids, a mask of each run's last position, and the
    running sums, which hold each run's total at its last position."""
    order = jnp.argsort(ids, axis=1)
    s = jnp.take_along_axis(ids, order, axis=1)
    x = jnp.take_along_axis(g, order[..., None], axis=1)
    starts = jnp.concatenate([jnp.ones_like(s[:, :1], bool), s[:, 1:] != s[:, :-1]], axis=1)
    ends = jnp.concatenate([s[:, 1:] != s[:, :-1], jnp.ones_like(s[:, :1], bool)], axis=1)

    def combine(a, b):
        fa, va = a
        fb, vb = b
        return fa | fb, jnp.where(fb[..., None], vb, va + vb)

    _, runs = jax.lax.associative_scan(combine, (starts, x), axis=1)
    return s, ends, runs


@jax.custom_vjp
def embed_lookup(table: jax.Array, ids: jax.Array) -> jax.Array:
    """`table[ids]` (ids [B, L]) whose gradient avoids a contended scatter-add.

    The gradient of a gather is a scatter-add into the table, one update per token. XLA:GPU
    emits it as an atomic compare-and-swap loop (bf16 always; f32 too since jaxlib 0.10.2,
    openxla/xla#46225), which serialises when many tokens share an id: padding, and the
    `thinking` recipe's 50-350 identical thinking tokens per sample: the likely reason its train
    step ran ~5x slower than `ecot`'s at the same shape on a GPU (tools/BENCHMARKS.md; not yet
    measured after this change). Here each row's repeats are summed first (sort and
    segmented scan, in float32), so the scatter receives at most one update per distinct id
    and row, and other positions are dropped as out of range. On a CPU the plain scatter is
    kept (it is a serial loop there, unslowed by repeats).
    """
    return jnp.take(table, ids, axis=0)


def _embed_fwd(table, ids):
    # the empty array carries the table's size and dtype into the backward pass
    return jnp.take(table, ids, axis=0), (ids, jnp.zeros((table.shape[0], 0), table.dtype))


def summed_scatter(ids: jax.Array, g: jax.Array, vocab: int) -> jax.Array:
    """sum over positions p of g[p] into row ids[p] of a [vocab, D] float32 table, summing each
    row's repeated ids before the scatter (ids [B, L], g [B, L, D])."""
    s, ends, runs = _segment_sums_per_row(ids, g.astype(jnp.float32))
    target = jnp.where(ends, s, vocab)  # out of range: dropped
    return jnp.zeros((vocab, g.shape[-1]), jnp.float32).at[target.reshape(-1)].add(
        runs.reshape(-1, g.shape[-1]), mode="drop")


def _plain_scatter(ids: jax.Array, g: jax.Array, vocab: int) -> jax.Array:
    return jnp.zeros((vocab, g.shape[-1]), jnp.float32).at[ids.reshape(-1)].add(
        g.reshape(-1, g.shape[-1]).astype(jnp.float32))


def _embed_bwd(res, g):
    ids, like = res
    vocab = like.shape[0]
    ids2 = ids.reshape(-1, ids.shape[-1])  # rows of tokens ([L] -> [1, L])
    g2 = g.reshape(ids2.shape + g.shape[-1:])
    # a CPU's scatter is a serial loop that repeats do not slow: it keeps the plain one
    grad = jax.lax.platform_dependent(ids2, g2, cpu=lambda i, x: _plain_scatter(i, x, vocab),
                                      default=lambda i, x: summed_scatter(i, x, vocab))
    return grad.astype(like.dtype), None


embed_lookup.defvjp(_embed_fwd, _embed_bwd)


def validate_model_config(cfg: ModelConfig) -> None:
    """Raise `ConfigError` naming the bad field when sizes or names are inconsistent (the
    config's own checks, `config.check_model_sizes`, and those that need the backend)."""
    check_model_sizes(cfg)
    if cfg.attention == "cudnn" and to_dtype(cfg.dtype) not in (jnp.bfloat16, jnp.float16):
        raise ConfigError(f"model.attention=cudnn needs model.dtype=bfloat16 (or float16), got {cfg.dtype} "
                          f"(float32 on a CPU)")


# cuDNN's fused attention: its forward kernel's outputs (the attention output and the softmax
# statistics its backward kernel reads) come from these primitives, not from dot_general.
CUDNN_ATTENTION_FWD = ("dot_product_attention_fwd_wrapper", "dot_product_attention_fwd")


def save_dots_and_attention(prim, *args, **params) -> bool:
    """`save_dots`, plus the outputs of cuDNN's fused attention forward: under `save_dots` alone
    the backward pass runs each layer's attention forward again to get them back (a few MB per
    layer saved against one more attention kernel per layer)."""
    if getattr(prim, "name", None) in CUDNN_ATTENTION_FWD:
        return True
    return bool(jax.checkpoint_policies.dots_with_no_batch_dims_saveable(prim, *args, **params))


def remat_policy(name: str) -> Optional[Callable]:
    """The `jax.checkpoint` policy of a `model.remat` name (None for 'full' = save nothing)."""
    if name == "full":
        return None
    if name == "save_dots":
        return jax.checkpoint_policies.dots_with_no_batch_dims_saveable
    if name == "save_dots_attn":
        return save_dots_and_attention
    if name == "save_attn_out":
        return jax.checkpoint_policies.save_only_these_names("attn_out")
    raise ConfigError(f"model.remat={name!r} has no policy; valid: {', '.join(REMAT_POLICIES)}")


def run_blocks(block_cls, cfg: ModelConfig, train: bool, length: int, x: jax.Array, *args):
    """`length` encoder blocks `block_cls(cfg, *args)` of the form `(x, _) -> (x, y)` over `x`,
    called from a compact module: scanned with `model.scan_layers` (parameters stacked on a
    "layers" axis, as `blocks`), else unrolled (`blocks_0`, `blocks_1`, ...); rematerialised in
    training per `model.remat`. Returns x and the blocks' `y` stacked (None when they give None)."""
    block = block_cls
    if cfg.remat != "none" and train:
        block = nn.remat(block_cls, policy=remat_policy(cfg.remat), prevent_cse=not cfg.scan_layers)
    if cfg.scan_layers:
        return nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=nn.broadcast,
                       length=length, metadata_params={nn.PARTITION_NAME: "layers"})(cfg, *args, name="blocks")(x, None)
    ys = []
    for i in range(length):
        x, y = block(cfg, *args, name=f"blocks_{i}")(x, None)
        ys.append(y)
    return x, (None if ys and ys[0] is None else jnp.stack(ys))


def constrain(x: jax.Array, names: Sequence[Optional[str]]) -> jax.Array:
    """Logical sharding constraint (a no-op without a mesh / rules)."""
    return nn.with_logical_constraint(x, tuple(names))


class DenseGeneral(nn.Module):
    """y = x · W (+ b), contracting the last `in_ndim` axes of x; W has shape in + out."""

    features: tuple[int, ...]
    kernel_axes: tuple[Optional[str], ...]
    in_ndim: int = 1
    use_bias: bool = False
    bias_axes: tuple[Optional[str], ...] = ()
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    kernel_init: Callable = nn.initializers.normal(0.02)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_shape = x.shape[x.ndim - self.in_ndim:]
        kernel = self.param("kernel", nn.with_logical_partitioning(self.kernel_init, self.kernel_axes),
                            tuple(in_shape) + tuple(self.features), self.param_dtype)
        y = jnp.tensordot(x.astype(self.dtype), kernel.astype(self.dtype), axes=self.in_ndim)
        if self.use_bias:
            bias = self.param("bias", nn.with_logical_partitioning(nn.initializers.zeros, self.bias_axes),
                              tuple(self.features), self.param_dtype)
            y = y + bias.astype(self.dtype)
        return y


class RMSNorm(nn.Module):
    """Qwen2/Llama RMSNorm: x / rms(x) * scale, computed in float32."""

    eps: float = 1e-6
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.with_logical_partitioning(nn.initializers.ones, (EMBED,)),
                           (x.shape[-1],), self.param_dtype)
        xf = x.astype(jnp.float32)
        xf = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps)
        # HF casts back to the input dtype before the weight multiply; in float32 both agree.
        return (xf.astype(self.dtype) * scale.astype(self.dtype)).astype(self.dtype)


class LayerNorm(nn.Module):
    """Standard LayerNorm (ViT), statistics in float32."""

    eps: float = 1e-6
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.with_logical_partitioning(nn.initializers.ones, (EMBED,)), (d,),
                           self.param_dtype)
        bias = self.param("bias", nn.with_logical_partitioning(nn.initializers.zeros, (EMBED,)), (d,),
                          self.param_dtype)
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps) * scale.astype(jnp.float32) + bias.astype(jnp.float32)
        return y.astype(self.dtype)


# ------------------------------------------------------------------------------------------
# Rotary positions (Hugging Face `rotate_half` convention, as in Qwen2)
# ------------------------------------------------------------------------------------------


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos, sin of shape positions.shape + (head_dim,), float32 (frequencies repeated twice)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    freqs = positions.astype(jnp.float32)[..., None] * inv_freq
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate x[..., T, N, D] by per-position cos/sin[..., T, D] (HF `rotate_half`)."""
    xf = x.astype(jnp.float32)
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-xf[..., half:], xf[..., :half]], axis=-1)
    out = xf * cos[..., None, :] + rotated * sin[..., None, :]
    return out.astype(x.dtype)


# ------------------------------------------------------------------------------------------
# Attention kernels
# ------------------------------------------------------------------------------------------


def _cudnn_ok(q: jax.Array, k: jax.Array) -> bool:
    """`model.attention=auto`: cuDNN's fused attention on an NVIDIA GPU for half-precision
    activations and head sizes it supports (multiples of 8, <= 128); XLA's otherwise."""
    d = q.shape[-1]
    return (jax.default_backend() == "gpu" and q.dtype in (jnp.bfloat16, jnp.float16)
            and k.dtype == q.dtype and d % 8 == 0 and d <= 128)


def uses_cudnn_attention(cfg: ModelConfig) -> bool:
    """Whether the LM's unpacked attention runs cuDNN's fused kernel (model.attention=cudnn, or
    auto on an NVIDIA GPU in half precision with a head size it takes): packed rows cannot
    (`full_attention`), which `data.packing=auto` weighs (recipes.packing)."""
    if cfg.attention == "cudnn":
        return True
    d = cfg.width // cfg.heads
    return (cfg.attention == "auto" and jax.default_backend() == "gpu"
            and to_dtype(cfg.dtype) in (jnp.bfloat16, jnp.float16) and d % 8 == 0 and d <= 128)


def full_attention(q: jax.Array, k: jax.Array, v: jax.Array, kv_lengths: Optional[jax.Array],
                   causal: bool, implementation: str, segment_ids: Optional[jax.Array] = None) -> jax.Array:
    """Attention over a whole sequence: q[B,T,N,D], k/v[B,T,K,D] (GQA when K < N).

    `kv_lengths[B]` marks keys at index >= length as padding (padding only at the right end).
    `segment_ids[B,T]` (packed rows, data/packing.py): a query attends only to keys of its own
    segment (block-diagonal, causal within each block); pad positions (0) attend among
    themselves, so no row of the softmax is empty. jax.nn.dot_product_attention's cuDNN path
    takes no segment ids (jax 0.9.2; its private cuDNN call has packed offsets, not used here),
    so packed rows always take the XLA path with a dense [T, T] mask: its cost grows with the
    whole row, not with each segment.
    """
    if segment_ids is not None:
        same = segment_ids[:, None, :, None] == segment_ids[:, None, None, :]  # [B,1,T,T]
        if implementation == "cudnn":
            _warn_once("model.attention=cudnn takes no segment ids: packed rows (data.packing) use XLA's "
                       "attention with a segment mask instead")
        return jax.nn.dot_product_attention(q, k, v, mask=same, is_causal=causal, implementation="xla")
    impl = None if implementation == "xla" else implementation
    if impl == "auto":
        impl = "cudnn" if _cudnn_ok(q, k) else None
    if impl == "cudnn":
        q, k, v = (t.astype(jnp.bfloat16) if t.dtype == jnp.float32 else t for t in (q, k, v))
    out = jax.nn.dot_product_attention(
        q, k, v, is_causal=causal,
        key_value_seq_lengths=None if kv_lengths is None else kv_lengths.astype(jnp.int32),
        implementation=impl)
    return out


_WARNED: set = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        logging.getLogger(__name__).warning(msg)


def cached_attention(q: jax.Array, k_new: jax.Array, v_new: jax.Array, k_cache: jax.Array,
                     v_cache: jax.Array, valid_len: jax.Array) -> jax.Array:
    """One query token per row against a KV cache plus the token's own key/value.

    q[B,N,D], k_new/v_new[B,K,D], caches [B,S,K,D]; cache slots s < valid_len[B] are
    attended, the others ignored. Softmax in float32. Returns [B,N,D].
    """
    b, n, d = q.shape
    kh = k_new.shape[1]
    g = n // kh
    scale = 1.0 / math.sqrt(d)
    qg = q.reshape(b, kh, g, d)
    s_cache = jnp.einsum("bkgd,bskd->bkgs", qg, k_cache, preferred_element_type=jnp.float32) * scale
    slots = jnp.arange(k_cache.shape[1])
    valid = slots[None, :] < valid_len[:, None]  # [B,S]
    s_cache = jnp.where(valid[:, None, None, :], s_cache, -jnp.inf)
    s_new = jnp.einsum("bkgd,bkd->bkg", qg, k_new, preferred_element_type=jnp.float32) * scale
    m = jnp.maximum(jnp.max(s_cache, axis=-1), s_new)
    p_cache = jnp.exp(s_cache - m[..., None])
    p_new = jnp.exp(s_new - m)
    denom = jnp.sum(p_cache, axis=-1) + p_new
    out = jnp.einsum("bkgs,bskd->bkgd", p_cache.astype(v_cache.dtype), v_cache,
                     preferred_element_type=jnp.float32)
    out = out + p_new[..., None] * v_new.astype(jnp.float32)[:, :, None, :]
    out = out / denom[..., None]
    return out.reshape(b, n, d).astype(q.dtype)


def cached_attention_block(q: jax.Array, k_new: jax.Array, v_new: jax.Array, k_cache: jax.Array,
                           v_cache: jax.Array, valid_len: jax.Array) -> jax.Array:
    """`cached_attention` for T new tokens per row (speculative decoding's verify pass): the
    T queries attend the cache slots s < valid_len[B] and, causally, the new tokens' own keys.

    q[B,T,N,D], k_new/v_new[B,T,K,D], caches [B,S,K,D]. Softmax in float32. Returns [B,T,N,D].
    """
    b, t, n, d = q.shape
    kh = k_new.shape[2]
    g = n // kh
    scale = 1.0 / math.sqrt(d)
    qg = q.reshape(b, t, kh, g, d)
    s_cache = jnp.einsum("btkgd,bskd->bkgts", qg, k_cache, preferred_element_type=jnp.float32) * scale
    valid = jnp.arange(k_cache.shape[1])[None, :] < valid_len[:, None]  # [B,S]
    s_cache = jnp.where(valid[:, None, None, None, :], s_cache, -jnp.inf)
    s_new = jnp.einsum("btkgd,bukd->bkgtu", qg, k_new, preferred_element_type=jnp.float32) * scale
    causal = jnp.arange(t)[:, None] >= jnp.arange(t)[None, :]  # [T,U]
    s_new = jnp.where(causal, s_new, -jnp.inf)
    m = jnp.maximum(jnp.max(s_cache, axis=-1), jnp.max(s_new, axis=-1))  # the diagonal keeps it finite
    p_cache = jnp.exp(s_cache - m[..., None])
    p_new = jnp.exp(s_new - m[..., None])
    denom = jnp.sum(p_cache, axis=-1) + jnp.sum(p_new, axis=-1)
    out = jnp.einsum("bkgts,bskd->bkgtd", p_cache.astype(v_cache.dtype), v_cache,
                     preferred_element_type=jnp.float32)
    out = out + jnp.einsum("bkgtu,bukd->bkgtd", p_new, v_new.astype(jnp.float32))
    out = out / denom[..., None]
    return jnp.transpose(out, (0, 3, 1, 2, 4)).reshape(b, t, n, d).astype(q.dtype)


def tag(x: jax.Array, name: str) -> jax.Array:
    """Name an activation for the rematerialisation policies."""
    return checkpoint_name(x, name)
