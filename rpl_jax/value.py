"""Learned value baseline for NPG/DAPG fine-tuning, as mjrl's `MLPBaseline`.

V(s, g, t) is an MLP (128 x 128 ReLU) on clip(obs, -10, 10) / 10 concatenated with the time features
(t / 1000)^1..4, t the environment step index. The observation already holds the goal (obs is the
policy input, state and goal), so the baseline is goal-conditioned without extra inputs; the time
features make it a function of time-to-go, which the fixed 280-step horizon of RRF needs. It is
regressed on Monte-Carlo discounted returns with Adam (1e-3), minibatch 64, 2 epochs, refit after each
policy step; Adam's moments persist across refits as in mjrl (one optimizer for the whole run).

`make_value(config)` returns pure `(init, predict, fit)`; `fit` loops over shuffled fixed-size
minibatches with `lax.scan`, so it jits once for a given number of samples.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class ValueConfig:
    """Hyperparameters of the value baseline (mjrl MLPBaseline; epochs 2 as mjrl's RL configs).

    Attributes:
      hidden_sizes: widths of the ReLU hidden layers.
      learning_rate: Adam step size.
      batch_size: minibatch size.
      epochs: passes over the samples per `fit`.
      obs_clip: observations are clipped to [-obs_clip, obs_clip] and divided by obs_clip.
      time_scale: time features are (t / time_scale)^1..time_powers.
      time_powers: number of polynomial time features.
    """

    hidden_sizes: tuple[int, ...] = (128, 128)
    learning_rate: float = 1e-3
    batch_size: int = 64
    epochs: int = 2
    obs_clip: float = 10.0
    time_scale: float = 1000.0
    time_powers: int = 4


class ValueMLP(nn.Module):
    """MLP with ReLU hidden layers and a scalar output. [.., F] -> [..]."""

    hidden_sizes: Sequence[int] = (128, 128)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(1)(x)[..., 0]


@flax.struct.dataclass
class ValueState:
    """Value parameters and the Adam state that persists across refits."""

    params: Any
    opt_state: Any


class ValueFns(NamedTuple):
    """Pure functions returned by `make_value`."""

    init: Callable[[jax.Array, int], ValueState]
    predict: Callable[[Any, jax.Array, jax.Array], jax.Array]
    fit: Callable[..., tuple[ValueState, dict[str, jax.Array]]]


def value_features(config: ValueConfig, obs: jax.Array, t: jax.Array) -> jax.Array:
    """mjrl baseline features.

    Args:
      config: ValueConfig.
      obs: [.., O] observations (state and goal).
      t: [..] environment step index of each observation.

    Returns:
      [.., O + time_powers] features clip(obs) / obs_clip and (t / time_scale)^1..time_powers.
    """
    chex.assert_equal_shape_prefix([obs, t], t.ndim)
    chex.assert_rank(obs, t.ndim + 1)
    o = jnp.clip(obs.astype(jnp.float32), -config.obs_clip, config.obs_clip) / config.obs_clip
    s = t.astype(jnp.float32)[..., None] / config.time_scale
    powers = jnp.arange(1, config.time_powers + 1, dtype=jnp.float32)
    return jnp.concatenate([o, jnp.power(s, powers)], axis=-1)


def make_value(config: ValueConfig | None = None) -> ValueFns:
    """Builds the value baseline's pure functions.

    Returns:
      ValueFns with
        init(key, obs_dim) -> ValueState;
        predict(params, obs [.., O], t [..]) -> values [..];
        fit(state, key, obs [M, O], t [M], returns [M], mask [M] | None) -> (state, metrics), with
          metrics "value/loss_before", "value/loss_after" (masked MSE over all valid samples, before
          and after the fit) and "value/rel_error_before", "value/rel_error_after" (mjrl's
          sum(err^2) / sum(returns^2), the denominator floored at the number of valid samples).
    """
    config = ValueConfig() if config is None else config
    model = ValueMLP(hidden_sizes=tuple(config.hidden_sizes))
    optimizer = optax.adam(config.learning_rate)

    def init(key: jax.Array, obs_dim: int) -> ValueState:
        dummy = jnp.zeros((1, obs_dim + config.time_powers), jnp.float32)
        params = model.init(key, dummy)
        return ValueState(params=params, opt_state=optimizer.init(params))

    def predict(params: Any, obs: jax.Array, t: jax.Array) -> jax.Array:
        return model.apply(params, value_features(config, obs, t))

    def fit(
        state: ValueState,
        key: jax.Array,
        obs: jax.Array,
        t: jax.Array,
        returns: jax.Array,
        mask: jax.Array | None = None,
    ) -> tuple[ValueState, dict[str, jax.Array]]:
        chex.assert_rank([obs, t, returns], [2, 1, 1])
        chex.assert_equal_shape_prefix([obs, t, returns], 1)
        m = obs.shape[0]
        mask = jnp.ones((m,), jnp.float32) if mask is None else mask.astype(jnp.float32)
        chex.assert_equal_shape([returns, mask])
        feats = value_features(config, obs, t)
        returns = returns.astype(jnp.float32)
        # A minibatch never larger than the data, so tiny batches still take a step.
        batch_size = min(config.batch_size, m)
        num_batches = m // batch_size

        def errors(params):
            return model.apply(params, feats) - returns

        def masked_mse(err, w):
            return jnp.sum(w * jnp.square(err)) / jnp.maximum(jnp.sum(w), 1.0)

        def rel_error(err):
            # mjrl's ratio, with the returns' scale floored at 1 per sample: with sparse rewards a batch's returns
            # are often all zero, and the plain ratio then reads 1e7 for any nonzero prediction.
            scale = jnp.maximum(jnp.sum(mask * jnp.square(returns)), jnp.maximum(jnp.sum(mask), 1.0))
            return jnp.sum(mask * jnp.square(err)) / scale

        def sgd_step(carry, idx):
            params, opt_state = carry
            w = mask[idx]

            def loss_fn(p):
                return masked_mse(model.apply(p, feats[idx]) - returns[idx], w)

            grads = jax.grad(loss_fn)(params)
            updates, new_opt_state = optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            # Adam moves on momentum even with a zero gradient, so a minibatch of pure padding must
            # leave both the parameters and the moments untouched.
            keep = jnp.sum(w) > 0
            params, opt_state = jax.tree.map(
                lambda new, old: jnp.where(keep, new, old),
                (new_params, new_opt_state),
                (params, opt_state),
            )
            return (params, opt_state), None

        def epoch_batches(k):
            # Valid samples first (random order among them), so padding only fills the last batches.
            order = jnp.argsort(jax.random.uniform(k, (m,)) + 2.0 * (1.0 - mask))
            return order[: num_batches * batch_size].reshape(num_batches, batch_size)

        idx = jax.vmap(epoch_batches)(jax.random.split(key, config.epochs))
        idx = idx.reshape(config.epochs * num_batches, batch_size)

        err_before = errors(state.params)
        (params, opt_state), _ = jax.lax.scan(sgd_step, (state.params, state.opt_state), idx)
        err_after = errors(params)
        metrics = {
            "value/loss_before": masked_mse(err_before, mask),
            "value/loss_after": masked_mse(err_after, mask),
            "value/rel_error_before": rel_error(err_before),
            "value/rel_error_after": rel_error(err_after),
        }
        return ValueState(params=params, opt_state=opt_state), metrics

    return ValueFns(init=init, predict=predict, fit=fit)
