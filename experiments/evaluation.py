"""Evaluating a policy or an act function over stacked goals, in KitchenEnv (MJX) or in C MuJoCo on the same
MjModel, with the env's episode length, noise and scorer: the one evaluation the drivers share.
"""

from __future__ import annotations

import functools
from typing import Any, Literal, get_args

from experiments import common  # first: it sets XLA_FLAGS

import jax
import numpy as np

from rpl_jax import c_rollout
from rpl_jax import goals as G
from rpl_jax.env_mjx import KitchenEnv


# Where rollouts and evaluations run: "mjx" KitchenEnv (MJX's JAX or Warp engine), "c" C MuJoCo on the host's cores
# (the same MjModel), "auto" the first on a GPU or TPU and the second on a CPU.
Physics = Literal["auto", "mjx", "c"]
PHYSICS = get_args(Physics)


def resolve_eval_physics(physics: str) -> str:
    """"auto" -> "mjx" on an accelerator, "c" on a CPU."""
    if physics != "auto":
        return physics
    return "c" if jax.default_backend() == "cpu" else "mjx"


@functools.lru_cache(maxsize=4)
def _compiled_c_step(hierarchical: bool, high_period: int = 30):
    """Jitted `c_rollout.policy_step` of one policy kind, shared by every policy of that kind in the process."""
    return jax.jit(c_rollout.policy_step(hierarchical, high_period))


def evaluate_act_c(env: KitchenEnv, act, policy: Any, key: jax.Array, goals: G.Goal,
                   num_rollouts: int) -> dict[str, np.ndarray]:
    """`c_rollout.evaluate_c` of `act` (a policy step or `c_rollout.replay_act`) in the env's MjModel with its
    episode length, noise, start perturbation and scorer, seeded from `key` as every C evaluation of the drivers
    is."""
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    return c_rollout.evaluate_c(act, policy, env, goals, num_rollouts, env.config.episode_length, seed=seed)


def evaluate_policy(env: KitchenEnv, params: Any, key: jax.Array, goals: G.Goal,
                    num_rollouts: int, physics: str = "mjx", high_period: int = 30) -> dict[str, np.ndarray]:
    """`rollout.evaluate`'s metrics over the [K] stacked `goals` (policy means, the env's episode length) on the
    host: "eval/..." arrays. physics "mjx": KitchenEnv (`common.make_evaluator`); "c": `c_rollout.evaluate_c`
    on env.mj_model with the env's observation noise, seeded from `key`. high_period: a relay policy's H."""
    hierarchical = common.policy_kind(params) == "hierarchical"
    if physics == "c":
        return evaluate_act_c(env, _compiled_c_step(hierarchical, high_period), params, key, goals, num_rollouts)
    fn = common.make_evaluator(env, num_rollouts, env.config.episode_length, high_period, hierarchical)
    metrics, _ = fn(params, key, goals)
    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(metrics).items()}
