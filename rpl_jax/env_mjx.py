"""The Franka kitchen (FrankaKitchen-v1) as a pure-functional MJX environment, Playground/Brax style.

`KitchenEnv(config)` gives `reset(rng, goal=None) -> State` and `step(state, action) -> State`, both pure and
jit/vmap/scan-able. Control follows the reference exactly (gymnasium-robotics `FrankaRobot.step`):
  a in [-1, 1]^9 (clipped) -> joint velocity 2a, clipped to franka_config's velocity bounds
  -> position target = last *observed* robot qpos + velocity * 0.08 s, clipped to the position bounds
  -> position actuators track the target for round(0.08 / timestep) physics substeps.
The observed robot qpos carries uniform noise (robot_noise_ratio x pos_noise_amp, 0.01 x 0.1 rad by default), and
that noisy reading also feeds the next target, as in the reference (adept/D4RL did the same). The noise RNG lives
in the state so that rollouts stay pure.

A physics NaN or blow-up in one world must not poison a vmapped batch: after the substeps the new data is checked
(finite, |qvel| below a bound); a bad world keeps its previous data, is marked done and `metrics["invalid"] = 1`,
and the batch continues.

The physics is advanced by MJX's JAX engine or its Warp engine (`KitchenModelConfig.engine`, `rpl_jax.engine`);
everything else here (control law, noise, freeze, reward, metrics) is the same code for both. On Warp a world
whose contact pool or constraint rows overflowed is marked invalid in the same way (`metrics["overflow"]`), and
`metrics["solver_limit"]` is 1 on a step where the solver (or its line search) stopped at its iteration limit
(always 0 on the JAX engine, which does not report it).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from rpl_jax import engine as E
from rpl_jax import kitchen_model
from rpl_jax import kitchen_rules as KR

mjx = E.import_mjx()

REWARDS = ("sparse", "euclidean", "elementwise")


@dataclasses.dataclass(frozen=True)
class KitchenConfig:
    """Kitchen environment configuration.

    Attributes:
      model: physics (timestep, solver, collision options) of the edited kitchen.
      goal: default compound goal for `reset` (CLI form or names).
      reward: "sparse" (all goal elements within eps of their targets), "euclidean" (-distance of the goal
        elements' entries to their targets),
        "elementwise" (number of goal elements within eps; Appendix B).
      eps: element completion threshold (BONUS_THRESH).
      episode_length: steps per episode (the paper's path length, 22.4 s).
      robot_noise_ratio: reference default 0.01 (x 0.1 rad amplitude); 0 for noiseless.
      object_noise_ratio: reference default 0.0005 on object qpos observations.
      reset_noise: amplitude (rad) of uniform noise on the 7 arm joints' initial qpos (0, the default: the
        reference's fixed start; FrankaKitchen-v1 has no reset noise). A perturbed start tells a policy that
        closes the loop from one that replays (open-loop replay of a play demo is all but certain to succeed
        from the fixed start: BENCHMARKS.md, "Transfer to MJX and start noise").
    """

    model: kitchen_model.KitchenModelConfig = kitchen_model.KitchenModelConfig()
    goal: str = "microwave,kettle,light switch,slide cabinet"
    reward: str = "sparse"
    eps: float = KR.BONUS_THRESH
    episode_length: int = 280
    robot_noise_ratio: float = 0.01
    object_noise_ratio: float = 0.0005
    reset_noise: float = 0.0

    def __post_init__(self):
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {list(REWARDS)}, got {self.reward!r}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if not self.reset_noise >= 0:
            raise ValueError(f"reset_noise must be >= 0, got {self.reset_noise}")
        KR.parse_goal(self.goal)


@struct.dataclass
class State:
    """Environment state (Playground's protocol).

    Attributes:
      data: mjx.Data of the physics.
      obs: {"state": [S] noisy observed qpos, "goal": [S] the goal state given to policies (not used to judge)}.
      reward: [] float32.
      done: [] float32 0/1 (episode over: time limit or invalid physics).
      metrics: {"success", "step_completion", "invalid", "overflow", "overflow_bits", "solver_limit",
        "element/<name>"} float32 scalars ("overflow_bits": the OR of Warp's capacity bits so far, as a float).
      info: {"rng", "step" (int32), "last_robot_qpos" [9], "goal_elements" [7], "truncation"}.
    """

    data: mjx.Data
    obs: dict
    reward: jnp.ndarray
    done: jnp.ndarray
    metrics: dict
    info: dict


def _template_leaf(x) -> tuple:
    """A host copy of one leaf of a Data template: ("full", shape, dtype, value) when every entry is equal (made
    in the program by jnp.full: Warp's contact pool would otherwise be a constant of tens of MB), else
    ("array", value)."""
    x = np.asarray(x)
    flat = x.reshape(-1)
    if flat.size and (flat == flat[0]).all():
        return ("full", x.shape, x.dtype, flat[0].item())
    if not flat.size:
        return ("full", x.shape, x.dtype, 0)
    return ("array", x)


def _from_template(leaf: tuple) -> jax.Array:
    if leaf[0] == "full":
        _, shape, dtype, value = leaf
        return jnp.full(shape, value, dtype)
    return jnp.asarray(leaf[1])


class KitchenEnv:
    """Pure-functional MJX FrankaKitchen. `mj_model` is the compiled physics model (C MuJoCo uses the same one);
    `engine` is the MJX engine that steps it ("jax" or "warp")."""

    def __init__(self, config: KitchenConfig = KitchenConfig()):
        self.config = config
        model_cfg = config.model
        self.engine = E.resolve_model_engine(model_cfg, mjx=False)
        self.mj_model = kitchen_model.build_model(model_cfg)
        self._mjx_model = None
        if self.engine == "warp":
            self.mjx_model = E.quiet_warp_model(
                mjx.put_model(self.mj_model, impl="warp", graph_mode=E.warp_graph_mode(model_cfg.warp_graph_mode)))
            self.naconmax = model_cfg.contacts_per_world * model_cfg.max_worlds
            self.njmax = model_cfg.constraints_per_world
            data0 = mjx.make_data(self.mj_model, impl="warp", naconmax=self.naconmax, njmax=self.njmax)
            leaves, self._data_treedef = jax.tree_util.tree_flatten(data0)
            self._data_leaves = [_template_leaf(x) for x in leaves]
        else:  # the stock scene on the JAX engine serves C MuJoCo only (mjx_model raises the one-line error)
            if model_cfg.scene != "stock":
                self.mjx_model = mjx.put_model(self.mj_model)
            self.naconmax = self.njmax = None
        self.n_substeps = model_cfg.substeps
        self.rules = KR.Rules(jnp, self.mj_model.nq, config.robot_noise_ratio, config.object_noise_ratio)
        self.default_goal = KR.make_goal(config.goal)
        self._init_qpos = jnp.asarray(KR.INIT_QPOS, jnp.float32)

    @property
    def mjx_model(self):
        """The MJX model of this env's engine. The stock scene on the JAX engine has none (the engine rejects its
        meshes): the env then serves C MuJoCo paths (mj_model, the rules, the judge) and this raises."""
        if self._mjx_model is None:
            raise ValueError(E.STOCK_ON_JAX)
        return self._mjx_model

    @mjx_model.setter
    def mjx_model(self, value) -> None:
        self._mjx_model = value

    def check_worlds(self, num_worlds: int) -> None:
        """Raise a one-line ValueError if one call's `num_worlds` cannot fit Warp's contact pool (sized for
        `KitchenModelConfig.max_worlds`); no limit on the JAX engine. `rollout` calls it with its batch; a vmap
        around that (K goals at once) multiplies the worlds, which the overflow flags still catch."""
        limit = self.config.model.max_worlds
        if self.engine == "warp" and num_worlds > limit:
            raise ValueError(f"{num_worlds} worlds in one call exceed KitchenModelConfig.max_worlds={limit} (the Warp "
                             f"engine's contact pool); set --env.model.max-worlds to at least {num_worlds}")

    def make_data(self) -> mjx.Data:
        """Fresh `mjx.Data` of this env's engine (Warp: buffers sized by the model config's capacities)."""
        if self.engine == "warp":
            return jax.tree_util.tree_unflatten(self._data_treedef, [_from_template(x) for x in self._data_leaves])
        return mjx.make_data(self.mjx_model)

    @property
    def observation_size(self) -> dict:
        return {"state": (KR.STATE_SIZE,), "goal": (KR.STATE_SIZE,)}

    @property
    def action_size(self) -> int:
        return KR.ACTION_SIZE

    @functools.cached_property
    def render_model(self) -> mujoco.MjModel:
        """The full-visual model (same qpos layout) for `mujoco.Renderer`."""
        if self.config.model.scene == "stock":
            return self.mj_model
        return kitchen_model.build_model(self.config.model, render=True)

    def _observe(self, rng: jax.Array, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Noisy 30-D observation of qpos (reference: uniform noise, robot and objects separately)."""
        k_robot, k_obj = jax.random.split(rng)
        u_robot = jax.random.uniform(k_robot, (9,), minval=-1.0, maxval=1.0)
        u_objects = jax.random.uniform(k_obj, qpos[9:].shape, minval=-1.0, maxval=1.0)
        return self.rules.observe(qpos, u_robot, u_objects)

    def reset(self, rng: jax.Array, goal: KR.Goal | None = None) -> State:
        """Reference initial state (qvel 0), the arm perturbed by `reset_noise` if set. `goal` defaults to the
        config's compound goal."""
        goal = self.default_goal if goal is None else goal
        data = self.make_data()
        qpos = self._init_qpos
        if self.config.reset_noise > 0:  # static: the default start draws nothing, so its key stream is unchanged
            rng, k_reset = jax.random.split(rng)
            u_arm = jax.random.uniform(k_reset, (7,), minval=-1.0, maxval=1.0)
            qpos = self.rules.start_qpos(qpos, self.config.reset_noise, u_arm)
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), ctrl=qpos[:9])
        data = mjx.forward(self.mjx_model, data)
        rng, k_obs = jax.random.split(rng)
        obs_state, robot = self._observe(k_obs, data.qpos)
        reward, metrics = self.reward_and_metrics(data.qpos, goal)
        for name in ("invalid", "overflow", "overflow_bits", "solver_limit"):
            metrics[name] = jnp.zeros((), jnp.float32)
        info = {
            "rng": rng,
            "step": jnp.zeros((), jnp.int32),
            "last_robot_qpos": robot,
            "goal_elements": goal.elements,
            "truncation": jnp.zeros((), jnp.float32),
        }
        return State(data=data, obs={"state": obs_state, "goal": goal.state}, reward=reward,
                     done=jnp.zeros((), jnp.float32), metrics=metrics, info=info)

    def control(self, last_robot_qpos: jax.Array, action: jax.Array) -> jax.Array:
        """[9] observed robot qpos, [9] action -> [9] position-actuator targets (`kitchen_rules.Rules.control`)."""
        return self.rules.control(last_robot_qpos, action)

    def physics(self, data: mjx.Data, ctrl: jax.Array) -> tuple[mjx.Data, jax.Array]:
        """Run the substeps of one control period with the actuator targets held.

        Returns the new data and the [] int32 overflow bitmask of this period (Warp's `OverflowType`; 0 on the
        JAX engine). Warp ORs its flags into the data, so they are cleared first: the mask is this step's."""
        data = data.replace(ctrl=ctrl)
        if self.engine == "warp":
            data = data.replace(_impl=data._impl.replace(overflow=jnp.zeros_like(data._impl.overflow)))
        data = jax.lax.fori_loop(0, self.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
        flags = data._impl.overflow.astype(jnp.int32) if self.engine == "warp" else jnp.zeros((), jnp.int32)
        return data, flags

    def step(self, state: State, action: jax.Array) -> State:
        """One 0.08 s control step. action: [9] in [-1, 1]."""
        ctrl = self.control(state.info["last_robot_qpos"], action.astype(jnp.float32))
        new_data, flags = self.physics(state.data, ctrl)
        overflow = (flags & E.CAPACITY_BITS) != 0
        ok = self.rules.physics_ok(new_data.qpos, new_data.qvel) & ~overflow
        # A diverged (or, on Warp, overflowed) world keeps its last good data so that later steps and batch
        # statistics stay finite. Data.where merges only the per-world fields (Warp's contact pool is shared).
        data = new_data.where(~ok, state.data)
        rng, k_obs = jax.random.split(state.info["rng"])
        obs_state, robot = self._observe(k_obs, data.qpos)
        goal = KR.Goal(state=state.obs["goal"], elements=state.info["goal_elements"])
        reward, metrics = self.reward_and_metrics(data.qpos, goal)
        invalid = jnp.maximum(state.metrics["invalid"], 1.0 - ok.astype(jnp.float32))
        metrics["invalid"] = invalid
        metrics["overflow"] = jnp.maximum(state.metrics["overflow"], overflow.astype(jnp.float32))
        # The bits (< 2^11) are exact in float32; kept so that a driver can say what ran out (capacity_message).
        bits = state.metrics["overflow_bits"].astype(jnp.int32) | (flags & E.CAPACITY_BITS)
        metrics["overflow_bits"] = bits.astype(jnp.float32)
        metrics["solver_limit"] = ((flags & (E.ITERATIONS | E.LS_ITERATIONS)) != 0).astype(jnp.float32)
        step = state.info["step"] + 1
        truncation = (step >= self.config.episode_length).astype(jnp.float32)
        done = jnp.maximum(truncation, invalid)
        info = dict(state.info, rng=rng, step=step, last_robot_qpos=robot, truncation=truncation)
        return state.replace(data=data, obs={"state": obs_state, "goal": state.obs["goal"]},
                             reward=jnp.where(ok, reward, 0.0), done=done, metrics=metrics, info=info)

    def reward_and_metrics(self, qpos: jax.Array, goal: KR.Goal) -> tuple[jax.Array, dict]:
        """`kitchen_rules.reward_and_metrics` of true qpos [nq] for one goal with this env's reward kind and eps."""
        return KR.reward_and_metrics(qpos, goal, self.config.reward, self.config.eps)
