"""Speculative greedy decoding (reference-lookup drafts) gives plain greedy decoding's output."""

import math

import jax
import numpy as np
import pytest

from ecot_jax.model import Decoder, init_params, preset_model_config
from ecot_jax.model.speculative import SpeculativeDecoder

VOCAB, IMAGE = 64, 32
ACTION_BASE, NUM_CODES, MARKER, EOS, BANNED = 40, 20, 5, 2, (0, 1)
B, LP, MAX_NEW, MIN_NEW, K = 3, 8, 24, 3, 3
LENGTHS = np.array([5, 3, 8], np.int32)
# random tiny models: the init's scale (x1 falls into repeating one token; x10 varies more)
MODELS = ((0, 1.0), (1, 10.0), (2, 10.0))


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


@pytest.fixture(scope="module")
def setup():
    cfg = preset_model_config("tiny", dtype="float32")
    plain = Decoder(cfg, VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, banned_ids=BANNED)
    # segments of 8: the loop crosses cache growths (with plain's one segment, 24 slots)
    spec = SpeculativeDecoder(cfg, VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, banned_ids=BANNED,
                              kv_segment=8, speculate=K)
    cases = []
    for seed, scale in MODELS:
        params = init_params(jax.random.PRNGKey(seed), cfg, VOCAB, IMAGE)
        params = jax.tree_util.tree_map(lambda x: x * scale if x.ndim >= 2 else x, params)
        images = np.asarray(jax.random.randint(jax.random.PRNGKey(10 + seed), (B, IMAGE, IMAGE, 3), 0, 256),
                            np.uint8)
        prefix = np.array(jax.random.randint(jax.random.PRNGKey(20 + seed), (B, LP), 6, ACTION_BASE), np.int32)
        prefix[2, LENGTHS[2] - 1] = MARKER  # row 2: direct mode (prefix ends with ACTION:)
        for b in range(B):
            prefix[b, LENGTHS[b]:] = 0
        args = (params, images, prefix, LENGTHS, jax.random.PRNGKey(0), MAX_NEW, 0.0, MIN_NEW)
        cases.append(dict(args=args, greedy=_np(plain(*args))))
    return dict(plain=plain, spec=spec, cases=cases)


def _drafts(greedy, other):
    """Reference sequences [B, MAX_NEW] and lengths: name -> (ref, lengths)."""
    rng = np.random.default_rng(0)
    tok, num = greedy.tokens, greedy.num_tokens
    full = np.full(B, MAX_NEW, np.int32)
    corrupt = tok.copy()
    flip = rng.random(tok.shape) < 0.3
    corrupt[flip] = rng.integers(0, VOCAB, int(flip.sum()))
    shifted = np.concatenate([tok[:, :3], rng.integers(6, ACTION_BASE, (B, 2)), tok[:, 3:9], tok[:, 10:]],
                             axis=1)[:, :MAX_NEW]
    early_marker = tok.copy()
    early_marker[:, 1] = MARKER  # a marker before min_new_tokens: never accepted
    wrong_actions = tok.copy()
    for b in range(B):
        acts = np.arange(num[b] - 7, num[b])
        wrong_actions[b, acts] = ACTION_BASE + (tok[b, acts] - ACTION_BASE + 1) % NUM_CODES
    odd_ids = np.where(rng.random(tok.shape) < 0.5, 1000, -5).astype(np.int32)
    return {
        "perfect": (tok, num),
        "none": (tok, np.zeros(B, np.int32)),
        "all_wrong": (np.zeros_like(tok), full),  # id 0 is banned: every drafted token is rejected
        "corrupted_30pct": (corrupt, num),
        "shifted": (shifted, full),
        "early_marker": (early_marker, num),
        "wrong_actions": (wrong_actions, num),  # crosses the marker into other action tokens
        "out_of_vocab": (odd_ids, full),
        "another_model": (other.tokens, other.num_tokens),
    }


def test_outputs_equal_plain_greedy(setup):
    spec, cases = setup["spec"], setup["cases"]
    for c, case in enumerate(cases):
        other = cases[(c + 1) % len(cases)]["greedy"]
        for name, (ref, lens) in _drafts(case["greedy"], other).items():
            out = _np(spec(*case["args"], draft=ref, draft_lengths=lens))
            for field in ("tokens", "num_tokens", "codes"):
                np.testing.assert_array_equal(getattr(out, field), getattr(case["greedy"], field),
                                              err_msg=f"model {c}, draft {name}: {field}")
    assert spec._spec_jit._cache_size() == 1  # drafts and parameters are traced


def test_acceptance_accounting(setup):
    spec, cases = setup["spec"], setup["cases"]
    for case in cases:
        g = case["greedy"]
        plain_steps = int(g.num_tokens.max()) - 1
        assert int(g.steps) == plain_steps
        drafts = _drafts(g, g)
        perfect = _np(spec(*case["args"], draft=drafts["perfect"][0], draft_lengths=drafts["perfect"][1]))
        # every verify pass keeps the K drafted tokens and the model's next one
        assert int(perfect.steps) == math.ceil(plain_steps / (K + 1)), (perfect.steps, plain_steps)
        for name in ("none", "all_wrong"):
            out = _np(spec(*case["args"], draft=drafts[name][0], draft_lengths=drafts[name][1]))
            assert int(out.steps) == plain_steps, name  # one token per pass: plain's count


def test_varied_outputs(setup):
    """The scaled models do not all repeat one token (else the drafts would be trivial)."""
    distinct = [len(set(c["greedy"].tokens[0, :c["greedy"].num_tokens[0] - 8].tolist())) for c in setup["cases"]]
    assert max(distinct) >= 5, distinct


def test_fallbacks_and_errors(setup, monkeypatch):
    spec, case = setup["spec"], setup["cases"][0]
    params, images, prefix, lengths, rng = case["args"][:5]
    ref = case["greedy"].tokens
    with pytest.raises(ValueError, match="draft must be"):
        spec(params, images, prefix, lengths, rng, MAX_NEW, 0.0, MIN_NEW, draft=ref[:2])
    with pytest.raises(ValueError, match="draft_lengths"):
        spec(params, images, prefix, lengths, rng, MAX_NEW, 0.0, MIN_NEW, draft=ref, draft_lengths=np.zeros(2))
    with pytest.raises(ValueError, match="min_new_tokens"):
        spec(params, images, prefix, lengths, rng, MAX_NEW, 0.0, MAX_NEW, draft=ref)
    with pytest.raises(ValueError, match="speculate"):
        SpeculativeDecoder(spec.cfg, VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, speculate=0)
    # no draft, or sampling: the plain loop (`Decoder`'s program), not the speculative one
    calls = []
    monkeypatch.setattr(spec, "_generate_jit", lambda *a, **kw: calls.append(float(a[5])) or "plain")
    assert spec(params, images, prefix, lengths, rng, MAX_NEW, 0.0, MIN_NEW) == "plain"
    assert spec(params, images, prefix, lengths, rng, MAX_NEW, 1.5, MIN_NEW, draft=ref) == "plain"
    assert calls == [0.0, 1.5]


def test_policy_drafts_from_each_rows_previous_decision():
    """CheckpointPolicy's reference per row: its previous decision under the same instruction
    (another instruction, or a reset, gives none); None when no row has one (the plain loop)."""
    from types import SimpleNamespace

    from ecot_jax.eval.policy import CheckpointPolicy

    pol = CheckpointPolicy.__new__(CheckpointPolicy)  # the drafting logic alone, no checkpoint
    pol.text, pol.max_new, pol._history = SimpleNamespace(eos_id=EOS), 6, {}
    assert pol._drafts(["a", "b"], 3) is None
    pol._history = {0: ("a", np.array([7, 8, 9, 5, 40, 41, 42, 43]), 5), 1: ("old", np.array([9] * 8), 8)}
    ref, counts = pol._drafts(["a", "b"], 3)
    np.testing.assert_array_equal(counts, [5, 0, 0])
    np.testing.assert_array_equal(ref[0], [7, 8, 9, 5, 40, EOS])
    assert np.all(ref[1:] == EOS)
    ref, counts = pol._drafts(["a", "b"], 2, draft=(np.array([[1, 2, 3], [4, 5, 6]]), np.array([2, 9])))
    np.testing.assert_array_equal(counts, [2, 3])  # an explicit draft wins; counts clipped to its length
    np.testing.assert_array_equal(ref[1, :3], [4, 5, 6])
    pol.reset_history()
    assert pol._drafts(["a", "b"], 3) is None
