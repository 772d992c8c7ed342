"""Relay data relabelling (paper Algorithms 2 and 3), as exact on-device samplers.

Definition. Demo n has states s_0..s_{L_n-1} and actions a_0..a_{L_n-1} (entries at t >= L_n are
padding). With windows W_l = 30, W_h = 260,

  D_l = {(s_t, a_t, s_{t+w})                 : 0 <= t < L_n - 1, 1 <= w <= min(W_l, L_n - 1 - t)}
  D_h = {(s_t, s_{t+min(w, W_l)}, s_{t+w})   : 0 <= t < L_n - 1, 1 <= w <= min(W_h, L_n - 1 - t)}

as multisets ordered by (n, t, w). The paper's loops run w = 1..W and would index past a demo's end
near it; here windows are clipped there, so no tuple crosses an end. `relabel_low_np`
and `relabel_high_np` materialise these sets (the definition, for small inputs and tests).

Sampling. D_h of the kitchen demos is ~26 M tuples, so the jitted samplers draw (n, t, w) indices
instead, with O(N T) memory. Let c(n, t) = min(W, max(0, L_n - 1 - t)) be the number of valid w of the
flattened index i = n T + t, `cum` its inclusive cumulative sum and M = cum[-1] = |D|. A draw
u ~ Uniform{0, ..., M - 1} is decoded as i = searchsorted(cum, u, side="right"), (n, t) = divmod(i, T),
w = u - (cum[i] - c(i)) + 1. This map is a bijection from {0..M-1} onto D in the (n, t, w) order of the
materialised arrays (u is the row index there; tests check it by enumeration), so every tuple of the
multiset has probability exactly 1/M: the samplers ARE i.i.d. uniform sampling with replacement from the
materialised D_l / D_h. Equivalently (n, t) is drawn with probability c(n, t) / M and then w uniformly in
1..c(n, t); in particular (n, t) is *not* uniform: states within W of a demo's end carry fewer goals and
are drawn less often, exactly as in the materialised dataset. The only departure from exactness is
`jax.random.randint`'s modulo reduction of 64 random bits, a relative bias below M / 2^64 per tuple.

IRIL. `RelayData` has room for `capacity` appended rollouts after the N demos. `append_rollouts` writes
a batch of relabel-able rollouts into a ring buffer over those slots (the demos are never overwritten)
and rebuilds the tables; empty slots have length 0, hence c = 0, so samplers only see demos and filled
slots.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


SEARCH_METHODS = ("scan", "scan_unrolled")


@struct.dataclass
class RelayData:
    """Demos (and IRIL rollouts) on device, plus the cumulative tables the samplers search.

    Attributes:
      states: [C, T, S] float32, C = num_demos + capacity slots, padded past each length.
      actions: [C, T, A] float32.
      lengths: [C] int32, valid steps per slot (0 for an empty rollout slot).
      cum_low: [C * T] int32, inclusive cumsum of c(n, t) for W = w_low.
      cum_high: [C * T] int32, the same for W = w_high.
      cum_full: [C * T] int32, the same for an unbounded window (every later state of the demo).
      cum_pair: [C * T] int32, inclusive cumsum of 1(t < L_n - 1) (GCBC without relabelling).
      next_slot: [] int32, ring position (0..capacity-1) of the next rollout to write.
      num_rollouts: [] int32, filled rollout slots (at most capacity).
      num_demos: N (static).
      w_low: W_l (static).
      w_high: W_h (static).
      search: `jnp.searchsorted` method of the samplers (static): "scan" (a loop of log2(C T) steps; fastest on
        CPU) or "scan_unrolled" (the same steps unrolled, so XLA can fuse them into a few GPU kernels instead of
        a while loop of small ones). Both give identical draws; `make_relay_data`'s "auto" picks by backend.
    """

    states: jax.Array
    actions: jax.Array
    lengths: jax.Array
    cum_low: jax.Array
    cum_high: jax.Array
    cum_full: jax.Array
    cum_pair: jax.Array
    next_slot: jax.Array
    num_rollouts: jax.Array
    num_demos: int = struct.field(pytree_node=False)
    w_low: int = struct.field(pytree_node=False)
    w_high: int = struct.field(pytree_node=False)
    search: str = struct.field(pytree_node=False, default="scan")

    @property
    def horizon(self) -> int:
        """T, the padded length of every slot."""
        return self.states.shape[1]

    @property
    def capacity(self) -> int:
        """Number of rollout slots after the demos."""
        return self.states.shape[0] - self.num_demos


@struct.dataclass
class RelayBatch:
    """A batch of relabelled tuples.

    Attributes:
      state: [B, S] s_t.
      target: [B, A] a_t (low level, GCBC) or [B, S] subgoal s_{t+min(w, W_l)} (high level).
      goal: [B, S] s_{t+w}.
      n, t, w: [B] int32 indices of the tuple (goal offset w).
    """

    state: jax.Array
    target: jax.Array
    goal: jax.Array
    n: jax.Array
    t: jax.Array
    w: jax.Array


def _window_counts(lengths: jax.Array, horizon: int, window: int | None) -> jax.Array:
    """c(n, t) = min(window, max(0, L_n - 1 - t)): [C] -> [C, T] int32 (window None: unbounded)."""
    rest = lengths[:, None].astype(jnp.int32) - 1 - jnp.arange(horizon, dtype=jnp.int32)[None, :]
    rest = jnp.maximum(rest, 0)
    return rest if window is None else jnp.minimum(rest, window)


def _cumulative(counts: jax.Array) -> jax.Array:
    return jnp.cumsum(counts.reshape(-1), dtype=jnp.int32)


def relay_tables(data: RelayData) -> RelayData:
    """`data` with its sampling tables (cum_*) recomputed from the lengths: [C] (vmap for a leading axis)."""
    t = data.horizon
    lengths = data.lengths
    return data.replace(
        cum_low=_cumulative(_window_counts(lengths, t, data.w_low)),
        cum_high=_cumulative(_window_counts(lengths, t, data.w_high)),
        cum_full=_cumulative(_window_counts(lengths, t, None)),
        cum_pair=_cumulative(_window_counts(lengths, t, 1)),
    )


def make_relay_data(
    states: jax.Array,
    actions: jax.Array,
    lengths: jax.Array,
    w_low: int = 30,
    w_high: int = 260,
    capacity: int = 0,
    horizon: int | None = None,
    search: str = "auto",
) -> RelayData:
    """Put demos on device with their sampling tables and `capacity` empty rollout slots.

    Args:
      states: [N, T, S] demo states (padding past lengths is ignored).
      actions: [N, T, A] demo actions.
      lengths: [N] int, valid steps per demo (1 <= L_n <= T; a length-1 demo yields no tuples).
      w_low: W_l, low-level window (30 in the paper).
      w_high: W_h, high-level window (260 in the paper).
      capacity: rollout slots for IRIL (0: demos only).
      horizon: pad every slot to this T' >= T, so that rollouts longer than the demos fit.
      search: the samplers' searchsorted method (`RelayData.search`); "auto": "scan" on CPU, "scan_unrolled" on
        an accelerator.

    Returns:
      `RelayData` with C = N + capacity slots of length max(T, horizon).
    """
    states = jnp.asarray(states, jnp.float32)
    actions = jnp.asarray(actions, jnp.float32)
    lengths = jnp.asarray(lengths, jnp.int32)
    n, t = states.shape[:2]
    chex.assert_rank([states, actions, lengths], [3, 3, 1])
    chex.assert_shape([actions, lengths], [(n, t, None), (n,)])
    if search == "auto":
        search = "scan" if jax.default_backend() == "cpu" else "scan_unrolled"
    if search not in SEARCH_METHODS:
        raise ValueError(f"search must be one of {['auto', *SEARCH_METHODS]}, got {search!r}")
    if horizon is not None and horizon < t:
        raise ValueError(f"horizon {horizon} is shorter than the demos' T = {t}")
    t_pad = t if horizon is None else horizon
    if not isinstance(lengths, jax.core.Tracer) and bool(jnp.any((lengths < 0) | (lengths > t))):
        raise ValueError(f"demo lengths must lie in [0, {t}]")
    if (n + capacity) * t_pad * t_pad >= 2**31:
        # The int32 tables hold at most (N + capacity) T^2 tuples (the unbounded GCBC window).
        raise ValueError("too many slots for int32 sampling tables")
    pad = ((0, capacity), (0, t_pad - t), (0, 0))
    data = RelayData(
        states=jnp.pad(states, pad),
        actions=jnp.pad(actions, pad),
        lengths=jnp.pad(jnp.clip(lengths, 0, t), (0, capacity)),
        cum_low=jnp.zeros((0,), jnp.int32),
        cum_high=jnp.zeros((0,), jnp.int32),
        cum_full=jnp.zeros((0,), jnp.int32),
        cum_pair=jnp.zeros((0,), jnp.int32),
        next_slot=jnp.zeros((), jnp.int32),
        num_rollouts=jnp.zeros((), jnp.int32),
        num_demos=n,
        w_low=w_low,
        w_high=w_high,
        search=search,
    )
    return relay_tables(data)


def append_rollouts(data: RelayData, states: jax.Array, actions: jax.Array, lengths: jax.Array) -> RelayData:
    """Ring-buffer insert of B rollouts into the rollout slots (IRIL), overwriting the oldest ones.

    A rollout is relabelled like a demo: its steps t < length are (s_t, a_t), and goals are states up to
    s_{length-1} (so a_{length-1} is stored but never a target).

    Args:
      data: `RelayData` with capacity >= B.
      states: [T', B, S] time-major rollout states, T' <= data.horizon.
      actions: [T', B, A] rollout actions.
      lengths: [B] int valid steps per rollout (clipped to T').

    Returns:
      `RelayData` with the rollouts written and the tables rebuilt; demos untouched.
    """
    t_roll, b = states.shape[:2]
    chex.assert_rank([states, actions, lengths], [3, 3, 1])
    chex.assert_shape(
        [states, actions, lengths],
        [(t_roll, b, data.states.shape[2]), (t_roll, b, data.actions.shape[2]), (b,)],
    )
    if b > data.capacity:
        # Several rollouts would land on one slot in a single scatter, whose winner is unspecified.
        raise ValueError(f"appending {b} rollouts needs capacity >= {b}, have {data.capacity}")
    if t_roll > data.horizon:
        raise ValueError(f"rollouts of length {t_roll} exceed the slots' horizon {data.horizon}")
    pad = ((0, 0), (0, data.horizon - t_roll), (0, 0))
    new_states = jnp.pad(jnp.swapaxes(states, 0, 1).astype(jnp.float32), pad)
    new_actions = jnp.pad(jnp.swapaxes(actions, 0, 1).astype(jnp.float32), pad)
    slots = data.num_demos + (data.next_slot + jnp.arange(b, dtype=jnp.int32)) % data.capacity
    data = data.replace(
        states=data.states.at[slots].set(new_states),
        actions=data.actions.at[slots].set(new_actions),
        lengths=data.lengths.at[slots].set(jnp.clip(lengths, 0, t_roll).astype(jnp.int32)),
        next_slot=(data.next_slot + b) % data.capacity,
        num_rollouts=jnp.minimum(data.num_rollouts + b, data.capacity),
    )
    return relay_tables(data)


def step_mask(data: RelayData) -> jax.Array:
    """[C, T] float32 mask of valid steps (t < L_n) over demos and filled rollout slots."""
    return (jnp.arange(data.horizon)[None, :] < data.lengths[:, None]).astype(jnp.float32)


def _decode(cum: jax.Array, horizon: int, u: jax.Array, search: str = "scan"):
    """Tuple number u [B] -> (n, t, w) [B]; a bijection from [0, cum[-1]) onto the multiset."""
    i = jnp.searchsorted(cum, u, side="right", method=search).astype(jnp.int32)
    before = jnp.where(i > 0, cum[jnp.maximum(i - 1, 0)], 0)
    return i // horizon, i % horizon, u - before + 1


def _draw(key: jax.Array, cum: jax.Array, horizon: int, batch_size: int, search: str = "scan"):
    # maxval >= 1 keeps randint defined for an empty table; the caller must supply at least one tuple.
    u = jax.random.randint(key, (batch_size,), 0, jnp.maximum(cum[-1], 1), dtype=jnp.int32)
    return _decode(cum, horizon, u, search)


def _table(data: RelayData, window: int | None, default: int, precomputed: jax.Array) -> jax.Array:
    if window is None or window == default:
        return precomputed
    # A window other than the stored ones costs one O(C T) cumsum per call; still exact.
    return _cumulative(_window_counts(data.lengths, data.horizon, window))


def sample_low(key: jax.Array, data: RelayData, batch_size: int, window: int | None = None) -> RelayBatch:
    """B i.i.d. uniform draws from D_l (Algorithm 2): target a_t, goal s_{t+w}, 1 <= w <= W_l.

    Args:
      key: PRNG key.
      data: `RelayData`.
      batch_size: B (static).
      window: W_l; None uses data.w_low's precomputed table.

    Returns:
      `RelayBatch` with target [B, A].
    """
    cum = _table(data, window, data.w_low, data.cum_low)
    n, t, w = _draw(key, cum, data.horizon, batch_size, data.search)
    return RelayBatch(
        state=data.states[n, t], target=data.actions[n, t], goal=data.states[n, t + w], n=n, t=t, w=w
    )


def sample_high(
    key: jax.Array,
    data: RelayData,
    batch_size: int,
    window: int | None = None,
    low_window: int | None = None,
) -> RelayBatch:
    """B i.i.d. uniform draws from D_h (Algorithm 3): target s_{t+min(w, W_l)}, goal s_{t+w}, w <= W_h.

    Args:
      key: PRNG key.
      data: `RelayData`.
      batch_size: B (static).
      window: W_h; None uses data.w_high's precomputed table.
      low_window: W_l capping the subgoal offset; None uses data.w_low.

    Returns:
      `RelayBatch` with target [B, S] (the subgoal).
    """
    cum = _table(data, window, data.w_high, data.cum_high)
    w_l = data.w_low if low_window is None else low_window
    n, t, w = _draw(key, cum, data.horizon, batch_size, data.search)
    return RelayBatch(
        state=data.states[n, t],
        target=data.states[n, t + jnp.minimum(w, w_l)],
        goal=data.states[n, t + w],
        n=n,
        t=t,
        w=w,
    )


def sample_gcbc(
    key: jax.Array, data: RelayData, batch_size: int, relabel: bool = True, window: int | None = None
) -> RelayBatch:
    """B draws for flat goal-conditioned BC: target a_t.

    With relabel, uniform over {(s_t, a_t, s_{t+w}) : 1 <= w <= min(window, L_n - 1 - t)} (window None:
    any later state of the same demo). Without, uniform over steps 0 <= t < L_n - 1 with the demo's final
    state s_{L_n - 1} as goal (w = L_n - 1 - t), the same (n, t) support as the relabelled set.

    Args:
      key: PRNG key.
      data: `RelayData`.
      batch_size: B (static).
      relabel: static flag, see above.
      window: flat relabelling window (ignored without relabel).

    Returns:
      `RelayBatch` with target [B, A].
    """
    if relabel:
        cum = data.cum_full if window is None else _table(data, window, data.w_low, data.cum_low)
        n, t, w = _draw(key, cum, data.horizon, batch_size, data.search)
    else:
        n, t, _ = _draw(key, data.cum_pair, data.horizon, batch_size, data.search)
        w = data.lengths[n] - 1 - t
    return RelayBatch(
        state=data.states[n, t], target=data.actions[n, t], goal=data.states[n, t + w], n=n, t=t, w=w
    )


def _enumerate_np(lengths: np.ndarray, horizon: int, window: int) -> tuple[np.ndarray, ...]:
    w = np.arange(1, window + 1)
    t = np.arange(horizon)
    valid = t[None, :, None] + w[None, None, :] <= np.asarray(lengths)[:, None, None] - 1  # [N, T, W]
    n_idx, t_idx, w_idx = np.nonzero(valid)  # C order: lexicographic in (n, t, w)
    return n_idx, t_idx, w_idx + 1


def relabel_low_np(
    states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, window: int = 30
) -> dict[str, np.ndarray]:
    """Materialised D_l in (n, t, w) order (numpy; small inputs only: memory N T W).

    Args:
      states: [N, T, S]. actions: [N, T, A]. lengths: [N]. window: W_l.

    Returns:
      {"state": [M, S], "target": [M, A], "goal": [M, S], "n", "t", "w": [M]}.
    """
    states, actions = np.asarray(states), np.asarray(actions)
    n, t, w = _enumerate_np(lengths, states.shape[1], window)
    return {"state": states[n, t], "target": actions[n, t], "goal": states[n, t + w], "n": n, "t": t, "w": w}


def relabel_high_np(
    states: np.ndarray, lengths: np.ndarray, w_low: int = 30, w_high: int = 260
) -> dict[str, np.ndarray]:
    """Materialised D_h in (n, t, w) order (numpy; small inputs only: memory N T W_h).

    Args:
      states: [N, T, S]. lengths: [N]. w_low: W_l. w_high: W_h.

    Returns:
      {"state": [M, S], "target": [M, S] subgoal, "goal": [M, S], "n", "t", "w": [M]}.
    """
    states = np.asarray(states)
    n, t, w = _enumerate_np(lengths, states.shape[1], w_high)
    return {
        "state": states[n, t],
        "target": states[n, t + np.minimum(w, w_low)],
        "goal": states[n, t + w],
        "n": n,
        "t": t,
        "w": w,
    }
