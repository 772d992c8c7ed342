"""Scripted demos made on the edited or the stock model, replayed open loop in the stock kitchen.

Two modes (run from the repository root):
  python results/play_stock/measure.py --num 16 --seed 0 --gym [--out rows.json]
      slot i of seed s: sequence KR.SEQUENCES[i % 23], demo seed (s * 1_000_003 + i) * 3 (the first attempt of
      `generate_play_data`; no retry, no gate). Each demo is made closed loop on each scene (`--scenes`) with that
      scene's `SCENE_TUNINGS`, then its actions are replayed open loop in the stock model by C MuJoCo (`CKitchen`,
      fresh observation noise, seeded demo seed + 7, as `replay_c` does) and, with --gym, through
      gymnasium-robotics' FrankaKitchen-v1 itself (`kitchen_c.make_reference_env(0.01, 0.0005)`,
      reset(seed=demo seed + 7)).
  python results/play_stock/measure.py --data play.npz [--data other.npz] --gym --noise-seeds 1000,2000
      the demos of play-data files (e.g. `make_play_data --scene stock` output, i.e. the generator's gated demos)
      replayed the same way, once per noise seed (seed + demo index).
Prints one JSON row per demo and a summary: elements of each demo's sequence completed at the end of the replay
(of 4 per demo and replay) and demos whose four elements complete in order and stay completed (`completed_in_order`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax import kitchen_c, kitchen_model, play_data
from rpl_jax import scripted as S


def elements_done(qpos: np.ndarray, seq) -> int:
    done = S.element_done(qpos[-1])
    return int(sum(done[KR.ELEMENTS.index(e)] for e in seq))


def replay_rows(stock, gym, acts, seq, noise_seed) -> dict:
    sim = kitchen_c.CKitchen(stock, 0.01, 0.0005, seed=noise_seed)
    sim.reset()  # as replay_c
    q = sim.rollout(acts)
    row = {"stock_c_elements": elements_done(q, seq), "stock_c_kept": S.completed_in_order(S.element_done(q), seq)}
    if gym is not None:
        qg = kitchen_c.reference_rollout(gym, acts, seed=noise_seed)
        row["gym_elements"] = elements_done(qg, seq)
        row["gym_kept"] = S.completed_in_order(S.element_done(qg), seq)
    return row


def summarise(rows, key, gym) -> dict:
    s = {"replays": len(rows), "elements_total": 4 * len(rows),
         "stock_c_elements": sum(r["stock_c_elements"] for r in rows),
         "stock_c_kept": sum(r["stock_c_kept"] for r in rows)}
    if "closed_loop" in rows[0]:
        s["closed_loop_kept"] = sum(r["closed_loop"] for r in rows)
    if gym:
        s["gym_elements"] = sum(r["gym_elements"] for r in rows)
        s["gym_kept"] = sum(r["gym_kept"] for r in rows)
    for k in ("stock_c", "gym"):
        if f"{k}_elements" in s:
            s[f"{k}_elements_pct"] = round(100 * s[f"{k}_elements"] / s["elements_total"], 1)
            s[f"{k}_kept_pct"] = round(100 * s[f"{k}_kept"] / s["replays"], 1)
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="edited,stock")
    ap.add_argument("--data", action="append", default=[])
    ap.add_argument("--noise-seeds", default="1000")
    ap.add_argument("--gym", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    stock = kitchen_model.load_stock_model()
    gym = kitchen_c.make_reference_env(0.01, 0.0005) if args.gym else None
    rows, groups = [], []
    if args.data:
        for path in args.data:
            data = play_data.load_play_data(path)
            t0 = time.time()
            for base in (int(x) for x in args.noise_seeds.split(",")):
                for i in range(data.num):
                    seq = tuple(data.sequences[i])
                    acts = data.actions[i, :data.lengths[i]].astype(np.float64)
                    row = {"group": f"{path} ({data.generator})", "i": i, "seq": seq, "noise_seed": base + i,
                           "T": len(acts), **replay_rows(stock, gym, acts, seq, base + i)}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
            groups.append(f"{path} ({data.generator})")
            print(f"{path}: {time.time() - t0:.1f}s", flush=True)
    else:
        for scene in args.scenes.split(","):
            model = S.scene_model(scene)
            t0 = time.time()
            for i in range(args.num):
                seq = KR.SEQUENCES[i % len(KR.SEQUENCES)]
                seed = (args.seed * 1_000_003 + i) * 3
                demo = S.run_sequence(model, seq, seed, tuning=S.SCENE_TUNINGS[scene])
                row = {"group": f"made on {scene}", "i": i, "seq": seq, "seed": seed, "T": len(demo.actions),
                       "closed_loop": demo.success,
                       **replay_rows(stock, gym, demo.actions.astype(np.float64), seq, seed + 7)}
                rows.append(row)
                print(json.dumps(row), flush=True)
            groups.append(f"made on {scene}")
            print(f"{scene}: {time.time() - t0:.1f}s", flush=True)
    summary = {g: summarise([r for r in rows if r["group"] == g], g, gym is not None) for g in groups}
    print(json.dumps(summary, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "rows": rows, "summary": summary}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
