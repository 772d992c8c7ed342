"""Scripted kitchen play: a differential-IK controller performing the seven manipulations, chained in the 23 orders.

The paper learns from ~400 unstructured VR play sequences (Section 5), each manipulating four elements in one of the
23 orders of `kitchen_rules.SEQUENCES`. Those demos are not obtainable, so this module produces play with a scripted
controller driving C MuJoCo (`kitchen_c.CKitchen`) on the env's own physics model, through the env's exact action
mapping (a in [-1, 1]^9 -> velocity 2a -> target = observed robot qpos + 2a * 0.08 -> position actuators).

Controller (`_Arm.action`): end-effector waypoints (site "end_effector"), damped-least-squares differential IK on
mujoco's site Jacobian (position and orientation), a null-space pull towards the initial posture plus a push away
from joint limits (a wrist at its limit drops out of the solve and the hand drifts off target), a speed floor (a
proportional approach crawls over its last centimetres), and the gravity feed-forward
a_hold = qfrc_bias[:7] / (2 * kp * 0.08) without which the position servo sags. Joint damping
(100 on joints 1-4, 10 on 5-7) makes a joint move at only kp dt / (kp dt + b) of the commanded 2a (0.41 / 0.49), so
the IK velocities are divided by that ratio; joint 2 starts past its limit, so joints at a limit are dropped from the
DLS solve. Grasps approach along a funnel (`_Arm.insert`: line up first, then slide on), so the open fingers never
sweep into a bar sideways. Element angles are driven closed loop on the element's measured angle (`_follow`, the knob
twist), with the command running a lead past the measured angle (clipped at the end angle, friction loss stalls the
element just short of it).

Primitives (each function's docstring says more; their measured success: BENCHMARKS.md, "Play data", "The
scripted primitives"):
  kettle         open fingers, hand pitched 0.8 rad down and yawed -0.15 rad, push the body from behind onto the
                 top-left burner; the two pads 11 cm apart hold its yaw (closed fingers, one contact point, let it
                 yaw +-0.4 rad), the pitch keeps the arm out of joint 7's limit.
  microwave      grasp the handle (hand pitched down 0.3 rad) and pull the door along its arc to -0.85 rad while the
                 hand counter-turns 0.8x the door angle (pads across the pull, not along it). Only ever first in a
                 sequence.
  bottom / top burner  grasp-twist on the knob's axis: open fingers over the bar (2.8 x 9.6 x 3.6 cm), close, turn
                 the hand about the knob axis 0.3-0.6 rad ahead of the knob angle (closed loop), release at -0.9 /
                 -0.95. Off-axis grasps and lever pushes slipped or forced a finger open (the finger servos squeeze
                 with ~7 N); a hand pitched for the lower knob met joint limits. The site stops 0.60 / 0.605 in y so
                 the hand's collision box stays in front of the light-switch lever's tip and the fingertips below the
                 hinge door's edge: the box brushing the lever at the bottom knob was the largest single cause of
                 replay failures.
  light switch   fingers turned vertical (7 cm tall pads) sweep the lever's tip towards -x at the lever's axis
                 height (off it, the contact normal tilts and the pads slip under or over the lever); fingertips stay
                 short of the knob bars.
  slide cabinet  fingers turned vertical (the hand 6 cm wide) push the handle's left side towards +x. With the hinge
                 door open there is no room in front of the handle (the hinge handle stands 20 cm before it, the
                 hand is 21 cm long): the hand is yawed 0.4 rad and comes in from the front right along its axis,
                 swinging the wrist clear of the hinge handle (dragging the door by pad friction moved it 2-3 cm).
  hinge cabinet  grasp the handle bar, pull along the door's arc (closed loop) to 1.29 rad (goal 1.45, done above
                 1.15: wider leaves the slide handle no room), release, back off along -y (backing off sideways
                 dragged the door shut again).
Open-loop replay: the servo target is rebuilt from the observed qpos every step, so the arm integrates every
disturbance and nothing pulls a replay back onto the recorded path. In free space two noisy replays stay close;
contacts are what amplify their difference (a slipping grasp or a stray touch), and the late elements of a chain
then miss. So every primitive avoids touching anything but its element (checked with a contact audit over
generated demos) and takes its element with centimetres of margin. `play_generation.generate_play_data` retries a slot whose demo
fails, and keeps only demos that pass the replay gate (kept fractions, and what still fails: BENCHMARKS.md, "Play
data").

Unstructured: each demo draws a `_Style` from its own seed (speed, approach offsets, pauses, a detour waypoint
between elements, push depths and action noise), so demos of the same sequence differ.

Stock scene (`play_generation.generate_play_data(scene="stock")`, `make_play_data --scene stock`): the same controller on
FrankaKitchen-v1's unedited model and physics (`kitchen_model.load_stock_model()`: 0.002 s x 40, NEWTON 100/50,
every collision, capsule-stack fingers), with the primitive settings of `SCENE_TUNINGS["stock"]` (`SceneTuning`
says what differs and why), gated by `replay_c` on the stock model. Demos made on the edited model complete fewer
than half of their elements replayed in FrankaKitchen-v1, stock-made demos nearly all of them (measured:
BENCHMARKS.md, "Play data made on the stock scene"; results/play_stock/README.md).

The C MuJoCo gate is `replay_c`: recorded actions replayed open loop (fresh observation noise); a demo is kept when
its four elements complete in order and stay completed. Generating a dataset from this controller (slots over the
23 sequences, retries, worker processes) and the KitchenEnv gate are `rpl_jax.play_generation`.
"""

from __future__ import annotations

import dataclasses
import itertools

import mujoco
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax.kitchen_c import CKitchen

GENERATOR_VERSION = "scripted-v2"
MAX_STEPS = 280
_EE_SITE = "end_effector"
# The initial hand orientation (columns: world z, x, y): gripper pointing forward, fingers closing along world x.
_ELEMENT_IDX = [list(KR.ELEMENT_INDICES[e]) for e in KR.ELEMENTS]
_ELEMENT_GOAL = [np.asarray(KR.ELEMENT_GOALS[e]) for e in KR.ELEMENTS]


def element_done(qpos: np.ndarray) -> np.ndarray:
    """[..., 30] qpos -> [..., 7] bool: each element of KR.ELEMENTS within BONUS_THRESH of its goal."""
    qpos = np.asarray(qpos)
    return np.stack([np.linalg.norm(qpos[..., i] - g, axis=-1) < KR.BONUS_THRESH
                     for i, g in zip(_ELEMENT_IDX, _ELEMENT_GOAL)], axis=-1)


def completed_in_order(done: np.ndarray, sequence: tuple[str, ...]) -> bool:
    """[T, 7] per-step completion -> whether the sequence's elements first complete in order and end completed."""
    done = np.asarray(done, bool)
    first = []
    for name in sequence:
        col = done[:, KR.ELEMENTS.index(name)]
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
      v_min: floor on the commanded end-effector speed (m/s) while away from the target.
      damping: damped-least-squares lambda.
      posture_gain: null-space pull (1/s) towards the initial arm posture.
      limit_gain, limit_margin: null-space push (1/s) away from a joint limit once within limit_margin (rad) of it.
    """

    kp_pos: float = 9.0
    kp_rot: float = 5.0
    v_max: float = 0.9
    v_min: float = 0.08
    w_max: float = 2.5
    damping: float = 0.05
    posture_gain: float = 0.5
    limit_gain: float = 4.0
    limit_margin: float = 0.3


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


@dataclasses.dataclass(frozen=True)
class SceneTuning:
    """Primitive settings that depend on the scene's contacts and meshes (`SCENE_TUNINGS`).

    The defaults are the edited model's (`kitchen_model.build_model()`: pad-box fingers that touch only the
    elements, no gripper-furniture contacts), with which every primitive behaves exactly as before this class
    existed. The stock scene (`kitchen_model.load_stock_model()`, FrankaKitchen-v1 unedited) differs where it
    matters to the primitives (measured in C MuJoCo: BENCHMARKS.md, "Play data made on the stock scene";
    results/play_stock/README.md):
      - the fingertips of the kettle push drag on the stove top (the edited gripper ignores furniture), so the
        push runs `kettle_dz` higher; the kettle's spout, colliding there with the microwave's front, and a single
        pad touching the kettle's back let it yaw by 0.5-0.9 rad, so the push steers on the kettle's measured yaw
        (`kettle_steer`, `kettle_steer_max`) from a hand yawed `kettle_yaw`;
      - each finger is a stack of capsules: the light-switch lever wedged into the seam between vertical closed
        fingers, pried them open and slipped through, so the stock sweep keeps the initial roll (`light_roll`
        0: capsule axes vertical, contact normals horizontal) `light_dz` higher;
      - the knob grasp slips more, so the twist gets `knob_steps` steps instead of 24.

    Attributes:
      kettle_dz: extra height (m) of the kettle push.
      kettle_yaw: hand yaw (rad) of the kettle push.
      kettle_steer: closed-loop push (0: the edited model's straight push): the hand shifts in x by kettle_steer
        times the kettle's yaw error (m/rad; negative: a kettle turned anticlockwise past its goal yaw is pushed
        further left, which turns it back), clipped to +-kettle_steer_max (m).
      light_roll: roll (rad) of the hand about its pointing axis in the light-switch sweep.
      light_dz: extra height (m) of the light-switch sweep.
      knob_steps: step budget of the knob twist.
    """

    kettle_dz: float = 0.0
    kettle_yaw: float = -0.15
    kettle_steer: float = 0.0
    kettle_steer_max: float = 0.05
    light_roll: float = -np.pi / 2
    light_dz: float = 0.0
    knob_steps: int = 24


SCENES = ("edited", "stock")
SCENE_TUNINGS = {
    "edited": SceneTuning(),
    "stock": SceneTuning(kettle_dz=0.04, kettle_yaw=-0.2, kettle_steer=-0.6, light_roll=0.0, light_dz=0.01,
                         knob_steps=40),
}


def scene_model(scene: str) -> mujoco.MjModel:
    """The physics model of a scene: "edited" `kitchen_model.build_model()`, "stock" `load_stock_model()`."""
    from rpl_jax import kitchen_model

    if scene not in SCENES:
        raise ValueError(f"scene must be one of {list(SCENES)}, got {scene!r}")
    return kitchen_model.build_model() if scene == "edited" else kitchen_model.load_stock_model()


class _Arm:
    """The scripted hand on a CKitchen: IK actions, recording of (observed state, action) pairs, step budget."""

    def __init__(self, sim: CKitchen, style: _Style, rng: np.random.Generator, config: ControllerConfig,
                 max_steps: int, obs: np.ndarray, tuning: SceneTuning = SceneTuning()):
        self.sim, self.m, self.d = sim, sim.model, sim.data
        self.tune = tuning
        self.style, self.rng, self.config, self.max_steps = style, rng, config, max_steps
        self.site = self.m.site(_EE_SITE).id
        self.kp_act = self.m.actuator_gainprm[:7, 0].copy()
        self.vel_ratio = self.kp_act * KR.CONTROL_DT / (self.kp_act * KR.CONTROL_DT + self.m.dof_damping[:7])
        self.q_rest = KR.INIT_QPOS[:7].copy()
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

    def action(self, p_target: np.ndarray, r_target: np.ndarray, grip: float, v_max: float | None = None,
               gain: float = 1.0) -> np.ndarray:
        """The 9-D env action moving the hand towards (p_target, r_target); grip +1 open, -1 closed."""
        c = self.config
        p, r = self.ee()
        v = gain * c.kp_pos * (p_target - p)
        cap = (c.v_max if v_max is None else v_max) * self.style.speed
        n = np.linalg.norm(v)
        # A floor on the commanded speed: a purely proportional approach crawls over its last centimetres.
        v = v * min(cap, max(n, c.v_min)) / n if n > 1e-9 else v
        w = c.kp_rot * _rot_error(r_target, r)
        nw = np.linalg.norm(w)
        w = w if nw < c.w_max else w * c.w_max / nw
        mujoco.mj_jacSite(self.m, self.d, self._jp, self._jr, self.site)
        jac = np.vstack([self._jp, self._jr])[:, :7]
        q = self.d.qpos[:7]
        free = np.ones(7)
        # Null-space motion: towards the initial posture, and away from any joint limit within limit_margin (a
        # wrist at its limit drops out of the solve and the hand then drifts off its target).
        lo, hi = self.m.jnt_range[:7, 0] + c.limit_margin, self.m.jnt_range[:7, 1] - c.limit_margin
        null = c.posture_gain * (self.q_rest - q) + c.limit_gain * (np.maximum(lo - q, 0) - np.maximum(q - hi, 0))
        # DLS knows no joint limits: a joint pushed against its limit (joint 2 starts there) is taken out of the
        # Jacobian and the task is re-solved with the others, a few passes.
        for _ in range(3):
            jw = jac * free
            jpinv = jw.T @ np.linalg.inv(jw @ jw.T + c.damping ** 2 * np.eye(6))
            qd = jpinv @ np.concatenate([v, w])
            qd += (np.eye(7) - jpinv @ jw) @ (null * free)
            blocked = ((q < self.q_lo) & (qd < 0)) | ((q > self.q_hi) & (qd > 0))
            if not (blocked & (free > 0)).any():
                break
            free = free * ~blocked
        qd = qd * free
        a = np.zeros(9)
        # The position servo needs ctrl - q = tau / kp to hold against gravity: 2 a dt = qfrc_bias / kp.
        # The servo's lead 2 a dt against joint damping b moves a joint at only kp dt / (kp dt + b) of the commanded
        # 2a (0.41 for joints 1-4, 0.49 for 5-7): scale so that qd is what the joints actually do.
        a[:7] = qd / (2.0 * self.vel_ratio) + self.d.qfrc_bias[:7] / (2.0 * self.kp_act * KR.CONTROL_DT)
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
             tol: float = 0.01, v_max: float | None = None, rtol: float = 0.0) -> float:
        """Servo to a waypoint; stop when within tol (m) (and rtol rad of r where rtol > 0) or after `steps`
        steps. Returns the final distance."""
        r = self.r_home if r is None else r
        for _ in range(steps):
            self.step(self.action(p, r, grip, v_max))
            if np.linalg.norm(self.ee()[0] - p) < tol and (
                    rtol <= 0 or np.linalg.norm(_rot_error(r, self.ee()[1])) < rtol):
                break
        return float(np.linalg.norm(self.ee()[0] - p))

    def insert(self, p: np.ndarray, u: np.ndarray, r: np.ndarray, grip: float, steps: int = 14,
               tol: float = 0.008) -> float:
        """Servo to p arriving along the unit direction u (the fingers slide onto a bar straight, never sweep into
        it sideways): the hand corrects its distance from the approach line first and advances along u only in
        proportion to how well it is lined up (fully within 5 mm, not at all beyond 2 cm). Returns the final
        distance."""
        for _ in range(steps):
            x = self.ee()[0]
            e = p - x
            along = float(e @ u)
            lat = e - along * u
            advance = float(np.clip((0.02 - np.linalg.norm(lat)) / 0.015, 0.0, 1.0))
            self.step(self.action(x + lat + advance * along * u, r, grip, None))
            if np.linalg.norm(self.ee()[0] - p) < tol:
                break
        return float(np.linalg.norm(self.ee()[0] - p))

    def hold(self, steps: int, grip: float = -1.0) -> None:
        p, r = self.ee()
        for _ in range(steps):
            self.step(self.action(p, r, grip, None))

    def grip(self, steps: int, grip: float) -> None:
        """Open or close the fingers for `steps` steps, holding the hand where it is."""
        p, r = self.ee()
        for _ in range(steps):
            self.step(self.action(p, r, grip, None))


_OPEN, _CLOSED = 1.0, -1.0
_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
# Reach of the fingertips beyond the end-effector site along the pointing axis, and how far the hand's collision box
# starts behind it (measured on the edited model): the pads span site z -0.02..+0.05, the hand box ends at -0.032.
_TIP = 0.05


def _yaw(quat: np.ndarray) -> float:
    """Yaw (rad, about world z) of a (w, x, y, z) quaternion."""
    w, x, y, z = quat
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _k(name: str) -> int:
    return KR.ELEMENTS.index(name)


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
        # The command runs `lead` past the measured angle even near th_end: clipped at th_end, the element's
        # friction loss stalls it just short of the end.
        cmd = sign * (sign * th + lead)
        rot = _rot(axis, cmd)
        arm.step(arm.action(center + rot @ r0, _rot(axis, turn_hand * cmd) @ r_hand, grip, None, gain))


def _back_off(arm: _Arm, dist: float, grip: float, steps: int = 6) -> None:
    """Withdraw the hand along its pointing axis (fingers slide off whatever they held or pushed)."""
    p, r = arm.ee()
    arm.move(p - dist * r[:, 2], r, grip, steps=steps, tol=0.02)


# Grasps insert the site this far past the bar's axis along the approach, so the bar sits against the palm side
# of the pads and a pull towards the robot is carried by contact normals, not by pad friction alone.
_GRASP_DEPTH = 0.005


def microwave(arm: _Arm) -> None:
    """Grasp the microwave handle bar (hand pitched down 0.3 rad, upper part of the bar) and pull the door along its
    arc to about -0.85 rad while the hand counter-turns by 0.8 times the door angle.

    A hand turning with the door (or held fixed) pulls along the fingers' approach axis, where only pad friction
    holds the bar and the soft contact creeps: the bar slid out of the fingers at -0.4 to -0.6 rad. Counter-turning
    the hand swings the pads across the pull direction so the bar wedges between them.
    """
    k = _k("microwave")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    hinge = arm.joint_anchor("microdoorroot")
    r_hand = _rot(_X, -0.3) @ arm.r_home
    h = arm.site_pos("microhandle_site") + np.array([o[0], 0.0, 0.08 + o[2]])
    grasp = h + _GRASP_DEPTH * _Y
    arm.move(h - 0.08 * _Y, r_hand, _OPEN, steps=30, tol=0.02)
    arm.insert(grasp, _Y, r_hand, _OPEN, steps=14, tol=0.006)
    for _ in range(4):
        arm.step(arm.action(grasp, r_hand, _CLOSED, None))
    _follow(arm, "microdoorroot", 22, hinge, arm.ee()[0] - hinge, -0.85 - 0.05 * dep - float(arm.d.qpos[22]), r_hand,
            -0.8, _CLOSED, lead=0.15, steps=30)
    arm.grip(3, _OPEN)
    _back_off(arm, 0.08, _OPEN)


def kettle(arm: _Arm) -> None:
    """Open fingers, hand pitched 0.8 rad down and yawed -0.15 rad, push the kettle body from behind along +y onto
    the top-left burner.

    The two open pads touch the back face 11 cm apart, a pusher that holds the kettle's yaw (a single contact
    point, closed fingers, let it yaw by +-0.4 rad from seed to seed); the pitch keeps the arm inside its joint
    limits low and far out, where the initial orientation runs joint 7 into its limit. On the stock scene
    (`SceneTuning`) the push runs higher (fingertips off the stove top) and steers on the kettle's yaw.
    """
    k = _k("kettle")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    pos = arm.d.qpos[23:26].copy()
    goal = np.asarray(KR.ELEMENT_GOALS["kettle"][:3])
    r = _rot(_Z, arm.tune.kettle_yaw + 2.0 * o[1]) @ _rot(_X, -0.8) @ arm.r_home
    z = pos[2] + 0.04 + o[2] + arm.tune.kettle_dz
    back = np.array([pos[0] + o[0], pos[1] - 0.172, z])
    end = np.array([goal[0] + o[0], goal[1] - 0.152 + 0.01 * dep, z])
    arm.move(back + np.array([0.0, -0.06, 0.05]), r, _OPEN, steps=30, tol=0.03)
    arm.move(back, r, _OPEN, steps=14, tol=0.01)
    t = arm.tune
    if t.kettle_steer == 0.0:
        arm.move(end, r, _OPEN, steps=25, tol=0.01, v_max=0.55)
    else:
        # Closed loop on the kettle's yaw: pushing left of its centre turns it clockwise, right of it anticlockwise.
        psi_goal = _yaw(np.asarray(KR.ELEMENT_GOALS["kettle"][3:]))
        for _ in range(25):
            shift = np.clip(t.kettle_steer * (_yaw(arm.d.qpos[26:30]) - psi_goal), -t.kettle_steer_max,
                            t.kettle_steer_max)
            target = end + shift * _X
            arm.step(arm.action(target, r, _OPEN, 0.55))
            if np.linalg.norm(arm.ee()[0] - target) < 0.01:
                break
    p, r = arm.ee()
    arm.move(p + np.array([0.0, -0.08, 0.05]), r, _OPEN, steps=6, tol=0.03)


_KNOB_LEAD = 0.6        # hand ahead of the knob (rad) ...
_KNOB_LEAD_MIN = 0.3    # ... tapering to this near the target (4 x the remaining angle)


def _knob(arm: _Arm, body: str, qadr: int, name: str, target: float, depth: float) -> None:
    """Grasp-twist: open fingers slide over the knob's bar on its axis, close, and the hand turns about the knob
    axis, closed loop on the knob angle (`_KNOB_LEAD` ahead of it, less near `target`); release, withdraw.

    The bar is 2.8 cm wide, 9.6 cm tall and 3.6 cm deep (front face y 0.622): the site stops at `depth`, so the
    fingertips cover the bar while the hand's collision box (3.2 cm behind the site, 21 cm wide) stays in front of
    the bar and of the light-switch lever's tip (y 0.577), which it brushed at the bottom knob (depth 0.615) and
    then dragged the arm off course for the next element.
    """
    k = _k(name)
    o, dep = arm.style.offset[k], arm.style.depth[k]
    axis = arm.d.xaxis[arm.m.body_jntadr[arm.m.body(body).id]].copy()
    c = arm.joint_anchor(body)
    c[1] = depth + 0.5 * o[1]
    r = arm.r_home
    # The style offsets move only the approach: the twist must turn the hand about the knob's own axis, or the pads
    # lever the bar sideways and one finger is forced open.
    arm.move(c + np.array([o[0], -0.08, o[2]]), r, _OPEN, steps=30, tol=0.02)
    arm.insert(c, _Y, r, _OPEN, steps=14, tol=0.006)
    for _ in range(3):
        arm.step(arm.action(c, r, _CLOSED, None))
    target = target - 0.05 * dep
    for _ in range(arm.tune.knob_steps):
        th = float(arm.d.qpos[qadr])
        if th <= target:
            break
        lead = float(np.clip(4.0 * (th - target), _KNOB_LEAD_MIN, _KNOB_LEAD))
        arm.step(arm.action(c, _rot(axis, th - lead) @ r, _CLOSED, None))
    arm.grip(3, _OPEN)
    _back_off(arm, 0.08, _OPEN)


def bottom_burner(arm: _Arm) -> None:
    _knob(arm, "knob 2", 11, "bottom burner", target=-0.9, depth=0.60)


def top_burner(arm: _Arm) -> None:
    # Fingertips stop 1 cm short of the hinge door's lower edge above (y 0.665), which a turned hand brushed.
    _knob(arm, "knob 4", 15, "top burner", target=-0.95, depth=0.605)


def light_switch(arm: _Arm) -> None:
    """Fingers turned vertical sweep the light-switch lever's tip from its right side towards -x.

    The pads must straddle the lever's axis height: pressing the capsule below or above its equator tilts the
    contact normal and the pads slide under or over the lever instead of turning it. Vertical fingers make the pads
    7 cm tall (4 cm with the initial roll), which keeps the sweep working for a hand arriving off by a few cm; the
    fingertips stop short of the knob bars' front face (y 0.622), so turned knobs are never touched. On the stock
    scene the hand keeps its initial roll instead (`SceneTuning.light_roll`: the lever wedged between the vertical
    capsule-stack fingers).
    """
    k = _k("light switch")
    o = arm.style.offset[k]
    s = arm.site_pos("light_site")
    y, z = 0.565 + 0.5 * o[1], s[2] + 0.4 * o[2] + arm.tune.light_dz
    r = _rot(arm.r_home[:, 2], arm.tune.light_roll) @ arm.r_home
    start = np.array([s[0] + 0.075, y, z])
    arm.move(start + np.array([0.01, -0.10, 0.0]), r, _CLOSED, steps=30, tol=0.03)
    arm.insert(start, _Y, r, _CLOSED, steps=14, tol=0.006)
    arm.move(np.array([s[0] - 0.13, y, z]), r, _CLOSED, steps=14, tol=0.015, v_max=0.5)
    p, r = arm.ee()
    arm.move(p - 0.08 * _Y, r, _CLOSED, steps=6, tol=0.03)


_SLIDE_YAW = 0.4


def slide_cabinet(arm: _Arm) -> None:
    """Fingers turned vertical push the slide door's handle from its left side towards +x.

    Vertical fingers keep the hand 6 cm wide in x (20 cm with the initial roll), so it fits beside the handle.
    An opened hinge door stands 2-6 cm left of the handle with its own handle 20 cm in front of it, and the hand
    (21 cm long) does not fit between the two handles: then the hand is yawed `_SLIDE_YAW` towards -x and comes
    in from the front right along its pointing axis, which swings the wrist clear of the hinge door's handle.
    (Dragging the slide door by pad friction on its face instead moved it only 2-3 cm.)"""
    k = _k("slide cabinet")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    h = arm.site_pos("slide_site")
    r = _rot(arm.r_home[:, 2], -np.pi / 2) @ arm.r_home
    if arm.d.qpos[21] > 0.3:
        r = _rot(_Z, _SLIDE_YAW) @ r
        p0 = np.array([h[0] - 0.054, h[1] + 0.5 * o[1], h[2] + o[2]])
        arm.move(p0 - 0.3 * r[:, 2], r, _CLOSED, steps=30, tol=0.03, rtol=0.3)
        arm.insert(p0, r[:, 2], r, _CLOSED, steps=20, tol=0.008)
    else:
        p0 = np.array([h[0] - 0.064, 0.575 + 0.5 * o[1], h[2] + o[2]])
        arm.move(p0 - 0.12 * _Y, r, _CLOSED, steps=30, tol=0.03, rtol=0.3)
        arm.insert(p0, _Y, r, _CLOSED, steps=14, tol=0.008)
    arm.move(np.array([h[0] + 0.25 + 0.04 * dep, p0[1], p0[2]]), r, _CLOSED, steps=20, tol=0.02, v_max=0.6)
    p, r = arm.ee()
    arm.move(p - 0.08 * _Y, r, _CLOSED, steps=6, tol=0.03)


_HINGE_END = 1.29   # goal 1.45, done above 1.15; wider leaves the slide handle no room (slide_cabinet)


def hinge_cabinet(arm: _Arm) -> None:
    """Grasp the right hinge door's handle bar, pull it along the door's arc to about 1.3 rad, release, back off
    along -y (sliding the open fingers off the bar; backing off sideways dragged the door shut again)."""
    k = _k("hinge cabinet")
    o, dep = arm.style.offset[k], arm.style.depth[k]
    hinge = arm.joint_anchor("hingerightdoor")
    r = arm.r_home
    h = arm.site_pos("hinge_site2") + np.array([0.0, 0.0, o[2]])
    grasp = h + _GRASP_DEPTH * _Y
    arm.move(grasp + np.array([o[0], -0.12, 0.0]), r, _OPEN, steps=30, tol=0.03)
    arm.insert(grasp, _Y, r, _OPEN, steps=16, tol=0.008)
    for _ in range(3):
        arm.step(arm.action(grasp, r, _CLOSED, None))
    _follow(arm, "hingerightdoor", 21, hinge, grasp - hinge, _HINGE_END + 0.03 * dep - float(arm.d.qpos[21]), r,
            0.0, _CLOSED, lead=0.3, steps=40)
    arm.grip(3, _OPEN)
    _back_off(arm, 0.14, _OPEN, steps=8)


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
                 robot_noise_ratio: float = 0.01, object_noise_ratio: float = 0.0005, sim=None,
                 tuning: SceneTuning = SceneTuning()) -> Demo:
    """Perform the sequence's primitives one after another in C MuJoCo from the reference initial state.

    Args:
      model: the env's physics model (KitchenEnv.mj_model or kitchen_model.build_model()).
      sequence: element names, performed in order.
      seed: seeds the demo's style, action noise and observation noise.
      max_steps: step budget; the demo stops when it is used up.
      sim: what the controller drives; None is a fresh `CKitchen(model, ...)` with the given noise. Anything with
        CKitchen's `model`, `data` (kept current), `reset() -> obs` and `step(action) -> obs` works: the
        `scripted_mjx.MJXWorld` of a KitchenEnv batch, for play generated in the training physics.
      tuning: the primitives' scene-dependent clearances: `SCENE_TUNINGS["edited"]` (the default) for the edited
        model, `SCENE_TUNINGS["stock"]` for the stock one (`kitchen_model.load_stock_model()`).
    Returns:
      a Demo (states [T, 30], actions [T, 9], T <= max_steps).
    """
    rng = np.random.default_rng(seed)
    noise_seed = int(rng.integers(2 ** 31))  # drawn either way, so a demo's style does not depend on `sim`
    if sim is None:
        sim = CKitchen(model, robot_noise_ratio, object_noise_ratio, seed=noise_seed)
    obs = sim.reset()
    style = _draw_style(rng)
    arm = _Arm(sim, style, rng, config, max_steps, obs, tuning)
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


