"""Evaluating a policy or an act function over stacked goals, in KitchenEnv (MJX) or in C MuJoCo on the same
MjModel (or FrankaKitchen-v1 itself), with the env's episode length, noise and scorer: the one evaluation module
the drivers share (a policy: `evaluate_policy`, `make_evaluator`, `make_run_evaluator`, `make_goal_evaluator`; any
rollout or act function of compare's methods: `make_goal_eval`, `make_goal_eval_c`; open-loop replay:
`evaluate_replay`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from experiments import common  # first: it sets XLA_FLAGS

import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax import baselines as BL
from rpl_jax import c_rollout
from rpl_jax import kitchen_rules as KR
from rpl_jax import train
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.rollout import score_worlds

# The per-goal metrics of the member-per-goal evaluations (`make_goal_evaluator`, `make_goal_eval`, `_c`).
GOAL_METRICS = ("eval/success", "eval/success_ever", "eval/step_completion")
# FrankaKitchen-v1's own count (`rollout.score_worlds`), where the evaluation's env reports its elements.
TASK_METRICS = ("eval/success_tasks", "eval/tasks_completed")


@functools.lru_cache(maxsize=4)
def _compiled_c_step(hierarchical: bool, high_period: int = 30):
    """Jitted `c_rollout.policy_step` of one policy kind, shared by every policy of that kind in the process."""
    return jax.jit(c_rollout.policy_step(hierarchical, high_period))


@functools.lru_cache(maxsize=8)
def c_scorer(env: KitchenEnv):
    """Jitted `c_rollout.scorer(env)`: one program per env, shared by every C MuJoCo evaluation and training
    rollout (`training.host_chunk`) with that env in the process."""
    return jax.jit(c_rollout.scorer(env))


def evaluate_act_c(env: KitchenEnv, act, policy: Any, key: jax.Array, goals: KR.Goal,
                   num_rollouts: int, reference: bool = False) -> dict[str, np.ndarray]:
    """`c_rollout.evaluate_c` of `act` (a policy step or `c_rollout.replay_act`) in the env's MjModel with its
    episode length, noise, start perturbation and scorer, seeded from `key` as every C evaluation of the drivers
    is; `reference`: in gymnasium-robotics' FrankaKitchen-v1 itself, with the same noise settings and judge."""
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    return c_rollout.evaluate_c(act, policy, env, goals, num_rollouts, env.config.episode_length, seed=seed,
                                score=c_scorer(env), reference=reference)


def evaluate_policy(env: KitchenEnv, params: Any, key: jax.Array, goals: KR.Goal,
                    num_rollouts: int, physics: str = "mjx", high_period: int = 30) -> dict[str, np.ndarray]:
    """`rollout.evaluate`'s metrics over the [K] stacked `goals` (policy means, the env's episode length) on the
    host: "eval/..." arrays. physics "mjx": KitchenEnv (`make_evaluator`); "c": `c_rollout.evaluate_c`
    on env.mj_model with the env's observation noise, seeded from `key`. high_period: a relay policy's H."""
    hierarchical = common.policy_kind(params) == "hierarchical"
    if physics in ("c", "reference"):
        return evaluate_act_c(env, _compiled_c_step(hierarchical, high_period), params, key, goals, num_rollouts,
                              reference=physics == "reference")
    fn = make_evaluator(env, num_rollouts, env.config.episode_length, high_period, hierarchical)
    metrics, _ = fn(params, key, goals)
    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(metrics).items()}


@functools.lru_cache(maxsize=16)
def make_evaluator(env: Any, num_rollouts: int, num_steps: int, high_period: int = 30,
                   hierarchical: bool = True):
    """Jitted evaluation with the policy means, as `rollout.evaluate`, that also returns the first world's
    trajectory (for a video), so evaluating and filming a policy share one compiled program. Memoised on
    its (hashable) arguments: pass an env from `kitchen_env` to share it between callers.

    Returns:
      evaluate(params, key, goals [K]) -> (metrics, states [T + 1, S] of world 0 = goal 0's first rollout);
      metrics as `rollout.evaluate`'s: per goal [K] "eval/success", "eval/success_ever",
      "eval/step_completion", "eval/step_completion_std", "eval/invalid", and over all K R worlds the
      scalars "eval/mean_success", "eval/mean_success_ever", "eval/mean_step_completion",
      "eval/std_step_completion", "eval/mean_invalid".
    """
    from rpl_jax import rollout

    def evaluate(params, key, goals):
        k = goals.state.shape[0]
        tiled = jax.tree.map(lambda x: jnp.repeat(x, num_rollouts, axis=0), goals)  # world i: goal i // R
        if hierarchical:
            ro = rollout.hierarchical_rollout(env, params, key, tiled, num_steps, high_period, deterministic=True)
        else:
            ro = rollout.flat_rollout(env, params, key, tiled, num_steps, deterministic=True)
        metrics = rollout.score_worlds(ro.success, ro.valid, ro.step_completion, ro.invalid, k, num_rollouts,
                                       ro.solver_limit, ro.overflow_bits, ro.elements_done, ro.goal_elements)
        return metrics, ro.states[:, 0]

    return jax.jit(evaluate)


def make_goal_evaluator(env, rollouts: int, steps: int, high_period: int):
    """Jitted (params [K], goals [K], key) -> per goal "eval/success", "eval/success_ever",
    "eval/step_completion" [K]: goal k evaluated with params k (policy means, `rollouts` worlds each)."""
    from rpl_jax.rollout import evaluate

    def one(params, goal, key):
        out = evaluate(env, params, key, jax.tree.map(lambda x: x[None], goal), rollouts, steps,
                       high_period=high_period)
        return {k: out[k][0] for k in GOAL_METRICS + TASK_METRICS if k in out}

    return _over_goals(one)


def _over_goals(one: Callable) -> Callable:
    """Jitted (policies [K], goals [K], key) -> one(policy k, goal k, k-th of split(key, K)) stacked [K]: the
    member-per-goal evaluation behind `make_goal_evaluator` (a relay policy, `rollout.evaluate`'s scan that records
    no trajectory) and `make_goal_eval` (any method's rollout function, scored from its `Rollout`)."""
    return jax.jit(lambda p, g, k: jax.vmap(one)(p, g, jax.random.split(k, g.state.shape[0])))


def make_run_evaluator(env: KitchenEnv, physics: str, goals: KR.Goal, num_rollouts: int, num_steps: int,
                       high_period: int, key_of: Callable[[int], jax.Array], num_threads: int = 0):
    """The evaluation a fine-tuning run repeats, of a relay policy on [K] stacked `goals` (policy means,
    `num_rollouts` worlds per goal): (params, iteration) -> (metrics as `make_evaluator`'s, observed states
    [T + 1, S] of the first rollout, for the video). physics "mjx": one compiled program (`make_evaluator`); "c":
    `c_rollout.evaluate_c` on the host's cores (`num_threads`; 0: one per core). The key of iteration i is
    `key_of(i)` (a stream of its own, so evaluating never changes the training); C MuJoCo draws its noise seed from it.
    """
    if physics == "c":
        act, score = _compiled_c_step(True, high_period), c_scorer(env)

        def run_c(params, iteration: int):
            seed = int(jax.random.randint(key_of(iteration), (), 0, 2**31 - 1))
            return c_rollout.evaluate_c(act, params, env, goals, num_rollouts, num_steps, seed=seed,
                                        num_threads=num_threads, first_states=True, score=score)

        return run_c
    fn = make_evaluator(env, num_rollouts, num_steps, high_period)

    def run(params, iteration: int):
        return fn(params, key_of(iteration), goals)

    return run


@functools.lru_cache(maxsize=4)
def _replay_evaluator(env, num_rollouts: int, num_steps: int):
    """Jitted (actions [T', A], key, goals [1]) -> `rollout.evaluate`'s metrics of open-loop replay in MJX."""
    def run(actions, key, goals):
        tiled = jax.tree.map(lambda x: jnp.repeat(x, num_rollouts, axis=0), goals)
        ro = BL.replay_rollout(env, actions, key, tiled, num_steps)
        return score_worlds(ro.success, ro.valid, ro.step_completion, ro.invalid, 1, num_rollouts, ro.solver_limit,
                            ro.overflow_bits, ro.elements_done, ro.goal_elements)

    return jax.jit(run)


def evaluate_replay(env, actions, key, goals: KR.Goal, num_rollouts: int, physics: str) -> dict[str, np.ndarray]:
    """`evaluate_policy` for open-loop replay of `actions` [T', A] (the nearest-neighbour baseline; one goal, the
    same key use; physics "mjx", "c" or "reference")."""
    if physics in ("c", "reference"):
        return evaluate_act_c(env, c_rollout.replay_act, np.asarray(actions), key, goals, num_rollouts,
                              reference=physics == "reference")
    metrics = _replay_evaluator(env, num_rollouts, env.config.episode_length)(actions, key, goals)
    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(metrics).items()}


def make_goal_eval(rollout: Callable, num_rollouts: int) -> Callable:
    """Jitted (policies [K], goals [K], key) -> {"eval/success", "eval/success_ever", "eval/step_completion"} [K],
    and FrankaKitchen-v1's task count (`TASK_METRICS`) where the rollout records the kitchen's element flags; each
    member's `Rollout` scored by `score_worlds`, as every other evaluation is."""
    def one(policy, goal, key):
        ro = rollout(policy, key, jax.tree.map(lambda x: jnp.broadcast_to(x, (num_rollouts,) + x.shape), goal))
        out = score_worlds(ro.success, ro.valid, ro.step_completion, ro.invalid, 1, num_rollouts,
                           elements_done=ro.elements_done, goal_elements=ro.goal_elements)
        return {k: out[k][0] for k in GOAL_METRICS + TASK_METRICS if k in out}

    return _over_goals(one)


def make_goal_eval_c(env: Any, act: Callable, num_rollouts: int) -> Callable:
    """`make_goal_eval` in C MuJoCo: (policies [K], goals [K], key) -> the same metrics [K] as numpy, the task count
    included (the C scorer reports the elements), member k evaluated by `evaluate_act_c` with the k-th of
    split(key, K) (so the seeds differ from MJX's)."""
    def evaluate(policies, goals, key):
        keys = jax.random.split(key, goals.state.shape[0])
        rows = [evaluate_act_c(env, act, jax.device_get(train.index_tree(policies, i)), k_i,
                               train.stack_trees([train.index_tree(goals, i)]), num_rollouts)
                for i, k_i in enumerate(keys)]
        return {name: np.concatenate([r[name] for r in rows]) for name in GOAL_METRICS + TASK_METRICS
                if name in rows[0]}

    return evaluate
