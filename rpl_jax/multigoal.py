"""Goal-batched relay fine-tuning: K independent per-goal RRF problems in one program, sharded over devices.

The paper fine-tunes its 17 compound goals one at a time. The per-goal problems share nothing but the RIL
initialisation, so on an accelerator they are one batch: `init_goals` builds K `RRFState`s (each with its own
policy, baselines and, for IRIL, relabelling buffer), stacked on a leading [K] axis, and
`make_goal_batched(train_iteration)` runs one iteration of all K as `jax.vmap(train_iteration)`
(K x B worlds per call: 17 x 100 = 1,700 for the paper's setting).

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
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rpl_jax.kitchen_rules import Goal
from rpl_jax.networks import HierarchicalParams
from rpl_jax.relabel import RelayData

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
