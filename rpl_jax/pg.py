"""The one policy-gradient module: mjrl's NPG / DAPG step and value baseline, and the level update on them.

RRF (`rrf`, paper Sec. 4.3) and every fine-tuning baseline (`baselines`) train their policies with this module;
what differs between them is which trajectories, rewards and demos they hand it. In order:

* the NPG / DAPG step (paper Eq. 2-3): `NPGConfig`, `gae`, `whiten`, `make_fisher_vector_product`,
  `conjugate_gradient`, `dapg_lambda`, `npg_update`;
* the value baseline: `ValueConfig`, `ValueState`, `make_value` (`init`, `predict`, `fit`);
* the method interface and config checks: `Functions`, `LevelSettings`, `rollout_key`, `check_choice`,
  `check_sizes`, `batch_goal`, `obs_apply`, `demo_batch`;
* rewards: `low_reward`, `segment_rewards`, `progress_reward`, `goal_reward`;
* level batches: `LevelBatch`, `segment_layout`, `segment_batch`, `semi_mdp_rewards`, `decision_batch`;
* the level update: `level_update`;
* metrics: `mean_reward`, `mean_return`, `mean_segment_return`, `episode_metrics`, `high_level_metrics`.

NPG / DAPG step. It follows mjrl's `NPG` / `DAPG` (aravindr93/mjrl, which the paper says its NPG is based on):

* advantages by GAE (gamma 0.995, lambda 0.97), whitened;
* vanilla gradient g = E[grad log pi(a|s) A], plus, for DAPG, lambda_k E_D[grad log pi(a_demo|s_demo)]
  (Eq. 2 for the low level, Eq. 3 for the high level: the same update applied to either policy);
* natural direction x = F^-1 g by 10 conjugate-gradient steps, F the Hessian of the mean
  KL(old || new) at the current parameters (on-policy samples only) plus damping;
* normalized step alpha = sqrt(delta / g^T x), no line search, so that the KL after the step is
  about delta / 2.

The policy is any diagonal Gaussian `apply_fn(params, obs) -> (mean [.., A], log_std [.., A])`; the observation can
be a concatenation of state and goal, the step does not look inside it. `npg_update` is meant to be jitted by the
caller with `config` and `apply_fn` static.

Value baseline, as mjrl's `MLPBaseline`. V(s, g, t) is an MLP (128 x 128 ReLU) on clip(obs, -10, 10) / 10
concatenated with the time features (t / time_scale)^1..4, t the step index. The observation already holds the goal
(obs is the policy input, state and goal), so the baseline is goal-conditioned without extra inputs; the time
features make it a function of time-to-go, which the fixed horizon of RRF needs. It is regressed on Monte-Carlo
discounted returns with Adam (1e-3), minibatch 64, 2 epochs, refit after each policy step; Adam's moments persist
across refits as in mjrl (one optimizer for the whole run). `make_value(config)` returns pure `(init, predict,
fit)`; `fit` loops over shuffled fixed-size minibatches with `lax.scan`, so it jits once for a given number of
samples.

Levels. A *level* is one diagonal-Gaussian policy pi(a | o), o = concat(state, goal), trained on B trajectories of
T steps. Arrays are time-major: [T, B, ...]. The levels in this code base:

* a low level (RPL's, HIRO's) or a flat policy: one step per env step; `segment_batch` (each H-step segment is one
  episode of the level; a flat policy is the case H = T);
* a high level: one step per H-step decision, a semi-MDP; `decision_batch` / `semi_mdp_rewards`.

`level_update` is the one update (NPG-RPL, DAPG-RPL, IRIL-RPL and the baselines all go through it):

    V_t     = V_phi(o_t, tau_t),  V_T = 0           tau_t: the value's time feature (steps to go)
    delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t     d_t = 1: nothing is bootstrapped past step t
    A_t     = delta_t + gamma lambda (1 - d_t) A_{t+1}    (GAE, `gae`)
    R_t     = r_t + gamma (1 - d_t) R_{t+1}            (the value's Monte-Carlo target)
    g       = E_pi[grad log pi(a_t | o_t) A~_t] + lambda_k E_D[grad log pi(a | o)]   (A~: whitened A; the demo
              term only with demos: DAPG, Eq. 2-3)
    theta'  = theta + sqrt(delta / g^T F^-1 g) F^-1 g   (`npg_update`, F the Fisher of the on-policy samples)
    phi'    = Adam fit of V_phi to R on the valid samples   (`make_value`)
    log sigma' = max(log sigma', min_log_std)          (`networks.clamp_log_std`)

Semi-MDP high level (J = ceil(T / H) decisions at t_j = j H): decision j's reward is
R_j = sum_{k < H} gamma^k r_h(t_j + k) and decisions are discounted by gamma^H, so the high level optimises the
same per-step discounted objective a flat policy would; the last decision is terminal.

PRNG keys: every method's train_iteration(state, K) is update(state, rollout of `rollout_key(K)`, K). The rollout
key is split(K)[0], which under JAX's default partitionable threefry is split(K, n)[0] for every n; the update
draws from the other keys of split(K, n) (RRF n = 2, the baselines n = 3; each method's update says which part is
drawn from which). `level_update` takes the key of its value refit; demo batches are drawn by the caller.

Everything here is pure and unjitted; the policy is applied through `obs_apply` (a module-level function, so jitting
`npg_update` with it static shares one trace).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, NamedTuple, get_args

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from rpl_jax.kitchen_rules import ELEMENTS, ELEMENT_INDICES, Goal
from rpl_jax.networks import PolicyParams, clamp_log_std, policy_apply
from rpl_jax.relabel import RelayBatch
from rpl_jax.rollout import Rollout

# ---------------------------------------------------------------------------------------------------------
# NPG / DAPG step: settings


ApplyFn = Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]

_LOG_2PI = float(jnp.log(2.0 * jnp.pi))


@dataclasses.dataclass(frozen=True)
class NPGConfig:
    """Hyperparameters of the NPG / DAPG update (defaults: mjrl, and the paper for DAPG).

    Attributes:
      delta: normalized step size (mjrl `normalized_step_size`); the KL after a step is about
        delta / 2. mjrl's default is 0.01, the DAPG paper's configs use 0.05.
      cg_iters: conjugate-gradient iterations.
      cg_damping: Tikhonov damping added to the Fisher-vector product.
      cg_residual_tol: CG stops once r.r falls below this (mjrl 1e-10).
      cg_x0_from_grad: start CG from g instead of zero. mjrl's npg_cg.py/dapg.py pass x_0 = g;
        the default here starts from zero because then every CG iterate satisfies
        x^T F x = g^T x exactly, which makes the KL of the normalized step land on delta / 2 even
        when 10 iterations have not converged.
      gamma: discount for `gae` (paper: 0.995).
      gae_lambda: GAE lambda (mjrl configs: 0.97).
      whiten_advantages: whiten advantages (mjrl always does) inside `npg_update`.
      dapg_lambda0: demo weight lambda_0 of the schedule lambda_k = lambda_0 * lambda_1^k.
        The paper's value (lambda_l = lambda_h = 1e-4) is the default; mjrl's default is 1.0.
      dapg_lambda1: per-iteration decay lambda_1 (paper: constant weight, so 1.0; mjrl: 0.95).
      dapg_weighting: how lambda_k enters the gradient.
        "mean" (paper, Eq. 2-3): g = mean_on[grad log pi * A] + lambda_k * mean_D[grad log pi];
        lambda_k weighs two expectations, independent of how many samples either side has.
        "mjrl" (dapg.py): every demo sample is given the advantage lambda_k and summed with the
        on-policy samples, all divided by the on-policy count, i.e. the demo mean is weighted by
        lambda_k * N_demo / N_on. With this mode N_demo is the number of valid samples passed in
        `demo_batch`, so the weight depends on the demo minibatch size.
        (mjrl also scales both parts by 1e-2 and divides the whitened advantages once more by their
        std; neither changes the direction or the normalized step, so neither is reproduced.)
    """

    delta: float = 0.01
    cg_iters: int = 10
    cg_damping: float = 1e-4
    cg_residual_tol: float = 1e-10
    cg_x0_from_grad: bool = False
    gamma: float = 0.995
    gae_lambda: float = 0.97
    whiten_advantages: bool = True
    dapg_lambda0: float = 1e-4
    dapg_lambda1: float = 1.0
    dapg_weighting: Literal["mean", "mjrl"] = "mean"


# ---------------------------------------------------------------------------------------------------------
# Advantages


def gae(
    rewards: jax.Array,
    values: jax.Array,
    dones: jax.Array,
    gamma: float = 0.995,
    lam: float = 0.97,
    truncations: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation and discounted returns, by a reverse `lax.scan`.

    Conventions follow mjrl's `compute_advantages` / `compute_returns`:
    * `dones[t] = 1` means the episode terminated after step t: nothing is bootstrapped past it.
    * A path cut at the end of the arrays bootstraps the advantage with `values[T]`, which the caller
      supplies (mjrl uses V of the last observed state, i.e. `values[T] = values[T - 1]`; pass 0 for
      a terminated path).
    * `truncations[t] = 1` (optional) cuts a path inside the arrays (auto-reset); the successor
      state was not observed, so the advantage bootstraps with `values[t]`, as mjrl does at a path end.
    * Returns are Monte-Carlo discounted rewards-to-go that stop at dones, truncations and the end
      of the arrays without bootstrapping: mjrl fits its baseline to exactly these, and with time
      features they are the correct target of a fixed-horizon task such as RPL's 280-step episodes.

    Args:
      rewards: [T, B] rewards.
      values: [T + 1, B] baseline values of the states at t = 0..T-1 and, at index T, the bootstrap
        value for the path end.
      dones: [T, B] float 0/1 terminations.
      gamma: discount.
      lam: GAE lambda.
      truncations: optional [T, B] float 0/1 path cuts inside the arrays.

    Returns:
      advantages: [T, B].
      returns: [T, B] discounted rewards-to-go.
    """
    chex.assert_rank([rewards, values, dones], 2)
    chex.assert_equal_shape([rewards, dones])
    chex.assert_shape(values, (rewards.shape[0] + 1, rewards.shape[1]))
    if truncations is None:
        truncations = jnp.zeros_like(rewards)
    chex.assert_equal_shape([rewards, truncations])
    rewards = rewards.astype(jnp.float32)
    values = values.astype(jnp.float32)
    dones = dones.astype(jnp.float32)
    truncations = truncations.astype(jnp.float32)

    def step(carry, xs):
        adv_next, ret_next = carry
        r, v, v_next, done, trunc = xs
        not_done = 1.0 - done
        cont = not_done * (1.0 - trunc)
        bootstrap = jnp.where(trunc > 0, v, v_next) * not_done
        delta = r + gamma * bootstrap - v
        adv = delta + gamma * lam * cont * adv_next
        ret = r + gamma * cont * ret_next
        return (adv, ret), (adv, ret)

    zeros = jnp.zeros_like(rewards[0])
    xs = (rewards, values[:-1], values[1:], dones, truncations)
    _, (advantages, returns) = jax.lax.scan(step, (zeros, zeros), xs, reverse=True)
    return advantages, returns


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    # max(., 1) keeps an all-padding batch at 0 instead of NaN.
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def whiten(x: jax.Array, mask: jax.Array | None = None, eps: float = 1e-6) -> jax.Array:
    """(x - mean) / (std + eps) over the valid entries (mjrl's advantage whitening).

    Args:
      x: [...] values, e.g. advantages [M] or [T, B].
      mask: optional float 0/1 of x's shape; masked entries take no part in the statistics and
        come back as 0, so padding cannot leak into sums taken later.
      eps: added to the standard deviation (mjrl 1e-6).

    Returns:
      [...] whitened x.
    """
    if mask is None:
        mask = jnp.ones_like(x)
    chex.assert_equal_shape([x, mask])
    mean = _masked_mean(x, mask)
    var = _masked_mean(jnp.square(x - mean), mask)
    return (x - mean) / (jnp.sqrt(var) + eps) * mask


# ---------------------------------------------------------------------------------------------------------
# Diagonal Gaussian helpers (kept private: the policy module owns the public distribution code).


def _gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """log N(x; mean, exp(log_std)^2), summed over the last axis. [.., A] -> [..]."""
    log_std = jnp.broadcast_to(log_std, mean.shape)
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def _gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> jax.Array:
    """Exact KL(p || q) of diagonal Gaussians, summed over the last axis. [.., A] -> [..]."""
    log_std_p = jnp.broadcast_to(log_std_p, mean_p.shape)
    log_std_q = jnp.broadcast_to(log_std_q, mean_q.shape)
    var_ratio = jnp.exp(2.0 * (log_std_p - log_std_q))
    mahalanobis = jnp.square((mean_p - mean_q) * jnp.exp(-log_std_q))
    return jnp.sum(log_std_q - log_std_p + 0.5 * (var_ratio + mahalanobis - 1.0), axis=-1)


# ---------------------------------------------------------------------------------------------------------
# Fisher-vector product and conjugate gradient


def make_fisher_vector_product(
    apply_fn: ApplyFn,
    params: Any,
    obs: jax.Array,
    mask: jax.Array | None = None,
    damping: float = 1e-4,
) -> Callable[[jax.Array], jax.Array]:
    """Fisher-vector product of the mean KL(old || new) at `params`, on flattened parameters.

    F v = d/dtheta' [grad_theta' mean KL(pi_old || pi_theta')] v at theta' = theta_old (forward-over-
    reverse, i.e. double backprop), plus damping * v. The forward and backward passes are linearized
    once here, so each CG iteration costs one linear (JVP) evaluation instead of a fresh forward pass.

    Args:
      apply_fn: policy, (params, obs [M, O]) -> (mean [M, A], log_std [M, A] or [A]).
      params: current policy parameters (a pytree); the "old" policy is these, held fixed.
      obs: [M, O] on-policy observations.
      mask: optional [M] float 0/1 of valid samples.
      damping: added multiple of the identity.

    Returns:
      fvp: v [P] -> F v [P], P the number of policy parameters (ravel_pytree order).
    """
    chex.assert_rank(obs, 2)
    if mask is None:
        mask = jnp.ones(obs.shape[:1], jnp.float32)
    flat, unravel = ravel_pytree(params)
    old_mean, old_log_std = jax.lax.stop_gradient(apply_fn(params, obs))

    def mean_kl(flat_params):
        mean, log_std = apply_fn(unravel(flat_params), obs)
        return _masked_mean(_gaussian_kl(old_mean, old_log_std, mean, log_std), mask)

    _, hvp = jax.linearize(jax.grad(mean_kl), flat)

    def fvp(v: jax.Array) -> jax.Array:
        return hvp(v) + damping * v

    return fvp


def conjugate_gradient(
    matvec: Callable[[jax.Array], jax.Array],
    b: jax.Array,
    iters: int = 10,
    residual_tol: float = 1e-10,
    x0: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Solves A x = b for symmetric positive-definite A by at most `iters` CG steps (mjrl cg_solve).

    Written with `lax.while_loop`, so it jits (and under vmap simply runs until every problem stopped).

    Args:
      matvec: x [P] -> A x [P].
      b: [P] right-hand side.
      iters: maximum number of iterations.
      residual_tol: stop once r.r < residual_tol (mjrl's squared-norm test).
      x0: optional [P] start (zero if None).

    Returns:
      x: [P] approximate solution.
      info: {"residual_sq": r.r of the recursive residual, "iters": iterations run}.
    """
    chex.assert_rank(b, 1)
    x = jnp.zeros_like(b) if x0 is None else x0
    r = b - matvec(x) if x0 is not None else b
    rdotr = jnp.dot(r, r)

    def cond(state):
        i, _, _, _, rdotr = state
        return (i < iters) & (rdotr >= residual_tol)

    def body(state):
        i, x, r, p, rdotr = state
        ap = matvec(p)
        alpha = rdotr / jnp.dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        new_rdotr = jnp.dot(r, r)
        p = r + (new_rdotr / rdotr) * p
        return i + 1, x, r, p, new_rdotr

    init = (jnp.zeros((), jnp.int32), x, r, r, rdotr)
    n, x, _, _, rdotr = jax.lax.while_loop(cond, body, init)
    return x, {"residual_sq": rdotr, "iters": n}


# ---------------------------------------------------------------------------------------------------------
# NPG / DAPG update


def dapg_lambda(config: NPGConfig, iteration: jax.Array | int) -> jax.Array:
    """Demo weight lambda_k = lambda_0 * lambda_1^k of iteration k (scalar, float32)."""
    k = jnp.asarray(iteration, jnp.float32)
    return jnp.float32(config.dapg_lambda0) * jnp.power(jnp.float32(config.dapg_lambda1), k)


def npg_update(
    config: NPGConfig,
    apply_fn: ApplyFn,
    params: Any,
    batch: Mapping[str, jax.Array],
    iteration: jax.Array | int,
    demo_batch: Mapping[str, jax.Array] | None = None,
) -> tuple[Any, dict[str, jax.Array]]:
    """One NPG step (NPG-RPL), or DAPG step (DAPG-RPL, IRIL-RPL) when `demo_batch` is given.

    Jit it with `config` and `apply_fn` static, e.g.
    `jax.jit(functools.partial(npg_update, config, apply_fn))`; pass `iteration` as an array so the
    DAPG schedule does not retrace.

    Args:
      config: NPGConfig.
      apply_fn: policy, (params, obs [M, O]) -> (mean [M, A], log_std [M, A] or [A]).
      params: current policy parameters (pytree).
      batch: on-policy samples, flattened over time and rollouts:
        obs [M, O], actions [M, A], advantages [M] (raw: whitened here if config says so),
        mask [M] optional float 0/1 (padding of fixed-size rollout arrays).
      iteration: k of the DAPG schedule lambda_k (int or int/float scalar array).
      demo_batch: optional demo samples obs [N, O], actions [N, A], mask [N] optional; they enter
        the gradient only (the Fisher uses on-policy samples only, as mjrl).

    Returns:
      new_params: pytree like params.
      metrics: "npg/kl" (mean KL(old || new) after the step, on-policy), "npg/kl_mean" (its part from the
        means' move: the KL between the old and new means at the new spread), "npg/log_std" (mean log-std of the
        new policy on the batch, output units), "npg/alpha",
        "npg/surr_improvement" (importance-weighted surrogate after minus before),
        "npg/grad_norm" (||g||), "npg/cg_residual" (||g - F x|| / ||g|| from CG's recursion),
        "npg/cg_iters", and with demos "npg/dapg_lambda" and "npg/demo_log_prob".
    """
    obs, actions, adv = batch["obs"], batch["actions"], batch["advantages"]
    chex.assert_rank([obs, actions, adv], [2, 2, 1])
    chex.assert_equal_shape_prefix([obs, actions, adv], 1)
    mask = batch.get("mask")
    mask = jnp.ones_like(adv, jnp.float32) if mask is None else mask.astype(jnp.float32)
    chex.assert_equal_shape([adv, mask])
    adv = adv.astype(jnp.float32)
    adv = whiten(adv, mask) if config.whiten_advantages else adv * mask

    flat, unravel = ravel_pytree(params)
    old_mean, old_log_std = jax.lax.stop_gradient(apply_fn(params, obs))
    old_logp = _gaussian_log_prob(old_mean, old_log_std, actions)
    n_on = jnp.maximum(jnp.sum(mask), 1.0)

    use_demos = demo_batch is not None and config.dapg_lambda0 != 0.0
    metrics: dict[str, jax.Array] = {}
    if use_demos:
        demo_obs, demo_actions = demo_batch["obs"], demo_batch["actions"]
        chex.assert_rank([demo_obs, demo_actions], 2)
        chex.assert_equal_shape_prefix([demo_obs, demo_actions], 1)
        demo_mask = demo_batch.get("mask")
        if demo_mask is None:
            demo_mask = jnp.ones(demo_obs.shape[:1], jnp.float32)
        demo_mask = demo_mask.astype(jnp.float32)
        lam_k = dapg_lambda(config, iteration)
        if config.dapg_weighting == "mjrl":
            demo_weight = lam_k * jnp.sum(demo_mask) / n_on
        elif config.dapg_weighting == "mean":
            demo_weight = lam_k
        else:
            raise ValueError(f"unknown dapg_weighting {config.dapg_weighting!r}")

    def objective(flat_params):
        p = unravel(flat_params)
        mean, log_std = apply_fn(p, obs)
        # Same gradient at theta_old as mjrl's CPI surrogate mean(ratio * A), without the exp.
        value = jnp.sum(_gaussian_log_prob(mean, log_std, actions) * adv * mask) / n_on
        demo_log_prob = jnp.zeros((), jnp.float32)
        if use_demos:
            d_mean, d_log_std = apply_fn(p, demo_obs)
            demo_log_prob = _masked_mean(_gaussian_log_prob(d_mean, d_log_std, demo_actions), demo_mask)
            value = value + demo_weight * demo_log_prob
        return value, demo_log_prob

    g, demo_log_prob = jax.grad(objective, has_aux=True)(flat)
    fvp = make_fisher_vector_product(apply_fn, params, obs, mask, config.cg_damping)
    x, cg_info = conjugate_gradient(
        fvp,
        g,
        iters=config.cg_iters,
        residual_tol=config.cg_residual_tol,
        x0=g if config.cg_x0_from_grad else None,
    )
    g_dot_x = jnp.dot(g, x)
    # abs as in mjrl: g^T F^-1 g >= 0 in exact arithmetic, float32 CG can leave a tiny negative.
    alpha = jnp.sqrt(jnp.abs(config.delta / (g_dot_x + 1e-20)))
    new_flat = flat + alpha * x
    new_params = unravel(new_flat)

    new_mean, new_log_std = apply_fn(new_params, obs)
    kl = _masked_mean(_gaussian_kl(old_mean, old_log_std, new_mean, new_log_std), mask)
    # The share of the KL that moved the means (the rest changed the spread): a deterministic evaluation (policy
    # means) sees only this part of the step.
    kl_mean = _masked_mean(_gaussian_kl(old_mean, new_log_std, new_mean, new_log_std), mask)
    ratio = jnp.exp(_gaussian_log_prob(new_mean, new_log_std, actions) - old_logp)
    surr_after = _masked_mean(ratio * adv, mask)
    surr_before = _masked_mean(adv, mask)
    g_norm = jnp.linalg.norm(g)

    metrics.update(
        {
            "npg/kl": kl,
            "npg/kl_mean": kl_mean,
            "npg/log_std": _masked_mean(jnp.broadcast_to(new_log_std, new_mean.shape).mean(-1), mask),
            "npg/alpha": alpha,
            "npg/surr_improvement": surr_after - surr_before,
            "npg/grad_norm": g_norm,
            "npg/cg_residual": jnp.sqrt(cg_info["residual_sq"]) / (g_norm + 1e-20),
            "npg/cg_iters": cg_info["iters"].astype(jnp.float32),
        }
    )
    if use_demos:
        metrics["npg/dapg_lambda"] = lam_k
        metrics["npg/demo_log_prob"] = demo_log_prob
    return new_params, metrics


# ---------------------------------------------------------------------------------------------------------
# Value baseline (mjrl's MLPBaseline)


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


@struct.dataclass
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


# ---------------------------------------------------------------------------------------------------------
# Config checks and the method interface


class LevelSettings:
    """The two levels' update settings of a hierarchical fine-tuning config (`rrf.RRFConfig`, `baselines.HRLConfig`),
    read from its fields `npg`, `npg_high`, `low_value`, `high_value`, `high_period` (H) and `num_steps` (T)."""

    @property
    def high_npg_config(self) -> NPGConfig:
        """The high level's NPG settings (`npg_high`, else `npg`)."""
        return self.npg if self.npg_high is None else self.npg_high

    @property
    def low_value_config(self) -> ValueConfig:
        """The low level's value baseline (`low_value`, else ValueConfig(time_scale=H))."""
        return self.low_value or ValueConfig(time_scale=float(self.high_period))

    @property
    def high_value_config(self) -> ValueConfig:
        """The high level's value baseline (`high_value`, else ValueConfig(time_scale=T))."""
        return self.high_value or ValueConfig(time_scale=float(self.num_steps))


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise ValueError "<name> must be one of [...], got <value>" unless value is in choices."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def check_sizes(config: Any, names: tuple[str, ...]) -> None:
    """`names` of config must be >= 1 and its eps > 0 (the fine-tuning configs' shared checks)."""
    for name in names:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.eps <= 0:
        raise ValueError(f"eps must be > 0, got {config.eps}")


class Functions(NamedTuple):
    """Pure functions of a fine-tuning method (RRF or a baseline).

    init: builds the method's state. train_iteration(state, key) -> (state, metrics) is the MJX rollout of
    `rollout_key(key)` followed by update(state, rollout, key), which takes the same iteration key (a rollout made
    elsewhere, e.g. by C MuJoCo in `c_rollout`, feeds it the same way).
    """

    init: Any
    train_iteration: Any
    update: Any


def rollout_key(key: jax.Array) -> jax.Array:
    """The rollout's key of an iteration key: the first of its split (see the module docstring)."""
    return jax.random.split(key)[0]


def batch_goal(goal: Goal, num_worlds: int) -> Goal:
    """One `Goal` (state [G], elements [7]) -> the same goal for B worlds (state [B, G], elements [B, 7])."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_worlds,) + x.shape), goal)


def obs_apply(params: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The NPG apply_fn of a goal-conditioned policy: obs [M, S + G] = concat(state, goal) -> (mean [M, A],
    log_std [M, A])."""
    s = params.config.obs_dim
    return policy_apply(params, obs[..., :s], obs[..., s:])


def demo_batch(rb: RelayBatch) -> dict[str, jax.Array]:
    """A relabelled demo batch as DAPG's demo term reads it: {"obs" [N, S + G] = concat(state, goal), "actions"
    [N, A] = the level's target (an action, or a subgoal for a high level)}."""
    return {"obs": jnp.concatenate([rb.state, rb.goal], axis=-1), "actions": rb.target}


# ---------------------------------------------------------------------------------------------------------
# Rewards


LowReward = Literal["sparse", "euclidean", "elementwise"]
LowRewardTiming = Literal["step", "segment_end"]
HighReward = Literal["progress", "env"]
LOW_REWARDS, LOW_REWARD_TIMINGS, HIGH_REWARDS = get_args(LowReward), get_args(LowRewardTiming), get_args(HighReward)
GOAL_REWARDS = LOW_REWARDS + HIGH_REWARDS


def low_reward(kind: str, eps: float, next_state: jax.Array, subgoal: jax.Array) -> jax.Array:
    """Reward of reaching a goal (Appendix B) on the state reached: [..., S], [..., S] -> [...].

    kind "sparse": 1(||s' - g||_2 < eps); "euclidean": -||s' - g||_2; "elementwise": sum over the 7 scene elements
    e of 1(||s'[idx_e] - g[idx_e]||_2 < eps) (the robot's entries excluded).

    Args:
      kind: one of LOW_REWARDS.
      eps: threshold.
      next_state: s_{t+1}, the state the action led to.
      subgoal: the goal g (RPL's commanded subgoal, HIRO's target, a flat policy's compound goal).
    """
    if kind == "sparse":
        return (jnp.linalg.norm(next_state - subgoal, axis=-1) < eps).astype(jnp.float32)
    if kind == "euclidean":
        return -jnp.linalg.norm(next_state - subgoal, axis=-1)
    if kind == "elementwise":
        dists = [
            jnp.linalg.norm(next_state[..., list(ELEMENT_INDICES[e])] - subgoal[..., list(ELEMENT_INDICES[e])],
                            axis=-1)
            for e in ELEMENTS
        ]
        return jnp.sum((jnp.stack(dists, axis=-1) < eps).astype(jnp.float32), axis=-1)
    raise ValueError(f"low_reward must be one of {list(LOW_REWARDS)}, got {kind!r}")


def segment_rewards(kind: str, timing: str, eps: float, next_states: jax.Array, subgoals: jax.Array, ok: jax.Array,
                    seg_last: jax.Array) -> jax.Array:
    """A low level's reward per step, [T, B]: r_t = `low_reward`(s_{t+1}, subgoal_t) ok_t, and with timing
    "segment_end" only at segment ends (r_t seg_last_t).

    Args:
      kind: one of LOW_REWARDS.
      timing: "step" (every step of a segment) or "segment_end".
      eps: threshold.
      next_states, subgoals: [T, B, S].
      ok: [T, B] 1 where the step counts (valid and not diverged).
      seg_last: [T] 1 at each segment's last step (`segment_layout`).
    """
    rewards = low_reward(kind, eps, next_states, subgoals) * ok
    if timing == "segment_end":
        return rewards * seg_last[:, None]
    if timing == "step":
        return rewards
    raise ValueError(f"low_reward_timing must be one of {list(LOW_REWARD_TIMINGS)}, got {timing!r}")


def progress_reward(ro: Rollout) -> jax.Array:
    """[T, B] the per-step increase of the env's step completion c of the compound goal, r_t = c_{t+1} - c_t with
    c_0 the completion at reset; it sums to final minus initial completion."""
    previous = jnp.concatenate([ro.initial_completion[None], ro.step_completion[:-1]], axis=0)
    return ro.step_completion - previous


def goal_reward(kind: str, eps: float, ro: Rollout) -> jax.Array:
    """Per-step reward [T, B] on the rollout's compound goal (`ro.goals` [B, G]).

    Args:
      kind: one of GOAL_REWARDS: LOW_REWARDS (`low_reward` of s_{t+1} and the goal state), "progress"
        (`progress_reward`, RRF's high-level reward) or "env" (the env's own reward).
      eps: threshold of "sparse" and "elementwise".
      ro: `Rollout` of T steps and B worlds.
    """
    if kind in LOW_REWARDS:
        return low_reward(kind, eps, ro.states[1:], ro.goals[None])
    if kind == "progress":
        return progress_reward(ro)
    if kind == "env":
        return ro.rewards
    raise ValueError(f"reward must be one of {list(GOAL_REWARDS)}, got {kind!r}")


# ---------------------------------------------------------------------------------------------------------
# Level batches


@struct.dataclass
class LevelBatch:
    """One level's on-policy samples, time-major.

    Attributes:
      obs: [T, B, S + G] policy inputs concat(state, goal).
      actions: [T, B, A] what the level output (actions, or subgoals for a high level).
      rewards: [T, B] rewards (already masked).
      dones: [T, B] 1 where nothing is bootstrapped past step t; the last step is terminal (V_T = 0).
      to_go: [T, B] the value's time feature (steps left in the level's episode).
      valid: [T, B] float 0/1 samples that count.
    """

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    dones: jax.Array
    to_go: jax.Array
    valid: jax.Array


class SegmentLayout(NamedTuple):
    """Per step t of T: last [T] 1 at a segment's last step; to_go [T] steps left in the segment, t included."""

    last: jax.Array
    to_go: jax.Array


def segment_layout(num_steps: int, high_period: int) -> SegmentLayout:
    """H-step segments of a T-step episode (the last one T - H floor((T - 1) / H) steps long):
    last_t = 1(t + 1 = e_t), to_go_t = e_t - t, e_t = min((floor(t / H) + 1) H, T)."""
    t = jnp.arange(num_steps)
    seg_end = jnp.minimum((t // high_period + 1) * high_period, num_steps)
    last = (t + 1 == seg_end).astype(jnp.float32)
    return SegmentLayout(last=last, to_go=(seg_end - t).astype(jnp.float32))


def segment_batch(ro: Rollout, goals: jax.Array, rewards: jax.Array, high_period: int) -> LevelBatch:
    """A per-step level's batch in which each H-step segment is one episode: o_t = concat(s_t, goals_t), the
    segment's last step terminal (d_t = max(last_t, env done_t): no bootstrap across a subgoal switch), and the
    steps left in the segment as the value's time feature. high_period = T is one episode of T steps (a flat policy).

    Args:
      ro: `Rollout` of T steps and B worlds.
      goals: [T, B, G] the level's goal input at each step.
      rewards: [T, B] its rewards.
      high_period: H.
    """
    t_len, b = rewards.shape
    layout = segment_layout(t_len, high_period)
    return LevelBatch(
        obs=jnp.concatenate([ro.states[:-1], goals], axis=-1),
        actions=ro.actions,
        rewards=rewards,
        dones=jnp.maximum(layout.last[:, None], ro.dones),
        to_go=jnp.broadcast_to(layout.to_go[:, None], (t_len, b)),
        valid=ro.valid,
    )


def decision_starts(num_steps: int, high_period: int) -> jax.Array:
    """[J] the decision steps t_j = j H, J = ceil(T / H)."""
    return jnp.arange(math.ceil(num_steps / high_period)) * high_period


class Decisions(NamedTuple):
    """The semi-MDP of a high level: rewards [J, B], dones [J, B], valid [J, B], starts [J]."""

    rewards: jax.Array
    dones: jax.Array
    valid: jax.Array
    starts: jax.Array


def semi_mdp_rewards(rewards: jax.Array, dones: jax.Array, valid: jax.Array, high_period: int,
                     gamma: float) -> Decisions:
    """Per-step rewards -> one discounted reward per H-step decision (module docstring).

    Args:
      rewards: [T, B] per-step high-level rewards (already masked).
      dones: [T, B] env dones.
      valid: [T, B] valid steps.
      high_period: H.
      gamma: per-step discount (decisions are then discounted by gamma^H).

    Returns:
      `Decisions`: rewards R_j = sum_{k < H} gamma^k r(t_j + k) (zero past T), dones (any env done in the segment;
      the last decision terminal), valid of the decision steps, starts t_j = j H; J = ceil(T / H).
    """
    t_len, b = rewards.shape
    starts = decision_starts(t_len, high_period)
    j_len = starts.shape[0]
    pad = j_len * high_period - t_len
    r = jnp.pad(rewards, ((0, pad), (0, 0))).reshape(j_len, high_period, b)
    discount = gamma ** jnp.arange(high_period, dtype=jnp.float32)
    seg_rewards = jnp.einsum("jkb,k->jb", r, discount)
    seg_dones = jnp.pad(dones, ((0, pad), (0, 0))).reshape(j_len, high_period, b).max(axis=1)
    return Decisions(rewards=seg_rewards, dones=seg_dones.at[-1].set(1.0), valid=valid[starts], starts=starts)


def decision_batch(ro: Rollout, goal_state: jax.Array, rewards: jax.Array, high_period: int,
                   gamma: float) -> LevelBatch:
    """A high level's semi-MDP batch: o_j = concat(s_{t_j}, goal), its action the subgoal in force from t_j
    (`ro.subgoals[t_j]`; HIRO replaces it by its relative goal), rewards and dones of `semi_mdp_rewards`, and the
    episode's steps to go T - t_j as the value's time feature. Update it with discount gamma^H.

    Args:
      ro: `Rollout` of T steps and B worlds.
      goal_state: [G] the compound goal's state.
      rewards: [T, B] per-step high-level rewards (already masked).
      high_period: H.
      gamma: per-step discount.
    """
    t_len, b = rewards.shape
    d = semi_mdp_rewards(rewards, ro.dones, ro.valid, high_period, gamma)
    j_len = d.starts.shape[0]
    goal_b = jnp.broadcast_to(goal_state, (j_len, b, goal_state.shape[-1]))
    return LevelBatch(
        obs=jnp.concatenate([ro.states[d.starts], goal_b], axis=-1),
        actions=ro.subgoals[d.starts],
        rewards=d.rewards,
        dones=d.dones,
        to_go=jnp.broadcast_to((t_len - d.starts).astype(jnp.float32)[:, None], (j_len, b)),
        valid=d.valid,
    )


# ---------------------------------------------------------------------------------------------------------
# The level update


def level_update(
    npg_config: NPGConfig,
    value_fns: ValueFns,
    params: PolicyParams,
    value_state: ValueState,
    batch: LevelBatch,
    key: jax.Array,
    iteration: jax.Array,
    gamma: float | None = None,
    demos: dict[str, jax.Array] | None = None,
) -> tuple[PolicyParams, ValueState, dict[str, jax.Array]]:
    """One level's policy-gradient step (module docstring): values, GAE, NPG/DAPG step, value refit, log-std floor.

    Args:
      npg_config: NPG/DAPG settings (gamma unless `gamma` is given, GAE lambda, delta, lambda_k).
      value_fns: `make_value` functions of this level's baseline.
      params: the level's `PolicyParams` (input concat(state, goal), applied by `obs_apply`).
      value_state: the baseline's `ValueState`.
      batch: `LevelBatch` of T steps and B trajectories.
      key: PRNG key of the value refit.
      iteration: [] k of the DAPG schedule lambda_k.
      gamma: discount of this level (None: npg_config.gamma; a semi-MDP high level passes gamma^H).
      demos: optional DAPG demo batch {"obs" [N, S + G], "actions" [N, A]} (`demo_batch`).

    Returns:
      (params, value_state, metrics "npg/*" of `npg_update` and "value/*" of the refit).
    """
    t_len, b = batch.rewards.shape
    chex.assert_shape([batch.dones, batch.to_go, batch.valid], (t_len, b))
    chex.assert_rank([batch.obs, batch.actions], 3)
    gamma = npg_config.gamma if gamma is None else gamma
    values = value_fns.predict(value_state.params, batch.obs, batch.to_go)
    values = jnp.concatenate([values, jnp.zeros((1, b), jnp.float32)], axis=0)  # the last step is terminal
    adv, returns = gae(batch.rewards, values, batch.dones, gamma, npg_config.gae_lambda)
    flat = {
        "obs": batch.obs.reshape(t_len * b, -1),
        "actions": batch.actions.reshape(t_len * b, -1),
        "advantages": adv.reshape(-1),
        "mask": batch.valid.reshape(-1),
    }
    new, npg_metrics = npg_update(npg_config, obs_apply, params, flat, iteration, demos)
    value_state, value_metrics = value_fns.fit(
        value_state, key, flat["obs"], batch.to_go.reshape(-1), returns.reshape(-1), flat["mask"]
    )
    return clamp_log_std(new), value_state, {**npg_metrics, **value_metrics}


# ---------------------------------------------------------------------------------------------------------
# Metrics


def mean_reward(rewards: jax.Array, valid: jax.Array) -> jax.Array:
    """[] mean reward per valid step: sum(r valid) / max(sum(valid), 1); rewards, valid [T, B]."""
    return jnp.sum(rewards * valid) / jnp.maximum(jnp.sum(valid), 1.0)


def mean_return(rewards: jax.Array, valid: jax.Array) -> jax.Array:
    """[] mean over the B trajectories of their summed valid rewards; rewards, valid [T, B]."""
    return jnp.mean(jnp.sum(rewards * valid, axis=0))


def mean_segment_return(rewards: jax.Array, valid: jax.Array, seg_last: jax.Array) -> jax.Array:
    """[] summed valid rewards per valid segment (segments counted by their valid last steps, at least 1);
    rewards, valid [T, B], seg_last [T]."""
    return jnp.sum(rewards * valid) / jnp.maximum(jnp.sum(valid * seg_last[:, None]), 1.0)


def episode_metrics(ro: Rollout, prefix: str) -> dict[str, jax.Array]:
    """Per-episode scalars of a rollout, means over its B worlds: "<prefix>/success" (goal done at the last step),
    "success_ever" (at any valid step), "step_completion" (final), "env_return" (summed valid env reward),
    "invalid" (diverged by the end), "episodes_done_early" (not valid at the last step)."""
    return {
        f"{prefix}/success": jnp.mean(ro.success[-1]),
        f"{prefix}/success_ever": jnp.mean(jnp.max(ro.success * ro.valid, axis=0)),
        f"{prefix}/step_completion": jnp.mean(ro.step_completion[-1]),
        f"{prefix}/env_return": jnp.mean(jnp.sum(ro.rewards * ro.valid, axis=0)),
        f"{prefix}/invalid": jnp.mean(ro.invalid[-1]),
        f"{prefix}/episodes_done_early": 1.0 - jnp.mean(ro.valid[-1]),
    }


def high_level_metrics(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """A high level's `level_update` metrics renamed "npg/*" -> "npg_high/*", "value/*" -> "value_high/*"."""
    def rename(k: str) -> str:
        for old, new in (("npg/", "npg_high/"), ("value/", "value_high/")):
            if k.startswith(old):
                return new + k[len(old):]
        return k

    return {rename(k): v for k, v in metrics.items()}


__all__ = [
    "GOAL_REWARDS",
    "HIGH_REWARDS",
    "LOW_REWARDS",
    "LOW_REWARD_TIMINGS",
    "ApplyFn",
    "Decisions",
    "Functions",
    "LevelBatch",
    "NPGConfig",
    "SegmentLayout",
    "ValueConfig",
    "ValueFns",
    "ValueMLP",
    "ValueState",
    "batch_goal",
    "check_choice",
    "check_sizes",
    "conjugate_gradient",
    "dapg_lambda",
    "decision_batch",
    "decision_starts",
    "demo_batch",
    "episode_metrics",
    "gae",
    "goal_reward",
    "high_level_metrics",
    "level_update",
    "low_reward",
    "make_fisher_vector_product",
    "make_value",
    "mean_return",
    "mean_reward",
    "mean_segment_return",
    "npg_update",
    "obs_apply",
    "progress_reward",
    "rollout_key",
    "segment_batch",
    "segment_layout",
    "segment_rewards",
    "semi_mdp_rewards",
    "value_features",
    "whiten",
]
