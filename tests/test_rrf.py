"""Tests of relay reinforcement fine-tuning (rpl_jax.rrf) on the 30-D point-mass `ToyKitchen` of test_rollout.

Compiles dominate the runtime (~20 s each on 2 CPU cores), so the tests share four jitted functions:
the NPG config below (single and vmapped over 2 goals), DAPG with finetune="both", and IRIL.
NPG itself (CG vs dense solve, KL ~ delta / 2, GAE vs a loop) is tested in test_npg.py.

The learning test starts from a random low level (`init_hierarchical`) under an "oracle" high level: its
output map (the policy's `Normalizer`) is out_shift = the goal state, out_scale = 1e-3, so every subgoal is
the goal itself (std ~1e-3), and the low level faces a plain goal-reaching problem with the euclidean reward.
"""

import dataclasses
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from test_rollout import _P, GOAL_A, GOAL_B, S, ToyKitchen

from rpl_jax import kitchen_rules as KR
from rpl_jax.networks import PolicyConfig, init_hierarchical
from rpl_jax.pg import NPGConfig, ValueConfig, gae, low_reward, segment_layout, segment_rewards
from rpl_jax.relabel import make_relay_data
from rpl_jax.rollout import hierarchical_rollout
from rpl_jax.rrf import RRFConfig, RRFState, make_rrf, rollout_key

POLICY = PolicyConfig(hidden=(32, 32), init_log_std=-1.0)
B, T, H = 16, 60, 30
CONFIG = RRFConfig(
    variant="npg", finetune="low", low_reward="euclidean", num_rollouts=B, num_steps=T, high_period=H,
    npg=NPGConfig(delta=0.1), low_value=ValueConfig(hidden_sizes=(32, 32), time_scale=float(H)),
)
# 60: at 40 iterations the success of this toy run ranged over 0.11-1.0 across seeds (and fell below the
# threshold with jax 0.10's numerics); from 60 on every seed tried ends >= 0.96.
LEARN_ITERS = 60

NPG_KEYS = {"npg/kl", "npg/kl_mean", "npg/log_std", "npg/alpha", "npg/surr_improvement", "npg/grad_norm",
            "npg/cg_residual", "npg/cg_iters"}
VALUE_KEYS = {"value/loss_before", "value/loss_after", "value/rel_error_before", "value/rel_error_after"}
BASE_KEYS = {"rrf/success", "rrf/success_ever", "rrf/step_completion", "rrf/low_reward", "rrf/low_return",
             "rrf/env_return", "rrf/invalid", "rrf/episodes_done_early", "rrf/iteration"}
BASE_KEYS |= NPG_KEYS | VALUE_KEYS
DEMO_KEYS = {"npg/dapg_lambda", "npg/demo_log_prob"}


def _high(keys):
    return {k.replace("npg/", "npg_high/").replace("value/", "value_high/") for k in keys}


def oracle_params(seed: int, goal: KR.Goal = GOAL_A):
    """Random low level; high level whose subgoal is `goal` (mean out_shift, std 1e-3)."""
    p = init_hierarchical(jax.random.PRNGKey(seed), POLICY)
    norm = p.high.normalizer.replace(out_shift=goal.state, out_scale=jnp.full((S,), 1e-3))
    return p.replace(high=p.high.replace(normalizer=norm))


def toy_demos(n=3, horizon=40):
    """Demos of the toy env walking at full speed toward GOAL_A (9-D coordinates x, state x @ _P)."""
    target = np.asarray(GOAL_A.state)[:9]
    rng = np.random.default_rng(0)
    states = np.zeros((n, horizon, S), np.float32)
    actions = np.zeros((n, horizon, 9), np.float32)
    for i in range(n):
        x = 0.01 * rng.normal(size=9)
        for t in range(horizon):
            a = np.clip(10.0 * (target - x), -1.0, 1.0)
            states[i, t], actions[i, t] = x @ _P, a
            x = x + 0.1 * a
    lengths = np.array([horizon] * (n - 1) + [horizon - 10], np.int32)
    return states, actions, lengths


def assert_finite_scalars(metrics, keys):
    assert set(metrics) == keys, (sorted(set(metrics) - keys), sorted(keys - set(metrics)))
    for k, v in metrics.items():
        assert v.shape == () and v.dtype == jnp.float32, (k, v.shape, v.dtype)
        assert np.isfinite(v), k


def assert_same_layout(a: RRFState, b: RRFState):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    chex.assert_trees_all_equal_shapes_and_dtypes(a, b)


def changed(a, b) -> bool:
    return any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


# ----------------------------------------------------------------------------------------------
# Shared NPG setup: one compile, a trace counter, and one LEARN_ITERS-iteration run.


@pytest.fixture(scope="module")
def env():
    return ToyKitchen()


@pytest.fixture(scope="module")
def npg(env):
    fns = make_rrf(env, CONFIG, GOAL_A)
    traces = []

    def counted(state, key):
        traces.append(1)  # runs at trace time only
        return fns.train_iteration(state, key)

    return fns, jax.jit(counted), traces


@pytest.fixture(scope="module")
def run(npg):
    """LEARN_ITERS iterations from the oracle init: (initial state, states after each iteration, metrics)."""
    fns, step, _ = npg
    state0 = fns.init(jax.random.PRNGKey(1), oracle_params(0))
    state, states, history = state0, [], []
    for k in jax.random.split(jax.random.PRNGKey(5), LEARN_ITERS):
        state, metrics = step(state, k)
        states.append(state)
        history.append(jax.device_get(metrics))
    return state0, states, history


def test_iteration_is_jittable_metrics_finite_layout_preserved_one_trace(npg, run):
    fns, step, traces = npg
    state0, states, history = run
    for metrics in history:
        assert_finite_scalars(metrics, BASE_KEYS)
    assert [m["rrf/iteration"] for m in history[:3]] == [0.0, 1.0, 2.0]
    for s in (states[0], states[-1]):
        assert_same_layout(state0, s)
    assert int(states[-1].iteration) == LEARN_ITERS and states[-1].iteration.dtype == jnp.int32
    assert states[-1].relay_data is None and states[-1].value_high is None
    # KL of each step ~ delta / 2 (the NPG normalised step) on these samples.
    np.testing.assert_allclose(np.mean([m["npg/kl"] for m in history]), CONFIG.npg.delta / 2, rtol=0.3)
    # LEARN_ITERS calls with new values, one trace; a state from init with another goal reuses it too.
    other = fns.init(jax.random.PRNGKey(2), oracle_params(3), goal=GOAL_B)
    step(other, jax.random.PRNGKey(0))
    assert len(traces) == 1


def test_iteration_is_pure(npg):
    fns, step, _ = npg
    state = fns.init(jax.random.PRNGKey(1), oracle_params(0))
    before = jax.tree.map(np.array, state)
    key = jax.random.PRNGKey(7)
    out1 = step(state, key)
    step(fns.init(jax.random.PRNGKey(9), oracle_params(4)), jax.random.PRNGKey(8))  # nothing carries over
    out2 = step(state, key)
    chex.assert_trees_all_equal(out1, out2)
    chex.assert_trees_all_equal(jax.tree.map(np.array, state), before)  # input left alone
    # eval_shape traces without running: nothing but arrays in, arrays out.
    shapes = jax.eval_shape(fns.train_iteration, state, key)
    chex.assert_trees_all_equal_shapes_and_dtypes(shapes, out1)


def test_iteration_is_the_rollout_of_rollout_key_then_update_with_the_same_key(npg, env):
    """The key convention every method's update shares (the C MuJoCo chunks rely on it): train_iteration(state,
    key) == update(state, rollout made with rollout_key(key), key)."""
    fns, step, _ = npg
    state, key = fns.init(jax.random.PRNGKey(1), oracle_params(0)), jax.random.PRNGKey(11)
    goals = jax.tree.map(lambda x: jnp.broadcast_to(x, (CONFIG.num_rollouts,) + x.shape), state.goal)

    def by_parts(state, key):
        ro = hierarchical_rollout(env, state.params, rollout_key(key), goals, CONFIG.num_steps, CONFIG.high_period)
        return fns.update(state, ro, key)

    chex.assert_trees_all_close(jax.jit(by_parts)(state, key), step(state, key), rtol=1e-5, atol=1e-6)


def test_npg_rpl_learns_goal_reaching(run):
    _, _, history = run
    first = {k: np.mean([m[k] for m in history[:5]]) for k in history[0]}
    last = {k: np.mean([m[k] for m in history[-5:]]) for k in history[0]}
    # Random low level: the worlds wander (low return ~ -60 per 30-step segment), rarely reach the goal.
    assert first["rrf/success_ever"] < 0.2 and first["rrf/success"] < 0.1, first
    # After LEARN_ITERS iterations: low return ~ -20, nearly every world ends at the compound goal.
    assert last["rrf/low_return"] > first["rrf/low_return"] + 25.0, (first, last)
    assert last["rrf/low_reward"] > first["rrf/low_reward"] + 25.0 / H
    assert last["rrf/success"] > 0.75 and last["rrf/success_ever"] > 0.9, last
    assert last["rrf/step_completion"] > 1.5  # of the goal's 2 elements


def test_finetune_low_leaves_high_level_bit_identical(run):
    state0, states, _ = run
    chex.assert_trees_all_equal(states[-1].params.high, state0.params.high)
    assert changed(states[-1].params.low.net, state0.params.low.net)
    assert changed(states[-1].value_low.params, state0.value_low.params)
    # NPG never moves the normaliser constants (zero gradient, zero natural direction).
    chex.assert_trees_all_equal(states[-1].params.low.normalizer, state0.params.low.normalizer)


def test_same_seed_bit_identical(npg):
    fns, step, _ = npg

    def three(seed):
        state = fns.init(jax.random.PRNGKey(seed), oracle_params(seed))
        out = []
        for k in jax.random.split(jax.random.PRNGKey(seed + 100), 3):
            state, metrics = step(state, k)
            out.append(metrics)
        return state, out

    a, b, c = three(11), three(11), three(12)
    chex.assert_trees_all_equal(a, b)
    assert changed(a[0].params.low.net, c[0].params.low.net)


def test_vmap_over_goals_matches_single_runs(npg):
    fns, step, _ = npg
    singles = [fns.init(jax.random.PRNGKey(20 + i), oracle_params(i, g), goal=g)
               for i, g in enumerate((GOAL_A, GOAL_B))]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *singles)
    keys = jax.random.split(jax.random.PRNGKey(30), 2)
    vstep = jax.jit(jax.vmap(fns.train_iteration))
    vstate, vmetrics = vstep(stacked, keys)
    assert vstate.iteration.shape == (2,) and vmetrics["rrf/low_return"].shape == (2,)
    for i, single in enumerate(singles):
        state, metrics = step(single, keys[i])
        vs, vm = jax.tree.map(lambda x, i=i: x[i], (vstate, vmetrics))
        # Rollouts, rewards, the value refit and the gradient agree to float32 rounding.
        chex.assert_trees_all_close(vs.replace(params=state.params), state, rtol=1e-5, atol=1e-6)
        def not_npg(m):
            return {k: v for k, v in m.items() if k not in NPG_KEYS}

        chex.assert_trees_all_close(not_npg(vm), not_npg(metrics), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(vm["npg/grad_norm"], metrics["npg/grad_norm"], rtol=1e-5)
        # The natural step goes through 10 float32 CG iterations on a Fisher of condition ~1e4 (damping
        # 1e-4), which magnifies the rounding of batched vs unbatched matmuls: the step agrees to ~4e-4 of
        # its size here (elementwise up to ~1e-3), so compare the steps relative to their norm.
        chex.assert_trees_all_equal(vs.params.high, state.params.high)
        before, _ = ravel_pytree(single.params.low)
        got, _ = ravel_pytree(vs.params.low)
        want, _ = ravel_pytree(state.params.low)
        assert np.linalg.norm(got - want) < 1e-2 * np.linalg.norm(want - before)
        for k in ("npg/kl", "npg/alpha", "npg/surr_improvement"):
            np.testing.assert_allclose(vm[k], metrics[k], rtol=1e-2, err_msg=k)
    # The two goals really are different problems.
    assert not np.allclose(vmetrics["rrf/low_return"][0], vmetrics["rrf/low_return"][1])


# ----------------------------------------------------------------------------------------------
# DAPG (with finetune="both") and IRIL


def test_dapg_finetune_both_updates_both_levels(env):
    config = RRFConfig(
        variant="dapg", finetune="both", low_reward="sparse", num_rollouts=4, num_steps=T, high_period=H,
        demo_batch_size=16, npg=NPGConfig(delta=0.05, dapg_lambda0=0.1, dapg_lambda1=0.9),
        low_value=ValueConfig(hidden_sizes=(16,)), high_value=ValueConfig(hidden_sizes=(16,)),
    )
    init, train_iteration, _ = make_rrf(env, config, GOAL_A)
    params = init_hierarchical(jax.random.PRNGKey(0), POLICY)
    with pytest.raises(ValueError, match="needs relay_data"):
        init(jax.random.PRNGKey(1), params)
    data = make_relay_data(*toy_demos(), w_low=10, w_high=30)
    state0 = init(jax.random.PRNGKey(1), params, data)
    assert state0.value_high is not None
    step = jax.jit(chex.assert_max_traces(train_iteration, n=1))
    state1, m1 = step(state0, jax.random.PRNGKey(2))
    state2, m2 = step(state1, jax.random.PRNGKey(3))
    keys = BASE_KEYS | DEMO_KEYS | _high(NPG_KEYS | VALUE_KEYS | DEMO_KEYS) | {"rrf/high_return"}
    assert_finite_scalars(m1, keys)
    assert_finite_scalars(m2, keys)
    assert_same_layout(state0, state2)
    # lambda_k = lambda_0 lambda_1^k on both levels.
    np.testing.assert_allclose([m1["npg/dapg_lambda"], m2["npg/dapg_lambda"], m2["npg_high/dapg_lambda"]],
                               [0.1, 0.09, 0.09], rtol=1e-6)
    for level in ("low", "high"):
        old, new = getattr(state0.params, level), getattr(state2.params, level)
        assert changed(new.net, old.net), level
        chex.assert_trees_all_equal(new.normalizer, old.normalizer)
    assert changed(state2.value_high.params, state0.value_high.params)
    # The demos are used as given, not modified.
    chex.assert_trees_all_equal(state2.relay_data, data)


def test_iril_buffer_grows_by_num_rollouts_up_to_capacity(env):
    b, capacity, t_len = 4, 10, 30
    config = RRFConfig(variant="iril", low_reward="elementwise", num_rollouts=b, num_steps=t_len,
                       high_period=H, demo_batch_size=16, iril_capacity=capacity,
                       low_value=ValueConfig(hidden_sizes=(16,)))
    init, train_iteration, _ = make_rrf(env, config, GOAL_A)
    params = init_hierarchical(jax.random.PRNGKey(0), POLICY)
    with pytest.raises(ValueError, match="needs relay_data"):
        init(jax.random.PRNGKey(1), params)
    demo_s, demo_a, demo_len = toy_demos()
    state = init(jax.random.PRNGKey(1), params, make_relay_data(demo_s, demo_a, demo_len))
    data0 = state.relay_data
    assert data0.capacity == capacity and data0.horizon >= t_len + 1 and int(data0.num_rollouts) == 0
    step = jax.jit(chex.assert_max_traces(train_iteration, n=1))
    counts, slots = [], []
    for k in jax.random.split(jax.random.PRNGKey(2), 4):
        new, metrics = step(state, k)
        assert_finite_scalars(metrics, BASE_KEYS | DEMO_KEYS | {"rrf/buffer_rollouts"})
        assert_same_layout(state, new)
        counts.append(metrics["rrf/buffer_rollouts"])
        slots.append(int(new.relay_data.next_slot))
        state = new
    assert counts == [4.0, 8.0, 10.0, 10.0]
    assert slots == [4, 8, 2, 6]
    data = state.relay_data
    n = data.num_demos
    np.testing.assert_array_equal(np.asarray(data.lengths), list(demo_len) + [t_len + 1] * capacity)
    np.testing.assert_array_equal(np.asarray(data.states[:n, :demo_s.shape[1]]), demo_s)  # demos untouched
    # Every slot holds a rollout of T + 1 states that moved away from the reset state, then padding.
    slots_states = np.asarray(data.states[n:])
    assert np.all(np.linalg.norm(slots_states[:, t_len] - slots_states[:, 0], axis=-1) > 0.1)
    np.testing.assert_array_equal(slots_states[:, t_len + 1:], 0.0)
    chex.assert_trees_all_equal(state.params.high, params.high)


# ----------------------------------------------------------------------------------------------
# Pure helpers and config checks (no compile of an iteration)


def test_segment_rewards_step_and_segment_end():
    # T = 6 steps in segments of 3, B = 2 worlds: world 0 is at its subgoal at every step, world 1 never is.
    t_len, b = 6, 2
    seg_last, _ = segment_layout(t_len, 3)
    next_states = np.zeros((t_len, b, S), np.float32)
    subgoals = np.zeros((t_len, b, S), np.float32)
    subgoals[:, 1, 0] = 1.0
    ok = np.ones((t_len, b), np.float32)
    ok[4, 0] = 0.0  # a step after a done (or a diverged one) earns nothing
    every = segment_rewards("sparse", "step", 0.3, next_states, subgoals, ok, seg_last)
    np.testing.assert_array_equal(every[:, 0], [1, 1, 1, 1, 0, 1])
    end = segment_rewards("sparse", "segment_end", 0.3, next_states, subgoals, ok, seg_last)
    np.testing.assert_array_equal(end[:, 0], [0, 0, 1, 0, 0, 1])  # only where the high level commands anew
    np.testing.assert_array_equal(np.asarray(end)[:, 1], 0.0)
    with pytest.raises(ValueError, match=r"low_reward_timing must be one of \['step', 'segment_end'\]"):
        segment_rewards("sparse", "end", 0.3, next_states, subgoals, ok, seg_last)
    with pytest.raises(ValueError, match="low_reward_timing must be one of"):
        RRFConfig(low_reward_timing="end")


def test_segment_end_reward_pays_at_most_once_per_segment(env):
    config = dataclasses.replace(CONFIG, low_reward="sparse", low_reward_timing="segment_end", eps=10.0)
    init, train_iteration, _ = make_rrf(env, config, GOAL_A)
    state = init(jax.random.PRNGKey(0), oracle_params(0))
    _, metrics = jax.jit(train_iteration)(state, jax.random.PRNGKey(1))
    # eps 10 puts every state within reach: per step the reward would be H per segment, at the end exactly 1.
    np.testing.assert_allclose(metrics["rrf/low_return"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(metrics["rrf/low_reward"], 1.0 / H, rtol=1e-5)


def test_low_reward_hand_computed():
    s = np.zeros((2, S), np.float32)
    g = np.zeros((2, S), np.float32)
    g[0, 0], g[0, 1] = 0.1, 0.2  # |.| = sqrt(0.05) = 0.2236 < 0.3
    g[1, 3], g[1, 20] = 0.3, 0.4  # |.| = 0.5
    np.testing.assert_array_equal(low_reward("sparse", 0.3, s, g), [1.0, 0.0])
    np.testing.assert_allclose(low_reward("euclidean", 0.3, s, g), [-np.sqrt(0.05), -0.5], rtol=1e-6)
    np.testing.assert_array_equal(low_reward("sparse", 0.6, s, g), [1.0, 1.0])

    # Element-wise: robot (0-8) and unassigned (9, 10, 13, 14) entries do not count.
    g = np.zeros(S, np.float32)
    g[:11] = 5.0
    g[13:15] = 5.0
    g[[11, 12]] = 0.1  # bottom burner 0.141: done
    g[[15, 16]] = (0.31, 0.0)  # top burner 0.31: not
    g[[17, 18]] = 0.2  # light switch 0.283: done
    g[19] = 0.5  # slide cabinet: not
    g[[20, 21]] = 0.0  # hinge cabinet: done
    g[22] = -0.29  # microwave: done
    g[23:30] = 0.1  # kettle sqrt(0.07) = 0.265: done
    s = np.full(S, 0.0, np.float32)
    np.testing.assert_array_equal(low_reward("elementwise", 0.3, s, g), 5.0)
    np.testing.assert_array_equal(low_reward("elementwise", 0.3, g, g), 7.0)
    np.testing.assert_array_equal(low_reward("elementwise", 1.0, s, g), 7.0)
    np.testing.assert_array_equal(low_reward("elementwise", 0.1, s, g), 1.0)  # only the hinge
    # Batched and shifted: only differences matter.
    both = low_reward("elementwise", 0.3, np.stack([s, s]) + 2.0, np.stack([g, s]) + 2.0)
    np.testing.assert_allclose(both, [5.0, 7.0])
    with pytest.raises(ValueError, match=re.escape("['sparse', 'euclidean', 'elementwise']")):
        low_reward("dense", 0.3, s, g)


def test_segment_layout_and_no_bootstrap_across_segments():
    last, to_go = map(np.asarray, segment_layout(70, 30))  # 30 + 30 + 10
    np.testing.assert_array_equal(np.flatnonzero(last), [29, 59, 69])
    np.testing.assert_array_equal(to_go[[0, 1, 29, 30, 59, 60, 69]], [30, 29, 1, 30, 1, 10, 1])
    np.testing.assert_array_equal(to_go, np.concatenate([np.arange(30, 0, -1)] * 2 + [np.arange(10, 0, -1)]))
    np.testing.assert_array_equal(np.asarray(segment_layout(60, 30)[0]).nonzero()[0], [29, 59])
    np.testing.assert_array_equal(np.asarray(segment_layout(5, 30)[1]), [5, 4, 3, 2, 1])

    # GAE with the segment ends as dones, as update_low calls it: segment 1's advantages and returns do not
    # depend on anything in segment 2 (rewards or values), and its last step is r - V, nothing bootstrapped.
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(70, 3)).astype(np.float32)
    values = rng.normal(size=(71, 3)).astype(np.float32)
    dones = np.repeat(last[:, None], 3, axis=1)
    adv, ret = gae(rewards, values, dones, 0.995, 0.97)
    r2, v2 = rewards.copy(), values.copy()
    r2[30:] += 100.0
    v2[30:] -= 50.0
    adv2, ret2 = gae(r2, v2, dones, 0.995, 0.97)
    np.testing.assert_array_equal(adv[:30], adv2[:30])
    np.testing.assert_array_equal(ret[:30], ret2[:30])
    np.testing.assert_allclose(adv[29], rewards[29] - values[29], rtol=1e-6)
    np.testing.assert_allclose(adv[69], rewards[69] - values[69], rtol=1e-6)
    np.testing.assert_allclose(ret[29], rewards[29], rtol=1e-6)
    # Without the segment ends the same change does leak back into segment 1.
    adv3, _ = gae(rewards, values, np.zeros_like(dones), 0.995, 0.97)
    adv4, _ = gae(r2, v2, np.zeros_like(dones), 0.995, 0.97)
    assert np.abs(adv3[29] - adv4[29]).min() > 1.0


@pytest.mark.parametrize(
    "field, value, choices",
    [("variant", "ppo", ["npg", "dapg", "iril"]), ("finetune", "high", ["low", "both"]),
     ("low_reward", "dense", ["sparse", "euclidean", "elementwise"]),
     ("high_reward", "sparse", ["progress", "env"]), ("high_rollout", "greedy", ["sample", "mean"])],
)
def test_bad_choice_names_valid_ones(field, value, choices):
    with pytest.raises(ValueError, match=re.escape(f"{field} must be one of {choices}, got {value!r}")):
        RRFConfig(**{field: value})


def test_high_rollout_mean_needs_low_level_fine_tuning():
    assert RRFConfig(high_rollout="mean").high_rollout == "mean"
    with pytest.raises(ValueError, match='high_rollout="mean" needs finetune="low"'):
        RRFConfig(high_rollout="mean", finetune="both")


def test_bad_sizes_and_missing_goal(env):
    for field in ("num_rollouts", "num_steps", "high_period", "demo_batch_size"):
        with pytest.raises(ValueError, match=f"{field} must be >= 1"):
            RRFConfig(**{field: 0})
    with pytest.raises(ValueError, match="eps must be > 0"):
        RRFConfig(eps=0.0)
    with pytest.raises(ValueError, match=re.escape("iril_capacity (50) must be >= num_rollouts (100)")):
        RRFConfig(variant="iril", iril_capacity=50)
    RRFConfig(variant="npg", iril_capacity=50)  # only IRIL uses the buffer
    assert RRFConfig(num_steps=280, high_period=30).num_decisions == 10
    init, *_ = make_rrf(env, CONFIG)
    with pytest.raises(ValueError, match="no goal"):
        init(jax.random.PRNGKey(0), oracle_params(0))
    state = init(jax.random.PRNGKey(0), oracle_params(0), goal=GOAL_B)
    np.testing.assert_array_equal(state.goal.state, GOAL_B.state)
    # NPG-RPL drops relay data it is given (its iteration must not depend on it).
    data = make_relay_data(*toy_demos())
    assert init(jax.random.PRNGKey(0), oracle_params(0), data, GOAL_B).relay_data is None


def test_checkpointed_state_leaves_out_dapg_demos_and_restores_whole(env, tmp_path):
    # DAPG's relay data is the demos (never written to: checked above), so checkpoints leave it out and a resume
    # takes it from init; of IRIL's, the rollouts appended so far are kept, the demos and tables rebuilt.
    from experiments import common
    from experiments.training import restore_driver
    from rpl_jax.train import DriverState
    from rpl_jax.rrf_store import restored_state, stored_state

    data = make_relay_data(*toy_demos(), w_low=10, w_high=30)
    params = init_hierarchical(jax.random.PRNGKey(0), POLICY)
    for variant in ("npg", "dapg", "iril"):
        config = dataclasses.replace(CONFIG, variant=variant, iril_capacity=B, demo_batch_size=8)
        init, train_iteration, _ = make_rrf(env, config, GOAL_A)
        fresh = init(jax.random.PRNGKey(1), params, data)
        # NPG-RPL's state is stored whole (no relay data): its round trip needs no trained state (one compile less).
        jitted = jax.jit(train_iteration)
        trained = fresh if variant == "npg" else jitted(fresh, jax.random.PRNGKey(2))[0]
        if variant == "iril":
            iril_step, iril_fresh, iril_trained = jitted, fresh, trained
        slim = stored_state(trained, config)
        assert (slim.relay_data is None) == (variant in ("npg", "dapg"))
        back = restored_state(slim, fresh, config)
        chex.assert_trees_all_equal(back, trained)

        state = DriverState(rrf=trained, key=jax.random.PRNGKey(5))
        template = DriverState(rrf=fresh, key=jax.random.PRNGKey(0))
        new = common.Checkpointer(tmp_path / variant / "new")
        new.save(1, trained.params, common.policy_meta(trained.params),
                 train_state=state.replace(rrf=stored_state(trained, config)))
        old = common.Checkpointer(tmp_path / variant / "old")  # written before the demos were left out
        old.save(1, trained.params, common.policy_meta(trained.params), train_state=state)
        for ckpt in (new, old):
            step, got = restore_driver(ckpt, template, config)
            assert step == 1
            chex.assert_trees_all_equal(got.rrf, trained)
            np.testing.assert_array_equal(jax.random.key_data(got.key), jax.random.key_data(state.key))
            ckpt.close()
        if variant == "iril":  # the demos and the sampling tables are left out, the rollout slots kept
            assert slim.relay_data.states.shape[0] == config.iril_capacity and slim.relay_data.cum_low is None

    # What was written, read from orbax's tree metadata (file sizes are no test: the toy demos are a few kB, of the
    # order of orbax's own metadata, which varies from run to run).
    def stored(variant, kind):
        ckpt = common.Checkpointer(tmp_path / variant / kind)
        paths = ckpt.stored_paths()
        ckpt.close()
        assert paths, (variant, kind)
        return {tuple(k.strip("()").replace("'", "").replace(" ", "").split(",")) for k in paths}

    def relay(paths):
        return {p[p.index("relay_data") + 1] for p in paths if "relay_data" in p}

    assert relay(stored("dapg", "new")) == set() and {"states", "cum_low"} <= relay(stored("dapg", "old"))
    assert {"states", "actions", "lengths"} <= relay(stored("iril", "new"))
    assert not {"cum_low", "cum_high", "cum_full", "cum_pair"} & relay(stored("iril", "new"))
    assert {"cum_low", "cum_pair"} <= relay(stored("iril", "old"))

    # Goal-batched IRIL states [K, ...] (rpl_all) go through the same pair: two goals' states stacked, one trained
    # one iteration further (the single-goal program above: a vmapped iteration's state has the same layout).
    config = dataclasses.replace(CONFIG, variant="iril", iril_capacity=B, demo_batch_size=8)
    stack = lambda *trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    fresh = stack(iril_fresh, iril_fresh)
    trained = stack(iril_trained, iril_step(iril_trained, jax.random.PRNGKey(3))[0])
    assert int(trained.relay_data.num_rollouts[0]) > 0  # the ring holds rollouts, and the two goals' differ
    assert not np.array_equal(trained.relay_data.states[0], trained.relay_data.states[1])
    chex.assert_trees_all_equal(restored_state(stored_state(trained, config), fresh, config), trained)


@pytest.mark.parametrize("finetune", ["low", "both"])
def test_finetune_log_std_sets_the_exploration_noise_of_the_finetuned_levels(env, finetune):
    data = make_relay_data(*toy_demos(), w_low=10, w_high=30)
    params = init_hierarchical(jax.random.PRNGKey(0), POLICY)  # log-std -1 on both levels
    config = dataclasses.replace(CONFIG, finetune=finetune, finetune_log_std=-2.5,
                                 high_value=ValueConfig(hidden_sizes=(16,)))
    init, train_iteration, _ = make_rrf(env, config, GOAL_A)
    state = init(jax.random.PRNGKey(1), params, data)
    np.testing.assert_array_equal(state.params.low.net["log_std"], np.full(9, -2.5, np.float32))
    want_high = -2.5 if finetune == "both" else -1.0
    np.testing.assert_array_equal(state.params.high.net["log_std"], np.full(S, want_high, np.float32))
    assert jax.tree.structure(state.params) == jax.tree.structure(params)  # same treedef: scans carry it
    # Below the policy's floor it is floored, as every update does; None keeps the imitation policy's.
    floored = dataclasses.replace(config, finetune_log_std=-10.0)
    low = make_rrf(env, floored, GOAL_A).init(jax.random.PRNGKey(1), params)
    np.testing.assert_array_equal(low.params.low.net["log_std"], np.full(9, POLICY.min_log_std, np.float32))
    kept = make_rrf(env, CONFIG, GOAL_A).init(jax.random.PRNGKey(1), params)
    chex.assert_trees_all_equal(kept.params, params)
    new, _ = jax.jit(train_iteration)(state, jax.random.PRNGKey(2))
    assert np.all(np.abs(np.asarray(new.params.low.net["log_std"]) + 2.5) < 0.5)
