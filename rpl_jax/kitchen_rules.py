"""The kitchen task's rules, written once for every engine: its elements and goals, the judge, the control law.

FrankaKitchen-v1's task (gymnasium-robotics `KitchenEnv`, `FrankaRobot.step`), in order:

* elements and compound goals (paper Section 5): `ELEMENTS`, `SEQUENCES`, `EVAL_GOALS`, `parse_goal`, `Goal`,
  `make_goal`, `play_goal`, `stack_goals`;
* the judge and the distances it reads: `element_goal_distances` (`BONUS_THRESH`), `element_distances`,
  `target_state`, `element_index_mask`;
* the reward and metrics of a compound goal (`reward_and_metrics`), which every engine's rollouts are scored
  with, and the steps of an episode that count (`valid_mask`);
* the control law, observation noise, start perturbation and validity (`Rules`), as functions of arrays that take
  the array module (`numpy` for C MuJoCo, `jax.numpy` for MJX's engines), so that `env_mjx.KitchenEnv` (MJX, JAX
  or Warp engine), `kitchen_c.CKitchen` and `c_rollout.CWorlds` (C MuJoCo) differ only in how they advance the
  physics and where their random numbers come from.

Goals. A compound goal is an ordered tuple of four element names. Whether it is reached is judged, as
FrankaKitchen-v1 does, on the fixed element targets `ELEMENT_GOALS` (`element_goal_distances` < 0.3 for every goal
element). The goal *handed to a policy* is a full 30-D state (the paper's goals are states), and two choices exist:

- `make_goal(elements)`: the reference initial state with the goal elements' entries set to their target values
  (rather than D4RL's zeros: every non-goal entry then equals what an undisturbed scene shows).
- `play_goal(elements, states, lengths, sequences)`: the mean final state of the play demos that did that compound
  goal. Relay-relabelled goals are always states the play data reached, robot included, and a policy trained on them
  follows the second far better, and better than `play_goal`'s state with the goal entries overwritten by the exact
  targets (the demos end within 0.3 of the targets, not on them: microwave -0.85 for -0.75, hinge 1.29 for 1.45)
  (measured: BENCHMARKS.md, "Table 1", "Why Table 1 was 0 %"). The drivers use `play_goal` (`--data.goal-state play`,
  the default) and fall back to `make_goal` for a compound goal that no demo did.
"""

from __future__ import annotations

import chex
import jax.numpy as jnp
import numpy as np
from flax import struct

from rpl_jax import kitchen_model

# ---------------------------------------------------------------------------------------------------------
# Elements and compound goals


STATE_SIZE = 30
ACTION_SIZE = 9
BONUS_THRESH = 0.3

# FrankaKitchen-v1's init_qpos (kitchen_env.py; the same as adept's). Joint 2 starts just past its range limit.
INIT_QPOS = np.array([
    1.48388023e-01, -1.76848573e00, 1.84390296e00, -2.47685760e00, 2.60252026e-01, 7.12533105e-01,
    1.59515394e00, 4.79267505e-02, 3.71350919e-02, -2.66279850e-04, -5.18043486e-05, 3.12877220e-05,
    -4.51199853e-05, -3.90842156e-06, -4.22629655e-05, 6.28065475e-05, 4.04984708e-05, 4.62730939e-04,
    -2.26906415e-04, -4.65501369e-04, -6.44129196e-03, -1.77048263e-03, 1.08009684e-03, -2.69397440e-01,
    3.50383255e-01, 1.61944683e00, 1.00618764e00, 4.06395120e-03, -6.62095997e-03, -2.68278933e-04,
], dtype=np.float64)

ELEMENTS = ("bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave", "kettle")
# The metrics naming each element's completion ("element/<name>", `reward_and_metrics`), in ELEMENTS order.
ELEMENT_METRICS = tuple(f"element/{e.replace(' ', '_')}" for e in ELEMENTS)
ELEMENT_INDICES = {
    "bottom burner": (11, 12),
    "top burner": (15, 16),
    "light switch": (17, 18),
    "slide cabinet": (19,),
    "hinge cabinet": (20, 21),
    "microwave": (22,),
    "kettle": (23, 24, 25, 26, 27, 28, 29),
}
ELEMENT_GOALS = {
    "bottom burner": (-0.88, -0.01),
    "top burner": (-0.92, -0.01),
    "light switch": (-0.69, -0.05),
    "slide cabinet": (0.37,),
    "hinge cabinet": (0.0, 1.45),
    "microwave": (-0.75,),
    "kettle": (-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06),
}
ALIASES = {
    "bottomknob": "bottom burner", "bottom_burner": "bottom burner", "bottomburner": "bottom burner",
    "topknob": "top burner", "top_burner": "top burner", "topburner": "top burner",
    "light": "light switch", "switch": "light switch", "light_switch": "light switch", "lightswitch": "light switch",
    "slide": "slide cabinet", "slider": "slide cabinet", "slide_cabinet": "slide cabinet",
    "hinge": "hinge cabinet", "hinge_cabinet": "hinge cabinet",
    "microwave": "microwave", "kettle": "kettle",
}

# The 23 sequences of the human demos, in the human demo folders' numbering; 1-17 are the evaluation goals.
_S = {"k": "kettle", "b": "bottom burner", "t": "top burner", "l": "light switch", "s": "slide cabinet",
      "h": "hinge cabinet", "m": "microwave"}
SEQUENCES: tuple[tuple[str, ...], ...] = tuple(tuple(_S[c] for c in code) for code in (
    "kbhs", "kbls", "klhs", "ktbs", "ktls", "mbhs", "mbls", "mkbh", "mkbs", "mkhs", "mkls", "mkth", "mktl",
    "mtbh", "mtbs", "tbls", "mklh", "kblh", "ktbh", "ktbl", "mlhs", "mtbl", "mtlh"))
EVAL_GOALS = SEQUENCES[:17]
PAPER_GOAL_A = ("microwave", "kettle", "light switch", "slide cabinet")


def _valid_names() -> str:
    return ", ".join(sorted(set(ELEMENTS) | set(ALIASES)))


def parse_element(name: str) -> str:
    """One element name (full name or alias, case and '-'/'_'/' ' insensitive) -> the canonical name."""
    key = name.strip().lower().replace("-", " ")
    if key in ELEMENTS:
        return key
    alias = ALIASES.get(key.replace(" ", "_")) or ALIASES.get(key.replace(" ", ""))
    if alias is None:
        raise ValueError(f"unknown kitchen element {name!r}; valid names: {_valid_names()}")
    return alias


def target_state() -> np.ndarray:
    """[S] the reference initial state with every element at its `ELEMENT_GOALS` target (the success test's values).

    Built in NumPy (not from `make_goal`'s jnp arrays) so that it stays a host constant when called under jit.
    """
    state = np.array(INIT_QPOS, np.float32)
    for n in ELEMENTS:
        state[list(ELEMENT_INDICES[n])] = ELEMENT_GOALS[n]
    return state


def goal_slug(goal: tuple[str, ...]) -> str:
    """A compound goal as a file name: its element names joined by "-", spaces as "_"."""
    return "-".join(e.replace(" ", "_") for e in goal)


def parse_goal(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """'microwave,kettle,light,slider' (or a sequence of names) -> canonical element names, in order."""
    parts = [p for p in text.split(",")] if isinstance(text, str) else list(text)
    parts = [p for p in (s.strip() for s in parts) if p]
    if not parts:
        raise ValueError(f"empty goal; give comma-separated element names from: {_valid_names()}")
    names = tuple(parse_element(p) for p in parts)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"goal names an element twice ({', '.join(dup)}); valid names: {_valid_names()}")
    return names


@struct.dataclass
class Goal:
    """A compound goal as arrays, so it can be vmapped over.

    Attributes:
      state: [S] the goal state given to policies (not used by the kitchen's success test, which reads the fixed
        `ELEMENT_GOALS` of the goal's elements).
      elements: [7] float 0/1, which of ELEMENTS the goal contains (order of ELEMENTS).
    """

    state: jnp.ndarray
    elements: jnp.ndarray


def make_goal(elements: str | tuple[str, ...] | list[str]) -> Goal:
    """The 30-D goal state and element mask of a compound goal (names or the CLI's comma form)."""
    names = parse_goal(elements)
    state = INIT_QPOS.copy()
    mask = np.zeros(len(ELEMENTS), np.float32)
    for n in names:
        state[list(ELEMENT_INDICES[n])] = ELEMENT_GOALS[n]
        mask[ELEMENTS.index(n)] = 1.0
    return Goal(state=jnp.asarray(state, jnp.float32), elements=jnp.asarray(mask))


def play_goal(elements: str | tuple[str, ...] | list[str], states: np.ndarray, lengths: np.ndarray,
              sequences: tuple | list | None = None) -> Goal | None:
    """A compound goal whose policy-facing state is the mean final state of the play demos that did it.

    The demos used are those whose recorded sequence is the goal's, in order; without sequence labels (D4RL),
    or when none matches, those whose final state completes exactly the goal's elements and no other (any order).

    Args:
      elements: the compound goal (names or CLI form).
      states: [N, T, S] play states.
      lengths: [N] valid steps per demo.
      sequences: N tuples of element names (or () when unknown), or None.

    Returns:
      `Goal` (state: the mean final state [S]; elements as `make_goal`), or None when no demo qualifies.
    """
    names = parse_goal(elements)
    lengths = np.asarray(lengths)
    finals = np.asarray(states)[np.arange(len(lengths)), np.maximum(lengths - 1, 0)]
    pick = np.zeros(len(lengths), bool)
    if sequences is not None:
        pick = np.array([tuple(s) == names for s in sequences], bool) & (lengths > 0)
    if not pick.any():
        done = np.asarray(element_goal_distances(jnp.asarray(finals))) < BONUS_THRESH  # [N, 7]
        want = np.array([e in names for e in ELEMENTS])
        pick = (done == want[None]).all(axis=1) & (lengths > 0)
    if not pick.any():
        return None
    goal = make_goal(names)
    return goal.replace(state=jnp.asarray(finals[pick].mean(axis=0), jnp.float32))


def stack_goals(goals: list[Goal]) -> Goal:
    """[K] goals -> one Goal with a leading K axis."""
    return Goal(state=jnp.stack([g.state for g in goals]), elements=jnp.stack([g.elements for g in goals]))


def element_distances(state: jnp.ndarray, goal_state: jnp.ndarray) -> jnp.ndarray:
    """[..., S], [..., S] -> [..., 7] Euclidean distance of each element to its goal value."""
    chex.assert_equal_shape([state, goal_state])
    return jnp.stack(
        [jnp.linalg.norm(state[..., list(ELEMENT_INDICES[e])] - goal_state[..., list(ELEMENT_INDICES[e])], axis=-1)
         for e in ELEMENTS], axis=-1)


def element_goal_distances(state: jnp.ndarray) -> jnp.ndarray:
    """[..., S] -> [..., 7] distance of each element to its fixed ELEMENT_GOALS value (the reference's test)."""
    return jnp.stack(
        [jnp.linalg.norm(state[..., list(ELEMENT_INDICES[e])] - jnp.asarray(ELEMENT_GOALS[e], state.dtype), axis=-1)
         for e in ELEMENTS], axis=-1)


def element_index_mask() -> np.ndarray:
    """[7, S] float 0/1: which state entries belong to each element."""
    mask = np.zeros((len(ELEMENTS), STATE_SIZE), np.float32)
    for k, e in enumerate(ELEMENTS):
        mask[k, list(ELEMENT_INDICES[e])] = 1.0
    return mask


# ---------------------------------------------------------------------------------------------------------
# Reward and metrics of a compound goal, and the steps of an episode that count


def reward_and_metrics(qpos: jnp.ndarray, goal: Goal, reward: str, eps: float) -> tuple[jnp.ndarray, dict]:
    """Reward [] and metrics ("success", "step_completion", "element/<name>", each []) of true qpos [nq] for one
    goal: what every engine's rollouts are scored with (`env_mjx.KitchenEnv.step`, `c_rollout.scorer`).

    Completion is judged on the true qpos (as the reference's compute_reward does), not the noisy observation, and
    against the fixed element targets, as the reference does: goal.state is only the policy's input and may be any
    state (`play_goal`: a play demo's mean final state, whose elements are near, not on, them).

    Args:
      qpos: [nq] true joint positions (the first STATE_SIZE entries are read).
      goal: one `Goal` (state [S], elements [7]).
      reward: "sparse" (1 when every goal element is done), "elementwise" (the number done) or "euclidean" (minus
        the distance of the goal elements' entries to their targets).
      eps: an element is done within eps of its target.
    """
    done_fixed = element_goal_distances(qpos) < eps
    done_e = done_fixed.astype(jnp.float32)
    n_goal = jnp.maximum(goal.elements.sum(), 1.0)
    completed = (done_e * goal.elements).sum()
    success = (completed >= n_goal).astype(jnp.float32)
    if reward == "sparse":
        value = success
    elif reward == "elementwise":
        value = completed
    else:
        entry_mask = goal.elements @ jnp.asarray(element_index_mask())
        value = -jnp.sqrt((entry_mask * (qpos[:STATE_SIZE] - jnp.asarray(target_state())) ** 2).sum())
    metrics = {"success": success, "step_completion": completed}
    # Per-element completion, whatever the compound goal is.
    for k, name in enumerate(ELEMENT_METRICS):
        metrics[name] = done_fixed[k].astype(jnp.float32)
    return value.astype(jnp.float32), metrics


def valid_mask(dones: jnp.ndarray) -> jnp.ndarray:
    """[T, B] dones -> [T, B] 1 up to and including the first done: the steps of an episode that count. A done
    kitchen stays done (a diverged world is frozen at its last good state, an episode past its length is over), so
    rollouts that keep stepping it (no reset inside a scan) mask what follows."""
    before = jnp.cumsum(dones, axis=0) - dones
    return (before < 0.5).astype(jnp.float32)


# ---------------------------------------------------------------------------------------------------------
# Control law, observation noise, start, validity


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
