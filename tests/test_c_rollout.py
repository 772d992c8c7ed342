"""Tests of the C MuJoCo evaluation (its judgement on a scripted demo, its policy step, its scores' shapes) and of
the C MuJoCo training rollout (`hierarchical_rollout_c`: the Rollout that RRF's update takes)."""

import functools
import weakref

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax import kitchen_rules as KR
from rpl_jax import scripted as S
from rpl_jax.c_rollout import CWorlds, evaluate_c, hierarchical_rollout_c, policy_step, sample_step, scorer
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.networks import PolicyConfig, gaussian_log_prob, hierarchical_act, init_hierarchical, init_policy, \
    policy_apply
from rpl_jax.rrf import RRFConfig, make_rrf

SEQ = KR.SEQUENCES[15]  # top burner, bottom burner, light switch, slide cabinet


@pytest.fixture(scope="module")
def kitchen():
    return KitchenEnv(KitchenConfig())


@functools.lru_cache(maxsize=8)
def _score(env):
    """The env's jitted scorer, compiled once per env as a driver keeps it (`experiments.evaluation.c_scorer`)."""
    return jax.jit(scorer(env))


def _replay(actions: np.ndarray):
    """An "act" that ignores the state and plays recorded actions open loop (for judging a known outcome)."""
    def act(params, states, goals, t, subgoals):
        a = actions[min(int(t), len(actions) - 1)]
        return np.broadcast_to(a, (states.shape[0], a.shape[-1])), subgoals
    return act


def test_a_completed_demo_is_judged_a_success(kitchen):
    demo = S.run_sequence(kitchen.mj_model, SEQ, 0)
    assert demo.success
    # Noise-free replay of the demo's own actions reaches its four elements; the goal's state is arbitrary.
    goals = KR.stack_goals([KR.make_goal(SEQ), KR.make_goal(SEQ).replace(state=jnp.zeros(30)), KR.make_goal("kettle")])
    m = evaluate_c(_replay(demo.actions), None, kitchen, goals, num_rollouts=1, num_steps=len(demo.actions),
                   robot_noise_ratio=0.0, object_noise_ratio=0.0, score=_score(kitchen))
    np.testing.assert_array_equal(m["eval/success"], [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(m["eval/step_completion"], [4.0, 4.0, 0.0])
    np.testing.assert_array_equal(m["eval/invalid"], 0.0)
    assert m["eval/mean_success"] == pytest.approx(2 / 3)
    # Cut short, before the last element: not a success, 3 elements.
    done_at = int(np.argmax(S.element_done(demo.qpos)[:, KR.ELEMENTS.index(SEQ[-1])]))
    m = evaluate_c(_replay(demo.actions), None, kitchen, goals, 1, num_steps=done_at - 1, robot_noise_ratio=0.0,
                   object_noise_ratio=0.0, score=_score(kitchen))
    np.testing.assert_array_equal(m["eval/step_completion"], [3.0, 3.0, 0.0])
    # The judge is the env's own reward_and_metrics: with its threshold at ~0 nothing counts as done.
    strict = KitchenEnv(KitchenConfig(eps=1e-9))
    m = evaluate_c(_replay(demo.actions), None, strict, goals, 1, num_steps=len(demo.actions),
                   robot_noise_ratio=0.0, object_noise_ratio=0.0, score=_score(strict))
    np.testing.assert_array_equal(m["eval/step_completion"], [0.0, 0.0, 0.0])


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


def test_evaluate_c_shapes_and_seeds(kitchen):
    params = init_hierarchical(jax.random.PRNGKey(2), PolicyConfig(hidden=(16, 16)))
    act = jax.jit(policy_step(True))
    goals = KR.stack_goals([KR.make_goal(SEQ), KR.make_goal(KR.PAPER_GOAL_A)])
    a = evaluate_c(act, params, kitchen, goals, num_rollouts=2, num_steps=4, seed=1, score=_score(kitchen))
    b = evaluate_c(act, params, kitchen, goals, num_rollouts=2, num_steps=4, seed=1, score=_score(kitchen))
    for name in ("success", "success_ever", "step_completion", "step_completion_std", "invalid", "tasks_completed",
                 "success_tasks"):
        chex.assert_shape(a[f"eval/{name}"], (2,))
    chex.assert_trees_all_equal(a, b)  # the same seed, the same result
    # FrankaKitchen-v1's count never falls below the count at the end (a task reached stays counted).
    assert np.all(a["eval/tasks_completed"] >= a["eval/step_completion"] - 1e-6)
    assert np.all(a["eval/success_tasks"] >= a["eval/success"])


def test_reference_worlds_run_in_groups_with_the_same_result(kitchen, monkeypatch):
    # FrankaKitchen-v1 worlds run c_rollout.REFERENCE_WORLDS at a time (each env holds its own model): world i keeps
    # its seed in any group, so groups of 4 give what all 6 worlds at once give, one group in memory at a time.
    from rpl_jax import c_rollout

    params = init_hierarchical(jax.random.PRNGKey(2), PolicyConfig(hidden=(16, 16)))
    act = jax.jit(policy_step(True))
    goals = KR.stack_goals([KR.make_goal(SEQ), KR.make_goal(KR.PAPER_GOAL_A)])
    run = functools.partial(evaluate_c, act, params, kitchen, goals, num_rollouts=3, num_steps=4, seed=1,
                            score=_score(kitchen), reference=True, first_states=True, reset_noise=0.1)
    seeds, sizes, alive = [], [], []
    reset, init = c_rollout.CWorlds.reset, c_rollout.CWorlds.__init__
    made = weakref.WeakSet()

    def recording_init(self, *args, **kwargs):
        alive.append(len(made))  # earlier groups whose envs still exist as this one's are made
        made.add(self)
        init(self, *args, **kwargs)

    def recording_reset(self, world_seeds):
        seeds.extend(world_seeds)
        sizes.append(len(world_seeds))
        return reset(self, world_seeds)

    monkeypatch.setattr(c_rollout.CWorlds, "reset", recording_reset)
    monkeypatch.setattr(c_rollout.CWorlds, "__init__", recording_init)
    whole = run()
    monkeypatch.setattr(c_rollout, "REFERENCE_WORLDS", 4)
    grouped = run()
    assert sizes == [6, 4, 2] and seeds[:6] == seeds[6:]  # two groups, each world with its own seed as before
    assert alive == [0, 0, 0]  # a group's FrankaKitchen-v1 envs (~57 MB each) are freed before the next is made
    chex.assert_trees_all_close(whole, grouped, atol=1e-6)


def test_a_diverging_world_is_frozen_and_marked_invalid(kitchen):
    # World 0 gets a NaN action at step 2 (C MuJoCo would zero it and go on); the other world is untouched.
    def act(params, states, goals, t, subgoals):
        a = np.zeros((states.shape[0], 9), np.float32)
        if int(t) == 2:
            a[0] = np.nan
        return a, subgoals

    goals = KR.stack_goals([KR.make_goal(SEQ)])
    m = evaluate_c(act, None, kitchen, goals, num_rollouts=2, num_steps=5, score=_score(kitchen))
    np.testing.assert_allclose(m["eval/invalid"], [0.5])
    assert m["eval/mean_invalid"] == pytest.approx(0.5)


def _c_rollout(env, params, key, num_worlds=3, num_steps=7, high_period=3, num_threads=2, act_of=None):
    worlds = CWorlds(env.mj_model, num_worlds, num_threads=num_threads)
    goals = KR.stack_goals([KR.make_goal(KR.PAPER_GOAL_A)] * num_worlds)
    sample = jax.jit(sample_step(high_period, act_of))
    return hierarchical_rollout_c(env, worlds, sample, params, key, goals, num_steps, high_period, score=_score(env))


def test_worlds_close_stops_the_threads_and_keeps_stepping():
    env = KitchenEnv(KitchenConfig(episode_length=3))
    actions = np.random.default_rng(0).uniform(-1, 1, (2, 4, KR.ACTION_SIZE))
    with CWorlds(env.mj_model, 4, num_threads=2) as closed:
        closed.reset([1, 2, 3, 4])
        closed.step(actions[0])
    assert closed._pool is None
    open_ = CWorlds(env.mj_model, 4, num_threads=2)
    open_.reset([1, 2, 3, 4])
    open_.step(actions[0])
    for a, b in zip(closed.step(actions[1]), open_.step(actions[1]), strict=True):
        np.testing.assert_array_equal(a, b)
    open_.close()


def test_c_training_rollout_is_a_consistent_rollout():
    env = KitchenEnv(KitchenConfig(episode_length=7))
    params = init_hierarchical(jax.random.PRNGKey(4), PolicyConfig(hidden=(16, 16)))
    ro = _c_rollout(env, params, jax.random.PRNGKey(5))
    t, b = 7, 3
    chex.assert_shape([ro.states], (t + 1, b, 30))
    chex.assert_shape([ro.actions], (t, b, 9))
    chex.assert_shape([ro.subgoals], (t, b, 30))
    chex.assert_shape([ro.rewards, ro.dones, ro.valid, ro.success, ro.step_completion, ro.invalid, ro.log_probs,
                       ro.high_log_probs], (t, b))
    np.testing.assert_array_equal(ro.high_steps, [1, 0, 0, 1, 0, 0, 1])
    # The subgoal is held between high steps; the log-probabilities are those of the recorded samples.
    np.testing.assert_array_equal(ro.subgoals[1], ro.subgoals[0])
    assert not np.allclose(ro.subgoals[3], ro.subgoals[0])
    low = jax.vmap(jax.vmap(lambda s, g, a: gaussian_log_prob(*policy_apply(params.low, s, g), a)))
    np.testing.assert_allclose(ro.log_probs, low(ro.states[:-1], ro.subgoals, ro.actions), rtol=1e-4, atol=1e-4)
    high = jax.vmap(jax.vmap(lambda s, g, x: gaussian_log_prob(*policy_apply(params.high, s, g), x),
                             in_axes=(0, 0, 0)))
    goal_b = jnp.broadcast_to(ro.goals, (t, b, 30))
    expected_high = high(ro.states[:-1], goal_b, ro.subgoals) * ro.high_steps[:, None]
    np.testing.assert_allclose(ro.high_log_probs, expected_high, rtol=1e-4, atol=1e-4)
    # The robot moved (states are observations of real physics), nothing diverged, done at the episode's end.
    assert np.abs(np.asarray(ro.states[-1, :, :9] - ro.states[0, :, :9])).max() > 1e-3
    np.testing.assert_array_equal(ro.invalid, 0.0)
    np.testing.assert_array_equal(ro.dones[:-1], 0.0)
    np.testing.assert_array_equal(ro.dones[-1], 1.0)
    np.testing.assert_array_equal(ro.valid, 1.0)
    np.testing.assert_array_equal(ro.initial_completion, 0.0)  # the reference start has no element done
    np.testing.assert_array_equal(ro.rewards, ro.success)  # the env's sparse reward
    # Same key: the same rollout, whatever the thread count; another key: other samples.
    again = _c_rollout(env, params, jax.random.PRNGKey(5), num_threads=1)
    chex.assert_trees_all_equal(ro, again)
    other = _c_rollout(env, params, jax.random.PRNGKey(6))
    assert not np.allclose(other.actions, ro.actions)


def test_rrf_update_trains_on_a_c_rollout():
    env = KitchenEnv(KitchenConfig(episode_length=6))
    params = init_hierarchical(jax.random.PRNGKey(4), PolicyConfig(hidden=(16, 16)))
    config = RRFConfig(variant="npg", num_rollouts=3, num_steps=6, high_period=3, low_reward="euclidean")
    init, _, update = make_rrf(env, config, KR.make_goal(KR.PAPER_GOAL_A))
    state = init(jax.random.PRNGKey(0), params)
    ro = _c_rollout(env, params, jax.random.PRNGKey(7), num_steps=6)
    new, metrics = jax.jit(update)(state, ro, jax.random.PRNGKey(8))
    assert int(new.iteration) == 1 and float(metrics["npg/kl"]) > 0.0
    assert np.isfinite(float(metrics["rrf/low_return"])) and float(metrics["rrf/low_return"]) < 0.0
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new.params.low, state.params.low)
    assert max(jax.tree.leaves(moved)) > 0.0
    chex.assert_trees_all_equal(new.params.high, state.params.high)  # finetune="low"


def test_c_training_rollout_marks_a_diverging_world(monkeypatch):
    env = KitchenEnv(KitchenConfig(episode_length=5))
    params = init_hierarchical(jax.random.PRNGKey(4), PolicyConfig(hidden=(16, 16)))
    worlds = CWorlds(env.mj_model, 2, num_threads=1)
    step = worlds.step
    calls = []

    def bad_step(actions):  # world 1's third action is NaN
        actions = np.array(actions)
        if len(calls) == 2:
            actions[1] = np.nan
        calls.append(1)
        return step(actions)

    monkeypatch.setattr(worlds, "step", bad_step)
    goals = KR.stack_goals([KR.make_goal(KR.PAPER_GOAL_A)] * 2)
    ro = hierarchical_rollout_c(env, worlds, jax.jit(sample_step(3)), params, jax.random.PRNGKey(0), goals, 5, 3,
                                score=_score(env))
    np.testing.assert_array_equal(ro.invalid[:, 1], [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(ro.invalid[:, 0], 0)
    np.testing.assert_array_equal(ro.valid[:, 1], [1, 1, 1, 0, 0])  # up to and including the first done
    np.testing.assert_array_equal(ro.states[3:, 1], np.broadcast_to(ro.states[2, 1], (3, 30)))  # frozen


def test_c_rollouts_of_the_baselines_policies_feed_their_updates():
    # Flat (GCBC + NPG) and HIRO (relative goals) policies stepped by C MuJoCo through `sample_step(act_of=...)`:
    # the Rollout records what each policy saw and sampled, and the baselines' updates train on it.
    from rpl_jax import baselines as BL
    from rpl_jax.c_rollout import mean_step

    env = KitchenEnv(KitchenConfig(episode_length=6))
    config = PolicyConfig(hidden=(16, 16))
    goal = KR.make_goal(KR.PAPER_GOAL_A)
    flat = init_policy(jax.random.PRNGKey(1), config)
    ro = _c_rollout(env, flat, jax.random.PRNGKey(2), num_steps=6, high_period=0,
                    act_of=lambda p: BL.act_fn("flat", p))
    np.testing.assert_array_equal(ro.high_steps, 0.0)
    np.testing.assert_array_equal(ro.subgoals, jnp.broadcast_to(ro.goals, ro.subgoals.shape))  # the goal itself
    logp = jax.vmap(jax.vmap(lambda s, g, a: gaussian_log_prob(*policy_apply(flat, s, g), a)))
    np.testing.assert_allclose(ro.log_probs, logp(ro.states[:-1], ro.subgoals, ro.actions), rtol=1e-4, atol=1e-4)
    init, _, update = BL.make_flat_finetune(env, BL.FlatConfig(variant="npg", num_rollouts=3, num_steps=6), goal)
    state = init(jax.random.PRNGKey(0), flat)
    new, metrics = jax.jit(update)(state, ro, jax.random.PRNGKey(3))
    assert int(new.iteration) == 1 and float(metrics["npg/kl"]) > 0.0

    hiro = init_hierarchical(jax.random.PRNGKey(4), config)
    ro = _c_rollout(env, hiro, jax.random.PRNGKey(5), num_steps=6, high_period=3,
                    act_of=lambda p: BL.act_fn("relative", p, 3))
    np.testing.assert_array_equal(ro.high_steps, [1, 0, 0, 1, 0, 0])
    # The carried subgoal is the segment's absolute target s_tj + g_tj; the low level saw target - s_t.
    np.testing.assert_array_equal(ro.subgoals[1], ro.subgoals[0])
    low = jax.vmap(jax.vmap(lambda s, g, a: gaussian_log_prob(*policy_apply(hiro.low, s, g), a)))
    np.testing.assert_allclose(ro.log_probs, low(ro.states[:-1], BL.low_goals(ro, True), ro.actions), rtol=1e-4,
                               atol=1e-4)
    init, _, update = BL.make_hrl(env, BL.HRLConfig(num_rollouts=3, num_steps=6, high_period=3), goal)
    state = init(jax.random.PRNGKey(0), hiro)
    new, metrics = jax.jit(update)(state, ro, jax.random.PRNGKey(6))
    assert int(new.iteration) == 1 and float(metrics["npg_high/kl"]) > 0.0
    # HIRO's evaluation step (policy means) in evaluate_c's protocol: the deterministic relative act.
    rng = np.random.default_rng(0)
    states, goals = rng.normal(size=(2, 4, 30)).astype(np.float32)
    a, target = jax.jit(mean_step(lambda p: BL.act_fn("relative", p, 3, deterministic=True)))(
        hiro, states, goals, np.int32(0), np.zeros_like(goals))
    np.testing.assert_allclose(target, states + jax.vmap(lambda s, g: policy_apply(hiro.high, s, g)[0])(states, goals),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a, jax.vmap(lambda s, g: policy_apply(hiro.low, s, g)[0])(states, target - states),
                               rtol=1e-5, atol=1e-5)


def test_sample_step_high_mean_proposes_the_mean_and_samples_the_low_level():
    params = init_hierarchical(jax.random.PRNGKey(7), PolicyConfig(hidden=(16, 16)))
    states = jax.random.normal(jax.random.PRNGKey(8), (4, 30))
    goals = jnp.broadcast_to(KR.make_goal(KR.PAPER_GOAL_A).state, (4, 30))
    sub0 = jnp.zeros((4, 30))
    mean_high = jax.vmap(lambda s, g: policy_apply(params.high, s, g)[0])(states, goals)
    actions, subgoals, _, _ = jax.jit(sample_step(3, high_mean=True))(params, jax.random.PRNGKey(9), states, goals,
                                                                     jnp.int32(0), sub0)
    np.testing.assert_allclose(subgoals, mean_high, atol=1e-6)
    low_mean = jax.vmap(lambda s, g: policy_apply(params.low, s, g)[0])(states, subgoals)
    assert np.abs(np.asarray(actions - low_mean)).min() > 0
    _, sampled, _, _ = jax.jit(sample_step(3))(params, jax.random.PRNGKey(9), states, goals, jnp.int32(0), sub0)
    assert not np.allclose(sampled, mean_high)  # the default samples the high level (log-std 0)
