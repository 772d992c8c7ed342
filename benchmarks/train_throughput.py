"""Training throughput: RIL steps/s, the 17-goal evaluation, one RRF iteration, one 17-goal RRF iteration.

    python -m benchmarks.train_throughput --engine warp --out train_throughput.json   # paper sizes (GPU)
    python -m benchmarks.train_throughput --small                              # CPU smoke sizes

Each jitted function is called once to compile (reported separately) and then timed on fresh keys; times are
wall clock after `block_until_ready`. Sizes (paper): RIL batch 128 per level with 400 x 280-step demos; the
evaluation is 17 goals x 100 rollouts x 280 steps in one call; an RRF iteration is 100 rollouts x 280 steps
plus relabelling, advantages, value fit and the NPG/DAPG update (`rrf.make_rrf`), timed as a `lax.scan` chunk
of iterations divided by their number; the 17-goal iteration is `train.make_goal_batched` over K = 17.
The demos are synthetic (random states and actions of the right shapes): speed does not depend on them.

Reference in the same run: C MuJoCo FrankaKitchen-v1 physics (stock model, reference control law) stepping
the same number of env steps as one iteration (28,000), spread over all CPU cores (one process per core).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

from benchmarks.env_throughput import time_c
from experiments.common import git_commit
from rpl_jax import kitchen_rules as KR
from rpl_jax import train
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.kitchen_model import KitchenModelConfig
from rpl_jax.networks import PolicyConfig
from rpl_jax.relabel import SEARCH_METHODS, make_relay_data
from rpl_jax.ril import RILConfig, make_ril
from rpl_jax.rollout import evaluate
from rpl_jax.rrf import VARIANTS, RRFConfig, make_rrf, training_rollout


def _timed(fn, *args, repeats: int = 1):
    """(compile + first run seconds, mean seconds of `repeats` further runs, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return first, (time.perf_counter() - t0) / repeats, out


def synthetic_relay_data(num_demos: int, length: int, seed: int = 0, capacity: int = 0, horizon=None):
    rng = np.random.default_rng(seed)
    states = np.asarray(KR.INIT_QPOS, np.float32) + 0.1 * rng.standard_normal((num_demos, length, 30), np.float32)
    actions = rng.uniform(-1, 1, (num_demos, length, 9)).astype(np.float32)
    return make_relay_data(states, actions, np.full(num_demos, length), capacity=capacity, horizon=horizon)


def bench_ril(data, steps: int) -> list[dict]:
    """RIL steps/s with each of the samplers' searchsorted methods (`RelayData.search`; identical draws)."""
    init, train_chunk = make_ril(RILConfig(), PolicyConfig())
    out = []
    for search in SEARCH_METHODS:
        d = data.replace(search=search)
        state = jax.jit(init)(jax.random.PRNGKey(0), d)
        chunk = jax.jit(train_chunk, static_argnames="num_steps")
        first, run, _ = _timed(lambda s, k, d=d: chunk(s, d, k, num_steps=steps), state, jax.random.PRNGKey(1))
        out.append({"search": search, "steps": steps, "batch_per_level": 128, "compile_s": first - run,
                    "steps_per_s": steps / run})
    return out


def bench_eval(env, params, num_goals: int, rollouts: int, steps: int) -> dict:
    goals = KR.stack_goals([KR.make_goal(g) for g in KR.EVAL_GOALS[:num_goals]])
    fn = jax.jit(lambda p, k: evaluate(env, p, k, goals, rollouts, num_steps=steps))
    first, run, out = _timed(fn, params, jax.random.PRNGKey(2))
    worlds = num_goals * rollouts
    return {"goals": num_goals, "rollouts_per_goal": rollouts, "worlds": worlds, "compile_s": first - run,
            "seconds": run, "env_steps_per_s": worlds * steps / run,
            "success_random_policy": float(out["eval/mean_success"])}


def _chunk(train_iteration, n: int):
    def run(state, key):
        def body(s, k):
            s, m = train_iteration(s, k)
            return s, m["rrf/success"]

        return jax.lax.scan(body, state, jax.random.split(key, n))

    return jax.jit(run)


def bench_rrf(env, params, data, config: RRFConfig, iterations: int) -> dict:
    goal = KR.make_goal(KR.PAPER_GOAL_A)
    init, train_iteration, _ = make_rrf(env, config, goal)
    state = init(jax.random.PRNGKey(3), params, data)
    first, run, _ = _timed(_chunk(train_iteration, iterations), state, jax.random.PRNGKey(4))
    return {"variant": config.variant, "rollouts": config.num_rollouts, "steps": config.num_steps,
            "iterations_timed": iterations, "compile_s": first - run, "seconds_per_iteration": run / iterations,
            "env_steps_per_s": config.num_rollouts * config.num_steps * iterations / run}


def bench_multigoal(env, params, data, config: RRFConfig, num_goals: int, iterations: int,
                    split: bool = False) -> dict:
    init, train_iteration, update = make_rrf(env, config)
    goals = KR.stack_goals([KR.make_goal(g) for g in KR.EVAL_GOALS[:num_goals]])
    states = train.init_goals(init, jax.random.PRNGKey(5), params, goals, data)
    mesh = train.goal_mesh()
    states, _ = train.shard_goals(states, mesh)
    step = train.make_goal_batched(train_iteration, mesh if mesh.size > 1 else None)

    def run(s, key):
        def body(s, k):
            s, m = step(s, k)
            return s, m["rrf/success"]

        return jax.lax.scan(body, s, jax.random.split(key, iterations))

    first, t, _ = _timed(jax.jit(run), states, jax.random.PRNGKey(6))
    out = {"variant": config.variant, "goals": num_goals, "devices": mesh.size, "rollouts_per_goal":
           config.num_rollouts, "compile_s": first - t, "seconds_per_iteration": t / iterations,
           "env_steps_per_s": num_goals * config.num_rollouts * config.num_steps * iterations / t}
    if split:
        out.update(_multigoal_split(env, config, update, states))
    return out


def _multigoal_split(env, config: RRFConfig, update, states) -> dict:
    """Where a 17-goal iteration's time goes: its K training rollouts alone, then its K updates alone on them
    (the two halves of `rrf.train_iteration`, `rrf.training_rollout` and `rrf.update`, batched over the goals as
    the iteration is, by `train.make_goal_batched`: goal k gets fold_in(key, k))."""
    rollouts = jax.jit(train.make_goal_batched(lambda s, k: training_rollout(env, config, s, k)))
    updates = jax.jit(train.make_goal_batched(lambda s_ro, k: update(s_ro[0], s_ro[1], k)))
    key = jax.random.PRNGKey(7)
    first_r, t_r, ro = _timed(rollouts, states, key, repeats=2)
    first_u, t_u, _ = _timed(updates, (states, ro), key, repeats=2)
    return {"rollouts_seconds": t_r, "rollouts_compile_s": first_r - t_r, "update_seconds": t_u,
            "update_compile_s": first_u - t_u}


def _parse_physics(text: str) -> tuple[float, int, int] | None:
    """"TIMESTEP,ITERATIONS,LS_ITERATIONS" -> (float, int, int); "" -> None; anything else a one-line error."""
    if not text:
        return None
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        timestep, iterations, ls_iterations = float(parts[0]), int(parts[1]), int(parts[2])
        if timestep <= 0 or iterations < 1 or ls_iterations < 1:
            raise ValueError
    except ValueError:
        raise SystemExit(f"--physics must be TIMESTEP,ITERATIONS,LS_ITERATIONS (e.g. 0.008,8,16), got '{text}'")
    return timestep, iterations, ls_iterations


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="CPU smoke sizes")
    p.add_argument("--engine", default="auto", choices=["auto", "jax", "warp"], help="MJX engine (rpl_jax.engine)")
    p.add_argument("--scene", default="edited", choices=["edited", "stock"], help="kitchen model (stock: Warp only)")
    p.add_argument("--variants", default="npg,dapg,iril", help="RRF variants timed, comma-separated")
    p.add_argument("--skip", default="", help="comma list of ril,eval,rrf,multigoal,c to skip")
    p.add_argument("--multigoal-iterations", type=int, default=0,
                   help="iterations per timed call of the 17-goal program (0: the size's default)")
    p.add_argument("--physics", default="",
                   help="TIMESTEP,ITERATIONS,LS_ITERATIONS of the model (e.g. 0.008,8,16, the stock pipeline's); "
                        "empty: the scene's default (stock: the reference's 0.002,100,50)")
    p.add_argument("--split", action="store_true",
                   help="also time the 17-goal iteration's rollouts alone and its updates alone")
    p.add_argument("--tuned", action="store_true",
                   help="the 17-goal iteration with paper_pipeline.sh's SETTINGS=tuned (segment-end subgoal reward, "
                        "high-level mean in the rollouts)")
    p.add_argument("--out", default="train_throughput.json", help="the report JSON")
    args = p.parse_args()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)  # before the run, not after it
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; valid: {list(VARIANTS)}")
    if args.multigoal_iterations < 0:
        raise SystemExit(f"--multigoal-iterations must be >= 0, got {args.multigoal_iterations}")
    physics = _parse_physics(args.physics)
    skip = set(args.skip.split(","))
    if args.small:
        demos, length, ril_steps, rollouts, steps, goals, iters, eval_rollouts = 8, 40, 50, 2, 12, 2, 1, 2
    else:
        demos, length, ril_steps, rollouts, steps, goals, iters, eval_rollouts = 400, 280, 2000, 100, 280, 17, 3, 100
    res = {"date": time.strftime("%Y-%m-%d"), "commit": git_commit(),
           "device": str(jax.devices()[0].device_kind), "num_devices": jax.device_count(),
           "cpu_count": os.cpu_count()}

    def save():  # after every section: a call cut short keeps what it measured
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)

    print(f"device {res['device']} x{res['num_devices']}, {os.cpu_count()} CPU cores, commit {res['commit']}",
          flush=True)
    if "c" not in skip:
        n = os.cpu_count() or 1
        per_proc = max(1, rollouts * steps // n)
        c = time_c(True, per_proc, n)
        c["seconds_for_one_iteration_of_env_steps"] = rollouts * steps / c["steps_per_s"]
        res["c_reference"] = c
        print("C MuJoCo FrankaKitchen-v1 physics", c, flush=True)
        save()
    # The Warp contact pool holds the largest call's worlds: the 17-goal program's K x rollouts.
    model = KitchenModelConfig(engine=args.engine, scene=args.scene, max_worlds=goals * max(rollouts, eval_rollouts))
    if physics:
        model = dataclasses.replace(model, timestep=physics[0], iterations=physics[1], ls_iterations=physics[2])
    elif args.scene == "stock":
        model = dataclasses.replace(model, timestep=0.002, iterations=100, ls_iterations=50)
    res["physics"] = {"timestep": model.timestep, "iterations": model.iterations,
                      "ls_iterations": model.ls_iterations}
    env = KitchenEnv(KitchenConfig(model=model, episode_length=steps))
    res["engine"], res["scene"] = env.engine, args.scene
    data = synthetic_relay_data(demos, length)
    init_ril, _ = make_ril(RILConfig(), PolicyConfig())
    params = jax.jit(init_ril)(jax.random.PRNGKey(0), data).params
    if "ril" not in skip:
        res["ril"] = bench_ril(data, ril_steps)
        print("RIL", res["ril"], flush=True)
        save()
    if "eval" not in skip:
        res["eval"] = bench_eval(env, params, goals, eval_rollouts, steps)
        print("eval", res["eval"], flush=True)
        save()
    if "rrf" not in skip:
        res["rrf"] = []
        for v in variants:
            cfg = RRFConfig(variant=v, num_rollouts=rollouts, num_steps=steps, iril_capacity=10 * rollouts)
            # IRIL's init rebuilds the relay data with iril_capacity rollout slots.
            res["rrf"].append(bench_rrf(env, params, data, cfg, iters))
            print("RRF", res["rrf"][-1], flush=True)
            save()
    if "multigoal" not in skip:
        tuned = {"low_reward_timing": "segment_end", "high_rollout": "mean"} if args.tuned else {}
        cfg = RRFConfig(variant="dapg", num_rollouts=rollouts, num_steps=steps, **tuned)
        n_iter = args.multigoal_iterations or max(1, iters - 1)
        res["multigoal"] = bench_multigoal(env, params, data, cfg, goals, n_iter, split=args.split)
        res["multigoal"]["settings"] = "tuned" if args.tuned else "paper"
        print("17-goal", res["multigoal"], flush=True)
        save()
    save()


if __name__ == "__main__":
    main()
