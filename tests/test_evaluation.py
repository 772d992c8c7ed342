"""The evaluation pieces that need no kitchen run: experiments.evaluation's MJX evaluator against
`rollout.evaluate` on the toy env of the same protocol (tests/test_rollout.py's), and the open-loop "act" that
the nearest-neighbour evaluation replays (rpl_jax.c_rollout.replay_act). The evaluations of real runs are
tests/test_experiments.py's."""

from __future__ import annotations

import jax
import numpy as np

from experiments import evaluation
from rpl_jax import c_rollout
from rpl_jax import kitchen_rules as KR
from rpl_jax.networks import PolicyConfig, init_hierarchical, init_policy


def test_make_evaluator_is_rollout_evaluate_for_both_policy_kinds():
    # The MJX evaluation of the drivers (`evaluation.make_evaluator`: metrics plus world 0's trajectory for the video)
    # on the toy env of the same protocol: its metrics are `rollout.evaluate`'s, for relay and flat policies.
    from test_rollout import ToyKitchen, toy_goal

    from rpl_jax import rollout

    env = ToyKitchen()
    goals = KR.stack_goals([toy_goal(np.full(9, 0.2)), toy_goal(np.full(9, -0.3))])
    key = jax.random.PRNGKey(4)
    for hierarchical in (True, False):
        small = PolicyConfig(hidden=(8,))
        params = (init_hierarchical if hierarchical else init_policy)(jax.random.PRNGKey(1), small)
        fn = evaluation.make_evaluator(env, 3, 12, 5, hierarchical)
        assert evaluation.make_evaluator(env, 3, 12, 5, hierarchical) is fn  # memoised: one program per shape
        metrics, states = fn(params, key, goals)
        want = jax.jit(lambda p, k, g: rollout.evaluate(env, p, k, g, 3, 12, hierarchical, high_period=5))(
            params, key, goals)
        assert metrics.keys() == want.keys()
        for k in want:
            np.testing.assert_allclose(metrics[k], want[k], atol=1e-6, err_msg=k)
        assert states.shape == (13, goals.state.shape[1])


def test_compares_member_evaluation_scores_as_the_drivers_evaluation_does():
    # compare's member-per-goal evaluation (`make_goal_eval`, over any method's rollout function) and rpl_all's
    # (`make_goal_evaluator`, over `rollout.evaluate`) score one relay policy per goal alike: the same worlds and keys
    # give the same success, step completion and FrankaKitchen-v1 task count (one scorer, `rollout.score_worlds`).
    from test_rollout import ToyKitchen, toy_goal

    from rpl_jax import rollout, train

    env = ToyKitchen()
    goals = KR.stack_goals([toy_goal(np.full(9, 0.2)), toy_goal(np.full(9, -0.3))])
    small = PolicyConfig(hidden=(8,))
    params = train.stack_trees([init_hierarchical(jax.random.PRNGKey(i), small) for i in (1, 2)])
    key = jax.random.PRNGKey(7)
    got = evaluation.make_goal_eval(
        lambda p, k, g: rollout.hierarchical_rollout(env, p, k, g, 12, 5, deterministic=True), 3)(params, goals, key)
    want = evaluation.make_goal_evaluator(env, 3, 12, 5)(params, goals, key)
    assert set(got) == set(want) == set(evaluation.GOAL_METRICS + evaluation.TASK_METRICS)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-6, err_msg=k)
    assert np.all(np.asarray(got["eval/success_tasks"]) >= np.asarray(got["eval/success"]))


def test_replay_act_steps_through_the_actions_then_zeros():
    actions = np.arange(6, dtype=np.float32).reshape(3, 2)
    states, subgoals = np.zeros((4, 30)), np.ones((4, 30))
    a, sg = c_rollout.replay_act(actions, states, None, 1, subgoals)
    np.testing.assert_array_equal(a, np.broadcast_to([2.0, 3.0], (4, 2)))
    assert sg is subgoals
    np.testing.assert_array_equal(c_rollout.replay_act(actions, states, None, 3, subgoals)[0], np.zeros((4, 2)))
