"""What a policy's action tokens can say: raw actions <-> 7 tokens per decision, one object for
the checkpoint policy (tokens -> the actions it executes) and the expert-chunk ceiling (the
expert's planned actions -> tokens -> the actions a perfect policy of that tokenizer executes).

    codec = ActionCodec.from_vq(vq, stats)       # 7 codes <-> a 10 x 7 chunk (normalised by stats)
    codec = ActionCodec.from_bins(bin_tokenizer) # 7 codes <-> one action (one bin per dimension)
    codec = ActionCodec.raw(chunk=10)         # no tokenizer: actions pass unchanged
    codes = codec.encode(actions)             # f32[B, K, 7] (K = codec.chunk) -> i32[B, 7]
    actions = codec.decode(codes)             # i32[B, 7] -> f32[B, K, 7], clipped to [-1, 1]
    actions = codec.roundtrip(actions)        # decode(encode(actions))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp

from ecot_jax.tokenize.bins import BinTokenizer, normalize, unnormalize


@dataclass(frozen=True)
class ActionCodec:
    kind: str  # vq | bins | raw
    chunk: int  # actions executed per decision
    vq: Any = None  # VQTokenizer (kind vq)
    bins_tok: Optional[BinTokenizer] = None  # (kind bins)
    stats: Optional[Mapping[str, Any]] = None  # the dataset's stats (kind vq)

    @classmethod
    def from_vq(cls, vq, stats: Mapping[str, Any]) -> "ActionCodec":
        return cls("vq", int(vq.chunk_shape[0]), vq=vq, stats=stats)

    @classmethod
    def from_bins(cls, tok: BinTokenizer) -> "ActionCodec":
        return cls("bins", 1, bins_tok=tok)

    @classmethod
    def raw(cls, chunk: int = 10) -> "ActionCodec":
        if int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        return cls("raw", int(chunk))

    def encode(self, actions) -> jax.Array:
        """Raw actions f32[B, chunk, 7] -> codes i32[B, 7] (kind raw: not available)."""
        actions = jnp.asarray(actions, jnp.float32)
        if actions.ndim != 3 or actions.shape[1] != self.chunk:
            raise ValueError(f"expected actions of shape [B, {self.chunk}, 7], got {tuple(actions.shape)}")
        if self.kind == "vq":
            return self.vq.encode(normalize(actions, self.stats))
        if self.kind == "bins":
            return self.bins_tok.encode(actions[:, 0])
        raise ValueError("a raw codec has no tokens")

    def decode(self, codes) -> jax.Array:
        """Codes i32[B, 7] -> raw actions f32[B, chunk, 7] in [-1, 1]."""
        if self.kind == "vq":
            chunk = unnormalize(self.vq.decode(codes), self.stats)
        elif self.kind == "bins":
            chunk = self.bins_tok.decode(codes)[:, None, :]
        else:
            raise ValueError("a raw codec has no tokens")
        return jnp.clip(chunk, -1.0, 1.0)

    def roundtrip(self, actions) -> jax.Array:
        """The actions a policy that predicts `actions`' tokens exactly would execute."""
        if self.kind == "raw":
            return jnp.clip(jnp.asarray(actions, jnp.float32), -1.0, 1.0)
        return self.decode(self.encode(actions))

    def describe(self) -> str:
        if self.kind == "vq":
            return f"vq ({self.vq.num_tokens} levels x {self.vq.num_codes} codes, chunk {self.chunk})"
        if self.kind == "bins":
            return f"bins ({self.bins_tok.n_bins} per dimension, one action per decision)"
        return f"raw actions (no tokenizer, chunk {self.chunk})"
