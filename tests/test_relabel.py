"""Tests of relay data relabelling: definition, exact sampler distribution, ring buffer, jit-once."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from rpl_jax import relabel
from rpl_jax.relabel import (
    append_rollouts,
    make_relay_data,
    relabel_high_np,
    relabel_low_np,
    sample_gcbc,
    sample_high,
    sample_low,
)

S, A = 3, 2


def _demos(lengths, horizon, seed=0):
    rng = np.random.default_rng(seed)
    n = len(lengths)
    states = rng.normal(size=(n, horizon, S)).astype(np.float32)
    actions = rng.normal(size=(n, horizon, A)).astype(np.float32)
    for i, length in enumerate(lengths):  # padding must never be read: make it loud
        states[i, length:] = np.nan
        actions[i, length:] = np.nan
    return states, actions, np.asarray(lengths, np.int32)


def _loop_low(states, actions, lengths, w_l):
    """Algorithm 2 as written, with goals past the demo's end skipped."""
    out = []
    for n in range(len(lengths)):
        for t in range(lengths[n]):
            for w in range(1, w_l + 1):
                if t + w <= lengths[n] - 1:
                    out.append((n, t, w, states[n, t], actions[n, t], states[n, t + w]))
    return out


def _loop_high(states, lengths, w_l, w_h):
    """Algorithm 3 as written, with goals past the demo's end skipped."""
    out = []
    for n in range(len(lengths)):
        for t in range(lengths[n]):
            for w in range(1, w_h + 1):
                if t + w <= lengths[n] - 1:
                    out.append((n, t, w, states[n, t], states[n, t + min(w, w_l)], states[n, t + w]))
    return out


def _check_against_loop(mat, loop):
    assert len(mat["n"]) == len(loop)
    for k, (n, t, w, s, y, g) in enumerate(loop):
        assert (mat["n"][k], mat["t"][k], mat["w"][k]) == (n, t, w)
        np.testing.assert_array_equal(mat["state"][k], s)
        np.testing.assert_array_equal(mat["target"][k], y)
        np.testing.assert_array_equal(mat["goal"][k], g)


@pytest.mark.parametrize("w_l,w_h", [(3, 7), (30, 260)])
def test_materialised_matches_python_loops(w_l, w_h):
    states, actions, lengths = _demos([12, 1, 2, 7, 12, 5], 12)
    _check_against_loop(
        relabel_low_np(states, actions, lengths, w_l), _loop_low(states, actions, lengths, w_l)
    )
    _check_against_loop(relabel_high_np(states, lengths, w_l, w_h), _loop_high(states, lengths, w_l, w_h))


def _decode_all(cum, horizon):
    u = jnp.arange(int(cum[-1]), dtype=jnp.int32)
    return [np.asarray(x) for x in relabel._decode(cum, horizon, u)]


def _assert_same_indices(decoded, mat):
    for got, key in zip(decoded, ("n", "t", "w"), strict=True):
        np.testing.assert_array_equal(got, mat[key])


def test_tables_decode_exactly_onto_materialised_sets():
    """u -> (n, t, w) is a bijection onto D in materialised order, so u uniform gives P = 1/|D| exactly."""
    lengths = [9, 1, 4, 9, 2, 6]
    states, actions, lengths = _demos(lengths, 9)
    data = make_relay_data(states, actions, lengths, w_low=3, w_high=5, capacity=2)
    # Padding rollout slots with length 0 contribute nothing.
    mat_low = relabel_low_np(states, actions, lengths, 3)
    mat_high = relabel_high_np(states, lengths, 3, 5)
    mat_full = relabel_low_np(states, actions, lengths, 8)
    _assert_same_indices(_decode_all(data.cum_low, 9), mat_low)
    _assert_same_indices(_decode_all(data.cum_high, 9), mat_high)
    _assert_same_indices(_decode_all(data.cum_full, 9), mat_full)
    n, t, w = _decode_all(data.cum_pair, 9)
    pairs = sorted({(a, b) for a, b in zip(mat_low["n"], mat_low["t"], strict=True)})
    assert list(zip(n, t, strict=True)) == pairs and np.all(w == 1)


def _cell_counts(batch, mat):
    keys = {k: i for i, k in enumerate(zip(mat["n"], mat["t"], mat["w"], strict=True))}
    drawn = zip(*(np.asarray(x).tolist() for x in (batch.n, batch.t, batch.w)), strict=True)
    idx = np.array([keys[k] for k in drawn])
    return np.bincount(idx, minlength=len(keys))


def _chi2_ok(counts, probs, alpha=1e-4):
    expected = probs * counts.sum()
    chi2 = ((counts - expected) ** 2 / expected).sum()
    return chi2 < stats.chi2.ppf(1 - alpha, len(probs) - 1)


def _assert_batch_consistent(batch, states, actions, w_l, target="action"):
    n, t, w = (np.asarray(x) for x in (batch.n, batch.t, batch.w))
    np.testing.assert_array_equal(np.asarray(batch.state), states[n, t])
    np.testing.assert_array_equal(np.asarray(batch.goal), states[n, t + w])
    expected = actions[n, t] if target == "action" else states[n, t + np.minimum(w, w_l)]
    np.testing.assert_array_equal(np.asarray(batch.target), expected)


def test_sampler_distribution_tiny_chi_square():
    states, actions, lengths = _demos([6, 2, 4, 1], 6)
    data = make_relay_data(states, actions, lengths, w_low=2, w_high=4)
    draws = 100_000
    cases = [
        (sample_low(jax.random.key(0), data, draws), relabel_low_np(states, actions, lengths, 2), "action"),
        (sample_high(jax.random.key(1), data, draws), relabel_high_np(states, lengths, 2, 4), "state"),
    ]
    for batch, mat, target in cases:
        counts = _cell_counts(batch, mat)
        m = len(mat["n"])
        assert _chi2_ok(counts, np.full(m, 1.0 / m))
        # Total variation from uniform, against ~0.5 sqrt(m / draws) of sampling noise.
        assert 0.5 * np.abs(counts / draws - 1.0 / m).sum() < 2.0 * np.sqrt(m / draws)
        _assert_batch_consistent(batch, states, actions, 2, target)
        # Power check: the common shortcut "(n, t) uniform, then w uniform" is a different distribution
        # here, and the same test rejects it.
        c = np.bincount(np.searchsorted(np.unique(mat["n"] * 100 + mat["t"]), mat["n"] * 100 + mat["t"]))
        shortcut = 1.0 / (len(c) * np.repeat(c, c))
        biased = np.random.default_rng(0).multinomial(draws, shortcut)
        assert not _chi2_ok(biased, np.full(m, 1.0 / m))


def test_sampler_marginals_paper_windows():
    """Variable-length demos, paper windows W_l = 30, W_h = 260: marginals of n, t, w match the definition."""
    rng = np.random.default_rng(1)
    lengths = rng.integers(1, 300, size=12)
    states, actions, lengths = _demos(lengths, 300, seed=2)
    data = make_relay_data(states, actions, lengths)
    draws = 200_000
    for batch, mat in [
        (sample_low(jax.random.key(3), data, draws), relabel_low_np(states, actions, lengths, 30)),
        (sample_high(jax.random.key(4), data, draws), relabel_high_np(states, lengths, 30, 260)),
    ]:
        assert int(data.cum_low[-1]) == len(relabel_low_np(states, actions, lengths, 30)["n"])
        for key in ("n", "t", "w"):
            probs = np.bincount(mat[key]) / len(mat[key])
            counts = np.bincount(np.asarray(getattr(batch, key)), minlength=len(probs))
            assert len(counts) == len(probs), key  # nothing outside the support
            keep = probs > 0
            assert counts[~keep].sum() == 0
            assert _chi2_ok(counts[keep], probs[keep]), key


def test_windows_never_cross_demo_ends():
    lengths = [50, 3, 1, 31, 2, 40]
    states, actions, lengths = _demos(lengths, 50, seed=3)
    data = make_relay_data(states, actions, lengths, w_low=30, w_high=260, capacity=4)
    for batch, w_max in [
        (sample_low(jax.random.key(0), data, 20_000), 30),
        (sample_high(jax.random.key(1), data, 20_000), 260),
        (sample_gcbc(jax.random.key(2), data, 20_000, relabel=True), 49),
        (sample_gcbc(jax.random.key(3), data, 20_000, relabel=False), 49),
        (sample_low(jax.random.key(4), data, 20_000, window=5), 5),
    ]:
        n, t, w = (np.asarray(x) for x in (batch.n, batch.t, batch.w))
        assert np.all(n < len(lengths))  # empty rollout slots are never drawn
        assert np.all(w >= 1) and np.all(w <= w_max)
        assert np.all(t + w <= lengths[n] - 1)
        assert not np.any(np.isnan(np.asarray(batch.goal)))  # no padding read anywhere
        assert not np.any(np.isnan(np.asarray(batch.target)))
    assert set(np.unique(np.asarray(sample_low(jax.random.key(5), data, 5000).n))) == {0, 1, 3, 4, 5}


def test_gcbc_goals():
    states, actions, lengths = _demos([7, 3, 5], 7, seed=4)
    data = make_relay_data(states, actions, lengths, w_low=2, w_high=4)
    draws = 60_000
    # Without relabelling: uniform over steps t < L - 1, goal the final state.
    batch = sample_gcbc(jax.random.key(0), data, draws, relabel=False)
    n, t = np.asarray(batch.n), np.asarray(batch.t)
    np.testing.assert_array_equal(np.asarray(batch.goal), states[n, lengths[n] - 1])
    np.testing.assert_array_equal(np.asarray(batch.target), actions[n, t])
    pairs = [(i, j) for i in range(3) for j in range(lengths[i] - 1)]
    index = {p: k for k, p in enumerate(pairs)}
    counts = np.bincount([index[p] for p in zip(n.tolist(), t.tolist(), strict=True)], minlength=len(pairs))
    assert _chi2_ok(counts, np.full(len(pairs), 1.0 / len(pairs)))
    # With relabelling, unbounded window: uniform over every later state of the same demo.
    mat = relabel_low_np(states, actions, lengths, 6)
    batch = sample_gcbc(jax.random.key(1), data, draws, relabel=True)
    assert _chi2_ok(_cell_counts(batch, mat), np.full(len(mat["n"]), 1.0 / len(mat["n"])))
    _assert_batch_consistent(batch, states, actions, 2)
    # A bounded window other than the stored ones is built on the fly, still uniform.
    mat = relabel_low_np(states, actions, lengths, 3)
    batch = sample_gcbc(jax.random.key(2), data, draws, relabel=True, window=3)
    assert _chi2_ok(_cell_counts(batch, mat), np.full(len(mat["n"]), 1.0 / len(mat["n"])))


def _rollouts(b, t_roll, lengths, seed):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(t_roll, b, S)).astype(np.float32)
    actions = rng.normal(size=(t_roll, b, A)).astype(np.float32)
    return states, actions, np.asarray(lengths, np.int32)


def _tables(data):
    return [np.asarray(x) for x in (data.cum_low, data.cum_high, data.cum_full, data.cum_pair)]


def test_append_rollouts_ring_buffer():
    demo_s, demo_a, demo_len = _demos([6, 4], 6, seed=5)
    demo_s, demo_a = np.nan_to_num(demo_s), np.nan_to_num(demo_a)
    data = make_relay_data(demo_s, demo_a, demo_len, w_low=2, w_high=3, capacity=3, horizon=8)
    assert data.horizon == 8 and data.capacity == 3
    # Sampling before any append sees the demos only.
    assert set(np.unique(np.asarray(sample_high(jax.random.key(0), data, 2000).n))) == {0, 1}

    r1 = _rollouts(2, 8, [8, 5], seed=6)
    r2 = _rollouts(2, 7, [7, 3], seed=7)
    d1 = append_rollouts(data, *r1)
    assert int(d1.next_slot) == 2 and int(d1.num_rollouts) == 2
    d2 = append_rollouts(d1, *r2)
    # Slots 2, 3 got r1, then r2 filled slot 4 and wrapped over slot 2 (the oldest).
    assert int(d2.next_slot) == 1 and int(d2.num_rollouts) == 3
    np.testing.assert_array_equal(np.asarray(d2.lengths), [6, 4, 3, 5, 7])
    np.testing.assert_array_equal(np.asarray(d2.states[:2, :6]), demo_s)  # demos untouched
    np.testing.assert_array_equal(np.asarray(d2.actions[:2, :6]), demo_a)
    np.testing.assert_array_equal(np.asarray(d2.states[4, :7]), r2[0][:, 0])
    np.testing.assert_array_equal(np.asarray(d2.states[2, :7]), r2[0][:, 1])
    np.testing.assert_array_equal(np.asarray(d2.actions[3]), r1[1][:, 1])
    np.testing.assert_array_equal(np.asarray(d2.states[4, 7]), np.zeros(S))  # padded past T' = 7

    # Tables equal those of a fresh RelayData built from the same slots.
    fresh = make_relay_data(d2.states, d2.actions, d2.lengths, w_low=2, w_high=3)
    for got, want in zip(_tables(d2), _tables(fresh), strict=True):
        np.testing.assert_array_equal(got, want)
    # The sampler is uniform over demos + filled slots.
    states, actions, lengths = (np.asarray(x) for x in (d2.states, d2.actions, d2.lengths))
    mat = relabel_high_np(states, lengths, 2, 3)
    batch = sample_high(jax.random.key(1), d2, 50_000)
    assert _chi2_ok(_cell_counts(batch, mat), np.full(len(mat["n"]), 1.0 / len(mat["n"])))
    _assert_batch_consistent(batch, states, actions, 2, "state")

    with pytest.raises(ValueError):
        append_rollouts(data, *_rollouts(4, 8, [8] * 4, seed=8))  # more than capacity
    with pytest.raises(ValueError):
        append_rollouts(data, *_rollouts(1, 9, [9], seed=8))  # longer than the horizon


def test_jit_once():
    states, actions, lengths = _demos([10, 6], 10)
    states, actions = np.nan_to_num(states), np.nan_to_num(actions)
    data = make_relay_data(states, actions, lengths, w_low=3, w_high=6, capacity=4)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(data, key, r_states, r_actions, r_lengths):
        data = append_rollouts(data, r_states, r_actions, r_lengths)
        k1, k2, k3 = jax.random.split(key, 3)
        batches = (sample_low(k1, data, 16), sample_high(k2, data, 16), sample_gcbc(k3, data, 16, False))
        return data, batches

    for i in range(4):  # wraps the buffer; new data values, same shapes: one trace
        data, _ = step(data, jax.random.key(i), *_rollouts(3, 10, [10, 4, 7], seed=i))
    assert int(data.num_rollouts) == 4 and int(data.next_slot) == (4 * 3) % 4


def test_make_relay_data_checks():
    states, actions, lengths = _demos([4, 4], 4)
    with pytest.raises(ValueError):
        make_relay_data(states, actions, [5, 4])
    with pytest.raises(ValueError):
        make_relay_data(states, actions, lengths, horizon=3)


def test_search_methods_draw_identically():
    rng = np.random.default_rng(5)
    lengths = rng.integers(1, 40, size=7)
    states = rng.normal(size=(7, 40, 30)).astype(np.float32)
    actions = rng.normal(size=(7, 40, 9)).astype(np.float32)
    draws = {}
    for search in ("scan", "scan_unrolled"):
        data = make_relay_data(states, actions, lengths, w_low=5, w_high=20, search=search)
        assert data.search == search
        key = jax.random.PRNGKey(3)
        draws[search] = [jax.jit(fn)(key, data) for fn in (
            lambda k, d: sample_low(k, d, 256), lambda k, d: sample_high(k, d, 256),
            lambda k, d: sample_gcbc(k, d, 256, relabel=False))]
    for a, b in zip(draws["scan"], draws["scan_unrolled"], strict=True):
        chex.assert_trees_all_equal(a, b)
    assert make_relay_data(states, actions, lengths).search == "scan"  # "auto" on CPU
    with pytest.raises(ValueError, match="scan_unrolled"):
        make_relay_data(states, actions, lengths, search="sort")
