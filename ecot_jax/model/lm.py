"""Decoder-only language model in the Qwen2 style: RMSNorm, rotary positions, grouped-query
attention with q/k/v biases, SwiGLU MLP, optional tied embeddings; layers scanned.

One entry point, `LM.__call__`, serves four modes that share the same parameters:

- ``train``: the whole sequence (optional prefix embeddings, e.g. image tokens, then text
  tokens) -> float32 logits at the text positions [B, L, V];
- ``prefill``: the same forward pass, returning the logits of each row's last valid token
  [B, V] and every layer's keys/values [layers, B, T, K, D] for a KV cache;
- ``decode``: one new token per row at per-row positions against a KV cache, returning
  logits [B, V] and the new keys/values [layers, B, K, D] (the caller writes them);
- ``verify``: T new tokens per row at consecutive positions from a per-row start against a KV
  cache (speculative decoding's check of drafted tokens), returning logits [B, T, V] and the
  new keys/values [layers, B, T, K, D].

Parameter names follow the Hugging Face Qwen2 layout (`self_attn.q_proj`, `mlp.gate_proj`,
`input_layernorm`, ...) so `weights.py` maps a checkpoint onto them one to one.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import flax.linen as nn

from ecot_jax.config import ModelConfig
from ecot_jax.model.layers import (
    BATCH, EMBED, HEAD_DIM, HEADS, KV_HEADS, LENGTH, MLP, VOCAB, DenseGeneral, RMSNorm, apply_rope, embed_lookup,
    cached_attention, cached_attention_block, constrain, full_attention, remat_policy, rope_cos_sin, tag, to_dtype)

MODES = ("train", "prefill", "decode", "verify")


class Attention(nn.Module):
    """Grouped-query self-attention with rotary positions (biases on q, k, v; none on o)."""

    cfg: ModelConfig
    mode: str = "train"

    @nn.compact
    def __call__(self, x, cos, sin, kv_lengths, valid_len, cache, segment_ids=None):
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        hd = cfg.width // cfg.heads
        dense = lambda feats, axes, name: DenseGeneral(  # noqa: E731
            feats, (EMBED,) + axes, use_bias=True, bias_axes=axes, dtype=dt, param_dtype=pdt, name=name)
        q = dense((cfg.heads, hd), (HEADS, HEAD_DIM), "q_proj")(x)
        k = dense((cfg.kv_heads, hd), (KV_HEADS, HEAD_DIM), "k_proj")(x)
        v = dense((cfg.kv_heads, hd), (KV_HEADS, HEAD_DIM), "v_proj")(x)
        q = constrain(apply_rope(q, cos, sin), (BATCH, LENGTH, HEADS, HEAD_DIM))
        k = constrain(apply_rope(k, cos, sin), (BATCH, LENGTH, KV_HEADS, HEAD_DIM))
        v = constrain(v, (BATCH, LENGTH, KV_HEADS, HEAD_DIM))
        if self.mode == "decode":
            k_cache, v_cache = cache
            out = cached_attention(q[:, 0], k[:, 0], v[:, 0], k_cache, v_cache, valid_len)[:, None]
            new_kv = (k[:, 0], v[:, 0])
        elif self.mode == "verify":
            k_cache, v_cache = cache
            out = cached_attention_block(q, k, v, k_cache, v_cache, valid_len)
            new_kv = (k, v)
        else:
            out = full_attention(q, k, v, kv_lengths, causal=True, implementation=cfg.attention,
                                 segment_ids=segment_ids)
            new_kv = (k, v) if self.mode == "prefill" else None
        out = tag(out.astype(dt), "attn_out")
        y = DenseGeneral((cfg.width,), (HEADS, HEAD_DIM, EMBED), in_ndim=2, dtype=dt, param_dtype=pdt,
                         name="o_proj")(out)
        return y, new_kv


class SwiGLU(nn.Module):
    """down(silu(gate(x)) * up(x))."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        gate = DenseGeneral((cfg.mlp,), (EMBED, MLP), dtype=dt, param_dtype=pdt, name="gate_proj")(x)
        up = DenseGeneral((cfg.mlp,), (EMBED, MLP), dtype=dt, param_dtype=pdt, name="up_proj")(x)
        h = constrain(nn.silu(gate) * up, (BATCH, LENGTH, MLP))
        h = tag(h, "mlp_hidden")
        return DenseGeneral((cfg.width,), (MLP, EMBED), dtype=dt, param_dtype=pdt, name="down_proj")(h)


class DecoderLayer(nn.Module):
    """Pre-norm transformer block; `(x, *args) -> (x, kv)` so it can be scanned."""

    cfg: ModelConfig
    mode: str = "train"

    @nn.compact
    def __call__(self, x, cos, sin, kv_lengths, valid_len, cache, segment_ids=None):
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        h = RMSNorm(cfg.norm_eps, dt, pdt, name="input_layernorm")(x)
        a, kv = Attention(cfg, self.mode, name="self_attn")(h, cos, sin, kv_lengths, valid_len, cache,
                                                            segment_ids)
        x = x + a
        h = RMSNorm(cfg.norm_eps, dt, pdt, name="post_attention_layernorm")(x)
        x = x + SwiGLU(cfg, name="mlp")(h)
        x = constrain(x.astype(dt), (BATCH, LENGTH, EMBED))
        return x, kv


def _layer_class(cfg: ModelConfig, mode: str):
    if cfg.remat == "none" or mode != "train":
        return DecoderLayer
    return nn.remat(DecoderLayer, policy=remat_policy(cfg.remat), prevent_cse=not cfg.scan_layers)


class LM(nn.Module):
    """Qwen2-style decoder LM over [optional prefix embeddings ; text tokens]."""

    cfg: ModelConfig
    vocab_size: int

    @nn.compact
    def __call__(self, tokens: jax.Array, prefix_embeds: Optional[jax.Array] = None,
                 lengths: Optional[jax.Array] = None, mode: str = "train",
                 positions: Optional[jax.Array] = None, cache: Any = None,
                 segment_ids: Optional[jax.Array] = None, inline: Optional[tuple] = None):
        """See the module docstring. `lengths[B]` = valid text tokens per row (right padding);
        in decode mode `tokens` is [B,1], `positions[B]` the token's absolute position (also
        the number of valid cache slots) and `cache` = (k, v), each [layers, B, S, K, D]; in
        verify mode `tokens` is [B,T] and `positions[B]` the first one's position.

        Packed rows (train mode, data/packing.py): `segment_ids[B,T]` keeps attention inside
        each segment, `positions[B,T]` are the rotary positions (restarting per segment) and
        `inline = (embeds [B,T,W], where [B,T] bool)` puts embeddings (the segments' image
        tokens) in place of the token embeddings at those positions; logits come at every
        position [B, T, V]."""
        if mode not in MODES:
            raise ValueError(f"LM mode {mode!r}; valid: {MODES}")
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        hd = cfg.width // cfg.heads
        embedding = self.param("embed_tokens", nn.with_logical_partitioning(nn.initializers.normal(0.02),
                                                                            (VOCAB, EMBED)),
                               (self.vocab_size, cfg.width), pdt)
        x = embed_lookup(embedding, tokens.astype(jnp.int32)).astype(dt)
        if inline is not None:
            x = jnp.where(inline[1][..., None], inline[0].astype(dt), x)
        n_prefix = 0
        if prefix_embeds is not None:
            n_prefix = prefix_embeds.shape[1]
            x = jnp.concatenate([prefix_embeds.astype(dt), x], axis=1)
        x = constrain(x, (BATCH, LENGTH, EMBED))
        b, t = x.shape[:2]

        if mode == "decode":
            pos = positions.astype(jnp.int32)[:, None]  # [B,1]
            valid_len, kv_lengths = positions.astype(jnp.int32), None
        elif mode == "verify":
            pos = positions.astype(jnp.int32)[:, None] + jnp.arange(t, dtype=jnp.int32)[None, :]  # [B,T]
            valid_len, kv_lengths = positions.astype(jnp.int32), None
        else:
            pos = jnp.arange(t, dtype=jnp.int32)[None, :] if positions is None else positions.astype(jnp.int32)
            valid_len = None
            kv_lengths = None if lengths is None else (n_prefix + lengths).astype(jnp.int32)
        cos, sin = rope_cos_sin(pos, hd, cfg.rope_theta)

        layer_cls = _layer_class(cfg, mode)
        if cfg.scan_layers:
            unroll = cfg.depth if (mode in ("decode", "verify") and cfg.decode_unroll) else 1
            stack = nn.scan(layer_cls, variable_axes={"params": 0}, split_rngs={"params": True},
                            in_axes=(nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, 0, nn.broadcast),
                            length=cfg.depth, unroll=unroll,
                            metadata_params={nn.PARTITION_NAME: "layers"})(cfg, mode, name="layers")
            x, kv = stack(x, cos, sin, kv_lengths, valid_len, cache, segment_ids)
        else:
            kvs = []
            for i in range(cfg.depth):
                layer_cache = None if cache is None else jax.tree_util.tree_map(lambda c: c[i], cache)
                x, kv_i = layer_cls(cfg, mode, name=f"layers_{i}")(x, cos, sin, kv_lengths, valid_len,
                                                                     layer_cache, segment_ids)
                kvs.append(kv_i)
            kv = None if mode == "train" else jax.tree_util.tree_map(lambda *a: jnp.stack(a), *kvs)

        x = RMSNorm(cfg.norm_eps, dt, pdt, name="norm")(x)
        if mode in ("train", "verify"):
            h = x[:, n_prefix:]
        elif mode == "prefill":
            last = n_prefix + (jnp.full((b,), t - n_prefix) if lengths is None else lengths) - 1
            h = jnp.take_along_axis(x, last.astype(jnp.int32)[:, None, None], axis=1)[:, 0]
        else:
            h = x[:, 0]

        if cfg.tied_embeddings:
            logits = jnp.einsum("...w,vw->...v", h, embedding.astype(dt), preferred_element_type=jnp.float32)
        else:
            kernel = self.param("lm_head", nn.with_logical_partitioning(nn.initializers.normal(0.02),
                                                                        (EMBED, VOCAB)),
                                (cfg.width, self.vocab_size), pdt)
            logits = jnp.einsum("...w,wv->...v", h, kernel.astype(dt), preferred_element_type=jnp.float32)
        logits = logits.astype(jnp.float32)
        if mode == "train":
            return constrain(logits, (BATCH, LENGTH, VOCAB))
        return logits, kv
