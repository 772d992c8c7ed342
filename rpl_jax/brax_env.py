"""The MJX kitchen as a Brax environment, for `brax.training.agents.ppo.train` (and Brax's other agents).

`KitchenBraxEnv(config, goal=None)` is a `brax.envs.Env`: `reset(rng)` and `step(state, action)` return Brax's
`State(pipeline_state, obs, reward, done, metrics, info)`, with `dt` (0.08 s), `observation_size` (60),
`action_size` (9) and `backend` ("mjx"). It adds no wrappers of its own: `ppo.train` applies Brax's training
wrappers (`brax.envs.wrappers.training.wrap`: vmap, `EpisodeWrapper`, `AutoResetWrapper`) as it does for Brax's own
envs, and `wrap` may be applied by hand the same way.

- obs: [60] float32, the observed (noisy) 30-D state followed by the 30-D goal state (`KitchenEnv`'s obs["state"]
  and obs["goal"] concatenated): a flat PPO policy reads one vector.
- reward: `KitchenEnv`'s, as `KitchenConfig.reward` sets it ("sparse": 1 while every goal element is within eps of
  its target; "elementwise": how many are), 0 on a step whose physics was invalid.
- done: 1 only when the physics went invalid (NaN or a qvel blow-up, or a Warp capacity overflow): the world keeps
  its last good data and the episode ends as a termination (Brax: no bootstrapping). The time limit is Brax's:
  `EpisodeWrapper(episode_length)` (ppo.train's `episode_length`) ends the episode and marks it
  `info["truncation"]`, so PPO can tell a timeout from a termination. `KitchenConfig.episode_length` is therefore
  ignored (the inner env's own time limit is set out of reach), else both would fire on the same step and the
  timeout would read as a termination.
- metrics (per step; Brax's wrappers sum them over an episode, e.g. `eval/episode_success` is the number of steps
  at which the goal was met): `success`, `step_completion`, `invalid`, `overflow`, `solver_limit`,
  `element/<name>` as `KitchenEnv`'s, and `first_success`, 1 on the first step of the episode at which the goal is
  met, so its episode sum is 1 for an episode that reached the goal and 0 otherwise (`eval/episode_first_success`,
  averaged over eval episodes: the success rate).

`pipeline_state` is the whole `env_mjx.State` of the inner `KitchenEnv` (its `data`, and the `info` that its control
law reads: the last observed robot qpos, the step count): `AutoResetWrapper` puts back the first `pipeline_state`
and `obs` of each world when its episode ends, so the restored control reference matches the restored physics. The
observation-noise key is not part of what it puts back (it lives in this env's `info["rng"]`), so later episodes of
a world draw new noise; the start state and goal of a world are the same in every episode (Brax's auto-reset
replays the first reset, as for all Brax envs; `reset_noise` therefore varies the start across worlds, not across
one world's episodes).

With the fixed start (`reset_noise` 0, the JAX engine) `reset` redraws only the observation noise around one
precomputed `KitchenEnv.reset` state (`KitchenBraxEnv._fixed_start`), so a reset compiles in seconds, not the minute
of a CPU `mjx.forward` (BENCHMARKS.md, "Env throughput", "MJX on a CPU"). `reset` and `step` called outside jit (one
world, eagerly) run jitted copies.

Brax is an optional dependency (`pip install 'rpl_jax[brax]'`); `import rpl_jax` does not import this module.
Tested on MJX's JAX engine (tests/test_brax.py); on the Warp engine `KitchenModelConfig.max_worlds` must cover the
largest batch Brax steps at once (`num_envs`, `num_eval_envs`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from rpl_jax import env_mjx
from rpl_jax import kitchen_rules as KR

try:
    from brax.envs.base import Env as _BraxEnv
    from brax.envs.base import State
except ImportError as e:  # tests/test_brax.py::test_import_rpl_jax_needs_no_brax
    raise ImportError("rpl_jax.brax_env needs brax: pip install 'rpl_jax[brax]' (brax==0.14.2)") from e


def _device_put_replicated(x, devices):
    """JAX's own drop-in for `jax.device_put_replicated` (docs.jax.dev, migrate_pmap): x stacked on a new leading
    axis, one copy per device, sharded over `devices`."""
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(devices)
    sharding = NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([jnp.asarray(y)] * len(devices)), sharding), x)


def _patch_jax_for_brax() -> None:
    """brax 0.14.2 (the newest release) calls `jax.device_put_replicated`, removed in JAX 0.10
    (google/brax#671): put JAX's documented replacement back under that name if it is missing. Nothing else is
    touched; with JAX < 0.10 this does nothing."""
    try:
        jax.device_put_replicated  # noqa: B018 - raises AttributeError where removed
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated


_patch_jax_for_brax()

# The inner KitchenEnv's time limit, out of reach of any Brax episode (Brax's EpisodeWrapper owns the limit; the
# inner step count restarts at every auto-reset).
_NO_TIME_LIMIT = 2**30
# KitchenEnv metrics left out: Warp's capacity bits as a float, meaningless summed over an episode.
_DROPPED_METRICS = ("overflow_bits",)
# mjx.Data's integration state and inputs (MuJoCo's mjSTATE_FULLPHYSICS and user inputs): all that `mjx.step` reads.
_STATE_FIELDS = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl", "qfrc_applied",
                 "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata")


def _traced(*xs) -> bool:
    """Whether any of xs is being traced (inside jit, vmap, scan...), not a concrete array."""
    return any(isinstance(x, jax.core.Tracer) for x in xs)


class KitchenBraxEnv(_BraxEnv):
    """`env_mjx.KitchenEnv` for one compound goal, as a Brax env (module docstring: obs, reward, done, metrics).

    Args:
      config: the kitchen (physics, reward, eps, noise); its `episode_length` is ignored (Brax's is the limit).
      goal: the compound goal of every episode, CLI form ("microwave", "kettle,light switch") or names, or a
        `kitchen_rules.Goal` (e.g. `kitchen_rules.play_goal`'s state); default: `config.goal`.
    """

    def __init__(self, config: env_mjx.KitchenConfig = env_mjx.KitchenConfig(),
                 goal: str | tuple[str, ...] | list[str] | KR.Goal | None = None):
        self.kitchen = env_mjx.KitchenEnv(dataclasses.replace(config, episode_length=_NO_TIME_LIMIT))
        if goal is None:
            goal = config.goal
        self.goal = goal if isinstance(goal, KR.Goal) else KR.make_goal(goal)
        # Called outside jit (one world, eagerly), reset and step run these compiled copies (compiled once, not
        # re-traced op by op on every call); inside Brax's jitted, vmapped programs the plain functions are traced.
        self._jit_reset = jax.jit(self._reset_inner)
        self._jit_step = jax.jit(self.kitchen.step)
        self._start = self._fixed_start()

    def _fixed_start(self) -> env_mjx.State | None:
        """`KitchenEnv.reset`'s state for one key, where the start is the same in every reset (`reset_noise` 0,
        MJX's JAX engine; else None and every reset runs `KitchenEnv.reset`).

        `reset` then redraws only what depends on its key (the observation noise, the key itself) instead of
        running `KitchenEnv.reset`, whose `mjx.forward` is the costly part of tracing and compiling a reset (ppo.train
        traces three: training, evaluator, eval unroll). The next step is unchanged: `mjx.step` recomputes every
        derived quantity from the integration state (time, qpos, qvel, act, ctrl, warm start, applied forces,
        mocap), taken from `KitchenEnv.reset`'s own data. The derived fields of the start's `data` (positions,
        contacts) come from C MuJoCo's mj_forward (`mjx.put_data`): equal to float32 rounding, with MJX's contact
        and constraint buffers in C MuJoCo's order; nothing in the env reads them."""
        if self.kitchen.engine != "jax" or self.kitchen.config.reset_noise > 0:
            return None
        import mujoco

        m = self.kitchen.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = KR.INIT_QPOS
        d.ctrl[:] = d.qpos[:9]
        mujoco.mj_forward(m, d)
        c_data = env_mjx.mjx.put_data(m, d)

        def start(rng):
            inner = self.kitchen.reset(rng, self.goal)
            # Only the integration state of the forward pass's output is kept: the rest of it is dead code, which
            # the compiler drops (a compile of seconds).
            return inner.replace(data=c_data.replace(**{f: getattr(inner.data, f) for f in _STATE_FIELDS}))

        return jax.jit(start)(jax.random.PRNGKey(0))

    def _reset_inner(self, rng: jax.Array) -> env_mjx.State:
        if self._start is None:
            inner = self.kitchen.reset(rng, self.goal)
        else:  # KitchenEnv.reset's key use for a fixed start: one split, the second half for the noise
            rng, k_obs = jax.random.split(rng)
            obs_state, robot = self.kitchen._observe(k_obs, self._start.data.qpos)
            inner = self._start.replace(obs=dict(self._start.obs, state=obs_state),
                                        info=dict(self._start.info, rng=rng, last_robot_qpos=robot))
        # "reached": the goal was met at some step of this episode (restored with pipeline_state on auto-reset).
        return inner.replace(info=dict(inner.info, reached=inner.metrics["success"]))

    @property
    def dt(self) -> float:
        """Seconds per env step (the control period: timestep x substeps)."""
        return float(self.kitchen.mj_model.opt.timestep) * self.kitchen.n_substeps

    @property
    def observation_size(self) -> int:
        return 2 * KR.STATE_SIZE

    @property
    def action_size(self) -> int:
        return KR.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    @staticmethod
    def _obs(inner: env_mjx.State) -> jax.Array:
        return jnp.concatenate([inner.obs["state"], inner.obs["goal"]])

    @staticmethod
    def _metrics(inner: env_mjx.State, first_success: jax.Array) -> dict:
        metrics = {k: v for k, v in inner.metrics.items() if k not in _DROPPED_METRICS}
        metrics["first_success"] = first_success
        return metrics

    def reset(self, rng: jax.Array) -> State:
        inner = self._reset_inner(rng) if _traced(rng) else self._jit_reset(rng)
        return State(pipeline_state=inner, obs=self._obs(inner), reward=inner.reward, done=inner.done,
                     metrics=self._metrics(inner, jnp.zeros((), jnp.float32)), info={"rng": inner.info["rng"]})

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.pipeline_state
        inner = inner.replace(info=dict(inner.info, rng=state.info["rng"]))
        kitchen_step = self.kitchen.step if _traced(inner.data.qpos, action) else self._jit_step
        inner = kitchen_step(inner, action)
        success = inner.metrics["success"]
        first_success = success * (1.0 - inner.info["reached"])
        inner = inner.replace(info=dict(inner.info, reached=jnp.maximum(inner.info["reached"], success)))
        info = dict(state.info, rng=inner.info["rng"])
        # Keys that wrappers put in metrics and info (EvalWrapper's "reward", EpisodeWrapper's "steps") are kept.
        metrics = dict(state.metrics, **self._metrics(inner, first_success))
        return state.replace(pipeline_state=inner, obs=self._obs(inner), reward=inner.reward, done=inner.done,
                             metrics=metrics, info=info)
