"""The fine-tuning baselines of paper Section 5 (Fig. 5) and Appendix C, built from RPL's own pieces.

Every baseline runs in the same env with the same rollouts, NPG/DAPG update (`npg.npg_update`), GAE
(`npg.gae`), value baselines (`value.make_value`), rewards (`rrf.low_reward`) and relay data
(`relabel.RelayData` and its samplers) as RRF; only what makes the baseline a baseline is new here.

* Flat fine-tuning (`make_flat_finetune`): a flat goal-conditioned policy pi(a | s, g) (the low-level network,
  same size) on the compound goal g, `rollout.flat_rollout`, NPG on a reward of the compound goal
  (`goal_reward`); with variant "dapg" plus lambda_k E_D[grad log pi] on `relabel.sample_gcbc` draws
  (relabel=False: the demo's final state as goal, DAPG-BC; relabel=True: relabelled goals, DAPG-GCBC). BC + NPG
  and GCBC + NPG are variant "npg" from the two imitation initialisations (`ril` methods "gcbc" and
  "gcbc_relabel").
* Hierarchical imitation with the oracle segmentation of Appendix C (`oracle_segments`, `make_oracle_data`,
  `make_oracle_ril`): a demo is split whenever one of the scene elements has moved more than 0.3 since the
  segment began; the low level imitates (s_t, a_t) with the next split state as its goal, the high level
  outputs that split state (capped at its own relabelled goal s_{t+w}, w <= W_h, as relay relabelling caps
  its subgoal at W_l). It is then fine-tuned by RRF itself (`rrf.make_rrf`, finetune="low") with the high level
  resampled every `oracle_period` steps (the mean segment length): the oracle cannot be queried at test time,
  so a fixed period is the execution rule (the paper does not say what it used).
* On-policy HIRO from scratch by NPG and pre-train-low-level (`make_hrl`): both levels (HIRO) or the high level
  only (pre-train-low) trained by NPG with RRF's segment structure. HIRO (Nachum et al. 2018): the high level
  outputs a relative goal g every H = 10 steps, the low level sees pi_l(a | s_t, g_t) with the goal transition
  g_{t+1} = s_t + g_t - s_{t+1}, i.e. the absolute target A = s_{t_j} + g_{t_j} of the segment stays fixed and
  g_t = A - s_t; its reward is r_l(s_{t+1}, A) (HIRO's -||s_t + g_t - s_{t+1}|| is the "euclidean" kind).
  Pre-train-low: absolute subgoals exactly as RPL (`rollout.hierarchical_rollout`), the low level from relay
  imitation and frozen, the high level fresh (`pretrain_low_params`) and trained by RRF's semi-MDP high-level
  update (Eq. 3 without the demo term); RRF has no high-only mode, this is it.
* Nearest neighbour (`nearest_neighbour_actions`, `replay_rollout`): the demo whose achieved end state is closest
  to the commanded goal (on the goal elements' entries) is replayed open loop.

Pieces shared by the baselines: `goal_reward` (the compound-goal rewards), `episode_metrics` (the per-episode
success numbers RRF reports), `level_update` (advantages, NPG step, value refit of one level) and
`semi_mdp_rewards` (RRF's high-level decision rewards).

The rollouts with a custom act function (HIRO, replay) go through `rollout`'s private `_scan` / `_to_rollout`,
and RRF's private `_apply`, `_prefix`, `_segment_layout`, `_check_choice` are imported, not copied.

Nothing is jitted here; callers jit. Every state is a flax.struct dataclass, so `jax.vmap(train_iteration)`
over stacked states trains K goals at once, as `rrf`'s.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rpl_jax import rollout as _rollout
from rpl_jax.goals import ELEMENT_INDICES, ELEMENTS, Goal, element_index_mask
from rpl_jax.networks import (HierarchicalParams, PolicyConfig, PolicyParams, clamp_log_std, init_policy, policy_sample,
                              set_log_std)
from rpl_jax.npg import NPGConfig, gae, npg_update
from rpl_jax.relabel import RelayBatch, RelayData, sample_gcbc, sample_high
from rpl_jax.ril import RILConfig, RILFunctions, TrainState, make_ril
from rpl_jax.rollout import Rollout, flat_rollout, hierarchical_rollout
from rpl_jax.rrf import (HIGH_REWARDS, LOW_REWARDS, _apply, _check_choice, _check_sizes, _prefix, _segment_layout,
                         low_reward)
from rpl_jax.value import ValueConfig, ValueFns, ValueState, make_value

GOAL_REWARDS = LOW_REWARDS + HIGH_REWARDS
FLAT_VARIANTS = ("npg", "dapg")
HRL_FINETUNE = ("both", "high")
# Appendix C: "microwave, kettle, light switch, burners, slide cabinet, hinge cabinet": every scene element.
ORACLE_ELEMENTS = ELEMENTS


# ---------------------------------------------------------------------------------------------------------
# Shared pieces


def goal_reward(kind: str, eps: float, ro: Rollout) -> jax.Array:
    """Per-step reward [T, B] on the rollout's compound goal (`ro.goals`).

    Args:
      kind: "sparse", "euclidean", "elementwise" (Appendix B, `rrf.low_reward` of s_{t+1} and the goal state),
        "progress" (increase of the env's step completion, summing to final minus initial; RRF's high-level
        reward) or "env" (the env's own reward).
      eps: threshold of "sparse" and "elementwise".
      ro: `Rollout` with T steps and B worlds.
    """
    if kind in LOW_REWARDS:
        return low_reward(kind, eps, ro.states[1:], ro.goals[None])
    if kind == "progress":
        previous = jnp.concatenate([ro.initial_completion[None], ro.step_completion[:-1]], axis=0)
        return ro.step_completion - previous
    if kind == "env":
        return ro.rewards
    raise ValueError(f"reward must be one of {list(GOAL_REWARDS)}, got {kind!r}")


def episode_metrics(ro: Rollout, prefix: str) -> dict[str, jax.Array]:
    """RRF's per-episode scalars of a rollout: "<prefix>/success" (goal done at the last step), "success_ever",
    "step_completion" (final), "env_return", "invalid", "episodes_done_early"."""
    return {
        f"{prefix}/success": jnp.mean(ro.success[-1]),
        f"{prefix}/success_ever": jnp.mean(jnp.max(ro.success * ro.valid, axis=0)),
        f"{prefix}/step_completion": jnp.mean(ro.step_completion[-1]),
        f"{prefix}/env_return": jnp.mean(jnp.sum(ro.rewards * ro.valid, axis=0)),
        f"{prefix}/invalid": jnp.mean(ro.invalid[-1]),
        f"{prefix}/episodes_done_early": 1.0 - jnp.mean(ro.valid[-1]),
    }


def level_update(
    npg_config: NPGConfig,
    value_fns: ValueFns,
    params: PolicyParams,
    value_state: ValueState,
    key: jax.Array,
    obs: jax.Array,
    actions: jax.Array,
    rewards: jax.Array,
    dones: jax.Array,
    to_go: jax.Array,
    valid: jax.Array,
    iteration: jax.Array,
    gamma: float | None = None,
    demos: dict[str, jax.Array] | None = None,
) -> tuple[PolicyParams, ValueState, dict[str, jax.Array]]:
    """One level's policy-gradient step, as RRF's: values, GAE, NPG/DAPG step, value refit, log-std floor.

    Args:
      npg_config: NPG/DAPG settings (gamma unless `gamma` is given, GAE lambda, delta, lambda_k).
      value_fns: `make_value` functions of this level's baseline.
      params: the level's `PolicyParams`; its input is obs = concat(state, goal).
      value_state: the baseline's `ValueState`.
      key: PRNG key of the value refit.
      obs: [T, B, S + G] policy inputs.
      actions: [T, B, A] actions taken (subgoals for a high level).
      rewards: [T, B] rewards.
      dones: [T, B] 1 where nothing is bootstrapped past step t; the last step must be terminal (the
        bootstrap value of t = T is 0).
      to_go: [T, B] the value's time feature (steps left).
      valid: [T, B] float 0/1 samples to use.
      iteration: [] k of the DAPG schedule.
      gamma: discount of this level (None: npg_config.gamma).
      demos: optional DAPG demo batch {"obs" [N, S + G], "actions" [N, A]}.

    Returns:
      (params, value_state, metrics "npg/*" and "value/*").
    """
    t_len, b = rewards.shape
    chex.assert_shape([dones, to_go, valid], (t_len, b))
    chex.assert_rank([obs, actions], 3)
    gamma = npg_config.gamma if gamma is None else gamma
    values = value_fns.predict(value_state.params, obs, to_go)
    values = jnp.concatenate([values, jnp.zeros((1, b), jnp.float32)], axis=0)
    adv, returns = gae(rewards, values, dones, gamma, npg_config.gae_lambda)
    batch = {
        "obs": obs.reshape(t_len * b, -1),
        "actions": actions.reshape(t_len * b, -1),
        "advantages": adv.reshape(-1),
        "mask": valid.reshape(-1),
    }
    new, npg_metrics = npg_update(npg_config, _apply, params, batch, iteration, demos)
    value_state, value_metrics = value_fns.fit(
        value_state, key, batch["obs"], to_go.reshape(-1), returns.reshape(-1), batch["mask"]
    )
    return clamp_log_std(new), value_state, {**npg_metrics, **value_metrics}


def semi_mdp_rewards(
    rewards: jax.Array, dones: jax.Array, valid: jax.Array, high_period: int, gamma: float
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """RRF's high-level semi-MDP: per-step rewards -> one discounted reward per H-step decision.

    Args:
      rewards: [T, B] per-step high-level rewards (already masked).
      dones: [T, B] env dones.
      valid: [T, B] valid steps.
      high_period: H.
      gamma: per-step discount (decisions are then discounted by gamma^H).

    Returns:
      (decision rewards [J, B] = sum_k gamma^k r(t_j + k), dones [J, B] (the last decision terminal),
       valid [J, B] of the decision steps, starts [J] = j H), J = ceil(T / H).
    """
    t_len, b = rewards.shape
    j_len = math.ceil(t_len / high_period)
    starts = jnp.arange(j_len) * high_period
    pad = j_len * high_period - t_len
    r = jnp.pad(rewards, ((0, pad), (0, 0))).reshape(j_len, high_period, b)
    discount = gamma ** jnp.arange(high_period, dtype=jnp.float32)
    seg_rewards = jnp.einsum("jkb,k->jb", r, discount)
    seg_dones = jnp.pad(dones, ((0, pad), (0, 0))).reshape(j_len, high_period, b).max(axis=1)
    return seg_rewards, seg_dones.at[-1].set(1.0), valid[starts], starts


def _broadcast_goal(goal: Goal, b: int) -> Goal:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), goal)


# ---------------------------------------------------------------------------------------------------------
# Flat fine-tuning: BC + NPG, GCBC + NPG, DAPG-BC, DAPG-GCBC


@dataclasses.dataclass(frozen=True)
class FlatConfig:
    """Fine-tuning of a flat goal-conditioned policy on one compound goal (paper Sec. 5 baselines 1-4).

    Attributes:
      variant: "npg" (BC/GCBC + fine-tuning) or "dapg" (DAPG-BC / DAPG-GCBC: + the demo likelihood term).
      relabel: the DAPG demo tuples: relabelled goals s_{t+w} (GCBC) or the demo's final state (BC).
      gcbc_window: relabelling window of the DAPG demo tuples (None: the rest of the demo, as `ril`'s GCBC).
      reward: compound-goal reward, `goal_reward`'s kinds. The default "progress" is RRF's high-level reward:
        the flat policy has no subgoals, so the compound goal is its only reward; "sparse" on the full goal
        state also asks the arm to return to the goal's (arbitrary) arm pose, which the success test does not.
      eps: threshold of the sparse and element-wise rewards.
      num_rollouts: B per iteration (100, as RRF).
      num_steps: T (280).
      npg: NPG/DAPG settings.
      value: value baseline; None is ValueConfig(time_scale=T) (time feature: steps to go in the episode).
      demo_batch_size: demo tuples per DAPG term.
      finetune_log_std: set the policy's log-std parameter to this at `init` (floored at min_log_std), as
        `RRFConfig.finetune_log_std` does for the relay low level; None keeps the imitation's.
    """

    variant: str = "npg"
    relabel: bool = True
    gcbc_window: int | None = None
    reward: str = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    npg: NPGConfig = NPGConfig()  # noqa: RUF009 (frozen)
    value: ValueConfig | None = None
    demo_batch_size: int = 128
    finetune_log_std: float | None = None

    def __post_init__(self):
        _check_choice("variant", self.variant, FLAT_VARIANTS)
        _check_choice("reward", self.reward, GOAL_REWARDS)
        _check_sizes(self, ("num_rollouts", "num_steps", "demo_batch_size"))


@struct.dataclass
class FlatState:
    """Attributes: params (flat `PolicyParams`), value (`ValueState`), relay_data (None for NPG), goal,
    iteration [] int32."""

    params: PolicyParams
    value: ValueState
    relay_data: RelayData | None
    goal: Goal
    iteration: jax.Array


class Functions(NamedTuple):
    """Pure (init, train_iteration, update) of a baseline: train_iteration(state, key) is the MJX rollout of
    `rollout_key(key)` followed by update(state, rollout, key), which takes the same iteration key (a rollout
    made elsewhere, e.g. by C MuJoCo in `c_rollout`, feeds it the same way)."""

    init: Any
    train_iteration: Any
    update: Any


def rollout_key(key: jax.Array) -> jax.Array:
    """The rollout's key of a flat / HRL iteration key (the first of its three-way split)."""
    return jax.random.split(key, 3)[0]


def act_fn(kind: str, params: Any, high_period: int = 0, deterministic: bool = False):
    """One world's act of a baseline's policy in `rollout`'s protocol, (key, state, goal, t, carried subgoal)
    -> (action, subgoal, log_prob, high_log_prob): kind "flat", "hierarchical" (absolute subgoals every
    high_period steps, RPL's) or "relative" (HIRO's goal transition; the carried subgoal is the absolute
    target). For stepping the same policy outside MJX (`c_rollout.sample_step(act_of=...)`)."""
    if kind == "flat":
        return _rollout._flat_act(params, deterministic)
    if kind == "hierarchical":
        return _rollout._hierarchical_act(params, high_period, deterministic)
    if kind == "relative":
        return _relative_act(params, high_period, deterministic)
    raise ValueError(f"act kind must be one of flat, hierarchical, relative, got {kind!r}")


def make_flat_finetune(env: Any, config: FlatConfig, goal: Goal | None = None) -> Functions:
    """Flat fine-tuning for `env` and `config`.

    Returns:
      Functions with
        init(key, params, relay_data=None, goal=None) -> FlatState: params is the flat `PolicyParams` (a
          `ril` GCBC policy); relay_data is required for "dapg".
        train_iteration(state, key) -> (state, metrics): B flat rollouts of T steps on the goal, rewards
          `goal_reward`, GAE with the episode's end terminal, NPG/DAPG step, value refit. Metrics: "flat/*"
          of `episode_metrics`, "flat/reward" (mean per valid step), "flat/return" (per episode),
          "flat/iteration", "npg/*", "value/*".
    """
    default_goal = goal
    b, t_len = config.num_rollouts, config.num_steps
    value_fns = make_value(config.value or ValueConfig(time_scale=float(t_len)))
    to_go = jnp.broadcast_to((t_len - jnp.arange(t_len)).astype(jnp.float32)[:, None], (t_len, b))
    last = jnp.zeros((t_len, b), jnp.float32).at[-1].set(1.0)
    uses_demos = config.variant == "dapg"

    def init(key, params: PolicyParams, relay_data: RelayData | None = None, goal: Goal | None = None):
        g = default_goal if goal is None else goal
        if g is None:
            raise ValueError("no goal: pass one to make_flat_finetune or to init")
        if uses_demos and relay_data is None:
            raise ValueError("variant 'dapg' needs relay_data for its demo term")
        if config.finetune_log_std is not None:
            params = set_log_std(params, config.finetune_log_std)
        obs_dim = params.config.obs_dim + params.config.goal_dim
        return FlatState(params=params, value=value_fns.init(key, obs_dim),
                         relay_data=relay_data if uses_demos else None, goal=g,
                         iteration=jnp.zeros((), jnp.int32))

    def update(state: FlatState, ro: Rollout, key: jax.Array):
        _, k_demo, k_value = jax.random.split(key, 3)
        ok = ro.valid * (1.0 - ro.invalid)
        rewards = goal_reward(config.reward, config.eps, ro) * ok
        obs = jnp.concatenate([ro.states[:-1], ro.subgoals], axis=-1)  # subgoals: the goal at every step
        demos = None
        if uses_demos:
            rb = sample_gcbc(k_demo, state.relay_data, config.demo_batch_size, relabel=config.relabel,
                             window=config.gcbc_window)
            demos = {"obs": jnp.concatenate([rb.state, rb.goal], axis=-1), "actions": rb.target}
        params, value, metrics = level_update(
            config.npg, value_fns, state.params, state.value, k_value, obs, ro.actions, rewards,
            jnp.maximum(last, ro.dones), to_go, ro.valid, state.iteration, demos=demos)
        metrics.update(episode_metrics(ro, "flat"))
        metrics.update({
            "flat/reward": jnp.sum(rewards * ro.valid) / jnp.maximum(jnp.sum(ro.valid), 1.0),
            "flat/return": jnp.mean(jnp.sum(rewards * ro.valid, axis=0)),
            "flat/iteration": state.iteration.astype(jnp.float32),
        })
        return state.replace(params=params, value=value, iteration=state.iteration + 1), metrics

    def train_iteration(state: FlatState, key: jax.Array):
        ro = flat_rollout(env, state.params, rollout_key(key), _broadcast_goal(state.goal, b), t_len,
                          deterministic=False)
        return update(state, ro, key)

    return Functions(init=init, train_iteration=train_iteration, update=update)


# ---------------------------------------------------------------------------------------------------------
# Oracle segmentation (Appendix C)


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


# ---------------------------------------------------------------------------------------------------------
# HIRO (relative goals, both levels, from scratch) and pre-train-low (absolute goals, high level only)


def _relative_act(params: HierarchicalParams, high_period: int, deterministic: bool):
    """rollout's act protocol with HIRO goals; the carried "subgoal" is the segment's absolute target A."""
    def act(key, state, goal, t, target):
        k_high, k_low = jax.random.split(key)
        delta, high_logp = policy_sample(params.high, k_high, state, goal, deterministic)
        is_high = t % high_period == 0
        target = jnp.where(is_high, state + delta, target)
        action, logp = policy_sample(params.low, k_low, state, target - state, deterministic)
        return action, target, logp, jnp.where(is_high, high_logp, 0.0)

    return act


def hrl_rollout(env: Any, params: HierarchicalParams, key: jax.Array, goal: Goal, num_steps: int,
                high_period: int, relative_goals: bool, deterministic: bool = False) -> Rollout:
    """B hierarchical rollouts with absolute subgoals (= `rollout.hierarchical_rollout`) or HIRO's relative goals.

    With relative goals the high level outputs g_{t_j} at t_j = j H, the low level acts on
    pi_l(a | s_t, g_t) with g_t = s_{t_j} + g_{t_j} - s_t (HIRO's goal transition), and `Rollout.subgoals`
    holds the absolute target s_{t_j} + g_{t_j}, so `low_goals` and `high_actions` recover what each level saw.

    Args:
      env, params, key, goal ([B] leading axis), num_steps (T), high_period (H), deterministic: as
        `rollout.hierarchical_rollout`.
      relative_goals: static; HIRO's parametrisation.

    Returns:
      `Rollout` of T steps.
    """
    if not relative_goals:
        return hierarchical_rollout(env, params, key, goal, num_steps, high_period, deterministic)
    act = _relative_act(params, high_period, deterministic)
    out, final, init_completion = _rollout._scan(env, act, key, goal, num_steps, record=True)
    high_steps = (jnp.arange(num_steps) % high_period == 0).astype(jnp.float32)
    return _rollout._to_rollout(out, final, goal, init_completion, high_steps)


def low_goals(ro: Rollout, relative_goals: bool) -> jax.Array:
    """[T, B, S] the goal input of the low level at each step (A - s_t with relative goals)."""
    return ro.subgoals - ro.states[:-1] if relative_goals else ro.subgoals


def high_actions(ro: Rollout, starts: jax.Array, relative_goals: bool) -> jax.Array:
    """[J, B, S] the high level's outputs at the decision steps `starts` [J]."""
    sub = ro.subgoals[starts]
    return sub - ro.states[starts] if relative_goals else sub


@dataclasses.dataclass(frozen=True)
class HRLConfig:
    """On-policy goal-conditioned HRL by NPG (HIRO from scratch; pre-train-low-level).

    Attributes:
      relative_goals: HIRO's relative goals and goal transition (True) or RPL's absolute subgoals.
      finetune: "both" levels (HIRO) or the "high" level only (pre-train-low: the low level stays as given).
      low_reward: r_l(s_{t+1}, target), `rrf.low_reward`'s kinds; "euclidean" is HIRO's -||s + g - s'||.
      high_reward: per-step high-level reward, `goal_reward`'s kinds (default RRF's "progress").
      eps: threshold of the sparse and element-wise rewards.
      num_rollouts: B (100).
      num_steps: T (280).
      high_period: H, steps per high-level decision and the low-level horizon (HIRO: 10).
      npg: NPG settings of the low level.
      npg_high: of the high level; None uses `npg`.
      low_value: None is ValueConfig(time_scale=H) (steps to go in the segment), as RRF's.
      high_value: None is ValueConfig(time_scale=T).
    """

    relative_goals: bool = True
    finetune: str = "both"
    low_reward: str = "euclidean"
    high_reward: str = "progress"
    eps: float = 0.3
    num_rollouts: int = 100
    num_steps: int = 280
    high_period: int = 10
    npg: NPGConfig = NPGConfig()  # noqa: RUF009 (frozen)
    npg_high: NPGConfig | None = None
    low_value: ValueConfig | None = None
    high_value: ValueConfig | None = None

    def __post_init__(self):
        _check_choice("finetune", self.finetune, HRL_FINETUNE)
        _check_choice("low_reward", self.low_reward, LOW_REWARDS)
        _check_choice("high_reward", self.high_reward, GOAL_REWARDS)
        _check_sizes(self, ("num_rollouts", "num_steps", "high_period"))


@struct.dataclass
class HRLState:
    """Attributes: params (`HierarchicalParams`), value_low (None when only the high level trains),
    value_high, goal, iteration [] int32."""

    params: HierarchicalParams
    value_low: ValueState | None
    value_high: ValueState
    goal: Goal
    iteration: jax.Array


def pretrain_low_params(key: jax.Array, ril_params: HierarchicalParams) -> HierarchicalParams:
    """Pre-train-low's start: the imitation low level and a fresh high level of the same shape. The fresh one
    keeps the imitation's normaliser (demo-state statistics, not learnt behaviour), so its first subgoals are
    near the mean demo state rather than at the origin of joint space."""
    high = init_policy(key, ril_params.high.config, ril_params.high.normalizer)
    return ril_params.replace(high=high)


def make_hrl(env: Any, config: HRLConfig, goal: Goal | None = None) -> Functions:
    """HIRO / pre-train-low fine-tuning for `env` and `config`.

    The low level (finetune="both") is updated as RRF's (Eq. 2 without demos): reward on the segment's
    target, each H-step segment one low-level episode. The high level as RRF's finetune="both" (Eq. 3
    without demos): one decision per segment, discounted segment rewards, gamma^H between decisions. Key use
    and init mirror `rrf.make_rrf`, so with absolute goals the high-level update is RRF's, value for value.

    Returns:
      Functions with
        init(key, params, goal=None) -> HRLState.
        train_iteration(state, key) -> (state, metrics): "hrl/*" of `episode_metrics`, "hrl/low_reward",
          "hrl/low_return" (per segment), "hrl/high_return", "hrl/iteration", "npg_high/*", "value_high/*",
          and "npg/*", "value/*" of the low level with finetune="both".
    """
    default_goal = goal
    b, t_len, h = config.num_rollouts, config.num_steps, config.high_period
    npg_high = config.npg if config.npg_high is None else config.npg_high
    value_low_fns = make_value(config.low_value or ValueConfig(time_scale=float(h)))
    value_high_fns = make_value(config.high_value or ValueConfig(time_scale=float(t_len)))
    train_low = config.finetune == "both"
    rel = config.relative_goals
    seg_last, seg_to_go = _segment_layout(t_len, h)

    def init(key: jax.Array, params: HierarchicalParams, goal: Goal | None = None) -> HRLState:
        g = default_goal if goal is None else goal
        if g is None:
            raise ValueError("no goal: pass one to make_hrl or to init")
        k_low, k_high = jax.random.split(key)  # as rrf.init
        low_in = params.low.config.obs_dim + params.low.config.goal_dim
        high_in = params.high.config.obs_dim + params.high.config.goal_dim
        return HRLState(params=params, value_low=value_low_fns.init(k_low, low_in) if train_low else None,
                        value_high=value_high_fns.init(k_high, high_in), goal=g,
                        iteration=jnp.zeros((), jnp.int32))

    def update(state: HRLState, ro: Rollout, key: jax.Array):
        _, k_low, k_high = jax.random.split(key, 3)  # as rrf.train_iteration
        ok = ro.valid * (1.0 - ro.invalid)
        r_low = low_reward(config.low_reward, config.eps, ro.states[1:], ro.subgoals) * ok
        n_segments = jnp.maximum(jnp.sum(ro.valid * seg_last[:, None]), 1.0)
        metrics = {"hrl/low_reward": jnp.sum(r_low * ro.valid) / jnp.maximum(jnp.sum(ro.valid), 1.0),
                   "hrl/low_return": jnp.sum(r_low * ro.valid) / n_segments}
        params, value_low = state.params, state.value_low
        if train_low:
            obs = jnp.concatenate([ro.states[:-1], low_goals(ro, rel)], axis=-1)
            to_go = jnp.broadcast_to(seg_to_go[:, None], (t_len, b))
            low, value_low, low_metrics = level_update(
                config.npg, value_low_fns, params.low, value_low, jax.random.split(k_low)[1], obs, ro.actions,
                r_low, jnp.maximum(seg_last[:, None], ro.dones), to_go, ro.valid, state.iteration)
            metrics.update(low_metrics)
            params = params.replace(low=low)

        r_high = goal_reward(config.high_reward, config.eps, ro) * ro.valid
        rewards, dones, valid, starts = semi_mdp_rewards(r_high, ro.dones, ro.valid, h, npg_high.gamma)
        j_len = starts.shape[0]
        goal_b = jnp.broadcast_to(state.goal.state, (j_len, b, state.goal.state.shape[-1]))
        obs = jnp.concatenate([ro.states[starts], goal_b], axis=-1)
        to_go = jnp.broadcast_to((t_len - starts).astype(jnp.float32)[:, None], (j_len, b))
        high, value_high, high_metrics = level_update(
            npg_high, value_high_fns, state.params.high, state.value_high, jax.random.split(k_high)[1], obs,
            high_actions(ro, starts, rel), rewards, dones, to_go, valid, state.iteration,
            gamma=npg_high.gamma**h)
        metrics.update(_prefix(_prefix(high_metrics, "npg/", "npg_high/"), "value/", "value_high/"))
        metrics["hrl/high_return"] = jnp.mean(jnp.sum(rewards * valid, axis=0))
        metrics.update(episode_metrics(ro, "hrl"))
        metrics["hrl/iteration"] = state.iteration.astype(jnp.float32)
        new = state.replace(params=params.replace(high=high), value_low=value_low, value_high=value_high,
                            iteration=state.iteration + 1)
        return new, metrics

    def train_iteration(state: HRLState, key: jax.Array):
        ro = hrl_rollout(env, state.params, rollout_key(key), _broadcast_goal(state.goal, b), t_len, h, rel)
        return update(state, ro, key)

    return Functions(init=init, train_iteration=train_iteration, update=update)


# ---------------------------------------------------------------------------------------------------------
# Nearest neighbour (open-loop replay)


def demo_end_states(data: RelayData) -> jax.Array:
    """[N, S] the achieved end state s_{L_n - 1} of every demo."""
    n = data.num_demos
    return data.states[jnp.arange(n), jnp.maximum(data.lengths[:n] - 1, 0)]


def element_entry_mask(elements: jax.Array) -> jax.Array:
    """[7] element indicator -> [S] float 0/1 of the state entries those elements occupy."""
    return jnp.minimum(elements.astype(jnp.float32) @ jnp.asarray(element_index_mask()), 1.0)


def nearest_neighbour_actions(data: RelayData, goal: Goal, masked: bool = True) -> tuple[jax.Array, jax.Array]:
    """The demo whose end state is closest to the goal, and its actions for open-loop replay.

    Args:
      data: `RelayData` (its N demos are the candidates; states [C, T, S], actions [C, T, A]).
      goal: one `Goal` (state [S], elements [7]).
      masked: compare only the entries of the goal's elements (what the success test checks; the goal's arm
        pose is arbitrary); False: the full state.

    Returns:
      (actions [T, A] of the chosen demo, zero past its length; index [] int32 of the demo).
    """
    chex.assert_rank(goal.state, 1)
    ends = demo_end_states(data)
    w = element_entry_mask(goal.elements) if masked else jnp.ones_like(goal.state)
    dist = jnp.sqrt(jnp.sum(w * jnp.square(ends - goal.state), axis=-1))
    dist = jnp.where(data.lengths[: data.num_demos] > 0, dist, jnp.inf)
    n = jnp.argmin(dist).astype(jnp.int32)
    keep = (jnp.arange(data.horizon) < data.lengths[n]).astype(jnp.float32)
    return data.actions[n] * keep[:, None], n


def replay_rollout(env: Any, actions: jax.Array, key: jax.Array, goal: Goal, num_steps: int) -> Rollout:
    """B worlds replaying one action sequence open loop (zeros past its end).

    Args:
      env: env (static).
      actions: [T', A] actions.
      key: PRNG key (the resets).
      goal: `Goal` with a leading [B] axis.
      num_steps: T (static).

    Returns:
      `Rollout` (log-probs 0, subgoals the goal).
    """
    chex.assert_rank(actions, 2)
    horizon = actions.shape[0]

    def act(key, state, g, t, subgoal):
        del key, state, subgoal
        a = jnp.where(t < horizon, actions[jnp.minimum(t, horizon - 1)], 0.0)
        return a, g, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32)

    out, final, init_completion = _rollout._scan(env, act, key, goal, num_steps, record=True)
    return _rollout._to_rollout(out, final, goal, init_completion, jnp.zeros((num_steps,), jnp.float32))


__all__ = [
    "FLAT_VARIANTS", "GOAL_REWARDS", "HRL_FINETUNE", "ORACLE_ELEMENTS", "FlatConfig", "FlatState", "Functions",
    "HRLConfig", "HRLState", "OracleData", "act_fn", "demo_end_states", "element_entry_mask", "episode_metrics",
    "goal_reward", "high_actions", "hrl_rollout", "level_update", "low_goals", "make_flat_finetune", "make_hrl",
    "make_oracle_data", "make_oracle_ril", "nearest_neighbour_actions", "oracle_next_split", "oracle_period",
    "oracle_segments", "pretrain_low_params", "replay_rollout", "rollout_key", "sample_oracle_high",
    "sample_oracle_low", "semi_mdp_rewards",
]
