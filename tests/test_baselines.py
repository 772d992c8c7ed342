"""Tests of the fine-tuning baselines (the rpl_jax.baselines package) on the 30-D point-mass `ToyKitchen` of test_rollout.

Compiles dominate (~15-35 s each on 2 CPU cores), so each baseline's iteration is compiled once, in a module
fixture that also runs its toy learning problem:
  flat_run   DAPG-GCBC from a random flat policy, euclidean reward on the goal (as test_rrf's NPG-RPL run);
  hiro_run   HIRO from scratch (relative goals, both levels): the low level must learn to reach its goals;
  ptl_run    pre-train-low: a hand-built goal-reaching low level (a linear controller written into the MLP's
             weights) and a fresh high level that must learn to command subgoals toward the compound goal.
The oracle segmentation is checked on a hand-made trajectory, nearest neighbour on hand-made demos.
"""

import dataclasses
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rollout import _P, GOAL_A, GOAL_B, S, ToyKitchen, batch_goal
from test_rrf import DEMO_KEYS, NPG_KEYS, POLICY, VALUE_KEYS, _high, assert_finite_scalars, changed, toy_demos

from rpl_jax import baselines as BL
from rpl_jax import kitchen_rules as KR
from rpl_jax.train import index_tree
from rpl_jax.networks import (
    HierarchicalParams,
    high_level_config,
    init_hierarchical,
    init_policy,
    policy_apply,
)
from rpl_jax.pg import NPGConfig, ValueConfig
from rpl_jax.relabel import make_relay_data
from rpl_jax.ril import RILConfig

B, T = 16, 60
ITERS = 40
EPISODE_KEYS = {"success", "success_ever", "step_completion", "env_return", "invalid", "episodes_done_early"}


def first_last(history, k, n=5):
    return np.mean([m[k] for m in history[:n]]), np.mean([m[k] for m in history[-n:]])


def run_iterations(step, state, seed=5, n=ITERS):
    states, history = [], []
    for k in jax.random.split(jax.random.PRNGKey(seed), n):
        state, metrics = step(state, k)
        states.append(state)
        history.append(jax.device_get(metrics))
    return states, history


@pytest.fixture(scope="module")
def env():
    return ToyKitchen()


# ----------------------------------------------------------------------------------------------------------
# The shared pieces are `pg`'s (tested in test_pg.py); the baselines re-export them, one copy.


def test_shared_pieces_are_pgs():
    from rpl_jax import pg

    for name in ("goal_reward", "episode_metrics", "semi_mdp_rewards", "level_update", "rollout_key", "Functions",
                 "GOAL_REWARDS"):
        assert getattr(BL, name) is getattr(pg, name), name
    assert set(BL.__all__) <= set(dir(BL))


# ----------------------------------------------------------------------------------------------------------
# Oracle segmentation (Appendix C)


def hand_trajectory():
    """14 padded steps, 12 valid. Splits at 4 (microwave 0.35), 8 (kettle entries 23, 24 by 0.25 each: 0.354),
    10 (microwave back by 0.35); the arm (entry 0), unassigned entries (9, 10) and two elements each moving 0.2
    (slide 19, hinge 20) never split; the end (11) closes the last segment."""
    s = np.zeros((14, S), np.float32)
    s[:, 0] = np.arange(14)  # the arm moves a lot
    s[3, 22], s[4:10, 22] = 0.2, 0.35
    s[6:, 19] = 0.2
    s[6:, 20] = 0.2
    s[8:, 23] = 0.25
    s[8:, 24] = 0.25
    s[9:, 9:11] = 5.0
    s[12:] = 100.0  # padding past the length
    return s


def test_oracle_segments_hand_made():
    s = hand_trajectory()
    np.testing.assert_array_equal(BL.oracle_segments(s, 12), [0, 4, 8, 10, 11])
    np.testing.assert_array_equal(BL.oracle_segments(s, 9), [0, 4, 8])  # a split on the last state is the end
    np.testing.assert_array_equal(BL.oracle_segments(s, 1), [0])
    np.testing.assert_array_equal(BL.oracle_segments(s, 12, threshold=0.4), [0, 11])
    np.testing.assert_array_equal(BL.oracle_segments(s, 12, elements=("kettle",)), [0, 8, 11])
    with pytest.raises(ValueError, match="length must lie in"):
        BL.oracle_segments(s, 15)
    nxt = BL.oracle_next_split(s[None], np.array([12]))
    np.testing.assert_array_equal(nxt[0], [4, 4, 4, 4, 8, 8, 8, 8, 10, 10, 11, 11, 11, 11])


def test_oracle_samplers_draw_the_oracle_tuples():
    s = hand_trajectory()
    demo_s, demo_a, _ = toy_demos(n=2, horizon=14)
    states = np.stack([s, demo_s[0]])
    actions = np.concatenate([np.arange(14 * 9, dtype=np.float32).reshape(1, 14, 9), demo_a[:1]])
    relay = make_relay_data(states, actions, np.array([12, 14]), w_low=3, w_high=6)
    data = BL.make_oracle_data(relay)
    nxt = np.asarray(data.next_split)
    np.testing.assert_array_equal(nxt[0, :12], [4, 4, 4, 4, 8, 8, 8, 8, 10, 10, 11, 11])
    low = jax.jit(BL.sample_oracle_low, static_argnums=2)(jax.random.PRNGKey(0), data, 512)
    n, t = np.asarray(low.n), np.asarray(low.t)
    assert set(n) == {0, 1} and np.all(t < np.array([12, 14])[n] - 1)
    np.testing.assert_array_equal(low.goal, states[n, nxt[n, t]])
    np.testing.assert_array_equal(low.target, actions[n, t])
    np.testing.assert_array_equal(low.state, states[n, t])
    high = jax.jit(BL.sample_oracle_high, static_argnums=2)(jax.random.PRNGKey(1), data, 512)
    n, t, w = map(np.asarray, (high.n, high.t, high.w))
    assert w.min() >= 1 and w.max() <= 6 and np.all(t + w <= np.array([12, 14])[n] - 1)
    np.testing.assert_array_equal(high.goal, states[n, t + w])
    np.testing.assert_array_equal(high.target, states[n, np.minimum(nxt[n, t], t + w)])
    assert np.any(nxt[n, t] < t + w) and np.any(nxt[n, t] > t + w)  # both cases of the cap occur
    # Segments of the hand demo: 4, 4, 2, 1; of the toy demo: its own; the period is their mean, rounded.
    seg = np.concatenate([np.diff(BL.oracle_segments(states[i], [12, 14][i])) for i in range(2)])
    np.testing.assert_allclose(float(data.mean_segment), seg.mean(), rtol=1e-6)
    assert BL.oracle_period(data) == max(1, round(seg.mean())) and BL.oracle_period(data, num_steps=2) <= 2


def test_oracle_imitation_fits_the_oracle_tuples():
    data = BL.make_oracle_data(make_relay_data(*toy_demos(), w_low=10, w_high=30))
    init, train_chunk = BL.make_oracle_ril(RILConfig(batch_size=64), POLICY)
    state = init(jax.random.PRNGKey(0), data)
    assert isinstance(state.params, HierarchicalParams)
    chunk = jax.jit(chex.assert_max_traces(train_chunk, n=1), static_argnames="num_steps")
    state, first = chunk(state, data, jax.random.PRNGKey(1), num_steps=30)
    for i in range(3):
        state, last = chunk(state, data, jax.random.PRNGKey(2 + i), num_steps=30)
    assert set(first) == {"ril/loss"} | {f"ril/{lv}_{k}" for lv in ("low", "high") for k in ("nll", "mse", "log_std")}
    assert int(state.step) == 120
    assert last["ril/low_nll"] < first["ril/low_nll"] - 1.0 and last["ril/high_nll"] < first["ril/high_nll"] - 5.0
    assert last["ril/low_mse"] < 0.5 * first["ril/low_mse"]


# ----------------------------------------------------------------------------------------------------------
# Flat fine-tuning (DAPG-GCBC; NPG is the same iteration without the demo term, run by test_compare)

FLAT = BL.FlatConfig(variant="dapg", relabel=True, reward="euclidean", num_rollouts=B, num_steps=T,
                     npg=NPGConfig(delta=0.1), value=ValueConfig(hidden_sizes=(32, 32), time_scale=float(T)),
                     demo_batch_size=32)
FLAT_KEYS = {f"flat/{k}" for k in EPISODE_KEYS | {"reward", "return", "iteration"}} | NPG_KEYS | VALUE_KEYS | DEMO_KEYS


@pytest.fixture(scope="module")
def flat_run(env):
    init, train_iteration, _ = BL.make_flat_finetune(env, FLAT, GOAL_A)
    data = make_relay_data(*toy_demos(), w_low=10, w_high=30)
    state0 = init(jax.random.PRNGKey(1), init_policy(jax.random.PRNGKey(0), POLICY), data)
    step = jax.jit(chex.assert_max_traces(train_iteration, n=1))
    states, history = run_iterations(step, state0)
    return init, step, data, state0, states, history


def test_flat_iteration_metrics_layout_and_one_trace(flat_run):
    init, step, data, state0, states, history = flat_run
    for m in history:
        assert_finite_scalars(m, FLAT_KEYS)
    assert [m["flat/iteration"] for m in history[:2]] == [0.0, 1.0]
    chex.assert_trees_all_equal_shapes_and_dtypes(state0, states[-1])
    assert int(states[-1].iteration) == ITERS
    np.testing.assert_allclose(np.mean([m["npg/kl"] for m in history]), FLAT.npg.delta / 2, rtol=0.3)
    np.testing.assert_allclose(history[0]["npg/dapg_lambda"], 1e-4)
    chex.assert_trees_all_equal(states[-1].relay_data, data)  # the demos are read, not changed
    chex.assert_trees_all_equal(states[-1].params.normalizer, state0.params.normalizer)
    other = init(jax.random.PRNGKey(2), state0.params, data, goal=GOAL_B)  # another goal: same program
    step(other, jax.random.PRNGKey(3))


def test_flat_dapg_gcbc_learns_goal_reaching(flat_run):
    *_, history = flat_run
    r0, r1 = first_last(history, "flat/return")
    s0, s1 = first_last(history, "flat/success")
    assert s0 < 0.3 and r1 > r0 + 40.0, (s0, r0, r1)  # random start: ~ -110 per episode; after 40: ~ -40
    assert s1 > 0.7 and first_last(history, "flat/success_ever")[1] > 0.9, s1


def test_flat_config_and_init_errors(env):
    with pytest.raises(ValueError, match=re.escape("variant must be one of ['npg', 'dapg'], got 'iril'")):
        BL.FlatConfig(variant="iril")
    with pytest.raises(ValueError, match="reward must be one of"):
        BL.FlatConfig(reward="dense")
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        BL.FlatConfig(num_steps=0)
    init, _, _ = BL.make_flat_finetune(env, FLAT)
    params = init_policy(jax.random.PRNGKey(0), POLICY)
    with pytest.raises(ValueError, match="no goal"):
        init(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match="needs relay_data"):
        init(jax.random.PRNGKey(0), params, goal=GOAL_A)
    npg_init, _, _ = BL.make_flat_finetune(env, BL.FlatConfig(variant="npg"), GOAL_A)
    assert npg_init(jax.random.PRNGKey(0), params, make_relay_data(*toy_demos())).relay_data is None


def test_flat_finetune_log_std_sets_the_exploration_noise(env):
    """FlatConfig.finetune_log_std: the flat policy's log-std at init (as RRF's for the relay low level), floored at
    the policy's min_log_std; None keeps the imitation's; the iteration program is the same."""
    params = init_policy(jax.random.PRNGKey(0), POLICY)
    for value, want in ((-2.5, -2.5), (-10.0, POLICY.min_log_std)):
        init, step, _ = BL.make_flat_finetune(env, dataclasses.replace(FLAT, variant="npg", finetune_log_std=value),
                                              GOAL_A)
        state = init(jax.random.PRNGKey(1), params)
        np.testing.assert_array_equal(state.params.net["log_std"], np.full(POLICY.act_dim, want, np.float32))
        assert jax.tree.structure(state.params) == jax.tree.structure(params)
    new, _ = jax.jit(step)(state, jax.random.PRNGKey(2))
    assert np.all(np.asarray(new.params.net["log_std"]) >= POLICY.min_log_std)
    kept = BL.make_flat_finetune(env, dataclasses.replace(FLAT, variant="npg"), GOAL_A)[0](jax.random.PRNGKey(1),
                                                                                          params)
    chex.assert_trees_all_equal(kept.params, params)


# ----------------------------------------------------------------------------------------------------------
# HIRO: relative goals and the goal transition


def test_hrl_rollout_relative_goal_transition(env):
    params = init_hierarchical(jax.random.PRNGKey(0), POLICY)
    goal = batch_goal(GOAL_A, 3)
    fn = jax.jit(BL.hrl_rollout, static_argnums=(0, 4, 5, 6, 7))
    ro = fn(env, params, jax.random.PRNGKey(1), goal, 7, 3, True, False)
    s, a_target = np.asarray(ro.states), np.asarray(ro.subgoals)
    g = np.asarray(BL.low_goals(ro, True))
    np.testing.assert_allclose(g, a_target - s[:-1], atol=1e-6)
    for t in range(6):
        if (t + 1) % 3:  # inside a segment: g_{t+1} = s_t + g_t - s_{t+1} (HIRO's goal transition)
            np.testing.assert_allclose(g[t + 1], s[t] + g[t] - s[t + 1], atol=1e-5)
        else:
            assert np.abs(a_target[t + 1] - a_target[t]).min() > 0  # a fresh relative goal
    # The actions were taken on the relative goal; deterministically, the target is s_{t_j} + mean of pi_h.
    det = fn(env, params, jax.random.PRNGKey(1), goal, 7, 3, True, True)
    for t in range(7):
        if t % 3 == 0:
            delta, _ = policy_apply(params.high, det.states[t], goal.state)
            np.testing.assert_allclose(det.subgoals[t], det.states[t] + delta, atol=1e-6)
        mean, _ = policy_apply(params.low, det.states[t], det.subgoals[t] - det.states[t])
        np.testing.assert_allclose(det.actions[t], mean, atol=1e-6)
    starts = jnp.arange(3) * 3
    np.testing.assert_allclose(BL.high_actions(det, starts, True),
                               policy_apply(params.high, det.states[starts], jnp.broadcast_to(goal.state, (3, 3, S)))[0], atol=1e-5)


HIRO = BL.HRLConfig(relative_goals=True, finetune="both", low_reward="euclidean", high_reward="euclidean",
                    num_rollouts=B, num_steps=T, high_period=10, npg=NPGConfig(delta=0.2),
                    npg_high=NPGConfig(delta=0.02), low_value=ValueConfig(hidden_sizes=(32, 32), time_scale=10.0),
                    high_value=ValueConfig(hidden_sizes=(32, 32), time_scale=float(T)))
HRL_KEYS = {f"hrl/{k}" for k in EPISODE_KEYS | {"low_reward", "low_return", "high_return", "iteration"}}
HRL_KEYS |= _high(NPG_KEYS | VALUE_KEYS)


@pytest.fixture(scope="module")
def hiro_run(env):
    init, train_iteration, _ = BL.make_hrl(env, HIRO, GOAL_A)
    low = init_policy(jax.random.PRNGKey(0), POLICY)
    # A small initial std at the high level: its goals start near the current state, so the low level's
    # problem is a reachable one.
    high = init_policy(jax.random.PRNGKey(3), dataclasses.replace(high_level_config(POLICY), init_log_std=-2.0))
    state0 = init(jax.random.PRNGKey(1), HierarchicalParams(low=low, high=high))
    step = jax.jit(chex.assert_max_traces(train_iteration, n=1))
    states, history = run_iterations(step, state0)
    return state0, states, history


def test_hiro_iteration_metrics_and_both_levels_move(hiro_run):
    state0, states, history = hiro_run
    for m in history:
        assert_finite_scalars(m, HRL_KEYS | NPG_KEYS | VALUE_KEYS)
    chex.assert_trees_all_equal_shapes_and_dtypes(state0, states[-1])
    for level in ("low", "high"):
        assert changed(getattr(states[-1].params, level).net, getattr(state0.params, level).net), level
    np.testing.assert_allclose(np.mean([m["npg/kl"] for m in history]), HIRO.npg.delta / 2, rtol=0.3)
    np.testing.assert_allclose(np.mean([m["npg_high/kl"] for m in history]), HIRO.npg_high.delta / 2, rtol=0.3)


def test_hiro_low_level_learns_to_reach_relative_goals(hiro_run):
    *_, history = hiro_run
    # From scratch the low level must learn to follow the goals g_t before the high level can use it: the
    # per-segment return -sum ||s + g - s'|| rises steadily (~ -9.1 -> -7.8 over 40 iterations).
    r0, r1 = first_last(history, "hrl/low_return")
    assert r1 > r0 + 0.7, (r0, r1)


# ----------------------------------------------------------------------------------------------------------
# Pre-train-low: absolute subgoals, the high level alone


def controller(config, gain=5.0, log_std=-2.0):
    """A goal-reaching low level written into the MLP: a_j = gain * mean_{i % 9 == j}(g_i - s_i), by
    relu(z) - relu(-z) through both hidden layers (18 of the 32 units)."""
    p = init_policy(jax.random.PRNGKey(0), config)
    h0, h1 = config.hidden
    w0 = np.zeros((2 * S, h0), np.float32)
    counts = np.bincount(np.arange(S) % 9)
    for i in range(S):
        j, c = i % 9, gain / counts[i % 9]
        w0[S + i, j], w0[i, j], w0[S + i, 9 + j], w0[i, 9 + j] = c, -c, -c, c
    w1 = np.zeros((h0, h1), np.float32)
    w1[np.arange(18), np.arange(18)] = 1.0
    wm = np.zeros((h1, 9), np.float32)
    wm[np.arange(9), np.arange(9)], wm[9 + np.arange(9), np.arange(9)] = 1.0, -1.0
    zeros = np.zeros
    net = {"hidden_0": {"kernel": w0, "bias": zeros(h0)}, "hidden_1": {"kernel": w1, "bias": zeros(h1)},
           "mean": {"kernel": wm, "bias": zeros(9)}, "log_std": np.full(9, log_std)}
    return p.replace(net=jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), net))


PTL = BL.HRLConfig(relative_goals=False, finetune="high", high_reward="euclidean", num_rollouts=B, num_steps=T,
                   high_period=10, npg=NPGConfig(delta=0.3),
                   high_value=ValueConfig(hidden_sizes=(32, 32), time_scale=float(T)))


@pytest.fixture(scope="module")
def ptl_run(env):
    init, train_iteration, _ = BL.make_hrl(env, PTL, GOAL_A)
    ril_like = HierarchicalParams(low=controller(POLICY), high=init_policy(jax.random.PRNGKey(9),
                                                                            high_level_config(POLICY)))
    params = BL.pretrain_low_params(jax.random.PRNGKey(3), ril_like)
    state0 = init(jax.random.PRNGKey(1), params)
    step = jax.jit(chex.assert_max_traces(train_iteration, n=1))
    states, history = run_iterations(step, state0)
    return ril_like, state0, states, history


def test_pretrain_low_keeps_the_low_level_and_trains_a_fresh_high_level(ptl_run):
    ril_like, state0, states, history = ptl_run
    for m in history:
        assert_finite_scalars(m, HRL_KEYS)  # no low-level NPG at all
    assert state0.value_low is None and states[-1].value_low is None
    chex.assert_trees_all_equal(states[-1].params.low, ril_like.low)  # bit-identical
    # A fresh high level (not the imitation one), with the imitation's normaliser kept.
    assert changed(state0.params.high.net, ril_like.high.net)
    chex.assert_trees_all_equal(state0.params.high.normalizer, ril_like.high.normalizer)
    assert changed(states[-1].params.high.net, state0.params.high.net)


def test_pretrain_low_high_level_learns_to_command_the_goal(ptl_run):
    *_, history = ptl_run
    r0, r1 = first_last(history, "hrl/high_return")
    e0, e1 = first_last(history, "hrl/success_ever")
    assert r1 > r0 + 10.0, (r0, r1)  # ~ -107 -> ~ -86
    assert e1 > e0 + 0.2, (e0, e1)  # ~ 0.06 -> ~ 0.4


def test_hrl_config_and_init_errors(env):
    with pytest.raises(ValueError, match=re.escape("finetune must be one of ['both', 'high'], got 'low'")):
        BL.HRLConfig(finetune="low")
    with pytest.raises(ValueError, match="low_reward must be one of"):
        BL.HRLConfig(low_reward="progress")
    with pytest.raises(ValueError, match="high_period must be >= 1"):
        BL.HRLConfig(high_period=0)
    init, _, _ = BL.make_hrl(env, PTL)
    with pytest.raises(ValueError, match="no goal"):
        init(jax.random.PRNGKey(0), init_hierarchical(jax.random.PRNGKey(0), POLICY))


# ----------------------------------------------------------------------------------------------------------
# Nearest neighbour


def test_nearest_neighbour_compares_goal_elements_only():
    goal = KR.make_goal("microwave,slide cabinet")
    g = np.asarray(goal.state)
    s = np.zeros((2, 5, S), np.float32) + g
    s[0, -1, :9] += 5.0  # demo 0 ends with its goal elements nearly right (0.1 off) but the arm far away
    s[0, -1, 22] += 0.1
    s[1, -1, 19] += 0.5  # demo 1 ends with the arm at the goal pose, the slide cabinet 0.5 off
    s[1, -1, 22] += 0.5
    actions = np.arange(2 * 5 * 9, dtype=np.float32).reshape(2, 5, 9) + 1.0
    data = make_relay_data(s, actions, np.array([5, 5]))
    a, n = BL.nearest_neighbour_actions(data, goal)
    assert int(n) == 0
    np.testing.assert_array_equal(a, actions[0])
    assert int(BL.nearest_neighbour_actions(data, goal, masked=False)[1]) == 1
    # A shorter demo replays zeros past its end; its end state is s_{L-1}.
    data = make_relay_data(s, actions, np.array([5, 3]))
    np.testing.assert_array_equal(BL.demo_end_states(data)[1], s[1, 2])
    a, n = BL.nearest_neighbour_actions(data, goal)
    assert int(n) == 1  # s[1, 2] is the goal itself
    np.testing.assert_array_equal(a[:3], actions[1, :3])
    np.testing.assert_array_equal(a[3:], 0.0)
    np.testing.assert_array_equal(BL.element_entry_mask(goal.elements).nonzero()[0], [19, 22])


def test_nearest_neighbour_replay_reaches_its_demo_goal(env):
    demo_s, demo_a, _ = toy_demos(n=2, horizon=40)
    # A third demo walks to GOAL_B instead.
    target_b = np.asarray(GOAL_B.state)[:9]
    x, bs, ba = np.zeros(9), np.zeros((40, S), np.float32), np.zeros((40, 9), np.float32)
    for t in range(40):
        a = np.clip(10.0 * (target_b - x), -1.0, 1.0)
        bs[t], ba[t], x = x @ _P, a, x + 0.1 * a
    data = make_relay_data(np.concatenate([demo_s, bs[None]]), np.concatenate([demo_a, ba[None]]),
                           np.array([40, 30, 40]))
    goals = KR.stack_goals([GOAL_A, GOAL_B])
    actions, index = jax.vmap(lambda g: BL.nearest_neighbour_actions(data, g))(goals)
    assert int(index[1]) == 2 and int(index[0]) in (0, 1)
    fn = jax.jit(BL.replay_rollout, static_argnums=(0, 4))
    for k in range(2):
        ro = fn(env, actions[k], jax.random.PRNGKey(k), batch_goal(index_tree(goals, k), 4), 45)
        np.testing.assert_allclose(ro.actions[:40], np.broadcast_to(np.asarray(actions[k])[:, None], (40, 4, 9)))
        np.testing.assert_array_equal(ro.actions[40:], 0.0)  # past the demo: zeros
        np.testing.assert_array_equal(ro.success[-1], 1.0)  # open loop, reset noise 0.01: still within eps
        np.testing.assert_array_equal(ro.log_probs, 0.0)
    # The wrong demo does not reach the other goal.
    ro = fn(env, actions[1], jax.random.PRNGKey(0), batch_goal(GOAL_A, 4), 45)
    np.testing.assert_array_equal(ro.success[-1], 0.0)
