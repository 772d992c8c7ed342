"""Relay imitation learning (paper Eq. 1) and the GCBC baselines of Table 1, by maximum likelihood.

  max_{phi, theta}  E_{(s, a, g) ~ D_l}[log pi_l(a | s, g)] + E_{(s, g_l, g_h) ~ D_h}[log pi_h(g_l | s, g_h)]

with D_l, D_h the relay-relabelled sets of `rpl_jax.relabel`, sampled exactly uniformly inside the
jitted step, Adam with batch 128 and learning rate 0.005 (Appendix A), cosine-decayed by default (`RILConfig`). The two levels are separate
networks and Adam is per-parameter, so one optimiser over the sum is the same as two optimisers.

The baselines use the same code with the flat policy only (the low-level network):
- "gcbc_relabel": (s_t, a_t, s_{t+w}) with w uniform over the flat window (default: the rest of the demo);
- "gcbc": the goal is the demo's final state.

Usage (the driver owns the jit boundary):
  init, train_chunk = make_ril(RILConfig(), PolicyConfig())
  state = jax.jit(init)(key, data)
  chunk = jax.jit(train_chunk, static_argnames="num_steps", donate_argnums=0)
  state, metrics = chunk(state, data, key, num_steps=1000)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rpl_jax.networks import (
    HierarchicalParams,
    PolicyConfig,
    PolicyParams,
    fit_normalizer,
    fit_step,
    gaussian_log_prob,
    high_level_config,
    identity_normalizer,
    init_policy,
    policy_apply,
)
from rpl_jax.relabel import RelayBatch, RelayData, sample_gcbc, sample_high, sample_low, step_mask

_METHODS = ("ril", "gcbc_relabel", "gcbc")
_SCHEDULES = ("cosine", "constant")


@dataclasses.dataclass(frozen=True)
class RILConfig:
    """Imitation settings. The relabelling windows W_l, W_h live in `RelayData` (one source of truth).

    Attributes:
      method: "ril" (bi-level, Eq. 1), "gcbc_relabel" or "gcbc" (flat policy).
      batch_size: tuples per level per step (128 in the paper).
      learning_rate: Adam step size (0.005 in the paper).
      gcbc_window: flat relabelling window of "gcbc_relabel"; None: any later state of the demo.
      normalize_inputs: fit the input normaliser from the demo states in `init` (else identity).
      normalize_high_output: also map the high level's output through the state statistics, so that
        its initial subgoal is the mean state rather than the origin.
      min_scale: floor on normaliser scales (see `fit_normalizer`).
      lr_schedule: "cosine" decays the step size from learning_rate to lr_final x learning_rate over
        decay_steps Adam steps (then holds it); "constant" keeps learning_rate (the paper states only 0.005).
        Decayed, the low level completes the later elements of a sequence from the demos' own subgoals far more
        often than at the constant step size (measured: BENCHMARKS.md, "Table 1", "Why Table 1 was 0 %").
      lr_final: final fraction of the cosine schedule.
      decay_steps: length of the cosine decay; drivers set it to the run's step count (`decaying_over`).
    """

    method: str = "ril"
    batch_size: int = 128
    learning_rate: float = 5e-3
    gcbc_window: int | None = None
    normalize_inputs: bool = True
    normalize_high_output: bool = True
    min_scale: float = 1e-2
    lr_schedule: str = "cosine"
    lr_final: float = 0.01
    decay_steps: int = 20_000

    def __post_init__(self):
        if self.method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {self.method!r}")
        if self.lr_schedule not in _SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {_SCHEDULES}, got {self.lr_schedule!r}")
        if self.decay_steps < 1:
            raise ValueError(f"decay_steps must be >= 1, got {self.decay_steps}")

    def decaying_over(self, steps: int) -> RILConfig:
        """This config with its schedule spanning a run of `steps` Adam steps (unchanged if constant)."""
        if self.lr_schedule == "constant":
            return self
        return dataclasses.replace(self, decay_steps=max(steps, 1))

    def learning_rate_fn(self) -> optax.Schedule | float:
        """Adam's step size: a float (constant) or an optax schedule of the update count."""
        if self.lr_schedule == "constant":
            return self.learning_rate
        return optax.cosine_decay_schedule(self.learning_rate, self.decay_steps, alpha=self.lr_final)


@struct.dataclass
class TrainState:
    """Attributes: params (HierarchicalParams for "ril", PolicyParams for GCBC), opt_state, step []."""

    params: Any
    opt_state: optax.OptState
    step: jax.Array


class RILFunctions(NamedTuple):
    """The pure functions returned by `make_ril` (unpacks as `init, train_chunk`)."""

    init: Callable[[jax.Array, RelayData], TrainState]
    train_chunk: Callable[..., tuple[TrainState, dict[str, jax.Array]]]


def batch_nll(params: PolicyParams, batch: RelayBatch) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Mean negative log-likelihood of the batch's targets, and diagnostics.

    Args:
      params: the policy scored (low level / flat on action targets, high level on subgoal targets).
      batch: `RelayBatch` with state [B, S], target [B, A], goal [B, S].

    Returns:
      (nll [], {"nll", "mse" (mean squared error of the mean, per dimension), "log_std" (mean)}).
    """
    mean, log_std = jax.vmap(policy_apply, in_axes=(None, 0, 0))(params, batch.state, batch.goal)
    nll = -jnp.mean(gaussian_log_prob(mean, log_std, batch.target))
    return nll, {"nll": nll, "mse": jnp.mean((mean - batch.target) ** 2), "log_std": jnp.mean(log_std)}


def _fit(config: RILConfig, policy_config: PolicyConfig, data: RelayData, output: bool):
    if not config.normalize_inputs:
        return identity_normalizer(policy_config)
    s = data.states.shape[-1]
    return fit_normalizer(
        policy_config,
        data.states.reshape(-1, s),
        step_mask(data).reshape(-1),
        fit_output=output,
        min_scale=config.min_scale,
    )


def make_ril(config: RILConfig, policy_config: PolicyConfig, sampler=None) -> RILFunctions:
    """Pure (init, train_chunk) for relay imitation learning or a GCBC baseline.

    Args:
      config: `RILConfig`.
      policy_config: the low-level (flat) policy's config; the high level's is
        `high_level_config(policy_config)`.
      sampler: optional `sampler(key, data) -> batches` replacing the relay sampler of `config.method`: a tuple
        of `RelayBatch`es, (low, high) for "ril" or (flat,) otherwise. Other tuple sources (e.g. the oracle
        segmentation baseline) train through the same loss, optimiser and chunking; `data` is then whatever
        the sampler reads, and `init` still takes the `RelayData` that the normalisers are fitted on.

    Returns:
      RILFunctions(init, train_chunk):
        init(key, data) -> TrainState: fresh policies with normalisers fitted on data's valid states.
        train_chunk(state, data, key, num_steps) -> (state, metrics): num_steps (static) Adam steps under
          lax.scan; metrics are chunk means of "ril/loss", "ril/low_nll", "ril/low_mse", "ril/low_log_std"
          and, for "ril", "ril/high_nll", "ril/high_mse", "ril/high_log_std".
    """
    optimizer = optax.adam(config.learning_rate_fn())
    hierarchical = config.method == "ril"
    high_config = high_level_config(policy_config)

    def init(key: jax.Array, data: RelayData) -> TrainState:
        chex.assert_axis_dimension(data.states, 2, policy_config.obs_dim)
        chex.assert_axis_dimension(data.actions, 2, policy_config.act_dim)
        k_low, k_high = jax.random.split(key)
        params = init_policy(k_low, policy_config, _fit(config, policy_config, data, False))
        if hierarchical:
            high = init_policy(
                k_high, high_config, _fit(config, high_config, data, config.normalize_high_output)
            )
            params = HierarchicalParams(low=params, high=high)
        return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32))

    def loss_fn(params, batches):
        if hierarchical:
            low_nll, low = batch_nll(params.low, batches[0])
            high_nll, high = batch_nll(params.high, batches[1])
            metrics = {f"ril/low_{k}": v for k, v in low.items()}
            metrics |= {f"ril/high_{k}": v for k, v in high.items()}
            loss = low_nll + high_nll
        else:
            loss, low = batch_nll(params, batches[0])
            metrics = {f"ril/low_{k}": v for k, v in low.items()}
        return loss, metrics | {"ril/loss": loss}

    def relay_sample(key, data):
        k_low, k_high = jax.random.split(key)
        b = config.batch_size
        if hierarchical:
            return sample_low(k_low, data, b), sample_high(k_high, data, b)
        relabel = config.method == "gcbc_relabel"
        return (sample_gcbc(k_low, data, b, relabel=relabel, window=config.gcbc_window),)

    sample = relay_sample if sampler is None else sampler

    def train_chunk(
        state: TrainState, data: RelayData, key: jax.Array, num_steps: int
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        def step(state, key):
            batches = sample(key, data)
            grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, batches)
            params, opt_state = fit_step(optimizer, state.params, state.opt_state, grads)
            return TrainState(params=params, opt_state=opt_state, step=state.step + 1), metrics

        state, metrics = jax.lax.scan(step, state, jax.random.split(key, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return RILFunctions(init=init, train_chunk=train_chunk)
