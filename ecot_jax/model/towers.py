"""Pretrained vision towers: DINOv2 (with registers) and SigLIP ViTs, and the fused vision
backbone of a Prismatic VLM (MiniVLA's and OpenVLA's "dinosiglip").

`Tower` reproduces Hugging Face transformers' `Dinov2WithRegistersModel` (and `Dinov2Model`:
no registers) and `SiglipVisionModel` up to their last block, every block's hidden state
included, from pixels already normalised the tower's way:

- DINOv2: patch embedding, then [CLS, registers..., patches]; the CLS token and the patches
  carry learned positions (the CLS's is folded into its token at import, as timm does), the
  registers none; pre-LN blocks with layer scale on both branches, exact (erf) GELU;
- SigLIP: patch embedding plus positions, no CLS token; pre-LN blocks, tanh-approximated
  GELU (`gelu_pytorch_tanh`); its `post_layernorm` and pooling head are never used here.

Neither tower's final norm is part of the VLA: Prismatic takes the output of the
second-to-last block (`get_intermediate_layers(n={depth - 2})`, no norm), prefix tokens
dropped, so the VLA's towers hold `depth - 1` blocks and nothing after them.

`PretrainedVision` is the VLA's backbone for `model.vision` in (siglip, dinov2, dinosiglip):
each tower resizes the camera image to its own size and normalises it its own way (DINOv2:
ImageNet mean and std; SigLIP: 0.5 and 0.5), and the towers' patch features are
concatenated channel-wise; `FusedProjector` is Prismatic's fused GELU MLP into the LM width.

Position embeddings are stored at the grid the model runs the tower at; a checkpoint's
stored at another grid is resampled once at import (`interpolate_pos_embed`), with the filter
of `torch.nn.functional.interpolate(size=..., mode="bicubic", align_corners=False)` that
transformers applies at every forward pass: antialiased for `Dinov2WithRegistersModel` (and
timm's resampling at load), plain for `Dinov2Model`. That is the output-size form of current
transformers; older versions that passed `scale_factor=(grid + 0.1) / old_grid` instead sample
slightly other positions, so their hidden states differ from ours at resampled grids only.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from ecot_jax.config import ConfigError, ModelConfig, vision_towers
from ecot_jax.model.layers import (
    BATCH, EMBED, HEAD_DIM, HEADS, LENGTH, MLP, DenseGeneral, LayerNorm, constrain, full_attention, run_blocks,
    tag, to_dtype)
from ecot_jax.model.vision import crop_resize, patchify

TOWERS = ("dinov2", "siglip")
# each tower's pixel normalisation (of [0, 1] pixels): DINOv2 ImageNet's, SigLIP 0.5 / 0.5
PIXEL_MEAN = {"dinov2": (0.485, 0.456, 0.406), "siglip": (0.5, 0.5, 0.5)}
PIXEL_STD = {"dinov2": (0.229, 0.224, 0.225), "siglip": (0.5, 0.5, 0.5)}


def prefix_tokens(kind: str, tcfg) -> int:
    """Tokens before the patches: DINOv2's CLS and registers; none for SigLIP."""
    return 1 + tcfg.registers if kind == "dinov2" else 0


def tower_grid(tcfg) -> int:
    """Patches per side of a tower at its image size."""
    return tcfg.image_size // tcfg.patch


def vision_width(cfg: ModelConfig) -> int:
    """Channels of the features the projector receives (the towers' widths, summed)."""
    if cfg.vision == "vit":
        return cfg.vit_width
    return sum(getattr(cfg, name).width for name in vision_towers(cfg))


# ------------------------------------------------------------------------------------------
# Position-embedding resampling (torch's antialiased bicubic interpolation)
# ------------------------------------------------------------------------------------------


def _cubic(x: np.ndarray, a: float = -0.5) -> np.ndarray:
    """Keys' cubic convolution kernel; a = -0.5 in torch's antialiased path (and PIL's)."""
    x = np.abs(x)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x < 1, near, np.where(x < 2, far, 0.0))


def bicubic_aa_weights(in_size: int, out_size: int) -> np.ndarray:
    """[out_size, in_size] float64 weights of torch's `interpolate(size=out_size, mode="bicubic",
    antialias=True, align_corners=False)` along one axis: output i is centred at source
    coordinate scale * (i + 0.5), scale = in/out; the kernel's support (2 pixels) is widened by
    the scale when downsampling; taps outside the input are dropped and the rest renormalised."""
    scale = in_size / out_size
    support = 2.0 * scale if scale >= 1.0 else 2.0
    inv = 1.0 / scale if scale >= 1.0 else 1.0
    w = np.zeros((out_size, in_size))
    for i in range(out_size):
        center = scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        taps = _cubic((np.arange(lo, hi) - center + 0.5) * inv)
        total = taps.sum()
        w[i, lo:hi] = taps / total if total != 0 else taps
    return w


def bicubic_weights(in_size: int, out_size: int) -> np.ndarray:
    """[out_size, in_size] float64 weights of torch's plain `interpolate(size=out_size,
    mode="bicubic", align_corners=False)` along one axis: output i samples source coordinate
    scale * (i + 0.5) - 0.5 (scale = in/out) with Keys' kernel at a = -0.75 over its 4 nearest
    pixels, indices clamped to the border (no widening when downsampling)."""
    scale = in_size / out_size
    w = np.zeros((out_size, in_size))
    for i in range(out_size):
        x = scale * (i + 0.5) - 0.5
        x0 = math.floor(x)
        for k in range(-1, 3):
            w[i, min(max(x0 + k, 0), in_size - 1)] += _cubic(np.asarray(x - (x0 + k)), a=-0.75)
    return w


def interpolate_pos_embed(pos: np.ndarray, out_grid: int, antialias: bool = True) -> np.ndarray:
    """Patch position embeddings [g*g, D] (row-major grid) resampled to [out_grid**2, D] with
    torch's bicubic interpolation, antialiased (transformers' Dinov2WithRegistersModel, timm) or
    not (transformers' Dinov2Model); the same array when the grid is already `out_grid`."""
    n, d = pos.shape
    g = int(round(math.sqrt(n)))
    if g * g != n:
        raise ConfigError(f"position embeddings of {n} patches do not form a square grid")
    if g == out_grid:
        return pos
    w = (bicubic_aa_weights if antialias else bicubic_weights)(g, out_grid)
    grid = pos.astype(np.float64).reshape(g, g, d)
    out = np.einsum("ih,jw,hwd->ijd", w, w, grid)
    return out.reshape(out_grid * out_grid, d).astype(np.float32)


# ------------------------------------------------------------------------------------------
# Towers
# ------------------------------------------------------------------------------------------


class TowerBlock(nn.Module):
    """Pre-LN block: x + ls1 * attn(LN(x)); x + ls2 * MLP(LN(x)) (layer scale: DINOv2 only).
    Scanned as `(x, _) -> (x, x if emit else None)`, so the tool can read every block's output."""

    cfg: ModelConfig
    kind: str
    emit: bool = False

    @nn.compact
    def __call__(self, x, _):
        cfg, t = self.cfg, getattr(self.cfg, self.kind)
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        hd = t.width // t.heads

        def scaled(h, name):
            if self.kind != "dinov2":
                return h
            g = self.param(name, nn.with_logical_partitioning(nn.initializers.ones, (EMBED,)), (t.width,), pdt)
            return h * g.astype(dt)

        h = LayerNorm(t.eps, dt, pdt, name="norm1")(x)
        qkv = [DenseGeneral((t.heads, hd), (EMBED, HEADS, HEAD_DIM), use_bias=True, bias_axes=(HEADS, HEAD_DIM),
                            dtype=dt, param_dtype=pdt, name=n)(h) for n in ("q_proj", "k_proj", "v_proj")]
        a = full_attention(*qkv, kv_lengths=None, causal=False, implementation=cfg.attention)
        a = tag(a.astype(dt), "attn_out")
        a = DenseGeneral((t.width,), (HEADS, HEAD_DIM, EMBED), in_ndim=2, use_bias=True, bias_axes=(EMBED,),
                         dtype=dt, param_dtype=pdt, name="o_proj")(a)
        x = x + scaled(a, "ls1")
        h = LayerNorm(t.eps, dt, pdt, name="norm2")(x)
        h = DenseGeneral((t.mlp,), (EMBED, MLP), use_bias=True, bias_axes=(MLP,), dtype=dt, param_dtype=pdt,
                         name="fc1")(h)
        h = tag(nn.gelu(h, approximate=self.kind == "siglip"), "mlp_hidden")
        h = DenseGeneral((t.width,), (MLP, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt, param_dtype=pdt,
                         name="fc2")(h)
        x = constrain((x + scaled(h, "ls2")).astype(dt), (BATCH, LENGTH, EMBED))
        return x, (x if self.emit else None)


class Tower(nn.Module):
    """Normalised pixels [B, S, S, 3] (S = the tower's image_size) -> tokens [B, prefix + N, width]
    after `blocks` blocks, or with `all_states` every hidden state [blocks + 1, B, T, width]: the
    embeddings, then each block's output (transformers' `hidden_states`)."""

    cfg: ModelConfig
    kind: str
    blocks: int
    all_states: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        cfg, t = self.cfg, getattr(self.cfg, self.kind)
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        if x.ndim != 4 or x.shape[1:] != (t.image_size, t.image_size, 3):
            raise ValueError(f"{self.kind} tower: pixels must be [B,{t.image_size},{t.image_size},3] "
                             f"(model.{self.kind}.image_size), got {x.shape}")
        x = patchify(x.astype(dt), t.patch)
        x = DenseGeneral((t.width,), (None, EMBED), use_bias=True, bias_axes=(EMBED,), dtype=dt, param_dtype=pdt,
                         kernel_init=nn.initializers.lecun_normal(), name="patch_embed")(x)
        pos = self.param("pos_embed", nn.with_logical_partitioning(nn.initializers.normal(0.02), ("patches", EMBED)),
                         (tower_grid(t) ** 2, t.width), pdt)
        x = x + pos.astype(dt)[None]
        if self.kind == "dinov2":
            b = x.shape[0]
            cls = self.param("cls_token", nn.with_logical_partitioning(nn.initializers.normal(0.02), (EMBED,)),
                             (t.width,), pdt)
            prefix = [jnp.broadcast_to(cls.astype(dt), (b, 1, t.width))]
            if t.registers:
                reg = self.param("registers", nn.with_logical_partitioning(nn.initializers.zeros, (None, EMBED)),
                                 (t.registers, t.width), pdt)
                prefix.append(jnp.broadcast_to(reg.astype(dt)[None], (b, t.registers, t.width)))
            x = jnp.concatenate(prefix + [x], axis=1)
        x = constrain(x.astype(dt), (BATCH, LENGTH, EMBED))
        embeddings = x
        x, states = run_blocks(TowerBlock, cfg, train, self.blocks, x, self.kind, self.all_states)
        if self.all_states:
            return jnp.concatenate([embeddings[None], states], axis=0)
        return x


class PretrainedVision(nn.Module):
    """uint8 images [B, H, W, 3] -> the towers' patch features of their second-to-last block,
    concatenated channel-wise [B, N, sum of widths] (`model.vision`: siglip, dinov2, dinosiglip)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False, crop_rng=None) -> jax.Array:
        cfg = self.cfg
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B,H,W,3] uint8, got {images.shape} {images.dtype}")
        x = images.astype(jnp.float32) / 255.0
        if cfg.crop_scale < 1.0:
            x = crop_resize(x, cfg.crop_scale, crop_rng)
        b = x.shape[0]
        feats = []
        for name in vision_towers(cfg):
            t = getattr(cfg, name)
            y = x
            if y.shape[1:3] != (t.image_size, t.image_size):  # the camera's images, resized as a PIL image would be
                y = jnp.clip(jax.image.resize(y, (b, t.image_size, t.image_size, 3), "bicubic"), 0.0, 1.0)
            y = (y - jnp.asarray(PIXEL_MEAN[name])) / jnp.asarray(PIXEL_STD[name])
            tokens = Tower(cfg, name, blocks=t.depth - 1, name=name)(y, train=train)
            feats.append(tokens[:, prefix_tokens(name, t):])
        return constrain(jnp.concatenate(feats, axis=-1), (BATCH, LENGTH, None))


class FusedProjector(nn.Module):
    """Prismatic's fused projector: fc1 (vision width -> 4x), GELU, fc2 (-> LM width), GELU, fc3
    (exact GELU, as torch's nn.GELU())."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        dt, pdt = to_dtype(cfg.dtype), to_dtype(cfg.param_dtype)
        dense = lambda n, axes, name: DenseGeneral(  # noqa: E731
            (n,), axes, use_bias=True, bias_axes=axes[1:], dtype=dt, param_dtype=pdt,
            kernel_init=nn.initializers.lecun_normal(), name=name)
        x = nn.gelu(dense(4 * vision_width(cfg), (None, MLP), "fc1")(x), approximate=False)
        x = nn.gelu(dense(cfg.width, (MLP, EMBED), "fc2")(x), approximate=False)
        x = dense(cfg.width, (EMBED, None), "fc3")(x)
        return constrain(x, (BATCH, LENGTH, EMBED))
