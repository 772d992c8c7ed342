"""The training loop's pure pieces: the state a run checkpoints and the chunks of iterations a driver jits.

A driver (experiments/) jits one chunk, runs it, and does its host I/O (metrics, checkpoints, evaluation) between
chunks. `make_chunk` scans an MJX `train_iteration` (`rrf.make_rrf`, `baselines.*`, `multigoal.make_goal_batched`);
`make_host_chunk` is the same chunk with each rollout stepped by C MuJoCo on the host between calls of the
programs the driver jitted (the policy's sampling step, the scorer, the update), so that only the physics engine
differs. `run_chunks` is the host loop around either: chunk after chunk to the last iteration, the driver's I/O in
one `on_chunk` hook, `--stop-after` handled in one place.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax import c_rollout
from rpl_jax import multigoal as MG
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.rrf import rollout_key


@struct.dataclass
class DriverState:
    """What a checkpoint holds for --resume: the RRF state and the training PRNG key."""

    rrf: Any
    key: jax.Array


def make_chunk(train_iteration, num_iterations: int):
    """A pure chunk of `num_iterations` RRF iterations under lax.scan: DriverState -> (DriverState,
    metrics [C] per iteration)."""
    def chunk(ds: DriverState):
        def body(carry, _):
            state, key = carry
            key, sub = jax.random.split(key)
            state, metrics = train_iteration(state, sub)
            return (state, key), metrics

        (state, key), metrics = jax.lax.scan(body, (ds.rrf, ds.key), None, length=num_iterations)
        return DriverState(rrf=state, key=key), metrics

    return chunk


def make_host_chunk(env: KitchenEnv, update, sample, score, num_iterations: int, num_rollouts: int, num_steps: int,
                    high_period: int, *, roll_key=rollout_key, num_threads: int = 0, members: bool = False):
    """The host counterpart of `make_chunk(train_iteration)`: `num_iterations` iterations, each rollout of
    num_rollouts x num_steps stepped by C MuJoCo (`c_rollout.hierarchical_rollout_c`) and followed by
    `update(state, rollout, iteration key)`. The rollout takes `roll_key(iteration key)`, as the MJX
    train_iteration does (`rrf.rollout_key`, `baselines.rollout_key`), so only the engine differs.

    The caller jits the three programs (once: the chunk calls them every iteration):
      update: the iteration on a given rollout (`rrf.make_rrf(...).update`, a baseline's update), jitted.
      sample: `c_rollout.sample_step(high_period, sample_of, high_mean)`, jitted: the relay policy (sample_of None;
        high_mean: its high level acts with its mean, `RRFConfig.high_rollout`), or a baseline's act.
      score: `c_rollout.scorer(env)`, jitted.

    members=False: `DriverState.rrf` is one training state. members=True: states [M] of a goal-batched run, member
    m taking fold_in(iteration key, m) as `multigoal.make_goal_batched` does. DriverState -> (DriverState,
    metrics [C] or [C, M])."""
    worlds = c_rollout.CWorlds(env.mj_model, num_rollouts, env.config.robot_noise_ratio,
                               env.config.object_noise_ratio, num_threads, env.config.reset_noise)

    def one(state, key):
        goals = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_rollouts,) + x.shape), state.goal)
        ro = c_rollout.hierarchical_rollout_c(env, worlds, sample, state.params, roll_key(key), goals, num_steps,
                                              high_period, score=score)
        return update(state, ro, key)

    def iteration(states, key):
        if not members:
            return one(states, key)
        out = [one(MG.index_tree(states, m), jax.random.fold_in(key, m)) for m in range(MG.num_goals(states))]
        return MG.stack_trees([s for s, _ in out]), MG.stack_trees([mt for _, mt in out])

    def chunk(ds: DriverState):
        state, key, metrics = ds.rrf, ds.key, []
        for _ in range(num_iterations):
            key, sub = jax.random.split(key)
            state, mt = iteration(state, sub)
            metrics.append(mt)
        return DriverState(rrf=state, key=key), MG.stack_trees(metrics)

    return chunk


def run_chunks(chunk: Callable, state: Any, start: int, iterations: int, iters_per_chunk: int,
               on_chunk: Callable, *, checkpoint_every: int = 0, stop_after: int = 0,
               checkpoint_on_stop: bool = False) -> tuple[Any, int, bool]:
    """The drivers' host loop: `state, metrics = chunk(state)` from iteration `start` until `iterations`, then
    `on_chunk(it, state, metrics, seconds, checkpoint)` (logging, evaluation, progress, checkpoints: the driver's
    host I/O, between chunks only). `it` counts iterations done, `seconds` is the chunk's wall time (its compile
    included on a first call), `checkpoint` says the driver should checkpoint now: every `checkpoint_every`
    iterations, at the last one, and where `stop_after` ends the invocation if `checkpoint_on_stop`.
    `stop_after` > 0 ends the loop once this invocation has run that many iterations (as if killed: a test and
    wall-clock-limited pieces use it). Returns (state, it, stopped)."""
    it = start
    while it < iterations:
        t0 = time.time()
        state, metrics = chunk(state)
        it += iters_per_chunk
        stopping = bool(stop_after) and it - start >= stop_after and it < iterations
        checkpoint = (it == iterations or bool(checkpoint_every and it % checkpoint_every == 0)
                      or (stopping and checkpoint_on_stop))
        on_chunk(it, state, metrics, time.time() - t0, checkpoint)
        if stopping:
            return state, it, True
    return state, it, False
