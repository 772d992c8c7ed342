"""Tests of the Gaussian MLP policies and the bi-level relay policy."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax.networks import (
    HierarchicalParams,
    PolicyConfig,
    clamp_log_std,
    fit_normalizer,
    fit_step,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    gaussian_sample,
    hierarchical_act,
    hierarchical_sample,
    high_level_config,
    identity_normalizer,
    init_hierarchical,
    init_policy,
    policy_act,
    policy_apply,
    policy_sample,
)

SMALL = PolicyConfig(hidden=(16, 16), obs_dim=5, goal_dim=5, act_dim=3)


def test_gaussian_log_prob_hand_computed():
    mean = jnp.array([0.0, 1.0])
    log_std = jnp.array([0.0, math.log(2.0)])
    x = jnp.array([1.0, 2.0])
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    want = (-0.5 - half_log_2pi) + (-0.5 * 0.25 - math.log(2.0) - half_log_2pi)
    np.testing.assert_allclose(gaussian_log_prob(mean, log_std, x), want, rtol=1e-6)
    # Batched: sums the last axis only.
    assert gaussian_log_prob(jnp.zeros((4, 2)), jnp.zeros((4, 2)), jnp.zeros((4, 2))).shape == (4,)


def test_gaussian_kl_entropy_sample():
    np.testing.assert_allclose(
        gaussian_kl(jnp.array([0.0]), jnp.array([0.0]), jnp.array([1.0]), jnp.array([math.log(2.0)])),
        math.log(2.0) + (1.0 + 1.0) / 8.0 - 0.5,
        rtol=1e-6,
    )
    m0, s0 = jnp.array([0.3, -1.0, 2.0]), jnp.array([-0.5, 0.2, 0.0])
    m1, s1 = jnp.array([0.0, -0.5, 2.5]), jnp.array([0.1, -0.3, 0.4])
    np.testing.assert_allclose(gaussian_kl(m0, s0, m0, s0), 0.0, atol=1e-6)
    x = gaussian_sample(
        jax.random.key(0), jnp.broadcast_to(m0, (200_000, 3)), jnp.broadcast_to(s0, (200_000, 3))
    )
    np.testing.assert_allclose(x.mean(0), m0, atol=0.01)
    np.testing.assert_allclose(jnp.log(x.std(0)), s0, atol=0.01)
    # Monte Carlo: KL = E_p[log p - log q], entropy = -E_p[log p].
    logp, logq = gaussian_log_prob(m0, s0, x), gaussian_log_prob(m1, s1, x)
    np.testing.assert_allclose(gaussian_kl(m0, s0, m1, s1), jnp.mean(logp - logq), rtol=0.02)
    np.testing.assert_allclose(gaussian_entropy(s0), -jnp.mean(logp), rtol=0.01)


def test_init_mjrl_style():
    config = PolicyConfig()
    params = init_policy(jax.random.key(0), config)
    shapes = jax.tree.map(jnp.shape, params.net)
    assert shapes["hidden_0"]["kernel"] == (60, 256) and shapes["hidden_1"]["kernel"] == (256, 256)
    assert shapes["mean"]["kernel"] == (256, 9) and shapes["log_std"] == (9,)
    np.testing.assert_array_equal(params.net["log_std"], 0.0)
    state, goal = jax.random.normal(jax.random.key(1), (2, 64, 30))
    mean, log_std = policy_apply(params, state, goal)
    assert mean.shape == (64, 9) and log_std.shape == (64, 9)
    # Last layer scaled by 1e-2: the initial mean is near zero (std ~ 1e-2 of an unscaled layer's).
    assert float(jnp.abs(mean).max()) < 0.05
    assert mean.dtype == jnp.float32
    high = init_policy(jax.random.key(2), high_level_config(config))
    assert high.net["mean"]["kernel"].shape == (256, 30)


def test_min_log_std_floor_and_projection():
    params = init_policy(jax.random.key(0), SMALL)
    params = params.replace(net={**params.net, "log_std": jnp.array([-5.0, -1.0, 0.5])})
    _, log_std = policy_apply(params, jnp.zeros(5), jnp.zeros(5))
    np.testing.assert_allclose(log_std, [-3.0, -1.0, 0.5])
    np.testing.assert_allclose(clamp_log_std(params).net["log_std"], [-3.0, -1.0, 0.5])
    bi = HierarchicalParams(low=params, high=params)
    clamped = clamp_log_std(bi)
    np.testing.assert_allclose(clamped.high.net["log_std"], [-3.0, -1.0, 0.5])


def test_fit_step_is_the_optimizer_step_then_the_projection():
    """RIL's and the distillation's step: an SGD step of lr 1 that would put log-std at -5 leaves it on its floor
    (-3), parameters without gradient stay put, and the optimizer state advances."""
    import optax

    params = init_policy(jax.random.key(0), SMALL)
    grads = jax.tree.map(jnp.zeros_like, params)
    grads = grads.replace(net={**grads.net, "log_std": jnp.full(3, 5.0) + params.net["log_std"]})
    optimizer = optax.chain(optax.sgd(1.0), optax.scale_by_schedule(lambda n: 1.0 + 0.0 * n))
    new, opt_state = fit_step(optimizer, params, optimizer.init(params), grads)
    np.testing.assert_allclose(new.net["log_std"], [-3.0, -3.0, -3.0])
    chex.assert_trees_all_equal(new.net["mean"], params.net["mean"])
    assert int(opt_state[1].count) == 1


def test_normalizer_fit_and_apply():
    rng = np.random.default_rng(0)
    states = rng.normal(2.0, 3.0, size=(1000, 5)).astype(np.float32)
    states[:, 4] = 7.0  # a dimension that never moves
    weights = np.ones(1000, np.float32)
    states[-10:] = 1e6  # padding rows, masked out
    weights[-10:] = 0.0
    norm = fit_normalizer(SMALL, jnp.asarray(states), jnp.asarray(weights), min_scale=1e-2)
    np.testing.assert_allclose(norm.in_shift[:5], states[:-10].mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.in_shift[5:], norm.in_shift[:5])
    np.testing.assert_allclose(norm.in_scale[:4], states[:-10, :4].std(0), rtol=1e-3)
    assert float(norm.in_scale[4]) == pytest.approx(1e-2)
    np.testing.assert_array_equal(norm.out_shift, 0.0)

    # The normalised policy on x equals the identity-normalised one on (x - shift) / scale.
    raw = init_policy(jax.random.key(0), SMALL)
    normed = raw.replace(normalizer=norm)
    s, g = jnp.asarray(states[0]), jnp.asarray(states[1])
    x = (jnp.concatenate([s, g]) - norm.in_shift) / norm.in_scale
    for a, b in zip(policy_apply(normed, s, g), policy_apply(raw, x[:5], x[5:]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)

    # Output map (high level): mean -> shift + scale * mean, log_std -> log_std + log(scale).
    high_cfg = high_level_config(SMALL)
    high_norm = fit_normalizer(high_cfg, jnp.asarray(states[:-10]), fit_output=True)
    high = init_policy(jax.random.key(1), high_cfg)
    m0, l0 = policy_apply(
        high.replace(
            normalizer=identity_normalizer(high_cfg).replace(
                in_shift=high_norm.in_shift, in_scale=high_norm.in_scale
            )
        ),
        s,
        g,
    )
    m1, l1 = policy_apply(high.replace(normalizer=high_norm), s, g)
    np.testing.assert_allclose(m1, high_norm.out_shift + high_norm.out_scale * m0, rtol=1e-5)
    np.testing.assert_allclose(l1, l0 + jnp.log(high_norm.out_scale), rtol=1e-5)
    with pytest.raises(ValueError):
        fit_normalizer(SMALL, jnp.asarray(states), fit_output=True)  # act_dim 3 != state 5


def test_normalizer_gets_zero_gradient():
    norm = fit_normalizer(SMALL, jax.random.normal(jax.random.key(0), (100, 5)))
    params = init_policy(jax.random.key(1), SMALL, norm)

    def loss(p):
        mean, log_std = policy_apply(p, jnp.ones(5), jnp.ones(5))
        return gaussian_log_prob(mean, log_std, jnp.ones(3))

    grads = jax.grad(loss)(params)
    for leaf in jax.tree.leaves(grads.normalizer):
        np.testing.assert_array_equal(leaf, 0.0)
    assert float(jnp.abs(grads.net["log_std"]).sum()) > 0


def test_policy_act_and_vmap():
    params = init_policy(jax.random.key(0), SMALL)
    s, g = jnp.ones(5), jnp.zeros(5)
    mean, _ = policy_apply(params, s, g)
    np.testing.assert_array_equal(policy_act(params, jax.random.key(1), s, g, deterministic=True), mean)
    keys = jax.random.split(jax.random.key(2), 4000)
    acts = jax.vmap(policy_act, in_axes=(None, 0, None, None))(params, keys, s, g)
    assert acts.shape == (4000, 3)
    np.testing.assert_allclose(acts.std(0), 1.0, atol=0.05)  # init_log_std 0


def test_hierarchical_act_resamples_every_period():
    params = init_hierarchical(jax.random.key(0), SMALL)
    assert params.high.config.act_dim == 5 and params.low.config.act_dim == 3
    goal = jnp.full((5,), 2.0)
    period = 4

    @jax.jit
    @chex.assert_max_traces(n=1)
    def rollout(params, key):
        def step(carry, t):
            state, subgoal, key = carry
            key, k = jax.random.split(key)
            action, subgoal = hierarchical_act(params, k, state, goal, t, subgoal, high_period=period)
            state = state.at[:3].add(0.1 * action)
            return (state, subgoal, key), (state, action, subgoal)

        init = (jnp.zeros(5), jnp.zeros(5), key)
        return jax.lax.scan(step, init, jnp.arange(10))[1]

    _, _, subgoals = rollout(params, jax.random.key(1))
    rollout(params, jax.random.key(2))
    changed = np.any(np.asarray(subgoals[1:] != subgoals[:-1]), axis=-1)
    np.testing.assert_array_equal(np.nonzero(changed)[0] + 1, [4, 8])

    # Deterministic: the subgoal is the high level's mean, the action the low level's mean on it.
    state = jnp.ones(5)
    action, subgoal = hierarchical_act(
        params, jax.random.key(3), state, goal, jnp.int32(0), jnp.zeros(5), deterministic=True
    )
    np.testing.assert_allclose(subgoal, policy_apply(params.high, state, goal)[0])
    np.testing.assert_allclose(action, policy_apply(params.low, state, subgoal)[0])
    held = jnp.full((5,), -1.0)
    _, kept = hierarchical_act(
        params, jax.random.key(3), state, goal, jnp.int32(31), held, deterministic=True
    )
    np.testing.assert_array_equal(kept, held)


def test_hierarchical_act_per_level_determinism():
    params = init_hierarchical(jax.random.key(0), SMALL)
    state, goal, key, t0 = jnp.ones(5), jnp.full((5,), 2.0), jax.random.key(3), jnp.int32(0)
    a_mean, s_mean = hierarchical_act(params, key, state, goal, t0, jnp.zeros(5), deterministic=True)
    a_both, s_both = hierarchical_act(params, key, state, goal, t0, jnp.zeros(5), deterministic=(True, True))
    np.testing.assert_array_equal(a_both, a_mean)
    np.testing.assert_array_equal(s_both, s_mean)
    # High mean, low sampled: the mean's subgoal, a drawn action on it (the same draw as fully sampled acting).
    a_low, s_low = hierarchical_act(params, key, state, goal, t0, jnp.zeros(5), deterministic=(True, False))
    a_all, s_all = hierarchical_act(params, key, state, goal, t0, jnp.zeros(5))
    np.testing.assert_array_equal(s_low, s_mean)
    assert not np.allclose(a_low, a_mean) and not np.allclose(s_all, s_mean)
    _, k_low = jax.random.split(key)
    np.testing.assert_allclose(a_low, policy_act(params.low, k_low, state, s_mean), rtol=1e-6)
    # High sampled, low mean: the low level's mean on the drawn subgoal.
    a_high, s_high = hierarchical_act(params, key, state, goal, t0, jnp.zeros(5), deterministic=(False, True))
    np.testing.assert_array_equal(s_high, s_all)
    np.testing.assert_allclose(a_high, policy_apply(params.low, state, s_all)[0], rtol=1e-6)


def test_hierarchical_sample_log_probs_are_each_levels_density():
    # The rollouts record these for NPG's likelihood ratios: the low level's density of the action on the held
    # subgoal every step, the high level's density of the subgoal only at resampling steps (0 in between).
    params = init_hierarchical(jax.random.key(0), SMALL)
    state, goal, key = jnp.ones(5), jnp.full((5,), 2.0), jax.random.key(4)
    held = jnp.full((5,), -1.0)
    for t, resampled in ((0, True), (3, True), (4, False)):
        action, subgoal, logp, high_logp = hierarchical_sample(params, key, state, goal, jnp.int32(t), held,
                                                               high_period=3)
        act_action, act_subgoal = hierarchical_act(params, key, state, goal, jnp.int32(t), held, high_period=3)
        np.testing.assert_array_equal(action, act_action)
        np.testing.assert_array_equal(subgoal, act_subgoal)
        np.testing.assert_allclose(logp, gaussian_log_prob(*policy_apply(params.low, state, subgoal), action),
                                   rtol=1e-6)
        if resampled:
            expected = gaussian_log_prob(*policy_apply(params.high, state, goal), subgoal)
            assert not np.allclose(subgoal, held)
            np.testing.assert_allclose(high_logp, expected, rtol=1e-6)
        else:
            np.testing.assert_array_equal(subgoal, held)
            assert float(high_logp) == 0.0
    # Flat counterpart: policy_sample's action is policy_act's, with its density.
    a, lp = policy_sample(params.low, key, state, goal)
    np.testing.assert_array_equal(a, policy_act(params.low, key, state, goal))
    np.testing.assert_allclose(lp, gaussian_log_prob(*policy_apply(params.low, state, goal), a), rtol=1e-6)
