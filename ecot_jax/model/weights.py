"""Import of a local Hugging Face Qwen2 checkpoint (config.json + *.safetensors, sharded or
not) into our LM parameters, with the vocabulary extended for ecot_jax's special and action
tokens.

    hf = read_hf_config(ckpt_dir)
    cfg = apply_hf_config(cfg.model, hf)                # LM sizes from the checkpoint
    lm = load_hf_lm(ckpt_dir, cfg, vocab_size, keep_rows=tokenizer.bpe_vocab_size)
    params = merge_lm_params(init_params(rng, cfg, vocab_size, image_size), lm)

Rows [0, keep_rows) of the embedding (and untied output head) are copied from the
checkpoint; rows [keep_rows, vocab_size) are new: the mean checkpoint row plus small
Gaussian noise. Safetensors are read with the `safetensors` library (float32, float16 and
bfloat16 tensors all load as float32). The rotary base is config.json's `rope_theta`, or
`rope_parameters.rope_theta` where transformers 5 keeps it; rotary scaling of any kind is
refused rather than guessed.

An OpenVLA / MiniVLA (Prismatic) checkpoint is read the same way: its LM's config is
config.json's `text_config`, its LM's tensors the `language_model.*` ones (its towers and
projector: tower_weights.py). `merge_params` puts any imported part into the parameter tree.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
from typing import Any, Optional, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from safetensors import SafetensorError, safe_open

from ecot_jax.config import ConfigError, ModelConfig

SUPPORTED_TYPES = ("qwen2", "llama")


# ------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------


def read_hf_config(path_or_dict: Union[str, dict]) -> dict:
    """config.json of a checkpoint directory (or the path of the file itself, or a dict)."""
    if isinstance(path_or_dict, dict):
        return path_or_dict
    path = path_or_dict
    if os.path.isdir(path):
        path = os.path.join(path, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"no Hugging Face config.json at {path_or_dict!r} (expected a local checkpoint "
                          "directory holding config.json and *.safetensors)")
    try:
        with open(path) as f:
            hf = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(hf, dict):
        raise ConfigError(f"{path} must hold a JSON object (a Hugging Face config), got {type(hf).__name__}")
    return hf


def is_prismatic(hf: dict) -> bool:
    """An OpenVLA / MiniVLA (Prismatic) config.json: its towers named by timm ids, its LM's
    config under `text_config`."""
    return "timm_model_ids" in hf or hf.get("model_type") in ("openvla", "prismatic")


# transformers' Qwen2Config / LlamaConfig defaults: a nested config (a Prismatic checkpoint's
# text_config) is saved without the values equal to them
LM_DEFAULTS = {
    "qwen2": dict(vocab_size=151936, hidden_size=4096, intermediate_size=22016, num_hidden_layers=32,
                  num_attention_heads=32, num_key_value_heads=32, hidden_act="silu", rms_norm_eps=1e-6,
                  tie_word_embeddings=False, rope_theta=10000.0, use_sliding_window=False),
    "llama": dict(vocab_size=32000, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                  num_attention_heads=32, hidden_act="silu", rms_norm_eps=1e-6, tie_word_embeddings=False,
                  rope_theta=10000.0),
}


def prismatic_text_config(hf: dict) -> dict:
    """The LM's config of a Prismatic config.json (`text_config`, over transformers' defaults for
    its model_type, which when missing comes from `llm_backbone_id`)."""
    text = hf.get("text_config")
    if not isinstance(text, dict):
        raise ConfigError(f"Prismatic checkpoint config.json has no text_config object (the LM's config), got "
                          f"{text!r}")
    text = dict(text)
    if "model_type" not in text:
        backbone = str(hf.get("llm_backbone_id", ""))
        guess = [t for key, t in (("qwen", "qwen2"), ("llama", "llama")) if key in backbone.lower()]
        if not guess:
            raise ConfigError(f"Prismatic checkpoint config.json: text_config has no model_type and "
                              f"llm_backbone_id={backbone!r} names no supported LM ({', '.join(SUPPORTED_TYPES)})")
        text["model_type"] = guess[0]
    return {**LM_DEFAULTS.get(text["model_type"], {}), **text}


def lm_config_from_hf(config: Union[str, dict]) -> dict[str, Any]:
    """The ModelConfig LM fields of a Qwen2 (or Llama) config.json, or of the LM of an OpenVLA /
    MiniVLA one."""
    hf = read_hf_config(config)
    if is_prismatic(hf):
        hf = prismatic_text_config(hf)
    mtype = hf.get("model_type")
    if mtype not in SUPPORTED_TYPES:
        raise ConfigError(f"checkpoint model_type {mtype!r} is not supported; supported: {', '.join(SUPPORTED_TYPES)}")
    rope_theta = _rope_theta(hf)
    if hf.get("use_sliding_window"):
        raise ConfigError("checkpoint uses sliding-window attention (use_sliding_window=true), not supported")
    need = ("hidden_size", "num_attention_heads", "num_hidden_layers", "intermediate_size")
    missing = [k for k in need if not isinstance(hf.get(k), int) or isinstance(hf.get(k), bool) or hf[k] < 1]
    if missing:
        raise ConfigError(f"checkpoint config.json: {', '.join(missing)} must be positive integers, got "
                          + ", ".join(f"{k}={hf.get(k)!r}" for k in missing))
    act = hf.get("hidden_act", "silu")
    if act not in ("silu", "swish"):
        raise ConfigError(f"checkpoint hidden_act={act!r} is not supported (the LM's MLP is SwiGLU: silu)")
    if hf.get("mlp_bias"):
        raise ConfigError("checkpoint uses mlp_bias=true, which is not supported (the LM's MLP has no biases)")
    width, heads = int(hf["hidden_size"]), int(hf["num_attention_heads"])
    if width % heads:
        raise ConfigError(f"checkpoint hidden_size={width} is not a multiple of num_attention_heads={heads}")
    kv = hf.get("num_key_value_heads") or heads
    if not isinstance(kv, int) or kv < 1 or heads % kv:
        raise ConfigError(f"checkpoint num_key_value_heads={kv!r} must be a positive divisor of "
                          f"num_attention_heads={heads}")
    if "head_dim" in hf and hf["head_dim"] is not None and int(hf["head_dim"]) * heads != width:
        raise ConfigError(f"checkpoint head_dim={hf['head_dim']} differs from hidden_size/heads={width // heads}")
    return dict(width=width, depth=int(hf["num_hidden_layers"]), heads=heads,
                kv_heads=int(hf.get("num_key_value_heads") or heads), mlp=int(hf["intermediate_size"]),
                rope_theta=rope_theta,
                tied_embeddings=bool(hf.get("tie_word_embeddings", False)),
                norm_eps=float(hf.get("rms_norm_eps", 1e-6)))


def _rope_theta(hf: dict) -> float:
    """The checkpoint's rotary base. transformers 4 writes `rope_theta` at the top level (and
    `rope_scaling` for scaled variants); transformers 5 writes `rope_parameters` = {"rope_type",
    "rope_theta", ...}. Only plain rotary positions (`rope_type` default) are supported."""
    theta = hf.get("rope_theta")
    for key in ("rope_parameters", "rope_scaling"):
        rope = hf.get(key)
        if rope is None:
            continue
        if not isinstance(rope, dict):
            raise ConfigError(f"checkpoint config.json: {key} must be an object, got {rope!r}")
        kind = rope.get("rope_type", rope.get("type", "default"))
        if kind != "default":
            raise ConfigError(f"checkpoint config.json: {key}.rope_type={kind!r} is not supported: the LM has plain "
                              f"rotary positions only (rope_type 'default'); scaled variants (linear, dynamic, yarn, "
                              f"llama3, ...) would give other logits")
        if rope.get("rope_theta") is not None:
            if theta is not None and float(theta) != float(rope["rope_theta"]):
                raise ConfigError(f"checkpoint config.json: rope_theta={theta!r} and {key}.rope_theta="
                                  f"{rope['rope_theta']!r} disagree")
            theta = rope["rope_theta"]
    if theta is None:
        return 10000.0  # transformers' Qwen2 and Llama default
    if isinstance(theta, bool) or not isinstance(theta, (int, float)) or not theta > 0:
        raise ConfigError(f"checkpoint config.json: rope_theta must be a positive number, got {theta!r}")
    return float(theta)


def apply_hf_config(cfg: ModelConfig, config: Union[str, dict]) -> ModelConfig:
    """`cfg` with its LM fields replaced by the checkpoint's."""
    return dataclasses.replace(cfg, **lm_config_from_hf(config))


def check_lm_config(cfg: ModelConfig, config: Union[str, dict]) -> None:
    """Raise ConfigError naming every LM field where `cfg` and the checkpoint disagree."""
    want = lm_config_from_hf(config)
    bad = [f"model.{k}={getattr(cfg, k)!r} but the checkpoint has {v!r}" for k, v in want.items()
           if (abs(getattr(cfg, k) - v) > 1e-12 * max(1.0, abs(v)) if isinstance(v, float) else getattr(cfg, k) != v)]
    if bad:
        raise ConfigError("model config does not match the checkpoint: " + "; ".join(bad)
                          + " (use weights.apply_hf_config, or --set those fields)")


# ------------------------------------------------------------------------------------------
# Safetensors
# ------------------------------------------------------------------------------------------


def read_safetensors(path: str) -> dict[str, np.ndarray]:
    """All tensors of one .safetensors file as numpy arrays (bf16/f16 -> float32), read with the
    `safetensors` library; a file it cannot read is a ConfigError naming the file and the reason."""
    try:
        # framework "flax": numpy has no bfloat16 (the "numpy" reader refuses BF16 tensors); the
        # arrays are made on the CPU and handed over to numpy
        with jax.default_device(jax.devices("cpu")[0]), safe_open(path, framework="flax") as f:
            out = {}
            for name in f.keys():
                arr = np.asarray(f.get_tensor(name))
                out[name] = arr.astype(np.float32) if arr.dtype in (jnp.bfloat16, np.float16, np.float64) else arr
    except SafetensorError as e:
        raise ConfigError(f"{path} is not a safetensors file, or it is truncated or damaged (safetensors: {e})") \
            from None
    except OSError as e:
        raise ConfigError(f"{path} cannot be read ({e.strerror or e})") from None
    return out


def load_checkpoint_tensors(ckpt_dir: str) -> dict[str, np.ndarray]:
    """Every tensor of a checkpoint directory (model.safetensors.index.json or *.safetensors)."""
    index = os.path.join(ckpt_dir, "model.safetensors.index.json")
    if os.path.exists(index):
        try:
            with open(index) as f:
                files = sorted(set(json.load(f)["weight_map"].values()))
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise ConfigError(f"{index}: expected a JSON object with a 'weight_map' of tensor -> file "
                              f"({type(e).__name__}: {e})") from None
        paths = [os.path.join(ckpt_dir, p) for p in files]
        missing = [p for p in paths if not os.path.exists(p)]
        if missing:
            raise ConfigError(f"checkpoint index lists missing shard(s): {', '.join(missing)}")
    else:
        paths = sorted(glob.glob(os.path.join(ckpt_dir, "*.safetensors")))
    if not paths:
        raise ConfigError(f"no *.safetensors files in {ckpt_dir!r}")
    tensors: dict[str, np.ndarray] = {}
    for p in paths:
        tensors.update(read_safetensors(p))
    return tensors


# ------------------------------------------------------------------------------------------
# Mapping
# ------------------------------------------------------------------------------------------


def _extend_rows(table: np.ndarray, vocab_size: int, keep_rows: int, rng: np.random.Generator,
                 noise_scale: float) -> np.ndarray:
    kept = table[:keep_rows].astype(np.float32)
    out = np.empty((vocab_size, table.shape[1]), np.float32)
    out[:keep_rows] = kept
    n_new = vocab_size - keep_rows
    if n_new > 0:
        mean, std = kept.mean(axis=0), kept.std(axis=0)
        out[keep_rows:] = mean + noise_scale * std * rng.standard_normal((n_new, table.shape[1]))
    return out


def hf_to_lm_params(tensors: dict[str, np.ndarray], cfg: ModelConfig, vocab_size: int,
                    keep_rows: Optional[int] = None, seed: int = 0, noise_scale: float = 0.1) -> dict:
    """Our LM parameter tree (plain numpy float32, the layout of `params['params']['lm']`); of an
    OpenVLA / MiniVLA checkpoint, its `language_model.*` tensors."""
    lm_prefix = "language_model."
    if any(k.startswith(lm_prefix) for k in tensors):
        tensors = {k[len(lm_prefix):]: v for k, v in tensors.items() if k.startswith(lm_prefix)}
    t = {k[len("model."):] if k.startswith("model.") else k: v for k, v in tensors.items()}
    w, h, kh = cfg.width, cfg.heads, cfg.kv_heads
    hd = w // h

    def get(name, shape, optional=False):
        if name not in t:
            if optional:
                return np.zeros(shape, np.float32)
            raise ConfigError(f"checkpoint has no tensor {name!r} (model.{name}); is it a Qwen2 checkpoint "
                              f"with {cfg.depth} layers?")
        a = np.asarray(t[name], np.float32)
        if a.shape != tuple(shape):
            raise ConfigError(f"checkpoint tensor {name} has shape {a.shape}, expected {tuple(shape)} "
                              "from the model config")
        return a

    emb = t.get("embed_tokens.weight")
    if emb is None:
        raise ConfigError("checkpoint has no model.embed_tokens.weight")
    v_hf = emb.shape[0]
    emb = get("embed_tokens.weight", (v_hf, w))
    keep = min(vocab_size, v_hf) if keep_rows is None else int(keep_rows)
    if not 0 < keep <= min(vocab_size, v_hf):
        raise ConfigError(f"keep_rows={keep_rows} must be in [1, min(vocab_size={vocab_size}, "
                          f"checkpoint vocabulary={v_hf})]")
    rng = np.random.default_rng(seed)

    def layer(i):
        p = f"layers.{i}."
        attn = {}
        for n, heads in (("q_proj", h), ("k_proj", kh), ("v_proj", kh)):
            wt = get(p + f"self_attn.{n}.weight", (heads * hd, w))
            b = get(p + f"self_attn.{n}.bias", (heads * hd,), optional=True)
            attn[n] = {"kernel": wt.T.reshape(w, heads, hd), "bias": b.reshape(heads, hd)}
        attn["o_proj"] = {"kernel": get(p + "self_attn.o_proj.weight", (w, h * hd)).T.reshape(h, hd, w)}
        mlp = {n: {"kernel": get(p + f"mlp.{n}.weight", shape).T}
               for n, shape in (("gate_proj", (cfg.mlp, w)), ("up_proj", (cfg.mlp, w)), ("down_proj", (w, cfg.mlp)))}
        return {"self_attn": attn, "mlp": mlp,
                "input_layernorm": {"scale": get(p + "input_layernorm.weight", (w,))},
                "post_attention_layernorm": {"scale": get(p + "post_attention_layernorm.weight", (w,))}}

    layers = [layer(i) for i in range(cfg.depth)]
    if f"layers.{cfg.depth}.input_layernorm.weight" in t:
        raise ConfigError(f"checkpoint has more than model.depth={cfg.depth} layers")
    out: dict[str, Any] = {"embed_tokens": _extend_rows(emb, vocab_size, keep, rng, noise_scale),
                           "norm": {"scale": get("norm.weight", (w,))}}
    if cfg.scan_layers:
        out["layers"] = jax.tree_util.tree_map(lambda *a: np.stack(a), *layers)
    else:
        for i, lyr in enumerate(layers):
            out[f"layers_{i}"] = lyr
    if not cfg.tied_embeddings:
        head = t.get("lm_head.weight")
        if head is None:
            head = emb  # checkpoint tied, model untied: start the head from the embeddings
        head = np.asarray(head, np.float32)
        if head.shape != (v_hf, w):
            raise ConfigError(f"checkpoint lm_head.weight has shape {head.shape}, expected {(v_hf, w)}")
        out["lm_head"] = _extend_rows(head, vocab_size, keep, rng, noise_scale).T.copy()
    return out


def load_hf_lm(ckpt_dir: str, cfg: ModelConfig, vocab_size: int, keep_rows: Optional[int] = None,
               seed: int = 0, noise_scale: float = 0.1, tensors: Optional[dict[str, np.ndarray]] = None) -> dict:
    """Check `cfg` against the checkpoint's config.json, then map its tensors (see module doc;
    `tensors`: the directory's, when already read)."""
    check_lm_config(cfg, read_hf_config(ckpt_dir))
    if tensors is None:
        tensors = load_checkpoint_tensors(ckpt_dir)
    return hf_to_lm_params(tensors, cfg, vocab_size, keep_rows, seed, noise_scale)


def merge_params(params, path: tuple[str, ...], new_tree: dict, what: str = "LM"):
    """`params` (boxed or plain VLA tree) with the subtree at `['params'][path...]` replaced by
    `new_tree`'s values, keeping the logical-axis boxes; the keys and shapes must match."""

    is_box = lambda x: isinstance(x, nn.meta.AxisMetadata)  # noqa: E731
    old = params["params"]
    for key in path:
        old = old[key]
    old_flat, treedef = jax.tree_util.tree_flatten_with_path(old, is_leaf=is_box)
    new_flat = dict(jax.tree_util.tree_flatten_with_path(new_tree)[0])
    if set(new_flat) != {p for p, _ in old_flat}:
        have = {jax.tree_util.keystr(p) for p, _ in old_flat}
        got = {jax.tree_util.keystr(p) for p in new_flat}
        raise ConfigError(f"imported {what} parameters do not match the model: missing {sorted(have - got)[:5]}, "
                          f"unexpected {sorted(got - have)[:5]}")
    leaves = []
    for p, leaf in old_flat:
        new = new_flat[p]
        value = leaf.unbox() if is_box(leaf) else leaf
        if tuple(value.shape) != tuple(new.shape):
            raise ConfigError(f"imported {what} {jax.tree_util.keystr(p)} has shape {tuple(new.shape)}, model "
                              f"expects {tuple(value.shape)}")
        new = np.asarray(new, value.dtype)
        leaves.append(leaf.replace_boxed(new) if is_box(leaf) else new)

    def put(tree, keys):
        out = dict(tree)
        out[keys[0]] = jax.tree_util.tree_unflatten(treedef, leaves) if len(keys) == 1 else put(tree[keys[0]], keys[1:])
        return out

    out = dict(params)
    out["params"] = put(params["params"], tuple(path))
    return out


def merge_lm_params(params, lm_params: dict):
    """`params` (boxed or plain VLA tree) with its `['params']['lm']` values replaced by `lm_params`,
    keeping the logical-axis boxes; shapes must match."""
    return merge_params(params, ("lm",), lm_params)
