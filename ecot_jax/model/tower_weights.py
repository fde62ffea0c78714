"""Import of pretrained vision towers (and a whole Prismatic VLM) into our parameters.

Three sources, all local directories of config.json + *.safetensors:

- `model.init_dinov2`: a transformers `Dinov2WithRegistersModel` (or `Dinov2Model`, no
  registers) checkpoint, e.g. facebook/dinov2-with-registers-large;
- `model.init_siglip`: a transformers `SiglipVisionModel` (or a whole `SiglipModel`, whose
  text half is ignored), e.g. google/siglip-so400m-patch14-224;
- `model.init_from` naming an OpenVLA / MiniVLA (Prismatic) checkpoint: one safetensors set
  with `vision_backbone.featurizer.*` (timm DINOv2), `vision_backbone.fused_featurizer.*`
  (timm SigLIP), `projector.fc1/fc2/fc3` and `language_model.*` (HF Qwen2 / Llama keys, read
  by `weights.py`). Its config.json names the towers by timm id (`timm_model_ids`); their sizes
  come from `TIMM_TOWERS` (an unknown id is refused, unless config.json gives the sizes itself
  in `tower_sizes`, one object per id with width, depth, heads, mlp, patch and registers).

    cfg = resolve_pretrained(cfg.model)     # sizes from the checkpoints, checked, before any work
    parts = load_pretrained(cfg, vocab, keep_rows=..., seed=...)   # {("lm",): ..., ("vision", "dinov2"): ...}
    for path, tree in parts.items(): params = merge_params(params, path, tree)

The towers hold `depth - 1` blocks in the VLA (the second-to-last block's output is used) and
every block for the tower-states check (`blocks=`). A checkpoint's position embeddings at
another grid than the model's image size are resampled at import (towers.interpolate_pos_embed,
as transformers' DINOv2 models do at every forward pass: antialiased for Dinov2WithRegistersModel,
plainly for Dinov2Model); SigLIP's are not (transformers refuses another size unless asked to
interpolate), so its image size must be the checkpoint's.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Optional

import jax
import numpy as np

from ecot_jax.config import ConfigError, Dinov2Config, ModelConfig, SiglipConfig, check_model_sizes, vision_towers
from ecot_jax.model.towers import interpolate_pos_embed, tower_grid, vision_width
from ecot_jax.model.weights import (
    apply_hf_config, is_prismatic, load_checkpoint_tensors, load_hf_lm, read_hf_config)

log = logging.getLogger(__name__)

# timm ids of the towers Prismatic VLMs use -> (kind, sizes); the image size is Prismatic's
TIMM_TOWERS: dict[str, tuple[str, dict[str, int]]] = {
    "vit_large_patch14_reg4_dinov2.lvd142m": ("dinov2", dict(width=1024, depth=24, heads=16, mlp=4096, patch=14,
                                                             registers=4, image_size=224)),
    "vit_base_patch14_reg4_dinov2.lvd142m": ("dinov2", dict(width=768, depth=12, heads=12, mlp=3072, patch=14,
                                                            registers=4, image_size=224)),
    "vit_small_patch14_reg4_dinov2.lvd142m": ("dinov2", dict(width=384, depth=12, heads=6, mlp=1536, patch=14,
                                                             registers=4, image_size=224)),
    "vit_so400m_patch14_siglip_224": ("siglip", dict(width=1152, depth=27, heads=16, mlp=4304, patch=14,
                                                     image_size=224)),
    "vit_so400m_patch14_siglip_384": ("siglip", dict(width=1152, depth=27, heads=16, mlp=4304, patch=14,
                                                     image_size=384)),
    "vit_base_patch16_siglip_224": ("siglip", dict(width=768, depth=12, heads=12, mlp=3072, patch=16,
                                                   image_size=224)),
}
# transformers' config defaults: a config.json saved by transformers leaves out values equal to
# them (a SiglipModel's vision_config often holds little more than its patch_size)
DINOV2_DEFAULTS = dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, mlp_ratio=4, hidden_act="gelu",
                       layer_norm_eps=1e-6, image_size=224, patch_size=14, num_channels=3, qkv_bias=True,
                       use_swiglu_ffn=False)
SIGLIP_VISION_DEFAULTS = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                              num_channels=3, image_size=224, patch_size=16, hidden_act="gelu_pytorch_tanh",
                              layer_norm_eps=1e-6)
PRISMATIC_PREFIX = {"featurizer": "vision_backbone.featurizer.", "fused_featurizer": "vision_backbone.fused_featurizer."}
SECTIONS = {"dinov2": Dinov2Config, "siglip": SiglipConfig}


# ------------------------------------------------------------------------------------------
# Sizes from config.json
# ------------------------------------------------------------------------------------------


def _positive_ints(hf: dict, keys: tuple[str, ...], what: str) -> None:
    bad = [k for k in keys if not isinstance(hf.get(k), int) or isinstance(hf.get(k), bool) or hf[k] < 1]
    if bad:
        raise ConfigError(f"{what} config.json: {', '.join(bad)} must be positive integers, got "
                          + ", ".join(f"{k}={hf.get(k)!r}" for k in bad))


def dinov2_sizes_from_hf(config) -> dict[str, Any]:
    """The model.dinov2 fields (all but image_size) of a transformers DINOv2 config.json."""
    hf = read_hf_config(config)
    mtype = hf.get("model_type")
    if mtype not in ("dinov2_with_registers", "dinov2"):
        raise ConfigError(f"model.init_dinov2: checkpoint model_type {mtype!r} is not a DINOv2 one; supported: "
                          f"dinov2_with_registers (Dinov2WithRegistersModel), dinov2 (Dinov2Model)")
    hf = {"num_register_tokens": 4 if mtype == "dinov2_with_registers" else 0, **DINOV2_DEFAULTS, **hf}
    _positive_ints(hf, ("hidden_size", "num_hidden_layers", "num_attention_heads", "patch_size"), "DINOv2")
    if hf.get("use_swiglu_ffn"):
        raise ConfigError("DINOv2 checkpoint uses use_swiglu_ffn=true (the giant model), which is not supported: "
                          "the tower's MLP is fc1, GELU, fc2")
    if hf.get("hidden_act", "gelu") != "gelu":
        raise ConfigError(f"DINOv2 checkpoint hidden_act={hf['hidden_act']!r} is not supported (only gelu)")
    if not hf.get("qkv_bias", True):
        raise ConfigError("DINOv2 checkpoint has qkv_bias=false, which is not supported")
    if hf.get("num_channels", 3) != 3:
        raise ConfigError(f"DINOv2 checkpoint num_channels={hf['num_channels']!r}: the camera gives 3")
    width = int(hf["hidden_size"])
    return dict(width=width, depth=int(hf["num_hidden_layers"]), heads=int(hf["num_attention_heads"]),
                mlp=int(width * float(hf.get("mlp_ratio", 4))), patch=int(hf["patch_size"]),
                registers=int(hf.get("num_register_tokens", 0) if mtype == "dinov2_with_registers" else 0),
                eps=float(hf.get("layer_norm_eps", 1e-6)))


def siglip_vision_config(config) -> dict:
    """The vision config of a transformers SigLIP config.json (SiglipVisionModel's, or a
    SiglipModel's `vision_config`)."""
    hf = read_hf_config(config)
    mtype = hf.get("model_type")
    if mtype == "siglip":
        hf = hf.get("vision_config") or {}
        if not isinstance(hf, dict):
            raise ConfigError(f"SigLIP checkpoint config.json: vision_config must be an object, got {hf!r}")
    elif mtype != "siglip_vision_model":
        raise ConfigError(f"model.init_siglip: checkpoint model_type {mtype!r} is not a SigLIP one; supported: "
                          f"siglip_vision_model (SiglipVisionModel), siglip (SiglipModel, its vision_config)")
    return {**SIGLIP_VISION_DEFAULTS, **hf}


def siglip_sizes_from_hf(config) -> dict[str, Any]:
    """The model.siglip fields of a transformers SigLIP config.json (image_size: the checkpoint's)."""
    hf = siglip_vision_config(config)
    _positive_ints(hf, ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size",
                        "patch_size", "image_size"), "SigLIP")
    act = hf["hidden_act"]
    if act not in ("gelu_pytorch_tanh", "gelu_new"):
        raise ConfigError(f"SigLIP checkpoint hidden_act={act!r} is not supported (the tower's GELU is "
                          f"tanh-approximated: gelu_pytorch_tanh)")
    if hf.get("num_channels", 3) != 3:
        raise ConfigError(f"SigLIP checkpoint num_channels={hf['num_channels']!r}: the camera gives 3")
    return dict(width=int(hf["hidden_size"]), depth=int(hf["num_hidden_layers"]), heads=int(hf["num_attention_heads"]),
                mlp=int(hf["intermediate_size"]), patch=int(hf["patch_size"]), image_size=int(hf["image_size"]),
                eps=float(hf.get("layer_norm_eps", 1e-6)))


def prismatic_towers(config) -> list[tuple[str, str, dict[str, Any]]]:
    """(kind, tensor prefix, model.<kind> fields) of each tower of a Prismatic config.json, in
    its featurizer order (DINOv2, then SigLIP for dinosiglip)."""
    hf = read_hf_config(config)
    ids = hf.get("timm_model_ids")
    if isinstance(ids, str):
        ids = [ids]
    if not isinstance(ids, list) or not 1 <= len(ids) <= 2 or not all(isinstance(i, str) for i in ids):
        raise ConfigError(f"Prismatic checkpoint config.json: timm_model_ids must name one or two timm towers, "
                          f"got {ids!r}")
    if any(a is not None for a in hf.get("timm_override_act_layers") or []):
        raise ConfigError(f"Prismatic checkpoint config.json: timm_override_act_layers="
                          f"{hf['timm_override_act_layers']!r} is not supported (each tower keeps its own GELU)")
    if len(ids) == 2 and not hf.get("use_fused_vision_backbone", True):
        raise ConfigError("Prismatic checkpoint config.json names two towers but use_fused_vision_backbone=false")
    if len(ids) == 1:
        raise ConfigError(f"Prismatic checkpoint with one tower ({ids[0]}) has the 2-layer projector, which is not "
                          f"supported; the fused (dinosiglip) checkpoints of OpenVLA and MiniVLA are")
    given = hf.get("tower_sizes")
    sizes_list = hf.get("image_sizes") or []
    out = []
    for i, (tid, prefix) in enumerate(zip(ids, PRISMATIC_PREFIX.values())):
        if isinstance(given, list) and i < len(given) and isinstance(given[i], dict):
            kind = "dinov2" if "dinov2" in tid else "siglip" if "siglip" in tid else None
            sizes = dict(given[i])
        elif tid in TIMM_TOWERS:
            kind, sizes = TIMM_TOWERS[tid][0], dict(TIMM_TOWERS[tid][1])
        else:
            raise ConfigError(f"Prismatic checkpoint config.json: timm tower {tid!r} is not known; known: "
                              f"{', '.join(TIMM_TOWERS)} (or give its sizes in config.json's tower_sizes)")
        if kind is None:
            raise ConfigError(f"timm tower {tid!r}: cannot tell DINOv2 from SigLIP by its name")
        if i < len(sizes_list) and isinstance(sizes_list[i], int):
            sizes["image_size"] = int(sizes_list[i])
        unknown = set(sizes) - {f.name for f in dataclasses.fields(SECTIONS[kind])}
        if unknown:
            raise ConfigError(f"tower_sizes of {tid!r}: unknown field(s) {sorted(unknown)}; valid: "
                              f"{', '.join(f.name for f in dataclasses.fields(SECTIONS[kind]))}")
        out.append((kind, prefix, sizes))
    if [k for k, _, _ in out] != ["dinov2", "siglip"]:
        raise ConfigError(f"Prismatic checkpoint towers {ids} are not DINOv2 then SigLIP (dinosiglip), the only fused "
                          f"backbone supported")
    return out


def _named(key: str, path: str):
    """Read `path`'s config.json; a ConfigError names the config key that gave the path."""
    try:
        return read_hf_config(path)
    except ConfigError as e:
        raise ConfigError(f"{key}={path}: {e}") from None


def resolve_pretrained(m: ModelConfig) -> ModelConfig:
    """`m` with the sizes its checkpoints give (`model.init_from`'s LM, `model.init_dinov2` /
    `model.init_siglip`'s towers, or all of a Prismatic `model.init_from`'s, `model.vision` included),
    checked: every config.json is read and every size validated before any work starts."""
    if m.init_from:
        hf = _named("model.init_from", m.init_from)
        m = apply_hf_config(m, hf)
        if is_prismatic(hf):
            if m.init_dinov2 or m.init_siglip:
                raise ConfigError(f"model.init_from={m.init_from} is a whole OpenVLA / MiniVLA checkpoint (its towers "
                                  f"included): unset model.init_dinov2 and model.init_siglip")
            towers = {kind: sizes for kind, _, sizes in prismatic_towers(hf)}
            if m.vision != "dinosiglip":
                log.info("model.init_from=%s: model.vision=dinosiglip (was %s), as the checkpoint's", m.init_from,
                         m.vision)
            m = dataclasses.replace(m, vision="dinosiglip", **{k: dataclasses.replace(getattr(m, k), **v)
                                                               for k, v in towers.items()})
    if m.init_dinov2:
        sizes = dinov2_sizes_from_hf(_named("model.init_dinov2", m.init_dinov2))
        m = dataclasses.replace(m, dinov2=dataclasses.replace(m.dinov2, **sizes))
    if m.init_siglip:
        sizes = siglip_sizes_from_hf(_named("model.init_siglip", m.init_siglip))
        if sizes["image_size"] != m.siglip.image_size:
            raise ConfigError(f"model.siglip.image_size={m.siglip.image_size}, but the SigLIP checkpoint "
                              f"{m.init_siglip} is for {sizes['image_size']} x {sizes['image_size']} images (its "
                              f"position embeddings are not interpolated); set model.siglip.image_size="
                              f"{sizes['image_size']}")
        m = dataclasses.replace(m, siglip=dataclasses.replace(m.siglip, **sizes))
    check_model_sizes(m)
    return m


# ------------------------------------------------------------------------------------------
# Tensors
# ------------------------------------------------------------------------------------------


class _Source:
    """A checkpoint's tensors below one prefix; `get` names the tensor and both shapes on a mismatch."""

    def __init__(self, tensors: dict[str, np.ndarray], prefix: str, what: str):
        self.t, self.prefix, self.what = tensors, prefix, what

    def has(self, name: str) -> bool:
        return self.prefix + name in self.t

    def get(self, name: str, shape: Optional[tuple] = None) -> np.ndarray:
        key = self.prefix + name
        if key not in self.t:
            raise ConfigError(f"{self.what} checkpoint has no tensor {key!r}")
        a = np.asarray(self.t[key], np.float32)
        if shape is not None and a.shape != tuple(shape):
            raise ConfigError(f"{self.what} checkpoint tensor {key} has shape {a.shape}, expected {tuple(shape)} "
                              f"from the model config")
        return a


def _find_prefix(tensors: dict[str, np.ndarray], suffix: str, what: str) -> str:
    """The prefix before `suffix` in the checkpoint's keys ('' for a bare model, e.g.
    'dinov2_with_registers.' for one saved with a head)."""
    hits = sorted(k[: -len(suffix)] for k in tensors if k.endswith(suffix))
    if not hits:
        raise ConfigError(f"{what} checkpoint has no tensor named *{suffix}: is it a {what} checkpoint?")
    return min(hits, key=len)


def _stack(blocks: list[dict], scan: bool) -> dict:
    if scan:
        return {"blocks": jax.tree_util.tree_map(lambda *a: np.stack(a), *blocks)}
    return {f"blocks_{i}": b for i, b in enumerate(blocks)}


def _linear(src: _Source, name: str, n_in: int, n_out: int) -> dict:
    """torch Linear weight [out, in] and bias -> our kernel [in, out], bias [out]."""
    return {"kernel": src.get(name + ".weight", (n_out, n_in)).T, "bias": src.get(name + ".bias", (n_out,))}


def _norm(src: _Source, name: str, width: int) -> dict:
    return {"scale": src.get(name + ".weight", (width,)), "bias": src.get(name + ".bias", (width,))}


def _block(t, kind: str, qkv: dict[str, dict], o: dict, norms: tuple[dict, dict], fc1: dict, fc2: dict,
           scales: Optional[tuple[np.ndarray, np.ndarray]]) -> dict:
    """One TowerBlock's parameters from torch-layout pieces (q/k/v/o as our [in, out] kernels)."""
    hd = t.width // t.heads
    out = {n: {"kernel": p["kernel"].reshape(t.width, t.heads, hd), "bias": p["bias"].reshape(t.heads, hd)}
           for n, p in qkv.items()}
    out["o_proj"] = {"kernel": o["kernel"].reshape(t.heads, hd, t.width), "bias": o["bias"]}
    out.update(norm1=norms[0], norm2=norms[1], fc1=fc1, fc2=fc2)
    if kind == "dinov2":
        out.update(ls1=scales[0], ls2=scales[1])
    return out


def _patch_embed(src: _Source, name: str, t) -> dict:
    """A Conv2d patch embedding [D, 3, p, p] -> our kernel [p*p*3, D] ((row, col, channel) order)."""
    w = src.get(name + ".weight", (t.width, 3, t.patch, t.patch))
    return {"kernel": w.transpose(2, 3, 1, 0).reshape(t.patch * t.patch * 3, t.width),
            "bias": src.get(name + ".bias", (t.width,))}


def _embeddings(t, kind: str, patch: dict, pos: np.ndarray, cls: Optional[np.ndarray], reg: Optional[np.ndarray],
                what: str, antialias: bool = True) -> dict:
    """The tower's embedding parameters: patch positions resampled to the model's grid (bicubic,
    `antialias` or not: see towers.interpolate_pos_embed); DINOv2's CLS position (row 0 of `pos`
    when it has one more row than patches) folded into its token."""
    grid = tower_grid(t)
    n = pos.shape[0]
    if cls is not None and int(round(np.sqrt(n - 1))) ** 2 == n - 1:
        cls, pos = cls + pos[0], pos[1:]
    if kind == "siglip" and pos.shape[0] != grid * grid:
        raise ConfigError(f"{what} checkpoint has {pos.shape[0]} positions, but model.siglip.image_size="
                          f"{t.image_size} / patch {t.patch} needs {grid * grid}; SigLIP's positions are not "
                          f"interpolated: use the checkpoint's image size")
    out = {"patch_embed": patch, "pos_embed": interpolate_pos_embed(pos, grid, antialias)}
    if kind == "dinov2":
        out["cls_token"] = cls
        if t.registers:
            if reg is None:
                raise ConfigError(f"{what} checkpoint has no register tokens, but model.dinov2.registers="
                                  f"{t.registers}")
            if reg.shape != (t.registers, t.width):
                raise ConfigError(f"{what} checkpoint register tokens have shape {reg.shape}, expected "
                                  f"{(t.registers, t.width)} from the model config")
            out["registers"] = reg
    return out


def _check_depth(src: _Source, probe: str, depth: int, kind: str) -> None:
    if src.has(probe.format(depth)):
        raise ConfigError(f"{src.what} checkpoint has more than model.{kind}.depth={depth} blocks")


def hf_tower_params(tensors: dict[str, np.ndarray], cfg: ModelConfig, kind: str, blocks: int,
                    model_type: str = "dinov2_with_registers") -> dict:
    """Our Tower parameters (plain numpy float32) from a transformers DINOv2 / SigLIP checkpoint's
    tensors: the embeddings and the first `blocks` blocks. `model_type` (config.json's) says how
    transformers resamples DINOv2's positions: antialiased for dinov2_with_registers, plainly for
    dinov2."""
    t = getattr(cfg, kind)
    w, m = t.width, t.mlp
    if kind == "dinov2":
        src = _Source(tensors, _find_prefix(tensors, "embeddings.cls_token", "DINOv2"), "DINOv2")
        cls = src.get("embeddings.cls_token").reshape(-1)
        reg = src.get("embeddings.register_tokens")[0] if src.has("embeddings.register_tokens") else None
        pos = src.get("embeddings.position_embeddings")[0]
        emb = _embeddings(t, kind, _patch_embed(src, "embeddings.patch_embeddings.projection", t), pos, cls, reg,
                          "DINOv2", antialias=model_type != "dinov2")
        _check_depth(src, "encoder.layer.{}.norm1.weight", t.depth, kind)

        def block(i):
            p = f"encoder.layer.{i}."
            qkv = {n: _linear(src, p + f"attention.attention.{hf}", w, w)
                   for n, hf in (("q_proj", "query"), ("k_proj", "key"), ("v_proj", "value"))}
            return _block(t, kind, qkv, _linear(src, p + "attention.output.dense", w, w),
                          (_norm(src, p + "norm1", w), _norm(src, p + "norm2", w)),
                          _linear(src, p + "mlp.fc1", w, m), _linear(src, p + "mlp.fc2", m, w),
                          (src.get(p + "layer_scale1.lambda1", (w,)), src.get(p + "layer_scale2.lambda1", (w,))))
    else:
        src = _Source(tensors, _find_prefix(tensors, "embeddings.patch_embedding.weight", "SigLIP"), "SigLIP")
        pos = src.get("embeddings.position_embedding.weight")
        emb = _embeddings(t, kind, _patch_embed(src, "embeddings.patch_embedding", t), pos, None, None, "SigLIP")
        _check_depth(src, "encoder.layers.{}.layer_norm1.weight", t.depth, kind)

        def block(i):
            p = f"encoder.layers.{i}."
            qkv = {n: _linear(src, p + f"self_attn.{n}", w, w) for n in ("q_proj", "k_proj", "v_proj")}
            return _block(t, kind, qkv, _linear(src, p + "self_attn.out_proj", w, w),
                          (_norm(src, p + "layer_norm1", w), _norm(src, p + "layer_norm2", w)),
                          _linear(src, p + "mlp.fc1", w, m), _linear(src, p + "mlp.fc2", m, w), None)

    return {**emb, **_stack([block(i) for i in range(blocks)], cfg.scan_layers)}


def timm_tower_params(tensors: dict[str, np.ndarray], cfg: ModelConfig, kind: str, prefix: str, blocks: int) -> dict:
    """Our Tower parameters from a timm ViT's tensors below `prefix` (a Prismatic featurizer):
    the fused qkv split into q, k, v; layer scale (`ls1/ls2.gamma`) for DINOv2."""
    t = getattr(cfg, kind)
    w, m = t.width, t.mlp
    what = f"{prefix.rstrip('.')} ({kind})"
    src = _Source(tensors, prefix, what)
    cls = src.get("cls_token").reshape(-1) if kind == "dinov2" else None
    reg = src.get("reg_token")[0] if kind == "dinov2" and src.has("reg_token") else None
    emb = _embeddings(t, kind, _patch_embed(src, "patch_embed.proj", t), src.get("pos_embed")[0], cls, reg, what)
    _check_depth(src, "blocks.{}.norm1.weight", t.depth, kind)

    def block(i):
        p = f"blocks.{i}."
        qkv_w = src.get(p + "attn.qkv.weight", (3 * w, w))
        qkv_b = src.get(p + "attn.qkv.bias", (3 * w,))
        qkv = {n: {"kernel": qkv_w[j * w:(j + 1) * w].T, "bias": qkv_b[j * w:(j + 1) * w]}
               for j, n in enumerate(("q_proj", "k_proj", "v_proj"))}
        scales = (src.get(p + "ls1.gamma", (w,)), src.get(p + "ls2.gamma", (w,))) if kind == "dinov2" else None
        return _block(t, kind, qkv, _linear(src, p + "attn.proj", w, w),
                      (_norm(src, p + "norm1", w), _norm(src, p + "norm2", w)),
                      _linear(src, p + "mlp.fc1", w, m), _linear(src, p + "mlp.fc2", m, w), scales)

    return {**emb, **_stack([block(i) for i in range(blocks)], cfg.scan_layers)}


def projector_params(tensors: dict[str, np.ndarray], cfg: ModelConfig) -> dict:
    """Prismatic's fused projector (`projector.fc1/fc2/fc3`) as our FusedProjector's parameters."""
    src, dv = _Source(tensors, "projector.", "Prismatic projector"), vision_width(cfg)
    return {"fc1": _linear(src, "fc1", dv, 4 * dv), "fc2": _linear(src, "fc2", 4 * dv, cfg.width),
            "fc3": _linear(src, "fc3", cfg.width, cfg.width)}


def load_tower(ckpt_dir: str, cfg: ModelConfig, kind: str, blocks: int,
               tensors: Optional[dict[str, np.ndarray]] = None) -> dict:
    """A transformers DINOv2 / SigLIP checkpoint's tower parameters (its config.json checked
    against `cfg`'s model.<kind> sizes)."""
    want = dinov2_sizes_from_hf(ckpt_dir) if kind == "dinov2" else siglip_sizes_from_hf(ckpt_dir)
    have = getattr(cfg, kind)
    bad = [f"model.{kind}.{k}={getattr(have, k)!r} but the checkpoint has {v!r}" for k, v in want.items()
           if k != "image_size" and getattr(have, k) != v]
    if bad:
        raise ConfigError(f"model config does not match the {kind} checkpoint {ckpt_dir}: " + "; ".join(bad)
                          + " (use tower_weights.resolve_pretrained)")
    return hf_tower_params(load_checkpoint_tensors(ckpt_dir) if tensors is None else tensors, cfg, kind, blocks,
                           read_hf_config(ckpt_dir).get("model_type"))


def load_pretrained(cfg: ModelConfig, vocab_size: int, keep_rows: Optional[int] = None,
                    seed: int = 0) -> dict[tuple[str, ...], dict]:
    """Every pretrained part `cfg` names (resolved by `resolve_pretrained`), as
    {path below params: numpy subtree}: ("lm",), ("vision", "dinov2"), ("vision", "siglip"),
    ("projector",). The VLA's towers take `depth - 1` blocks."""
    parts: dict[tuple[str, ...], dict] = {}
    if cfg.init_from:
        tensors = load_checkpoint_tensors(cfg.init_from)
        parts[("lm",)] = load_hf_lm(cfg.init_from, cfg, vocab_size, keep_rows, seed, tensors=tensors)
        if is_prismatic(read_hf_config(cfg.init_from)):
            for kind, prefix, _ in prismatic_towers(cfg.init_from):
                parts[("vision", kind)] = timm_tower_params(tensors, cfg, kind, prefix, getattr(cfg, kind).depth - 1)
            parts[("projector",)] = projector_params(tensors, cfg)
        del tensors
    for kind in vision_towers(cfg):
        src = getattr(cfg, f"init_{kind}")
        if src:
            parts[("vision", kind)] = load_tower(src, cfg, kind, getattr(cfg, kind).depth - 1)
    return parts


# ------------------------------------------------------------------------------------------
# The tower-states check (`python -m ecot_jax.model --tower-states`)
# ------------------------------------------------------------------------------------------


def tower_kind(config) -> str:
    """dinov2 or siglip: which tower a transformers checkpoint's config.json describes."""
    mtype = read_hf_config(config).get("model_type")
    if mtype in ("dinov2_with_registers", "dinov2"):
        return "dinov2"
    if mtype in ("siglip_vision_model", "siglip"):
        return "siglip"
    raise ConfigError(f"checkpoint model_type {mtype!r} is not a vision tower; supported: dinov2_with_registers, "
                      f"dinov2, siglip_vision_model, siglip")


def tower_states(ckpt_dir: str, pixels: np.ndarray) -> np.ndarray:
    """Every hidden state of a transformers DINOv2 / SigLIP checkpoint's tower for `pixels`
    (NCHW float, normalised as the checkpoint's image processor does), in float32:
    [depth + 1, B, T, width], the embeddings and then each block's output, prefix tokens
    included (transformers' `output_hidden_states=True` order; SigLIP's last state is before
    its post_layernorm, as transformers' is)."""
    from ecot_jax.model.towers import Tower

    kind = tower_kind(ckpt_dir)
    pixels = np.asarray(pixels)
    if pixels.ndim != 4 or pixels.shape[1] != 3 or pixels.shape[2] != pixels.shape[3]:
        raise ConfigError(f"pixels must be NCHW [B, 3, S, S] (square images), got shape {pixels.shape}")
    if not np.issubdtype(pixels.dtype, np.floating):
        raise ConfigError(f"pixels must be floats, normalised as the checkpoint's image processor does, got "
                          f"{pixels.dtype}")
    size = int(pixels.shape[2])
    sizes = dinov2_sizes_from_hf(ckpt_dir) if kind == "dinov2" else siglip_sizes_from_hf(ckpt_dir)
    if kind == "siglip" and sizes["image_size"] != size:
        raise ConfigError(f"SigLIP checkpoint {ckpt_dir} takes {sizes['image_size']} x {sizes['image_size']} pixels, "
                          f"got {size} x {size} (transformers refuses another size unless asked to interpolate)")
    if size % sizes["patch"]:
        raise ConfigError(f"pixels of {size} x {size} are not a multiple of the checkpoint's patch size "
                          f"{sizes['patch']}")
    section = SECTIONS[kind](**{**sizes, "image_size": size})
    cfg = dataclasses.replace(ModelConfig(), vision=kind, dtype="float32", attention="xla", **{kind: section})
    params = hf_tower_params(load_checkpoint_tensors(ckpt_dir), cfg, kind, blocks=section.depth,
                             model_type=read_hf_config(ckpt_dir).get("model_type"))
    tower = Tower(cfg, kind, blocks=section.depth, all_states=True)
    fwd = jax.jit(lambda p, x: tower.apply({"params": p}, x))
    return np.asarray(fwd(params, np.ascontiguousarray(pixels.transpose(0, 2, 3, 1), np.float32)))
