"""benchmarks.exploration_gap: its four ways of acting against the evaluation's policy step."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import exploration_gap as EG
from rpl_jax import c_rollout
from rpl_jax.networks import PolicyConfig, init_hierarchical


def _setup(b=5):
    config = PolicyConfig(hidden=(16, 16), obs_dim=30, goal_dim=30, act_dim=9)
    params = init_hierarchical(jax.random.PRNGKey(0), config)
    states = jax.random.normal(jax.random.PRNGKey(1), (b, 30))
    goals = jax.random.normal(jax.random.PRNGKey(2), (b, 30))
    return params, states, goals, jnp.zeros((b, 30))


def test_means_mode_is_the_evaluation_step_and_holds_the_subgoal():
    params, states, goals, sub0 = _setup()
    ref = c_rollout.policy_step(True, 30)
    means = EG.sampled_step(30, False, False)
    for t in (0, 7):
        a_ref, s_ref = ref(params, states, goals, jnp.int32(t), sub0)
        a, s = means((params, jax.random.PRNGKey(3)), states, goals, jnp.int32(t), sub0)
        np.testing.assert_allclose(a, a_ref, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(s, s_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(s, sub0)  # t = 7: between high steps the subgoal is held


def test_sampling_modes_draw_per_level_and_follow_the_key():
    params, states, goals, sub0 = _setup()
    t = jnp.int32(0)
    a_mean, s_mean = EG.sampled_step(30, False, False)((params, jax.random.PRNGKey(3)), states, goals, t, sub0)
    a_low, s_low = EG.sampled_step(30, False, True)((params, jax.random.PRNGKey(3)), states, goals, t, sub0)
    np.testing.assert_allclose(s_low, s_mean, rtol=1e-6, atol=1e-6)  # high mean: the same subgoal
    assert not np.allclose(a_low, a_mean)  # log-std 0: the low level's draw moves the action
    both = EG.sampled_step(30, True, True)
    a1, s1 = both((params, jax.random.PRNGKey(3)), states, goals, t, sub0)
    a2, s2 = both((params, jax.random.PRNGKey(3)), states, goals, t, sub0)
    a3, s3 = both((params, jax.random.PRNGKey(4)), states, goals, t, sub0)
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(s1, s_mean) and not np.allclose(s3, s1) and not np.allclose(a3, a1)
    assert EG.high_std(params, states) > 0
