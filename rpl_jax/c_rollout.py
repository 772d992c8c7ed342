"""The relay (or flat) policy evaluated in the kitchen stepped by C MuJoCo: Table 1's numbers on a CPU in minutes.

MJX on a CPU takes seconds per batched kitchen step (BENCHMARKS.md, "Env throughput", "MJX on a CPU"), so
`rollout.evaluate` of 17 goals x 100 rollouts x 280 steps is a GPU job. Here the same protocol runs on the host: B
`kitchen_c.CKitchen` worlds (the env's own MjModel, control law and observation noise) step under `mujoco.mj_step`,
and the policy acts on all B observations at once through `policy_step`, which the caller jits. Success and step
completion are judged by `kitchen_rules.reward_and_metrics` itself (true qpos, fixed element targets, eps; `scorer`,
which the caller jits once per env), as in training rollouts, and the scores come from `rollout.score_worlds`, so
both evaluations report the same keys. The
physics is C MuJoCo's, not MJX's: the two engines agree to ~1e-4 over a few steps on this model (tests/test_env.py),
but a closed-loop policy can amplify small differences, so the two evaluations of one policy agree statistically, not
world by world.

The same host stepping makes training rollouts: `hierarchical_rollout_c` returns the `rollout.Rollout` that
`rollout.hierarchical_rollout` makes in MJX (sampled actions, log-probabilities, subgoals, rewards and metrics
scored by `kitchen_rules.reward_and_metrics`, the same key use), for `rrf.make_rrf(...).update`: relay fine-tuning
with C MuJoCo physics on a CPU (`experiments.rpl --physics c`). `CWorlds` steps the B worlds on a thread pool
(`mj_step` releases the GIL), one slice of worlds per thread, so the result does not depend on the thread count.

Usage:
  act, score = jax.jit(policy_step(hierarchical=True, high_period=30)), jax.jit(scorer(env))  # once per env
  metrics = evaluate_c(act, params, env, goals, num_rollouts=10, score=score)
  worlds, sample = CWorlds(env.mj_model, 100), jax.jit(sample_step(high_period=30))
  ro = hierarchical_rollout_c(env, worlds, sample, params, key, goals, 280, 30, score=score)  # goals: Goal [100]
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax.kitchen_c import CKitchen, ReferenceKitchen
from rpl_jax.networks import HierarchicalParams, low_level_goal, PolicyParams, policy_apply, relay_act_fn
from rpl_jax.rollout import Rollout, score_worlds

# act(params, states [B, S], goals [B, G], t [], subgoals [B, G]) -> (actions [B, A], subgoals [B, G])
ActFn = Callable[..., tuple[jax.Array, jax.Array]]


_BAD_VALUE_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL,
                                         mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL)]


def _bad_value_warnings(data: mujoco.MjData) -> int:
    return sum(int(data.warning[w].number) for w in _BAD_VALUE_WARNINGS)


def policy_step(hierarchical: bool = True, high_period: int = 30) -> ActFn:
    """The policy means on a batch, as `rollout.evaluate` acts: a hierarchical policy proposes a subgoal at
    t % high_period == 0 and holds it in between; a flat policy's subgoal is the goal. Pure; jit it once and call
    it with any policy of that kind (the parameters are an argument, not compiled in).

    Returns:
      act(params, states [B, S], goals [B, G], t [] int32, subgoals [B, G]) -> (actions [B, A], subgoals [B, G]);
      ValueError when params are not `HierarchicalParams` (hierarchical) or `PolicyParams` (flat).
    """
    apply = jax.vmap(lambda p, s, g: policy_apply(p, s, g)[0], in_axes=(None, 0, 0))
    kind = HierarchicalParams if hierarchical else PolicyParams

    def act(params, states, goals, t, subgoals):
        if not isinstance(params, kind):
            raise ValueError(f"hierarchical={hierarchical} needs {kind.__name__}, got {type(params).__name__}")
        if not hierarchical:
            return apply(params, states, goals), goals
        subgoals = jnp.where(t % high_period == 0, apply(params.high, states, goals), subgoals)
        return apply(params.low, states, low_level_goal(params, subgoals, goals)), subgoals

    return act


def replay_act(actions: np.ndarray, states: np.ndarray, goals: np.ndarray, t, subgoals: np.ndarray):
    """Open-loop replay in `evaluate_c`'s act protocol, the parameters being one action sequence [T', A] (zeros
    from T' on): every world gets actions[t]. C MuJoCo's counterpart of `baselines.replay_rollout` (the
    nearest-neighbour baseline); numpy, no jit needed."""
    actions = np.asarray(actions)
    a = actions[int(t)] if int(t) < len(actions) else np.zeros(actions.shape[1:], actions.dtype)
    return np.broadcast_to(a, (states.shape[0],) + a.shape), subgoals


class CWorlds:
    """B C MuJoCo kitchens (`kitchen_c.CKitchen`: the env's control law and observation noise) stepped together.

    Args:
      model: the kitchen MjModel (`KitchenEnv.mj_model`).
      num_worlds: B.
      robot_noise_ratio, object_noise_ratio: observation noise (the env's defaults).
      num_threads: threads stepping the worlds (0: one per CPU core); each steps a fixed slice of worlds.
      reset_noise: uniform noise amplitude (rad) on the 7 arm joints' initial qpos (`KitchenConfig.reset_noise`),
        drawn from each world's own generator at `reset`.
      reference: step gymnasium-robotics' FrankaKitchen-v1 itself (`kitchen_c.ReferenceKitchen`: its control loop,
        its noise, the stock model) instead of `model` with KitchenEnv's control law; `model` is then unused.
    """

    def __init__(self, model: mujoco.MjModel | None, num_worlds: int, robot_noise_ratio: float = 0.01,
                 object_noise_ratio: float = 0.0005, num_threads: int = 0, reset_noise: float = 0.0,
                 reference: bool = False):
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.reset_noise = reset_noise
        world = ((lambda: ReferenceKitchen(robot_noise_ratio, object_noise_ratio)) if reference else
                 (lambda: CKitchen(model, robot_noise_ratio, object_noise_ratio)))
        self.worlds = [world() for _ in range(num_worlds)]
        n = max(1, min(num_threads or os.cpu_count() or 1, num_worlds))
        self._slices = np.array_split(np.arange(num_worlds), n)
        self._pool = ThreadPoolExecutor(n) if n > 1 else None
        self.ok = np.ones(num_worlds, bool)
        self.states = np.zeros((num_worlds, KR.STATE_SIZE), np.float32)

    def __len__(self) -> int:
        return len(self.worlds)

    def close(self) -> None:
        """Shuts the stepping threads down (also on leaving a `with CWorlds(...) as worlds:` block); the worlds
        still step afterwards, on the calling thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
            self._slices = [np.arange(len(self.worlds))]

    def __enter__(self) -> CWorlds:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Every world to the reference initial state, world i's noise generator seeded with seeds[i].
        Returns the observed states [B, S]."""
        for w, seed in zip(self.worlds, seeds, strict=True):
            w.rng = np.random.default_rng(int(seed))
            qpos = None
            if self.reset_noise > 0:  # as KitchenEnv.reset; the default start draws nothing
                qpos = w.rules.start_qpos(np.array(KR.INIT_QPOS, np.float64), self.reset_noise,
                                          w.rng.uniform(-1.0, 1.0, 7))
            w.reset(qpos)
        self.ok[:] = True
        self.states = np.stack([w.observe() for w in self.worlds]).astype(np.float32)
        return self.states.copy()

    def _step_slice(self, idx: np.ndarray, actions: np.ndarray) -> None:
        for i in idx:
            if not self.ok[i]:
                continue  # a diverged world stays frozen at its last good state, as in KitchenEnv
            w = self.worlds[i]
            qpos, qvel, obs = w.data.qpos.copy(), w.data.qvel.copy(), self.states[i].copy()
            warned = _bad_value_warnings(w.data)
            self.states[i] = w.step(actions[i])
            # C MuJoCo zeroes a bad control and resets the data on a bad acceleration (with a warning) rather than
            # propagate NaN; KitchenEnv marks such a world invalid, so the count of those warnings is checked too.
            if _bad_value_warnings(w.data) > warned or not w.rules.physics_ok(w.data.qpos, w.data.qvel):
                self.ok[i] = False
                w.data.qpos[:], w.data.qvel[:], self.states[i] = qpos, qvel, obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """actions [B, A] -> (observed states [B, S], true qpos [B, S], ok [B] bool: physics still valid)."""
        actions = np.asarray(actions, np.float64)
        if self._pool is None:
            self._step_slice(self._slices[0], actions)
        else:
            list(self._pool.map(lambda idx: self._step_slice(idx, actions), self._slices))
        qpos = np.stack([w.data.qpos[:KR.STATE_SIZE] for w in self.worlds])
        return self.states.copy(), qpos, self.ok.copy()


def sample_step(high_period: int = 30, act_of: Callable | None = None,
                high_mean: bool = False) -> Callable[..., tuple[jax.Array, ...]]:
    """One sampling step of the relay policy on a batch, with `rollout.hierarchical_rollout`'s key use (one
    step key split over the B worlds, then high/low as `networks.hierarchical_act`). Pure; jit it once.

    Args:
      high_period: H of the relay policy.
      act_of: params -> one world's act in the rollouts' protocol (`networks.ActFn`, e.g.
        `baselines.act_fn("flat", p)`) to sample another kind of policy with the same key use; None: the relay
        policy's.
      high_mean: the relay policy's high level proposes its mean (as `rollout.hierarchical_rollout(high_mean=True)`).

    Returns:
      sample(params, key, states [B, S], goals [B, G], t [] int32, subgoals [B, G]) ->
        (actions [B, A], subgoals [B, G], log_probs [B], high_log_probs [B]).
    """
    def sample(params, key, states, goals, t, subgoals):
        one = act_of(params) if act_of is not None else relay_act_fn(params, high_period, False, high_mean)
        act = jax.vmap(one, in_axes=(0, 0, 0, None, 0))
        return act(jax.random.split(key, states.shape[0]), states, goals, t, subgoals)

    return sample


def mean_step(act_of: Callable) -> ActFn:
    """`evaluate_c`'s act protocol from a deterministic act of the rollouts' protocol (`networks.ActFn`; params ->
    (key, state, goal, t, subgoal) -> (action, subgoal, ...), e.g. `baselines.act_fn("relative", p, 10,
    deterministic=True)`), for the policies `policy_step` does not cover (HIRO's relative goals). Pure; jit it
    once."""
    def act(params, states, goals, t, subgoals):
        keys = jax.random.split(jax.random.PRNGKey(0), states.shape[0])  # unused: the act is deterministic
        actions, subgoals, _, _ = jax.vmap(act_of(params), in_axes=(0, 0, 0, None, 0))(keys, states, goals, t,
                                                                                         subgoals)
        return actions, subgoals

    return act


# score(qpos [T, B, S], goal_states [B, S], elements [B, 7]) -> (reward, success, step_completion), each [T, B],
# and the per-step completion of every element [T, B, 7] (`kitchen_rules.ELEMENT_METRICS` order)
ScoreFn = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array, jax.Array]]


def scorer(env: Any) -> ScoreFn:
    """The [T, B] scoring of true qpos with `kitchen_rules.reward_and_metrics` (the env's reward kind and eps, as
    `KitchenEnv.reward_and_metrics`) that `hierarchical_rollout_c` and `evaluate_c` take as `score`. Pure; jit it
    once per env and pass that jitted copy to every call with the env."""
    reward, eps = env.config.reward, env.config.eps

    def score(qpos, goal_states, elements):
        goal = KR.Goal(state=goal_states, elements=elements)
        per_world = jax.vmap(lambda q, g: KR.reward_and_metrics(q, g, reward, eps))
        r, m = jax.vmap(lambda q: per_world(q, goal))(qpos)
        return r, m["success"], m["step_completion"], jnp.stack([m[name] for name in KR.ELEMENT_METRICS], axis=-1)

    return score


def hierarchical_rollout_c(
    env: Any,
    worlds: CWorlds,
    sample: Callable[..., tuple[jax.Array, ...]],
    params: HierarchicalParams,
    key: jax.Array,
    goal: KR.Goal,
    num_steps: int = 280,
    high_period: int = 30,
    *,
    score: ScoreFn,
) -> Rollout:
    """`rollout.hierarchical_rollout` (sampled actions) with the worlds stepped by C MuJoCo.

    Keys as the MJX rollout uses them: (reset, steps) = split(key); the reset key seeds each world's
    observation noise, step t's key drives both levels' samples. Done after the env's episode_length steps or
    when a world's physics diverges (it then stays frozen, marked invalid), as in KitchenEnv.

    Args:
      env: the `KitchenEnv` whose mj_model the worlds step and whose config gives the episode length (its
        reward kind and eps score the worlds through `score`).
      worlds: `CWorlds` of B worlds.
      sample: `sample_step(high_period)`, jitted by the caller.
      params: `HierarchicalParams`.
      key: PRNG key.
      goal: `Goal` with a leading [B] axis.
      num_steps: T.
      high_period: H, as `sample` was built with (it only fills `Rollout.high_steps`; 0: none, a flat
        policy's rollout).
      score: `scorer(env)`, jitted by the caller (once per env).

    Returns:
      `Rollout` of T steps and B worlds (jax arrays).
    """
    b = len(worlds)
    goal_states = jnp.asarray(goal.state, jnp.float32)
    if goal_states.shape[0] != b:
        raise ValueError(f"goal has {goal_states.shape[0]} worlds, worlds has {b}")
    k_reset, k_steps = jax.random.split(key)
    seeds = np.asarray(jax.random.randint(k_reset, (b,), 0, np.iinfo(np.int32).max))
    states = np.empty((num_steps + 1, b, KR.STATE_SIZE), np.float32)
    qpos = np.empty((num_steps + 1, b, KR.STATE_SIZE), np.float32)
    ok = np.empty((num_steps, b), bool)
    out: dict[str, list] = {"actions": [], "subgoals": [], "log_probs": [], "high_log_probs": []}
    states[0] = worlds.reset(seeds)
    qpos[0] = np.stack([w.data.qpos[:KR.STATE_SIZE] for w in worlds.worlds])
    subgoal = jnp.zeros_like(goal_states)  # ignored at t = 0 (a high step)
    for t, k in enumerate(jax.random.split(k_steps, num_steps)):
        action, subgoal, logp, high_logp = sample(params, k, jnp.asarray(states[t]), goal_states, jnp.int32(t),
                                                  subgoal)
        for name, v in zip(out, (action, subgoal, logp, high_logp), strict=True):
            out[name].append(v)
        states[t + 1], qpos[t + 1], ok[t] = worlds.step(np.asarray(action))
    reward, success, completion, _ = score(jnp.asarray(qpos), goal_states, jnp.asarray(goal.elements))
    invalid = jnp.asarray(~ok, jnp.float32)  # cumulative: a world never recovers
    truncation = (jnp.arange(1, num_steps + 1) >= env.config.episode_length).astype(jnp.float32)[:, None]
    dones = jnp.maximum(truncation, invalid)
    # A world that diverged at step t scores its frozen state from then on, as KitchenEnv's metrics do; the
    # env's reward of the diverging step itself is 0.
    first_bad = invalid * (1.0 - jnp.concatenate([jnp.zeros((1, b)), invalid[:-1]], axis=0))
    stacked = {name: jnp.stack(v) for name, v in out.items()}
    return Rollout(
        states=jnp.asarray(states),
        goals=goal_states,
        actions=stacked["actions"],
        subgoals=stacked["subgoals"],
        high_steps=(jnp.arange(num_steps) % max(high_period, 1) == 0).astype(jnp.float32) * (high_period > 0),
        rewards=reward[1:] * (1.0 - first_bad),
        dones=dones,
        valid=KR.valid_mask(dones),
        success=success[1:],
        step_completion=completion[1:],
        invalid=invalid,
        initial_completion=completion[0],
        log_probs=stacked["log_probs"],
        high_log_probs=stacked["high_log_probs"],
    )


# FrankaKitchen-v1 worlds stepped at once by `run_c` (each env holds a model and data of its own, ~57 MB: memory,
# not speed, sets it; one group of 100 is ~6 GB).
REFERENCE_WORLDS = 100


def evaluate_c(
    act: ActFn,
    params: HierarchicalParams | PolicyParams,
    env: Any,
    goals: KR.Goal,
    num_rollouts: int,
    num_steps: int = 280,
    seed: int = 0,
    robot_noise_ratio: float | None = None,
    object_noise_ratio: float | None = None,
    num_threads: int = 0,
    first_states: bool = False,
    reset_noise: float | None = None,
    *,
    score: ScoreFn,
    reference: bool = False,
) -> dict[str, np.ndarray] | tuple[dict[str, np.ndarray], np.ndarray]:
    """K goals x R rollouts of `act` in C MuJoCo, scored as `rollout.evaluate` scores them.

    Args:
      act: `policy_step(...)`, jitted by the caller.
      params: the policy `act` is called with.
      env: the `KitchenEnv` whose mj_model the worlds step and whose reward kind and eps judge every step
        (through `score`, as in `hierarchical_rollout_c`: eps and element targets as KitchenEnv's).
      goals: `Goal` with a leading [K] axis (world i evaluates goal i // R).
      num_rollouts: R per goal.
      num_steps: T control steps per episode.
      seed: seeds world i's observation noise with (seed, i).
      robot_noise_ratio, object_noise_ratio: observation noise (None: the env's).
      num_threads: threads stepping the worlds (`CWorlds`; 0: one per core); the result does not depend on it.
      first_states: also return world 0's observed states [T + 1, S] (for a video).
      reset_noise: arm noise at reset (None: the env's `KitchenConfig.reset_noise`; 0: the fixed start).
      score: `scorer(env)`, jitted by the caller (once per env).
      reference: act in gymnasium-robotics' FrankaKitchen-v1 itself (`CWorlds(reference=True)`), scored by the
        same judge; the env then gives only the judge and the noise settings.

    Returns:
      `rollout.evaluate`'s keys as numpy: per goal [K] "eval/success", "eval/success_ever",
      "eval/step_completion", "eval/step_completion_std", "eval/invalid", FrankaKitchen-v1's own count
      "eval/tasks_completed" and "eval/success_tasks" (`rollout.score_worlds`), and the scalars "eval/mean_...";
      with first_states, (those metrics, states [T + 1, S]).
    """
    config = env.config
    robot = config.robot_noise_ratio if robot_noise_ratio is None else robot_noise_ratio
    obj = config.object_noise_ratio if object_noise_ratio is None else object_noise_ratio
    arm = config.reset_noise if reset_noise is None else reset_noise
    goal_states = np.repeat(np.asarray(goals.state, np.float32), num_rollouts, axis=0)  # [B, S]
    elements = np.repeat(np.asarray(goals.elements, np.float32), num_rollouts, axis=0)  # [B, 7]
    k, b = goals.state.shape[0], goal_states.shape[0]
    qpos, invalid, first = run_c(act, params, env.mj_model, goal_states, num_steps, seed, robot, obj, num_threads,
                                 arm, reference)
    _, success, completion, done = score(jnp.asarray(qpos), jnp.asarray(goal_states), jnp.asarray(elements))
    valid = 1.0 - np.concatenate([np.zeros((1, b), np.float32), invalid[:-1]])  # up to and including the first done
    metrics = score_worlds(success, valid, completion, invalid, k, num_rollouts, elements_done=done,
                           goal_elements=elements)
    metrics = {name: np.asarray(v, np.float64) for name, v in jax.device_get(metrics).items()}
    return (metrics, first) if first_states else metrics


def run_c(
    act: ActFn,
    params: HierarchicalParams | PolicyParams,
    mj_model: Any,
    goal_states: np.ndarray,
    num_steps: int,
    seed: int,
    robot_noise_ratio: float,
    object_noise_ratio: float,
    num_threads: int = 0,
    reset_noise: float = 0.0,
    reference: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """B episodes of `act` in C MuJoCo, world i seeded (seed, i), each toward its row of `goal_states` [B, S].

    The rollout loop of `evaluate_c`, kept apart for diagnostics that need the trajectories themselves
    (`benchmarks.element_gap`). Returns (true qpos [T, B, S], invalid [T, B] (1.0 from a world's divergence on), world 0's observed states
    [T + 1, S]).
    """
    b = goal_states.shape[0]
    qpos = np.zeros((num_steps, b, KR.STATE_SIZE), np.float32)
    invalid = np.zeros((num_steps, b), np.float32)
    # FrankaKitchen-v1 keeps a model and data per env (~57 MB each: 17 goals x 50 worlds at once took 24 GB), so
    # its worlds run REFERENCE_WORLDS at a time, each group freed before the next is made; world i keeps its seed
    # (seed, i) whatever group it runs in.
    step = min(b, REFERENCE_WORLDS) if reference else b
    first = []
    for lo in range(0, b, step):
        hi = min(b, lo + step)
        with CWorlds(mj_model, hi - lo, robot_noise_ratio, object_noise_ratio, num_threads, reset_noise,
                     reference=reference) as worlds:
            states = worlds.reset([np.random.SeedSequence([seed, i]).generate_state(1)[0] for i in range(lo, hi)])
            subgoals = np.zeros_like(goal_states[lo:hi])
            if lo == 0:
                first.append(states[0])
            for t in range(num_steps):
                actions, subgoals = act(params, states, goal_states[lo:hi], np.int32(t), subgoals)
                actions, subgoals = np.asarray(actions), np.asarray(subgoals)
                states, qpos[t, lo:hi], ok = worlds.step(actions)
                if lo == 0:
                    first.append(states[0])
                invalid[t, lo:hi] = ~ok
        del worlds  # before the next group's envs exist (two groups at once ran a 24 GB machine out of memory)
    return qpos, invalid, np.stack(first)
