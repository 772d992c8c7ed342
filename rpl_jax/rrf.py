"""Relay reinforcement fine-tuning (paper Sec. 4.3, Eq. 2-3, Algorithm 1's loop) as one pure iteration.

One `train_iteration` for one compound goal:

1. B x T on-policy rollouts of the relay policy (`rollout.hierarchical_rollout`, subgoal every H steps).
2. IRIL only: the rollouts are relay-relabelled by appending them to the RelayData ring buffer
   (Algorithm 1 line 5, before the update, so this iteration's DAPG term already sees them).
3. Low level (Eq. 2): reward r_l(s_{t+1}, subgoal_t) on the commanded subgoal, GAE, whitened advantages,
   an NPG step; for DAPG/IRIL plus lambda_l E_{D_l}[grad log pi_l] on `sample_low` draws; value refit.
4. High level (Eq. 3, finetune="both"): one decision per H-step segment, reward from progress on the
   compound goal, its own GAE, NPG (+ DAPG on `sample_high` draws) and value refit.

Low-level horizon. Each H-step segment is one low-level episode: the low level is asked to reach the
segment's subgoal within H steps, and what happens after the high level switches to another subgoal is not
its return. So the segment's last step is terminal for the low-level GAE (no bootstrap across the switch),
the paper's "low-level horizon 30". The low-level value sees the steps left in the segment as its time
feature (not the episode time): that is what its fixed-horizon return depends on, and it also covers the
shorter last segment (280 = 9 x 30 + 10).

High level. The high level makes J = ceil(T / H) decisions per episode, a semi-MDP: a decision's reward is
the discounted sum sum_k gamma^k r_h(t_j + k) over its segment and decisions are discounted by gamma^H, so
the high level optimises the same per-step discounted objective as a flat policy would. The end of the
T-step episode is terminal for both levels (a fixed-horizon task; the values see time to go).

Rewards are computed on observed states (what the policy sees; the kitchen's observation noise is < 1e-3
on the robot), the env's own reward is used only by high_reward="env".

`make_rrf(env, config, goal)` returns pure `init`, `train_iteration` and `update` (steps 2-4 on a given `Rollout`,
e.g. one stepped by C MuJoCo on a CPU: `c_rollout.hierarchical_rollout_c`); nothing is jitted here. The goal is
part of `RRFState`, so `jax.vmap(train_iteration)` over stacked states trains K goals at once.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rpl_jax.goals import ELEMENT_INDICES, ELEMENTS, Goal
from rpl_jax.networks import HierarchicalParams, PolicyParams, clamp_log_std, policy_apply, set_log_std
from rpl_jax.npg import NPGConfig, gae, npg_update
from rpl_jax.relabel import RelayData, append_rollouts, make_relay_data, relay_tables, sample_high, sample_low
from rpl_jax.rollout import Rollout, hierarchical_rollout
from rpl_jax.value import ValueConfig, ValueState, make_value

VARIANTS = ("npg", "dapg", "iril")
FINETUNE = ("low", "both")
LOW_REWARDS = ("sparse", "euclidean", "elementwise")
LOW_REWARD_TIMINGS = ("step", "segment_end")
HIGH_ROLLOUTS = ("sample", "mean")
HIGH_REWARDS = ("progress", "env")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def _check_sizes(config, names: tuple[str, ...]) -> None:
    """`names` of config must be >= 1 and its eps > 0 (the fine-tuning configs' shared checks)."""
    for name in names:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.eps <= 0:
        raise ValueError(f"eps must be > 0, got {config.eps}")


@dataclasses.dataclass(frozen=True)
class RRFConfig:
    """Hyperparameters of relay reinforcement fine-tuning (paper Sec. 4.3 and Appendix A-B).

    Attributes:
      variant: "npg" (NPG-RPL), "dapg" (DAPG-RPL: + the demo likelihood term), "iril" (IRIL-RPL: DAPG and
        the on-policy rollouts relay-relabelled into the demo pool every iteration).
      finetune: "low" (the paper's choice) or "both" levels.
      low_reward: "sparse" 1(||s - g||_2 < eps) on the commanded subgoal g (the paper's), "euclidean"
        -||s - g||_2, "elementwise" sum over the 7 scene elements of 1(||s[idx] - g[idx]|| < eps), robot
        excluded (Appendix B).
      low_reward_timing: "step" pays `low_reward` at every step of a segment (the paper's reading); "segment_end"
        only at the segment's last step, i.e. for where the low level is when the high level commands the next
        subgoal. On the play data, per-step sparse reward pays a low level that parks the arm at the subgoal's
        arm pose without touching anything twice what the demos' own behaviour earns; paid at the segment's end
        it ranks the demos first (`benchmarks/reward_alignment.py`, BENCHMARKS.md).
      high_reward: "progress" the per-step increase of the env's step completion of the compound goal
        (sums to final minus initial completion), or "env" the env's own reward. The paper does not
        specify r_h.
      eps: threshold of the sparse and element-wise rewards (0.3).
      num_rollouts: B rollouts per iteration (100).
      num_steps: T, path length (280).
      high_period: H, steps per subgoal and the low-level horizon (30).
      npg: NPG/DAPG update of the low level (gamma, GAE lambda, delta, lambda_l schedule).
      npg_high: the same for the high level; None uses `npg`.
      low_value: value baseline of the low level; None is ValueConfig(time_scale=H), because its time
        feature is steps-to-go in a segment (<= H), and mjrl's 1000 scale would make it vanish.
      high_value: the high level's; None is ValueConfig(time_scale=T).
      demo_batch_size: relay-relabelled demo tuples per DAPG term and level.
      iril_capacity: IRIL rollout slots in the RelayData ring buffer (>= num_rollouts).
      w_low: W_l of the DAPG/IRIL low samples and the high level's subgoal offset; None uses the
        RelayData's own.
      w_high: W_h of the high-level samples; None uses the RelayData's own.
      finetune_log_std: set the log-std parameter of the fine-tuned level(s) to this at `init` (floored at the
        policy's min_log_std); None keeps the imitation policy's. NPG moves the means far more than the
        log-std, so this sets the exploration noise of the whole run (BENCHMARKS.md, 2026-12-13).
      high_rollout: how the high level acts in the training rollouts: "sample" (on-policy, as the paper) or
        "mean" (finetune="low" only): its subgoal draws are noise the low level's gradient never uses, and they
        cut RIL's success from 24 % to 5 % in C MuJoCo (`benchmarks/exploration_gap.py`, BENCHMARKS.md 2026-12-18).
    """

    variant: str = "npg"
    finetune: str = "low"
    low_reward: str = "sparse"
    low_reward_timing: str = "step"
    high_reward: str = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    high_period: int = 30
    npg: NPGConfig = NPGConfig()
    npg_high: NPGConfig | None = None
    low_value: ValueConfig | None = None
    high_value: ValueConfig | None = None
    demo_batch_size: int = 128
    iril_capacity: int = 1000
    w_low: int | None = None
    w_high: int | None = None
    finetune_log_std: float | None = None
    high_rollout: str = "sample"

    def __post_init__(self):
        _check_choice("variant", self.variant, VARIANTS)
        _check_choice("finetune", self.finetune, FINETUNE)
        _check_choice("low_reward", self.low_reward, LOW_REWARDS)
        _check_choice("low_reward_timing", self.low_reward_timing, LOW_REWARD_TIMINGS)
        _check_choice("high_reward", self.high_reward, HIGH_REWARDS)
        _check_choice("high_rollout", self.high_rollout, HIGH_ROLLOUTS)
        if self.high_rollout == "mean" and self.finetune != "low":
            raise ValueError('high_rollout="mean" needs finetune="low": the high level\'s gradient needs its samples')
        _check_sizes(self, ("num_rollouts", "num_steps", "high_period", "demo_batch_size"))
        if self.variant == "iril" and self.iril_capacity < self.num_rollouts:
            raise ValueError(
                f"iril_capacity ({self.iril_capacity}) must be >= num_rollouts ({self.num_rollouts})"
            )

    @property
    def uses_demos(self) -> bool:
        return self.variant in ("dapg", "iril")

    @property
    def num_decisions(self) -> int:
        """J = ceil(T / H), high-level decisions per episode."""
        return math.ceil(self.num_steps / self.high_period)


@struct.dataclass
class RRFState:
    """Fine-tuning state of one compound goal (stack K of them along a leading axis to vmap).

    Attributes:
      params: `HierarchicalParams` being fine-tuned.
      value_low: low-level baseline `ValueState`.
      value_high: high-level `ValueState` (finetune="both"), else None.
      relay_data: `RelayData` of the demos (and, for IRIL, the rollout ring buffer); None for NPG-RPL.
      goal: `Goal` (state [S], elements [7]) fine-tuned for.
      iteration: [] int32, k of the DAPG schedule lambda_k.
    """

    params: HierarchicalParams
    value_low: ValueState
    value_high: ValueState | None
    relay_data: RelayData | None
    goal: Goal
    iteration: jax.Array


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


class RRFFunctions(NamedTuple):
    """Pure functions returned by `make_rrf`."""

    init: Any
    train_iteration: Any
    update: Any


def _apply(params: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """NPG's apply_fn: obs [M, S + G] = concat(state, goal) -> (mean [M, A], log_std [M, A])."""
    s = params.config.obs_dim
    return policy_apply(params, obs[..., :s], obs[..., s:])


def low_reward(kind: str, eps: float, next_state: jax.Array, subgoal: jax.Array) -> jax.Array:
    """Low-level reward of Appendix B on the state reached: [..., S], [..., S] -> [...].

    Args:
      kind: "sparse", "euclidean" or "elementwise".
      eps: threshold.
      next_state: s_{t+1}, the state the action led to.
      subgoal: the commanded subgoal g.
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
    """The low level's reward per step of a rollout, [T, B]: `low_reward` on (s_{t+1}, commanded subgoal) where the
    step counts (`ok`: valid and not diverged), and with timing "segment_end" only at segment ends (`seg_last` [T]).

    Args:
      kind, timing: `RRFConfig.low_reward`, `RRFConfig.low_reward_timing`.
      eps: threshold.
      next_states, subgoals: [T, B, S].
      ok: [T, B] 1 where the step counts.
      seg_last: [T] 1 at each segment's last step (`_segment_layout`).
    """
    rewards = low_reward(kind, eps, next_states, subgoals) * ok
    if timing == "segment_end":
        return rewards * seg_last[:, None]
    if timing == "step":
        return rewards
    raise ValueError(f"low_reward_timing must be one of {list(LOW_REWARD_TIMINGS)}, got {timing!r}")


def _segment_layout(num_steps: int, high_period: int) -> tuple[jax.Array, jax.Array]:
    """Per step t: (1 at a segment's last step [T], steps left in the segment incl. t [T])."""
    t = jnp.arange(num_steps)
    seg_end = jnp.minimum((t // high_period + 1) * high_period, num_steps)
    last = (t + 1 == seg_end).astype(jnp.float32)
    return last, (seg_end - t).astype(jnp.float32)


def _prefix(metrics: dict[str, jax.Array], old: str, new: str) -> dict[str, jax.Array]:
    return {new + k[len(old):] if k.startswith(old) else k: v for k, v in metrics.items()}


def with_log_std(params: HierarchicalParams, log_std: float, both: bool) -> HierarchicalParams:
    """`params` with the log-std parameter of the low level (and the high level if `both`) set to `log_std`."""
    params = params.replace(low=set_log_std(params.low, log_std))
    return params.replace(high=set_log_std(params.high, log_std)) if both else params


def _with_capacity(data: RelayData, capacity: int, horizon: int) -> RelayData:
    """The demos of `data` in a RelayData with `capacity` empty rollout slots of at least `horizon` steps."""
    if data.capacity == capacity and data.horizon >= horizon:
        return data
    n = data.num_demos
    return make_relay_data(
        data.states[:n], data.actions[:n], data.lengths[:n], w_low=data.w_low, w_high=data.w_high,
        capacity=capacity, horizon=max(data.horizon, horizon),
    )


def rollout_key(key: jax.Array) -> jax.Array:
    """The rollout's key of an RRF iteration key (the first of its two-way split; `update` draws from the
    second)."""
    return jax.random.split(key)[0]


def make_rrf(env: Any, config: RRFConfig, goal: Goal | None = None) -> RRFFunctions:
    """Builds RRF for `env` (reset/step/State protocol of `rollout`) and `config`.

    Args:
      env: the environment (static; e.g. `KitchenEnv`).
      config: `RRFConfig`.
      goal: default `Goal` (state [S], elements [7]) for `init`; it then lives in `RRFState.goal`.

    Returns:
      RRFFunctions with
        init(key, ril_params, relay_data=None, goal=None) -> RRFState: relay_data is required for
          dapg/iril (IRIL rebuilds it with `iril_capacity` rollout slots of T + 1 steps; rollout slots it
          already had are dropped if it has to be rebuilt); goal defaults to make_rrf's.
        train_iteration(state, key) -> (state, metrics): one fine-tuning iteration, see the module
          docstring. Metrics (scalars): "rrf/success" (compound goal done at the episode's last step),
          "rrf/success_ever", "rrf/step_completion" (final), "rrf/low_reward" (mean per valid step),
          "rrf/low_return" (mean per segment), "rrf/env_return", "rrf/invalid", "rrf/iteration",
          "npg/*" and "value/*" of the low level, "npg_high/*", "value_high/*", "rrf/high_return" with
          finetune="both", "rrf/buffer_rollouts" for IRIL.
        update(state, rollout, key) -> (state, metrics): steps 2-4 of the module docstring on a `Rollout` of
          B x T steps made elsewhere with `rollout_key(key)`; key is the whole iteration key, as
          train_iteration's, which is the MJX rollout followed by update (the C MuJoCo rollout of
          `c_rollout.hierarchical_rollout_c` feeds it on a CPU).
    """
    default_goal = goal
    b, t_len, h = config.num_rollouts, config.num_steps, config.high_period
    j_len = config.num_decisions
    npg_high_config = config.npg if config.npg_high is None else config.npg_high
    value_low_fns = make_value(config.low_value or ValueConfig(time_scale=float(h)))
    value_high_fns = make_value(config.high_value or ValueConfig(time_scale=float(t_len)))
    both = config.finetune == "both"
    seg_last, seg_to_go = _segment_layout(t_len, h)

    def init(
        key: jax.Array,
        ril_params: HierarchicalParams,
        relay_data: RelayData | None = None,
        goal: Goal | None = None,
    ) -> RRFState:
        g = default_goal if goal is None else goal
        if g is None:
            raise ValueError("no goal: pass one to make_rrf or to init")
        if config.uses_demos and relay_data is None:
            raise ValueError(f"variant {config.variant!r} needs relay_data for its demo term")
        if config.variant == "iril":
            relay_data = _with_capacity(relay_data, config.iril_capacity, t_len + 1)
        elif config.variant == "npg":
            relay_data = None
        if config.finetune_log_std is not None:
            ril_params = with_log_std(ril_params, config.finetune_log_std, both)
        k_low, k_high = jax.random.split(key)
        low_in = ril_params.low.config.obs_dim + ril_params.low.config.goal_dim
        high_in = ril_params.high.config.obs_dim + ril_params.high.config.goal_dim
        return RRFState(
            params=ril_params,
            value_low=value_low_fns.init(k_low, low_in),
            value_high=value_high_fns.init(k_high, high_in) if both else None,
            relay_data=relay_data,
            goal=g,
            iteration=jnp.zeros((), jnp.int32),
        )

    def demo_batch(key: jax.Array, data: RelayData, level: str) -> dict[str, jax.Array]:
        if level == "low":
            rb = sample_low(key, data, config.demo_batch_size, window=config.w_low)
        else:
            rb = sample_high(key, data, config.demo_batch_size, window=config.w_high, low_window=config.w_low)
        return {"obs": jnp.concatenate([rb.state, rb.goal], axis=-1), "actions": rb.target}

    def update_low(state: RRFState, ro: Rollout, data: RelayData | None, key: jax.Array):
        k_demo, k_value = jax.random.split(key)
        ok = ro.valid * (1.0 - ro.invalid)  # a diverged step's "next state" is the frozen old one
        rewards = segment_rewards(config.low_reward, config.low_reward_timing, config.eps, ro.states[1:],
                                  ro.subgoals, ok, seg_last)
        obs = jnp.concatenate([ro.states[:-1], ro.subgoals], axis=-1)  # [T, B, S + G]
        to_go = jnp.broadcast_to(seg_to_go[:, None], (t_len, b))
        values = value_low_fns.predict(state.value_low.params, obs, to_go)
        # Segment ends are terminal for the low level (module docstring), so values[T] is never used.
        values = jnp.concatenate([values, jnp.zeros((1, b), jnp.float32)], axis=0)
        dones = jnp.maximum(seg_last[:, None], ro.dones)
        adv, returns = gae(rewards, values, dones, config.npg.gamma, config.npg.gae_lambda)
        flat = functools.partial(jnp.reshape, shape=(t_len * b, -1))
        batch = {
            "obs": flat(obs),
            "actions": flat(ro.actions),
            "advantages": adv.reshape(-1),
            "mask": ro.valid.reshape(-1),
        }
        demos = demo_batch(k_demo, data, "low") if config.uses_demos else None
        low, npg_metrics = npg_update(config.npg, _apply, state.params.low, batch, state.iteration, demos)
        value_state, value_metrics = value_low_fns.fit(
            state.value_low, k_value, batch["obs"], to_go.reshape(-1), returns.reshape(-1), batch["mask"]
        )
        n_segments = jnp.maximum(jnp.sum(ro.valid * seg_last[:, None]), 1.0)
        metrics = {
            "rrf/low_reward": jnp.sum(rewards * ro.valid) / jnp.maximum(jnp.sum(ro.valid), 1.0),
            "rrf/low_return": jnp.sum(rewards * ro.valid) / n_segments,
            **npg_metrics,
            **value_metrics,
        }
        return clamp_log_std(low), value_state, metrics

    def high_rewards(ro: Rollout) -> jax.Array:
        """[T, B] per-step r_h."""
        if config.high_reward == "env":
            return ro.rewards
        previous = jnp.concatenate([ro.initial_completion[None], ro.step_completion[:-1]], axis=0)
        return ro.step_completion - previous

    def update_high(state: RRFState, ro: Rollout, data: RelayData | None, key: jax.Array):
        k_demo, k_value = jax.random.split(key)
        gamma = npg_high_config.gamma
        starts = jnp.arange(j_len) * h  # [J]
        pad = j_len * h - t_len
        # Segment-wise discounted reward sums of the semi-MDP (module docstring).
        r = jnp.pad(high_rewards(ro) * ro.valid, ((0, pad), (0, 0))).reshape(j_len, h, b)
        discount = gamma ** jnp.arange(h, dtype=jnp.float32)
        rewards = jnp.einsum("jkb,k->jb", r, discount)
        seg_dones = jnp.pad(ro.dones, ((0, pad), (0, 0))).reshape(j_len, h, b).max(axis=1)
        dones = seg_dones.at[-1].set(1.0)
        valid = ro.valid[starts]
        goal_b = jnp.broadcast_to(state.goal.state, (j_len, b, state.goal.state.shape[-1]))
        obs = jnp.concatenate([ro.states[starts], goal_b], axis=-1)  # [J, B, S + G]
        to_go = jnp.broadcast_to((t_len - starts).astype(jnp.float32)[:, None], (j_len, b))
        values = value_high_fns.predict(state.value_high.params, obs, to_go)
        values = jnp.concatenate([values, jnp.zeros((1, b), jnp.float32)], axis=0)
        adv, returns = gae(rewards, values, dones, gamma**h, npg_high_config.gae_lambda)
        batch = {
            "obs": obs.reshape(j_len * b, -1),
            "actions": ro.subgoals[starts].reshape(j_len * b, -1),
            "advantages": adv.reshape(-1),
            "mask": valid.reshape(-1),
        }
        demos = demo_batch(k_demo, data, "high") if config.uses_demos else None
        high, npg_metrics = npg_update(npg_high_config, _apply, state.params.high, batch, state.iteration, demos)
        value_state, value_metrics = value_high_fns.fit(
            state.value_high, k_value, batch["obs"], to_go.reshape(-1), returns.reshape(-1), batch["mask"]
        )
        metrics = {
            "rrf/high_return": jnp.mean(jnp.sum(rewards * valid, axis=0)),
            **_prefix(npg_metrics, "npg/", "npg_high/"),
            **_prefix(value_metrics, "value/", "value_high/"),
        }
        return clamp_log_std(high), value_state, metrics

    def update(state: RRFState, ro: Rollout, key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
        k_low, k_high = jax.random.split(jax.random.split(key)[1])  # [0] was the rollout's (rollout_key)
        data = state.relay_data
        metrics: dict[str, jax.Array] = {}
        if config.variant == "iril":
            # A world whose physics diverged at step t keeps s_0..s_t; later states are frozen copies.
            lengths = (t_len + 1 - jnp.sum(ro.invalid, axis=0)).astype(jnp.int32)
            actions = jnp.concatenate([ro.actions, jnp.zeros_like(ro.actions[:1])], axis=0)
            data = append_rollouts(data, ro.states, actions, lengths)
            metrics["rrf/buffer_rollouts"] = data.num_rollouts.astype(jnp.float32)

        low, value_low, low_metrics = update_low(state, ro, data, k_low)
        metrics.update(low_metrics)
        params = state.params.replace(low=low)
        value_high = state.value_high
        if both:
            high, value_high, high_metrics = update_high(state, ro, data, k_high)
            metrics.update(high_metrics)
            params = params.replace(high=high)

        final_valid = ro.valid[-1]
        metrics.update({
            "rrf/success": jnp.mean(ro.success[-1]),
            "rrf/success_ever": jnp.mean(jnp.max(ro.success * ro.valid, axis=0)),
            "rrf/step_completion": jnp.mean(ro.step_completion[-1]),
            "rrf/env_return": jnp.mean(jnp.sum(ro.rewards * ro.valid, axis=0)),
            "rrf/invalid": jnp.mean(ro.invalid[-1]),
            "rrf/episodes_done_early": 1.0 - jnp.mean(final_valid),
            "rrf/iteration": state.iteration.astype(jnp.float32),
        })
        new_state = state.replace(
            params=params,
            value_low=value_low,
            value_high=value_high,
            relay_data=data,
            iteration=state.iteration + 1,
        )
        return new_state, metrics

    def train_iteration(state: RRFState, key: jax.Array) -> tuple[RRFState, dict[str, jax.Array]]:
        goals = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), state.goal)
        ro = hierarchical_rollout(env, state.params, rollout_key(key), goals, t_len, h, deterministic=False,
                                  high_mean=config.high_rollout == "mean")
        return update(state, ro, key)

    return RRFFunctions(init=init, train_iteration=train_iteration, update=update)
