"""Hierarchical imitation with the oracle segmentation of Appendix C.

A demo is split whenever one of the scene elements has moved more than 0.3 since the segment began
(`oracle_segments`); the low level imitates (s_t, a_t) with the next split state as its goal, the high level
outputs that split state (capped at its own relabelled goal s_{t+w}, w <= W_h, as relay relabelling caps its
subgoal at W_l) (`make_oracle_data`, `make_oracle_ril`). It is then fine-tuned by RRF itself (`rrf.make_rrf`,
finetune="low") with the high level resampled every `oracle_period` steps (the mean segment length): the oracle
cannot be queried at test time, so a fixed period is the execution rule (the paper does not say what it used).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rpl_jax.kitchen_rules import ELEMENTS, ELEMENT_INDICES
from rpl_jax.networks import PolicyConfig
from rpl_jax.relabel import RelayBatch, RelayData, sample_gcbc, sample_high
from rpl_jax.ril import RILConfig, RILFunctions, TrainState, make_ril

# Appendix C: "microwave, kettle, light switch, burners, slide cabinet, hinge cabinet": every scene element.
ORACLE_ELEMENTS = ELEMENTS


def oracle_segments(states: np.ndarray, length: int | None = None, threshold: float = 0.3,
                    elements: tuple[str, ...] = ORACLE_ELEMENTS) -> np.ndarray:
    """Split points of one demo by the oracle of Appendix C.

    A segment begins at b_j; it ends at the first t > b_j where some element e has moved more than
    `threshold` since then, ||s_t[idx_e] - s_{b_j}[idx_e]||_2 > threshold, and the next segment begins there.
    The demo's last state always ends the last segment.

    Args:
      states: [T, S] demo states (host array).
      length: valid steps L (None: T).
      threshold: epsilon (0.3).
      elements: the elements watched (default: all of ELEMENTS, the paper's list).

    Returns:
      [M + 1] int boundaries 0 = b_0 < b_1 < ... < b_M = L - 1 (just [0] for L = 1); segment j is
      steps b_j..b_{j+1} - 1 and its subgoal is s_{b_{j+1}}.
    """
    states = np.asarray(states, np.float64)
    length = states.shape[0] if length is None else int(length)
    if not 1 <= length <= states.shape[0]:
        raise ValueError(f"length must lie in [1, {states.shape[0]}], got {length}")
    idx = [list(ELEMENT_INDICES[e]) for e in elements]
    bounds, anchor = [0], 0
    for t in range(1, length):
        moved = max(np.linalg.norm(states[t, i] - states[anchor, i]) for i in idx)
        if moved > threshold:
            bounds.append(t)
            anchor = t
    if bounds[-1] != length - 1:
        bounds.append(length - 1)
    return np.asarray(bounds, np.int64)


def oracle_next_split(states: np.ndarray, lengths: np.ndarray, threshold: float = 0.3) -> np.ndarray:
    """[N, T, S], [N] -> [N, T] int32: for t < L_n - 1 the index of the segment end after t (the subgoal's
    index), b_{j+1} for b_j <= t < b_{j+1}; entries t >= L_n - 1 hold max(L_n - 1, 0) (never sampled)."""
    states = np.asarray(states)
    n, t_len = states.shape[:2]
    out = np.zeros((n, t_len), np.int32)
    for i in range(n):
        length = int(lengths[i])
        if length < 1:
            continue
        bounds = oracle_segments(states[i], length, threshold)
        t = np.arange(t_len)
        nxt = bounds[np.minimum(np.searchsorted(bounds, t, side="right"), len(bounds) - 1)]
        out[i] = np.where(t < length - 1, nxt, length - 1)
    return out


@struct.dataclass
class OracleData:
    """Relay data and the oracle's subgoal table.

    Attributes:
      relay: `RelayData` of the demos (its (n, t, w) samplers draw the tuples; rollout slots stay empty).
      next_split: [C, T] int32 `oracle_next_split` of every slot (0 for empty ones).
      mean_segment: [] float32 mean oracle segment length over the demos.
    """

    relay: RelayData
    next_split: jax.Array
    mean_segment: jax.Array


def make_oracle_data(relay: RelayData, threshold: float = 0.3) -> OracleData:
    """Host-side: the oracle segmentation of every demo of `relay` (numpy; call outside jit)."""
    states = np.asarray(relay.states)
    lengths = np.asarray(relay.lengths)
    nxt = oracle_next_split(states, lengths, threshold)
    seg = [np.diff(oracle_segments(states[i], int(lengths[i]), threshold))
           for i in range(relay.num_demos) if lengths[i] > 1]
    mean = float(np.mean(np.concatenate(seg))) if seg else 1.0
    return OracleData(relay=relay, next_split=jnp.asarray(nxt), mean_segment=jnp.float32(mean))


def oracle_period(data: OracleData, num_steps: int | None = None) -> int:
    """The execution period of the oracle policy's high level: the mean segment length, rounded, at least 1
    (and at most `num_steps`)."""
    h = max(1, round(float(data.mean_segment)))
    return h if num_steps is None else min(h, num_steps)


def sample_oracle_low(key: jax.Array, data: OracleData, batch_size: int) -> RelayBatch:
    """B draws (s_t, a_t, goal s_{next split after t}), (n, t) uniform over 0 <= t < L_n - 1."""
    rb = sample_gcbc(key, data.relay, batch_size, relabel=False)
    end = data.next_split[rb.n, rb.t]
    return rb.replace(goal=data.relay.states[rb.n, end], w=end - rb.t)


def sample_oracle_high(key: jax.Array, data: OracleData, batch_size: int, window: int | None = None) -> RelayBatch:
    """B draws (s_t, subgoal s_{min(next split, t + w)}, goal s_{t+w}), (n, t, w) uniform over D_h (w <= W_h)."""
    rb = sample_high(key, data.relay, batch_size, window=window)
    sub = jnp.minimum(data.next_split[rb.n, rb.t], rb.t + rb.w)
    return rb.replace(target=data.relay.states[rb.n, sub])


def make_oracle_ril(config: RILConfig, policy_config: PolicyConfig) -> RILFunctions:
    """Hierarchical imitation from the oracle segmentation: `ril`'s Eq. 1 loss, optimiser and init on the oracle
    tuples instead of the relay-relabelled ones.

    Returns:
      RILFunctions(init(key, data: OracleData) -> TrainState, train_chunk(state, data, key, num_steps) ->
      (state, metrics)), metrics as `ril.make_ril`'s for method "ril".
    """
    config = dataclasses.replace(config, method="ril")

    def sample(key: jax.Array, data: OracleData):
        k_low, k_high = jax.random.split(key)
        return (sample_oracle_low(k_low, data, config.batch_size),
                sample_oracle_high(k_high, data, config.batch_size))

    base = make_ril(config, policy_config, sampler=sample)

    def init(key: jax.Array, data: OracleData) -> TrainState:
        return base.init(key, data.relay)

    return RILFunctions(init=init, train_chunk=base.train_chunk)
