"""Nearest neighbour (paper Sec. 5): the demo whose achieved end state is closest to the commanded goal (on the goal
elements' entries) is replayed open loop (`nearest_neighbour_actions`, `replay_rollout`)."""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp

from rpl_jax.kitchen_rules import Goal, element_index_mask
from rpl_jax.relabel import RelayData
from rpl_jax.rollout import Rollout, act_rollout


def demo_end_states(data: RelayData) -> jax.Array:
    """[N, S] the achieved end state s_{L_n - 1} of every demo."""
    n = data.num_demos
    return data.states[jnp.arange(n), jnp.maximum(data.lengths[:n] - 1, 0)]


def element_entry_mask(elements: jax.Array) -> jax.Array:
    """[7] element indicator -> [S] float 0/1 of the state entries those elements occupy."""
    return jnp.minimum(elements.astype(jnp.float32) @ jnp.asarray(element_index_mask()), 1.0)


def nearest_neighbour_actions(data: RelayData, goal: Goal, masked: bool = True) -> tuple[jax.Array, jax.Array]:
    """The demo whose end state is closest to the goal, and its actions for open-loop replay.

    Args:
      data: `RelayData` (its N demos are the candidates; states [C, T, S], actions [C, T, A]).
      goal: one `Goal` (state [S], elements [7]).
      masked: compare only the entries of the goal's elements (what the success test checks; the goal's arm
        pose is arbitrary); False: the full state.

    Returns:
      (actions [T, A] of the chosen demo, zero past its length; index [] int32 of the demo).
    """
    chex.assert_rank(goal.state, 1)
    ends = demo_end_states(data)
    w = element_entry_mask(goal.elements) if masked else jnp.ones_like(goal.state)
    dist = jnp.sqrt(jnp.sum(w * jnp.square(ends - goal.state), axis=-1))
    dist = jnp.where(data.lengths[: data.num_demos] > 0, dist, jnp.inf)
    n = jnp.argmin(dist).astype(jnp.int32)
    keep = (jnp.arange(data.horizon) < data.lengths[n]).astype(jnp.float32)
    return data.actions[n] * keep[:, None], n


def replay_rollout(env: Any, actions: jax.Array, key: jax.Array, goal: Goal, num_steps: int) -> Rollout:
    """B worlds replaying one action sequence open loop (zeros past its end).

    Args:
      env: env (static).
      actions: [T', A] actions.
      key: PRNG key (the resets).
      goal: `Goal` with a leading [B] axis.
      num_steps: T (static).

    Returns:
      `Rollout` (log-probs 0, subgoals the goal).
    """
    chex.assert_rank(actions, 2)
    horizon = actions.shape[0]

    def act(key, state, g, t, subgoal):
        del key, state, subgoal
        a = jnp.where(t < horizon, actions[jnp.minimum(t, horizon - 1)], 0.0)
        return a, g, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32)

    return act_rollout(env, act, key, goal, num_steps, jnp.zeros((num_steps,), jnp.float32))
