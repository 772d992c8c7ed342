"""The same kitchen stepped by C MuJoCo (numpy), and the FrankaKitchen-v1 reference.

`CKitchen` applies KitchenEnv's control law to the same `mj_model` with `mujoco.mj_step`: on a CPU MJX takes tens of
ms per step (BENCHMARKS.md, "Env throughput", "MJX on a CPU"), so long checks (parity over hundreds of steps,
scripted-play development, the CPU reference of the benchmark) run here, and the MJX env is checked against it over a
few steps.

`make_reference_env()` builds gymnasium-robotics' FrankaKitchen-v1 with the shim it needs under mujoco 3.17:
gymnasium-robotics 1.4.2 tests `model.jnt_type[j] in (mjtJoint.mjJNT_HINGE, ...)`, which is False for numpy
integers under mujoco 3.17's enums, so building the env fails in `get_joint_qpos`. The shim compares int values.
"""

from __future__ import annotations

import mujoco
import numpy as np

from rpl_jax import kitchen_model
from rpl_jax import kitchen_rules as KR



class CKitchen:
    """C MuJoCo stepping of an (edited or stock) kitchen model with the reference's control law.

    Args:
      model: an MjModel with the kitchen's qpos layout (KitchenEnv.mj_model, or the stock model).
      robot_noise_ratio, object_noise_ratio: observation noise (reference 0.01 / 0.0005; 0 for none).
      seed: numpy seed of the noise.
    """

    def __init__(self, model: mujoco.MjModel, robot_noise_ratio: float = 0.0, object_noise_ratio: float = 0.0,
                 seed: int = 0):
        self.model = model
        self.data = mujoco.MjData(model)
        self.n_substeps = int(round(KR.CONTROL_DT / model.opt.timestep))
        self.rules = KR.Rules(np, model.nq, robot_noise_ratio, object_noise_ratio)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self, qpos: np.ndarray | None = None) -> np.ndarray:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = KR.INIT_QPOS if qpos is None else qpos
        self.data.ctrl[:] = self.data.qpos[:9]
        mujoco.mj_forward(self.model, self.data)
        return self.observe()

    def observe(self) -> np.ndarray:
        u_robot = self.rng.uniform(-1, 1, 9)
        u_objects = self.rng.uniform(-1, 1, self.model.nq - 9)
        obs, self.last_robot_qpos = self.rules.observe(self.data.qpos, u_robot, u_objects)
        return obs

    def control(self, action: np.ndarray) -> np.ndarray:
        return self.rules.control(self.last_robot_qpos, action)

    def step(self, action: np.ndarray) -> np.ndarray:
        self.data.ctrl[:] = self.control(action)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        return self.observe()

    def rollout(self, actions: np.ndarray) -> np.ndarray:
        """[T, 9] actions from the current state -> [T, nq] true qpos after each step."""
        out = np.empty((len(actions), self.model.nq))
        for t, a in enumerate(actions):
            self.step(a)
            out[t] = self.data.qpos
        return out


def _patch_gymnasium_robotics() -> None:
    import gymnasium_robotics.utils.mujoco_utils as mu

    if getattr(mu, "_rpl_patched", False):
        return
    n_qpos = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
    n_qvel = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}

    def get_joint_qpos(model, data, name):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        adr = model.jnt_qposadr[j]
        return data.qpos[adr:adr + n_qpos.get(int(model.jnt_type[j]), 1)].copy()

    def get_joint_qvel(model, data, name):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        adr = model.jnt_dofadr[j]
        return data.qvel[adr:adr + n_qvel.get(int(model.jnt_type[j]), 1)].copy()

    mu.get_joint_qpos, mu.get_joint_qvel = get_joint_qpos, get_joint_qvel
    mu._rpl_patched = True


def make_reference_env(robot_noise_ratio: float = 0.0, object_noise_ratio: float = 0.0):
    """gymnasium-robotics FrankaKitchen-v1 (C MuJoCo, stock model, 0.002 s x 40), shimmed for mujoco 3.17."""
    _patch_gymnasium_robotics()
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as GymKitchen

    return GymKitchen(robot_noise_ratio=robot_noise_ratio, object_noise_ratio=object_noise_ratio,
                      terminate_on_tasks_completed=False)


class ReferenceKitchen:
    """gymnasium-robotics' FrankaKitchen-v1 itself behind `CKitchen`'s interface, so that `c_rollout.CWorlds` (and
    every C evaluation) can run a policy in the reference env: its own `step` (action clipping, velocity and
    position limits, 40 substeps of 0.002 s on the stock model) and its own observation noise. The policy's 30-D
    state is the env's noisy robot qpos and noisy object qpos (its "observation" minus the velocities); `data.qpos`
    is the true state the judge scores. What a transfer check measures: a policy trained in KitchenEnv (any scene,
    any engine) acting through the reference's control loop.

    Args:
      robot_noise_ratio, object_noise_ratio: the env's observation noise (reference 0.01 / 0.0005).
      seed: numpy seed; each `reset` seeds the env's noise generator from it (CWorlds reseeds it per world).
    """

    def __init__(self, robot_noise_ratio: float = 0.01, object_noise_ratio: float = 0.0005, seed: int = 0):
        self.env = make_reference_env(robot_noise_ratio, object_noise_ratio)
        self.model, self.data = self.env.robot_env.model, self.env.robot_env.data
        self.rules = KR.Rules(np, self.model.nq, robot_noise_ratio, object_noise_ratio)  # start and validity only
        self.rng = np.random.default_rng(seed)
        self._obs = None
        self.reset()

    def _state(self, obs: dict) -> np.ndarray:
        o = obs["observation"]  # robot qpos [9], robot qvel [9], object qpos [21], object qvel [20]
        return np.concatenate([o[:9], o[18:18 + KR.STATE_SIZE - 9]])

    def reset(self, qpos: np.ndarray | None = None) -> np.ndarray:
        """The env's reset (its fixed start), its noise seeded from `rng`; `qpos` [nq] moves the start there (the
        arm perturbation of `KitchenConfig.reset_noise`) and observes it again with the env's own noise."""
        obs, _ = self.env.reset(seed=int(self.rng.integers(2**31 - 1)))
        if qpos is not None:
            self.data.qpos[:] = qpos
            self.data.qvel[:] = 0.0
            mujoco.mj_forward(self.model, self.data)
            obs = self.env._get_obs(self.env.robot_env._get_obs())
        self._obs = obs
        return self._state(obs)

    def observe(self) -> np.ndarray:
        """The state the last reset or step observed (the reference draws its noise once per step)."""
        return self._state(self._obs)

    def step(self, action: np.ndarray) -> np.ndarray:
        self._obs = self.env.step(np.asarray(action, np.float64))[0]
        return self._state(self._obs)


def reference_rollout(env, actions: np.ndarray, seed: int = 0) -> np.ndarray:
    """[T, 9] actions through FrankaKitchen-v1 from its reset -> [T, 30] true qpos after each step."""
    env.reset(seed=seed)
    out = np.empty((len(actions), 30))
    for t, a in enumerate(actions):
        env.step(np.asarray(a, np.float64))
        out[t] = env.unwrapped.data.qpos if hasattr(env, "unwrapped") else env.data.qpos
    return out


def smooth_random_actions(seed: int, steps: int, scale: float = 0.6, smoothing: float = 0.9) -> np.ndarray:
    """[T, 9] smooth random actions (first-order filtered uniform noise) for parity tests and benchmarks."""
    rng = np.random.default_rng(seed)
    a = np.zeros(9)
    out = np.empty((steps, 9))
    for t in range(steps):
        a = smoothing * a + (1 - smoothing) * rng.uniform(-1, 1, 9) * scale / (1 - smoothing) ** 0.5
        out[t] = np.clip(a, -1, 1)
    return out


def reach_action(model: mujoco.MjModel, data: mujoco.MjData, target: np.ndarray, gripper: float = 1.0,
                 gain: float = 4.0, max_speed: float = 0.4, damping: float = 0.05) -> np.ndarray:
    """A 9-D action moving the end-effector site toward `target` [3] (damped least squares, position only).

    Includes the gravity feed-forward a = qfrc_bias / (2 kp dt): the position target is rebuilt from the observed
    qpos every step, so without it the arm sags under gravity. Used to script the parity tests' contact sequences.
    """
    site = model.site("end_effector").id
    err = np.asarray(target) - data.site_xpos[site]
    vel = gain * err
    speed = np.linalg.norm(vel)
    if speed > max_speed:
        vel *= max_speed / speed
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, site)
    jac = jacp[:, :7]
    qdot = jac.T @ np.linalg.solve(jac @ jac.T + damping ** 2 * np.eye(3), vel)
    action = np.zeros(9)
    action[:7] = qdot / 2.0 + data.qfrc_bias[:7] / (model.actuator_gainprm[:7, 0] * 2.0 * KR.CONTROL_DT)
    scale = np.abs(action[:7]).max()
    if scale > 1.0:
        action[:7] /= scale
    action[7:] = gripper
    return action


def scripted_contact_actions(name: str, steps: int = 120) -> np.ndarray:
    """[T, 9] actions that push the hand into an element (closed loop on the stock model, 0 noise).

    name: "microwave" (the handle, pulled outwards), "slide" (the slide door, pushed sideways) or "kettle" (pushed
    along the stove). The same actions then drive both FrankaKitchen-v1 and KitchenEnv in the parity tests.
    """
    waypoints = {
        "microwave": ("microhandle_site", [(0.0, -0.15, 0.02), (0.0, -0.01, 0.02), (-0.15, -0.12, 0.02)]),
        "slide": ("slide_site", [(-0.08, -0.12, 0.0), (-0.07, -0.005, 0.0), (0.30, -0.005, 0.0)]),
        "kettle": ("kettle_site", [(0.0, -0.2, 0.12), (0.0, -0.12, 0.05), (0.04, 0.25, 0.05)]),
    }
    if name not in waypoints:
        raise ValueError(f"unknown contact sequence {name!r}; valid: {sorted(waypoints)}")
    site, offsets = waypoints[name]
    sim = CKitchen(kitchen_model.load_stock_model())
    anchor = sim.data.site_xpos[sim.model.site(site).id].copy()
    actions = []
    per = steps // len(offsets)
    for k, off in enumerate(offsets):
        for _ in range(per if k < len(offsets) - 1 else steps - per * (len(offsets) - 1)):
            a = reach_action(sim.model, sim.data, anchor + np.asarray(off), gripper=-1.0)
            actions.append(a)
            sim.step(a)
    return np.asarray(actions)
