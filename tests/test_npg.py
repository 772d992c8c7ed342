"""Tests of rpl_jax.pg's NPG / DAPG step: GAE, whitening, Fisher-vector product, CG, the step size and DAPG."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from rpl_jax import pg


class TinyPolicy(nn.Module):
    """Diagonal Gaussian MLP with a state-independent log-std, like mjrl's policy."""

    action_dim: int
    hidden: int = 8

    @nn.compact
    def __call__(self, obs):
        x = nn.tanh(nn.Dense(self.hidden)(obs))
        mean = nn.Dense(self.action_dim, kernel_init=nn.initializers.normal(0.01))(x)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


def _policy(obs_dim, action_dim, hidden=8, seed=0):
    module = TinyPolicy(action_dim=action_dim, hidden=hidden)
    params = module.init(jax.random.PRNGKey(seed), jnp.zeros((1, obs_dim)))
    return module.apply, params


def _on_policy_batch(apply_fn, params, key, m, obs_dim):
    k_obs, k_act, k_adv = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (m, obs_dim))
    mean, log_std = apply_fn(params, obs)
    actions = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
    # Advantages correlated with the actions, so the gradient is not pure noise.
    adv = actions[:, 0] - obs[:, 0] * actions[:, -1] + 0.1 * jax.random.normal(k_adv, (m,))
    return {"obs": obs, "actions": actions, "advantages": adv}


# ----------------------------------------------------------------------------------------------
# GAE


def _gae_reference(rewards, values, dones, truncs, gamma, lam):
    """mjrl's per-path compute_advantages / compute_returns, on paths cut out of the arrays."""
    t_len, b_len = rewards.shape
    adv = np.zeros_like(rewards)
    ret = np.zeros_like(rewards)
    for b in range(b_len):
        start = 0
        for t in range(t_len):
            end_of_path = dones[t, b] > 0 or truncs[t, b] > 0 or t == t_len - 1
            if not end_of_path:
                continue
            r = rewards[start : t + 1, b]
            v = values[start : t + 1, b]
            if dones[t, b] > 0:
                last = 0.0
            elif truncs[t, b] > 0:
                last = v[-1]
            else:
                last = values[t_len, b]
            v1 = np.append(v, last)
            td = r + gamma * v1[1:] - v1[:-1]
            a_acc, r_acc = 0.0, 0.0
            for i in reversed(range(len(r))):
                a_acc = td[i] + gamma * lam * a_acc
                r_acc = r[i] + gamma * r_acc
                adv[start + i, b] = a_acc
                ret[start + i, b] = r_acc
            start = t + 1
    return adv, ret


def test_gae_matches_python_loop_with_dones_truncations_and_bootstrap():
    rng = np.random.default_rng(0)
    t_len, b_len = 12, 5
    rewards = rng.normal(size=(t_len, b_len)).astype(np.float32)
    values = rng.normal(size=(t_len + 1, b_len)).astype(np.float32)
    dones = (rng.uniform(size=(t_len, b_len)) < 0.15).astype(np.float32)
    truncs = ((rng.uniform(size=(t_len, b_len)) < 0.15) * (1 - dones)).astype(np.float32)
    dones[-1, 0] = 1.0  # a path terminated exactly at the array end: no bootstrap
    gamma, lam = 0.9, 0.8

    gae_fn = jax.jit(lambda r, v, d, tr: pg.gae(r, v, d, gamma, lam, truncations=tr))
    adv, ret = gae_fn(rewards, values, dones, truncs)
    ref_adv, ref_ret = _gae_reference(rewards, values, dones, truncs, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)

    # Without truncations (the RPL case: fixed 280-step paths), the default argument.
    adv2, _ = pg.gae(rewards, values, dones, gamma, lam)
    ref_adv2, _ = _gae_reference(rewards, values, dones, np.zeros_like(dones), gamma, lam)
    np.testing.assert_allclose(adv2, ref_adv2, rtol=1e-5, atol=1e-5)
    assert adv.dtype == jnp.float32 and ret.dtype == jnp.float32


def test_gae_lambda_one_zero_values_is_discounted_return():
    rewards = jnp.ones((4, 1))
    adv, ret = pg.gae(rewards, jnp.zeros((5, 1)), jnp.zeros((4, 1)), gamma=0.5, lam=1.0)
    expected = jnp.array([[1.875], [1.75], [1.5], [1.0]])
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, expected, rtol=1e-6)


def test_whiten_with_mask_ignores_padding():
    x = jnp.array([1.0, 2.0, 3.0, 1000.0])
    mask = jnp.array([1.0, 1.0, 1.0, 0.0])
    w = pg.whiten(x, mask)
    np.testing.assert_allclose(w[:3], np.array([-1.0, 0.0, 1.0]) * np.sqrt(1.5), rtol=1e-5)
    assert w[3] == 0.0
    w_full = pg.whiten(x[:3])
    np.testing.assert_allclose(w_full, w[:3], rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# Fisher and CG


def test_fvp_matches_gauss_newton_fisher_and_cg_matches_dense_solve():
    obs_dim, action_dim, m = 3, 2, 64
    apply_fn, params = _policy(obs_dim, action_dim, hidden=4)
    # Move log_std off zero so the log-std block of the Fisher is tested with a non-unit scale.
    params["params"]["log_std"] = jnp.array([0.3, -0.5])
    batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(1), m, obs_dim)
    mask = (jnp.arange(m) < 50).astype(jnp.float32)
    damping = 1e-2

    flat, unravel = ravel_pytree(params)
    p_dim = flat.shape[0]

    def make_fvp(p, o, w):
        return pg.make_fisher_vector_product(apply_fn, p, o, w, damping)

    # Rows F e_i; F is symmetric. Built under jit: eager linearize is slow.
    fisher = jax.jit(lambda p, o, w: jax.vmap(make_fvp(p, o, w))(jnp.eye(p_dim)))(params, batch["obs"], mask)
    np.testing.assert_allclose(fisher, fisher.T, atol=1e-5)

    # Independent construction: F = mean_i J_i^T diag(1/sigma^2, 2) J_i (Gaussian Fisher in
    # (mean, log_std) coordinates pulled back through the network), on valid samples only.
    def outputs(f, o):
        mean, log_std = apply_fn(unravel(f), o[None])
        return jnp.concatenate([mean[0], log_std[0]])

    @jax.jit
    def gauss_newton(f, obs):
        jac = jax.vmap(jax.jacobian(outputs), in_axes=(None, 0))(f, obs)  # [M, 2A, P]
        _, log_std = apply_fn(unravel(f), obs)
        metric = jnp.concatenate([jnp.exp(-2.0 * log_std), 2.0 * jnp.ones_like(log_std)], axis=-1)
        gn = jnp.einsum("m,mkp,mk,mkq->pq", mask, jac, metric, jac) / jnp.sum(mask)
        return gn + damping * jnp.eye(p_dim)

    np.testing.assert_allclose(fisher, gauss_newton(flat, batch["obs"]), rtol=1e-3, atol=1e-5)

    # CG against a dense solve of the explicit Fisher.
    @functools.partial(jax.jit, static_argnums=0)
    def solve(iters, p, o, w, b):
        return pg.conjugate_gradient(make_fvp(p, o, w), b, iters=iters, residual_tol=1e-12)

    g = jax.random.normal(jax.random.PRNGKey(2), (p_dim,))
    dense = jnp.linalg.solve(fisher, g)
    x, _ = solve(4 * p_dim, params, batch["obs"], mask, g)
    rel = jnp.linalg.norm(x - dense) / jnp.linalg.norm(dense)
    assert rel < 1e-2, float(rel)
    # Ten iterations (the default) already capture most of the solution in the F-norm...
    x10, info10 = solve(10, params, batch["obs"], mask, g)
    assert int(info10["iters"]) == 10
    err10 = (x10 - dense) @ fisher @ (x10 - dense) / (dense @ fisher @ dense)
    assert err10 < 0.2, float(err10)
    # ...and, started from zero, every CG iterate satisfies x^T F x = g^T x (why the KL lands on
    # delta / 2 even before convergence).
    np.testing.assert_allclose(x10 @ fisher @ x10, g @ x10, rtol=1e-3)


def test_cg_converges_in_n_steps_and_stops_on_tolerance():
    n = 8
    q, _ = jnp.linalg.qr(jax.random.normal(jax.random.PRNGKey(0), (n, n)))
    a = q @ jnp.diag(jnp.linspace(1.0, 5.0, n)) @ q.T
    b = jax.random.normal(jax.random.PRNGKey(1), (n,))
    x, info = pg.conjugate_gradient(lambda v: a @ v, b, iters=10)
    np.testing.assert_allclose(x, jnp.linalg.solve(a, b), rtol=1e-4, atol=1e-5)
    assert int(info["iters"]) <= 10
    assert float(info["residual_sq"]) < 1e-10
    # Identity: exact after one step, then the tolerance stops the loop.
    x1, info1 = pg.conjugate_gradient(lambda v: v, b, iters=10)
    np.testing.assert_allclose(x1, b, rtol=1e-6)
    assert int(info1["iters"]) == 1
    # Starting from the right-hand side (mjrl's x_0 = g) reaches the same solution.
    x2, _ = pg.conjugate_gradient(lambda v: a @ v, b, iters=10, x0=b)
    np.testing.assert_allclose(x2, jnp.linalg.solve(a, b), rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# NPG step


@pytest.mark.parametrize("delta", [0.01, 0.05])
def test_kl_after_step_close_to_half_delta(delta):
    obs_dim, action_dim = 4, 2
    apply_fn, params = _policy(obs_dim, action_dim, hidden=16)
    batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(3), 512, obs_dim)
    config = pg.NPGConfig(delta=delta)
    new_params, metrics = jax.jit(functools.partial(pg.npg_update, config, apply_fn))(
        params, batch, jnp.int32(0)
    )
    kl = float(metrics["npg/kl"])
    assert abs(kl - delta / 2) < 0.3 * delta / 2, (kl, delta)
    assert float(metrics["npg/alpha"]) > 0
    assert float(metrics["npg/surr_improvement"]) > 0
    assert float(metrics["npg/grad_norm"]) > 0
    assert 0 <= float(metrics["npg/cg_residual"]) < 1
    # KL = (the means' part at the new spread) + (a spread part >= 0), so the means' part is within [0, KL].
    assert 0 < float(metrics["npg/kl_mean"]) <= kl + 1e-7
    new_mean, new_log_std = apply_fn(new_params, batch["obs"])
    np.testing.assert_allclose(metrics["npg/log_std"], np.mean(np.broadcast_to(new_log_std, new_mean.shape)),
                               rtol=1e-5)
    chex.assert_trees_all_equal_shapes_and_dtypes(new_params, params)
    for v in metrics.values():
        assert v.dtype == jnp.float32


def test_masked_samples_do_not_change_the_update():
    obs_dim, action_dim, m, pad = 4, 2, 200, 56
    apply_fn, params = _policy(obs_dim, action_dim)
    batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(4), m, obs_dim)
    padded = {k: jnp.concatenate([v, 1e3 * jnp.ones((pad,) + v.shape[1:])]) for k, v in batch.items()}
    padded["mask"] = jnp.concatenate([jnp.ones(m), jnp.zeros(pad)])
    config = pg.NPGConfig(delta=0.05)
    step = jax.jit(functools.partial(pg.npg_update, config, apply_fn))
    p1, m1 = step(params, batch, 0)
    p2, m2 = step(params, padded, 0)
    # Only float32 summation order differs (CG amplifies it a little).
    chex.assert_trees_all_close(p1, p2, rtol=1e-2, atol=1e-4)
    np.testing.assert_allclose(m1["npg/kl"], m2["npg/kl"], rtol=1e-3)


def test_npg_update_traces_once():
    obs_dim, action_dim = 3, 2
    apply_fn, params = _policy(obs_dim, action_dim)
    config = pg.NPGConfig(dapg_lambda1=0.95)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(params, batch, demo_batch, iteration):
        return pg.npg_update(config, apply_fn, params, batch, iteration, demo_batch)

    demo = {"obs": jnp.ones((16, obs_dim)), "actions": jnp.ones((16, action_dim))}
    for i in range(3):
        batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(10 + i), 64, obs_dim)
        params, metrics = step(params, batch, demo, jnp.int32(i))
        np.testing.assert_allclose(metrics["npg/dapg_lambda"], 1e-4 * 0.95**i, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Toy goal reaching: NPG must clearly improve the return.

_T, _B, _DT = 20, 64, 0.1


def _point_mass_rollout(apply_fn, params, key, deterministic):
    """2-D point mass, action = velocity, obs = [pos, goal], reward = -||pos' - goal||. [T, B, ..]"""
    k_goal, k_pos, k_noise = jax.random.split(key, 3)
    goal = jax.random.uniform(k_goal, (_B, 2), minval=-1.0, maxval=1.0)
    pos = jax.random.uniform(k_pos, (_B, 2), minval=-0.2, maxval=0.2)
    noise = jax.random.normal(k_noise, (_T, _B, 2))

    def step(pos, eps):
        obs = jnp.concatenate([pos, goal], axis=-1)
        mean, log_std = apply_fn(params, obs)
        action = mean if deterministic else mean + jnp.exp(log_std) * eps
        new_pos = pos + _DT * jnp.clip(action, -3.0, 3.0)
        reward = -jnp.linalg.norm(new_pos - goal, axis=-1)
        return new_pos, (obs, action, reward)

    _, (obs, actions, rewards) = jax.lax.scan(step, pos, noise)
    return obs, actions, rewards


def test_npg_improves_return_on_point_mass():
    apply_fn, params = _policy(4, 2, hidden=32)
    config = pg.NPGConfig(delta=0.05)

    @jax.jit
    def train_iter(params, key, iteration):
        obs, actions, rewards = _point_mass_rollout(apply_fn, params, key, deterministic=False)
        # Zero baseline: GAE is then a discounted reward-to-go, whitened inside the update.
        adv, _ = pg.gae(
            rewards, jnp.zeros((_T + 1, _B)), jnp.zeros((_T, _B)), config.gamma, config.gae_lambda
        )
        batch = {
            "obs": obs.reshape(_T * _B, -1),
            "actions": actions.reshape(_T * _B, -1),
            "advantages": adv.reshape(-1),
        }
        params, metrics = pg.npg_update(config, apply_fn, params, batch, iteration)
        return params, metrics, jnp.mean(jnp.sum(rewards, axis=0))

    @jax.jit
    def evaluate(params):
        _, _, rewards = _point_mass_rollout(apply_fn, params, jax.random.PRNGKey(999), True)
        return jnp.mean(jnp.sum(rewards, axis=0))

    before = float(evaluate(params))
    key = jax.random.PRNGKey(0)
    for i in range(15):
        key, sub = jax.random.split(key)
        params, metrics, _ = train_iter(params, sub, jnp.int32(i))
        assert abs(float(metrics["npg/kl"]) - config.delta / 2) < 0.5 * config.delta / 2
    after = float(evaluate(params))
    print(f"point mass: deterministic return {before:.2f} -> {after:.2f}")
    # Standing still scores about -15; reaching the goals scores about -3.
    assert before < -12.0, before
    assert after > 0.4 * before, (before, after)


# ----------------------------------------------------------------------------------------------
# DAPG


def test_dapg_term_pulls_policy_toward_demo_actions():
    obs_dim, action_dim = 3, 2
    apply_fn, params0 = _policy(obs_dim, action_dim)
    demo_obs = jax.random.normal(jax.random.PRNGKey(5), (128, obs_dim))
    demo_actions = jnp.tile(jnp.array([[0.8, -0.6]]), (128, 1))
    demo = {"obs": demo_obs, "actions": demo_actions}

    def demo_error(params):
        mean, _ = apply_fn(params, demo_obs)
        return float(jnp.mean(jnp.sum(jnp.square(mean - demo_actions), axis=-1)))

    def run(config, with_demo):
        step = jax.jit(functools.partial(pg.npg_update, config, apply_fn))
        params = params0
        for i in range(8):
            batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(100 + i), 256, obs_dim)
            # Pure-noise advantages: the on-policy term has no preferred direction.
            batch["advantages"] = jax.random.normal(jax.random.PRNGKey(200 + i), (256,))
            params, metrics = step(params, batch, jnp.int32(i), demo if with_demo else None)
        return params, metrics

    start = demo_error(params0)
    p_npg, _ = run(pg.NPGConfig(delta=0.05), with_demo=False)
    p_dapg, metrics = run(pg.NPGConfig(delta=0.05, dapg_lambda0=1.0), with_demo=True)
    assert demo_error(p_dapg) < 0.3 * start, (start, demo_error(p_dapg))
    assert demo_error(p_dapg) < 0.5 * demo_error(p_npg), (demo_error(p_npg), demo_error(p_dapg))
    assert "npg/demo_log_prob" in metrics


def test_dapg_weighting_modes_and_schedule():
    obs_dim, action_dim = 3, 2
    apply_fn, params = _policy(obs_dim, action_dim)
    batch = _on_policy_batch(apply_fn, params, jax.random.PRNGKey(6), 64, obs_dim)
    demo = {
        "obs": jnp.ones((32, obs_dim)),
        "actions": jnp.ones((32, action_dim)),
        "mask": jnp.concatenate([jnp.ones(16), jnp.zeros(16)]),
    }
    # mjrl weights the demo mean by lambda_k * N_demo / N_on: 16 valid demos, 64 on-policy samples.
    mjrl_cfg = pg.NPGConfig(dapg_lambda0=0.4, dapg_lambda1=0.5, dapg_weighting="mjrl")
    mean_cfg = pg.NPGConfig(dapg_lambda0=0.4 * 16 / 64, dapg_lambda1=0.5, dapg_weighting="mean")
    p_mjrl, m_mjrl = jax.jit(functools.partial(pg.npg_update, mjrl_cfg, apply_fn))(params, batch, 2, demo)
    p_mean, _ = jax.jit(functools.partial(pg.npg_update, mean_cfg, apply_fn))(params, batch, 2, demo)
    chex.assert_trees_all_close(p_mjrl, p_mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(m_mjrl["npg/dapg_lambda"], 0.4 * 0.25, rtol=1e-6)
    np.testing.assert_allclose(pg.dapg_lambda(pg.NPGConfig(), 7), 1e-4, rtol=1e-6)
    # lambda_0 = 0 is plain NPG whether or not demos are passed.
    p_a, _ = jax.jit(functools.partial(pg.npg_update, pg.NPGConfig(dapg_lambda0=0.0), apply_fn))(
        params, batch, 0, demo
    )
    p_b, _ = jax.jit(functools.partial(pg.npg_update, pg.NPGConfig(), apply_fn))(params, batch, 0)
    chex.assert_trees_all_close(p_a, p_b)
