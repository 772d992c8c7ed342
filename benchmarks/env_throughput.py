"""Env throughput: KitchenEnv (MJX) steps/s at several batch sizes, beside the C MuJoCo reference in the same run.

    python -m benchmarks.env_throughput --batches 1,100,1700,8192 --out results.json

For each physics variant and batch size B this jits one 280-step `lax.scan` of `vmap(env.step)` with random
actions, reports the compile time (first call) separately from the run time (second call), and env steps/s =
B x 280 / run time. The reference is FrankaKitchen-v1's physics in C MuJoCo (the stock model at 0.002 s x 40 with
the reference control law, bit-identical to FrankaKitchen-v1, see tests/test_env.py) on one CPU core and on all
cores (one process per core), plus our edited model in C MuJoCo at the same physics as the MJX variant.
Also checks MJX against C MuJoCo on the same model over a contact sequence (the slide door), on this device.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from rpl_jax import kitchen_c, kitchen_model
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

VARIANTS = {
    "default_0.008x10_newton4/8": kitchen_model.KitchenModelConfig(),
    "0.004x20_newton4/8": kitchen_model.KitchenModelConfig(timestep=0.004),
    "0.008x10_newton3/6": kitchen_model.KitchenModelConfig(iterations=3, ls_iterations=6),
}


def _rollout_fn(env: KitchenEnv, batch: int, steps: int):
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

        def body(state, k):
            action = jax.random.uniform(k, (batch, 9), minval=-0.3, maxval=0.3)
            state = jax.vmap(env.step)(state, action)
            return state, state.metrics["invalid"].sum()

        state, invalid = jax.lax.scan(body, state, jax.random.split(k_act, steps))
        return state.data.qpos, invalid.sum()

    return jax.jit(run)


def time_mjx(env: KitchenEnv, batch: int, steps: int) -> dict:
    fn = _rollout_fn(env, batch, steps)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    qpos, invalid = jax.block_until_ready(fn(jax.random.PRNGKey(1)))
    run_s = time.perf_counter() - t0
    return {"batch": batch, "compile_s": compile_s, "rollout_s": run_s, "steps_per_s": batch * steps / run_s,
            "ms_per_env_step": 1e3 * run_s / steps, "finite": bool(np.isfinite(np.asarray(qpos)).all()),
            "invalid_worlds": int(invalid)}


def _c_worker(args) -> float:
    stock, steps, seed, timestep = args
    model = kitchen_model.load_stock_model() if stock else kitchen_model.build_model(
        kitchen_model.KitchenModelConfig(timestep=timestep))
    sim = kitchen_c.CKitchen(model, robot_noise_ratio=0.01, seed=seed)
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, 9))
    t0 = time.perf_counter()
    for a in actions:
        sim.step(a)
    return time.perf_counter() - t0


def time_c(stock: bool, steps: int, processes: int, timestep: float = 0.008) -> dict:
    """Env steps/s of C MuJoCo with `processes` worker processes each stepping one env `steps` times."""
    with mp.get_context("spawn").Pool(processes) as pool:
        pool.map(_c_worker, [(stock, 5, 0, timestep)] * processes)  # warm up imports and model builds
        t0 = time.perf_counter()
        pool.map(_c_worker, [(stock, steps, s, timestep) for s in range(processes)])
        wall = time.perf_counter() - t0
    return {"processes": processes, "steps_per_s": processes * steps / wall}


def mjx_vs_c(env: KitchenEnv, actions: np.ndarray) -> dict:
    def run(actions):
        state = env.reset(jax.random.PRNGKey(0))
        state, qpos = jax.lax.scan(lambda s, a: (lambda n: (n, n.data.qpos))(env.step(s, a)), state, actions)
        return qpos

    qpos = np.asarray(jax.jit(run)(jnp.asarray(actions, jnp.float32)))
    sim = kitchen_c.CKitchen(env.mj_model)
    ref = sim.rollout(actions)
    err = np.abs(qpos - ref)
    return {"steps": len(actions), "robot_max_err": float(err[:, :9].max()), "object_max_err": float(err[:, 9:].max())}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,100,1700,8192")
    p.add_argument("--variant-batches", default="100,1700", help="batches timed for the non-default variants")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--steps", type=int, default=280)
    p.add_argument("--c-steps", type=int, default=280)
    p.add_argument("--no-check", action="store_true", help="skip the MJX vs C MuJoCo slide check")
    p.add_argument("--out", default="env_throughput.json")
    args = p.parse_args()
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; valid: {list(VARIANTS)}")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"date": time.strftime("%Y-%m-%d"), "commit": commit or os.environ.get("RPL_COMMIT", "unknown"),
              "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
              "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "mjx": [], "c": []}
    print(f"device {result['device']} ({result['backend']}), {os.cpu_count()} CPU cores, commit {result['commit']}",
          flush=True)
    for name in variants:
        env = KitchenEnv(KitchenConfig(model=VARIANTS[name]))
        batches = args.batches if name == variants[0] else args.variant_batches
        for b in [int(x) for x in batches.split(",") if x]:
            row = {"variant": name, **time_mjx(env, b, args.steps)}
            stats = jax.devices()[0].memory_stats() or {}
            row["peak_gpu_mem_gb"] = stats.get("peak_bytes_in_use", 0) / 2**30
            result["mjx"].append(row)
            print(f"MJX {name:28s} B={b:5d} compile {row['compile_s']:6.1f}s rollout {row['rollout_s']:7.3f}s "
                  f"{row['ms_per_env_step']:7.2f} ms/step {row['steps_per_s']:11.0f} steps/s "
                  f"invalid {row['invalid_worlds']}", flush=True)
        if name == variants[0] and not args.no_check:
            result["mjx_vs_c_slide"] = mjx_vs_c(env, kitchen_c.scripted_contact_actions("slide", 150))
            print("MJX vs C MuJoCo, slide contact sequence:", result["mjx_vs_c_slide"], flush=True)
    n = os.cpu_count() or 1
    for stock, label in ((True, "FrankaKitchen-v1 physics (stock, 0.002x40)"), (False, "edited model 0.008x10")):
        for procs in sorted({1, n}):
            row = {"model": label, **time_c(stock, args.c_steps, procs)}
            result["c"].append(row)
            print(f"C MuJoCo {label:42s} {procs:3d} processes {row['steps_per_s']:10.0f} steps/s", flush=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
