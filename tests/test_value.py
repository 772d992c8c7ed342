"""Tests of the value baseline of rpl_jax.pg: mjrl-style features and the minibatch Adam fit."""

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax import pg


def test_features_clip_and_time_powers():
    config = pg.ValueConfig()
    obs = jnp.array([[20.0, -3.0, 0.5]])
    t = jnp.array([500])
    feats = pg.value_features(config, obs, t)
    np.testing.assert_allclose(feats, [[1.0, -0.3, 0.05, 0.5, 0.25, 0.125, 0.0625]], rtol=1e-6)
    # Time-major rollouts [T, B, O] work as well.
    assert pg.value_features(config, jnp.zeros((5, 3, 4)), jnp.zeros((5, 3))).shape == (5, 3, 8)


def _data(key, m, obs_dim, horizon=50):
    k_obs, k_t = jax.random.split(key)
    obs = jax.random.normal(k_obs, (m, obs_dim))
    t = jax.random.randint(k_t, (m,), 0, horizon)
    # Goal-conditioned target (distance of the first two coordinates to the next two) plus a
    # time-to-go term, like a fixed-horizon return.
    returns = -2.0 * jnp.linalg.norm(obs[:, :2] - obs[:, 2:4], axis=-1) + 0.05 * (horizon - t)
    return obs, t, returns


def test_fit_reduces_loss_ignores_padding_and_traces_once():
    fns = pg.make_value(pg.ValueConfig())  # mjrl sizes: 128 x 128, batch 64, 2 epochs
    m, pad, obs_dim = 512, 64, 4
    obs, t, returns = _data(jax.random.PRNGKey(0), m, obs_dim)
    # Padding with absurd targets: a leak would blow the loss up.
    obs = jnp.concatenate([obs, jnp.zeros((pad, obs_dim))])
    t = jnp.concatenate([t, jnp.zeros((pad,), t.dtype)])
    returns = jnp.concatenate([returns, 1e6 * jnp.ones((pad,))])
    mask = jnp.concatenate([jnp.ones(m), jnp.zeros(pad)])

    fit = jax.jit(chex.assert_max_traces(fns.fit, n=1))
    state = fns.init(jax.random.PRNGKey(1), obs_dim)
    first = None
    for i in range(15):
        state, metrics = fit(state, jax.random.PRNGKey(10 + i), obs, t, returns, mask)
        first = metrics if first is None else first
        assert metrics["value/loss_after"] <= metrics["value/loss_before"] * 1.05
    assert float(first["value/loss_after"]) < float(first["value/loss_before"])
    target_var = float(jnp.var(returns[:m]))
    assert float(metrics["value/loss_after"]) < 0.2 * target_var, (first, metrics, target_var)
    assert float(metrics["value/rel_error_after"]) < float(first["value/rel_error_before"])
    for v in metrics.values():
        assert v.dtype == jnp.float32 and np.isfinite(v)

    # Prediction on unseen samples generalises, and handles [T, B] layouts.
    obs2, t2, returns2 = _data(jax.random.PRNGKey(2), 256, obs_dim)
    pred = fns.predict(state.params, obs2, t2)
    baseline_mse = float(jnp.mean(jnp.square(returns2 - jnp.mean(returns2))))
    assert float(jnp.mean(jnp.square(pred - returns2))) < 0.3 * baseline_mse
    pred_tb = fns.predict(state.params, obs2.reshape(16, 16, obs_dim), t2.reshape(16, 16))
    np.testing.assert_allclose(pred_tb.reshape(-1), pred, rtol=1e-5, atol=1e-5)


def test_fit_with_all_padding_is_a_no_op():
    fns = pg.make_value(pg.ValueConfig(hidden_sizes=(8,), batch_size=16))
    state = fns.init(jax.random.PRNGKey(0), 3)
    obs, t, returns = _data(jax.random.PRNGKey(1), 32, 4)
    new_state, _ = jax.jit(fns.fit)(state, jax.random.PRNGKey(2), obs[:, :3], t, returns, jnp.zeros(32))
    chex.assert_trees_all_equal(new_state, state)


def test_rel_error_with_all_zero_returns_is_the_mse():
    """Sparse rewards often give a batch of zero returns: the relative error then falls back to the MSE."""
    fns = pg.make_value(pg.ValueConfig())
    obs, t, _ = _data(jax.random.PRNGKey(3), 128, 4)
    state = fns.init(jax.random.PRNGKey(4), 4)
    _, metrics = fns.fit(state, jax.random.PRNGKey(5), obs, t, jnp.zeros(128), jnp.ones(128))
    np.testing.assert_allclose(metrics["value/rel_error_before"], metrics["value/loss_before"], rtol=1e-5)
    assert float(metrics["value/rel_error_before"]) < 10.0
