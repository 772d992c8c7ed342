"""Distillation: labels, the ring buffer, the KL loss, and a student that learns two goal-specific teachers."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax import distill
from rpl_jax.networks import (PolicyConfig, gaussian_kl, hierarchical_act, init_hierarchical, low_level_goal,
                              policy_apply, with_goal_input)

_CONFIG = PolicyConfig(hidden=(32, 32), obs_dim=4, goal_dim=4, act_dim=2)


def _teacher(key, shift):
    """A teacher whose means are offset by `shift` (so two teachers disagree clearly)."""
    params = init_hierarchical(key, _CONFIG)
    bias_low = params.low.net["mean"]["bias"] + shift
    bias_high = params.high.net["mean"]["bias"] + shift
    low = params.low.replace(net={**params.low.net, "mean": {**params.low.net["mean"], "bias": bias_low}})
    high = params.high.replace(net={**params.high.net, "mean": {**params.high.net["mean"], "bias": bias_high}})
    return params.replace(low=low, high=high)


def test_label_and_buffer_ring():
    teachers = jax.tree.map(lambda *x: jnp.stack(x), _teacher(jax.random.PRNGKey(0), 1.0),
                            _teacher(jax.random.PRNGKey(1), -1.0))
    states = jax.random.normal(jax.random.PRNGKey(2), (2, 3, 5, 4))
    goals = jnp.stack([jnp.ones(4), -jnp.ones(4)])
    subgoals = jax.random.normal(jax.random.PRNGKey(3), (2, 3, 5, 4))
    samples = distill.label_goals(teachers, states, goals, subgoals)
    chex.assert_shape(samples["low_mean"], (30, 2))
    chex.assert_shape(samples["high_mean"], (30, 4))
    # the second goal's samples are labelled by the second teacher
    t1 = jax.tree.map(lambda x: x[1], teachers)
    want, _ = policy_apply(t1.low, states[1].reshape(15, 4), subgoals[1].reshape(15, 4))
    np.testing.assert_allclose(samples["low_mean"][15:], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(samples["goal"][15:], -np.ones((15, 4)))
    buf = distill.empty_buffer(40, state_dim=4, action_dim=2)
    buf = distill.add_samples(buf, samples)
    assert int(buf.size) == 30 and int(buf.next) == 30
    buf = distill.add_samples(buf, samples)  # wraps: 20 of the new samples go to slots 30..39, 0..19
    assert int(buf.size) == 40 and int(buf.next) == 20
    np.testing.assert_allclose(buf.state[0], samples["state"][10])
    with pytest.raises(ValueError, match="capacity"):
        distill.add_samples(distill.empty_buffer(10, 4, 2), samples)


def test_loss_is_zero_for_the_teacher_itself():
    teacher = _teacher(jax.random.PRNGKey(0), 0.5)
    states = jax.random.normal(jax.random.PRNGKey(1), (8, 4))
    batch = distill.label(teacher, states, jnp.ones(4), states)
    batch["valid"] = jnp.ones(8)
    loss, metrics = distill.distill_loss(teacher, batch)
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    other = _teacher(jax.random.PRNGKey(5), -0.5)
    loss2, _ = distill.distill_loss(other, batch)
    lm, ls = policy_apply(other.low, states, states)
    want = gaussian_kl(batch["low_mean"], batch["low_log_std"], lm, ls).mean()
    assert float(metrics["distill/low_kl"]) == pytest.approx(0.0, abs=1e-6)
    assert float(loss2) > float(want) > 0.0


def test_student_learns_two_goal_conditioned_teachers():
    teachers = jax.tree.map(lambda *x: jnp.stack(x), _teacher(jax.random.PRNGKey(0), 1.0),
                            _teacher(jax.random.PRNGKey(0), -1.0))
    goals = jnp.stack([jnp.ones(4), -jnp.ones(4)])
    states = jax.random.normal(jax.random.PRNGKey(2), (2, 20, 8, 4))
    samples = distill.label_goals(teachers, states, goals, states)
    buf = distill.add_samples(distill.empty_buffer(400, 4, 2), samples)
    config = distill.DistillConfig(batch_size=64, learning_rate=3e-3, capacity=400, steps_per_round=300)
    fns = distill.make_distill(config)
    state = fns.init(init_hierarchical(jax.random.PRNGKey(9), _CONFIG))
    train = jax.jit(chex.assert_max_traces(fns.train_chunk, n=1), static_argnums=3)
    _, first = distill.distill_loss(state.params, {k: getattr(buf, k) for k in (
        "state", "goal", "subgoal", "low_mean", "low_log_std", "high_mean", "high_log_std", "valid")})
    for i in range(6):
        state, metrics = train(state, buf, jax.random.PRNGKey(10 + i), 300)
    assert float(metrics["distill/high_kl"]) < 0.05 * float(first["distill/high_kl"])
    # the high level follows the goal: on the same state, goal +1 and goal -1 give the two teachers' subgoals
    s = jnp.zeros(4)
    for k in range(2):
        t = jax.tree.map(lambda x: x[k], teachers)
        want, _ = policy_apply(t.high, s, goals[k])
        got, _ = policy_apply(state.params.high, s, goals[k])
        np.testing.assert_allclose(got, want, atol=0.15)


def test_with_goal_input_acts_as_before():
    # The goal-conditioned low level starts as the policy it was made from: the same actions on any input.
    params = _teacher(jax.random.PRNGKey(3), 0.5)
    wide = with_goal_input(params)
    assert wide.low.config.low_sees_goal and not wide.high.config.low_sees_goal
    assert wide.low.net["hidden_0"]["kernel"].shape == (12, 32)  # [S + 2G, W]
    s, sub, g = jax.random.normal(jax.random.PRNGKey(4), (3, 5, 4))
    np.testing.assert_allclose(policy_apply(wide.low, s, low_level_goal(wide, sub, g))[0],
                               policy_apply(params.low, s, sub)[0], atol=1e-6)
    for t in (0, 7):
        a = hierarchical_act(params, jax.random.PRNGKey(5), s[0], g[0], jnp.int32(t), sub[0], 30, True)
        b = hierarchical_act(wide, jax.random.PRNGKey(5), s[0], g[0], jnp.int32(t), sub[0], 30, True)
        np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    assert with_goal_input(wide) is wide


def test_a_goal_conditioned_low_level_matches_teachers_that_disagree_at_one_subgoal():
    # Two teachers whose low levels ask for actions 2 apart at the same (state, subgoal): a student whose low level
    # sees only (state, subgoal) cannot match both (its best is halfway, a KL of ~1 nat with unit stds); with the
    # goal as input it can.
    teachers = jax.tree.map(lambda *x: jnp.stack(x), _teacher(jax.random.PRNGKey(0), 1.0),
                            _teacher(jax.random.PRNGKey(0), -1.0))
    goals = jnp.stack([jnp.ones(4), -jnp.ones(4)])
    # the same states and subgoals for both goals: only the goal tells the teachers apart
    states = jnp.broadcast_to(jax.random.normal(jax.random.PRNGKey(2), (20, 8, 4)), (2, 20, 8, 4))
    buf = distill.add_samples(distill.empty_buffer(400, 4, 2), distill.label_goals(teachers, states, goals, states))
    low_kl = {}
    for goal_input in (False, True):
        config = distill.DistillConfig(batch_size=64, learning_rate=3e-3, capacity=400, steps_per_round=300,
                                       goal_input=goal_input)
        fns = distill.make_distill(config)
        state = fns.init(init_hierarchical(jax.random.PRNGKey(9), _CONFIG))
        assert state.params.low.config.low_sees_goal == goal_input
        train = jax.jit(fns.train_chunk, static_argnums=3)
        for i in range(6):
            state, metrics = train(state, buf, jax.random.PRNGKey(10 + i), 300)
        low_kl[goal_input] = float(metrics["distill/low_kl"])
    assert low_kl[False] > 0.3 and low_kl[True] < 0.1 * low_kl[False], low_kl


def test_config_errors():
    with pytest.raises(ValueError, match="batch_size"):
        distill.DistillConfig(batch_size=0)
    with pytest.raises(ValueError, match="dagger_rounds"):
        distill.DistillConfig(dagger_rounds=-1)
