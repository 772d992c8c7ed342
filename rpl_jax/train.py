"""The training loop's pure pieces: the state a run checkpoints, K goals at once, and the chunks a driver jits.

A driver (experiments/) jits one chunk, runs it, and does its host I/O (metrics, checkpoints, evaluation) between
chunks. `make_chunk` scans an MJX `train_iteration` (`rrf.make_rrf`, `baselines.*`, `make_goal_batched`);
`make_host_chunk` is the same chunk with each rollout stepped by C MuJoCo on the host between calls of the
programs the driver jitted (the policy's sampling step, the scorer, the update), so that only the physics engine
differs. `run_chunks` is the host loop around either: chunk after chunk to the last iteration, the driver's I/O in
one `on_chunk` hook, `--stop-after` handled in one place.

K goals at once: K independent per-goal RRF problems in one program, sharded over devices. The paper fine-tunes
its 17 compound goals one at a time. The per-goal problems share nothing but the RIL initialisation, so on an
accelerator they are one batch: `init_goals` builds K `RRFState`s (each with its own policy, baselines and, for
IRIL, relabelling buffer), stacked on a leading [K] axis, and `make_goal_batched(train_iteration)` runs one
iteration of all K as `jax.vmap(train_iteration)` (K x B worlds per call: 17 x 100 = 1,700 for the paper's
setting).

Keys. Goal k's iteration key is `fold_in(key, goal_ids[k])`, not `split(key, K)[k]`: a goal's training stream
then depends only on its id, so padding K (below), sharding, or training a subset of goals does not change any
goal's result.

Sharding. With D devices, `goal_mesh()` is a 1-D mesh over axis "goal"; `shard_goals` pads K to a multiple of
D (repeating the last goal; `valid_goals` marks the real ones, whose metrics are the only ones to report) and
lays the [K] axis out over the devices. `make_goal_batched(..., mesh=mesh)` wraps the vmapped iteration in
`jax.shard_map`, so each device trains its K / D goals with no cross-device communication at all (the goals
are independent); a single device is the plain vmap. Multi-host: call `jax.distributed.initialize()` first;
`jax.devices()` then lists every host's devices and the same mesh spans them (each process feeds its shards
via `jax.make_array_from_process_local_data`; not exercised here, as no multi-host machine is available).

Memory: every goal's state holds its own copy of the relay data (read-only for NPG/DAPG), K times the demo
arrays (~17 MB each for 400 demos), which is small next to the K x B MJX worlds.

Nothing here is jitted; callers jit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rpl_jax import c_rollout
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.kitchen_rules import Goal
from rpl_jax.networks import HierarchicalParams
from rpl_jax.relabel import RelayData
from rpl_jax.rrf import rollout_key

# ---------------------------------------------------------------------------------------------------------
# The state a run checkpoints


@struct.dataclass
class DriverState:
    """What a checkpoint holds for --resume: the RRF state and the training PRNG key."""

    rrf: Any
    key: jax.Array


# ---------------------------------------------------------------------------------------------------------
# K goals at once


GOAL_AXIS = "goal"


def stack_trees(trees: Sequence[Any]) -> Any:
    """[tree] * K -> tree with a leading [K] axis on every leaf."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def index_tree(tree: Any, k: int) -> Any:
    """The k-th entry of a tree with a leading [K] axis."""
    return jax.tree.map(lambda x: x[k], tree)


def num_goals(tree: Any) -> int:
    """K, the leading axis of a goal-batched tree."""
    return int(jax.tree.leaves(tree)[0].shape[0])


def init_goals(init: Callable, key: jax.Array, ril_params: HierarchicalParams, goals: Goal,
               relay_data: RelayData | None = None) -> Any:
    """K RRF states, all from the same RIL policy, goal k's baselines initialised from fold_in(key, k).

    Args:
      init: `make_rrf(...).init`.
      key: PRNG key.
      ril_params: the RIL `HierarchicalParams` every goal starts from.
      goals: `Goal` with a leading [K] axis (`kitchen_rules.stack_goals`).
      relay_data: demos for DAPG/IRIL (shared, copied into each goal's state).

    Returns:
      `RRFState` with a leading [K] axis.
    """
    k = goals.state.shape[0]
    keys = jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.arange(k))
    states = [init(keys[i], ril_params, relay_data, jax.tree.map(lambda x, i=i: x[i], goals)) for i in range(k)]
    return stack_trees(states)


def goal_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named "goal" over `devices` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (GOAL_AXIS,))


def pad_goals(tree: Any, multiple: int) -> tuple[Any, np.ndarray]:
    """Pads the leading [K] axis to a multiple of `multiple` by repeating the last goal.

    Returns:
      (padded tree [K'], valid [K'] bool: True for the K real goals).
    """
    k = num_goals(tree)
    k_pad = math.ceil(k / multiple) * multiple
    valid = np.arange(k_pad) < k
    if k_pad == k:
        return tree, valid
    idx = np.minimum(np.arange(k_pad), k - 1)
    return jax.tree.map(lambda x: x[idx], tree), valid


def shard_goals(tree: Any, mesh: Mesh) -> tuple[Any, np.ndarray]:
    """Pads [K] to a multiple of the mesh size and places the goal axis over the mesh.

    Returns:
      (sharded tree [K'], valid [K'] bool).
    """
    tree, valid = pad_goals(tree, mesh.size)
    sharding = NamedSharding(mesh, P(GOAL_AXIS))
    return jax.device_put(tree, sharding), valid


def place_driver_state(state: DriverState, mesh: Mesh) -> tuple[DriverState, Any]:
    """`state` with its goal-batched `rrf` [K] padded and sharded over `mesh` (`shard_goals`) and its key
    replicated there, and the tree of its leaves' shardings, for the chunk's `jax.jit(...,
    out_shardings=(shardings, None))`: a chunk that hands the state back placed as it came is traced and compiled
    once. Left to XLA, the outputs come back placed otherwise (the key on the mesh, some weights replicated), and
    the second chunk traces and compiles everything again (~20 s of tracing on a CPU). Returns (state, shardings)."""
    state = state.replace(rrf=shard_goals(state.rrf, mesh)[0], key=jax.device_put(state.key, NamedSharding(mesh, P())))
    return state, jax.tree.map(lambda x: x.sharding, state)


def make_goal_batched(train_iteration: Callable, mesh: Mesh | None = None) -> Callable:
    """vmap of `train_iteration` over K goals (shard_map over `mesh` when given).

    Args:
      train_iteration: `make_rrf(...).train_iteration`, (RRFState, key) -> (RRFState, metrics).
      mesh: optional 1-D "goal" mesh; the states' [K] axis must be a multiple of its size (`shard_goals`).

    Returns:
      iteration(states [K], key) -> (states [K], metrics {name: [K]}); goal k uses fold_in(key, k).
    """

    def local(states, goal_ids, key):
        keys = jax.vmap(jax.random.fold_in, (None, 0))(key, goal_ids)
        return jax.vmap(train_iteration)(states, keys)

    def iteration(states, key):
        goal_ids = jnp.arange(num_goals(states), dtype=jnp.uint32)
        if mesh is None:
            return local(states, goal_ids, key)
        # Independent goals: each device runs its block of goals; the key is replicated.
        sharded = jax.shard_map(local, mesh=mesh, in_specs=(P(GOAL_AXIS), P(GOAL_AXIS), P()),
                                out_specs=P(GOAL_AXIS), check_vma=False)
        return sharded(states, goal_ids, key)

    return iteration


# ---------------------------------------------------------------------------------------------------------
# Chunks of iterations and the host loop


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
    m taking fold_in(iteration key, m) as `make_goal_batched` does. DriverState -> (DriverState,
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
        out = [one(index_tree(states, m), jax.random.fold_in(key, m)) for m in range(num_goals(states))]
        return stack_trees([s for s, _ in out]), stack_trees([mt for _, mt in out])

    def chunk(ds: DriverState):
        state, key, metrics = ds.rrf, ds.key, []
        for _ in range(num_iterations):
            key, sub = jax.random.split(key)
            state, mt = iteration(state, sub)
            metrics.append(mt)
        return DriverState(rrf=state, key=key), stack_trees(metrics)

    return chunk


def run_chunks(chunk: Callable, state: Any, start: int, iterations: int, iters_per_chunk: int,
               on_chunk: Callable, *, checkpoint_every: int = 0, stop_after: int = 0,
               checkpoint_on_stop: bool = False, deadline: float = 0.0,
               clock: Callable[[], float] = time.time) -> tuple[Any, int, bool]:
    """The drivers' host loop: `state, metrics = chunk(state)` from iteration `start` until `iterations`, then
    `on_chunk(it, state, metrics, seconds, checkpoint)` (logging, evaluation, progress, checkpoints: the driver's
    host I/O, between chunks only). `it` counts iterations done, `seconds` is the chunk's wall time (its compile
    included on a first call), `checkpoint` says the driver should checkpoint now: every `checkpoint_every`
    iterations, at the last one, and where `stop_after` ends the invocation if `checkpoint_on_stop`.
    `stop_after` > 0 ends the loop once this invocation has run that many iterations (as if killed: a test and
    wall-clock-limited pieces use it). `deadline` > 0 (a `clock()` time) ends it, with a checkpoint, after the
    chunk whose successor would end past it, predicted to take as long as that chunk and its `on_chunk` (the
    previous one's): a piece of a wall-clock-limited run stops at a chunk's end instead of being killed in the
    middle of one. Returns (state, it, stopped)."""
    it, host = start, 0.0
    while it < iterations:
        t0 = clock()
        state, metrics = jax.block_until_ready(chunk(state))  # else `seconds` is the dispatch's, not the chunk's
        it += iters_per_chunk
        t1 = clock()
        stopping = bool(stop_after) and it - start >= stop_after and it < iterations
        out_of_time = bool(deadline) and it < iterations and t1 + host + (t1 - t0) > deadline
        checkpoint = (it == iterations or bool(checkpoint_every and it % checkpoint_every == 0)
                      or (stopping and checkpoint_on_stop) or out_of_time)
        on_chunk(it, state, metrics, t1 - t0, checkpoint)
        host = clock() - t1
        if stopping or out_of_time:
            return state, it, True
    return state, it, False
