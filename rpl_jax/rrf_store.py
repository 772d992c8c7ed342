"""What an RRF checkpoint stores of an `RRFState`, and how a resume rebuilds the rest: the demos (and IRIL's
sampling tables) are never written, since `init` rebuilds them identically from the same play data (a resumed run's
fingerprint includes the data version). `stored_state` and `restored_state` are inverses (tests/test_rrf.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rpl_jax.relabel import relay_tables
from rpl_jax.rrf import RRFConfig, RRFState


def stored_state(state: RRFState, config: RRFConfig) -> RRFState:
    """What a checkpoint needs of `state`: everything but what `init` rebuilds identically from the same play
    data (a resumed run's fingerprint includes the data version). That is DAPG's relay data (the demos, never
    written to: 17 MB for 400 demos, K times that for K goals) and, of IRIL's, the demos and the sampling tables
    (recomputed exactly from the lengths); IRIL keeps its rollout slots and ring counters. Goal-batched states
    [K, ...] work too."""
    if config.variant == "dapg":
        return state.replace(relay_data=None)
    if config.variant == "iril":
        d, n = state.relay_data, state.relay_data.num_demos
        return state.replace(relay_data=d.replace(
            states=d.states[..., n:, :, :], actions=d.actions[..., n:, :, :], lengths=d.lengths[..., n:],
            cum_low=None, cum_high=None, cum_full=None, cum_pair=None))
    return state


def restored_state(stored: RRFState, fresh: RRFState, config: RRFConfig) -> RRFState:
    """Inverse of `stored_state`: `stored` with the parts it left out taken from `fresh` (init's state)."""
    if config.variant == "dapg":
        return stored.replace(relay_data=fresh.relay_data)
    if config.variant == "iril":
        f, d, n = fresh.relay_data, stored.relay_data, fresh.relay_data.num_demos
        full = f.replace(
            states=jnp.concatenate([f.states[..., :n, :, :], d.states], axis=-3),
            actions=jnp.concatenate([f.actions[..., :n, :, :], d.actions], axis=-3),
            lengths=jnp.concatenate([f.lengths[..., :n], d.lengths], axis=-1),
            next_slot=d.next_slot, num_rollouts=d.num_rollouts)
        tables = jax.vmap(relay_tables) if full.lengths.ndim == 2 else relay_tables
        return stored.replace(relay_data=tables(full))
    return stored
