"""The MJX kitchen as a Gymnasium vector env with FrankaKitchen-v1's interface (spaces, observations, info,
reward).

`FrankaKitchenMJXVectorEnv(num_envs, tasks_to_complete=[...])` is a `gymnasium.vector.VectorEnv` whose whole
batch is reset or stepped by ONE jitted call (a `jax.vmap` of `env_mjx.KitchenEnv.reset` and `.step`, compiled
once per kitchen configuration and shared by every vector env of that configuration); numpy goes in and out.
Importing this module registers `"rpl_jax/FrankaKitchenMJX-v0"`, so

    envs = gymnasium.make_vec("rpl_jax/FrankaKitchenMJX-v0", num_envs=64, tasks_to_complete=["kettle"])

works like `gymnasium.make_vec("FrankaKitchen-v1", ...)` (docs/gymnasium.md). The physics is our default MJX
model (an edited kitchen at a larger timestep, `kitchen_model`), so trajectories follow FrankaKitchen-v1's
closely but not exactly (tests/test_gym_env.py; BENCHMARKS.md, "Parity").
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from rpl_jax import kitchen_rules as KR
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

ENV_ID = "rpl_jax/FrankaKitchenMJX-v0"
TASKS = KR.ELEMENTS  # FrankaKitchen-v1's task names, in its order (OBS_ELEMENT_GOALS)
MAX_EPISODE_STEPS = 280  # FrankaKitchen-v1's registered time limit
_NO_LIMIT = 2**31 - 1  # KitchenConfig.episode_length here: the time limit is an argument of the program
OBS_SIZE = 59  # robot qpos 9 + robot qvel 9 + object qpos 21 + object qvel 20

_AutoresetMode = getattr(gymnasium.vector, "AutoresetMode", None)  # gymnasium >= 1.1


_VALID = ", ".join(map(repr, TASKS))


def parse_tasks(tasks_to_complete) -> tuple[str, ...]:
    """FrankaKitchen-v1 task names (exact spelling, as it requires) -> a tuple without repeats, in the given
    order."""
    if isinstance(tasks_to_complete, str):
        tasks_to_complete = [tasks_to_complete]
    tasks = tuple(dict.fromkeys(tasks_to_complete))
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        raise ValueError(f"unknown task(s) {', '.join(map(repr, bad))}; valid tasks: {_VALID}")
    if not tasks:
        raise ValueError(f"tasks_to_complete is empty; valid tasks: {_VALID}")
    return tasks


def _tree_where(mask: jax.Array, a, b):
    """Per-world select of two batched pytrees: mask [N] bool."""
    def pick(x, y):
        return jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y)

    return jax.tree_util.tree_map(pick, a, b)


@functools.lru_cache(maxsize=8)
def _programs(config: KitchenConfig, terminate_on_tasks_completed: bool, remove_task_when_completed: bool):
    """(KitchenEnv, jitted advance) of one configuration, cached so that vector envs of equal configuration
    share one compiled program (jit keys on shapes: any num_envs; the time limit is an argument).

    advance(carry, actions [N, 9], reset_mask [N], step_mask [N], reset_keys [N, 2], max_steps []) ->
    (carry, out): the worlds in step_mask take one step, those in reset_mask are reset (world i from
    reset_keys[i]), the others keep their state; lax.cond skips the step when no world steps (a reset) and the
    reset when none resets (most steps). carry: {"kitchen": State [N], "remaining" [N, 7] bool (goal tasks
    not yet completed), "episode" [N, 7] bool (completed this episode), "key" (velocity noise)}. out:
    "observation" [N, 59], "qpos" [N, 30] (true qpos, for achieved_goal), "reward" [N], "terminated" [N],
    "truncated" [N], "invalid" [N], "step_done" [N, 7] (tasks completed this step), "remaining", "episode"."""
    env = KitchenEnv(config)
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    def advance(carry, actions, reset_mask, step_mask, reset_keys, max_steps):
        state = carry["kitchen"]
        key, k_noise = jax.random.split(carry["key"])
        stepped = jax.lax.cond(step_mask.any(), lambda: _tree_where(step_mask, v_step(state, actions), state),
                               lambda: state)
        state = jax.lax.cond(reset_mask.any(), lambda: _tree_where(reset_mask, v_reset(reset_keys), stepped),
                             lambda: stepped)

        qpos, qvel = state.data.qpos, state.data.qvel
        goal = state.info["goal_elements"] > 0  # [N, 7]
        complete = KR.element_goal_distances(qpos[:, :KR.STATE_SIZE]) < config.eps  # judged on the true qpos
        remaining = jnp.where(reset_mask[:, None], goal, carry["remaining"])
        episode = carry["episode"] & ~reset_mask[:, None]
        step_done = complete & (remaining if remove_task_when_completed else goal) & step_mask[:, None]
        if remove_task_when_completed:
            remaining = remaining & ~step_done
        episode = episode | step_done
        terminated = step_mask & (episode.sum(-1) == goal.sum(-1))
        if not terminate_on_tasks_completed:
            terminated = jnp.zeros_like(step_mask)
        invalid = step_mask & (state.metrics["invalid"] > 0)
        truncated = step_mask & (state.info["step"] >= max_steps) | invalid

        # FrankaKitchen-v1's observation: the noisy robot qpos that the controller also reads (KitchenEnv's),
        # noisy velocities (observation only), the noisy object qpos (KitchenEnv's).
        u = jax.random.uniform(k_noise, qvel.shape, minval=-1.0, maxval=1.0)
        noisy_qvel = env.rules.observe_velocity(qvel, u)
        seen = state.obs["state"]
        obs = jnp.concatenate([seen[:, :9], noisy_qvel[:, :9], seen[:, 9:], noisy_qvel[:, 9:]], axis=-1)
        out = {"observation": obs, "qpos": qpos, "reward": step_done.sum(-1).astype(jnp.float32),
               "terminated": terminated, "truncated": truncated, "invalid": invalid,
               "step_done": step_done, "remaining": remaining, "episode": episode}
        return {"kitchen": state, "remaining": remaining, "episode": episode, "key": key}, out

    return env, jax.jit(advance)


@functools.lru_cache(maxsize=8)
def _state_shapes(env: KitchenEnv, num_envs: int):
    """Shapes and dtypes of N reset states (tracing MJX's forward takes seconds, so it is done once)."""
    return jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), num_envs))


def _keys(seeds) -> np.ndarray:
    """Seeds [K] -> [K, 2] uint32 JAX PRNG keys (jax.random.PRNGKey(seed) each), made on the host."""
    return np.stack([np.asarray(jax.random.key_data(jax.random.PRNGKey(int(s)))) for s in seeds]).astype(
        np.uint32)


class FrankaKitchenMJXVectorEnv(gymnasium.vector.VectorEnv):
    """FrankaKitchen-v1 as a batched MJX vector env (next-step autoreset).

    Args:
      num_envs: N worlds, stepped together.
      tasks_to_complete: FrankaKitchen-v1 task names ("microwave", "kettle", "light switch", "slide cabinet",
        "hinge cabinet", "bottom burner", "top burner"); default all seven, as FrankaKitchen-v1.
      terminate_on_tasks_completed, remove_task_when_completed: as FrankaKitchen-v1 (default True both).
      max_episode_steps: time limit (truncation), default 280 as FrankaKitchen-v1's registration.
      seed: seed of the first reset when `reset` is given none.
      **kitchen_config_kwargs: `env_mjx.KitchenConfig` fields (model, robot_noise_ratio, object_noise_ratio,
        reset_noise, eps); goal, reward and episode_length are this class's (tasks_to_complete, the
        reference's reward, max_episode_steps).

    Observations, batched over N (float64 numpy; FrankaKitchen-v1's Dict space batched by `batch_space`):
      "observation" [N, 59]: robot qpos (9) and qvel (9), object qpos (21) and qvel (20), each with
      FrankaKitchen-v1's uniform noise (ratio x franka_config.xml's amplitudes); "achieved_goal"
      {task: [N, k]}: the task's true qpos entries; "desired_goal" {task: [N, k]}: its fixed targets.
    Reward [N]: FrankaKitchen-v1's, the number of goal tasks completed this step (within 0.3 of their targets,
      on the true qpos): with remove_task_when_completed a task pays once per episode, when first reached,
      else on every step that it is complete. Kept rather than a KitchenConfig reward because drop-in users
      expect the reference's reward scale and semantics.
    Info (gymnasium's vector form: object arrays [N] of lists, with "_key" masks): "tasks_to_complete",
      "step_task_completions", "episode_task_completions", as FrankaKitchen-v1; "invalid" [N] bool when a
      world's physics diverged (it is then truncated).
    Autoreset: next-step. A world that terminated or truncated at step t is reset by the step t+1 call, which
      ignores its action and returns its reset observation with reward 0, not terminated, not truncated.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    if _AutoresetMode is not None:
        metadata["autoreset_mode"] = _AutoresetMode.NEXT_STEP

    def __init__(self, num_envs: int, tasks_to_complete=TASKS, terminate_on_tasks_completed: bool = True,
                 remove_task_when_completed: bool = True, max_episode_steps: int | None = None,
                 seed: int | None = None, **kitchen_config_kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.tasks = parse_tasks(tasks_to_complete)
        for k, instead in (("goal", "tasks_to_complete"), ("reward", "the reference's reward"),
                           ("episode_length", "max_episode_steps")):
            if k in kitchen_config_kwargs:
                raise ValueError(f"{k!r} is set by FrankaKitchenMJXVectorEnv ({instead})")
        self.max_episode_steps = MAX_EPISODE_STEPS if max_episode_steps is None else int(max_episode_steps)
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.config = KitchenConfig(goal=",".join(self.tasks), episode_length=_NO_LIMIT,
                                    **kitchen_config_kwargs)
        self.num_envs = int(num_envs)
        self.env, self._advance = _programs(self.config, bool(terminate_on_tasks_completed),
                                            bool(remove_task_when_completed))
        self._seed = seed

        goal_space = spaces.Dict({t: spaces.Box(-np.inf, np.inf, shape=(len(KR.ELEMENT_INDICES[t]),),
                                                dtype="float64") for t in self.tasks})
        self.single_observation_space = spaces.Dict(dict(
            desired_goal=goal_space, achieved_goal=goal_space,
            observation=spaces.Box(-np.inf, np.inf, shape=(OBS_SIZE,), dtype="float64")))
        self.single_action_space = spaces.Box(low=-1.0, high=1.0, shape=(KR.ACTION_SIZE,), dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._desired = {t: np.broadcast_to(np.asarray(KR.ELEMENT_GOALS[t], np.float64),
                                            (self.num_envs, len(KR.ELEMENT_INDICES[t]))) for t in self.tasks}
        self._carry = None
        self._rng = None  # numpy Generator of the reset keys and the noise key
        self._autoreset = np.zeros(self.num_envs, bool)

    def _random_keys(self, k: int) -> np.ndarray:
        return self._rng.integers(0, 2**32, (k, 2), dtype=np.uint32)

    def _run(self, actions, reset_mask: np.ndarray, step_mask: np.ndarray, reset_keys: np.ndarray):
        """One call of the program; (obs, rewards, terminations, truncations, infos) as numpy."""
        args = (jnp.asarray(actions, jnp.float32), jnp.asarray(reset_mask), jnp.asarray(step_mask),
                jnp.asarray(reset_keys), jnp.asarray(self.max_episode_steps, jnp.int32))
        self._carry, out = self._advance(self._carry, *args)
        out = jax.device_get(out)
        qpos = np.asarray(out["qpos"], np.float64)
        obs = {"observation": np.asarray(out["observation"], np.float64),
               "achieved_goal": {t: qpos[:, list(KR.ELEMENT_INDICES[t])] for t in self.tasks},
               "desired_goal": {t: v.copy() for t, v in self._desired.items()}}
        infos: dict = {}
        for i in range(self.num_envs):
            pick = lambda m: [t for t in self.tasks if m[i, KR.ELEMENTS.index(t)]]  # noqa: E731
            infos = self._add_info(infos, {"tasks_to_complete": pick(out["remaining"]),
                                           "step_task_completions": pick(out["step_done"]),
                                           "episode_task_completions": pick(out["episode"])}, i)
        infos["invalid"], infos["_invalid"] = np.asarray(out["invalid"], bool), np.ones(self.num_envs, bool)
        return (obs, np.asarray(out["reward"], np.float64), np.asarray(out["terminated"], bool),
                np.asarray(out["truncated"], bool), infos)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every world, or those of options["reset_mask"] ([N] bool; every world on the first reset).

        seed: None (continue the stream; the constructor's seed, or fresh entropy, on the first reset), an int
        (the stream restarts from it) or N ints (world i reset from jax.random.PRNGKey(seed i)).
        Returns (obs, infos) as in the class docstring."""
        mask = np.ones(self.num_envs, bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool).reshape(self.num_envs)
        if self._carry is None:
            state = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype),
                                           _state_shapes(self.env, self.num_envs))
            lanes = jnp.zeros((self.num_envs, len(KR.ELEMENTS)), bool)
            self._carry = {"kitchen": state, "remaining": lanes, "episode": lanes,
                           "key": jax.random.PRNGKey(0)}
            mask = np.ones(self.num_envs, bool)
            if seed is None:
                seed = self._seed
        if seed is None and self._rng is None:
            seed = int(np.random.SeedSequence().entropy % 2**63)
        if seed is not None and np.ndim(seed) > 0:
            seeds = [int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed has {len(seeds)} entries for {self.num_envs} envs")
            self._rng = np.random.default_rng(seeds)
            reset_keys = _keys(seeds)
        else:
            if seed is not None:
                self._rng = np.random.default_rng(int(seed))
            reset_keys = self._random_keys(self.num_envs)
        self._carry = dict(self._carry, key=jnp.asarray(self._random_keys(1)[0]))
        obs, *_, infos = self._run(np.zeros(self.action_space.shape), mask, np.zeros(self.num_envs, bool),
                                   reset_keys)
        self._autoreset &= ~mask
        return obs, infos

    def step(self, actions):
        """actions [N, 9] in [-1, 1] -> (obs, rewards [N] float64, terminations [N] bool, truncations [N]
        bool, infos). The worlds whose episode ended on the previous step are reset instead (next-step
        autoreset)."""
        if self._carry is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float64).reshape(self.action_space.shape)
        reset_mask = self._autoreset
        reset_keys = self._random_keys(self.num_envs) if reset_mask.any() else np.zeros((self.num_envs, 2),
                                                                                         np.uint32)
        obs, rewards, terminated, truncated, infos = self._run(actions, reset_mask, ~reset_mask, reset_keys)
        self._autoreset = terminated | truncated
        return obs, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs):
        self._carry = None


def make_vec_env(num_envs: int = 1, **kwargs) -> FrankaKitchenMJXVectorEnv:
    """`gymnasium.make_vec`'s vector entry point (it passes num_envs, max_episode_steps, the user's
    kwargs)."""
    return FrankaKitchenMJXVectorEnv(num_envs=num_envs, **kwargs)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, vector_entry_point="rpl_jax.gym_env:make_vec_env",
                       max_episode_steps=MAX_EPISODE_STEPS)
