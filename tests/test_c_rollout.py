"""Tests of the C MuJoCo evaluation: its judgement on a scripted demo, its policy step, its scores' shapes."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax import goals as G
from rpl_jax import scripted as S
from rpl_jax.c_rollout import evaluate_c, policy_step
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.networks import PolicyConfig, hierarchical_act, init_hierarchical, init_policy

SEQ = G.SEQUENCES[15]  # top burner, bottom burner, light switch, slide cabinet


@pytest.fixture(scope="module")
def model():
    return KitchenEnv(KitchenConfig()).mj_model


def _replay(actions: np.ndarray):
    """An "act" that ignores the state and plays recorded actions open loop (for judging a known outcome)."""
    def act(params, states, goals, t, subgoals):
        a = actions[min(int(t), len(actions) - 1)]
        return np.broadcast_to(a, (states.shape[0], a.shape[-1])), subgoals
    return act


def test_a_completed_demo_is_judged_a_success(model):
    demo = S.run_sequence(model, SEQ, 0)
    assert demo.success
    # Noise-free replay of the demo's own actions reaches its four elements; the goal's state is arbitrary.
    goals = G.stack_goals([G.make_goal(SEQ), G.make_goal(SEQ).replace(state=jnp.zeros(30)), G.make_goal("kettle")])
    m = evaluate_c(_replay(demo.actions), None, model, goals, num_rollouts=1, num_steps=len(demo.actions),
                   robot_noise_ratio=0.0, object_noise_ratio=0.0)
    np.testing.assert_array_equal(m["eval/success"], [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(m["eval/step_completion"], [4.0, 4.0, 0.0])
    np.testing.assert_array_equal(m["eval/invalid"], 0.0)
    assert m["eval/mean_success"] == pytest.approx(2 / 3)
    # Cut short, before the last element: not a success, 3 elements.
    done_at = int(np.argmax(S.element_done(demo.qpos)[:, G.ELEMENTS.index(SEQ[-1])]))
    m = evaluate_c(_replay(demo.actions), None, model, goals, 1, num_steps=done_at - 1, robot_noise_ratio=0.0,
                   object_noise_ratio=0.0)
    np.testing.assert_array_equal(m["eval/step_completion"], [3.0, 3.0, 0.0])


def test_policy_step_matches_hierarchical_act():
    config = PolicyConfig(hidden=(16, 16))
    params = init_hierarchical(jax.random.PRNGKey(0), config)
    act = jax.jit(chex.assert_max_traces(policy_step(True, high_period=3), n=1))
    rng = np.random.default_rng(0)
    states, goals = rng.normal(size=(2, 4, 30)).astype(np.float32)
    sub = np.zeros_like(goals)
    ref_sub = jnp.zeros_like(goals)
    for t in range(5):
        a, sub = act(params, states, goals, np.int32(t), sub)
        ref_a, ref_sub = jax.vmap(lambda s, g, c: hierarchical_act(params, jax.random.PRNGKey(0), s, g, t, c, 3, True))(
            states, goals, ref_sub)
        np.testing.assert_allclose(a, ref_a, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sub, ref_sub, rtol=1e-5, atol=1e-6)
    # Other parameters of the same shapes reuse the compiled program (they are an argument, not constants).
    other = init_hierarchical(jax.random.PRNGKey(3), config)
    a2, _ = act(other, states, goals, np.int32(0), sub)
    assert not np.allclose(a2, act(params, states, goals, np.int32(0), sub)[0])
    flat = init_policy(jax.random.PRNGKey(1), config)
    a, g = jax.jit(policy_step(False))(flat, states, goals, np.int32(0), sub)
    chex.assert_shape(a, (4, 9))
    np.testing.assert_array_equal(g, goals)
    with pytest.raises(ValueError, match="needs HierarchicalParams"):
        policy_step(True)(flat, states, goals, np.int32(0), sub)
    with pytest.raises(ValueError, match="needs PolicyParams"):
        policy_step(False)(params, states, goals, np.int32(0), sub)


def test_evaluate_c_shapes_and_seeds(model):
    params = init_hierarchical(jax.random.PRNGKey(2), PolicyConfig(hidden=(16, 16)))
    act = jax.jit(policy_step(True))
    goals = G.stack_goals([G.make_goal(SEQ), G.make_goal(G.PAPER_GOAL_A)])
    a = evaluate_c(act, params, model, goals, num_rollouts=2, num_steps=4, seed=1)
    b = evaluate_c(act, params, model, goals, num_rollouts=2, num_steps=4, seed=1)
    for name in ("success", "success_ever", "step_completion", "step_completion_std", "invalid"):
        chex.assert_shape(a[f"eval/{name}"], (2,))
    chex.assert_trees_all_equal(a, b)  # the same seed, the same result


def test_a_diverging_world_is_frozen_and_marked_invalid(model):
    # World 0 gets a NaN action at step 2 (C MuJoCo would zero it and go on); the other world is untouched.
    def act(params, states, goals, t, subgoals):
        a = np.zeros((states.shape[0], 9), np.float32)
        if int(t) == 2:
            a[0] = np.nan
        return a, subgoals

    goals = G.stack_goals([G.make_goal(SEQ)])
    m = evaluate_c(act, None, model, goals, num_rollouts=2, num_steps=5)
    np.testing.assert_allclose(m["eval/invalid"], [0.5])
    assert m["eval/mean_invalid"] == pytest.approx(0.5)
