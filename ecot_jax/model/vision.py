"""Vision encoder of the VLA: a pre-LN ViT over the uint8 camera image, and the 2-layer MLP
projector that maps its patch features into the language model's width.

Pixels are normalised to [-1, 1] inside. The stem (`model.stem`) turns them into one token
per `patch` x `patch` cell: `patch`, a linear patch embedding (patches flattened in (row, col,
channel) order, the layout of a Conv2d patch embedding's kernel transposed to [ph, pw, c,
out]); `conv`, a stack of 3x3 stride-2 convolutions with GELU, one per halving, then a 1x1
projection (Xiao et al. 2021, "Early convolutions help transformers see better"), which sees
within each cell where a small part (the gripper, a knob) is, at the same number of tokens.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import flax.linen as nn

from ecot_jax.config import ConfigError, ModelConfig
from ecot_jax.model.layers import (
    BATCH, EMBED, HEAD_DIM, HEADS, LENGTH, MLP, DenseGeneral, LayerNorm, constrain, full_attention, run_blocks,
    tag, to_dtype)


def num_patches(cfg: ModelConfig, image_size: int) -> int:
    """Image tokens per image (raises ConfigError when the size is not a multiple of the ViT's
    patch). Pretrained towers (`model.vision` other than vit) resize any image to their own
    size: their grid's tokens."""
    if cfg.vision != "vit":
        tower = cfg.siglip if cfg.vision == "siglip" else cfg.dinov2
        if image_size <= 0:
            raise ConfigError(f"image size {image_size} must be positive")
        return (tower.image_size // tower.patch) ** 2
    if image_size <= 0 or image_size % cfg.patch:
        raise ConfigError(f"image size {image_size} is not a positive multiple of model.patch={cfg.patch}")
    return (image_size // cfg.patch) ** 2


def patchify(images: jax.Array, patch: int) -> jax.Array:
    """[B,H,W,C] -> [B, (H/p)*(W/p), p*p*C] in (row, col, channel) order."""
    b, h, w, c = images.shape
    x = images.reshape(b, h // patch, patch, w // patch, patch, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (h // patch) * (w // patch), patch * patch * c)


class ViTBlock(nn.Module):
    """Pre-LN block: x + MHA(LN(x)); x + MLP(LN(x)) (GELU)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x, _):
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        hd = cfg.vit_width // cfg.vit_heads
        h = LayerNorm(1e-6, dt, pdt, name="ln1")(x)
        qkv = [DenseGeneral((cfg.vit_heads, hd), (EMBED, HEADS, HEAD_DIM), use_bias=True,
                            bias_axes=(HEADS, HEAD_DIM), dtype=dt, param_dtype=pdt, name=n)(h)
               for n in ("q_proj", "k_proj", "v_proj")]
        a = full_attention(*qkv, kv_lengths=None, causal=False, implementation=cfg.attention)
        a = tag(a.astype(dt), "attn_out")
        a = DenseGeneral((cfg.vit_width,), (HEADS, HEAD_DIM, EMBED), in_ndim=2, use_bias=True,
                         bias_axes=(EMBED,), dtype=dt, param_dtype=pdt, name="o_proj")(a)
        x = x + a
        h = LayerNorm(1e-6, dt, pdt, name="ln2")(x)
        h = DenseGeneral((cfg.vit_mlp,), (EMBED, MLP), use_bias=True, bias_axes=(MLP,), dtype=dt,
                         param_dtype=pdt, name="fc1")(h)
        h = tag(nn.gelu(h, approximate=True), "mlp_hidden")
        h = DenseGeneral((cfg.vit_width,), (MLP, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt,
                         param_dtype=pdt, name="fc2")(h)
        x = constrain((x + h).astype(dt), (BATCH, LENGTH, EMBED))
        return x, None


STEMS = ("patch", "conv")


def conv_stem_channels(cfg: ModelConfig) -> list[int]:
    """Output channels of the conv stem's stride-2 layers (one per halving of `patch`): doubling
    up to the ViT width, at least 16."""
    k = int(round(math.log2(cfg.patch)))
    return [max(16, cfg.vit_width // 2 ** (k - 1 - i)) for i in range(k)]


class ConvStem(nn.Module):
    """[B, H, W, 3] in [-1, 1] -> [B, (H/p)*(W/p), vit_width]: log2(p) 3x3 stride-2 convolutions
    with GELU, then a 1x1 projection; tokens in (row, col) order, as the patch embedding's."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        x = x.astype(dt)
        for i, c in enumerate(conv_stem_channels(cfg)):
            x = nn.Conv(c, (3, 3), strides=(2, 2), padding="SAME", dtype=dt, param_dtype=pdt,
                        kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(),
                                                                 (None, None, None, None)),
                        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, (None,)), name=f"conv{i}")(x)
            x = nn.gelu(x, approximate=True)
        b, h, w, c = x.shape
        x = x.reshape(b, h * w, c)
        return DenseGeneral((cfg.vit_width,), (None, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt,
                            param_dtype=pdt, kernel_init=nn.initializers.lecun_normal(), name="proj")(x)


def crop_resize(images: jax.Array, scale: float, rng=None) -> jax.Array:
    """Float images [B, H, W, C] -> the same shape: a crop of `scale` of the image's area (sides
    sqrt(scale) of its sides), at a random place per image given `rng` (training), else
    centred (inference), resized back bilinearly (OpenVLA's augmentation: 0.9)."""
    b, h, w, c = images.shape
    ch, cw = max(1, round(h * math.sqrt(scale))), max(1, round(w * math.sqrt(scale)))
    if rng is None:
        oy = jnp.full((b,), (h - ch) // 2)
        ox = jnp.full((b,), (w - cw) // 2)
    else:
        ky, kx = jax.random.split(rng)
        oy = jax.random.randint(ky, (b,), 0, h - ch + 1)
        ox = jax.random.randint(kx, (b,), 0, w - cw + 1)
    crops = jax.vmap(lambda im, y, x: jax.lax.dynamic_slice(im, (y, x, 0), (ch, cw, c)))(images, oy, ox)
    return jax.image.resize(crops, (b, h, w, c), "bilinear")


class ViT(nn.Module):
    """uint8 images [B,H,W,3] -> patch features [B, N, vit_width]."""

    cfg: ModelConfig
    image_size: int

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False, crop_rng=None) -> jax.Array:
        """`crop_rng`: with `model.crop_scale` < 1, the random crops' key (training); without
        it the crop is centred (inference), so both see the same scale."""
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        n = num_patches(cfg, self.image_size)
        if images.ndim != 4 or images.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(f"images must be [B,{self.image_size},{self.image_size},3] uint8, got "
                             f"{images.shape} {images.dtype}")
        x = images.astype(jnp.float32) / 127.5 - 1.0
        if cfg.crop_scale < 1.0:
            x = crop_resize(x, cfg.crop_scale, crop_rng)
        if cfg.stem == "conv":
            x = ConvStem(cfg, name="stem")(x)
        else:
            x = patchify(x, cfg.patch)
            x = DenseGeneral((cfg.vit_width,), (None, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt,
                             param_dtype=pdt, kernel_init=nn.initializers.lecun_normal(), name="patch_embed")(x)
        pos = self.param("pos_embed", nn.with_logical_partitioning(nn.initializers.normal(0.02),
                                                                   ("patches", EMBED)),
                         (n, cfg.vit_width), pdt)
        x = constrain((x + pos.astype(dt)[None]).astype(dt), (BATCH, LENGTH, EMBED))
        x, _ = run_blocks(ViTBlock, cfg, train, cfg.vit_depth, x)
        return LayerNorm(1e-6, dt, pdt, name="norm")(x)


class Projector(nn.Module):
    """2-layer GELU MLP from the ViT width to the LM width."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        x = DenseGeneral((cfg.width,), (None, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt,
                         param_dtype=pdt, kernel_init=nn.initializers.lecun_normal(), name="fc1")(x)
        x = nn.gelu(x, approximate=True)
        x = DenseGeneral((cfg.width,), (EMBED, None), use_bias=True, bias_axes=(None,), dtype=dt,
                         param_dtype=pdt, kernel_init=nn.initializers.lecun_normal(), name="fc2")(x)
        return constrain(x, (BATCH, LENGTH, EMBED))
