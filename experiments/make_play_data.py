"""Generate scripted kitchen play data: `python -m experiments.make_play_data --num 400 --seed 0 --out PATH`.

Demos are spread evenly over the 23 sequences and kept only when the C MuJoCo replay gate passes;
`--verify-mjx` adds the MJX replay gate (cheap on a GPU, slow on a CPU). Prints the kept fraction, per-sequence
counts and the time taken, and writes one .npz file (rpl_jax.play_data format).
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import tyro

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
    """

    num: int = 400
    seed: int = 0
    out: str = "play_data.npz"
    max_tries: int = 3
    verify_mjx: bool = False


def main(cfg: Config) -> dict:
    data, report = scripted.generate_play_data(cfg.num, cfg.seed, max_tries=cfg.max_tries, log=print)
    if cfg.verify_mjx:
        from rpl_jax.env_mjx import KitchenEnv

        t0 = time.time()
        kept = scripted.verify_in_mjx(KitchenEnv(), data.states, data.actions, data.lengths, data.sequences)
        idx = np.flatnonzero(kept)
        report["mjx_kept"] = int(kept.sum())
        report["mjx_seconds"] = time.time() - t0
        data = play_data.PlayData(states=data.states[idx], actions=data.actions[idx], lengths=data.lengths[idx],
                                  sequences=tuple(data.sequences[i] for i in idx), generator=data.generator,
                                  seed=data.seed)
    play_data.save_play_data(cfg.out, data)
    print(json.dumps(report, indent=1))
    print(f"kept {report['kept']}/{report['generated']} generated ({100 * report['kept_fraction']:.1f} %), "
          f"{report['seconds']:.1f}s; wrote {data.num} demos to {cfg.out}")
    return report


if __name__ == "__main__":
    main(tyro.cli(Config))
