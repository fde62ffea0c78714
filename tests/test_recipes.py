"""Recipes: which tokens carry loss, the random draws' distributions, truncation, and that the
test-time prefixes equal the training layouts up to the first generated token."""

import json
import os
import random
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats as sstats

from ecot_jax import recipes
from ecot_jax.config import ConfigError, RecipeConfig, TrainConfig
from ecot_jax.data import schema
from ecot_jax.data.schema import ReasoningRecord
from ecot_jax.recipes import KIND, Layout
from ecot_jax.tokenize.text import TextTokenizer

CFG = RecipeConfig(max_len=512, buckets=(64, 128, 256, 512))
INSTRUCTIONS = ["Put the black bowl on the plate", "open the top drawer of the cabinet",
                "turn on the stove, then: wait", "pick up the 'alphabet soup' and place it in the basket"]
PLANS = ["move to the black bowl", "grasp the black bowl", "move the bowl to the plate", "release it, then stop"]
TEXTS = ["The bowl is left of the plate, so: grasp it [now].", 'It says "open", {not} closed',
         "thus the robot should move: left, then down", "The gripper is empty."]


def _record(rng: random.Random, gripper=True) -> ReasoningRecord:
    return ReasoningRecord(
        plan=tuple(rng.sample(PLANS, rng.randint(1, 4))), subtask_reason=rng.choice(TEXTS),
        subtask=rng.choice(PLANS), move_reason=rng.choice(TEXTS),
        move=rng.choice(["move left", "move up, close gripper", "stop"]),
        gripper=(rng.randint(0, 127), rng.randint(0, 127)) if gripper else None,
        bboxes=tuple((n, (1, 2, rng.randint(3, 60), 40)) for n in rng.sample(["black bowl 1", "plate", "basket 2"], 2)))


def _sample(rng: random.Random, reasoning=True, gripper=True) -> dict:
    return {"instruction": rng.choice(INSTRUCTIONS), "reasoning": _record(rng, gripper) if reasoning else None,
            "action_codes": np.array([rng.randrange(256) for _ in range(7)], np.int32),
            "image": np.zeros((8, 8, 3), np.uint8), "episode": 0, "step": 0}


@pytest.fixture(scope="module")
def tok():
    rng = random.Random(0)
    texts = INSTRUCTIONS + [schema.render(_record(rng)) for _ in range(200)]
    return TextTokenizer.train(texts, vocab_size=400)


@pytest.fixture(scope="module")
def samples():
    rng = random.Random(1)
    return [_sample(rng, gripper=i % 3 != 0) for i in range(40)]


def _fn(name, tok, cfg=CFG, stage=None):
    return recipes.make_layout_fn(name, tok, cfg, stage=stage, with_info=True)


def _check_wellformed(lay: Layout, tok):
    assert lay.tokens.dtype == np.int32 and lay.loss_mask.dtype == bool and lay.kind.dtype == np.int8
    assert len(lay.tokens) == len(lay.loss_mask) == len(lay.kind)
    # Kinds come in a fixed order: prompt, thinking, reasoning, marker, action, eos.
    assert np.all(np.diff(lay.kind) >= 0)
    assert lay.kind[0] == KIND["prompt"] and lay.tokens[0] == tok.bos_id and lay.kind[-1] == KIND["eos"]
    assert lay.tokens[-1] == tok.eos_id
    # Control ids appear only as their own kind.
    assert np.all((lay.tokens == tok.think_id) == (lay.kind == KIND["thinking"]))
    assert np.all((lay.tokens == tok.action_marker_id) == (lay.kind == KIND["action_marker"]))
    assert np.all(tok.is_action_id(lay.tokens) == (lay.kind == KIND["action"]))
    assert np.sum(lay.tokens == tok.bos_id) == 1 and np.sum(lay.tokens == tok.eos_id) == 1
    assert not np.any(lay.tokens == tok.pad_id)
    assert not np.any(lay.loss_mask[lay.kind == KIND["prompt"]])
    assert not np.any(lay.loss_mask[lay.kind == KIND["thinking"]])
    assert np.all(lay.loss_mask[lay.kind == KIND["action"]]) and lay.loss_mask[-1]


def _loss_kinds(lay):
    return {recipes.KIND_NAMES[k] for k in np.unique(lay.kind[lay.loss_mask])}


def _kinds(lay):
    return {recipes.KIND_NAMES[k] for k in np.unique(lay.kind)}


def _reasoning_text(lay, tok):
    return tok.decode(lay.tokens[lay.kind == KIND["reasoning"]])


def test_vla_and_ecot_layouts(tok, samples):
    vla, ecot = _fn("vla", tok), _fn("ecot", tok)
    g = np.random.default_rng(0)
    for s in samples:
        lv, _ = vla(s, g)
        _check_wellformed(lv, tok)
        assert _kinds(lv) == {"prompt", "action_marker", "action", "eos"}
        assert _loss_kinds(lv) == {"action", "eos"}
        assert np.array_equal(lv.tokens[lv.kind == KIND["action"]], tok.code_to_id(s["action_codes"]))
        assert tok.decode(lv.tokens[lv.kind == KIND["prompt"]]) == recipes.prompt_text(s["instruction"])
        le, info = ecot(s, g)
        _check_wellformed(le, tok)
        assert _loss_kinds(le) == {"reasoning", "action_marker", "action", "eos"}
        assert _reasoning_text(le, tok) == " " + schema.render(s["reasoning"])
        assert info["kept_steps"] == info["reasoning_steps"] == len(schema.segments(s["reasoning"]))
    bare = {**samples[0], "reasoning": None}
    assert all(np.array_equal(a, b) for a, b in zip(ecot(bare, g)[0], vla(bare, g)[0]))


def test_prompt_is_lowercased_minivla(tok):
    assert recipes.prompt_text("  Open The Drawer ") == "What action should the robot take to open the drawer?"


def test_pretrain_stages(tok, samples):
    r, a, v = _fn("pretrain", tok, stage="reasoning"), _fn("pretrain", tok, stage="action"), _fn("vla", tok)
    g = np.random.default_rng(0)
    for s in samples[:10]:
        lr, _ = r(s, g)
        _check_wellformed(lr, tok)
        assert _kinds(lr) == {"prompt", "reasoning", "eos"} and _loss_kinds(lr) == {"reasoning", "eos"}
        assert all(np.array_equal(x, y) for x, y in zip(a(s, g)[0], v(s, g)[0]))
    st = recipes.stages("pretrain", TrainConfig(steps=100), CFG)
    assert st == [("reasoning", 50), ("action", 100)]
    assert recipes.stages("pretrain", TrainConfig(steps=100), replace(CFG, reasoning_steps=7))[0] == ("reasoning", 7)
    assert recipes.stages("dropout", TrainConfig(steps=100), CFG) == [("main", 100)]
    with pytest.raises(ConfigError, match="stage"):
        recipes.make_layout_fn("pretrain", tok, CFG)
    with pytest.raises(ConfigError, match="stage"):
        recipes.make_layout_fn("vla", tok, CFG, stage="reasoning")


def test_cotrain_mix_is_half(tok, samples):
    fn = _fn("cotrain", tok)
    g = np.random.default_rng(123)
    n, n_reason = 4000, 0
    for i in range(n):
        lay, info = fn(samples[i % len(samples)], g)
        has_r = KIND["reasoning"] in lay.kind
        has_a = KIND["action"] in lay.kind
        assert has_r != has_a  # never both
        if has_r:
            assert _loss_kinds(lay) == {"reasoning", "eos"} and info["form"] == "reasoning"
        else:
            assert _loss_kinds(lay) == {"action", "eos"} and info["form"] == "vla"
        n_reason += has_r
    assert sstats.binomtest(n_reason, n, 0.5).pvalue > 1e-3
    assert recipes.batch_multiplier("cotrain") == 2 and recipes.batch_multiplier("ecot") == 1
    lopsided = _fn("cotrain", tok, replace(CFG, cotrain_prob=0.0))
    assert all(lopsided(s, g)[1]["form"] == "vla" for s in samples)


@pytest.mark.parametrize("name", ["dropout", "scaffold"])
def test_dropout_k_uniform_and_losses(tok, samples, name):
    fn = _fn(name, tok)
    g = np.random.default_rng(7)
    s = next(x for x in samples if x["reasoning"].gripper is not None)
    segs = [t for _, t in schema.segments(s["reasoning"])]
    K = len(segs)
    assert K == 7
    draws = 7000
    counts = np.zeros(K + 1, int)
    kept_per_step = np.zeros(K, int)
    for _ in range(draws):
        lay, info = fn(s, g)
        _check_wellformed(lay, tok)
        text = _reasoning_text(lay, tok)
        kept_texts = [f"{t} {v}" for t, v in schema.parse_pairs(text[1:])] if text else []
        # The kept steps are exactly a subsequence of the segments, in order.
        idx = [segs.index(t) for t in kept_texts]
        assert idx == sorted(idx) and len(set(idx)) == len(idx)
        assert info["kept_steps"] == len(kept_texts)
        counts[K - len(kept_texts)] += 1
        kept_per_step[idx] += 1
        if name == "dropout":
            want = {"action", "eos"} | ({"reasoning", "action_marker"} if kept_texts else set())
            assert np.all(lay.loss_mask[lay.kind == KIND["reasoning"]])
        else:
            want = {"action", "eos"}
        assert _loss_kinds(lay) == want
    p = sstats.chisquare(counts).pvalue
    assert p > 1e-3, (counts, p)
    # Each step is kept half the time overall (E[K - k] / K = 1/2).
    assert np.all(np.abs(kept_per_step / draws - 0.5) < 0.04), kept_per_step / draws
    bare = {**s, "reasoning": None}
    assert fn(bare, g)[1]["form"] == "vla"


def test_thinking_counts_cover_range(tok, samples):
    fn = _fn("thinking", tok)
    g = np.random.default_rng(3)
    ns = []
    for i in range(6000):
        lay, info = fn(samples[i % len(samples)], g)
        n = int(np.sum(lay.kind == KIND["thinking"]))
        assert n == info["thinking_tokens"]
        ns.append(n)
        if i < 50:
            _check_wellformed(lay, tok)
            assert _loss_kinds(lay) == {"action", "eos"} and KIND["reasoning"] not in lay.kind
    ns = np.array(ns)
    assert ns.min() == 50 and ns.max() == 350
    assert len(np.unique(ns)) == 301  # every N in [50, 350] drawn


def test_thinking_token_only_as_thinking(tok, samples):
    assert tok.think_id not in tok.encode(" . . ." + schema.render(samples[0]["reasoning"]))
    g = np.random.default_rng(0)
    for name in recipes.RECIPES:
        stage = "reasoning" if name == "pretrain" else None
        fn = _fn(name, tok, stage=stage)
        for s in samples:
            lay, _ = fn(s, g)
            assert np.all((lay.tokens == tok.think_id) == (lay.kind == KIND["thinking"]))


def _first(lay, kind):
    return int(np.flatnonzero(lay.kind == KIND[kind])[0])


def test_train_and_test_layouts_agree(tok, samples):
    g = np.random.default_rng(11)
    for s in samples[:12]:
        direct = recipes.inference_prefix("direct", s["instruction"], tok)
        reason = recipes.inference_prefix("reason", s["instruction"], tok)
        # direct: every action-only training form, up to the first action token.
        forms = [_fn("vla", tok)(s, g)[0], _fn("pretrain", tok, stage="action")(s, g)[0]]
        for name in ("cotrain", "dropout", "scaffold"):
            fn = _fn(name, tok)
            lay = next(l for l, info in (fn(s, g) for _ in range(400)) if info["form"] == "vla")
            forms.append(lay)
        for lay in forms:
            assert np.array_equal(direct, lay.tokens[:_first(lay, "action")])
        # reason: the reasoning forms, up to the first reasoning token; ecot's reasoning and marker follow.
        ecot, _ = _fn("ecot", tok)(s, g)
        full = [ecot, _fn("pretrain", tok, stage="reasoning")(s, g)[0]]
        for name in ("cotrain", "dropout"):
            fn = _fn(name, tok)
            want = "reasoning" if name == "cotrain" else "dropout"
            full.append(next(l for l, info in (fn(s, g) for _ in range(400))
                             if info["form"] == want and info["kept_steps"] in (0, info["reasoning_steps"])
                             and KIND["reasoning"] in l.kind and (name == "cotrain" or info["kept_steps"] > 0)))
        for lay in full:
            assert np.array_equal(reason, lay.tokens[:_first(lay, "reasoning")])
        steps = np.concatenate([tok.encode(" " + t) for _, t in schema.segments(s["reasoning"])])
        assert np.array_equal(np.concatenate([reason, steps, [tok.action_marker_id]]),
                              ecot.tokens[:_first(ecot, "action")])
        # thinking:N
        lay, info = _fn("thinking", tok)(s, g)
        pre = recipes.inference_prefix(f"thinking:{info['thinking_tokens']}", s["instruction"], tok)
        assert np.array_equal(pre, lay.tokens[:_first(lay, "action")])
    for name in recipes.RECIPES:
        mode = recipes.parse_mode(recipes.default_mode(name))
        assert mode.name == {"ecot": "reason", "thinking": "thinking"}.get(name, "direct")


def test_parse_mode():
    assert recipes.parse_mode("direct") == recipes.Mode("direct", 0)
    assert recipes.parse_mode("thinking:200") == recipes.Mode("thinking", 200)
    assert str(recipes.parse_mode("thinking:100")) == "thinking:100"
    assert recipes.generates_reasoning("reason") and not recipes.generates_reasoning("direct")
    for bad in ("thinking", "thinking:0", "thinking:-3", "thinking:abc", "reasoning", "", None):
        with pytest.raises(ConfigError, match="mode"):
            recipes.parse_mode(bad)


def test_truncation_drops_reasoning_tail(tok, samples):
    s = samples[1]
    full, _ = _fn("ecot", tok)(s, np.random.default_rng(0))
    cfg = replace(CFG, max_len=80, buckets=(80,))
    lay, info = _fn("ecot", tok, cfg)(s, np.random.default_rng(0))
    assert len(lay.tokens) == 80 and info["truncated"] == len(full.tokens) - 80
    for k in ("prompt", "action_marker", "action", "eos"):
        assert np.array_equal(lay.tokens[lay.kind == KIND[k]], full.tokens[full.kind == KIND[k]])
    r_full, r_cut = full.tokens[full.kind == KIND["reasoning"]], lay.tokens[lay.kind == KIND["reasoning"]]
    assert np.array_equal(r_cut, r_full[: len(r_cut)]) and len(r_cut) > 0
    # thinking tokens are cut when nothing else can be.
    th, info = _fn("thinking", tok, replace(CFG, max_len=80, buckets=(80,), think_min=200, think_max=200))(
        s, np.random.default_rng(0))
    assert len(th.tokens) == 80 and info["thinking_tokens"] == np.sum(th.kind == KIND["thinking"]) < 200
    with pytest.raises(ValueError, match="max_len"):
        _fn("vla", tok, replace(CFG, max_len=12, buckets=(12,)))({**s, "instruction": "word " * 40},
                                                                 np.random.default_rng(0))


def test_collate_and_errors(tok, samples):
    fn = recipes.make_layout_fn("dropout", tok, CFG)
    g = np.random.default_rng(0)
    lays = [fn(s, g) for s in samples[:6]]
    assert all(isinstance(l, Layout) for l in lays)
    batch = recipes.collate(lays, tok.pad_id, CFG.buckets)
    L = batch["tokens"].shape[1]
    assert L == recipes.bucket_length(max(len(l.tokens) for l in lays), CFG.buckets) and L in CFG.buckets
    assert batch["tokens"].dtype == np.int32 and batch["kind"].dtype == np.int8
    for row, l in zip(range(6), lays):
        n = len(l.tokens)
        assert np.all(batch["kind"][row, n:] == KIND["pad"]) and not batch["loss_mask"][row, n:].any()
        assert np.all(batch["tokens"][row, n:] == tok.pad_id)
    with pytest.raises(ConfigError, match="unknown recipe"):
        recipes.make_layout_fn("ecott", tok, CFG)
    with pytest.raises(ConfigError, match="buckets"):
        recipes.make_layout_fn("vla", tok, replace(CFG, buckets=(0, 128)))
    assert recipes.effective_buckets(replace(CFG, buckets=(128, 64, 1024))) == (64, 128, 512)
    with pytest.raises(ConfigError, match="think_min"):
        recipes.make_layout_fn("thinking", tok, replace(CFG, think_min=10, think_max=5))
    with pytest.raises(ConfigError, match="cotrain_prob"):
        recipes.make_layout_fn("cotrain", tok, replace(CFG, cotrain_prob=1.5))
    with pytest.raises(ValueError, match="action_codes"):
        fn({**samples[0], "action_codes": np.arange(6)}, g)
    with pytest.raises(ValueError, match="action_codes"):
        fn({**samples[0], "action_codes": np.full(7, 999)}, g)


def test_cli_inspect(tmp_path, tok, capsys):
    from ecot_jax.data.store import DatasetWriter

    rng = random.Random(5)
    d = str(tmp_path / "ds")
    w = DatasetWriter(d, image_size=8)
    for e in range(2):
        T = 6
        w.add_episode(np.zeros((T, 8, 8, 3), np.uint8), np.random.default_rng(e).uniform(-1, 1, (T, 7)).astype(np.float32),
                      np.zeros((T, 8), np.float32), INSTRUCTIONS[e], f"task{e}",
                      [ReasoningRecord(**{**_record(rng).__dict__, "bboxes": (("bowl", (0, 0, 7, 7)),),
                                          "gripper": (3, 4)}) if t % 2 == 0 else None for t in range(T)],
                      file_path=f"f{e}", demo_id=e)
    w.close()
    # the tokenizers where training caches them for the CLI's (tiny preset) settings
    from ecot_jax.config import load_config
    from ecot_jax.data.store import open_dataset
    from ecot_jax.tokenize.cache import tokenizer_cache_paths

    text_dir, vq_dir = tokenizer_cache_paths(load_config("tiny"), os.path.join(d, "tokenizers"), open_dataset(d))
    tok.save(text_dir)
    out = str(tmp_path / "layouts.json")
    rc = recipes.main(["--recipe", "cotrain", "--data", d, "--n", "3", "--seed", "1", "--json", out])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "*action" in printed and "prompt" in printed
    objs = json.load(open(out))
    assert len(objs) == 6  # cotrain doubles the batch
    for o in objs:
        assert set(o) == {"reasoning_steps", "kept_steps", "thinking_tokens", "tokens_by_kind", "loss_tokens_by_kind"}
        assert set(o["tokens_by_kind"]) == set(KIND)
        total = sum(o["tokens_by_kind"].values())
        assert total in (32, 64, 128, 256)  # the tiny preset's buckets (the CLI default)
        assert o["loss_tokens_by_kind"]["prompt"] == 0 and o["loss_tokens_by_kind"]["pad"] == 0
        assert o["tokens_by_kind"]["eos"] == 1
    rc = recipes.main(["--recipe", "thinking", "--data", d, "--n", "2", "--json", out,
                       "--set", "recipe.max_len=512", "--set", "recipe.buckets=[128,512]"])
    objs = json.load(open(out))
    assert rc == 0 and all(50 <= o["thinking_tokens"] <= 350 for o in objs)
    assert all(o["tokens_by_kind"]["thinking"] == o["thinking_tokens"] for o in objs)
    # The VQ's codes are used once training has fitted them.
    os.makedirs(vq_dir)
    np.save(os.path.join(vq_dir, "action_codes.npy"), np.full((12, 7), 5, np.int32))
    capsys.readouterr()
    assert recipes.main(["--recipe", "vla", "--data", d, "--n", "2"]) == 0
    assert "<a5>" * 7 in capsys.readouterr().out
    from ecot_jax.cli import main_wrapper
    assert main_wrapper(recipes.main)(["--recipe", "nope", "--data", d]) == 2
    assert main_wrapper(recipes.main)(["--recipe", "vla", "--data", str(tmp_path / "missing")]) == 2
