"""Rollouts and evaluation on a cheap toy 'kitchen' (MJX costs ~0.1 s a step on this CPU).

`ToyKitchen` has the KitchenEnv protocol (obs {"state", "goal"}, metrics success / step_completion /
invalid, done) on a 30-D point mass: action a [9] moves every state entry j by dt * clip(a, -1, 1)[j % 9],
so goals of the form c @ _P are reachable; an element is done when its entries are within eps of the
goal's, as in the kitchen. Worlds leaving |s| <= bound are frozen and marked invalid, like a diverged MJX
world. test_rrf.py imports it from here.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from rpl_jax import kitchen_rules as KR
from rpl_jax.networks import (
    PolicyConfig,
    hierarchical_act,
    init_hierarchical,
    init_policy,
    policy_apply,
)
from rpl_jax.rollout import evaluate, flat_rollout, hierarchical_rollout, score_worlds

S, A = 30, 9
_P = np.zeros((A, S), np.float32)
_P[np.arange(S) % A, np.arange(S)] = 1.0


@struct.dataclass
class ToyState:
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class ToyKitchen:
    """30-D point-mass stand-in for KitchenEnv (same reset/step/State protocol)."""

    def __init__(self, dt=0.1, eps=0.3, episode_length=10_000, noise=0.01, bound=np.inf):
        self.dt, self.eps, self.episode_length, self.noise, self.bound = dt, eps, episode_length, noise, bound
        self.proj = jnp.asarray(_P)

    def _metrics(self, pos, goal_state, elements):
        done_e = (KR.element_distances(pos, goal_state) < self.eps).astype(jnp.float32)
        completed = jnp.sum(done_e * elements)
        success = (completed >= jnp.maximum(elements.sum(), 1.0)).astype(jnp.float32)
        return success, {"success": success, "step_completion": completed,
                         **{name: done_e[i] for i, name in enumerate(KR.ELEMENT_METRICS)}}

    def reset(self, rng, goal):
        pos = self.noise * jax.random.normal(rng, (S,))
        reward, metrics = self._metrics(pos, goal.state, goal.elements)
        metrics["invalid"] = jnp.zeros((), jnp.float32)
        info = {"step": jnp.zeros((), jnp.int32), "goal_elements": goal.elements}
        return ToyState(obs={"state": pos, "goal": goal.state}, reward=reward, done=jnp.zeros(()),
                        metrics=metrics, info=info)

    def step(self, state, action):
        new = state.obs["state"] + self.dt * jnp.clip(action, -1.0, 1.0) @ self.proj
        ok = jnp.all(jnp.abs(new) <= self.bound)
        pos = jnp.where(ok, new, state.obs["state"])
        reward, metrics = self._metrics(pos, state.obs["goal"], state.info["goal_elements"])
        invalid = jnp.maximum(state.metrics["invalid"], 1.0 - ok.astype(jnp.float32))
        metrics["invalid"] = invalid
        step = state.info["step"] + 1
        done = jnp.maximum((step >= self.episode_length).astype(jnp.float32), invalid)
        return state.replace(obs={"state": pos, "goal": state.obs["goal"]}, reward=jnp.where(ok, reward, 0.0),
                             done=done, metrics=metrics, info=dict(state.info, step=step))


def toy_goal(c, elements=("slide cabinet", "microwave")) -> KR.Goal:
    """A reachable goal state c [9] @ _P and the element mask of `elements`."""
    mask = np.zeros(len(KR.ELEMENTS), np.float32)
    for e in elements:
        mask[KR.ELEMENTS.index(e)] = 1.0
    return KR.Goal(state=jnp.asarray(np.asarray(c, np.float32) @ _P), elements=jnp.asarray(mask))


# slide cabinet is entry 19 (action 1), microwave entry 22 (action 4).
GOAL_A = toy_goal([0, 0.6, 0, 0, -0.6, 0, 0, 0, 0])
GOAL_B = toy_goal([0.4, 0, 0, 0.5, 0, 0, 0, 0, -0.3], ("bottom burner", "kettle"))


def batch_goal(goal, b):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), goal)


def small_config(**kw):
    return PolicyConfig(hidden=(32, 32), **kw)


@pytest.fixture(scope="module")
def env():
    return ToyKitchen()


@pytest.fixture(scope="module")
def params():
    # log-std 0 at the high level: subgoals differ a lot from one resample to the next.
    return init_hierarchical(jax.random.PRNGKey(0), small_config())


T, H, B = 7, 3, 3


@pytest.fixture(scope="module")
def rollout_fn(env):
    fn = chex.assert_max_traces(
        lambda p, k, g, det: hierarchical_rollout(env, p, k, g, T, H, det), n=2)
    return jax.jit(fn, static_argnums=3)


def test_rollout_shapes_and_dtypes(rollout_fn, params):
    ro = rollout_fn(params, jax.random.PRNGKey(1), batch_goal(GOAL_A, B), False)
    chex.assert_shape([ro.states], (T + 1, B, S))
    chex.assert_shape([ro.actions], (T, B, A))
    chex.assert_shape([ro.subgoals], (T, B, S))
    chex.assert_shape([ro.goals], (B, S))
    chex.assert_shape([ro.high_steps], (T,))
    chex.assert_shape([ro.rewards, ro.dones, ro.valid, ro.success, ro.step_completion, ro.invalid,
                       ro.log_probs, ro.high_log_probs], (T, B))
    chex.assert_shape(ro.initial_completion, (B,))
    for leaf in jax.tree.leaves(ro):
        assert leaf.dtype == jnp.float32
    np.testing.assert_array_equal(ro.valid, 1.0)
    np.testing.assert_allclose(ro.states[1:] - ro.states[:-1],
                               0.1 * np.clip(np.asarray(ro.actions), -1, 1) @ _P, atol=1e-5)
    # Retracing only for the other static flag.
    rollout_fn(params, jax.random.PRNGKey(2), batch_goal(GOAL_B, B), False)


def test_subgoal_resample_schedule(rollout_fn, params):
    ro = rollout_fn(params, jax.random.PRNGKey(3), batch_goal(GOAL_A, B), False)
    np.testing.assert_array_equal(ro.high_steps, [1, 0, 0, 1, 0, 0, 1])
    sub = np.asarray(ro.subgoals)
    for t in range(T):
        if t % H:
            np.testing.assert_array_equal(sub[t], sub[t - 1])  # held between decisions
        elif t:
            assert np.abs(sub[t] - sub[t - 1]).min() > 0  # a fresh (stochastic) sample at each decision
    assert np.all(np.asarray(ro.high_log_probs)[np.asarray(ro.high_steps) == 0] == 0)
    # Deterministic: the subgoal is the high level's mean at the decision state.
    det = rollout_fn(params, jax.random.PRNGKey(3), batch_goal(GOAL_A, B), True)
    for t in (0, 3, 6):
        mean, _ = policy_apply(params.high, det.states[t], det.goals)
        np.testing.assert_allclose(det.subgoals[t], mean, atol=1e-6)
        low_mean, _ = policy_apply(params.low, det.states[t], det.subgoals[t])
        np.testing.assert_allclose(det.actions[t], low_mean, atol=1e-6)


def test_high_mean_rollout_samples_only_the_low_level(env, params):
    goal = batch_goal(GOAL_A, B)
    fn = jax.jit(lambda p, k, g: hierarchical_rollout(env, p, k, g, T, H, high_mean=True))
    ro = fn(params, jax.random.PRNGKey(3), goal)
    for t in (0, 3, 6):
        mean, _ = policy_apply(params.high, ro.states[t], ro.goals)
        np.testing.assert_allclose(ro.subgoals[t], mean, atol=1e-6)  # the high level's mean
        low_mean, _ = policy_apply(params.low, ro.states[t], ro.subgoals[t])
        assert np.abs(np.asarray(ro.actions[t] - low_mean)).min() > 0  # the low level still samples (log-std 0)
    other = fn(params, jax.random.PRNGKey(4), goal)
    assert not np.allclose(ro.actions, other.actions)


def test_scan_matches_python_loop_with_hierarchical_act(env, rollout_fn, params):
    key, goal = jax.random.PRNGKey(4), batch_goal(GOAL_B, B)
    ro = rollout_fn(params, key, goal, False)
    k_reset, k_steps = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, B), goal)
    act = jax.vmap(hierarchical_act, in_axes=(None, 0, 0, 0, None, 0, None))
    subgoal = jnp.zeros((B, S))
    for t, k in enumerate(jax.random.split(k_steps, T)):
        np.testing.assert_allclose(state.obs["state"], ro.states[t], atol=1e-5)
        action, subgoal = act(params, jax.random.split(k, B), state.obs["state"], goal.state, t, subgoal, H)
        np.testing.assert_allclose(action, ro.actions[t], atol=1e-5)
        np.testing.assert_allclose(subgoal, ro.subgoals[t], atol=1e-5)
        state = jax.vmap(env.step)(state, action)
    np.testing.assert_allclose(state.obs["state"], ro.states[T], atol=1e-5)


def test_same_key_same_rollout(rollout_fn, params):
    goal = batch_goal(GOAL_A, B)
    a = rollout_fn(params, jax.random.PRNGKey(5), goal, False)
    b = rollout_fn(params, jax.random.PRNGKey(5), goal, False)
    c = rollout_fn(params, jax.random.PRNGKey(6), goal, False)
    chex.assert_trees_all_equal(a, b)
    assert not np.allclose(a.actions, c.actions)
    # Worlds of one batch are independent draws.
    assert not np.allclose(a.actions[:, 0], a.actions[:, 1])


def test_flat_rollout(env):
    flat = init_policy(jax.random.PRNGKey(7), small_config())
    goal = batch_goal(GOAL_A, 2)
    ro = jax.jit(lambda k: flat_rollout(env, flat, k, goal, num_steps=5))(jax.random.PRNGKey(8))
    chex.assert_shape(ro.states, (6, 2, S))
    np.testing.assert_array_equal(ro.subgoals, np.broadcast_to(goal.state, (5, 2, S)))
    np.testing.assert_array_equal(ro.high_steps, 0.0)
    mean, log_std = policy_apply(flat, ro.states[:-1], ro.subgoals)
    z = (ro.actions - mean) / jnp.exp(log_std)
    logp = jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)
    np.testing.assert_allclose(ro.log_probs, logp, rtol=1e-5, atol=1e-4)


def test_valid_mask_after_done():
    # bound 0.15: worlds pushed by full actions leave it at step 2 and are frozen and masked from then on.
    env = ToyKitchen(noise=0.0, bound=0.15, episode_length=4)
    flat = init_policy(jax.random.PRNGKey(9), small_config(init_log_std=2.0))
    ro = jax.jit(lambda k: flat_rollout(env, flat, k, batch_goal(GOAL_A, 4), num_steps=6))(jax.random.PRNGKey(0))
    dones, valid, invalid = map(np.asarray, (ro.dones, ro.valid, ro.invalid))
    for w in range(4):
        first = np.flatnonzero(dones[:, w])[0]
        assert first <= 3  # the env's own time limit of 4 at the latest
        np.testing.assert_array_equal(valid[:, w], np.arange(6) <= first)
        bad = np.flatnonzero(invalid[:, w])
        if bad.size:  # the diverging step left the world where it was
            np.testing.assert_array_equal(ro.states[bad[0] + 1, w], ro.states[bad[0], w])
            np.testing.assert_array_equal(invalid[bad[0]:, w], 1.0)
    assert invalid.max() == 1.0


def test_evaluate_on_toy(env):
    # A goal at the start state is met by a near-zero policy; GOAL_A is 1.6 away and is not.
    start = toy_goal(np.zeros(9))
    goals = KR.stack_goals([start, GOAL_A, start])
    params = init_hierarchical(jax.random.PRNGKey(10), small_config())
    fn = jax.jit(chex.assert_max_traces(
        lambda p, k: evaluate(env, p, k, goals, num_rollouts=4, num_steps=6, high_period=3), n=1))
    m = fn(params, jax.random.PRNGKey(11))
    fn(params, jax.random.PRNGKey(12))
    for name in ("success", "success_ever", "step_completion", "step_completion_std", "invalid"):
        chex.assert_shape(m[f"eval/{name}"], (3,))
    np.testing.assert_allclose(m["eval/success"], [1.0, 0.0, 1.0])
    np.testing.assert_allclose(m["eval/step_completion"], [2.0, 0.0, 2.0])
    np.testing.assert_allclose(m["eval/mean_success"], 2 / 3, rtol=1e-6)
    assert m["eval/std_step_completion"] > 0.9  # completions 2, 0, 2 over the worlds
    # Same worlds as a deterministic rollout over the tiled goals, with the same key.
    goals2 = KR.stack_goals([GOAL_A, GOAL_B])
    m2 = jax.jit(lambda k: evaluate(env, params, k, goals2, num_rollouts=4, num_steps=6, high_period=3))(
        jax.random.PRNGKey(13))
    ro = hierarchical_rollout(env, params, jax.random.PRNGKey(13), jax.tree.map(
        lambda x: jnp.repeat(x, 4, axis=0), goals2), 6, 3, deterministic=True)
    np.testing.assert_allclose(m2["eval/step_completion"], ro.step_completion[-1].reshape(2, 4).mean(1))
    np.testing.assert_allclose(m2["eval/success_ever"], ro.success.max(0).reshape(2, 4).mean(1))
    # FrankaKitchen-v1's count from the same rollout's element flags (the toy env reports them as the kitchen does).
    reached = (ro.elements_done * ro.valid[..., None]).max(0) * ro.goal_elements
    np.testing.assert_allclose(m2["eval/tasks_completed"], reached.sum(-1).reshape(2, 4).mean(1))
    assert np.all(m2["eval/success_tasks"] >= m2["eval/success"])


def test_evaluate_flat_and_type_errors(env):
    flat = init_policy(jax.random.PRNGKey(14), small_config())
    goals = KR.stack_goals([GOAL_A, GOAL_B])
    m = evaluate(env, flat, jax.random.PRNGKey(0), goals, 2, num_steps=3, hierarchical=False)
    chex.assert_shape(m["eval/success"], (2,))
    with pytest.raises(ValueError, match="HierarchicalParams"):
        evaluate(env, flat, jax.random.PRNGKey(0), goals, 2, num_steps=3)


def test_score_worlds_counts_frankakitchen_tasks_once_reached():
    # FrankaKitchen-v1 (remove_task_when_completed=True) counts a task when first reached, whatever follows; our
    # "success" asks every goal element at its target at the end. World 0 reaches its two elements one after the
    # other and loses the first: 2 tasks, success_tasks 1, success 0. World 1 reaches one, then its episode ends
    # (invalid) before the other is reached on a step that does not count. World 2's non-goal element is ignored.
    t, b = 4, 3
    done = np.zeros((t, b, 7), np.float32)
    goal_el = np.zeros((b, 7), np.float32)
    goal_el[:, [3, 4]] = 1.0  # slide cabinet, hinge cabinet
    done[1, 0, 4] = 1.0
    done[2:, 0, 3] = 1.0
    done[:, 1, 3] = 1.0
    done[3, 1, 4] = 1.0  # after world 1's done: not counted
    done[:, 2, 0] = 1.0  # bottom burner: not in the goal
    completed = (done * goal_el[None]).sum(-1)
    success = (completed >= 2).astype(np.float32)
    dones = np.zeros((t, b), np.float32)
    dones[1:, 1] = 1.0
    m = score_worlds(jnp.asarray(success), KR.valid_mask(jnp.asarray(dones)), jnp.asarray(completed),
                     jnp.asarray(dones), 3, 1, elements_done=jnp.asarray(done), goal_elements=jnp.asarray(goal_el))
    np.testing.assert_array_equal(m["eval/tasks_completed"], [2.0, 1.0, 0.0])
    np.testing.assert_array_equal(m["eval/success_tasks"], [1.0, 0.0, 0.0])
    assert m["eval/success"][0] == 0.0  # world 0 ends with one goal element undone
    np.testing.assert_allclose(m["eval/mean_success_tasks"], 1 / 3, rtol=1e-6)
    # Without the element flags the keys are absent (a toy env reports none).
    assert "eval/success_tasks" not in score_worlds(jnp.asarray(success), jnp.ones((t, b)), jnp.asarray(completed),
                                                     jnp.asarray(dones), 3, 1)
