"""KV-cache decoding: equals full re-computation, per-row prefixes, action constraints, reuse."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.model import VLA, Decoder, init_params, preset_model_config

VOCAB, IMAGE = 64, 32
ACTION_BASE, NUM_CODES, MARKER, EOS, BANNED = 40, 20, 5, 2, (0, 1)
B, LP, MAX_NEW, MIN_NEW = 3, 8, 14, 2
LENGTHS = np.array([5, 3, 8], np.int32)


@pytest.fixture(scope="module")
def setup():
    cfg = preset_model_config("tiny", dtype="float32")
    params = init_params(jax.random.PRNGKey(0), cfg, VOCAB, IMAGE)
    dec = Decoder(cfg, VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, banned_ids=BANNED)
    images = np.asarray(jax.random.randint(jax.random.PRNGKey(1), (B, IMAGE, IMAGE, 3), 0, 256), np.uint8)
    prefix = np.array(jax.random.randint(jax.random.PRNGKey(2), (B, LP), 6, ACTION_BASE), np.int32)
    prefix[2, LENGTHS[2] - 1] = MARKER  # row 2: direct mode (prefix ends with ACTION:)
    for b in range(B):
        prefix[b, LENGTHS[b]:] = 0  # right padding
    greedy = dec(params, images, prefix, LENGTHS, jax.random.PRNGKey(0), MAX_NEW, 0.0, MIN_NEW)
    return dict(cfg=cfg, params=params, dec=dec, images=images, prefix=prefix,
                greedy=jax.tree_util.tree_map(np.asarray, greedy))


def _mask(logits, marker_seen, i, min_new):
    """Independent statement of the decoding rules for one row."""
    v = np.arange(VOCAB)
    act = (v >= ACTION_BASE) & (v < ACTION_BASE + NUM_CODES)
    if marker_seen:
        return np.where(act, logits, -np.inf)
    bad = act | (v == EOS) | np.isin(v, BANNED) | ((v == MARKER) & (i < min_new))
    return np.where(bad, -np.inf, logits)


def _check_structure(tokens, num, codes, prefix, min_new=MIN_NEW, max_new=MAX_NEW):
    for b in range(B):
        row = tokens[b]
        if prefix[b, LENGTHS[b] - 1] == MARKER:
            assert num[b] == 7
            acts = row[:7]
        else:
            m = int(np.where(row == MARKER)[0][0])
            assert min_new <= m <= max_new - 8
            before = row[:m]
            is_act = (before >= ACTION_BASE) & (before < ACTION_BASE + NUM_CODES)
            assert not np.any(is_act | np.isin(before, (EOS,) + BANNED))
            assert num[b] == m + 8
            acts = row[m + 1:m + 8]
        assert np.all((acts >= ACTION_BASE) & (acts < ACTION_BASE + NUM_CODES))
        np.testing.assert_array_equal(codes[b], acts - ACTION_BASE)
        assert np.all(row[num[b]:] == EOS)


def test_greedy_matches_full_forward(setup):
    s = setup
    out = s["greedy"]
    model = VLA(s["cfg"], VOCAB, IMAGE)
    fwd = jax.jit(lambda p, im, t, m: model.apply(p, im, t, m))
    total = LP + MAX_NEW
    for i in range(int(out.num_tokens.max())):
        seq = np.zeros((B, total), np.int32)
        mask = np.zeros((B, total), bool)
        for b in range(B):
            row = list(s["prefix"][b, :LENGTHS[b]]) + list(out.tokens[b, :i])
            seq[b, :len(row)] = row
            mask[b, :len(row)] = True
        logits = np.asarray(fwd(s["params"], s["images"], seq, mask))
        for b in range(B):
            if i >= out.num_tokens[b]:
                continue
            gen = out.tokens[b, :i]
            seen = s["prefix"][b, LENGTHS[b] - 1] == MARKER or MARKER in gen
            row_logits = _mask(logits[b, LENGTHS[b] + i - 1], seen, i, MIN_NEW)
            if not seen and i >= MAX_NEW - 8:
                assert out.tokens[b, i] == MARKER
            else:
                assert out.tokens[b, i] == int(np.argmax(row_logits)), (b, i)


def test_constraints_and_codes(setup):
    out = setup["greedy"]
    _check_structure(out.tokens, out.num_tokens, out.codes, setup["prefix"])
    assert int(out.steps) == int(out.num_tokens.max()) - 1  # early exit once every row is done


def test_max_new_forces_marker(setup):
    s = setup
    min_new = MAX_NEW - 8  # marker disallowed until the cap, then forced
    out = s["dec"](s["params"], s["images"], s["prefix"], LENGTHS, jax.random.PRNGKey(0), MAX_NEW, 0.0, min_new)
    out = jax.tree_util.tree_map(np.asarray, out)
    _check_structure(out.tokens, out.num_tokens, out.codes, s["prefix"], min_new=min_new)
    for b in (0, 1):
        assert out.tokens[b, min_new] == MARKER


def test_padding_content_does_not_matter(setup):
    s = setup
    prefix = s["prefix"].copy()
    for b in range(B):
        prefix[b, LENGTHS[b]:] = 17 + b  # different garbage after each row's end
    out = s["dec"](s["params"], s["images"], prefix, LENGTHS, jax.random.PRNGKey(0), MAX_NEW, 0.0, MIN_NEW)
    np.testing.assert_array_equal(np.asarray(out.tokens), s["greedy"].tokens)


def test_sampling_and_compile_reuse(setup):
    s = setup
    n0 = s["dec"].compiled_count()
    run = lambda seed, t: jax.tree_util.tree_map(np.asarray, s["dec"](  # noqa: E731
        s["params"], s["images"], s["prefix"], LENGTHS, jax.random.PRNGKey(seed), MAX_NEW, t, MIN_NEW))
    a, a2, c = run(1, 1.5), run(1, 1.5), run(2, 1.5)
    np.testing.assert_array_equal(a.tokens, a2.tokens)
    assert not np.array_equal(a.tokens, c.tokens)
    for o in (a, c):
        _check_structure(o.tokens, o.num_tokens, o.codes, s["prefix"])
    assert s["dec"].compiled_count() == n0  # temperature and rng are traced: no recompilation


def test_kv_segments_give_the_same_generation(setup):
    """A loop whose cache grows in segments of 4 tokens decodes exactly as one full-cache loop,
    greedy and sampled, for rows that run past every segment boundary (min_new forces 6 reasoning
    tokens, so reasoning rows fill all 14 slots) and for a direct-mode row that stops early."""
    s = setup
    seg = Decoder(s["cfg"], VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, banned_ids=BANNED, kv_segment=4)
    assert seg.segments(MAX_NEW) == [4, 8, MAX_NEW] and seg.segments(6) == [6] and seg.segments(10) == [4, 10]
    assert s["dec"].segments(MAX_NEW) == [MAX_NEW]
    for temp, min_new in ((0.0, 6), (1.5, 6), (0.0, MIN_NEW)):
        args = (s["params"], s["images"], s["prefix"], LENGTHS, jax.random.PRNGKey(4), MAX_NEW, temp, min_new)
        a, b = (jax.tree_util.tree_map(np.asarray, d(*args)) for d in (s["dec"], seg))
        for name in a._fields:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{name} at T={temp}")
        if min_new == 6:
            assert a.steps == MAX_NEW - 1  # the loop crossed both segment boundaries
    with pytest.raises(ValueError, match="kv_segment"):
        Decoder(s["cfg"], VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, kv_segment=-1)


def test_bad_arguments(setup):
    s = setup
    with pytest.raises(ValueError, match="max_new_tokens"):
        s["dec"](s["params"], s["images"], s["prefix"], LENGTHS, jax.random.PRNGKey(0), 7)
    with pytest.raises(ValueError, match="images"):
        s["dec"](s["params"], s["images"][:, :16], s["prefix"], LENGTHS, jax.random.PRNGKey(0), 10)
    with pytest.raises(ValueError, match="action ids"):
        Decoder(s["cfg"], VOCAB, IMAGE, 60, NUM_CODES, MARKER, EOS)


def test_bfloat16_decode_runs():
    cfg = preset_model_config("tiny", dtype="bfloat16")  # bf16 compute, prepared (cast) parameters
    params = init_params(jax.random.PRNGKey(3), cfg, VOCAB, IMAGE)
    dec = Decoder(cfg, VOCAB, IMAGE, ACTION_BASE, NUM_CODES, MARKER, EOS, banned_ids=BANNED)
    prepared = dec.prepare_params(params)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree_util.tree_leaves(prepared))
    prefix = np.full((2, 4), 7, np.int32)
    out = dec(prepared, np.zeros((2, IMAGE, IMAGE, 3), np.uint8), prefix, np.array([4, 2]), jax.random.PRNGKey(0), 10)
    codes = np.asarray(out.codes)
    assert codes.shape == (2, 7) and np.all((codes >= 0) & (codes < NUM_CODES))
    assert np.all(np.asarray(out.num_tokens) <= 10)
