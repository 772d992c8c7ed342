"""The relay (or flat) policy evaluated in the kitchen stepped by C MuJoCo: Table 1's numbers on a CPU in minutes.

MJX on a CPU takes ~1.5 s per batched kitchen step, so `rollout.evaluate` of 17 goals x 100 rollouts x 280 steps is
a GPU job. Here the same protocol runs on the host: B `kitchen_c.CKitchen` worlds (the env's own MjModel, control
law and observation noise) step under `mujoco.mj_step`, and the policy acts on all B observations at once through
`policy_step`, which the caller jits. Success and step completion are judged as `KitchenEnv` judges them (true
qpos, fixed element targets, eps 0.3), and the scores come from `rollout.score_worlds`, so both evaluations report
the same keys. The physics is C MuJoCo's, not MJX's: the two engines agree to ~1e-4 over a few steps on this model
(tests/test_env.py), but a closed-loop policy can amplify small differences, so the two evaluations of one policy
agree statistically, not world by world.

Usage:
  act = jax.jit(policy_step(hierarchical=True, high_period=30))
  metrics = evaluate_c(act, params, env.mj_model, goals, num_rollouts=10)
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rpl_jax import goals as G
from rpl_jax.env_mjx import QVEL_LIMIT
from rpl_jax.kitchen_c import CKitchen
from rpl_jax.networks import HierarchicalParams, PolicyParams, policy_apply
from rpl_jax.rollout import score_worlds

# act(params, states [B, S], goals [B, G], t [], subgoals [B, G]) -> (actions [B, A], subgoals [B, G])
ActFn = Callable[..., tuple[jax.Array, jax.Array]]


_BAD_VALUE_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL,
                                         mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL)]


def _bad_value_warnings(data: mujoco.MjData) -> int:
    return sum(int(data.warning[w].number) for w in _BAD_VALUE_WARNINGS)


def policy_step(hierarchical: bool = True, high_period: int = 30) -> ActFn:
    """The policy means on a batch, as `rollout.evaluate` acts: a hierarchical policy proposes a subgoal at
    t % high_period == 0 and holds it in between; a flat policy's subgoal is the goal. Pure; jit it once and call
    it with any policy of that kind (the parameters are an argument, not compiled in).

    Returns:
      act(params, states [B, S], goals [B, G], t [] int32, subgoals [B, G]) -> (actions [B, A], subgoals [B, G]);
      ValueError when params are not `HierarchicalParams` (hierarchical) or `PolicyParams` (flat).
    """
    apply = jax.vmap(lambda p, s, g: policy_apply(p, s, g)[0], in_axes=(None, 0, 0))
    kind = HierarchicalParams if hierarchical else PolicyParams

    def act(params, states, goals, t, subgoals):
        if not isinstance(params, kind):
            raise ValueError(f"hierarchical={hierarchical} needs {kind.__name__}, got {type(params).__name__}")
        if not hierarchical:
            return apply(params, states, goals), goals
        subgoals = jnp.where(t % high_period == 0, apply(params.high, states, goals), subgoals)
        return apply(params.low, states, subgoals), subgoals

    return act


def evaluate_c(
    act: ActFn,
    params: HierarchicalParams | PolicyParams,
    model: mujoco.MjModel,
    goals: G.Goal,
    num_rollouts: int,
    num_steps: int = 280,
    seed: int = 0,
    robot_noise_ratio: float = 0.01,
    object_noise_ratio: float = 0.0005,
    eps: float = G.BONUS_THRESH,
) -> dict[str, np.ndarray]:
    """K goals x R rollouts of `act` in C MuJoCo, scored as `rollout.evaluate` scores them.

    Args:
      act: `policy_step(...)`, jitted by the caller.
      params: the policy `act` is called with.
      model: the kitchen MjModel (`KitchenEnv.mj_model`).
      goals: `Goal` with a leading [K] axis (world i evaluates goal i // R).
      num_rollouts: R per goal.
      num_steps: T control steps per episode.
      seed: seeds world i's observation noise with (seed, i).
      robot_noise_ratio, object_noise_ratio: observation noise (the env's defaults).
      eps: element completion threshold.

    Returns:
      `rollout.evaluate`'s keys as numpy: per goal [K] "eval/success", "eval/success_ever",
      "eval/step_completion", "eval/step_completion_std", "eval/invalid", and the scalars "eval/mean_...".
    """
    goal_states = np.repeat(np.asarray(goals.state, np.float32), num_rollouts, axis=0)  # [B, S]
    elements = np.repeat(np.asarray(goals.elements, np.float32), num_rollouts, axis=0)  # [B, 7]
    k, b = goals.state.shape[0], goal_states.shape[0]
    worlds = [CKitchen(model, robot_noise_ratio, object_noise_ratio, seed=int(np.random.SeedSequence(
        [seed, i]).generate_state(1)[0])) for i in range(b)]
    states = np.stack([w.observe() for w in worlds]).astype(np.float32)
    subgoals = np.zeros_like(goal_states)
    ok = np.ones(b, bool)
    success, valid, completion = (np.zeros((num_steps, b), np.float32) for _ in range(3))
    invalid = np.zeros((num_steps, b), np.float32)
    for t in range(num_steps):
        actions, subgoals = act(params, states, goal_states, np.int32(t), subgoals)
        actions, subgoals = np.asarray(actions), np.asarray(subgoals)
        for i, w in enumerate(worlds):
            if not ok[i]:
                continue  # a diverged world stays frozen at its last good state, as in KitchenEnv
            qpos, qvel, obs = w.data.qpos.copy(), w.data.qvel.copy(), states[i].copy()
            warned = _bad_value_warnings(w.data)
            states[i] = w.step(actions[i])
            # C MuJoCo zeroes a bad control and resets the data on a bad acceleration (with a warning) rather than
            # propagate NaN; KitchenEnv marks such a world invalid, so the count of those warnings is checked too.
            if (_bad_value_warnings(w.data) > warned or not np.isfinite(w.data.qpos).all()
                    or np.abs(w.data.qvel).max() >= QVEL_LIMIT):
                ok[i] = False
                w.data.qpos[:], w.data.qvel[:], states[i] = qpos, qvel, obs
        qpos = np.stack([w.data.qpos[:G.STATE_SIZE] for w in worlds])
        done = np.asarray(G.element_goal_distances(jnp.asarray(qpos))) < eps  # [B, 7]
        completion[t] = (done * elements).sum(axis=1)
        success[t] = completion[t] >= np.maximum(elements.sum(axis=1), 1.0)
        invalid[t] = ~ok
        valid[t] = 1.0 if t == 0 else 1.0 - invalid[t - 1]  # steps up to and including the first done
    metrics = score_worlds(success, valid, completion, invalid, k, num_rollouts)
    return {name: np.asarray(v, np.float64) for name, v in jax.device_get(metrics).items()}
