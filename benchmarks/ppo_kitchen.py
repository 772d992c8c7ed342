"""PPO on the kitchen for one goal (Brax's `ppo.train` over `rpl_jax.brax_env.KitchenBraxEnv`): the curve and the speed.

    python -m benchmarks.ppo_kitchen --goal microwave --scene stock --out ppo_microwave.json   # a GPU (Warp engine)
    python -m benchmarks.ppo_kitchen --small --scene edited --c-steps 20             # CPU smoke size

Runs docs/brax.md's example (the same PPO settings) at the sizes given, on the physics given (the stock scene at
0.008 s x 10 substeps and NEWTON 8/16 by default: the physics `experiments/paper_pipeline.sh` trains RPL on), and
records every evaluation `ppo.train` makes (its `progress_fn`): env steps so far, wall seconds since the start,
the eval success rate (`eval/episode_first_success`: the fraction of eval episodes that met the goal at some step),
`eval/episode_reward` (summed over an episode) and the step completion (its mean per step). Training throughput is env steps/s between the first and
the last evaluation (so the compile before the first is left out; `compile_s` is the time to the first). With
`--out` the record is rewritten after every evaluation (`complete` false until ppo.train returns), so a run that a
wall-clock limit ends keeps its curve.

Reference in the same run: C MuJoCo with FrankaKitchen-v1's physics (stock model, its control loop) on every CPU
core, the env steps/s that mjrl-style CPU training would have (`--c-steps 0` skips it). MJX's JAX engine cannot run
the stock scene (BENCHMARKS.md, "The stock FrankaKitchen-v1 scene on the Warp engine"); with `--scene edited` it
is the other engine to compare (`--engine jax`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax

from benchmarks.env_throughput import time_c
from experiments.common import git_commit
from rpl_jax.env_mjx import KitchenConfig
from rpl_jax.files import atomic_write_bytes
from rpl_jax.kitchen_model import KitchenModelConfig

# docs/brax.md's example settings; --small cuts the sizes to a CPU smoke run (tests/test_brax.py's).
PPO = dict(num_timesteps=50_000_000, num_envs=2048, episode_length=280, unroll_length=10, batch_size=512,
           num_minibatches=32, num_updates_per_batch=4, num_evals=10, num_eval_envs=128,
           normalize_observations=True, learning_rate=3e-4, entropy_cost=1e-2, discounting=0.97)
SMALL = dict(num_timesteps=64, num_envs=2, episode_length=4, unroll_length=4, batch_size=2, num_minibatches=2,
             num_updates_per_batch=1, num_evals=2, num_eval_envs=2)
SIZE_FLAGS = ("num_timesteps", "num_envs", "episode_length", "num_evals", "num_eval_envs", "batch_size",
              "num_minibatches", "unroll_length")


def ppo_config(args: argparse.Namespace) -> dict:
    """ppo.train's keyword arguments: the example's, the smoke sizes under --small, then any size flag given."""
    cfg = dict(PPO, **(SMALL if args.small else {}))
    for name in SIZE_FLAGS:
        if getattr(args, name) is not None:
            cfg[name] = getattr(args, name)
    return cfg


def kitchen_config(args: argparse.Namespace, worlds: int) -> KitchenConfig:
    """The kitchen PPO trains on; `worlds` (the largest batch ppo.train steps at once) sizes the Warp engine."""
    model = KitchenModelConfig(scene=args.scene, engine=args.engine, timestep=args.timestep,
                               iterations=args.iterations, ls_iterations=args.ls_iterations,
                               max_worlds=max(worlds, 1))
    return KitchenConfig(model=model, reward=args.reward)


def run(args: argparse.Namespace, write=None) -> dict:
    """ppo.train as `args` say; returns the record. `write(record)` is called after every evaluation with the
    record so far (`complete` false), so a run cut short by a wall-clock limit still leaves its curve."""
    from brax.training.agents.ppo import train as ppo

    from rpl_jax.brax_env import KitchenBraxEnv

    cfg = ppo_config(args)
    reference = time_c(True, args.c_steps, os.cpu_count() or 1) if args.c_steps > 0 else None
    env = KitchenBraxEnv(kitchen_config(args, max(cfg["num_envs"], cfg["num_eval_envs"])), goal=args.goal)
    curve = []

    def record(complete: bool) -> dict:
        out = {"goal": args.goal, "device": str(jax.devices()[0].device_kind), "engine": env.kitchen.engine,
               "physics": dataclasses.asdict(env.kitchen.config.model), "reward": args.reward, "seed": args.seed,
               "ppo": cfg, "curve": list(curve), "complete": complete,
               "commit": git_commit(), "date": time.strftime("%Y-%m-%d")}
        if curve:
            out["compile_s"] = curve[0]["wall_s"]
            out["final_success"] = curve[-1].get("first_success")
        if len(curve) >= 2:
            first, last = curve[0], curve[-1]
            out["train_env_steps_per_s"] = round((last["env_steps"] - first["env_steps"])
                                                 / max(last["wall_s"] - first["wall_s"], 1e-9))
        if reference is not None:
            out["c_mujoco_fk_v1"] = reference
        return out

    t0 = time.perf_counter()

    def progress(step, metrics):
        row = {"env_steps": int(step), "wall_s": round(time.perf_counter() - t0, 2)}
        for key in ("eval/episode_first_success", "eval/episode_reward", "eval/episode_step_completion",
                    "eval/episode_invalid"):
            if key in metrics:
                row[key.removeprefix("eval/episode_")] = float(metrics[key])
        if "step_completion" in row:  # Brax sums the per-step metric over an episode: the mean per step
            row["step_completion"] /= cfg["episode_length"]
        curve.append(row)
        print(json.dumps(row), flush=True)
        if write is not None:
            write(record(False))

    _, params, _ = ppo.train(env, seed=args.seed, progress_fn=progress, **cfg)
    jax.block_until_ready(params)
    total = time.perf_counter() - t0
    return dict(record(True), total_s=round(total, 1))


def _writer(path: str):
    """Writes a record to `path` as JSON, atomically (rpl_jax.files)."""
    return lambda record: atomic_write_bytes(path, json.dumps(record, indent=1).encode())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--goal", default="microwave", help="one compound goal, CLI form (e.g. 'microwave')")
    p.add_argument("--scene", default="stock", choices=("stock", "edited"), help="kitchen model")
    p.add_argument("--engine", default="auto", choices=("auto", "jax", "warp"), help="MJX engine")
    p.add_argument("--timestep", type=float, default=0.008, help="physics step, s (the control period stays 0.08 s)")
    p.add_argument("--iterations", type=int, default=8, help="NEWTON solver iterations")
    p.add_argument("--ls-iterations", type=int, default=16, help="NEWTON line-search iterations")
    p.add_argument("--reward", default="elementwise", choices=("sparse", "euclidean", "elementwise"),
                   help="the flat reward PPO maximises")
    p.add_argument("--seed", type=int, default=0, help="PPO's seed")
    p.add_argument("--small", action="store_true", help="CPU smoke sizes (tests/test_brax.py's)")
    for name in SIZE_FLAGS:
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None, help=f"default {PPO[name]}")
    p.add_argument("--c-steps", type=int, default=2000, help="C MuJoCo reference steps per core (0: skip)")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    args = p.parse_args(argv)
    write = _writer(args.out) if args.out else None
    out = run(args, write)
    print(json.dumps({k: v for k, v in out.items() if k != "curve"}, indent=1))
    if write is not None:
        write(out)


if __name__ == "__main__":
    main()
