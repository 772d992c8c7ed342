"""Scripted play under the training physics: replay C-MuJoCo-gated demos open loop in KitchenEnv (MJX).

    python -m benchmarks.play_mjx_gate --num 23 --out play_mjx_gate.json
    python -m benchmarks.play_mjx_gate --engine warp --scene stock --timestep 0.002 --iterations 100 --ls-iterations 50

The replay model is `--scene` / `--engine` / `--timestep` / `--iterations` / `--ls-iterations`; the same demos are
also replayed in C MuJoCo on that model and on FrankaKitchen-v1's stock model at its own physics (the reference),
so one row says how many elements each physics completes from the same actions.

Generates `--num` demos (spread over the 23 sequences) with `play_generation.generate_play_data` (C MuJoCo gate), replays
each demo's recorded actions in KitchenEnv from env.reset (vmapped over demos, one jitted lax.scan), and reports the
fraction that still completes its four elements in order, and per element how often the element a demo manipulates
is done at the end in MJX. On a CPU this is slow (MJX ~0.1-1 s per batched env step): keep --num small.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax import kitchen_c, kitchen_model, play_generation, scripted
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv


def _score(qpos: np.ndarray, data) -> dict:
    """[N, T, nq] replayed qpos -> demos kept (four elements in order) and elements done at the end."""
    kept, done_n, total = 0, 0, 0
    for i in range(data.num):
        n = int(data.lengths[i])
        done = scripted.element_done(qpos[i, :n])
        kept += int(scripted.completed_in_order(done, tuple(data.sequences[i])))
        for e in data.sequences[i]:
            done_n += int(done[-1, KR.ELEMENTS.index(e)])
            total += 1
    return {"kept": kept, "demos": data.num, "elements_done": done_n, "elements": total,
            "element_fraction": done_n / max(total, 1)}


def _replay_c(model, data) -> np.ndarray:
    out = np.zeros((data.num, data.actions.shape[1], model.nq))
    for i in range(data.num):
        sim = kitchen_c.CKitchen(model, robot_noise_ratio=0.01, object_noise_ratio=0.0005, seed=i)
        out[i] = sim.rollout(np.asarray(data.actions[i]))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=23, help="demos generated (spread over the 23 sequences)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demos and of the replays' resets")
    p.add_argument("--engine", default="auto", choices=["auto", "jax", "warp"], help="MJX engine of the replay")
    p.add_argument("--scene", default="edited", choices=["edited", "stock"], help="kitchen model of the replay")
    p.add_argument("--timestep", type=float, default=0.008, help="physics step, s (the control period stays 0.08 s)")
    p.add_argument("--iterations", type=int, default=4, help="NEWTON solver iterations")
    p.add_argument("--ls-iterations", type=int, default=8, help="NEWTON line-search iterations")
    p.add_argument("--no-c", action="store_true", help="skip the C MuJoCo replays")
    p.add_argument("--out", default="play_mjx_gate.json", help="the report JSON")
    args = p.parse_args()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)  # before the run, not after it
    data, report = play_generation.generate_play_data(args.num, args.seed, max_tries=3)
    model_cfg = kitchen_model.KitchenModelConfig(scene=args.scene, engine=args.engine, timestep=args.timestep,
                                                 iterations=args.iterations, ls_iterations=args.ls_iterations,
                                                 max_worlds=max(data.num, 1))
    env = KitchenEnv(KitchenConfig(model=model_cfg))

    def rollout(key, acts):
        def body(state, a):
            state = env.step(state, a)
            return state, state.data.qpos

        return jax.lax.scan(body, env.reset(key), acts)[1]

    t0 = time.time()
    keys = jax.random.split(jax.random.PRNGKey(args.seed), data.num)
    qpos = np.asarray(jax.jit(jax.vmap(rollout))(keys, jnp.asarray(data.actions)))
    seconds = time.time() - t0
    kept, element_ok = [], {e: [0, 0] for e in KR.ELEMENTS}
    for i in range(data.num):
        n = int(data.lengths[i])
        done = scripted.element_done(qpos[i, :n])
        kept.append(scripted.completed_in_order(done, tuple(data.sequences[i])))
        for e in data.sequences[i]:
            element_ok[e][0] += int(done[-1, KR.ELEMENTS.index(e)])
            element_ok[e][1] += 1
    out = {"c_gate_kept": report["kept"], "c_gate_generated": report["generated"], "mjx_replayed": data.num,
           "mjx_kept": int(np.sum(kept)), "mjx_kept_fraction": float(np.mean(kept)),
           "element_done_at_end_in_mjx": {e: f"{a}/{b}" for e, (a, b) in element_ok.items()},
           "mjx_seconds": seconds, "device": jax.devices()[0].device_kind, "engine": env.engine,
           "scene": args.scene, "physics": f"{args.timestep}x{model_cfg.substeps}_newton{args.iterations}/"
           f"{args.ls_iterations}", "mjx": _score(qpos, data)}
    if not args.no_c:
        out["c_same_model"] = _score(_replay_c(env.mj_model, data), data)
        out["c_frankakitchen_v1_physics"] = _score(_replay_c(kitchen_model.load_stock_model(), data), data)
    print(json.dumps(out, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
