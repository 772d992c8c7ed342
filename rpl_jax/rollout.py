"""Batched on-device rollouts of the relay policy (paper Sec. 4.1) and of flat policies, and evaluation.

`hierarchical_rollout` runs B worlds of any Playground-style env (`reset(rng, goal) -> State`,
`step(state, action) -> State`, `State.obs = {"state", "goal"}`, `State.metrics` with "success",
"step_completion" and "invalid", `State.done`) for T steps in one `lax.scan`, the env vmapped over the
worlds. The high level proposes a subgoal at every t with t % H == 0 and the low level acts on it for the
next H steps, exactly as `networks.hierarchical_act` (same key use, so the same samples). `flat_rollout`
does the same for a flat goal-conditioned policy (the BC/GCBC baselines), whose "subgoal" is the goal.

Episodes are not reset inside the scan: an env that reports `done` (physics diverged, or its own time
limit is shorter than T) keeps being stepped, and `Rollout.valid` masks every step after the first done
(`kitchen_rules.valid_mask`).

`evaluate` scores K goals x R rollouts in one vmapped call, without storing trajectories.
Nothing here is jitted; callers jit (with `env`, sizes and flags static).
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.kitchen_rules import ELEMENT_METRICS, Goal, valid_mask
from rpl_jax.networks import ActFn, HierarchicalParams, PolicyParams, flat_act_fn, relay_act_fn


@struct.dataclass
class Rollout:
    """B time-major trajectories of T steps.

    Attributes:
      states: [T + 1, B, S] observed state before each action, and the final one.
      goals: [B, G] the (compound) goal of each world.
      actions: [T, B, A] actions taken.
      subgoals: [T, B, G] the low level's goal at each step: the high level's command in force (resampled
        at high steps, held in between), or the goal itself for a flat policy.
      high_steps: [T] float32 1 where the high level chose a new subgoal (t % H == 0; all 0 for flat).
      rewards: [T, B] env reward after each action.
      dones: [T, B] env done after each action.
      valid: [T, B] float32 1 for steps taken before the episode's first done (the done step included).
      success: [T, B] env metrics["success"] after each action.
      step_completion: [T, B] env metrics["step_completion"] after each action.
      invalid: [T, B] env metrics["invalid"] after each action (cumulative in the kitchen).
      initial_completion: [B] metrics["step_completion"] at reset (for progress rewards).
      log_probs: [T, B] log pi_l(a_t | s_t, subgoal_t) under the acting policy.
      high_log_probs: [T, B] log pi_h(subgoal_t | s_t, goal) at high steps, 0 elsewhere.
      solver_limit: [T, B] env metrics["solver_limit"] after each action (the kitchen on MJX's Warp engine: 1
        where the physics solver stopped at its iteration limit), or None where the env does not report it.
      overflow_bits: [T, B] env metrics["overflow_bits"] after each action (the OR so far of MuJoCo Warp's capacity
        bits, `engine.CAPACITY_BITS`, as float32; 0 where the env does not report it), or None.
      elements_done: [T, B, 7] env metrics["element/<name>"] after each action (1 where that element is at its
        target; `kitchen_rules.ELEMENTS` order), or None where the env does not report them.
      goal_elements: [B, 7] which elements each world's goal holds (with `elements_done`), or None.
    """

    states: jax.Array
    goals: jax.Array
    actions: jax.Array
    subgoals: jax.Array
    high_steps: jax.Array
    rewards: jax.Array
    dones: jax.Array
    valid: jax.Array
    success: jax.Array
    step_completion: jax.Array
    invalid: jax.Array
    initial_completion: jax.Array
    log_probs: jax.Array
    high_log_probs: jax.Array
    solver_limit: jax.Array | None = None
    overflow_bits: jax.Array | None = None
    elements_done: jax.Array | None = None
    goal_elements: jax.Array | None = None


def _scan(env: Any, act: ActFn, key: jax.Array, goal: Goal, num_steps: int, record: bool):
    """Shared scan. Returns (per-step outputs [T, B, ...] dict, final obs state [B, S], reset completion [B])."""
    chex.assert_rank([goal.state, goal.elements], 2)
    b = goal.state.shape[0]
    if hasattr(env, "check_worlds"):  # the kitchen on Warp: the batch must fit its contact pool
        env.check_worlds(b)
    k_reset, k_steps = jax.random.split(key)
    env_state = jax.vmap(env.reset)(jax.random.split(k_reset, b), goal)
    step_keys = jax.random.split(k_steps, num_steps)
    batched_act = jax.vmap(act, in_axes=(0, 0, 0, None, 0))
    batched_step = jax.vmap(env.step)

    def body(carry, xs):
        env_state, subgoal = carry
        t, k = xs
        obs_state = env_state.obs["state"]
        action, subgoal, logp, high_logp = batched_act(jax.random.split(k, b), obs_state, goal.state, t, subgoal)
        env_state = batched_step(env_state, action)
        out = {
            "success": env_state.metrics["success"],
            "step_completion": env_state.metrics["step_completion"],
            "invalid": env_state.metrics["invalid"],
            "dones": env_state.done,
            # The kitchen on MJX's Warp engine: 1 where the solver stopped at its iteration limit.
            "solver_limit": env_state.metrics.get("solver_limit", jnp.zeros_like(env_state.done)),
            "overflow_bits": env_state.metrics.get("overflow_bits", jnp.zeros_like(env_state.done)),
        }
        if all(name in env_state.metrics for name in ELEMENT_METRICS):  # the kitchen (a toy env may not say)
            out["elements_done"] = jnp.stack([env_state.metrics[name] for name in ELEMENT_METRICS], axis=-1)
        if record:
            out.update(states=obs_state, actions=action, subgoals=subgoal, rewards=env_state.reward,
                       log_probs=logp, high_log_probs=high_logp)
        return (env_state, subgoal), out

    # The subgoal carry is ignored at t = 0 (always a high step), any value of the right shape will do.
    init = (env_state, jnp.zeros_like(goal.state))
    ts = jnp.arange(num_steps, dtype=jnp.int32)
    (final, _), out = jax.lax.scan(body, init, (ts, step_keys))
    out = {k: v.astype(jnp.float32) for k, v in out.items()}
    return out, final.obs["state"], env_state.metrics["step_completion"].astype(jnp.float32)


def _to_rollout(out: dict, final_state: jax.Array, goal: Goal, init_completion: jax.Array,
                high_steps: jax.Array) -> Rollout:
    return Rollout(
        states=jnp.concatenate([out["states"], final_state[None]], axis=0),
        goals=goal.state,
        actions=out["actions"],
        subgoals=out["subgoals"],
        high_steps=high_steps,
        rewards=out["rewards"],
        dones=out["dones"],
        valid=valid_mask(out["dones"]),
        success=out["success"],
        step_completion=out["step_completion"],
        invalid=out["invalid"],
        initial_completion=init_completion,
        log_probs=out["log_probs"],
        high_log_probs=out["high_log_probs"],
        solver_limit=out["solver_limit"],
        overflow_bits=out["overflow_bits"],
        elements_done=out.get("elements_done"),
        goal_elements=goal.elements if "elements_done" in out else None,
    )


def act_rollout(env: Any, act: ActFn, key: jax.Array, goal: Goal, num_steps: int, high_steps: jax.Array) -> Rollout:
    """B rollouts of any act function (key, state [S], goal [G], t [], carried subgoal [G]) -> (action [A],
    subgoal [G], log_prob [], high_log_prob []), e.g. HIRO's relative goals or an open-loop replay.

    Args:
      env: env (static).
      act: the act function (static).
      key: PRNG key (reset and the act's draws).
      goal: `Goal` with a leading [B] axis.
      num_steps: T (static).
      high_steps: [T] float32 `Rollout.high_steps` (1 where the act's high level decides).
    """
    out, final, init_completion = _scan(env, act, key, goal, num_steps, record=True)
    return _to_rollout(out, final, goal, init_completion, high_steps)


def hierarchical_rollout(
    env: Any,
    params: HierarchicalParams,
    key: jax.Array,
    goal: Goal,
    num_steps: int = 280,
    high_period: int = 30,
    deterministic: bool = False,
    high_mean: bool = False,
) -> Rollout:
    """B rollouts of the relay policy, subgoal resampled every `high_period` steps.

    Args:
      env: env with the reset/step/State protocol above (static).
      params: `HierarchicalParams`.
      key: PRNG key (reset and all policy samples).
      goal: `Goal` with a leading [B] axis: state [B, G], elements [B, 7].
      num_steps: T (static).
      high_period: H (static).
      deterministic: static; both levels act with their means.
      high_mean: static; the high level proposes its mean subgoal while the low level samples
        (`RRFConfig.high_rollout="mean"`; the high-level log-probabilities are then those of the means).

    Returns:
      `Rollout` with T steps and B worlds.
    """
    if high_period < 1:
        raise ValueError(f"high_period must be >= 1, got {high_period}")
    act = relay_act_fn(params, high_period, deterministic, high_mean)
    out, final, init_completion = _scan(env, act, key, goal, num_steps, record=True)
    high_steps = (jnp.arange(num_steps) % high_period == 0).astype(jnp.float32)
    return _to_rollout(out, final, goal, init_completion, high_steps)


def flat_rollout(
    env: Any,
    params: PolicyParams,
    key: jax.Array,
    goal: Goal,
    num_steps: int = 280,
    deterministic: bool = False,
) -> Rollout:
    """B rollouts of a flat goal-conditioned policy pi(a | s, goal); `subgoals` holds the goal at every step.

    Args:
      env: env (static).
      params: `PolicyParams` of the flat policy.
      key: PRNG key.
      goal: `Goal` with a leading [B] axis.
      num_steps: T (static).
      deterministic: static; act with the mean.

    Returns:
      `Rollout` with high_steps all 0 and high_log_probs 0.
    """
    act = flat_act_fn(params, deterministic)
    out, final, init_completion = _scan(env, act, key, goal, num_steps, record=True)
    return _to_rollout(out, final, goal, init_completion, jnp.zeros((num_steps,), jnp.float32))


def evaluate(
    env: Any,
    params: HierarchicalParams | PolicyParams,
    key: jax.Array,
    goals: Goal,
    num_rollouts: int,
    num_steps: int = 280,
    hierarchical: bool = True,
    deterministic: bool = True,
    high_period: int = 30,
) -> dict[str, jax.Array]:
    """Success and step completion of K goals x R rollouts, all K R worlds in one vmapped scan.

    An episode succeeds if every goal element is done at its final step ("success"); "success_ever"
    counts it if that held at any step; where the env reports its elements (the kitchen), "success_tasks" counts it
    if every goal element was reached at some step, each when first reached, as FrankaKitchen-v1 counts its tasks
    ("tasks_completed": how many; `score_worlds`). A world whose physics diverged is frozen at its last good state by
    the kitchen, so its final metrics are those of that state; "invalid" reports how often it happened.

    Args:
      env: env (static).
      params: `HierarchicalParams` if hierarchical, else the flat policy's `PolicyParams`.
      key: PRNG key.
      goals: `Goal` with a leading [K] axis.
      num_rollouts: R per goal (static).
      num_steps: T (static).
      hierarchical: static; relay policy or flat policy.
      deterministic: static; use the means (the paper's evaluation).
      high_period: H (static; hierarchical only).

    Returns:
      Per goal, [K] arrays: "eval/success", "eval/success_ever", "eval/step_completion" (mean at the final
      step), "eval/step_completion_std", "eval/invalid" (and "eval/tasks_completed", "eval/success_tasks" where
      the env reports its elements); over all K R worlds, scalars:
      "eval/mean_success", "eval/mean_success_ever", "eval/mean_step_completion",
      "eval/std_step_completion", "eval/mean_invalid", and "eval/solver_limit" (fraction of world-steps at which
      the physics solver stopped at its iteration limit; 0 where the env does not report it), "eval/overflow"
      (fraction of worlds that ran out of a MuJoCo Warp capacity; such a world is also invalid) and
      "eval/overflow_bits" (the OR of their capacity bits, float32; `engine.capacity_message` says what ran out).
    """
    chex.assert_rank(goals.state, 2)
    k = goals.state.shape[0]
    # World i evaluates goal i // R.
    tiled = jax.tree.map(lambda x: jnp.repeat(x, num_rollouts, axis=0), goals)
    if hierarchical:
        if not isinstance(params, HierarchicalParams):
            raise ValueError("hierarchical=True needs HierarchicalParams")
        act = relay_act_fn(params, high_period, deterministic)
    else:
        if not isinstance(params, PolicyParams):
            raise ValueError("hierarchical=False needs the flat policy's PolicyParams")
        act = flat_act_fn(params, deterministic)
    out, _, _ = _scan(env, act, key, tiled, num_steps, record=False)
    return score_worlds(out["success"], valid_mask(out["dones"]), out["step_completion"], out["invalid"], k,
                        num_rollouts, out["solver_limit"], out["overflow_bits"], out.get("elements_done"),
                        tiled.elements if "elements_done" in out else None)


def score_worlds(success: jax.Array, valid: jax.Array, step_completion: jax.Array, invalid: jax.Array,
                 num_goals: int, num_rollouts: int, solver_limit: jax.Array | None = None,
                 overflow_bits: jax.Array | None = None, elements_done: jax.Array | None = None,
                 goal_elements: jax.Array | None = None) -> dict[str, jax.Array]:
    """`evaluate`'s metrics from per-step [T, K R] success, valid mask, step completion and invalid flags
    (world i evaluates goal i // R), and optionally the [T, K R] solver-limit flags and cumulative overflow bits:
    per goal [K] and over all worlds (scalars); see `evaluate`.

    With the per-step element flags `elements_done` [T, K R, 7] and each world's `goal_elements` [K R, 7], also
    FrankaKitchen-v1's own count: "tasks_completed", the goal's elements each reached at some valid step (as its
    default `remove_task_when_completed=True` counts a task once, when first reached, whatever happens to it after),
    and "success_tasks", 1 where that is every goal element. "success" asks more: every goal element at its target
    at the episode's end."""
    per_world = {
        "success": success[-1],
        # After a done the kitchen's metrics are those of a frozen or timed-out world: do not count them.
        "success_ever": jnp.max(success * valid, axis=0),
        "step_completion": step_completion[-1],
        "invalid": invalid[-1],
    }
    if elements_done is not None:
        reached = jnp.max(elements_done * valid[..., None], axis=0) * goal_elements  # [K R, 7]
        per_world["tasks_completed"] = reached.sum(axis=-1)
        per_world["success_tasks"] = (per_world["tasks_completed"]
                                      >= jnp.maximum(goal_elements.sum(axis=-1), 1.0)).astype(jnp.float32)
    grouped = jax.tree.map(lambda x: x.reshape(num_goals, num_rollouts), per_world)
    metrics = {f"eval/{name}": jnp.mean(v, axis=1) for name, v in grouped.items()}
    metrics["eval/step_completion_std"] = jnp.std(grouped["step_completion"], axis=1)
    for name, v in per_world.items():
        metrics[f"eval/mean_{name}"] = jnp.mean(v)
    metrics["eval/std_step_completion"] = jnp.std(per_world["step_completion"])
    metrics["eval/solver_limit"] = (jnp.zeros((), jnp.float32) if solver_limit is None
                                    else jnp.mean(solver_limit).astype(jnp.float32))
    bits = (jnp.zeros(success.shape[1:], jnp.int32) if overflow_bits is None
            else overflow_bits[-1].astype(jnp.int32))
    metrics["eval/overflow"] = jnp.mean((bits != 0).astype(jnp.float32))
    metrics["eval/overflow_bits"] = jnp.bitwise_or.reduce(bits).astype(jnp.float32)
    return metrics
