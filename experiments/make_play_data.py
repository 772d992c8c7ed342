"""Generate scripted kitchen play data: `python -m experiments.make_play_data --num 400 --seed 0 --out PATH`.

Demos are spread evenly over the 23 sequences and kept only when the C MuJoCo replay gate passes; `--scene stock`
makes them on FrankaKitchen-v1's unedited model and physics (gated there too) instead of the package's edited one;
`--verify-mjx` adds the MJX replay gate (cheap on a GPU, slow on a CPU): only demos that also complete in
KitchenEnv are kept, with the states KitchenEnv observed. `--from-data PATH` gates an existing file instead of
generating (e.g. C-gated data made on a CPU, then gated on the GPU). Prints the kept fraction, per-sequence counts
and the time taken, and writes one .npz file (rpl_jax.play_data format).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import tyro

from experiments import common  # noqa: F401 (sets XLA_FLAGS before a backend starts)
from rpl_jax import play_data, scripted


@dataclasses.dataclass(frozen=True)
class Config:
    """make_play_data options.

    Attributes:
      num: demo slots (spread evenly over the 23 sequences).
      seed: generator seed.
      out: output .npz path.
      max_tries: attempts per slot before it is dropped.
      verify_mjx: also replay the kept demos in KitchenEnv (MJX) and keep only those that pass.
      from_data: skip generation and start from this play-data file (with verify_mjx: gate it in MJX).
      physics: "c" runs the controller on C MuJoCo (gated by an open-loop C replay); "mjx" runs it closed loop on
        KitchenEnv worlds in lockstep (`rpl_jax.scripted_mjx`; meant for a GPU), keeping demos that complete in
        MJX. With --verify-mjx either is then replayed open loop in KitchenEnv with fresh observation noise.
      scene: with physics "c", the model the controller and the C gate run on: "edited" (the package's edited
        physics, 0.008 s x 10) or "stock" (FrankaKitchen-v1's unedited model, 0.002 s x 40, NEWTON 100/50, every
        collision; ~10x slower), whose demos replay in FrankaKitchen-v1 itself (results/play_stock).
    """

    num: int = 400
    seed: int = 0
    out: str = "play_data.npz"
    max_tries: int = 3
    verify_mjx: bool = False
    from_data: str | None = None
    physics: str = "c"
    scene: str = "edited"


PHYSICS = ("c", "mjx")


def _kitchen_env():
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
             log=None, scene: str = "edited") -> tuple[play_data.PlayData, dict]:
    """Scripted play made in C MuJoCo ("c", on the `scene` model) or closed loop in KitchenEnv ("mjx"), then
    optionally gated in KitchenEnv (`gate_in_mjx`). Returns (data, report); one KitchenEnv serves generation and
    gate."""
    env = _kitchen_env() if physics == "mjx" or verify_mjx else None
    if physics == "mjx":
        from rpl_jax import scripted_mjx

        fns = scripted_mjx.BatchFns(*map(jax.jit, scripted_mjx.batch_fns(env)))
        data, report = scripted_mjx.generate_play_data_mjx(env, fns, num, seed, max_tries=max_tries, log=log or print)
    else:
        data, report = scripted.generate_play_data(num, seed, max_tries=max_tries, log=log, scene=scene)
    if verify_mjx:
        data, report = gate_in_mjx(env, data, seed, report)
    return data, report


def main(cfg: Config) -> dict:
    if cfg.physics not in PHYSICS:
        raise SystemExit(f"--physics must be one of {list(PHYSICS)}, got {cfg.physics!r}")
    if cfg.scene not in scripted.SCENES:
        raise SystemExit(f"--scene must be one of {list(scripted.SCENES)}, got {cfg.scene!r}")
    if cfg.scene != "edited" and (cfg.physics != "c" or cfg.from_data is not None):
        raise SystemExit("--scene applies to C MuJoCo generation only (--physics c, no --from-data)")
    # Check where the file goes before minutes of generation, not after.
    out = Path(cfg.out)
    if out.is_dir():
        raise SystemExit(f"--out {cfg.out} is a folder; give a file path such as {out / 'play_data.npz'}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SystemExit(f"--out {cfg.out}: cannot create its folder ({err})") from None
    if cfg.from_data is not None:
        data = play_data.load_play_data(cfg.from_data)
        report = {"from_data": cfg.from_data, "generated": data.num, "kept": data.num, "kept_fraction": 1.0,
                  "seconds": 0.0}
        if cfg.verify_mjx:
            data, report = gate_in_mjx(_kitchen_env(), data, cfg.seed, report)
    else:
        data, report = generate(cfg.num, cfg.seed, cfg.physics, cfg.verify_mjx, cfg.max_tries, log=print,
                                scene=cfg.scene)
    play_data.save_play_data(cfg.out, data)
    print(json.dumps(report, indent=1))
    line = (f"kept {report['kept']}/{report['generated']} ({100 * report['kept_fraction']:.1f} %) in the "
            f"{'MJX closed-loop run' if cfg.physics == 'mjx' else f'C gate ({cfg.scene} scene)'}, "
            f"{report['seconds']:.1f}s")
    if cfg.verify_mjx:
        line += (f"; {report['mjx_kept']}/{report['kept']} ({100 * report['mjx_kept_fraction']:.1f} %) in the MJX "
                 f"gate, {report['mjx_seconds']:.1f}s")
    print(f"{line}; wrote {data.num} demos to {cfg.out}")
    return report


if __name__ == "__main__":
    main(tyro.cli(Config))
