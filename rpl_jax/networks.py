"""Gaussian MLP policies and the bi-level relay policy (paper Sec. 4.1 and Appendix A).

Both levels are mjrl-style diagonal Gaussians: an MLP (2 x 256 ReLU by default) maps the normalised
input concat(state [S], goal [G]) to the action mean, and a state-independent log-std parameter
(init 0, floored at min_log_std = -3) gives the spread. The last layer's weights are scaled by 1e-2 so
the initial mean is near zero, and there is no tanh squashing (evaluation uses the mean).

- low level pi_l(a [A=9] | s, g): g is the subgoal commanded by the high level; the flat policy of the
  GCBC/BC baselines is this same network conditioned on the final goal;
- high level pi_h(subgoal [S] | s, g): outputs an absolute 30-D state, resampled every H = 30 steps and
  held fixed in between (`hierarchical_act`).

Normalisation. Each policy carries a `Normalizer` of constants next to its trainable flax params:
the input is mapped to (x - in_shift) / in_scale before the MLP, and the Gaussian is mapped to
out_shift + out_scale * y after it (mean scaled, log-std shifted by log(out_scale)). The default is the
identity. `fit_normalizer` sets them from demo states; RIL uses the output map only for the high level,
whose output is a state, so the low level's log-std keeps mjrl's meaning (the action's own scale). The
normaliser goes through `stop_gradient`, so its gradient is exactly zero: Adam leaves it untouched and
NPG's natural direction has no component along it. Train or fine-tune `PolicyParams` as a whole.

All functions are written for one example ([S], [G] -> [A]); leading batch axes broadcast through the
network, but callers that need per-example keys should `vmap`. `relay_act_fn` and `flat_act_fn` give either kind
of policy as one world's act in the rollouts' protocol (`ActFn`), which the MJX rollouts (`rollout`) and the C
MuJoCo ones (`c_rollout`) step.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Static shape and init of one Gaussian MLP policy.

    Attributes:
      hidden: widths of the ReLU hidden layers.
      obs_dim: S, the state size.
      goal_dim: G, the goal size (a goal is a state here, so G = S).
      act_dim: A, the output size (9 for the low level; S for the high level, see `high_level_config`).
      init_log_std: initial value of the state-independent log-std parameter.
      min_log_std: floor on the log-std parameter (mjrl's min_log_std).
      low_sees_goal: (a relay low level only) its input is [state, subgoal, goal] instead of [state, subgoal]:
        a low level conditioned on the compound goal too (a distillation student's option,
        `DistillConfig.goal_input`; the paper's low level sees the subgoal only). goal_dim stays G.
    """

    hidden: tuple[int, ...] = (256, 256)
    obs_dim: int = 30
    goal_dim: int = 30
    act_dim: int = 9
    init_log_std: float = 0.0
    min_log_std: float = -3.0
    low_sees_goal: bool = False


def input_dim(config: PolicyConfig) -> int:
    """The MLP's input size: S + G, or S + 2G for a low level that also sees the goal."""
    return config.obs_dim + config.goal_dim * (2 if config.low_sees_goal else 1)


def high_level_config(config: PolicyConfig) -> PolicyConfig:
    """The high-level config matching a low-level one: it outputs a subgoal of the low level's goal size."""
    return dataclasses.replace(config, act_dim=config.goal_dim, low_sees_goal=False)


@struct.dataclass
class Normalizer:
    """Affine constants around the MLP (not trained).

    Attributes:
      in_shift, in_scale: [S + G], input x -> (x - in_shift) / in_scale.
      out_shift, out_scale: [A], output mean -> out_shift + out_scale * mean, log_std -> log_std +
        log(out_scale).
    """

    in_shift: jax.Array
    in_scale: jax.Array
    out_shift: jax.Array
    out_scale: jax.Array


@struct.dataclass
class PolicyParams:
    """One policy: trainable flax params, normaliser constants, and (static) its config.

    Attributes:
      net: flax params of `GaussianMLP` ({"hidden_i", "mean", "log_std"}).
      normalizer: `Normalizer`; its gradient is zero by construction.
      config: the `PolicyConfig` (a static pytree field, so jit specialises on it).
    """

    net: Any
    normalizer: Normalizer
    config: PolicyConfig = struct.field(pytree_node=False)


@struct.dataclass
class HierarchicalParams:
    """The relay policy: `low` is pi_l(a | s, subgoal), `high` is pi_h(subgoal | s, goal)."""

    low: PolicyParams
    high: PolicyParams


class GaussianMLP(nn.Module):
    """MLP mean and a state-independent log-std, on already normalised inputs [..., S + G]."""

    hidden: tuple[int, ...]
    out_dim: int
    init_log_std: float

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, name=f"hidden_{i}")(x))
        # mjrl multiplies the last layer's init by 1e-2 so the initial policy is near-deterministic-zero
        # in mean (std 1e-2 of lecun_normal = variance scale 1e-4).
        mean = nn.Dense(
            self.out_dim,
            kernel_init=nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal"),
            name="mean",
        )(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.out_dim,))
        return mean, log_std


def _module(config: PolicyConfig) -> GaussianMLP:
    return GaussianMLP(hidden=tuple(config.hidden), out_dim=config.act_dim, init_log_std=config.init_log_std)


def identity_normalizer(config: PolicyConfig) -> Normalizer:
    """The identity `Normalizer` for `config`."""
    d_in = input_dim(config)
    return Normalizer(
        in_shift=jnp.zeros((d_in,), jnp.float32),
        in_scale=jnp.ones((d_in,), jnp.float32),
        out_shift=jnp.zeros((config.act_dim,), jnp.float32),
        out_scale=jnp.ones((config.act_dim,), jnp.float32),
    )


def fit_normalizer(
    config: PolicyConfig,
    states: jax.Array,
    weights: jax.Array | None = None,
    fit_output: bool = False,
    min_scale: float = 1e-2,
) -> Normalizer:
    """Normaliser from (weighted) state statistics; goals and subgoals are states, so they share them.

    Args:
      config: the policy config; requires obs_dim == goal_dim == S (and act_dim == S if fit_output).
      states: [M, S] states.
      weights: [M] float32 0/1 mask (or weights) of valid rows; None means all rows.
      fit_output: also set the output map from the same statistics (for the high level, whose output is a
        state); otherwise the output map is the identity.
      min_scale: floor on every scale: kitchen state dimensions that never move in the demos have zero
        variance, and dividing by it would blow up any rollout state that moves them.

    Returns:
      The `Normalizer`.
    """
    s = states.shape[-1]
    if config.obs_dim != s or config.goal_dim != s:
        raise ValueError(f"fit_normalizer needs obs_dim == goal_dim == {s}, got {config}")
    states = states.astype(jnp.float32)
    w = jnp.ones(states.shape[:1], jnp.float32) if weights is None else weights.astype(jnp.float32)
    total = jnp.maximum(w.sum(), 1.0)
    mean = (w[:, None] * states).sum(0) / total
    var = (w[:, None] * (states - mean) ** 2).sum(0) / total
    scale = jnp.maximum(jnp.sqrt(var), min_scale)
    norm = identity_normalizer(config).replace(
        in_shift=jnp.concatenate([mean, mean]), in_scale=jnp.concatenate([scale, scale])
    )
    if fit_output:
        if config.act_dim != s:
            raise ValueError(f"fit_output needs act_dim == {s}, got {config.act_dim}")
        norm = norm.replace(out_shift=mean, out_scale=scale)
    return norm


def init_policy(key: jax.Array, config: PolicyConfig, normalizer: Normalizer | None = None) -> PolicyParams:
    """Fresh `PolicyParams` (identity normaliser unless one is given)."""
    x = jnp.zeros((input_dim(config),), jnp.float32)
    net = _module(config).init(key, x)["params"]
    norm = identity_normalizer(config) if normalizer is None else normalizer
    return PolicyParams(net=net, normalizer=norm, config=config)


def init_hierarchical(
    key: jax.Array,
    config: PolicyConfig,
    low_normalizer: Normalizer | None = None,
    high_normalizer: Normalizer | None = None,
) -> HierarchicalParams:
    """Fresh bi-level params; `config` is the low level's, the high level's is `high_level_config(config)`."""
    k_low, k_high = jax.random.split(key)
    return HierarchicalParams(
        low=init_policy(k_low, config, low_normalizer),
        high=init_policy(k_high, high_level_config(config), high_normalizer),
    )


def policy_apply(params: PolicyParams, state: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Gaussian of one policy.

    Args:
      params: `PolicyParams`.
      state: [S] (leading batch axes broadcast).
      goal: [G].

    Returns:
      (mean [A], log_std [A]) of the output distribution (after the output map).
    """
    config = params.config
    norm = jax.lax.stop_gradient(params.normalizer)
    x = jnp.concatenate([state, goal], axis=-1).astype(jnp.float32)
    x = (x - norm.in_shift) / norm.in_scale
    mean, log_std = _module(config).apply({"params": params.net}, x)
    # The floor acts in the forward pass too, so a policy whose parameter was pushed below it (e.g. by an
    # NPG step before `clamp_log_std`) still never becomes sharper than mjrl's.
    log_std = jnp.maximum(log_std, config.min_log_std)
    mean = norm.out_shift + norm.out_scale * mean
    log_std = jnp.broadcast_to(log_std + jnp.log(norm.out_scale), mean.shape)
    return mean, log_std


def set_log_std(params: PolicyParams, log_std: float) -> PolicyParams:
    """`params` with every entry of its log-std parameter set to `log_std` (floored at min_log_std): the
    exploration noise fine-tuning starts from, whatever imitation learned."""
    net = dict(params.net)
    net["log_std"] = jnp.full_like(net["log_std"], log_std)
    # Keep the container type (FrozenDict or dict): lax.scan carries need the treedef unchanged.
    return clamp_log_std(params.replace(net=net if isinstance(params.net, dict) else type(params.net)(net)))


def fit_step(optimizer: optax.GradientTransformation, params, opt_state: optax.OptState, grads):
    """One step of a supervised policy fit (RIL's imitation, the distillation): the optimizer's update, then
    mjrl's projection of log-std onto its floor (`clamp_log_std`). Returns (params, opt_state)."""
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return clamp_log_std(optax.apply_updates(params, updates)), opt_state


def clamp_log_std(params: PolicyParams | HierarchicalParams) -> PolicyParams | HierarchicalParams:
    """Project the log-std parameter(s) onto [min_log_std, inf), as mjrl does after every update.

    Without it the parameter could sink below the floor, where `policy_apply`'s maximum has zero gradient
    and it could never come back.
    """
    if isinstance(params, HierarchicalParams):
        return params.replace(low=clamp_log_std(params.low), high=clamp_log_std(params.high))
    net = dict(params.net)
    net["log_std"] = jnp.maximum(net["log_std"], params.config.min_log_std)
    if not isinstance(params.net, dict):  # keep a FrozenDict a FrozenDict: scan carries need equal treedefs
        net = type(params.net)(net)
    return params.replace(net=net)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(log_std)^2)), summed over the last axis: [..., A] -> [...]."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """A draw from the diagonal Gaussian: [..., A]."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def gaussian_kl(mean0: jax.Array, log_std0: jax.Array, mean1: jax.Array, log_std1: jax.Array) -> jax.Array:
    """KL(N0 || N1) between diagonal Gaussians, summed over the last axis: [..., A] -> [...]."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the diagonal Gaussian, summed over the last axis: [..., A] -> [...]."""
    return jnp.sum(log_std + 0.5 * (_LOG_2PI + 1.0), axis=-1)


def policy_sample(
    params: PolicyParams, key: jax.Array, state: jax.Array, goal: jax.Array, deterministic: bool = False
) -> tuple[jax.Array, jax.Array]:
    """One action of a flat (or one level's) policy with its log-probability under the policy.

    Args:
      params: `PolicyParams`.
      key: PRNG key (unused if deterministic).
      state: [S].
      goal: [G].
      deterministic: static flag; the mean instead of a sample (evaluation).

    Returns:
      (action [A], log_prob []).
    """
    x, mean, log_std = _policy_draw(params, key, state, goal, deterministic)
    return x, gaussian_log_prob(mean, log_std, x)


def _policy_draw(params: PolicyParams, key: jax.Array, state: jax.Array, goal: jax.Array,
                 deterministic: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(action [A], mean [A], log_std [A]): the draw shared by the `*_sample` and `*_act` functions."""
    mean, log_std = policy_apply(params, state, goal)
    return (mean if deterministic else gaussian_sample(key, mean, log_std)), mean, log_std


def policy_act(
    params: PolicyParams, key: jax.Array, state: jax.Array, goal: jax.Array, deterministic: bool = False
) -> jax.Array:
    """One action of a flat (or one level's) policy: the mean if deterministic, else a sample.

    Args:
      params: `PolicyParams`.
      key: PRNG key (unused if deterministic).
      state: [S].
      goal: [G].
      deterministic: static flag; evaluation uses the mean.

    Returns:
      [A] action.
    """
    # Not `policy_sample(...)[0]`: called outside jit (rendering, examples) that would compute the unused
    # log-probability eagerly; under jit XLA drops it either way.
    return _policy_draw(params, key, state, goal, deterministic)[0]


def hierarchical_sample(
    params: HierarchicalParams,
    key: jax.Array,
    state: jax.Array,
    goal: jax.Array,
    t: jax.Array,
    current_subgoal: jax.Array,
    high_period: int = 30,
    deterministic: bool | tuple[bool, bool] = False,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """One step of the relay policy with both levels' log-probabilities (what the rollouts record for NPG).

    Args and the subgoal rule as `hierarchical_act`.

    Returns:
      (action [A], subgoal [S], log_prob [] of the action under the low level, high_log_prob [] of the subgoal
      under the high level at steps where it was resampled, else 0).
    """
    (action, subgoal), (low, high, is_high) = _relay_draw(params, key, state, goal, t, current_subgoal, high_period,
                                                          deterministic)
    _, low_mean, low_log_std = low
    proposal, high_mean, high_log_std = high
    log_prob = gaussian_log_prob(low_mean, low_log_std, action)
    return action, subgoal, log_prob, jnp.where(is_high, gaussian_log_prob(high_mean, high_log_std, proposal), 0.0)


def _relay_draw(params, key, state, goal, t, current_subgoal, high_period, deterministic):
    """The relay step shared by `hierarchical_sample` and `hierarchical_act`, without log-probabilities.

    Returns ((action [A], subgoal [S]), (low draw, high draw, is_high [])) with each draw as `_policy_draw`'s.
    """
    det_high, det_low = deterministic if isinstance(deterministic, tuple) else (deterministic, deterministic)
    k_high, k_low = jax.random.split(key)
    # The high level is evaluated every step and selected with `where` rather than `lax.cond`: under
    # vmap over rollouts cond becomes a select anyway, and the extra MLP call is cheap.
    high = _policy_draw(params.high, k_high, state, goal, det_high)
    is_high = t % high_period == 0
    subgoal = jnp.where(is_high, high[0], current_subgoal)
    low = _policy_draw(params.low, k_low, state, low_level_goal(params, subgoal, goal), det_low)
    return (low[0], subgoal), (low, high, is_high)


def low_level_goal(params: HierarchicalParams, subgoal: jax.Array, goal: jax.Array) -> jax.Array:
    """What the low level is conditioned on beside the state: the subgoal [..., G], or [subgoal, goal]
    [..., 2G] for a low level that also sees the goal (`PolicyConfig.low_sees_goal`; static, so jit-safe)."""
    if params.low.config.low_sees_goal:
        return jnp.concatenate([subgoal, jnp.broadcast_to(goal, subgoal.shape)], axis=-1)
    return subgoal


def with_goal_input(params: HierarchicalParams) -> HierarchicalParams:
    """The same relay policy with a low level that also sees the goal, acting exactly as before: the first layer
    gets zero weights for the goal's inputs, which are normalised with the high level's goal statistics (so a
    trained student's goal inputs are on the scale of its state inputs). A policy that sees it already is
    returned as it is."""
    low = params.low
    if low.config.low_sees_goal:
        return params
    s, g = low.config.obs_dim, low.config.goal_dim
    name = "hidden_0" if low.config.hidden else "mean"  # the layer that reads the input
    layer = dict(low.net[name])
    layer["kernel"] = jnp.concatenate([layer["kernel"], jnp.zeros((g,) + layer["kernel"].shape[1:],
                                                                  layer["kernel"].dtype)], axis=0)  # [S + 2G, W]
    net = dict(low.net)
    net[name] = layer if isinstance(low.net[name], dict) else type(low.net[name])(layer)
    net = net if isinstance(low.net, dict) else type(low.net)(net)  # the container type kept, as in set_log_std
    high_norm = params.high.normalizer
    norm = low.normalizer.replace(
        in_shift=jnp.concatenate([low.normalizer.in_shift, high_norm.in_shift[s:s + g]]),
        in_scale=jnp.concatenate([low.normalizer.in_scale, high_norm.in_scale[s:s + g]]))
    config = dataclasses.replace(low.config, low_sees_goal=True)
    return params.replace(low=PolicyParams(net=net, normalizer=norm, config=config))


def hierarchical_act(
    params: HierarchicalParams,
    key: jax.Array,
    state: jax.Array,
    goal: jax.Array,
    t: jax.Array,
    current_subgoal: jax.Array,
    high_period: int = 30,
    deterministic: bool | tuple[bool, bool] = False,
) -> tuple[jax.Array, jax.Array]:
    """One step of the relay policy: a new subgoal when t % high_period == 0, then a low-level action.

    Args:
      params: `HierarchicalParams`.
      key: PRNG key.
      state: [S] current state.
      goal: [G] high-level (final) goal.
      t: [] int32 time step within the episode.
      current_subgoal: [S] subgoal held since the last resample (ignored when t % high_period == 0).
      high_period: H, steps between high-level decisions (30 in the paper).
      deterministic: static flag; use both levels' means. A pair (high, low) sets each level apart (the
        exploration-gap benchmark acts with one level's mean and the other's samples; training rollouts with
        `high_rollout="mean"` use (True, False)).

    Returns:
      (action [A], subgoal [S]) where subgoal is the one the action was conditioned on, to be passed back
      as current_subgoal on the next step.
    """
    # Not `hierarchical_sample`: outside jit that would compute both unused log-probabilities eagerly.
    return _relay_draw(params, key, state, goal, t, current_subgoal, high_period, deterministic)[0]


# act(key, state [S], goal [G], t [], subgoal [G]) -> (action [A], subgoal [G], log_prob [], high_log_prob [])
ActFn = Callable[[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array], tuple[jax.Array, ...]]


def relay_act_fn(params: HierarchicalParams, high_period: int, deterministic: bool = False,
                 high_mean: bool = False) -> ActFn:
    """One world's act of the relay policy in the rollouts' act protocol (`ActFn`, the one `rollout`'s MJX
    rollouts and `c_rollout.sample_step` step): a new subgoal at t % high_period == 0, the low level acting on the
    subgoal in force; high_mean: the high level proposes its mean while the low level samples."""
    def act(key, state, goal, t, subgoal):
        # `hierarchical_sample`, so acting here and through `hierarchical_act` is one function.
        return hierarchical_sample(params, key, state, goal, t, subgoal, high_period,
                                   (deterministic or high_mean, deterministic))

    return act


def flat_act_fn(params: PolicyParams, deterministic: bool = False) -> ActFn:
    """One world's act of a flat goal-conditioned policy in the rollouts' act protocol; its subgoal is the goal."""
    def act(key, state, goal, t, subgoal):
        del t, subgoal
        action, logp = policy_sample(params, key, state, goal, deterministic)
        return action, goal, logp, jnp.zeros((), jnp.float32)

    return act
