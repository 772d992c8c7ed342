"""Tests of the one policy-gradient module (rpl_jax.pg) that RRF and every baseline train with: rewards, level
batches (segments and the semi-MDP), the level update and the metrics, on hand-made arrays (no env compile)."""

import ast
import dataclasses
import pathlib
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rollout import S

from rpl_jax import pg
from rpl_jax.networks import PolicyConfig, init_policy
from rpl_jax.pg import NPGConfig, ValueConfig, make_value
from rpl_jax.rollout import Rollout

EPISODE_KEYS = {"success", "success_ever", "step_completion", "env_return", "invalid", "episodes_done_early"}
NPG_KEYS = {"npg/kl", "npg/kl_mean", "npg/log_std", "npg/alpha", "npg/surr_improvement", "npg/grad_norm",
            "npg/cg_residual", "npg/cg_iters"}
VALUE_KEYS = {"value/loss_before", "value/loss_after", "value/rel_error_before", "value/rel_error_after"}
DEMO_KEYS = {"npg/dapg_lambda", "npg/demo_log_prob"}


def _hand_rollout():
    """T = 3, B = 2 Rollout with known states, completions and env rewards."""
    states = np.zeros((4, 2, S), np.float32)
    states[1:, 0, 0] = [0.1, 0.2, 1.0]  # world 0 moves away along entry 0
    goals = np.zeros((2, S), np.float32)
    z = np.zeros((3, 2), np.float32)
    return Rollout(
        states=jnp.asarray(states), goals=jnp.asarray(goals), actions=jnp.zeros((3, 2, 9)),
        subgoals=jnp.zeros((3, 2, S)), high_steps=jnp.zeros(3), rewards=jnp.asarray([[0, 1], [1, 1], [0, 0.5]]),
        dones=jnp.asarray(z), valid=jnp.ones((3, 2)), success=jnp.asarray(z),
        step_completion=jnp.asarray([[1, 0], [2, 0], [1, 3]], jnp.float32), invalid=jnp.asarray(z),
        initial_completion=jnp.asarray([0.0, 1.0]), log_probs=jnp.asarray(z), high_log_probs=jnp.asarray(z))


def _random_rollout(t_len=5, b=3, seed=0):
    """T x B Rollout of random states, actions and subgoals (S = 30, A = 9)."""
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(np.float32))  # noqa: E731
    z = jnp.zeros((t_len, b), jnp.float32)
    return Rollout(states=f(t_len + 1, b, S), goals=f(b, S), actions=f(t_len, b, 9), subgoals=f(t_len, b, S),
                   high_steps=jnp.zeros(t_len), rewards=f(t_len, b), dones=z, valid=jnp.ones((t_len, b)), success=z,
                   step_completion=z, invalid=z, initial_completion=jnp.zeros(b), log_probs=z, high_log_probs=z)


# ----------------------------------------------------------------------------------------------------------
# Rewards


def test_goal_reward_hand_computed():
    ro = _hand_rollout()
    np.testing.assert_allclose(pg.goal_reward("progress", 0.3, ro), [[1, -1], [1, 0], [-1, 3]])
    np.testing.assert_allclose(pg.progress_reward(ro), [[1, -1], [1, 0], [-1, 3]])
    np.testing.assert_allclose(pg.goal_reward("env", 0.3, ro), ro.rewards)
    np.testing.assert_allclose(pg.goal_reward("euclidean", 0.3, ro), [[-0.1, 0], [-0.2, 0], [-1.0, 0]], rtol=1e-6)
    np.testing.assert_allclose(pg.goal_reward("sparse", 0.3, ro), [[1, 1], [1, 1], [0, 1]])
    np.testing.assert_allclose(pg.goal_reward("elementwise", 0.3, ro), 7.0)  # entry 0 is the arm: not counted
    with pytest.raises(ValueError, match=re.escape("reward must be one of ['sparse', 'euclidean', 'elementwise', "
                                                   "'progress', 'env'], got 'dense'")):
        pg.goal_reward("dense", 0.3, ro)
    m = pg.episode_metrics(ro, "x")
    assert set(m) == {f"x/{k}" for k in EPISODE_KEYS}
    np.testing.assert_allclose(m["x/step_completion"], 2.0)
    np.testing.assert_allclose(m["x/env_return"], (1 + 2.5) / 2)


# ----------------------------------------------------------------------------------------------------------
# Level batches


def test_semi_mdp_rewards_hand_computed():
    # T = 5, H = 2: decisions at 0, 2, 4; the last one has a single step.
    rewards = jnp.asarray([[1.0], [2.0], [3.0], [4.0], [5.0]])
    dones = jnp.asarray([[0.0], [0.0], [1.0], [1.0], [1.0]])
    valid = jnp.asarray([[1.0], [1.0], [1.0], [0.0], [0.0]])
    r, d, v, starts = pg.semi_mdp_rewards(rewards, dones, valid, 2, 0.5)
    np.testing.assert_array_equal(starts, [0, 2, 4])
    np.testing.assert_allclose(r[:, 0], [1 + 0.5 * 2, 3 + 0.5 * 4, 5])
    np.testing.assert_array_equal(d[:, 0], [0, 1, 1])
    np.testing.assert_array_equal(v[:, 0], [1, 1, 0])
    np.testing.assert_array_equal(pg.decision_starts(5, 2), [0, 2, 4])
    np.testing.assert_array_equal(pg.decision_starts(6, 2), [0, 2, 4])


def test_segment_batch_layout_and_the_flat_case():
    ro = _random_rollout(t_len=7)
    ro = ro.replace(dones=ro.dones.at[3, 1].set(1.0))
    rewards = jnp.arange(21, dtype=jnp.float32).reshape(7, 3)
    batch = pg.segment_batch(ro, ro.subgoals, rewards, 3)  # segments 3 + 3 + 1
    np.testing.assert_array_equal(batch.obs, np.concatenate([ro.states[:-1], ro.subgoals], axis=-1))
    np.testing.assert_array_equal(batch.actions, ro.actions)
    np.testing.assert_array_equal(batch.rewards, rewards)
    np.testing.assert_array_equal(batch.valid, ro.valid)
    want_dones = np.zeros((7, 3), np.float32)
    want_dones[[2, 5, 6]] = 1.0
    want_dones[3, 1] = 1.0  # the env's own done
    np.testing.assert_array_equal(batch.dones, want_dones)
    np.testing.assert_array_equal(batch.to_go[:, 0], [3, 2, 1, 3, 2, 1, 1])
    # H = T: one episode of T steps (a flat policy): terminal at its end only, time to go T - t.
    flat = pg.segment_batch(ro, ro.subgoals, rewards, 7)
    np.testing.assert_array_equal(flat.dones[:, 0], [0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(flat.to_go[:, 2], 7 - np.arange(7))


def test_decision_batch_hand_computed():
    ro = _random_rollout(t_len=5)
    goal = jnp.arange(S, dtype=jnp.float32)
    rewards = jnp.ones((5, 3), jnp.float32)
    batch = pg.decision_batch(ro, goal, rewards, 2, 0.5)  # decisions at 0, 2, 4
    chex.assert_shape([batch.rewards, batch.dones, batch.to_go, batch.valid], (3, 3))
    np.testing.assert_array_equal(batch.obs[:, :, :S], ro.states[np.array([0, 2, 4])])
    np.testing.assert_array_equal(batch.obs[:, :, S:], np.broadcast_to(goal, (3, 3, S)))
    np.testing.assert_array_equal(batch.actions, ro.subgoals[np.array([0, 2, 4])])
    np.testing.assert_allclose(batch.rewards[:, 0], [1.5, 1.5, 1.0])
    np.testing.assert_array_equal(batch.dones[:, 0], [0, 0, 1])
    np.testing.assert_array_equal(batch.to_go[:, 0], [5, 3, 1])


# ----------------------------------------------------------------------------------------------------------
# The level update

POLICY = PolicyConfig(hidden=(16,), init_log_std=-1.0)
NPG = NPGConfig(delta=0.05)


@pytest.fixture(scope="module")
def level():
    params = init_policy(jax.random.PRNGKey(0), POLICY)
    value_fns = make_value(ValueConfig(hidden_sizes=(8,), time_scale=5.0))
    value_state = value_fns.init(jax.random.PRNGKey(1), POLICY.obs_dim + POLICY.goal_dim)
    ro = _random_rollout(t_len=5, b=4, seed=1)
    batch = pg.segment_batch(ro, ro.subgoals, ro.rewards, 5)

    def update(npg_config, batch, gamma=None, demos=None):
        fn = jax.jit(pg.level_update, static_argnums=(0, 1, 7))
        return fn(npg_config, value_fns, params, value_state, batch, jax.random.PRNGKey(2), jnp.int32(0), gamma,
                  demos)

    return params, value_state, batch, update


def test_level_update_steps_the_policy_and_refits_the_value(level):
    params, value_state, batch, update = level
    new, new_value, metrics = update(NPG, batch)
    assert set(metrics) == NPG_KEYS | VALUE_KEYS
    assert all(np.isfinite(v) and v.shape == () for v in metrics.values())
    np.testing.assert_allclose(metrics["npg/kl"], NPG.delta / 2, rtol=0.5)
    assert not np.allclose(new.net["hidden_0"]["kernel"], params.net["hidden_0"]["kernel"])
    chex.assert_trees_all_equal(new.normalizer, params.normalizer)
    assert metrics["value/loss_after"] < metrics["value/loss_before"]
    chex.assert_trees_all_equal_shapes_and_dtypes(new_value, value_state)
    # gamma given: the config's gamma is ignored (the semi-MDP high level passes gamma^H).
    other = update(dataclasses.replace(NPG, gamma=0.5), batch)
    chex.assert_trees_all_equal(update(NPG, batch, gamma=0.5), other)
    assert not np.allclose(other[0].net["mean"]["kernel"], new.net["mean"]["kernel"])
    # The log-std floor of every update.
    low = params.replace(net={**params.net, "log_std": jnp.full((9,), POLICY.min_log_std)})
    fn = jax.jit(pg.level_update, static_argnums=(0, 1))
    big = dataclasses.replace(NPG, delta=10.0)
    stepped, *_ = fn(big, make_value(ValueConfig(hidden_sizes=(8,))), low, value_state, batch, jax.random.PRNGKey(2),
                     jnp.int32(0))
    assert np.all(np.asarray(stepped.net["log_std"]) >= POLICY.min_log_std)


def test_level_update_ignores_what_follows_a_terminal_invalid_step(level):
    """Nothing after a terminal step that is masked out enters the update: no bootstrap past the done, the policy
    gradient, its whitening and the value fit all use the mask."""
    _, _, batch, update = level
    dones = batch.dones.at[2, 1].set(1.0)
    valid = batch.valid.at[3:, 1].set(0.0)
    cut = batch.replace(dones=dones, valid=valid)
    noise = jax.random.normal(jax.random.PRNGKey(9), batch.obs[3:, 1].shape) * 5.0
    changed = cut.replace(obs=cut.obs.at[3:, 1].add(noise), rewards=cut.rewards.at[3:, 1].add(100.0),
                          actions=cut.actions.at[3:, 1].add(3.0))
    chex.assert_trees_all_close(update(NPG, changed), update(NPG, cut), rtol=1e-5, atol=1e-6)


def test_level_update_with_demos_adds_the_dapg_term(level):
    params, _, batch, update = level
    rng = np.random.default_rng(3)
    demos = {"obs": jnp.asarray(rng.normal(size=(8, 2 * S)).astype(np.float32)),
             "actions": jnp.asarray(rng.normal(size=(8, 9)).astype(np.float32))}
    big = dataclasses.replace(NPG, dapg_lambda0=1.0)
    new, _, metrics = update(big, batch, demos=demos)
    assert set(metrics) == NPG_KEYS | VALUE_KEYS | DEMO_KEYS
    np.testing.assert_allclose(metrics["npg/dapg_lambda"], 1.0)
    plain, _, _ = update(big, batch)
    assert not np.allclose(new.net["mean"]["kernel"], plain.net["mean"]["kernel"])


def test_demo_batch_concatenates_state_and_goal():
    from rpl_jax.relabel import RelayBatch

    z = jnp.zeros((4,), jnp.int32)
    rb = RelayBatch(state=jnp.ones((4, S)), goal=jnp.full((4, S), 2.0), target=jnp.full((4, 9), 3.0), n=z, t=z, w=z)
    d = pg.demo_batch(rb)
    np.testing.assert_array_equal(d["obs"], np.concatenate([np.ones((4, S)), np.full((4, S), 2.0)], axis=-1))
    np.testing.assert_array_equal(d["actions"], rb.target)


# ----------------------------------------------------------------------------------------------------------
# Metrics and the module boundary


def test_metrics_hand_computed():
    rewards = jnp.asarray([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    valid = jnp.asarray([[1.0, 1.0], [1.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(pg.mean_reward(rewards, valid), (1 + 2 + 3 + 4 + 5 + 7) / 6)
    np.testing.assert_allclose(pg.mean_return(rewards, valid), ((1 + 3 + 5 + 7) + (2 + 4)) / 2)
    last = pg.segment_layout(4, 2).last  # segment ends at 1 and 3: world 0 has 2 valid segments, world 1 one
    np.testing.assert_allclose(pg.mean_segment_return(rewards, valid, last), 22 / 3)
    np.testing.assert_allclose(pg.mean_reward(rewards, jnp.zeros_like(valid)), 0.0)
    renamed = pg.high_level_metrics({"npg/kl": 1, "value/loss_after": 2, "rrf/x": 3, "x/npg/": 4})
    assert renamed == {"npg_high/kl": 1, "value_high/loss_after": 2, "rrf/x": 3, "x/npg/": 4}


def test_rollout_key_is_the_first_of_any_split():
    key = jax.random.PRNGKey(3)
    for n in (2, 3, 5):
        np.testing.assert_array_equal(pg.rollout_key(key), jax.random.split(key, n)[0])


def test_no_private_names_cross_the_fine_tuning_modules():
    """rrf, pg and the baselines use each other's (and rollout's) public names only."""
    root = pathlib.Path(__file__).resolve().parent.parent / "rpl_jax"
    files = [root / "rrf.py", root / "pg.py", *sorted((root / "baselines").glob("*.py"))]
    assert len(files) >= 7
    for path in files:
        tree = ast.parse(path.read_text())
        modules = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, (path.name, node.module, private)
                modules |= {a.asname or a.name for a in node.names}
            elif isinstance(node, ast.Import):
                modules |= {a.asname or a.name.split(".")[0] for a in node.names}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                raise AssertionError(f"{path.name}: {node.value.id}.{node.attr}")
