"""Natural policy gradient and DAPG for relay reinforcement fine-tuning (paper Sec. 4.3, Eq. 2-3).

The update follows mjrl's `NPG` / `DAPG` (aravindr93/mjrl, which the paper says its NPG is based on):

* advantages by GAE (gamma 0.995, lambda 0.97), whitened;
* vanilla gradient g = E[grad log pi(a|s) A], plus, for DAPG, lambda_k E_D[grad log pi(a_demo|s_demo)]
  (Eq. 2 for the low level, Eq. 3 for the high level: the same update applied to either policy);
* natural direction x = F^-1 g by 10 conjugate-gradient steps, F the Hessian of the mean
  KL(old || new) at the current parameters (on-policy samples only) plus damping;
* normalized step alpha = sqrt(delta / g^T x), no line search, so that the KL after the step is
  about delta / 2.

The policy is any diagonal Gaussian `apply_fn(params, obs) -> (mean [.., A], log_std [.., A])`; the
observation can be a concatenation of state and goal, nothing here looks inside it. Every function is
pure and jittable; `npg_update` is meant to be jitted by the caller with `config` and `apply_fn` static.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, Literal

import chex
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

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


# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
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
