"""Does the physics repeat? The same jitted batch rollout twice in one process, and against another process.

    python -m benchmarks.engine_repeatability --engine warp --out rep_a.json          # one process
    python -m benchmarks.engine_repeatability --engine warp --out rep_b.json --against rep_a.json

B worlds (reset from split keys) take T steps of uniform random actions in [-1, 1] drawn from one key, in one
jitted `lax.scan` of `KitchenEnv.step` vmapped over the worlds; the program is called twice with the same key.
Reports whether the two final qpos [B, 30] are bitwise equal and their largest difference, a SHA-256 of the
first, and with `--against` the same against another process's saved qpos (written beside `--out` as .npy).

Why: an engine whose kernels accumulate with atomics (MuJoCo Warp's contact and constraint assembly) sums in a
scheduling-dependent order; the kitchen's contacts amplify the last-bit differences, so the same key need not
give the same trajectory. This measures by how much, per engine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time

import jax
import numpy as np

from benchmarks.env_throughput import random_rollout
from experiments.common import git_commit
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.kitchen_model import KitchenModelConfig


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--engine", default="auto", choices=["auto", "jax", "warp"], help="MJX engine (rpl_jax.engine)")
    p.add_argument("--batch", type=int, default=1700, help="worlds B")
    p.add_argument("--steps", type=int, default=56, help="env steps T of the rollout")
    p.add_argument("--seed", type=int, default=0, help="the key of the resets and the actions")
    p.add_argument("--out", default="engine_repeatability.json",
                   help="the report JSON (the final qpos as .npy beside it)")
    p.add_argument("--against", default="", help="another process's --out JSON (its .npy beside it)")
    args = p.parse_args()
    if args.batch < 1 or args.steps < 1:
        raise SystemExit(f"--batch and --steps must be >= 1, got {args.batch} and {args.steps}")
    env = KitchenEnv(KitchenConfig(model=KitchenModelConfig(engine=args.engine, max_worlds=args.batch)))
    rollout = random_rollout(env, args.batch, args.steps, action_scale=1.0)

    def fn(key):  # [B, 30] final qpos
        return rollout(key)[0]

    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    a = np.asarray(fn(key))
    first_s = time.perf_counter() - t0
    b = np.asarray(fn(key))
    res = {"date": time.strftime("%Y-%m-%d"), "commit": git_commit(),
           "device": str(jax.devices()[0].device_kind), "engine": env.engine, "batch": args.batch,
           "steps": args.steps, "seed": args.seed, "first_call_s": first_s,
           "in_process_bitwise": bool(np.array_equal(a, b)), "in_process_max_diff": float(np.abs(a - b).max()),
           "worlds_differing_in_process": int((np.abs(a - b).max(axis=1) > 0).sum()),
           "sha256": hashlib.sha256(a.tobytes()).hexdigest()}
    npy = os.path.splitext(args.out)[0] + ".npy"
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    np.save(npy, a)
    if args.against:
        other = np.load(os.path.splitext(args.against)[0] + ".npy")
        res["across_processes_bitwise"] = bool(np.array_equal(a, other))
        res["across_processes_max_diff"] = float(np.abs(a - other).max())
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
