"""Env throughput: KitchenEnv (MJX) steps/s at several batch sizes, beside the C MuJoCo reference in the same run.

    python -m benchmarks.env_throughput --engines jax,warp --batches 1,100,1700,8192 --out results.json

Every row names its MJX engine (`--engines`: MJX's JAX engine and/or its Warp engine, `rpl_jax.engine`); the
stock-scene variants run on Warp only (the JAX engine rejects the stock meshes). A Warp row sizes the contact pool
for its batch (`max_worlds` = B) and also reports the most constraint rows any world used and the most contacts
per world (the whole pool's count / B) over the rollout, and which overflow bits were raised: the numbers that
size `KitchenModelConfig.contacts_per_world` / `constraints_per_world`.

For each physics variant and batch size B this jits one `lax.scan` of `vmap(env.step)` with random actions over
`--steps` control steps (280, the paper's episode; `--big-steps` for B >= 4096 and `--variant-steps` for the
non-default variants, since steps/s does not depend on the scan length), and reports env steps/s = B x steps / run
time, separately from compile time. The reference is FrankaKitchen-v1's physics in C MuJoCo (the stock model at
0.002 s x 40 with the reference control law, bit-identical to FrankaKitchen-v1, see tests/test_env.py) on one CPU
core and on all cores (one process per core), plus our edited model in C MuJoCo; it runs first, on idle cores.

Compiling one MJX rollout takes ~45 s of one CPU core, and every (variant, batch) pair is its own program. With
`--jobs N` the programs are compiled by N worker processes at once into a persistent compilation cache, then
timed one after another by this process (which loads them from the cache), so compiles overlap but timings don't.
Results are written to `--out` after every row, so a timeout keeps what was measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import time

# MJX allocates on demand; with preallocation each compile worker would reserve 75 % of the card.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import git_commit
from rpl_jax import kitchen_c, kitchen_model
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

KMC = kitchen_model.KitchenModelConfig
DEFAULT = "default_0.008x10_newton4/8_condim3"
STOCK_REF = "stock_0.002x40_newton100/50"
# name -> (physics, collisions on). The last two are levers the parity test rejects (BENCHMARKS.md) and a floor.
VARIANTS = {
    DEFAULT: (KMC(), True),
    "0.008x10_newton8/16_condim3": (KMC(iterations=8, ls_iterations=16), True),
    "0.002x40_newton4/8_condim3": (KMC(timestep=0.002), True),
    STOCK_REF: (KMC(scene="stock", timestep=0.002, iterations=100, ls_iterations=50), True),
    "stock_0.004x20_newton100/50": (KMC(scene="stock", timestep=0.004, iterations=100, ls_iterations=50), True),
    "stock_0.008x10_newton100/50": (KMC(scene="stock", timestep=0.008, iterations=100, ls_iterations=50), True),
    "stock_0.004x20_newton8/16": (KMC(scene="stock", timestep=0.004, iterations=8, ls_iterations=16), True),
    "stock_0.008x10_newton8/16": (KMC(scene="stock", timestep=0.008, iterations=8, ls_iterations=16), True),
    "0.008x10_newton4/8_stock_condim": (KMC(max_condim=None), True),
    "0.008x10_newton3/6_condim3": (KMC(iterations=3, ls_iterations=6), True),
    "0.004x20_newton4/8_condim3": (KMC(timestep=0.004), True),
    "0.016x5_newton4/8_condim3": (KMC(timestep=0.016), True),
    "profile_no_collisions": (KMC(), False),
    # Warp only: the default physics with another CUDA-graph capture mode (KitchenModelConfig.warp_graph_mode).
    **{f"default_graph_{m}": (KMC(warp_graph_mode=m), True) for m in ("jax", "none", "warp_staged")},
    # The same on the stock scene at the stock pipeline's physics.
    **{f"stock_graph_{m}": (KMC(scene="stock", timestep=0.008, iterations=8, ls_iterations=16, warp_graph_mode=m),
                            True) for m in ("jax", "none", "warp_staged")},
    # The stock pipeline's physics with smaller Warp buffers (contact slots / constraint rows per world; defaults
    # 64 / 512) or fewer solver iterations: what each knob is worth in speed. (CG 16/16 keeps 0.42 of the stock
    # demos' elements in C MuJoCo against NEWTON 8/16's 0.91: BENCHMARKS.md, "Parity"; not worth timing.)
    **{f"stock_cap_c{c}_j{j}": (KMC(scene="stock", timestep=0.008, iterations=8, ls_iterations=16,
                                    contacts_per_world=c, constraints_per_world=j), True)
       for c, j in ((16, 256), (32, 384))},
    "stock_0.008x10_newton4/8": (KMC(scene="stock", timestep=0.008, iterations=4, ls_iterations=8), True),
    # The pipeline's physics (FrankaKitchen-v1's step), and the same with the arm's untouchable link pairs excluded
    # (the same physics: KitchenModelConfig.exclude_untouchable_links).
    "stock_0.002x40_newton8/16": (KMC(scene="stock", timestep=0.002, iterations=8, ls_iterations=16), True),
    "stock_0.002x40_newton8/16_exclude": (KMC(scene="stock", timestep=0.002, iterations=8, ls_iterations=16,
                                              exclude_untouchable_links=True), True),
}


def make_env(name: str, engine: str = "jax", batch: int = 1) -> KitchenEnv:
    physics, collisions = VARIANTS[name]
    physics = dataclasses.replace(physics, engine=engine, max_worlds=max(batch, 1))
    env = KitchenEnv(KitchenConfig(model=physics))
    if not collisions:
        # Profiling floor: no geom may collide, so MJX allocates no contact slots and the solver has only the
        # joint-limit and equality rows. Not a usable kitchen (the kettle falls through the stove).
        from mujoco import mjx

        env.mj_model.geom_contype[:] = 0
        env.mj_model.geom_conaffinity[:] = 0
        env.mjx_model = mjx.put_model(env.mj_model, impl=env.engine)
    return env


def random_rollout(env: KitchenEnv, batch: int, steps: int, action_scale: float = 0.3):
    """Jitted key -> (qpos [B, 30] after `steps` steps of B worlds under uniform random actions in
    [-action_scale, action_scale], worlds invalid at the end, mean solver-limit share, the most constraint rows of
    any world, the most contacts of the pool, overflows): the one random-action rollout the benchmarks time and
    compare."""

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

        def body(state, k):
            action = jax.random.uniform(k, (batch, 9), minval=-action_scale, maxval=action_scale)
            state = jax.vmap(env.step)(state, action)
            if env.engine == "warp":  # capacity use: most rows of any world, contacts of the whole pool
                use = (state.data._impl.nefc.max(), state.data._impl.nacon.reshape(-1)[0])
            else:
                use = (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
            return state, (state.metrics["invalid"].sum(), state.metrics["solver_limit"].mean(), *use)

        state, (invalid, limit, nefc, nacon) = jax.lax.scan(body, state, jax.random.split(k_act, steps))
        return state.data.qpos, invalid[-1], limit.mean(), nefc.max(), nacon.max(), state.metrics["overflow"].sum()

    return jax.jit(run)


def plan(args) -> list[dict]:
    """The (variant, batch, steps) rows to time, in order: the default physics at the paper's sizes (100, 1,700)
    first, then the variants, then the other default batches, so that a timeout cuts the least informative rows."""
    rows = []
    for engine in args.engines.split(","):
        for name in args.variants.split(","):
            if engine == "jax" and (VARIANTS[name][0].scene == "stock" or "_graph_" in name):
                continue  # MJX's JAX engine rejects the stock scene's meshes and has no graph modes
            batches = args.batches if name == DEFAULT else args.variant_batches
            if engine == "warp" and name == DEFAULT and args.warp_batches:
                batches = args.warp_batches
            for b in [int(x) for x in batches.split(",") if x]:
                steps = args.steps if name == DEFAULT else args.variant_steps
                rows.append({"engine": engine, "variant": name, "batch": b,
                             "steps": args.big_steps if b >= 4096 else steps})
    first = [r for r in rows if r["variant"] == DEFAULT and r["batch"] in (100, 1700)]
    return first + [r for r in rows if r["variant"] != DEFAULT] + [r for r in rows if r not in first
                                                                   and r["variant"] == DEFAULT]


def compile_rows(rows: list[dict]) -> list[dict]:
    """Compile each row's program (filling the persistent cache when one is set); returns compile seconds."""
    out = []
    for row in rows:
        env = make_env(row["variant"], row["engine"], row["batch"])
        t0 = time.perf_counter()
        random_rollout(env, row["batch"], row["steps"]).lower(jax.random.PRNGKey(0)).compile()
        out.append({**row, "compile_s": time.perf_counter() - t0})
        print(f"compiled {row} in {out[-1]['compile_s']:.1f}s", flush=True)
    return out


def time_row(row: dict) -> dict:
    env = make_env(row["variant"], row["engine"], row["batch"])
    t0 = time.perf_counter()
    fn = random_rollout(env, row["batch"], row["steps"]).lower(jax.random.PRNGKey(0)).compile()
    jax.block_until_ready(fn(jax.random.PRNGKey(0)))  # first run: module load, allocations (Warp: kernel builds)
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    qpos, invalid, limit, nefc, nacon, overflow = jax.block_until_ready(fn(jax.random.PRNGKey(1)))
    run_s = time.perf_counter() - t0
    stats = jax.devices()[0].memory_stats() or {}
    b, steps = row["batch"], row["steps"]
    return {**row, "load_or_compile_s": load_s, "rollout_s": run_s, "steps_per_s": b * steps / run_s,
            "ms_per_env_step": 1e3 * run_s / steps, "rollout_280_s": 280 * run_s / steps,
            "finite": bool(np.isfinite(np.asarray(qpos)).all()), "invalid_worlds": int(invalid),
            "overflow_worlds": int(overflow), "solver_limit_fraction": float(limit),
            "max_rows_per_world": int(nefc), "max_contacts_per_world": float(nacon) / b,
            "peak_gpu_mem_gb": stats.get("peak_bytes_in_use", 0) / 2**30}


def _c_worker(args) -> float:
    stock, steps, seed = args
    model = kitchen_model.load_stock_model() if stock else kitchen_model.build_model()
    sim = kitchen_c.CKitchen(model, robot_noise_ratio=0.01, seed=seed)
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, (steps, 9))
    t0 = time.perf_counter()
    for a in actions:
        sim.step(a)
    return time.perf_counter() - t0


def time_c(stock: bool, steps: int, processes: int) -> dict:
    """Env steps/s of C MuJoCo with `processes` worker processes each stepping one env `steps` times."""
    with mp.get_context("spawn").Pool(processes) as pool:
        pool.map(_c_worker, [(stock, 5, 0)] * processes)  # warm up imports and model builds
        t0 = time.perf_counter()
        pool.map(_c_worker, [(stock, steps, s) for s in range(processes)])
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


def _row_process(i: int, mode: str, cache: str, argv: list[str], out: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "benchmarks.env_throughput", *argv, mode, str(i), "--cache", cache, "--out", out]
    return subprocess.Popen(cmd)


def _parallel_compile(rows: list[dict], jobs: int, cache: str, argv: list[str], beside: str = "") -> list[dict]:
    """Compile each row in a fresh worker process, `jobs` at a time, into the persistent cache `cache`.

    One process per program, and the timing later in a fresh process too: the programs are then traced from the
    same process state, so their cache keys match (a second env traced in the same process gave another key).
    """
    extra = [subprocess.Popen(beside, shell=True)] if beside else []
    running, out = [], []
    for i in range(len(rows)):
        while len(running) >= jobs:
            running = [p for p in running if p.poll() is None]
            time.sleep(0.5)
        running.append(_row_process(i, "--compile-only", cache, argv, f"{cache}/compile_{i}.json"))
    for p in running + extra:
        p.wait()
    for i in range(len(rows)):
        path = f"{cache}/compile_{i}.json"
        if os.path.exists(path):
            with open(path) as f:
                out.append(json.load(f))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,100,1700,8192", help="batches of the default physics")
    p.add_argument("--variant-batches", default="100,1700", help="batches timed for the other variants")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"physics variants, comma-separated: {', '.join(VARIANTS)}")
    p.add_argument("--engines", default="jax", help="MJX engines, comma-separated: jax, warp")
    p.add_argument("--warp-batches", default="", help="batches of the default physics on Warp (default: --batches)")
    p.add_argument("--steps", type=int, default=280, help="control steps per scan of the default physics")
    p.add_argument("--variant-steps", type=int, default=56, help="control steps per scan of the other variants")
    p.add_argument("--big-steps", type=int, default=56, help="scan length for B >= 4096")
    p.add_argument("--c-steps", type=int, default=280, help="C MuJoCo env steps per process")
    p.add_argument("--jobs", type=int, default=1, help="compile worker processes (1: compile while timing)")
    p.add_argument("--cache", default="/tmp/rpl_env_bench_cache", help="persistent compilation cache for --jobs")
    p.add_argument("--check", action="store_true", help="also compare MJX with C MuJoCo over the slide push")
    p.add_argument("--check-variants", default=DEFAULT, help="variants compared by --check, on every engine")
    p.add_argument("--no-c", action="store_true", help="skip the C MuJoCo reference")
    p.add_argument("--beside-compile", default="", help="a shell command run (and waited for) beside the compile "
                   "workers, e.g. another GPU job that must not overlap the timings")
    p.add_argument("--compile-only", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--time-only", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default="env_throughput.json", help="the report JSON, rewritten after every row")
    args = p.parse_args()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)  # before the run, not after it
    bad = [v for v in args.variants.split(",") if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; valid: {list(VARIANTS)}")
    bad = [e for e in args.engines.split(",") if e not in ("jax", "warp")]
    if bad:
        raise SystemExit(f"unknown engine(s) {bad}; valid: ['jax', 'warp']")
    rows = plan(args)
    if args.compile_only is not None or args.time_only is not None:  # one-row worker processes
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        if args.compile_only is not None:
            done = compile_rows([rows[args.compile_only]])[0]
        else:
            done = time_row(rows[args.time_only])
        with open(args.out, "w") as f:
            json.dump(done, f)
        return
    result = {"date": time.strftime("%Y-%m-%d"), "commit": git_commit(),
              "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "c": [], "mjx": []}

    def save():
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)

    n = os.cpu_count() or 1
    if not args.no_c:  # first, while the cores are idle
        for stock, label in ((True, "FrankaKitchen-v1 physics (stock, 0.002x40)"), (False, "edited model, default")):
            for procs in sorted({1, n}):
                row = {"model": label, **time_c(stock, args.c_steps, procs)}
                result["c"].append(row)
                print(f"C MuJoCo {label:42s} {procs:3d} processes {row['steps_per_s']:10.0f} steps/s", flush=True)
                save()
    argv = _strip(sys.argv[1:], ("--out", "--jobs", "--cache", "--beside-compile"))
    if args.jobs > 1:
        os.makedirs(args.cache, exist_ok=True)
        t0 = time.perf_counter()
        result["compile"] = _parallel_compile(rows, args.jobs, args.cache, argv, args.beside_compile)
        result["parallel_compile_wall_s"] = time.perf_counter() - t0
        print(f"compiled {len(rows)} programs in {result['parallel_compile_wall_s']:.0f}s with {args.jobs} workers",
              flush=True)
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        save()
    result["device"] = str(jax.devices()[0].device_kind)
    result["backend"] = jax.default_backend()
    print(f"device {result['device']} ({result['backend']}), {n} CPU cores, commit {result['commit']}", flush=True)
    for i, row in enumerate(rows):
        if args.jobs > 1:  # in a fresh process, as it was compiled (see _parallel_compile)
            path = f"{args.cache}/time_{i}.json"
            _row_process(i, "--time-only", args.cache, argv, path).wait()
            if not os.path.exists(path):
                print(f"MJX {row}: the timing process failed", flush=True)
                continue
            with open(path) as f:
                r = json.load(f)
        else:
            try:
                r = time_row(row)
            except Exception as err:  # noqa: BLE001 (one variant that cannot run here, e.g. a CUDA-graph mode the
                # driver refuses: recorded with its cause, the other rows still measured)
                cause = " ".join(str(err).split())[:300]
                result.setdefault("failed", []).append({"row": str(row), "error": f"{type(err).__name__}: {cause}"})
                print(f"MJX {row}: failed ({type(err).__name__}: {cause})", flush=True)
                save()
                continue
        result["mjx"].append(r)
        print(f"MJX {r['engine']:4s} {r['variant']:34s} B={r['batch']:5d} steps {r['steps']:3d} load/compile {r['load_or_compile_s']:6.1f}s "
              f"{r['ms_per_env_step']:7.2f} ms/step {r['steps_per_s']:10.0f} steps/s (280 steps: "
              f"{r['rollout_280_s']:6.2f}s) invalid {r['invalid_worlds']} overflow {r['overflow_worlds']} "
              f"solver-limit {r['solver_limit_fraction']:.2f} rows {r['max_rows_per_world']} "
              f"contacts/world {r['max_contacts_per_world']:.1f}", flush=True)
        save()
    if args.check:
        result["mjx_vs_c_slide"] = []
        for engine in args.engines.split(","):
            for name in args.check_variants.split(","):
                if engine == "jax" and VARIANTS[name][0].scene == "stock":
                    continue
                try:
                    row = {"engine": engine, "variant": name,
                           **mjx_vs_c(make_env(name, engine), kitchen_c.scripted_contact_actions("slide", 150))}
                except Exception as err:  # noqa: BLE001 (as above: recorded, the other variants still checked)
                    row = {"engine": engine, "variant": name, "error": " ".join(str(err).split())[:300]}
                result["mjx_vs_c_slide"].append(row)
                print("MJX vs C MuJoCo (same model), slide contact sequence:", row, flush=True)
        save()


def _strip(argv: list[str], flags: tuple[str, ...]) -> list[str]:
    """argv without the given flags and their values (both `--f v` and `--f=v`)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in flags:
            skip = True
            continue
        if any(a.startswith(f + "=") for f in flags):
            continue
        out.append(a)
    return out


if __name__ == "__main__":
    main()
