"""Scripted play generated in KitchenEnv itself: the `scripted` controller driving a batch of MJX worlds.

The controller (`scripted.run_sequence`) is host code written against C MuJoCo: it reads site poses, Jacobians and
bias forces from an MjData and hands one 9-D action per control step to `sim.step`. Open-loop replays of C-MuJoCo
demos fail in MJX for many of the chains, the knob twists most (BENCHMARKS.md, "Play data", "The KitchenEnv gate"),
because MJX's contacts differ from C MuJoCo's on the grasps. Here every demo's controller runs in its own host thread
against an `MJXWorld`, which looks like a `CKitchen` to the controller but whose physics is one world of a vmapped
KitchenEnv:

- `MJXWorld.step(action)` hands the action to the shared `LockstepBatch` and blocks;
- once every live demo has handed one in, the batch runs one jitted `vmap(env.step)` for all worlds
  (`BatchFns`, jitted by the caller) (the env's
  exact action mapping, substeps and observation noise), copies qpos/qvel/ctrl and the observations to the host;
- each world writes its state into its own MjData and runs `mj_forward`, so the controller reads the kinematics of
  the MJX state (kinematics are the same in both engines; only the contact dynamics differ), and continues.

A demo that finishes (or runs out of steps) leaves the batch; its world then holds still on zero actions. The
recorded states are the observations KitchenEnv produced, and the recorded actions are what it received, so the
demos are KitchenEnv trajectories, closed loop in the training physics. The GIL serialises the controllers, so
their host time (mj_forward and IK) grows with the number of worlds and adds to the batched MJX steps (measured:
BENCHMARKS.md, "Play data", "Play generated closed loop in KitchenEnv").
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax import scripted


class BatchFns(NamedTuple):
    """The batched env functions a `LockstepBatch` calls: reset(keys [N]) -> State [N], step(State [N],
    actions [N, A]) -> State [N]. `batch_fns(env)` gives them pure; the caller jits them."""

    reset: Callable
    step: Callable


def batch_fns(env) -> BatchFns:
    """vmap(env.reset), vmap(env.step), pure; jit them: `BatchFns(*map(jax.jit, batch_fns(env)))`."""
    return BatchFns(reset=jax.vmap(env.reset), step=jax.vmap(env.step))


class LockstepBatch:
    """`num_worlds` KitchenEnv worlds advanced together once every live world has submitted its action.

    Attributes (host copies of the batch after the last step): qpos [N, nq], qvel [N, nv], ctrl [N, nu],
    obs [N, S] (the env's noisy observation), steps (batched env steps taken).
    """

    def __init__(self, fns: BatchFns, num_worlds: int, key: jax.Array):
        self.num_worlds = num_worlds
        self._step = fns.step
        self.state = fns.reset(jax.random.split(key, num_worlds))
        self.actions = np.zeros((num_worlds, KR.ACTION_SIZE), np.float32)
        self.live = set(range(num_worlds))
        self.arrived: set[int] = set()
        self.generation = 0
        self.steps = 0
        self.step_seconds = 0.0
        self._cond = threading.Condition()
        self._pull()

    def _pull(self) -> None:
        d = self.state.data
        qpos, qvel, ctrl, obs = jax.device_get((d.qpos, d.qvel, d.ctrl, self.state.obs["state"]))
        self.qpos, self.qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
        self.ctrl, self.obs = np.asarray(ctrl, np.float64), np.asarray(obs, np.float64)

    def _advance(self) -> None:
        """One batched env step (called with the lock held, when every live world has arrived)."""
        t0 = time.perf_counter()
        self.state = self._step(self.state, jnp.asarray(self.actions))
        self._pull()
        self.step_seconds += time.perf_counter() - t0
        self.steps += 1
        self.arrived.clear()
        self.generation += 1
        self._cond.notify_all()

    def step(self, i: int, action: np.ndarray) -> None:
        """World i's action for this step; returns once the batch has stepped."""
        with self._cond:
            if i not in self.live:
                raise RuntimeError(f"world {i} has left the batch")
            self.actions[i] = action
            self.arrived.add(i)
            generation = self.generation
            if self.arrived >= self.live:
                self._advance()
            else:
                self._cond.wait_for(lambda: self.generation != generation)

    def leave(self, i: int) -> None:
        """World i is done: it no longer holds the others back and holds still on zero actions."""
        with self._cond:
            self.live.discard(i)
            self.arrived.discard(i)
            self.actions[i] = 0.0
            if self.live and self.arrived >= self.live:
                self._advance()


class MJXWorld:
    """World i of a LockstepBatch with CKitchen's interface (model, data, reset, step) for the controller."""

    def __init__(self, batch: LockstepBatch, i: int, model: mujoco.MjModel):
        self.batch, self.i = batch, i
        self.model = model
        self.data = mujoco.MjData(self.model)

    def _sync(self) -> np.ndarray:
        b, d = self.batch, self.data
        d.qpos[:], d.qvel[:], d.ctrl[:] = b.qpos[self.i], b.qvel[self.i], b.ctrl[self.i]
        mujoco.mj_forward(self.model, d)
        return b.obs[self.i].copy()

    def reset(self) -> np.ndarray:
        """The world's state after the batch's reset (the env's reset is the reference initial state)."""
        return self._sync()

    def step(self, action: np.ndarray) -> np.ndarray:
        self.batch.step(self.i, np.asarray(action, np.float32))
        return self._sync()


def run_batch(env, fns: BatchFns, jobs: list[tuple[tuple[str, ...], int]], key: jax.Array,
              max_steps: int = scripted.MAX_STEPS) -> tuple[list, dict]:
    """Run the controller for each (sequence, seed) job, one MJX world and one host thread per job.

    Args:
      env: the KitchenEnv (its mj_model is what the controllers read kinematics from).
      fns: its jitted `batch_fns`.

    Returns:
      (list of scripted.Demo (None where the controller raised), {"steps", "seconds", "step_seconds", "errors"}).
    """
    batch = LockstepBatch(fns, len(jobs), key)
    demos: list = [None] * len(jobs)
    errors: list[str] = []

    def work(i: int, seq: tuple[str, ...], seed: int) -> None:
        try:
            world = MJXWorld(batch, i, env.mj_model)
            demos[i] = scripted.run_sequence(env.mj_model, seq, seed, max_steps=max_steps, sim=world)
        except Exception as e:  # noqa: BLE001 (reported; one demo's failure must not hang the batch)
            errors.append(f"{seq} seed {seed}: {type(e).__name__}: {e}")
        finally:
            batch.leave(i)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=work, args=(i, seq, seed), daemon=True) for i, (seq, seed) in enumerate(jobs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return demos, {"steps": batch.steps, "seconds": time.perf_counter() - t0, "step_seconds": batch.step_seconds,
                   "errors": errors}


def generate_play_data_mjx(env, fns: BatchFns, num: int, seed: int, max_tries: int = 3,
                           max_steps: int = scripted.MAX_STEPS, log=None):
    """Scripted play spread over the 23 sequences, generated closed loop in KitchenEnv (MJX); `fns` are env's
    jitted `batch_fns`.

    Each wave runs every open slot as one batch; a slot whose demo fails (elements not completed in order within
    max_steps, in MJX) is retried in the next wave with the next seed, up to max_tries waves. Seeds follow
    `play_generation.generate_play_data`'s, so slot i attempt k draws the same style in both generators.

    Returns:
      (PlayData of the successful demos, with KitchenEnv's observations as states; report dict: generated,
      kept, kept_fraction, per_sequence, seconds, waves).
    """
    from rpl_jax.play_data import make_play_data

    t0 = time.time()
    slots = {i: KR.SEQUENCES[i % len(KR.SEQUENCES)] for i in range(num)}
    kept: dict[int, scripted.Demo] = {}
    generated, waves = 0, []
    for attempt in range(max_tries):
        open_slots = [i for i in slots if i not in kept]
        if not open_slots:
            break
        jobs = [(slots[i], (seed * 1_000_003 + i) * max_tries + attempt) for i in open_slots]
        demos, info = run_batch(env, fns, jobs, jax.random.fold_in(jax.random.PRNGKey(seed), attempt), max_steps)
        generated += len(jobs)
        for i, demo in zip(open_slots, demos):
            if demo is not None and demo.success:
                kept[i] = demo
        waves.append({"worlds": len(jobs), "kept": sum(d is not None and d.success for d in demos), **info})
        if log is not None:
            log(f"wave {attempt}: {waves[-1]['kept']}/{len(jobs)} completed in MJX, {info['steps']} batched steps, "
                f"{info['seconds']:.1f}s ({info['step_seconds']:.1f}s in MJX steps)")
    if not kept:
        raise RuntimeError(f"no demo completed its sequence in MJX in {generated} attempts")
    order = sorted(kept)
    per_seq = {",".join(q): 0 for q in KR.SEQUENCES}
    for i in order:
        per_seq[",".join(slots[i])] += 1
    data = make_play_data([kept[i].states for i in order], [kept[i].actions for i in order],
                          [slots[i] for i in order], scripted.GENERATOR_VERSION + "+mjx", seed, horizon=max_steps)
    report = {"generated": generated, "kept": len(order), "kept_fraction": len(order) / max(generated, 1),
              "per_sequence": per_seq, "seconds": time.time() - t0, "waves": waves}
    return data, report
