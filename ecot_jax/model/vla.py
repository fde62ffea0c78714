"""The VLA: image tokens (a ViT's, or pretrained DINOv2 / SigLIP towers': `model.vision`),
projected into the LM width, followed by text tokens, through a Qwen2-style decoder LM; plus
the token loss, parameter counts and FLOP estimates.

    model = VLA(cfg.model, vocab_size, image_size)
    params = init_params(rng, cfg.model, vocab_size, image_size)      # boxed (logical axes)
    logits = model.apply(params, images_u8, tokens, text_mask)         # f32 [B, L, V]
    loss, metrics = token_loss(logits, tokens, loss_mask)

`logits[:, t]` is computed at text position t and predicts token t + 1. Image tokens take
positions 0..P-1 and text tokens P..P+L-1.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from ecot_jax.config import MODEL_PRESETS, ModelConfig, vision_towers
from ecot_jax.model.layers import validate_model_config
from ecot_jax.model.lm import LM
from ecot_jax.model.towers import FusedProjector, PretrainedVision, prefix_tokens, vision_width
from ecot_jax.model.vision import Projector, ViT, num_patches


class VLA(nn.Module):
    """Vision-language-action model: `(images u8[B,H,W,3], tokens i32[B,L], text_mask) -> logits`."""

    cfg: ModelConfig
    vocab_size: int
    image_size: int

    def setup(self):
        validate_model_config(self.cfg)
        if self.cfg.vision == "vit":
            self.vision = ViT(self.cfg, self.image_size)
            self.projector = Projector(self.cfg)
        else:  # pretrained towers (model/towers.py) and Prismatic's fused projector
            self.vision = PretrainedVision(self.cfg)
            self.projector = FusedProjector(self.cfg)
        self.lm = LM(self.cfg, self.vocab_size)

    @property
    def num_image_tokens(self) -> int:
        return num_patches(self.cfg, self.image_size)

    def encode_images(self, images: jax.Array, train: bool = False, crop_rng=None) -> jax.Array:
        """uint8 images -> image tokens in the LM width [B, P, width]."""
        return self.projector(self.vision(images, train=train, crop_rng=crop_rng))

    def __call__(self, images: jax.Array, tokens: jax.Array,
                 text_mask: Optional[jax.Array] = None, crop_rng=None) -> jax.Array:
        """Float32 logits at every text position [B, L, V]. `text_mask[B,L]` marks valid text
        tokens (padding only at the right end); None means all valid. `crop_rng`: the training
        step's key for random crops (`model.crop_scale` < 1; None: centred, as at inference)."""
        _check_inputs(images, tokens, text_mask)
        lengths = None if text_mask is None else jnp.sum(text_mask.astype(jnp.int32), axis=1)
        return self.lm(tokens, prefix_embeds=self.encode_images(images, train=True, crop_rng=crop_rng),
                       lengths=lengths, mode="train")

    def packed(self, images: jax.Array, tokens: jax.Array, segment_ids: jax.Array, positions: jax.Array,
               image_slots: jax.Array, crop_rng=None) -> jax.Array:
        """Float32 logits at every position of packed rows [G*R, T, V] (data/packing.py): images
        u8[G, S, H, W, 3] (group g's S samples), tokens/segment_ids/positions/image_slots
        [G, R, T]. The images go through the ViT as one batch [G*S] (the unpacked batch, in its
        order: the same random crops); each row then gathers its segments' image tokens from its
        own group (`image_slots`: index s * P + p, -1 for text and pad)."""
        if images.ndim != 5 or tokens.ndim != 3 or tokens.shape[0] != images.shape[0]:
            raise ValueError(f"packed batches need images [G,S,H,W,3] and tokens [G,R,T] with the same G, got "
                             f"{images.shape} and {tokens.shape}")
        g, s = images.shape[:2]
        emb = self.encode_images(images.reshape((g * s,) + images.shape[2:]), train=True, crop_rng=crop_rng)
        emb = emb.reshape(g, s * emb.shape[1], emb.shape[2])  # [G, S*P, W]
        r, t = tokens.shape[1:]
        slots = image_slots.reshape(g, r * t)
        inline = jnp.take_along_axis(emb, jnp.maximum(slots, 0)[..., None], axis=1).reshape(g * r, t, -1)
        flat = lambda a: a.reshape(g * r, t)  # noqa: E731
        return self.lm(flat(tokens), mode="train", positions=flat(positions), segment_ids=flat(segment_ids),
                       inline=(inline, flat(image_slots) >= 0))

    def prefill(self, images: jax.Array, tokens: jax.Array, lengths: jax.Array):
        """Logits of each row's last valid text token [B, V] and keys/values [layers, B, P+L, K, D]."""
        return self.lm(tokens, prefix_embeds=self.encode_images(images), lengths=lengths, mode="prefill")

    def decode_step(self, tokens: jax.Array, positions: jax.Array, cache: Any):
        """One token per row (tokens i32[B]) at absolute `positions[B]` against the KV cache ->
        (logits f32[B, V], new keys/values [layers, B, K, D])."""
        return self.lm(tokens[:, None], mode="decode", positions=positions, cache=cache)

    def verify_step(self, tokens: jax.Array, positions: jax.Array, cache: Any):
        """T tokens per row (tokens i32[B, T]) at absolute positions `positions[B]` + 0..T-1
        against the KV cache -> (logits f32[B, T, V], new keys/values [layers, B, T, K, D])."""
        return self.lm(tokens, mode="verify", positions=positions, cache=cache)


def _check_inputs(images, tokens, text_mask) -> None:
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 [B,H,W,3], got shape {images.shape}")
    if tokens.ndim != 2 or tokens.shape[0] != images.shape[0]:
        raise ValueError(f"tokens must be int32 [B,L] with B={images.shape[0]}, got {tokens.shape}")
    if not jnp.issubdtype(tokens.dtype, jnp.integer):
        raise ValueError(f"tokens must be integers, got {tokens.dtype}")
    if text_mask is not None and text_mask.shape != tokens.shape:
        raise ValueError(f"text_mask shape {text_mask.shape} must equal tokens shape {tokens.shape}")


def token_loss(logits: jax.Array, tokens: jax.Array, loss_mask: jax.Array):
    """Next-token cross-entropy (float32) averaged over target tokens.

    `loss_mask[b, t]` means token t is a target, predicted from `logits[b, t-1]` (so
    `loss_mask[:, 0]` is ignored). Returns (loss, {"loss", "accuracy", "tokens"}).
    """
    logits = logits[:, :-1].astype(jnp.float32)
    targets = tokens[:, 1:]
    w = loss_mask[:, 1:].astype(jnp.float32)
    logz = jax.nn.logsumexp(logits, axis=-1)
    picked = jnp.take_along_axis(logits, targets[..., None].astype(jnp.int32), axis=-1)[..., 0]
    nll = logz - picked
    n = jnp.sum(w)
    denom = jnp.maximum(n, 1.0)
    loss = jnp.sum(nll * w) / denom
    correct = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
    acc = jnp.sum(correct * w) / denom
    return loss, {"loss": loss, "accuracy": acc, "tokens": n}


def padded_vocab(n: int, multiple: int = 128) -> int:
    """The model's vocabulary for a tokenizer of `n` ids: rounded up to a multiple of 128 (the
    extra rows are never generated)."""
    return int(math.ceil(n / multiple) * multiple)


def init_params(rng: jax.Array, cfg: ModelConfig, vocab_size: int, image_size: int):
    """Randomly initialised parameters as the boxed tree (`nn.Partitioned` leaves with logical
    axis names). Wrap in `jax.eval_shape` for shapes only."""
    model = VLA(cfg, vocab_size, image_size)
    images = jnp.zeros((1, image_size, image_size, 3), jnp.uint8)
    tokens = jnp.zeros((1, 2), jnp.int32)
    return jax.jit(model.init)(rng, images, tokens)


def abstract_params(cfg: ModelConfig, vocab_size: int, image_size: int):
    """Shapes/dtypes (and logical names) of the parameter tree, without allocating it."""
    return jax.eval_shape(lambda r: init_params(r, cfg, vocab_size, image_size), jax.random.PRNGKey(0))


def count_params(params) -> int:
    """Total number of parameter elements (boxed, unboxed or abstract trees)."""
    leaves = jax.tree_util.tree_leaves(nn.meta.unbox(params))
    return int(sum(int(np.prod(x.shape)) for x in leaves))


def param_breakdown(cfg: ModelConfig, vocab_size: int, image_size: int) -> dict[str, int]:
    """Parameter counts of the vision tower, projector, LM body and embeddings."""
    tree = nn.meta.unbox(abstract_params(cfg, vocab_size, image_size))["params"]
    lm = dict(tree["lm"])
    embed = int(np.prod(lm.pop("embed_tokens").shape)) + (
        int(np.prod(lm.pop("lm_head").shape)) if "lm_head" in lm else 0)
    return {"vision": count_params(tree["vision"]), "projector": count_params(tree["projector"]),
            "lm": count_params(lm), "embeddings": embed}


def model_flops_per_token(cfg: ModelConfig, seq_len: int, vocab_size: int = 0, image_size: int = 0) -> float:
    """Training FLOPs (forward + backward) per sequence token, for MFU.

    6 N (matmul parameters of the LM, plus the output projection when `vocab_size` is given)
    + 12 * depth * width * seq_len (attention scores and values, PaLM's convention), where
    `seq_len` counts image and text tokens. With `image_size`, the ViT's cost per image is
    spread over the `seq_len` tokens of its sequence.
    """
    hd = cfg.width // cfg.heads
    per_layer = (cfg.width * cfg.heads * hd * 2 + cfg.width * cfg.kv_heads * hd * 2 + 3 * cfg.width * cfg.mlp)
    n = cfg.depth * per_layer + vocab_size * cfg.width
    flops = 6.0 * n + 12.0 * cfg.depth * cfg.width * seq_len
    if image_size:
        p = num_patches(cfg, image_size)
        if cfg.vision == "vit":
            towers = [(cfg.vit_depth, cfg.vit_width, cfg.vit_mlp, cfg.patch, p)]
            proj = cfg.vit_width * cfg.width + cfg.width ** 2
        else:  # each tower runs depth - 1 blocks over its prefix and patch tokens
            towers = [(t.depth - 1, t.width, t.mlp, t.patch, p + prefix_tokens(n, t))
                      for n, t in ((n, getattr(cfg, n)) for n in vision_towers(cfg))]
            dv = vision_width(cfg)
            proj = 4 * dv * dv + 4 * dv * cfg.width + cfg.width ** 2
        vis = 6.0 * proj * p
        for depth, width, mlp, patch, tokens in towers:
            n = depth * (4 * width ** 2 + 2 * width * mlp) + patch * patch * 3 * width
            vis += 6.0 * n * tokens + 12.0 * depth * width * tokens * tokens
        flops += vis / seq_len
    return flops


def preset_model_config(name: str, **overrides) -> ModelConfig:
    """The `ModelConfig` of a model preset name (with field overrides)."""
    return ModelConfig(preset=name, **{**MODEL_PRESETS[name], **overrides})
