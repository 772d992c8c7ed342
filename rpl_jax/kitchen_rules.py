"""The kitchen's rules, written once for every engine: control law, observation noise, start perturbation, validity.

FrankaKitchen-v1's rules (gymnasium-robotics `FrankaRobot.step`, `KitchenEnv._get_obs`), as functions of arrays
that take the array module (`numpy` for C MuJoCo, `jax.numpy` for MJX's engines), so that `env_mjx.KitchenEnv`
(MJX, JAX or Warp engine), `kitchen_c.CKitchen` and `c_rollout.CWorlds` (C MuJoCo) differ only in how they advance
the physics and where their random numbers come from. The reward and the metrics are `KitchenEnv.reward_and_metrics`,
which the C paths call too.
"""

from __future__ import annotations

import numpy as np

from rpl_jax import kitchen_model

CONTROL_DT = 0.08  # s per control step (the reference's frame_skip x its timestep)
QVEL_LIMIT = 1e3  # rad/s or m/s; nothing in the kitchen moves near this unless the solver has diverged


class Rules:
    """The reference's bounds and noise amplitudes as arrays of module `xp` (numpy or jax.numpy).

    Args:
      xp: array module.
      nq: qpos size of the model (30 for every kitchen model here).
      robot_noise_ratio, object_noise_ratio: observation noise ratios (reference 0.01 / 0.0005).
    """

    def __init__(self, xp, nq: int, robot_noise_ratio: float, object_noise_ratio: float):
        self.xp = xp
        dtype = xp.float32 if xp is not np else np.float64
        pos_bound, vel_bound = kitchen_model.robot_bounds()
        self.pos_lo, self.pos_hi = xp.asarray(pos_bound[:, 0], dtype), xp.asarray(pos_bound[:, 1], dtype)
        self.vel_lo, self.vel_hi = xp.asarray(vel_bound[:, 0], dtype), xp.asarray(vel_bound[:, 1], dtype)
        amp = kitchen_model.pos_noise_amp_all()
        self.robot_noise = xp.asarray(robot_noise_ratio * amp[:9], dtype)
        # The reference indexes the object amplitudes one entry early (robot_pos_noise_amp[8:]); kept for parity.
        self.object_noise = xp.asarray(object_noise_ratio * amp[8:8 + nq - 9], dtype)
        vamp = kitchen_model.vel_noise_amp_all()
        self.vel_noise = xp.asarray(np.concatenate([robot_noise_ratio * vamp[:9], object_noise_ratio * vamp[9:]]),
                                    dtype)

    def control(self, last_robot_qpos, action):
        """[9] observed robot qpos, [9] action -> [9] position-actuator targets: a in [-1, 1] -> joint velocity 2a
        (clipped to the velocity bounds) -> target = observed qpos + velocity x 0.08 s (clipped to the bounds)."""
        xp = self.xp
        velocity = xp.clip(2.0 * xp.clip(action, -1.0, 1.0), self.vel_lo, self.vel_hi)
        return xp.clip(last_robot_qpos + velocity * CONTROL_DT, self.pos_lo, self.pos_hi)

    def observe(self, qpos, u_robot, u_objects):
        """True qpos [nq] and uniform draws in [-1, 1] ([9], [nq - 9]) -> (observed state [nq], observed robot
        qpos [9]); the noisy robot reading also feeds the next control target, as in the reference."""
        robot = qpos[:9] + self.robot_noise * u_robot
        objects = qpos[9:] + self.object_noise * u_objects
        return self.xp.concatenate([robot, objects]), robot

    def observe_velocity(self, qvel, u):
        """True qvel [..., 29] and uniform draws in [-1, 1] of its shape -> the observed velocities (FrankaKitchen-v1's
        observation: robot ratio x vel_noise_amp for the 9 robot dofs, object ratio x vel_noise_amp for the rest).
        Only the Gymnasium env's observation shows velocities; the policies here read qpos."""
        return qvel + self.vel_noise * u

    def start_qpos(self, init_qpos, reset_noise: float, u_arm=None):
        """The start: `init_qpos` with the 7 arm joints moved by reset_noise x u_arm (u_arm in [-1, 1]^7; none
        drawn when reset_noise is 0, FrankaKitchen-v1's fixed start)."""
        if reset_noise <= 0:
            return init_qpos
        arm = init_qpos[:7] + reset_noise * u_arm
        return self.xp.concatenate([arm, init_qpos[7:]])

    def physics_ok(self, qpos, qvel):
        """[] bool: the physics state is finite and no joint moves at a diverged speed."""
        xp = self.xp
        return xp.isfinite(qpos).all() & xp.isfinite(qvel).all() & (xp.abs(qvel).max() < QVEL_LIMIT)
