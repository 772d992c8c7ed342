"""Policy distillation: K per-goal fine-tuned relay policies into one goal-conditioned relay policy.

Paper Section 4.3: after fine-tuning each compound goal separately, "we distill all the fine-tuned policies into a
single multi-task policy" (Rusu et al., 2015). The student has the teachers' architecture (a hierarchical policy,
both levels conditioned on the goal) and is trained to match, at states visited by rollouts, each teacher's
Gaussian on that teacher's own goal:

  loss = E_(s, g, g_l, k) [ KL(pi_h^k(. | s, g) || pi_h(. | s, g)) + KL(pi_l^k(. | s, g_l) || pi_l(. | s, g_l)) ],

where g_l is the subgoal in force in the rollout at s. For Gaussians with a state-independent std the KL is a
std-weighted squared error of the means plus a log-std term. Round 0 collects states from teacher rollouts; each
DAgger round then rolls out the *student* on every goal and labels its states with the teacher of that goal
(Ross et al., 2011), which corrects the compounding drift of pure behaviour cloning.

The teachers' labels (their means and log-stds) are computed when states are added, so training needs only the
sample buffer. The buffer has a fixed capacity (a ring), so everything stays jittable and shapes never change.
Rollout collection itself is done by `rollout.hierarchical_rollout`, vmapped over the K goals by the caller.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rpl_jax.networks import HierarchicalParams, fit_step, gaussian_kl, low_level_goal, policy_apply, with_goal_input


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """Distillation settings.

    Attributes:
      batch_size: samples per Adam step.
      learning_rate: Adam step size.
      capacity: samples the ring buffer holds (teacher round plus DAgger rounds).
      dagger_rounds: student-rollout rounds after the teacher round.
      steps_per_round: Adam steps after each collection round.
      high_weight: weight of the high-level KL.
      goal_input: the student's low level also sees the compound goal (`networks.with_goal_input` of the
        policy it starts from, which acts as before at the start): one low level then need not match at one
        (state, subgoal) teachers of different goals that ask for different actions there.
    """

    batch_size: int = 512
    learning_rate: float = 1e-3
    capacity: int = 1_000_000
    dagger_rounds: int = 3
    steps_per_round: int = 2000
    high_weight: float = 1.0
    goal_input: bool = False

    def __post_init__(self):
        for name in ("batch_size", "capacity", "steps_per_round"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.dagger_rounds < 0:
            raise ValueError(f"dagger_rounds must be >= 0, got {self.dagger_rounds}")


@struct.dataclass
class DistillBuffer:
    """Labelled samples, a ring of fixed capacity C.

    Attributes:
      state: [C, S]; goal: [C, S] compound goal; subgoal: [C, S] subgoal in force at that state.
      low_mean, low_log_std: [C, A] the goal's teacher low level at (state, subgoal).
      high_mean, high_log_std: [C, S] the goal's teacher high level at (state, goal).
      valid: [C] float 0/1; next: [] int32 write position; size: [] int32 filled slots.
    """

    state: jax.Array
    goal: jax.Array
    subgoal: jax.Array
    low_mean: jax.Array
    low_log_std: jax.Array
    high_mean: jax.Array
    high_log_std: jax.Array
    valid: jax.Array
    next: jax.Array
    size: jax.Array


def empty_buffer(capacity: int, state_dim: int = 30, action_dim: int = 9) -> DistillBuffer:
    z = lambda d: jnp.zeros((capacity, d), jnp.float32)  # noqa: E731
    return DistillBuffer(state=z(state_dim), goal=z(state_dim), subgoal=z(state_dim), low_mean=z(action_dim),
                         low_log_std=z(action_dim), high_mean=z(state_dim), high_log_std=z(state_dim),
                         valid=jnp.zeros((capacity,), jnp.float32), next=jnp.zeros((), jnp.int32),
                         size=jnp.zeros((), jnp.int32))


def label(teacher: HierarchicalParams, states: jax.Array, goal: jax.Array, subgoals: jax.Array) -> dict:
    """One teacher's Gaussians at rollout states.

    Args:
      teacher: one goal's fine-tuned `HierarchicalParams`.
      states: [M, S] visited states; goal: [S] the teacher's compound goal; subgoals: [M, S] in force at them.

    Returns:
      dict of [M, ...] arrays: state, goal, subgoal, low_mean, low_log_std, high_mean, high_log_std.
    """
    goals = jnp.broadcast_to(goal, states.shape)
    low_mean, low_log_std = policy_apply(teacher.low, states, low_level_goal(teacher, subgoals, goals))
    high_mean, high_log_std = policy_apply(teacher.high, states, goals)
    return dict(state=states, goal=goals, subgoal=subgoals, low_mean=low_mean, low_log_std=low_log_std,
                high_mean=high_mean, high_log_std=high_log_std)


def label_goals(teachers: HierarchicalParams, states: jax.Array, goals: jax.Array, subgoals: jax.Array,
                mask: jax.Array | None = None) -> dict:
    """Label K goals' rollouts with their own teachers.

    Args:
      teachers: `HierarchicalParams` with a leading [K] axis on every leaf.
      states: [K, T, B, S] rollout states; goals: [K, S]; subgoals: [K, T, B, S]; mask: [K, T, B] valid steps.

    Returns:
      dict of flat [K * T * B, ...] samples (see `label`) plus "valid".
    """
    k, t, b, s = states.shape
    flat = lambda x: x.reshape(k, t * b, x.shape[-1])  # noqa: E731
    out = jax.vmap(label)(teachers, flat(states), goals, flat(subgoals))
    out = jax.tree.map(lambda x: x.reshape(k * t * b, x.shape[-1]), out)
    out["valid"] = (jnp.ones((k, t, b)) if mask is None else mask).reshape(-1).astype(jnp.float32)
    return out


def add_samples(buffer: DistillBuffer, samples: dict) -> DistillBuffer:
    """Write M labelled samples at the ring's head (oldest overwritten first). M must not exceed C."""
    capacity = buffer.valid.shape[0]
    m = samples["state"].shape[0]
    if m > capacity:
        raise ValueError(f"{m} samples do not fit a buffer of capacity {capacity}")
    idx = (buffer.next + jnp.arange(m)) % capacity
    fields = {name: getattr(buffer, name).at[idx].set(samples[name]) for name in
              ("state", "goal", "subgoal", "low_mean", "low_log_std", "high_mean", "high_log_std", "valid")}
    return buffer.replace(**fields, next=(buffer.next + m) % capacity,
                          size=jnp.minimum(buffer.size + m, capacity))


def distill_loss(student: HierarchicalParams, batch: dict, high_weight: float = 1.0) -> tuple[jax.Array, dict]:
    """Mean KL(teacher || student) of both levels over a batch of labelled samples ([B, ...] dict)."""
    low_mean, low_log_std = policy_apply(student.low, batch["state"],
                                         low_level_goal(student, batch["subgoal"], batch["goal"]))
    high_mean, high_log_std = policy_apply(student.high, batch["state"], batch["goal"])
    w = batch["valid"]
    denom = jnp.maximum(w.sum(), 1.0)
    low_kl = (gaussian_kl(batch["low_mean"], batch["low_log_std"], low_mean, low_log_std) * w).sum() / denom
    high_kl = (gaussian_kl(batch["high_mean"], batch["high_log_std"], high_mean, high_log_std) * w).sum() / denom
    low_mse = (((batch["low_mean"] - low_mean) ** 2).mean(-1) * w).sum() / denom
    loss = low_kl + high_weight * high_kl
    return loss, {"distill/loss": loss, "distill/low_kl": low_kl, "distill/high_kl": high_kl,
                  "distill/low_mean_mse": low_mse}


@struct.dataclass
class DistillState:
    params: HierarchicalParams
    opt_state: optax.OptState
    step: jax.Array


class DistillFunctions(NamedTuple):
    init: callable
    train_chunk: callable


def make_distill(config: DistillConfig) -> DistillFunctions:
    """Pure (init, train_chunk) for the student.

    init(student_params) -> DistillState (the student starts from given params, e.g. the RIL policy; with
      `goal_input`, from `with_goal_input` of them).
    train_chunk(state, buffer, key, num_steps) -> (state, metrics): num_steps (static) Adam steps on uniform
      draws from the filled part of the buffer, under lax.scan; metrics are chunk means.
    """
    optimizer = optax.adam(config.learning_rate)

    def init(student: HierarchicalParams) -> DistillState:
        if config.goal_input:
            student = with_goal_input(student)
        return DistillState(params=student, opt_state=optimizer.init(student), step=jnp.zeros((), jnp.int32))

    def train_chunk(state: DistillState, buffer: DistillBuffer, key: jax.Array, num_steps: int):
        chex.assert_rank(buffer.state, 2)

        def step(state, key):
            idx = jax.random.randint(key, (config.batch_size,), 0, jnp.maximum(buffer.size, 1))
            batch = {name: getattr(buffer, name)[idx] for name in
                     ("state", "goal", "subgoal", "low_mean", "low_log_std", "high_mean", "high_log_std",
                      "valid")}
            grads, metrics = jax.grad(distill_loss, has_aux=True)(state.params, batch, config.high_weight)
            params, opt_state = fit_step(optimizer, state.params, state.opt_state, grads)
            return DistillState(params=params, opt_state=opt_state, step=state.step + 1), metrics

        state, metrics = jax.lax.scan(step, state, jax.random.split(key, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return DistillFunctions(init=init, train_chunk=train_chunk)
