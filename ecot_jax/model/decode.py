"""Batched policy decoding: one jitted prefill over image + forced prefix, then KV-cache
generation in a `lax.while_loop` that ends when every row has emitted `ACTION:` and its
action tokens.

Rules per row (the recipes module builds the prefixes):
- before the marker, action ids (and eos and any `banned_ids`) are masked out; the marker is
  masked while fewer than `min_new_tokens` tokens were generated, and forced once only
  `num_actions + 1` slots of `max_new_tokens` remain;
- a prefix ending with the marker (direct / thinking modes) goes straight to actions;
- after the marker exactly `num_actions` tokens are drawn among the action ids
  [action_base, action_base + num_codes), then the row stops (later slots hold `eos_id`).

Rows have their own prefix lengths (right-padded prefixes): row b's first generated token
sits at position P + len_b, overwriting the padding's cache slots as it goes.

Each generated token reads the whole KV cache that the loop carries, so a long generation
(reasoning, up to 400 tokens) runs in segments of `kv_segment` tokens whose caches grow:
segment j carries image + prefix + (j + 1) * kv_segment slots, not the full image + prefix +
max_new_tokens. Early tokens then read a fraction of the final cache; the results are the same.

    dec = Decoder(cfg.model, vocab, image_size, action_base, 256, marker_id, eos_id)
    out = dec(params, images, prefix_tokens, prefix_lengths, rng, max_new_tokens=400)
    out.codes  # int32 [B, 7]
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn

from ecot_jax.config import ModelConfig
from ecot_jax.model.layers import to_dtype
from ecot_jax.model.vla import VLA
from ecot_jax.model.vision import num_patches


class Decoded(NamedTuple):
    """Result of one batched decode."""

    tokens: jax.Array  # int32 [B, max_new]: generated ids (eos_id after a row's end)
    num_tokens: jax.Array  # int32 [B]: generated tokens per row (marker and actions included)
    codes: jax.Array  # int32 [B, num_actions]: action codes (id - action_base)
    steps: jax.Array  # int32 []: decode-loop iterations run (max over rows of num_tokens - 1)


class Decoder:
    """Jitted batched decoder for one model shape; compiled once per (batch, prefix_len,
    max_new_tokens, min_new_tokens) and reused."""

    def __init__(self, model_cfg: ModelConfig, vocab_size: int, image_size: int, action_base: int,
                 num_codes: int, marker_id: int, eos_id: int, banned_ids: Sequence[int] = (),
                 num_actions: int = 7, kv_segment: int = 128):
        if kv_segment < 0:
            raise ValueError(f"kv_segment={kv_segment} must be >= 0 (0: one segment, the full cache)")
        if not (0 <= action_base and action_base + num_codes <= vocab_size and num_codes > 0):
            raise ValueError(f"action ids [{action_base}, {action_base + num_codes}) must lie in the "
                             f"vocabulary [0, {vocab_size})")
        for name, i in (("marker_id", marker_id), ("eos_id", eos_id)):
            if not 0 <= i < vocab_size:
                raise ValueError(f"{name}={i} is outside the vocabulary [0, {vocab_size})")
        if action_base <= marker_id < action_base + num_codes:
            raise ValueError(f"marker_id={marker_id} lies inside the action id range")
        self.cfg = model_cfg
        self.vocab_size = vocab_size
        self.image_size = image_size
        self.action_base, self.num_codes = int(action_base), int(num_codes)
        self.marker_id, self.eos_id = int(marker_id), int(eos_id)
        self.num_actions = int(num_actions)
        self.banned_ids = tuple(int(i) for i in banned_ids)
        self.kv_segment = int(kv_segment)
        self.model = VLA(model_cfg, vocab_size, image_size)
        self.num_image_tokens = num_patches(model_cfg, image_size)
        self.dtype = to_dtype(model_cfg.dtype)
        self._generate_jit = jax.jit(self._generate, static_argnames=("max_new_tokens", "min_new_tokens"))

    # -- public ----------------------------------------------------------------------------
    def prepare_params(self, params):
        """Unbox and cast floating parameters to the compute dtype once (halves the bytes read
        per generated token in bf16). Calling with raw params does the same inside the jit."""
        return jax.jit(self._cast)(params)

    def __call__(self, params, images, prefix_tokens, prefix_lengths, rng, max_new_tokens: int,
                 temperature: float = 0.0, min_new_tokens: int = 0) -> Decoded:
        images, prefix_tokens, prefix_lengths = self._checked(images, prefix_tokens, prefix_lengths, max_new_tokens,
                                                              temperature, min_new_tokens)
        return self._generate_jit(params, images, prefix_tokens, prefix_lengths, rng,
                                  jnp.float32(temperature), max_new_tokens=int(max_new_tokens),
                                  min_new_tokens=int(min_new_tokens))

    def _checked(self, images, prefix_tokens, prefix_lengths, max_new_tokens, temperature, min_new_tokens):
        """The call's arrays as jnp arrays, after checking shapes and limits (ValueError)."""
        images = jnp.asarray(images)
        prefix_tokens = jnp.asarray(prefix_tokens, jnp.int32)
        prefix_lengths = jnp.asarray(prefix_lengths, jnp.int32)
        b = images.shape[0]
        if images.shape[1:] != (self.image_size, self.image_size, 3) or images.dtype != jnp.uint8:
            raise ValueError(f"images must be uint8 [B,{self.image_size},{self.image_size},3], got "
                             f"{images.dtype} {images.shape}")
        if prefix_tokens.ndim != 2 or prefix_tokens.shape[0] != b:
            raise ValueError(f"prefix_tokens must be int32 [B={b}, L], got {prefix_tokens.shape}")
        if prefix_lengths.shape != (b,):
            raise ValueError(f"prefix_lengths must be int32 [B={b}], got {prefix_lengths.shape}")
        if max_new_tokens < self.num_actions + 1:
            raise ValueError(f"max_new_tokens={max_new_tokens} must be >= {self.num_actions + 1} "
                             f"(the marker and {self.num_actions} action tokens)")
        if not 0 <= min_new_tokens <= max_new_tokens - self.num_actions - 1:
            raise ValueError(f"min_new_tokens={min_new_tokens} must be in [0, "
                             f"{max_new_tokens - self.num_actions - 1}] for max_new_tokens={max_new_tokens}")
        if temperature < 0:
            raise ValueError(f"temperature={temperature} must be >= 0")
        return images, prefix_tokens, prefix_lengths

    def compiled_count(self) -> int:
        """How many shapes have been compiled so far."""
        return self._generate_jit._cache_size()

    def segments(self, max_new_tokens: int) -> list[int]:
        """The generated-token counts at which the decode loop's cache grows (the last is
        `max_new_tokens`): multiples of `kv_segment`, a short tail merged into the last."""
        seg = self.kv_segment
        if seg <= 0:
            return [max_new_tokens]
        return list(range(seg, max_new_tokens - seg // 2, seg)) + [max_new_tokens]

    # -- internals -------------------------------------------------------------------------
    def _cast(self, params):
        params = nn.meta.unbox(params)
        return jax.tree_util.tree_map(
            lambda p: p.astype(self.dtype) if jnp.issubdtype(p.dtype, jnp.floating) else p, params)

    def _select(self, logits, st, i, temperature, rng, max_new, min_new):
        """Choose token i for every row from logits [B, V] under the decoding rules."""
        masked = self._masked(logits, st, i, min_new)
        greedy = jnp.argmax(masked, axis=-1).astype(jnp.int32)
        sampled = jax.random.categorical(jax.random.fold_in(rng, i), masked / jnp.maximum(temperature, 1e-6),
                                         axis=-1).astype(jnp.int32)
        return self._commit(st, jnp.where(temperature > 0, sampled, greedy), i, max_new)

    def _masked(self, logits, st, i, min_new):
        """Logits [B, V] with the ids that token i may not be set to -inf: before the marker,
        action ids, eos, `banned_ids` (and the marker itself while i < min_new); after it,
        every id but the action ids. `i` is a scalar or per row [B] (speculative decoding)."""
        v = jnp.arange(self.vocab_size)
        is_action = (v >= self.action_base) & (v < self.action_base + self.num_codes)
        not_before = is_action | (v == self.eos_id)
        for t in self.banned_ids:
            not_before = not_before | (v == t)
        marker_off = (v == self.marker_id) & (jnp.reshape(i, (-1, 1)) < min_new)
        before = jnp.where(not_before | marker_off, -jnp.inf, logits)
        after = jnp.where(is_action, logits, -jnp.inf)
        return jnp.where(st["marker"][:, None], after, before)

    def _commit(self, st, token, i, max_new):
        """Record `token` [B] as token i of every row (scalar or per-row i): the marker forced
        once only `num_actions + 1` slots remain, eos for finished rows, action codes counted."""
        force = ~st["marker"] & (i >= max_new - self.num_actions - 1)
        token = jnp.where(force, self.marker_id, token)
        done = st["done"]
        token = jnp.where(done, self.eos_id, token)
        is_act_tok = st["marker"] & ~done
        slot = jnp.clip(st["n_act"], 0, self.num_actions - 1)
        rows = jnp.arange(token.shape[0])
        codes = st["codes"].at[rows, slot].set(
            jnp.where(is_act_tok, token - self.action_base, st["codes"][rows, slot]))
        n_act = st["n_act"] + is_act_tok.astype(jnp.int32)
        return dict(
            out=st["out"].at[rows, i].set(token, mode="drop"),
            n_gen=st["n_gen"] + (~done).astype(jnp.int32),
            marker=st["marker"] | ((token == self.marker_id) & ~done),
            n_act=n_act,
            done=done | (n_act >= self.num_actions),
            codes=codes,
            token=token,
        )

    def _prefill(self, params, images, prefix, lengths, temperature, rng, max_new, min_new):
        """Encode the images and prefixes, choose token 0 of every row from the prefill's
        logits; returns the rows' state and the KV cache (image + prefix slots)."""
        b = prefix.shape[0]
        logits, cache = self.model.apply(params, images, prefix, lengths, method=VLA.prefill)
        last = jnp.take_along_axis(prefix, jnp.maximum(lengths - 1, 0)[:, None], axis=1)[:, 0]
        st = dict(out=jnp.full((b, max_new), self.eos_id, jnp.int32),
                  n_gen=jnp.zeros((b,), jnp.int32),
                  marker=(lengths > 0) & (last == self.marker_id),
                  n_act=jnp.zeros((b,), jnp.int32),
                  done=jnp.zeros((b,), bool),
                  codes=jnp.zeros((b, self.num_actions), jnp.int32))
        return self._select(logits, st, 0, temperature, rng, max_new, min_new), cache

    def _generate(self, params, images, prefix, lengths, rng, temperature, *, max_new_tokens, min_new_tokens):
        params = self._cast(params)
        b, lp = prefix.shape
        p = self.num_image_tokens
        ends = self.segments(max_new_tokens)
        st, (k, v) = self._prefill(params, images, prefix, lengths, temperature, rng, max_new_tokens,
                                   min_new_tokens)
        rows = jnp.arange(b)

        def body(carry):
            i, st, cache = carry
            pos = p + lengths + i - 1  # absolute position of the token being fed (token i-1)
            logits, (k_new, v_new) = self.model.apply(params, st["token"], pos, cache, method=VLA.decode_step)
            cache = (cache[0].at[:, rows, pos].set(k_new.astype(cache[0].dtype)),
                     cache[1].at[:, rows, pos].set(v_new.astype(cache[1].dtype)))
            st = self._select(logits, st, i, temperature, rng, max_new_tokens, min_new_tokens)
            return i + 1, st, cache

        # token i (fed at step i + 1) is written at slot <= p + lp + i - 1, so a segment that
        # ends once `end` tokens exist fits in p + lp + end slots
        i, cache = jnp.int32(1), (k, v)
        for end in ends:
            cache = _grow(cache, p + lp + end)

            def cond(carry, end=end):
                i, st, _ = carry
                return (i < end) & ~jnp.all(st["done"])

            i, st, cache = jax.lax.while_loop(cond, body, (i, st, cache))
        return Decoded(tokens=st["out"], num_tokens=st["n_gen"], codes=st["codes"], steps=i - 1)


def _grow(cache, size: int):
    """Pad a KV cache's slot axis ([layers, B, S, K, D]) to `size`."""
    pad = ((0, 0), (0, 0), (0, size - cache[0].shape[2]), (0, 0), (0, 0))
    return jnp.pad(cache[0], pad), jnp.pad(cache[1], pad)
