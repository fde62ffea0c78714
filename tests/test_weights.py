"""HF Qwen2 safetensors import: our LM's logits equal an independent numpy Qwen2 forward."""

import json
import os
import re
import struct

import jax
import numpy as np
import pytest
from safetensors.numpy import save_file

from ecot_jax.config import ConfigError
from ecot_jax.model.lm import LM
from ecot_jax.model.vla import init_params, preset_model_config
from ecot_jax.model.weights import (
    apply_hf_config, hf_to_lm_params, lm_config_from_hf, load_checkpoint_tensors, load_hf_lm, merge_lm_params,
    read_safetensors)

HF = dict(model_type="qwen2", hidden_size=32, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
          intermediate_size=48, rope_theta=1e6, rms_norm_eps=1e-6, vocab_size=50, tie_word_embeddings=False,
          use_sliding_window=False)


def random_state(hf, seed=0):
    rng = np.random.default_rng(seed)
    w, h, kh, m, v = hf["hidden_size"], hf["num_attention_heads"], hf["num_key_value_heads"], \
        hf["intermediate_size"], hf["vocab_size"]
    hd = w // h
    r = lambda *s: (0.2 * rng.standard_normal(s)).astype(np.float32)  # noqa: E731
    sd = {"model.embed_tokens.weight": r(v, w), "model.norm.weight": 1 + r(w)}
    for i in range(hf["num_hidden_layers"]):
        p = f"model.layers.{i}."
        sd.update({p + "self_attn.q_proj.weight": r(h * hd, w), p + "self_attn.q_proj.bias": r(h * hd),
                   p + "self_attn.k_proj.weight": r(kh * hd, w), p + "self_attn.k_proj.bias": r(kh * hd),
                   p + "self_attn.v_proj.weight": r(kh * hd, w), p + "self_attn.v_proj.bias": r(kh * hd),
                   p + "self_attn.o_proj.weight": r(w, h * hd),
                   p + "mlp.gate_proj.weight": r(m, w), p + "mlp.up_proj.weight": r(m, w),
                   p + "mlp.down_proj.weight": r(w, m),
                   p + "input_layernorm.weight": 1 + r(w), p + "post_attention_layernorm.weight": 1 + r(w)})
    if not hf["tie_word_embeddings"]:
        sd["lm_head.weight"] = r(v, w)
    return sd


def numpy_qwen2(sd, hf, ids):
    """Reference Qwen2 forward (float64) for one sequence of token ids -> logits [T, V]."""
    w, h, kh = hf["hidden_size"], hf["num_attention_heads"], hf["num_key_value_heads"]
    hd, eps, T = w // h, hf["rms_norm_eps"], len(ids)
    g = {k: v.astype(np.float64) for k, v in sd.items()}
    rms = lambda x, s: x / np.sqrt(np.mean(x * x, -1, keepdims=True) + eps) * s  # noqa: E731
    inv = 1.0 / hf["rope_theta"] ** (np.arange(0, hd, 2) / hd)
    f = np.arange(T)[:, None] * inv
    cos, sin = np.cos(np.concatenate([f, f], -1)), np.sin(np.concatenate([f, f], -1))
    rope = lambda x: x * cos[:, None] + np.concatenate([-x[..., hd // 2:], x[..., :hd // 2]], -1) * sin[:, None]  # noqa
    x = g["model.embed_tokens.weight"][ids]
    for i in range(hf["num_hidden_layers"]):
        p = f"model.layers.{i}."
        a = rms(x, g[p + "input_layernorm.weight"])
        proj = lambda n, heads: (a @ g[p + f"self_attn.{n}.weight"].T + g[p + f"self_attn.{n}.bias"]).reshape(T, heads, hd)  # noqa
        q, k, v = rope(proj("q_proj", h)), rope(proj("k_proj", kh)), proj("v_proj", kh)
        k, v = np.repeat(k, h // kh, axis=1), np.repeat(v, h // kh, axis=1)
        s = np.einsum("thd,shd->hts", q, k) / np.sqrt(hd)
        s = np.where(np.tril(np.ones((T, T), bool))[None], s, -np.inf)
        pr = np.exp(s - s.max(-1, keepdims=True))
        pr /= pr.sum(-1, keepdims=True)
        o = np.einsum("hts,shd->thd", pr, v).reshape(T, h * hd)
        x = x + o @ g[p + "self_attn.o_proj.weight"].T
        a = rms(x, g[p + "post_attention_layernorm.weight"])
        gate = a @ g[p + "mlp.gate_proj.weight"].T
        x = x + ((gate / (1 + np.exp(-gate))) * (a @ g[p + "mlp.up_proj.weight"].T)) @ g[p + "mlp.down_proj.weight"].T
    x = rms(x, g["model.norm.weight"])
    head = g["model.embed_tokens.weight"] if hf["tie_word_embeddings"] else g["lm_head.weight"]
    return x @ head.T


def write_checkpoint(d, hf, sd, shards=1):
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(hf, f)
    names = sorted(sd)
    if shards == 1:
        save_file(sd, os.path.join(d, "model.safetensors"))
        return
    weight_map = {}
    for s in range(shards):
        part = names[s::shards]
        fname = f"model-{s + 1:05d}-of-{shards:05d}.safetensors"
        save_file({n: sd[n] for n in part}, os.path.join(d, fname))
        weight_map.update({n: fname for n in part})
    with open(os.path.join(d, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {}, "weight_map": weight_map}, f)


def write_bf16_safetensors(path, sd):
    """A bfloat16 safetensors file written by hand (numpy has no bf16); returns the rounded fp32 values."""
    header, blobs, off, rounded = {}, [], 0, {}
    for name, a in sd.items():
        bits = (a.astype(np.float32).view(np.uint32) >> 16).astype(np.uint16)  # truncation to bf16
        rounded[name] = (bits.astype(np.uint32) << 16).view(np.float32)
        b = bits.tobytes()
        header[name] = {"dtype": "BF16", "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header).encode()
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))
    return rounded


def lm_logits(cfg, vocab, params, ids):
    return np.asarray(jax.jit(lambda p, t: LM(cfg, vocab).apply({"params": p}, t))(params, ids))


@pytest.fixture(scope="module")
def cfg():
    return apply_hf_config(preset_model_config("tiny", dtype="float32"), HF)


def test_sharded_untied_import_matches_numpy(tmp_path, cfg):
    sd = random_state(HF, seed=0)
    write_checkpoint(str(tmp_path), HF, sd, shards=2)
    vocab = HF["vocab_size"] + 6  # our special + action tokens appended
    lm = load_hf_lm(str(tmp_path), cfg, vocab)
    ids = np.array([[3, 17, 41, 8, 0, 22, 49, 5, 11]], np.int32)
    ours = lm_logits(cfg, vocab, lm, ids)[0]
    ref = numpy_qwen2(sd, HF, ids[0])
    np.testing.assert_allclose(ours[:, :HF["vocab_size"]], ref, atol=1e-4, rtol=1e-4)
    emb = sd["model.embed_tokens.weight"]
    np.testing.assert_array_equal(lm["embed_tokens"][:50], emb)
    new = lm["embed_tokens"][50:]
    assert new.shape == (6, 32)
    assert np.abs(new - emb.mean(0)).max() < 0.5 * np.abs(emb - emb.mean(0)).max()
    assert np.std(new, axis=0).mean() > 0  # noise breaks the symmetry between new tokens
    assert lm["lm_head"].shape == (32, vocab)


def test_tied_bf16_single_file(tmp_path, cfg):
    hf = dict(HF, tie_word_embeddings=True)
    rounded = write_bf16_safetensors(str(tmp_path / "model.safetensors"), random_state(hf, seed=1))
    with open(tmp_path / "config.json", "w") as f:
        json.dump(hf, f)
    tied = apply_hf_config(cfg, str(tmp_path))
    assert tied.tied_embeddings
    lm = load_hf_lm(str(tmp_path), tied, 50, keep_rows=45)  # rows 45..49 re-initialised
    assert "lm_head" not in lm
    np.testing.assert_array_equal(lm["embed_tokens"][:45], rounded["model.embed_tokens.weight"][:45])
    assert not np.allclose(lm["embed_tokens"][45:], rounded["model.embed_tokens.weight"][45:])
    ids = np.array([[1, 2, 30, 44, 7]], np.int32)
    ours = lm_logits(tied, 50, lm, ids)[0]
    ref_sd = dict(rounded)
    ref_sd["model.embed_tokens.weight"] = lm["embed_tokens"]
    np.testing.assert_allclose(ours, numpy_qwen2(ref_sd, hf, ids[0]), atol=1e-4, rtol=1e-4)


def test_config_mapping_and_mismatch_errors(tmp_path, cfg):
    write_checkpoint(str(tmp_path), HF, random_state(HF))
    got = lm_config_from_hf(str(tmp_path))
    assert got == dict(width=32, depth=2, heads=4, kv_heads=2, mlp=48, rope_theta=1e6, tied_embeddings=False,
                       norm_eps=1e-6)
    with pytest.raises(ConfigError, match="model.width=64"):
        load_hf_lm(str(tmp_path), preset_model_config("tiny"), 60)
    with pytest.raises(ConfigError, match="model_type"):
        lm_config_from_hf(dict(HF, model_type="gpt2"))
    with pytest.raises(ConfigError, match="config.json"):
        load_hf_lm(str(tmp_path / "nowhere"), cfg, 60)
    with pytest.raises(ConfigError, match="keep_rows"):
        hf_to_lm_params(load_checkpoint_tensors(str(tmp_path)), cfg, 60, keep_rows=55)
    sd = random_state(HF)
    sd["model.layers.1.mlp.up_proj.weight"] = sd["model.layers.1.mlp.up_proj.weight"][:5]
    with pytest.raises(ConfigError, match="up_proj"):
        hf_to_lm_params(sd, cfg, 60)


def test_merge_into_vla_params(tmp_path, cfg):
    sd = random_state(HF, seed=2)
    write_checkpoint(str(tmp_path), HF, sd)
    lm = load_hf_lm(str(tmp_path), cfg, 60)
    params = init_params(jax.random.PRNGKey(0), cfg, 60, 32)
    merged = merge_lm_params(params, lm)
    q = merged["params"]["lm"]["layers"]["self_attn"]["q_proj"]["kernel"]
    assert q.names == ("layers", "embed", "heads", "head_dim")  # boxes kept
    np.testing.assert_array_equal(np.asarray(q.value[1]),
                                  sd["model.layers.1.self_attn.q_proj.weight"].T.reshape(32, 4, 8))
    np.testing.assert_array_equal(np.asarray(merged["params"]["vision"]["pos_embed"].value),
                                  np.asarray(params["params"]["vision"]["pos_embed"].value))
    with pytest.raises(ConfigError, match="do not match"):
        merge_lm_params(params, {k: v for k, v in lm.items() if k != "norm"})


def test_read_safetensors_rejects_garbage(tmp_path):
    p = tmp_path / "x.safetensors"
    p.write_bytes(b"abc")
    with pytest.raises(ConfigError, match="not a safetensors"):
        read_safetensors(str(p))
    good = tmp_path / "good.safetensors"
    save_file({"a": np.ones((16, 32), np.float32)}, str(good))
    raw = good.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])

    def with_header(h):
        b = json.dumps(h).encode()
        return struct.pack("<Q", len(b)) + b + raw[8 + n:]

    cases = {"truncated": raw[:-100], "list header": with_header([1, 2]),
             "no offsets": with_header({"a": {"dtype": "F32", "shape": [16, 32]}}),
             "huge header": struct.pack("<Q", 10 ** 12) + raw[8:]}
    for name, data in cases.items():
        p.write_bytes(data)
        with pytest.raises(ConfigError, match="is not a safetensors file, or it is truncated or damaged") as e:
            read_safetensors(str(p))
        assert str(p) in str(e.value), name
    with pytest.raises(ConfigError, match="cannot be read"):
        read_safetensors(str(tmp_path / "missing.safetensors"))


def test_rope_base_from_either_place_and_scaling_refused():
    """transformers 5 keeps the rotary base under rope_parameters.rope_theta: it is read there
    too (not silently replaced by 10000); a scaled rotary variant is refused by name."""
    top = {k: v for k, v in HF.items() if k != "rope_theta"}
    assert lm_config_from_hf(dict(top, rope_parameters={"rope_type": "default", "rope_theta": 1e6}))["rope_theta"] == 1e6
    assert lm_config_from_hf(dict(HF, rope_parameters={"rope_type": "default"}))["rope_theta"] == HF["rope_theta"]
    assert lm_config_from_hf(dict(top, rope_scaling=None))["rope_theta"] == 10000.0
    for bad, msg in ((dict(top, rope_parameters={"rope_type": "yarn", "rope_theta": 1e6, "factor": 4.0}),
                      "rope_parameters.rope_type='yarn' is not supported"),
                     (dict(HF, rope_scaling={"type": "linear", "factor": 2.0}), "rope_scaling.rope_type='linear'"),
                     (dict(HF, rope_parameters={"rope_type": "default", "rope_theta": 5e5}), "disagree"),
                     (dict(top, rope_theta="big"), "rope_theta must be a positive number")):
        with pytest.raises(ConfigError, match=re.escape(msg)):
            lm_config_from_hf(bad)


def test_bad_checkpoint_configs_are_named(tmp_path):
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        lm_config_from_hf(str(tmp_path))
    for bad, msg in ((dict(HF, hidden_size=None), "hidden_size"), (dict(HF, hidden_act="gelu"), "hidden_act"),
                     (dict(HF, mlp_bias=True), "mlp_bias"), (dict(HF, hidden_size=30), "not a multiple"),
                     (dict(HF, num_key_value_heads=3), "num_key_value_heads")):
        with pytest.raises(ConfigError, match=msg):
            lm_config_from_hf(bad)
    (tmp_path / "model.safetensors.index.json").write_text("{}")
    with pytest.raises(ConfigError, match="weight_map"):
        load_checkpoint_tensors(str(tmp_path))


def test_trainer_starts_from_init_from(tmp_path):
    """model.init_from: the trainer takes the LM's sizes and parameters from the checkpoint."""
    from ecot_jax.config import load_config
    from ecot_jax.parallel import make_mesh
    from ecot_jax.train import Trainer

    sd = random_state(HF, seed=3)
    write_checkpoint(str(tmp_path / "hf"), HF, sd)
    cfg = load_config(overrides=["sim.image_size=32", f"model.init_from={tmp_path / 'hf'}",
                                 "model.dtype=float32"])
    from ecot_jax.config import RunSpec
    from ecot_jax.model.vla import padded_vocab

    cfg = cfg.replace(model=apply_hf_config(cfg.model, cfg.model.init_from))
    trainer = Trainer(cfg, RunSpec.of_config(cfg, 60, padded_vocab(60)), 10, make_mesh(cfg.train.mesh))
    params = jax.device_get(trainer.init_params(0, keep_rows=40))
    lm = params["lm"]
    q = sd["model.layers.1.self_attn.q_proj.weight"]  # [heads*hd, width]
    np.testing.assert_allclose(lm["layers"]["self_attn"]["q_proj"]["kernel"][1], q.T.reshape(32, 4, 8), atol=1e-6)
    np.testing.assert_array_equal(lm["embed_tokens"][:40], sd["model.embed_tokens.weight"][:40])
    assert lm["embed_tokens"].shape[0] == trainer.vocab  # rows past 40 are new
