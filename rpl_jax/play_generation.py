"""Scripted play made and gated: the pipeline behind `experiments.make_play_data` and the drivers' play cache.

`generate_play_data` spreads demo slots over the 23 sequences, runs the scripted controller (`rpl_jax.scripted`)
in C MuJoCo on the edited or the stock model, and keeps a slot's first attempt that its C replay gate
(`scripted.replay_c`) passes, in this process or over worker processes. `verify_in_mjx` / `mjx_gated` are the
KitchenEnv gate: the demos' actions replayed open loop in MJX with fresh observation noise, vmapped over demos in
one jitted `lax.scan` (`mjx_replay`, jitted by the caller); a demo is kept when its four elements complete in order
and stay completed. `generate` puts them together (or generates closed loop on KitchenEnv worlds,
`rpl_jax.scripted_mjx`), and `gate_in_mjx` is the KitchenEnv gate with its report. Both take the KitchenEnv programs
jitted by the caller (`MJXPlay`); nothing here jits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import mujoco
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax import play_data, scripted


def mjx_replay(env):
    """The open-loop replay that `verify_in_mjx` runs, pure for the caller to jit (`jax.jit(mjx_replay(env))`).

    Returns:
      replay(keys [N], actions [N, T, A]) -> (qpos [N, T, nq] after each step, obs [N, T, S] the observation
      before each action), one KitchenEnv world per demo (reset from its key), vmapped over demos in a lax.scan.
    """
    import jax

    def rollout(key, acts):
        def body(state, a):
            obs = state.obs["state"]
            state = env.step(state, a)
            return state, (state.data.qpos, obs)
        _, out = jax.lax.scan(body, env.reset(key), acts)
        return out

    return jax.vmap(rollout)


def verify_in_mjx(replay, states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, sequences, seed: int = 0):
    """The MJX gate: replay each demo's actions in KitchenEnv, vmapped over demos in one jitted lax.scan.

    Args:
      replay: `jax.jit(mjx_replay(env))` of a KitchenEnv.
      states: [N, T, S] recorded states (only the shape is used; replay starts from env.reset).
      actions: [N, T, A]; steps past a demo's length are replayed as zero actions and ignored.
      lengths: [N] valid steps.
      sequences: N tuples of element names.
      seed: seeds the replays' reset keys (and so their observation noise).
    Returns:
      kept: [N] bool, the sequence completed in order within the demo's length and all four done at its end;
      mjx_states: [N, T, S] float32, the observation KitchenEnv gave before each replayed action (the states the
        demo has in the training physics; past a demo's length its last state repeats, as PlayData pads).
    """
    import jax
    import jax.numpy as jnp

    actions = np.asarray(actions, np.float32)
    n, t = actions.shape[:2]
    if np.asarray(states).shape[:2] != (n, t):
        raise ValueError(f"states {np.asarray(states).shape} and actions {actions.shape} disagree on [N, T]")
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    qpos, obs = replay(keys, jnp.asarray(actions))
    qpos, obs = np.asarray(qpos), np.array(obs, np.float32)  # a writable copy (padding below)
    kept = np.zeros(n, bool)
    for i in range(n):
        length = int(lengths[i])
        kept[i] = scripted.completed_in_order(scripted.element_done(qpos[i, :length]), tuple(sequences[i]))
        obs[i, length:] = obs[i, length - 1]
    return kept, obs


def mjx_gated(replay, data, seed: int = 0):
    """Keep the demos of `data` (a PlayData) that pass `verify_in_mjx` (replay: `jax.jit(mjx_replay(env))`), with
    their states as KitchenEnv saw them.

    Returns:
      (PlayData of the kept demos, generator tagged "+mjx-gate", [N] bool kept mask of the input demos).
    """
    from rpl_jax.play_data import PlayData

    kept, mjx_states = verify_in_mjx(replay, data.states, data.actions, data.lengths, data.sequences, seed=seed)
    idx = np.flatnonzero(kept)
    if idx.size == 0:
        raise RuntimeError(f"no demo of {data.num} passed the MJX gate")
    gated = PlayData(states=mjx_states[idx], actions=data.actions[idx], lengths=data.lengths[idx],
                     sequences=tuple(data.sequences[i] for i in idx), generator=data.generator + "+mjx-gate",
                     seed=data.seed)
    return gated, kept


class MJXPlay(NamedTuple):
    """A KitchenEnv and its programs for play, jitted by the caller (once per env: MJX programs compile slowly on a
    CPU): `fns` = `scripted_mjx.BatchFns(*map(jax.jit, scripted_mjx.batch_fns(env)))` (closed-loop generation,
    `generate(physics="mjx")`) and `replay` = `jax.jit(mjx_replay(env))` (the gate, `gate_in_mjx`). jax.jit
    compiles on first call, so wrapping both costs nothing where only one is used."""

    env: Any
    fns: Any
    replay: Callable


def _attempt_slot(model: mujoco.MjModel, tuning, i: int, seed: int, max_tries: int, max_steps: int):
    """(the first attempt of slot i that passes the controller and the C replay gate, or None; attempts made)."""
    seq = KR.SEQUENCES[i % len(KR.SEQUENCES)]
    for attempt in range(max_tries):
        demo_seed = (seed * 1_000_003 + i) * max_tries + attempt
        demo = scripted.run_sequence(model, seq, demo_seed, max_steps=max_steps, tuning=tuning)
        if demo.success and scripted.replay_c(model, demo.actions, seq, seed=demo_seed + 7):
            return demo, attempt + 1
    return None, max_tries


def _slots_in_worker(scene: str, slots: list[int], seed: int, max_tries: int, max_steps: int) -> list:
    """`_attempt_slot` of each of `slots` in a worker process, on the scene's model built there."""
    model = scripted.scene_model(scene)
    return [_attempt_slot(model, scripted.SCENE_TUNINGS[scene], i, seed, max_tries, max_steps) for i in slots]


def _slot_results(num: int, seed: int, model, scene: str, max_tries: int, max_steps: int, workers: int, log, t0):
    """[(demo or None, attempts)] of slots 0..num-1, in order: in this process, or over `workers` processes."""
    if workers <= 1:
        out = []
        for i in range(num):
            out.append(_attempt_slot(model, scripted.SCENE_TUNINGS[scene], i, seed, max_tries, max_steps))
            if log is not None and (i + 1) % 23 == 0:
                log(f"{i + 1}/{num} slots, {sum(d is not None for d, _ in out)} kept, {time.time() - t0:.1f}s")
        return out
    import concurrent.futures
    import multiprocessing

    size = max(1, -(-num // (4 * workers)))  # ~4 pieces per worker: the sequences differ in cost
    pieces = [list(range(a, min(a + size, num))) for a in range(0, num, size)]
    out = []
    # spawn: a fresh interpreter (MuJoCo and JAX are not fork-safe); OPENBLAS_CORETYPE is inherited with the env.
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        for part in pool.map(_slots_in_worker, *zip(*[(scene, p, seed, max_tries, max_steps) for p in pieces])):
            out.extend(part)
            if log is not None:
                log(f"{len(out)}/{num} slots, {sum(d is not None for d, _ in out)} kept, {time.time() - t0:.1f}s")
    return out


def generate_play_data(num: int, seed: int, model: mujoco.MjModel | None = None, max_tries: int = 3,
                       max_steps: int = scripted.MAX_STEPS, log=None, scene: str = "edited", workers: int = 1):
    """Scripted play spread evenly over the 23 sequences, kept only where the C MuJoCo replay gate passes.

    A demo that fails (the controller's own run or its replay) is retried with the next seed, up to max_tries
    attempts per slot; a slot without a passing attempt is dropped.

    scene: "edited" (the default: the package's edited physics, `kitchen_model.build_model()`) or "stock"
    (FrankaKitchen-v1's unedited model and physics, `kitchen_model.load_stock_model()`, several times slower per
    demo): picks the model where `model` is None, and the primitives' `scripted.SCENE_TUNINGS`. Demos made on the
    stock scene replay open loop in FrankaKitchen-v1 itself; the edited scene's complete fewer than half of their
    elements there
    (BENCHMARKS.md, "Play data made on the stock scene").

    workers: processes making the slots (each slot's attempts are seeded by (seed, slot, attempt), so the data do
    not depend on it); > 1 needs `model` None (each worker builds the scene's model).

    Returns:
      (PlayData with [N <= num, max_steps] arrays, report dict: generated, kept, kept_fraction, per_sequence
      kept counts, seconds).
    """
    from rpl_jax.play_data import make_play_data

    if scene not in scripted.SCENES:
        raise ValueError(f"scene must be one of {list(scripted.SCENES)}, got {scene!r}")
    if workers > 1 and model is not None:
        raise ValueError("workers > 1 builds the scene's model in each worker; pass model=None")
    model = scripted.scene_model(scene) if model is None and workers <= 1 else model
    t0 = time.time()
    states, actions, seqs = [], [], []
    generated = 0
    per_seq = {",".join(q): 0 for q in KR.SEQUENCES}
    for i, (demo, attempts) in enumerate(_slot_results(num, seed, model, scene, max_tries, max_steps, workers, log,
                                                        t0)):
        generated += attempts
        if demo is not None:
            seq = KR.SEQUENCES[i % len(KR.SEQUENCES)]
            states.append(demo.states)
            actions.append(demo.actions)
            seqs.append(seq)
            per_seq[",".join(seq)] += 1
    if not states:
        raise RuntimeError(f"no demo passed the gate in {generated} attempts")
    generator = scripted.GENERATOR_VERSION if scene == "edited" else f"{scripted.GENERATOR_VERSION}+{scene}"
    data = make_play_data(states, actions, seqs, generator, seed, horizon=max_steps)
    report = {"scene": scene, "generated": generated, "kept": len(states), "kept_fraction": len(states) / max(generated, 1),
              "per_sequence": per_seq, "seconds": time.time() - t0}
    return data, report


def kitchen_env():
    from rpl_jax.env_mjx import KitchenEnv  # imported only when MJX is asked for

    return KitchenEnv()


def gate_in_mjx(replay, data: play_data.PlayData, seed: int, report: dict) -> tuple[play_data.PlayData, dict]:
    """Keep the demos whose actions, replayed open loop in KitchenEnv with fresh observation noise (seed + 1),
    complete their sequence; add the gate's counts and time to `report`. replay: `jax.jit(mjx_replay(env))`
    (`MJXPlay.replay`)."""
    t0 = time.time()
    gated, kept = mjx_gated(replay, data, seed=seed + 1)
    report["mjx_kept"] = int(kept.sum())
    report["mjx_kept_fraction"] = float(kept.mean())
    report["mjx_kept_per_sequence"] = {",".join(q): int(sum(k for k, s in zip(kept, data.sequences) if s == q))
                                       for q in sorted(set(data.sequences))}
    report["mjx_seconds"] = time.time() - t0
    return gated, report


def generate(num: int, seed: int, physics: str = "c", verify_mjx: bool = False, max_tries: int = 3,
             log=None, scene: str = "edited", workers: int = 1,
             mjx: MJXPlay | None = None) -> tuple[play_data.PlayData, dict]:
    """Scripted play made in C MuJoCo ("c", on the `scene` model) or closed loop in KitchenEnv ("mjx"), then
    optionally gated in KitchenEnv (`gate_in_mjx`). Returns (data, report); one KitchenEnv serves generation and
    gate: `mjx`, its programs jitted by the caller (needed with physics "mjx" or verify_mjx). workers: processes
    making C MuJoCo demos (`generate_play_data`; the data do not depend on it)."""
    if (physics == "mjx" or verify_mjx) and mjx is None:
        raise ValueError("physics 'mjx' and verify_mjx need mjx: an MJXPlay of a KitchenEnv with its jitted programs")
    if physics == "mjx":
        from rpl_jax import scripted_mjx

        data, report = scripted_mjx.generate_play_data_mjx(mjx.env, mjx.fns, num, seed, max_tries=max_tries,
                                                           log=log or print)
    else:
        data, report = generate_play_data(num, seed, max_tries=max_tries, log=log, scene=scene,
                                                    workers=workers)
    if verify_mjx:
        data, report = gate_in_mjx(mjx.replay, data, seed, report)
    return data, report
