"""Scripted play made and gated: the pipeline behind `experiments.make_play_data` and the drivers' play cache.

`generate` runs the scripted controller (`rpl_jax.scripted`) in C MuJoCo on the edited or the stock model, or closed
loop on KitchenEnv worlds in lockstep (`rpl_jax.scripted_mjx`), and optionally keeps only the demos whose actions,
replayed open loop in KitchenEnv with fresh observation noise, complete their sequence (`gate_in_mjx`).
"""

from __future__ import annotations

import time

import jax

from rpl_jax import play_data, scripted


def kitchen_env():
    from rpl_jax.env_mjx import KitchenEnv  # imported only when MJX is asked for

    return KitchenEnv()


def gate_in_mjx(env, data: play_data.PlayData, seed: int, report: dict) -> tuple[play_data.PlayData, dict]:
    """Keep the demos whose actions, replayed open loop in KitchenEnv with fresh observation noise (seed + 1),
    complete their sequence; add the gate's counts and time to `report`."""
    t0 = time.time()
    gated, kept = scripted.mjx_gated(jax.jit(scripted.mjx_replay(env)), data, seed=seed + 1)
    report["mjx_kept"] = int(kept.sum())
    report["mjx_kept_fraction"] = float(kept.mean())
    report["mjx_kept_per_sequence"] = {",".join(q): int(sum(k for k, s in zip(kept, data.sequences) if s == q))
                                       for q in sorted(set(data.sequences))}
    report["mjx_seconds"] = time.time() - t0
    return gated, report


def generate(num: int, seed: int, physics: str = "c", verify_mjx: bool = False, max_tries: int = 3,
             log=None, scene: str = "edited", workers: int = 1) -> tuple[play_data.PlayData, dict]:
    """Scripted play made in C MuJoCo ("c", on the `scene` model) or closed loop in KitchenEnv ("mjx"), then
    optionally gated in KitchenEnv (`gate_in_mjx`). Returns (data, report); one KitchenEnv serves generation and
    gate. workers: processes making C MuJoCo demos (`scripted.generate_play_data`; the data do not depend on it)."""
    env = kitchen_env() if physics == "mjx" or verify_mjx else None
    if physics == "mjx":
        from rpl_jax import scripted_mjx

        fns = scripted_mjx.BatchFns(*map(jax.jit, scripted_mjx.batch_fns(env)))
        data, report = scripted_mjx.generate_play_data_mjx(env, fns, num, seed, max_tries=max_tries, log=log or print)
    else:
        data, report = scripted.generate_play_data(num, seed, max_tries=max_tries, log=log, scene=scene,
                                                    workers=workers)
    if verify_mjx:
        data, report = gate_in_mjx(env, data, seed, report)
    return data, report
