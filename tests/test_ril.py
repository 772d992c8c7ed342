"""Tests of relay imitation learning: hand-computed likelihood, a toy goal-reaching run, jit-once."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax.networks import HierarchicalParams, PolicyConfig, PolicyParams, hierarchical_act, policy_apply
from rpl_jax.relabel import make_relay_data, sample_high, sample_low
from rpl_jax.ril import RILConfig, batch_nll, make_ril

SPEED = 0.03  # distance moved per step by a unit action
SCENE = np.random.default_rng(99).uniform(-1.0, 1.0, size=21).astype(np.float32)
CONFIG = PolicyConfig(hidden=(64, 64))


def _toy_demos(n, horizon, seed):
    """Straight lines of a 30-D point: the first 9 dims move at constant speed along a random unit
    direction d (the action), the other 21 are a fixed "scene". Every relabelled goal then determines
    the action exactly, a = unit(g - s)[:9], and the subgoal, s + min(|g - s|, W_l * SPEED) unit(g - s).
    The scene is shared so that it cannot identify (and let the nets memorise) a demo."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 9))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s0 = np.concatenate([rng.uniform(-1.0, 1.0, size=(n, 9)), np.broadcast_to(SCENE, (n, 21))], axis=1)
    states = np.repeat(s0[:, None], horizon, axis=1)
    states[..., :9] += SPEED * np.arange(horizon)[None, :, None] * d[:, None]
    actions = np.repeat(d[:, None], horizon, axis=1)
    return states.astype(np.float32), actions.astype(np.float32), np.full(n, horizon, np.int32)


def _numpy_gaussian(params: PolicyParams, state, goal):
    """The policy's forward pass and Gaussian written out in numpy."""
    net = jax.tree.map(np.asarray, params.net)
    norm = jax.tree.map(np.asarray, params.normalizer)
    x = (np.concatenate([state, goal], -1) - norm.in_shift) / norm.in_scale
    for i in range(len(params.config.hidden)):
        x = np.maximum(x @ net[f"hidden_{i}"]["kernel"] + net[f"hidden_{i}"]["bias"], 0.0)
    mean = x @ net["mean"]["kernel"] + net["mean"]["bias"]
    log_std = np.maximum(net["log_std"], params.config.min_log_std)
    return norm.out_shift + norm.out_scale * mean, log_std + np.log(norm.out_scale)


def _numpy_nll(params, batch):
    state, target, goal = (np.asarray(x, np.float64) for x in (batch.state, batch.target, batch.goal))
    mean, log_std = _numpy_gaussian(params, state, goal)
    std = np.exp(log_std)
    log_prob = -0.5 * ((target - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    return -log_prob.sum(-1).mean()


def test_log_prob_matches_hand_computed_gaussian():
    states, actions, lengths = _toy_demos(8, 40, seed=0)
    data = make_relay_data(states, actions, lengths)
    init, _ = make_ril(RILConfig(), CONFIG)
    params = jax.jit(init)(jax.random.key(0), data).params
    # Perturb log-std (one entry below the floor) so the check covers it, not just 0.
    low_log_std = jnp.linspace(-3.5, 0.5, 9)
    params = params.replace(low=params.low.replace(net={**params.low.net, "log_std": low_log_std}))
    assert params.high.normalizer.out_scale.shape == (30,)  # output map fitted for the high level
    for level, batch in [
        (params.low, sample_low(jax.random.key(1), data, 64)),
        (params.high, sample_high(jax.random.key(2), data, 64)),
    ]:
        nll, metrics = batch_nll(level, batch)
        np.testing.assert_allclose(nll, _numpy_nll(level, batch), rtol=1e-4)
        mean, _ = _numpy_gaussian(level, np.asarray(batch.state), np.asarray(batch.goal))
        np.testing.assert_allclose(metrics["mse"], np.mean((mean - np.asarray(batch.target)) ** 2), rtol=1e-4)


def _rollout(params: HierarchicalParams, s0, goal, steps):
    """Deterministic relay policy on the toy dynamics s[:9] += SPEED * a: [S] -> [steps, S]."""

    def step(carry, t):
        state, subgoal = carry
        action, subgoal = hierarchical_act(
            params, jax.random.key(0), state, goal, t, subgoal, deterministic=True
        )
        state = state.at[:9].add(SPEED * action)
        return (state, subgoal), state

    return jax.lax.scan(step, (s0, jnp.zeros_like(s0)), jnp.arange(steps))[1]


@jax.jit
def _heldout_errors(params: HierarchicalParams, data):
    """Mean squared error of both levels' means on fresh relabelled tuples, and the subgoals' size."""
    low = sample_low(jax.random.key(7), data, 2000)
    mean, _ = jax.vmap(policy_apply, in_axes=(None, 0, 0))(params.low, low.state, low.goal)
    action_err = jnp.mean(jnp.sum((mean - low.target) ** 2, -1))
    high = sample_high(jax.random.key(8), data, 2000)
    mean, _ = jax.vmap(policy_apply, in_axes=(None, 0, 0))(params.high, high.state, high.goal)
    subgoal_err = jnp.mean(jnp.sum((mean - high.target) ** 2, -1))
    return action_err, subgoal_err, jnp.mean(jnp.sum((high.target - high.state) ** 2, -1))


@pytest.fixture(scope="module")
def trained():
    states, actions, lengths = _toy_demos(512, 40, seed=0)
    data = make_relay_data(states, actions, lengths)
    init, train_chunk = make_ril(RILConfig(), CONFIG)
    state = jax.jit(init)(jax.random.key(0), data)
    initial = state.params
    chunk = jax.jit(chex.assert_max_traces(train_chunk, n=1), static_argnames="num_steps")
    history = []
    for i in range(4):  # also checks jit-once: 4 chunks, one trace
        state, metrics = chunk(state, data, jax.random.key(i + 1), num_steps=500)
        history.append(jax.tree.map(float, metrics))
    return data, initial, state, history


def test_ril_toy_reaches_goals(trained):
    _, _, state, history = trained
    assert int(state.step) == 2000
    first, last = history[0], history[-1]
    assert set(last) == {
        "ril/loss",
        "ril/low_nll",
        "ril/low_mse",
        "ril/low_log_std",
        "ril/high_nll",
        "ril/high_mse",
        "ril/high_log_std",
    }
    assert last["ril/low_nll"] < first["ril/low_nll"] - 5.0
    assert last["ril/high_nll"] < first["ril/high_nll"] - 20.0

    # Held-out demos (new starts and directions): actions and subgoals, relative to their size (|a| = 1).
    states, actions, lengths = _toy_demos(32, 40, seed=1)
    held = make_relay_data(states, actions, lengths)
    action_err, subgoal_err, subgoal_size = _heldout_errors(state.params, held)
    assert float(action_err) < 0.2
    assert float(subgoal_err) < 0.1 * float(subgoal_size)

    # Closed loop: the relay policy reaches a held-out goal 30 steps (0.9) away.
    s0, goal = jnp.asarray(states[:16, 0]), jnp.asarray(states[:16, 30])
    traj = jax.jit(jax.vmap(_rollout, in_axes=(None, 0, 0, None)), static_argnums=3)(
        state.params, s0, goal, 30
    )
    final = jnp.linalg.norm(traj[:, -1] - goal, axis=-1)
    assert float(final.mean()) < 0.25 * 0.9


def test_training_leaves_normalizer_alone(trained):
    _, fresh, state, _ = trained
    leaves = zip(
        jax.tree.leaves(state.params.low.normalizer), jax.tree.leaves(fresh.low.normalizer), strict=True
    )
    for a, b in leaves:
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(state.params.high.normalizer.out_shift, fresh.high.normalizer.out_shift)
    assert float(state.params.low.net["log_std"].min()) >= CONFIG.min_log_std  # projected every step


@pytest.mark.parametrize("method", ["gcbc_relabel", "gcbc"])
def test_gcbc_flat_policy(method):
    states, actions, lengths = _toy_demos(128, 40, seed=2)
    data = make_relay_data(states, actions, lengths)
    init, train_chunk = make_ril(RILConfig(method=method, gcbc_window=None), CONFIG)
    state = init(jax.random.key(0), data)
    assert isinstance(state.params, PolicyParams)
    chunk = jax.jit(train_chunk, static_argnames="num_steps")
    state, first = chunk(state, data, jax.random.key(1), num_steps=200)
    state, last = chunk(state, data, jax.random.key(2), num_steps=200)
    assert set(last) == {"ril/loss", "ril/low_nll", "ril/low_mse", "ril/low_log_std"}
    assert float(last["ril/low_nll"]) < float(first["ril/low_nll"]) - 5.0
    assert float(last["ril/low_mse"]) < 0.02  # per dim; actions have per-dim variance 1/9


def test_config_validation():
    with pytest.raises(ValueError):
        RILConfig(method="bc")
    states, actions, lengths = _toy_demos(4, 10, seed=3)
    init, _ = make_ril(RILConfig(), PolicyConfig(obs_dim=29, goal_dim=29))
    with pytest.raises(AssertionError):
        init(jax.random.key(0), make_relay_data(states, actions, lengths))


def test_learning_rate_schedule():
    cosine = RILConfig(learning_rate=5e-3, decay_steps=1000, lr_final=0.01).learning_rate_fn()
    np.testing.assert_allclose([float(cosine(0)), float(cosine(500)), float(cosine(1000)), float(cosine(5000))],
                               [5e-3, 5e-3 * (0.01 + 0.99 * 0.5), 5e-5, 5e-5], rtol=1e-5)
    assert RILConfig(lr_schedule="constant").learning_rate_fn() == 5e-3
    assert RILConfig().decaying_over(300).decay_steps == 300
    assert RILConfig(lr_schedule="constant").decaying_over(300) == RILConfig(lr_schedule="constant")
    with pytest.raises(ValueError, match="cosine"):
        RILConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="decay_steps"):
        RILConfig(decay_steps=0)
