"""Where one MuJoCo Warp physics step of the kitchen spends its time, stage by stage, and what Warp's collision
settings change.

    python -m benchmarks.warp_profile --scene stock --worlds 100,1700 --play runs/play400_stock.npz --out p.json

MuJoCo Warp itself (the copy bundled in mujoco-mjx, `mujoco.mjx.third_party.mujoco_warp`), without JAX: the model
of `KitchenModelConfig(scene=..., timestep=..., iterations=..., ls_iterations=...)`, B worlds started from states
of the play demos (qpos at random times, at rest) with position targets taken from the same demo a second later,
so the arms move through the contacts the demos make. One `mjw.step` is captured as a CUDA graph (as MJX's
default graph mode does) and replayed; the time per step is the mean of `--steps` replays after `--warmup`
uncaptured steps. The stage split comes from MuJoCo Warp's own event tracer (`warp_util.EventTracer`: CUDA events
around each traced function, inside the graph), summed over the replays of one `--trace-steps` window.

Each `--variants` entry changes one setting with MuJoCo Warp's override notation (`io.override_model`); a row
also reports the contacts and constraint rows per world, the overflow bits, and how far its qpos went from the
first variant's after the same steps (broadphase settings change only which pairs reach the narrowphase, so they
leave the physics as it is; the CCD settings change the contacts themselves).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time

import mujoco
import numpy as np

from experiments.common import git_commit
from rpl_jax import kitchen_model
from rpl_jax import kitchen_rules as KR

# name -> MuJoCo Warp overrides ("field = value"). The first is the reference for the qpos drift column.
VARIANTS = {
    "default": [],
    "broadphase_sap_tile": ["opt.broadphase = sap_tile"],
    "broadphase_sap_segmented": ["opt.broadphase = sap_segmented"],
    "filter_plane_sphere_aabb_obb": ["opt.broadphase_filter = plane | sphere | aabb | obb"],
    "filter_plane_aabb": ["opt.broadphase_filter = plane | aabb"],
    "ccd_iterations_12": ["opt.ccd_iterations = 12"],
    "no_contacts": ["opt.disableflags = contact"],  # a floor: the step without collision or contact rows
    "exclude_untouchable_links": [],  # the model itself changed: MODEL_VARIANTS
}

# name -> KitchenModelConfig fields set, for variants that change the model itself rather than MuJoCo Warp's options.
MODEL_VARIANTS = {"exclude_untouchable_links": {"exclude_untouchable_links": True}}


def variant_model(config: kitchen_model.KitchenModelConfig, name: str) -> mujoco.MjModel:
    """The model a variant steps: `config`'s, with MODEL_VARIANTS[name]'s fields set if it has any."""
    return kitchen_model.build_model(dataclasses.replace(config, **MODEL_VARIANTS.get(name, {})))


def play_starts(path: str | None, worlds: int, seed: int, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """[B, nq] start qpos and [B, 9] position targets: demo states at random times and the same demo's robot qpos
    12 control steps (~1 s) later; without play data, the fixed start and smoothed random targets around it."""
    rng = np.random.default_rng(seed)
    if path is None:
        qpos = np.tile(np.asarray(KR.INIT_QPOS, np.float64), (worlds, 1))
        return qpos, qpos[:, :9] + rng.uniform(-0.3, 0.3, (worlds, 9))
    from rpl_jax.play_data import load_play_data

    data = load_play_data(path)
    states, lengths = np.asarray(data.states), np.asarray(data.lengths)
    demo = rng.integers(0, states.shape[0], worlds)
    t = (rng.random(worlds) * np.maximum(lengths[demo] - 13, 1)).astype(int)
    qpos = states[demo, t, :nq].astype(np.float64)
    target = states[demo, np.minimum(t + 12, lengths[demo] - 1), :9].astype(np.float64)
    return qpos, target


def _flatten(trace: dict, prefix: str = "", depth: int = 0, max_depth: int = 2) -> dict[str, float]:
    """EventTracer.trace() -> {"a/b": summed ms} to `max_depth` levels."""
    out = {}
    for name, (events, sub) in trace.items():
        key = f"{prefix}{name}"
        out[key] = out.get(key, 0.0) + float(sum(events))
        if depth + 1 < max_depth:
            for k, v in _flatten(sub, key + "/", depth + 1, max_depth).items():
                out[k] = out.get(k, 0.0) + v
    return out


def profile(mjm: mujoco.MjModel, overrides: list[str], worlds: int, qpos0: np.ndarray, target: np.ndarray,
            warmup: int, steps: int, trace_steps: int, contacts_per_world: int, rows_per_world: int,
            trace_depth: int) -> dict:
    import warp as wp

    import mujoco.mjx.third_party.mujoco_warp as mjw
    from mujoco.mjx.third_party.mujoco_warp._src import warp_util
    from mujoco.mjx.third_party.mujoco_warp._src.io import override_model

    m = mjw.put_model(mjm)
    if overrides:
        override_model(m, overrides)
    m.opt.warn_overflow = 0
    mjd = mujoco.MjData(mjm)
    d = mjw.put_data(mjm, mjd, nworld=worlds, naconmax=contacts_per_world * worlds, njmax=rows_per_world)
    wp.copy(d.qpos, wp.array(qpos0.astype(np.float32)))
    wp.copy(d.qvel, wp.zeros((worlds, mjm.nv), dtype=float))
    wp.copy(d.ctrl, wp.array(target.astype(np.float32)))
    t0 = time.perf_counter()
    for _ in range(warmup):  # builds/loads the kernels, settles the start
        mjw.step(m, d)
    wp.synchronize()
    warm_s = time.perf_counter() - t0
    cuda = wp.get_device().is_cuda
    if cuda:
        with wp.ScopedCapture() as capture:
            mjw.step(m, d)
        wp.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        wp.capture_launch(capture.graph) if cuda else mjw.step(m, d)
    wp.synchronize()
    ms = (time.perf_counter() - t0) / steps * 1e3
    nacon, nefc = int(d.nacon.numpy()[0]), d.nefc.numpy()
    qpos = d.qpos.numpy().copy()
    overflow = int(np.bitwise_or.reduce(d.overflow.numpy().ravel())) if hasattr(d, "overflow") else -1
    # the stage split: a second capture with CUDA events around each traced function (none on a CPU)
    stages: dict[str, float] = {}
    with warp_util.EventTracer(enabled=cuda) as tracer:
        if cuda:
            with wp.ScopedCapture() as traced:
                mjw.step(m, d)
        for _ in range(trace_steps if cuda else 0):
            wp.capture_launch(traced.graph)
            wp.synchronize()
            for k, v in _flatten(tracer.trace(), max_depth=trace_depth).items():
                stages[k] = stages.get(k, 0.0) + v / trace_steps
    return dict(worlds=worlds, ms_per_physics_step=ms, warmup_s=warm_s, contacts_per_world=nacon / worlds,
                rows_per_world_mean=float(nefc.mean()), rows_per_world_max=int(nefc.max()), overflow=overflow,
                broadphase=int(m.opt.broadphase), qpos=qpos, stages_ms=stages)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="stock", choices=list(kitchen_model.SCENES), help="kitchen model")
    p.add_argument("--timestep", type=float, default=0.008, help="physics step, s")
    p.add_argument("--iterations", type=int, default=8, help="NEWTON solver iterations")
    p.add_argument("--ls-iterations", type=int, default=16, help="NEWTON line-search iterations")
    p.add_argument("--worlds", default="100,1700", help="comma-separated batch sizes")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {list(VARIANTS)}")
    p.add_argument("--play", default=None, help="play data .npz for the start states (default: the fixed start)")
    p.add_argument("--warmup", type=int, default=50, help="uncaptured steps before the timing")
    p.add_argument("--steps", type=int, default=200, help="graph replays timed")
    p.add_argument("--trace-steps", type=int, default=20, help="replays in the traced window of the stage split")
    p.add_argument("--trace-depth", type=int, default=3, help="levels of the tracer's call tree reported")
    p.add_argument("--contacts-per-world", type=int, default=64, help="contact pool per world (x worlds in all)")
    p.add_argument("--rows-per-world", type=int, default=512, help="constraint rows per world (njmax)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start states drawn from the play data")
    p.add_argument("--out", default=None, help="JSON file, rewritten after every row")
    args = p.parse_args(argv)
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    worlds = [int(w) for w in args.worlds.split(",")]
    cfg = kitchen_model.KitchenModelConfig(scene=args.scene, timestep=args.timestep, iterations=args.iterations,
                                           ls_iterations=args.ls_iterations)
    mjm = kitchen_model.build_model(cfg)
    models = {name: variant_model(cfg, name) if name in MODEL_VARIANTS else mjm for name in variants}
    pairs = {name: len(kitchen_model.candidate_pairs(m)) for name, m in models.items()}
    import warp as wp

    wp.config.quiet = True
    report = dict(command=" ".join(["python -m benchmarks.warp_profile"] + (argv or sys.argv[1:])), commit=git_commit(),
                  date=time.strftime("%Y-%m-%d"), device=wp.get_device().name, host=platform.node(),
                  model=dict(scene=args.scene, timestep=args.timestep, iterations=args.iterations,
                             ls_iterations=args.ls_iterations, ngeom=mjm.ngeom,
                             candidate_pairs=len(kitchen_model.candidate_pairs(mjm))), rows=[])
    for b in worlds:
        qpos0, target = play_starts(args.play, b, args.seed, mjm.nq)
        ref_qpos = None
        for name in variants:
            try:
                row = profile(models[name], VARIANTS[name], b, qpos0, target, args.warmup, args.steps, args.trace_steps,
                              args.contacts_per_world, args.rows_per_world, args.trace_depth)
            except Exception as e:  # noqa: BLE001 -- a failing variant is a result; the others still run
                report["rows"].append(dict(variant=name, worlds=b, failed=f"{type(e).__name__}: {e}"[:300]))
                print(f"{name} B={b}: failed {e}", flush=True)
                continue
            qpos = row.pop("qpos")
            ref_qpos = qpos if ref_qpos is None else ref_qpos
            row["max_abs_qpos_vs_first"] = float(np.abs(qpos - ref_qpos).max())
            row["variant"] = name
            row["candidate_pairs"] = pairs[name]
            report["rows"].append(row)
            top = sorted(((v, k) for k, v in row["stages_ms"].items() if "/" not in k), reverse=True)[:6]
            print(f"{name} B={b}: {row['ms_per_physics_step']:.3f} ms/physics step, "
                  f"{row['contacts_per_world']:.1f} contacts, rows mean {row['rows_per_world_mean']:.0f} max "
                  f"{row['rows_per_world_max']}, drift {row['max_abs_qpos_vs_first']:.2e}; "
                  + ", ".join(f"{k} {v:.3f}" for v, k in top), flush=True)
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
