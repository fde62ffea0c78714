"""Action normalisation and 256-bin tokenizer: round trips, the gripper, stats handling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.tokenize import bins


@pytest.fixture(scope="module")
def raw_actions():
    rng = np.random.default_rng(0)
    n = 5000
    scale = np.array([0.02, 0.03, 0.05, 0.1, 0.2, 0.3])
    rel = rng.normal(0.0, 1.0, (n, 6)) * scale + np.array([0.01, 0, -0.02, 0, 0.05, 0])
    grip = rng.choice([-1.0, 1.0], (n, 1))
    return np.concatenate([rel, grip], -1).astype(np.float32)


@pytest.fixture(scope="module")
def stats(raw_actions):
    return bins.compute_action_stats(raw_actions)


def test_stats_format(stats, raw_actions):
    a = stats["action"]
    assert set(a) == set(bins.STAT_KEYS) | {"min_range"}
    assert all(len(a[k]) == 7 for k in bins.STAT_KEYS)
    assert a["mask"] == [True] * 6 + [False]
    np.testing.assert_allclose(a["q01"], np.quantile(raw_actions, 0.01, axis=0), rtol=1e-5, atol=1e-6)
    assert a["min"][6] == -1.0 and a["max"][6] == 1.0


def test_normalize_formula_and_gripper(stats, raw_actions):
    a = stats["action"]
    y = np.asarray(bins.normalize(raw_actions, stats))
    q01, q99 = np.array(a["q01"]), np.array(a["q99"])
    expect = np.clip(2 * (raw_actions[:, :6] - q01[:6]) / (q99[:6] - q01[:6]) - 1, -1, 1)
    np.testing.assert_allclose(y[:, :6], expect, atol=1e-5)
    np.testing.assert_array_equal(y[:, 6], raw_actions[:, 6])  # gripper passes through
    assert y.min() >= -1 and y.max() <= 1
    # About 1% of each normalised dim is clipped at each end.
    assert 0.003 < np.mean(y[:, 0] == 1.0) < 0.03
    # The inner stats dict works too; unnormalize inverts inside the percentile range.
    np.testing.assert_array_equal(np.asarray(bins.normalize(raw_actions, a)), y)
    inside = np.all((raw_actions >= q01) & (raw_actions <= q99), axis=1)
    back = np.asarray(bins.unnormalize(y, stats))
    np.testing.assert_allclose(back[inside], raw_actions[inside], atol=1e-5)


def test_bin_round_trip_within_half_bin():
    x = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (4096, 7)), jnp.float32)
    codes = bins.encode(x)
    assert codes.dtype == jnp.int32 and int(codes.min()) >= 0 and int(codes.max()) <= 255
    err = np.abs(np.asarray(bins.decode(codes)) - np.asarray(x))
    assert err.max() <= bins.bin_width(256) / 2 + 1e-6
    # Edges and out-of-range values clip to the end bins; bins are uniform.
    edge = bins.encode(jnp.array([-5.0, -1.0, 0.0, 1.0, 5.0]))
    assert edge.tolist() == [0, 0, 128, 255, 255]
    centres = np.asarray(bins.decode(jnp.arange(256)))
    np.testing.assert_allclose(np.diff(centres), 2 / 256, atol=1e-6)
    assert bins.encode(x, n_bins=16).max() <= 15


def test_bin_tokenizer_raw_round_trip(stats, raw_actions):
    tok = bins.BinTokenizer(stats)
    codes = tok.encode(raw_actions)
    assert codes.shape == raw_actions.shape and codes.dtype == jnp.int32
    back = np.asarray(tok.decode(codes))
    a = stats["action"]
    q01, q99 = np.array(a["q01"]), np.array(a["q99"])
    half_bin_raw = (q99 - q01) / 256  # half a bin (2/256) mapped back to raw units
    clipped = np.clip(raw_actions, q01, q99)
    err = np.abs(back - clipped)
    assert np.all(err[:, :6] <= half_bin_raw[:6] + 1e-6)
    assert np.all(np.sign(back[:, 6]) == raw_actions[:, 6])  # gripper: -1 -> bin 0, +1 -> bin 255
    assert set(np.asarray(codes[:, 6]).tolist()) == {0, 255}
    # jit-compatible inside user code.
    f = jax.jit(lambda x: tok.decode(tok.encode(x)))
    np.testing.assert_allclose(np.asarray(f(raw_actions)), back, atol=1e-6)


def test_bad_stats(raw_actions):
    with pytest.raises(KeyError, match="q01"):
        bins.normalize(raw_actions, {"action": {"q99": [1.0] * 7}})
    with pytest.raises(ValueError, match="last dimension"):
        bins.normalize(raw_actions[:, :5], bins.compute_action_stats(raw_actions))
    with pytest.raises(ValueError, match="NaN"):
        bins.compute_action_stats(np.full((4, 7), np.nan))
    with pytest.raises(ValueError, match="n_bins"):
        bins.BinTokenizer(bins.compute_action_stats(raw_actions), n_bins=1)


def test_a_dimension_the_data_never_moves_stays_near_zero():
    """Roll and pitch of the expert are 0 up to rounding: with `min_range` in the stats (the
    store writes it) they normalise near the middle of [-1, 1] and come back as ~0, instead of
    stretching the rounding noise over the whole range; stats without it behave as before."""
    from ecot_jax.data import store

    rng = np.random.default_rng(1)
    a = np.zeros((1000, 7), np.float32)
    a[:, 0] = rng.uniform(-0.5, 0.5, 1000)
    a[:, 3] = rng.normal(0, 1e-7, 1000)  # rounding noise only
    a[:, 6] = rng.choice([-1.0, 1.0], 1000)
    st = bins.compute_action_stats(a)
    y = np.asarray(bins.normalize(a, st))
    assert np.abs(y[:, 3]).max() < 1e-4  # not stretched to [-1, 1]
    assert y[:, 0].min() < -0.95 and y[:, 0].max() > 0.95  # a moving dimension still spans it
    back = np.asarray(bins.unnormalize(y, st))
    assert np.abs(back[:, 3]).max() < 1e-6
    np.testing.assert_allclose(store.normalize(a, st["action"]), y, atol=1e-5)  # numpy and jax agree
    np.testing.assert_allclose(store.unnormalize(y, st["action"]), back, atol=1e-6)
    old = {k: v for k, v in st["action"].items() if k != "min_range"}
    assert np.abs(np.asarray(bins.normalize(a, {"action": old}))[:, 3]).max() > 0.9  # the old map
