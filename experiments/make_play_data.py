"""Generate scripted kitchen play data: `python -m experiments.make_play_data --num 400 --seed 0 --out PATH`.

Demos are spread evenly over the 23 sequences and kept only when the C MuJoCo replay gate passes; `--scene stock`
makes them on FrankaKitchen-v1's unedited model and physics (gated there too) instead of the package's edited one;
`--verify-mjx` adds the MJX replay gate (cheap on a GPU, slow on a CPU): only demos that also complete in
KitchenEnv are kept, with the states KitchenEnv observed. `--from-data PATH` gates an existing file instead of
generating (e.g. C-gated data made on a CPU, then gated on the GPU; any dataset `--data.dataset` reads).
Prints the kept fraction, per-sequence counts and the time taken, and writes one .npz file (rpl_jax.play_data
format), or with `--format minari` a Minari dataset (`rpl_jax.play_data.save_minari`: FrankaKitchen-v1's observation
dict, the actions, one episode per demo; `--out` is then its id, written under $MINARI_DATASETS_PATH, by default
~/.minari/datasets, and read back with `--data.dataset minari:ID` or `minari.load_dataset(ID)`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import tyro

from experiments import datasets  # sets XLA_FLAGS before a backend starts
from rpl_jax import play_data, scripted
from rpl_jax.play_generation import gate_in_mjx, generate


@dataclasses.dataclass(frozen=True)
class Config:
    """make_play_data options.

    Attributes:
      num: demo slots (spread evenly over the 23 sequences).
      seed: generator seed.
      out: where the data goes: with --format npz a file path (empty: play_data.npz); with --format minari a Minari
        dataset id (namespace/)name-vN, "minari:" in front optional (empty: rpl_jax/kitchen-play-v0), written under
        $MINARI_DATASETS_PATH (default ~/.minari/datasets) and never over an existing one.
      format: "npz" (rpl_jax.play_data's file) or "minari" (a Minari dataset; needs the minari package).
      max_tries: attempts per slot before it is dropped.
      verify_mjx: also replay the kept demos in KitchenEnv (MJX) and keep only those that pass.
      from_data: skip generation and start from this dataset (anything --data.dataset reads: a play-data .npz, a
        D4RL .hdf5, minari:ID; with verify_mjx: gate it in MJX), e.g. to convert a .npz to --format minari.
      physics: "c" runs the controller on C MuJoCo (gated by an open-loop C replay); "mjx" runs it closed loop on
        KitchenEnv worlds in lockstep (`rpl_jax.scripted_mjx`; meant for a GPU), keeping demos that complete in
        MJX. With --verify-mjx either is then replayed open loop in KitchenEnv with fresh observation noise.
      scene: with physics "c", the model the controller and the C gate run on: "edited" (the package's edited
        physics, 0.008 s x 10) or "stock" (FrankaKitchen-v1's unedited model, 0.002 s x 40, NEWTON 100/50, every
        collision; ~10x slower), whose demos replay in FrankaKitchen-v1 itself (results/play_stock).
      workers: with physics "c", processes making the demos (0: one per core); each slot is seeded by (seed, slot,
        attempt), so the data do not depend on it.
    """

    num: int = 400
    seed: int = 0
    out: str = ""
    format: str = "npz"
    max_tries: int = 3
    verify_mjx: bool = False
    from_data: str | None = None
    physics: str = "c"
    scene: str = "edited"
    workers: int = 1


PHYSICS = ("c", "mjx")
FORMATS = ("npz", "minari")


def check_out(out: str, fmt: str) -> str:
    """The --out of a format, checked before any generation: an .npz path whose folder can be made, or a Minari
    dataset id that is well formed and not taken (with the minari package importable). Returns the path or id
    (the default one for an empty `out`); a problem is one SystemExit line."""
    if fmt == "minari":
        dataset_id = (out or play_data.MINARI_ID).removeprefix(play_data.MINARI_PREFIX)
        if not play_data.is_minari_id(dataset_id):
            raise SystemExit(f"--out {out}: not a Minari dataset id; with --format minari --out is an id "
                             f"(namespace/)name-vN such as {play_data.MINARI_ID}")
        try:
            import minari  # noqa: F401
        except ImportError:
            raise SystemExit("--format minari needs the minari package (pip install 'rpl_jax[minari]')") from None
        where = play_data.minari_root() / dataset_id
        if where.exists():
            raise SystemExit(f"--out {dataset_id}: a Minari dataset {where} already exists (they are not "
                             "overwritten); choose another id or version, or remove it with `minari delete ID`")
        return dataset_id
    out = out or "play_data.npz"
    if out.startswith(play_data.MINARI_PREFIX):
        raise SystemExit(f"--out {out} names a Minari dataset; add --format minari (or give an .npz path)")
    path = Path(out)
    if path.is_dir():
        raise SystemExit(f"--out {out} is a folder; give a file path such as {path / 'play_data.npz'}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SystemExit(f"--out {out}: cannot create its folder ({err})") from None
    return out


def main(cfg: Config) -> dict:
    if cfg.physics not in PHYSICS:
        raise SystemExit(f"--physics must be one of {list(PHYSICS)}, got {cfg.physics!r}")
    if cfg.scene not in scripted.SCENES:
        raise SystemExit(f"--scene must be one of {list(scripted.SCENES)}, got {cfg.scene!r}")
    if cfg.scene != "edited" and (cfg.physics != "c" or cfg.from_data is not None):
        raise SystemExit("--scene applies to C MuJoCo generation only (--physics c, no --from-data)")
    if cfg.workers < 0:
        raise SystemExit(f"--workers must be >= 0 (0: one per core), got {cfg.workers}")
    if cfg.format not in FORMATS:
        raise SystemExit(f"--format must be one of {list(FORMATS)}, got {cfg.format!r}")
    # Check where the data goes before minutes of generation, not after.
    out = check_out(cfg.out, cfg.format)
    if cfg.from_data is not None:
        try:
            data = datasets.read_dataset(cfg.from_data)
        except (ValueError, FileNotFoundError) as err:
            raise SystemExit(f"--from-data {err}" if str(err).startswith("dataset ") else f"--from-data: {err}") \
                from None
        report = {"from_data": cfg.from_data, "generated": data.num, "kept": data.num, "kept_fraction": 1.0,
                  "seconds": 0.0}
        if cfg.verify_mjx:
            data, report = gate_in_mjx(datasets.mjx_play().replay, data, cfg.seed, report)
    else:
        data, report = generate(cfg.num, cfg.seed, cfg.physics, cfg.verify_mjx, cfg.max_tries, log=print,
                                scene=cfg.scene, workers=cfg.workers or os.cpu_count() or 1,
                                mjx=datasets.mjx_play() if cfg.physics == "mjx" or cfg.verify_mjx else None)
    if cfg.format == "minari":
        try:
            where = play_data.save_minari(out, data)
        except ValueError as err:  # the id taken meanwhile
            raise SystemExit(f"--out: {err}") from None
        shown = f"Minari dataset {play_data.MINARI_PREFIX}{out} ({where})"
    else:
        play_data.save_play_data(out, data)
        shown = str(out)
    print(json.dumps(report, indent=1))
    line = (f"kept {report['kept']}/{report['generated']} ({100 * report['kept_fraction']:.1f} %) in the "
            f"{'MJX closed-loop run' if cfg.physics == 'mjx' else f'C gate ({cfg.scene} scene)'}, "
            f"{report['seconds']:.1f}s")
    if cfg.verify_mjx:
        line += (f"; {report['mjx_kept']}/{report['kept']} ({100 * report['mjx_kept_fraction']:.1f} %) in the MJX "
                 f"gate, {report['mjx_seconds']:.1f}s")
    print(f"{line}; wrote {data.num} demos to {shown}")
    return report


if __name__ == "__main__":
    main(tyro.cli(Config))
