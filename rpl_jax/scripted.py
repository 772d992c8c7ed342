"""Scripted kitchen play: a differential-IK controller performing the seven manipulations, chained in the 23 orders.

The paper learns from ~400 unstructured VR play sequences (Section 5), each manipulating four elements in one of the
23 orders of `goals.SEQUENCES`. Those demos are not obtainable, so this module produces play with a scripted
controller driving C MuJoCo (`kitchen_c.CKitchen`) on the env's own physics model, through the env's exact action
mapping (a in [-1, 1]^9 -> velocity 2a -> target = observed robot qpos + 2a * 0.08 -> position actuators).

Controller: end-effector waypoints (site "end_effector"), damped-least-squares differential IK on mujoco's site
Jacobian (position and orientation), a null-space pull towards the initial posture, and the gravity feed-forward
a_hold = qfrc_bias[:7] / (2 * kp * 0.08) without which the position servo sags (KITCHEN.md). Every primitive keeps
the initial hand orientation (gripper pointing forward, fingers closing along world x) except where an element
turns the hand with it, so transitions need no re-orientation; a primitive starts from wherever the previous one left
the hand and moves there directly (a short retreat away from the element it just manipulated first).

Primitives and their status (C MuJoCo, env physics 0.008 x 10; "works" = completes from the initial state and
after another primitive for the seeds tried):
  kettle         works: closed fingers push the kettle body from behind along +y onto the top-left burner.
  light switch   works: closed fingers sweep the lever towards -x.
  slide cabinet  works: closed fingers push the handle's left side towards +x.
  hinge cabinet  works, marginally (distance 0.25-0.29 of 0.3): grasp the handle bar and follow the door's arc
                 closed-loop on the door angle (`_follow`), ~87 steps.
  bottom/top burner  unreliable: lever push on the left side of the knob bar above its axis, following the arc
                 closed-loop on the knob angle; passes for some seeds only (knob damping 2 on a 3 cm lever needs
                 more force than the pad keeps without slipping; a stiffer push made it worse).
  microwave      NOT WORKING. A friction grasp on the handle slips (the pull runs along the fingers' approach axis);
                 the current attempt (hand pointing down behind the door's free edge) is out of the arm's reach.
Measured facts used above: joint damping (100 on joints 1-4, 10 on 5-7) makes a joint move at only
kp dt / (kp dt + b) of the commanded 2a (0.41 / 0.49), so the IK velocities are divided by that ratio; joint 2
starts past its limit, so joints at a limit are dropped from the DLS solve.
Open-loop replay with fresh observation noise often fails where the closed-loop run succeeded (the gate catches it).

Unstructured: each demo draws a `_Style` from its own seed (speed, approach offsets, pauses, a detour waypoint
between elements, push depths and action noise), so demos of the same sequence differ.

The quality gates: `replay_c` replays recorded actions open-loop in C MuJoCo (fresh observation noise) and
`verify_in_mjx` replays them in `KitchenEnv` (MJX), vmapped over demos in one jitted `lax.scan`; a demo is kept
when its four elements complete in order and stay completed.
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import mujoco
import numpy as np

from rpl_jax import goals as G
from rpl_jax.kitchen_c import CONTROL_DT, CKitchen

GENERATOR_VERSION = "scripted-v1"
MAX_STEPS = 280
_EE_SITE = "end_effector"
# The initial hand orientation (columns: world z, x, y): gripper pointing forward, fingers closing along world x.
_ELEMENT_IDX = [list(G.ELEMENT_INDICES[e]) for e in G.ELEMENTS]
_ELEMENT_GOAL = [np.asarray(G.ELEMENT_GOALS[e]) for e in G.ELEMENTS]


def element_done(qpos: np.ndarray) -> np.ndarray:
    """[..., 30] qpos -> [..., 7] bool: each element of G.ELEMENTS within BONUS_THRESH of its goal."""
    qpos = np.asarray(qpos)
    return np.stack([np.linalg.norm(qpos[..., i] - g, axis=-1) < G.BONUS_THRESH
                     for i, g in zip(_ELEMENT_IDX, _ELEMENT_GOAL)], axis=-1)


def completed_in_order(done: np.ndarray, sequence: tuple[str, ...]) -> bool:
    """[T, 7] per-step completion -> whether the sequence's elements first complete in order and end completed."""
    done = np.asarray(done, bool)
    first = []
    for name in sequence:
        col = done[:, G.ELEMENTS.index(name)]
        if not col[-1] or not col.any():
            return False
        first.append(int(np.argmax(col)))
    return all(a < b for a, b in itertools.pairwise(first))


def _rot(axis, angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, np.float64), float(angle))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def _rot_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) taking r to r_target."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (r_target @ r.T).reshape(-1))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class OutOfSteps(Exception):
    """The demo used up its step budget."""


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Differential-IK gains.

    Attributes:
      kp_pos, kp_rot: proportional gains (1/s) on position and orientation errors.
      v_max, w_max: caps on the commanded end-effector speed (m/s) and angular speed (rad/s), before style scaling.
      damping: damped-least-squares lambda.
      posture_gain: null-space pull (1/s) towards the initial arm posture.
    """

    kp_pos: float = 9.0
    kp_rot: float = 5.0
    v_max: float = 0.9
    w_max: float = 2.5
    damping: float = 0.05
    posture_gain: float = 0.5


@dataclasses.dataclass(frozen=True)
class _Style:
    """Per-demo randomisation (drawn by `_draw_style`)."""

    speed: float          # scales v_max
    pause: tuple          # settle steps after each element, per position in the sequence
    offset: np.ndarray    # [7, 3] approach offsets per element (m)
    depth: np.ndarray     # [7] push depth / reach variation per element (m)
    detour: np.ndarray    # [4, 3] detour offset of the transition waypoint before each element (m)
    noise: float          # action noise std on the arm joints


def _draw_style(rng: np.random.Generator) -> _Style:
    return _Style(
        speed=float(rng.uniform(0.9, 1.15)),
        pause=tuple(int(x) for x in rng.integers(0, 4, 4)),
        offset=rng.uniform(-1, 1, (7, 3)) * np.array([0.008, 0.006, 0.008]),
        depth=rng.uniform(-1, 1, 7),
        detour=rng.uniform(-1, 1, (4, 3)) * np.array([0.04, 0.03, 0.04]),
        noise=float(rng.uniform(0.0, 0.04)),
    )


class _Arm:
    """The scripted hand on a CKitchen: IK actions, recording of (observed state, action) pairs, step budget."""

    def __init__(self, sim: CKitchen, style: _Style, rng: np.random.Generator, config: ControllerConfig,
                 max_steps: int, obs: np.ndarray):
        self.sim, self.m, self.d = sim, sim.model, sim.data
        self.style, self.rng, self.config, self.max_steps = style, rng, config, max_steps
        self.site = self.m.site(_EE_SITE).id
        self.kp_act = self.m.actuator_gainprm[:7, 0].copy()
        self.vel_ratio = self.kp_act * CONTROL_DT / (self.kp_act * CONTROL_DT + self.m.dof_damping[:7])
        self.q_rest = G.INIT_QPOS[:7].copy()
        self.q_lo = self.m.jnt_range[:7, 0] + 0.05
        self.q_hi = self.m.jnt_range[:7, 1] - 0.05
        self.obs = obs
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self._jp = np.zeros((3, self.m.nv))
        self._jr = np.zeros((3, self.m.nv))
        self.r_home = self.ee()[1]

    @property
    def t(self) -> int:
        return len(self.actions)

    def ee(self) -> tuple[np.ndarray, np.ndarray]:
        return self.d.site_xpos[self.site].copy(), self.d.site_xmat[self.site].reshape(3, 3).copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.d.site_xpos[self.m.site(name).id].copy()

    def joint_anchor(self, body: str) -> np.ndarray:
        return self.d.xanchor[self.m.body_jntadr[self.m.body(body).id]].copy()

    def action(self, p_target: np.ndarray, r_target: np.ndarray, grip: float, v_max: float | None,
               gain: float = 1.0) -> np.ndarray:
        """The 9-D env action moving the hand towards (p_target, r_target); grip +1 open, -1 closed."""
        c = self.config
        p, r = self.ee()
        v = gain * c.kp_pos * (p_target - p)
        cap = (c.v_max if v_max is None else v_max) * self.style.speed
        n = np.linalg.norm(v)
        v = v if n < cap else v * cap / n
        w = c.kp_rot * _rot_error(r_target, r)
        nw = np.linalg.norm(w)
        w = w if nw < c.w_max else w * c.w_max / nw
        mujoco.mj_jacSite(self.m, self.d, self._jp, self._jr, self.site)
        jac = np.vstack([self._jp, self._jr])[:, :7]
        q = self.d.qpos[:7]
        free = np.ones(7)
        # DLS knows no joint limits: a joint pushed against its limit (joint 2 starts there) is taken out of the
        # Jacobian and the task is re-solved with the others, a few passes.
        for _ in range(3):
            jw = jac * free
            jpinv = jw.T @ np.linalg.inv(jw @ jw.T + c.damping ** 2 * np.eye(6))
            qd = jpinv @ np.concatenate([v, w])
            qd += (np.eye(7) - jpinv @ jw) @ (c.posture_gain * (self.q_rest - q)) * free
            blocked = ((q < self.q_lo) & (qd < 0)) | ((q > self.q_hi) & (qd > 0))
            if not (blocked & (free > 0)).any():
                break
            free = free * ~blocked
        qd = qd * free
        a = np.zeros(9)
        # The position servo needs ctrl - q = tau / kp to hold against gravity: 2 a dt = qfrc_bias / kp.
        # The servo's lead 2 a dt against joint damping b moves a joint at only kp dt / (kp dt + b) of the commanded
        # 2a (0.41 for joints 1-4, 0.49 for 5-7): scale so that qd is what the joints actually do.
        a[:7] = qd / (2.0 * self.vel_ratio) + self.d.qfrc_bias[:7] / (2.0 * self.kp_act * CONTROL_DT)
        if self.style.noise > 0:
            a[:7] += self.style.noise * self.rng.standard_normal(7)
        s = np.abs(a[:7]).max()
        if s > 1.0:
            a[:7] /= s
        a[7:] = grip
        return np.clip(a, -1.0, 1.0)

    def step(self, a: np.ndarray) -> None:
        if self.t >= self.max_steps:
            raise OutOfSteps
        self.states.append(self.obs.astype(np.float32))
        self.actions.append(a.astype(np.float32))
        self.obs = self.sim.step(a)

    def move(self, p: np.ndarray, r: np.ndarray | None = None, grip: float = -1.0, steps: int = 40,
             tol: float = 0.01, v_max: float | None = None) -> float:
        """Servo to a waypoint; stop when within tol (m) or after `steps` steps. Returns the final distance."""
        r = self.r_home if r is None else r
        for _ in range(steps):
            self.step(self.action(p, r, grip, v_max))
            if np.linalg.norm(self.ee()[0] - p) < tol:
                break
        return float(np.linalg.norm(self.ee()[0] - p))

    def hold(self, steps: int, grip: float = -1.0) -> None:
        p, r = self.ee()
        for _ in range(steps):
            self.step(self.action(p, r, grip, None))

    def retreat(self, dy: float = 0.08, steps: int = 8) -> None:
        p, r = self.ee()
        self.move(p + np.array([0.0, -dy, 0.0]), r, grip=float(self.actions[-1][7]) if self.actions else -1.0,
                  steps=steps, tol=0.03)


_OPEN, _CLOSED = 1.0, -1.0
_Y = np.array([0.0, 1.0, 0.0])
# Hand pointing down (site z = -world z), fingers closing along world x.
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _k(name: str) -> int:
    return G.ELEMENTS.index(name)


def _follow(arm: _Arm, body: str, qadr: int, center: np.ndarray, r0: np.ndarray, th_end: float,
            r_hand: np.ndarray, turn_hand: float, grip: float, lead: float, steps: int, gain: float = 1.0) -> None:
    """Drive an element's hinge to angle th_end (relative to now) by moving the hand along the arc of the contact
    point r0 about the joint axis, a `lead` angle ahead of the element's measured angle (closed loop on the element,
    so the hand neither outruns a grasp nor lags a push); the hand turns by turn_hand times the angle."""
    axis = arm.d.xaxis[arm.m.body_jntadr[arm.m.body(body).id]].copy()
    q0 = float(arm.d.qpos[qadr])
    sign = np.sign(th_end)
    for _ in range(steps):
        th = float(arm.d.qpos[qadr]) - q0
        if sign * th >= sign * th_end:
            break
        cmd = sign * min(sign * th + lead, sign * th_end)
        rot = _rot(axis, cmd)
        arm.step(arm.action(center + rot @ r0, _rot(axis, turn_hand * cmd) @ r_hand, grip, None, gain))


def _door_frame(arm: _Arm, body: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The door panel (largest box geom of `body`): centre, unit vector towards its free edge, unit vector into the
    cabinet (away from the robot), half length along the edge direction, half thickness."""
    bid = arm.m.body(body).id
    geoms = [g for g in range(arm.m.ngeom) if arm.m.geom_bodyid[g] == bid and arm.m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    g = max(geoms, key=lambda i: float(np.prod(arm.m.geom_size[i])))
    centre, mat, size = arm.d.geom_xpos[g].copy(), arm.d.geom_xmat[g].reshape(3, 3), arm.m.geom_size[g]
    hinge = arm.joint_anchor(body)
    u = mat[:, 0] * np.sign(mat[:, 0] @ (centre - hinge))
    inward = mat[:, 1] * np.sign(mat[:, 1] @ np.array([0.0, 1.0, 0.0]) + 1e-9)
    return centre, u, inward, float(size[0]), float(size[1])


def _pull_door(arm: _Arm, body: str, qadr: int, name: str, th_end: float, turn_hand: float) -> None:
    """Reach round the door's free edge, put the hand against the panel's inner face and pull the door open along
    its arc (contact pressure instead of a friction grasp on the handle, which slipped: see the module docstring)."""
    k = _k(name)
    o, dep = arm.style.offset[k], arm.style.depth[k]
    centre, u, inward, half, thick = _door_frame(arm, body)
    hinge = arm.joint_anchor(body)
    yaw = float(np.arctan2(-u[1], -u[0]) if u[0] < 0 else np.arctan2(u[1], u[0]))
    # Hand pointing down behind the panel, fingers closing along the door: only the pads' thin side faces the door.
    r_hand = _rot([0, 0, 1], yaw) @ _R_DOWN
    behind = thick + 0.04 + 0.005 * dep
    z = np.array([0.0, 0.0, 0.06 + o[2] * 2])
    outside = centre + (half + 0.08) * u + behind * inward + z
    arm.move(outside - 0.12 * inward, r_hand, _CLOSED, steps=30, tol=0.03)
    arm.move(outside, r_hand, _CLOSED, steps=14, tol=0.015)
    contact = centre + (half - 0.06 + o[0]) * u + behind * inward + z
    arm.move(contact, r_hand, _CLOSED, steps=14, tol=0.01)
    _follow(arm, body, qadr, hinge, contact - hinge, th_end - float(arm.d.qpos[qadr]), r_hand, turn_hand, _CLOSED,
            lead=0.2, steps=45)
    p, r = arm.ee()
    arm.move(p + 0.06 * u - 0.04 * _Y, r, _CLOSED, steps=6, tol=0.03)


def microwave(arm: _Arm) -> None:
    """Pull the microwave door open to about -1 rad from behind its free edge."""
    _pull_door(arm, "microdoorroot", 22, "microwave", -1.05 - 0.1 * arm.style.depth[_k("microwave")], 0.5)


def hinge_cabinet(arm: _Arm) -> None:
    """Grasp the right hinge door's handle bar, pull it along the door's arc to about 1.5 rad, release, back off."""
    k = _k("hinge cabinet")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    hinge = arm.joint_anchor("hingerightdoor")
    h = arm.site_pos("hinge_site2") + np.array([0.0, 0.0, o[2]])
    grasp = h - 0.005 * _Y
    arm.move(h + np.array([o[0], -0.12, 0.0]), arm.r_home, _OPEN, steps=30, tol=0.03)
    arm.move(grasp, arm.r_home, _OPEN, steps=14, tol=0.008)
    for _ in range(3):
        arm.step(arm.action(grasp, arm.r_home, _CLOSED, None))
    _follow(arm, "hingerightdoor", 21, hinge, grasp - hinge, 1.5 + 0.05 * dep - float(arm.d.qpos[21]), arm.r_home,
            0.0, _CLOSED, lead=0.2, steps=40)
    for _ in range(3):
        arm.step(arm.action(*arm.ee(), _OPEN, None))
    p, r = arm.ee()
    arm.move(p + np.array([-0.1, 0.0, 0.0]), r, _OPEN, steps=8, tol=0.03)


_KNOB_LEAD = 0.6
_KNOB_GAIN = 1.0


def _knob(arm: _Arm, site: str, body: str, qadr: int, name: str) -> None:
    """Lever push: closed fingers press the left side of the knob bar above its axis and follow the arc."""
    k = _k(name)
    o, dep = arm.style.offset[k], arm.style.depth[k]
    axis_pt = arm.joint_anchor(body)
    c = arm.site_pos(site) + np.array([0.0, -0.005, 0.0])
    c[0], c[2] = axis_pt[0], axis_pt[2]
    r0 = np.array([-0.040 - 0.003 * dep, 0.0, 0.035 + 0.006 * o[2] / 0.008])
    ry = np.array([0.0, 1.0, 0.0])
    arm.move(c + _rot(ry, -0.3) @ r0 - 0.10 * _Y, arm.r_home, _CLOSED, steps=30, tol=0.03)
    arm.move(c + _rot(ry, -0.25) @ r0, arm.r_home, _CLOSED, steps=14, tol=0.006)
    _follow(arm, body, qadr, c, r0, -1.2, arm.r_home, 0.0, _CLOSED, lead=_KNOB_LEAD, steps=30, gain=_KNOB_GAIN)
    arm.retreat(0.08, steps=6)


def bottom_burner(arm: _Arm) -> None:
    _knob(arm, "knob2_site", "knob 2", 11, "bottom burner")


def top_burner(arm: _Arm) -> None:
    _knob(arm, "knob4_site", "knob 4", 15, "top burner")


def light_switch(arm: _Arm) -> None:
    """Closed fingers sweep the light-switch lever from its right side towards -x."""
    k = _k("light switch")
    o = arm.style.offset[k]
    s = arm.site_pos("light_site") + np.array([0.0, -0.01, o[2]])
    arm.move(s + np.array([0.07, -0.10, 0.0]), arm.r_home, _CLOSED, steps=30, tol=0.03)
    arm.move(s + np.array([0.06, 0.0, 0.0]), arm.r_home, _CLOSED, steps=14, tol=0.008)
    arm.move(s + np.array([-0.13, 0.0, 0.0]), arm.r_home, _CLOSED, steps=14, tol=0.015, v_max=0.5)
    arm.retreat(0.08, steps=6)


def slide_cabinet(arm: _Arm) -> None:
    """Closed fingers push the slide door's handle from its left side towards +x."""
    k = _k("slide cabinet")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    h = arm.site_pos("slide_site") + np.array([0.0, -0.005, o[2]])
    arm.move(h + np.array([-0.09, -0.10, 0.0]), arm.r_home, _CLOSED, steps=30, tol=0.03)
    arm.move(h + np.array([-0.065, 0.0, 0.0]), arm.r_home, _CLOSED, steps=14, tol=0.008)
    arm.move(h + np.array([0.26 + 0.04 * dep, 0.0, 0.0]), arm.r_home, _CLOSED, steps=20, tol=0.02, v_max=0.6)
    arm.retreat(0.08, steps=6)


def kettle(arm: _Arm) -> None:
    """Closed fingers push the kettle body from behind along +y onto the top-left burner."""
    k = _k("kettle")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    pos = arm.d.qpos[23:26].copy()
    goal = np.asarray(G.ELEMENT_GOALS["kettle"][:3])
    back = np.array([pos[0] + o[0], pos[1] - 0.122 - 0.045, pos[2] + 0.06 + o[2]])
    end = np.array([goal[0], goal[1] - 0.122 - 0.045 + 0.01 * dep, back[2]])
    arm.move(back - 0.08 * _Y, arm.r_home, _CLOSED, steps=30, tol=0.03)
    arm.move(back, arm.r_home, _CLOSED, steps=14, tol=0.01)
    arm.move(end, arm.r_home, _CLOSED, steps=25, tol=0.01, v_max=0.55)
    arm.retreat(0.08, steps=6)


PRIMITIVES = {
    "bottom burner": bottom_burner, "top burner": top_burner, "light switch": light_switch,
    "slide cabinet": slide_cabinet, "hinge cabinet": hinge_cabinet, "microwave": microwave, "kettle": kettle,
}


@dataclasses.dataclass(frozen=True)
class Demo:
    """One scripted demo: states [T, S] (observed, before each action), actions [T, A], true qpos after each
    step [T, 30], and whether the controller saw the four elements complete in order."""

    sequence: tuple
    seed: int
    states: np.ndarray
    actions: np.ndarray
    qpos: np.ndarray
    success: bool


def run_sequence(model: mujoco.MjModel, sequence: tuple[str, ...], seed: int,
                 config: ControllerConfig = ControllerConfig(), max_steps: int = MAX_STEPS,
                 robot_noise_ratio: float = 0.01, object_noise_ratio: float = 0.0005) -> Demo:
    """Perform the sequence's primitives one after another in C MuJoCo from the reference initial state.

    Args:
      model: the env's physics model (KitchenEnv.mj_model or kitchen_model.build_model()).
      sequence: element names, performed in order.
      seed: seeds the demo's style, action noise and observation noise.
      max_steps: step budget; the demo stops when it is used up.
    Returns:
      a Demo (states [T, 30], actions [T, 9], T <= max_steps).
    """
    rng = np.random.default_rng(seed)
    sim = CKitchen(model, robot_noise_ratio, object_noise_ratio, seed=int(rng.integers(2 ** 31)))
    obs = sim.reset()
    style = _draw_style(rng)
    arm = _Arm(sim, style, rng, config, max_steps, obs)
    qpos = []
    step = arm.step

    def logged(a):
        step(a)
        qpos.append(sim.data.qpos.copy())

    arm.step = logged
    try:
        for i, name in enumerate(sequence):
            if i > 0:
                p, r = arm.ee()
                arm.move(p + style.detour[i], r, _CLOSED, steps=4, tol=0.03)
            PRIMITIVES[name](arm)
            arm.hold(style.pause[i], _CLOSED)
        arm.hold(2, _CLOSED)
    except OutOfSteps:
        pass
    qpos = np.asarray(qpos)
    ok = len(qpos) > 0 and completed_in_order(element_done(qpos), sequence)
    return Demo(sequence=tuple(sequence), seed=seed, states=np.asarray(arm.states, np.float32),
                actions=np.asarray(arm.actions, np.float32), qpos=qpos, success=bool(ok))


def replay_c(model: mujoco.MjModel, actions: np.ndarray, sequence: tuple[str, ...], seed: int = 1,
             robot_noise_ratio: float = 0.01, object_noise_ratio: float = 0.0005) -> bool:
    """The C MuJoCo gate: replay [T, 9] actions open-loop from the reference initial state (fresh observation
    noise from `seed`) and test that the sequence's elements complete in order and stay completed."""
    sim = CKitchen(model, robot_noise_ratio, object_noise_ratio, seed=seed)
    sim.reset()
    return completed_in_order(element_done(sim.rollout(np.asarray(actions, np.float64))), sequence)


def verify_in_mjx(env, states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, sequences, seed: int = 0):
    """The MJX gate: replay each demo's actions in KitchenEnv, vmapped over demos in one jitted lax.scan.

    Args:
      env: a KitchenEnv.
      states: [N, T, S] recorded states (only the shape is used; replay starts from env.reset).
      actions: [N, T, A]; steps past a demo's length are replayed as zero actions and ignored.
      lengths: [N] valid steps.
      sequences: N tuples of element names.
    Returns:
      kept: [N] bool, the sequence completed in order within the demo's length and all four done at its end.
    """
    import jax
    import jax.numpy as jnp

    actions = np.asarray(actions, np.float32)
    n, t = actions.shape[:2]
    if np.asarray(states).shape[:2] != (n, t):
        raise ValueError(f"states {np.asarray(states).shape} and actions {actions.shape} disagree on [N, T]")

    def rollout(key, acts):
        def body(state, a):
            state = env.step(state, a)
            return state, state.data.qpos
        _, qpos = jax.lax.scan(body, env.reset(key), acts)
        return qpos

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    qpos = np.asarray(jax.jit(jax.vmap(rollout))(keys, jnp.asarray(actions)))
    kept = np.zeros(n, bool)
    for i in range(n):
        kept[i] = completed_in_order(element_done(qpos[i, :int(lengths[i])]), tuple(sequences[i]))
    return kept


def generate_play_data(num: int, seed: int, model: mujoco.MjModel | None = None, max_tries: int = 3,
                       max_steps: int = MAX_STEPS, log=None):
    """Scripted play spread evenly over the 23 sequences, kept only where the C MuJoCo replay gate passes.

    A demo that fails (the controller's own run or its replay) is retried with the next seed, up to max_tries
    attempts per slot; a slot without a passing attempt is dropped.

    Returns:
      (PlayData with [N <= num, max_steps] arrays, report dict: generated, kept, kept_fraction, per_sequence
      kept counts, seconds).
    """
    from rpl_jax import kitchen_model
    from rpl_jax.play_data import make_play_data

    model = kitchen_model.build_model() if model is None else model
    t0 = time.time()
    states, actions, seqs = [], [], []
    generated = 0
    per_seq = {",".join(q): 0 for q in G.SEQUENCES}
    for i in range(num):
        seq = G.SEQUENCES[i % len(G.SEQUENCES)]
        for attempt in range(max_tries):
            demo_seed = (seed * 1_000_003 + i) * max_tries + attempt
            generated += 1
            demo = run_sequence(model, seq, demo_seed, max_steps=max_steps)
            if demo.success and replay_c(model, demo.actions, seq, seed=demo_seed + 7):
                states.append(demo.states)
                actions.append(demo.actions)
                seqs.append(seq)
                per_seq[",".join(seq)] += 1
                break
        if log is not None and (i + 1) % 23 == 0:
            log(f"{i + 1}/{num} slots, {len(states)} kept, {time.time() - t0:.1f}s")
    if not states:
        raise RuntimeError(f"no demo passed the gate in {generated} attempts")
    data = make_play_data(states, actions, seqs, GENERATOR_VERSION, seed, horizon=max_steps)
    report = {"generated": generated, "kept": len(states), "kept_fraction": len(states) / max(generated, 1),
              "per_sequence": per_seq, "seconds": time.time() - t0}
    return data, report
