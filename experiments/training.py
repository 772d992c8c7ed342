"""The drivers' training steps that touch files: imitation trained in jitted chunks and checkpointed, the RIL
initialisation of fine-tuning (trained once per data and settings into a cache, published atomically), the
fine-tuning programs memoised per shape, and the restore of a checkpointed `rpl_jax.train.DriverState`.
"""

from __future__ import annotations

import functools
import os
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from experiments import common, logging_tb  # common first: it sets XLA_FLAGS

import jax

from experiments.datasets import PlayDataMismatch
from experiments.evaluation import c_scorer
from rpl_jax import c_rollout
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.networks import PolicyConfig, init_hierarchical
from rpl_jax.ril import RILConfig, make_ril
from rpl_jax.rrf import RRFConfig, make_rrf, rollout_key
from rpl_jax.rrf_store import restored_state, stored_state
from rpl_jax.train import DriverState, make_chunk, make_host_chunk, run_chunks


@functools.lru_cache(maxsize=8)
def _compiled_ril(ril_config: RILConfig, policy_config: PolicyConfig):
    """Jitted (init, train chunk) of `make_ril`, memoised so that runs in one process share them."""
    init, train_chunk = make_ril(ril_config, policy_config)
    return jax.jit(init), jax.jit(train_chunk, static_argnames="num_steps", donate_argnums=0)


def train_imitation(
    ril_config: RILConfig,
    policy_config: PolicyConfig,
    relay,
    key: jax.Array,
    steps: int,
    chunk_steps: int,
    run_dir: str | Path | None = None,
    meta: dict | None = None,
    progress: bool = True,
    tensorboard: bool = False,
) -> tuple[Any, dict[str, float]]:
    """Train one imitation method in jitted chunks; log metrics.jsonl (and with `tensorboard` TensorBoard event
    files beside it, `logging_tb.MetricsLog`) and a final checkpoint in run_dir.

    Returns:
      (params: HierarchicalParams for "ril", PolicyParams for the GCBC baselines, last chunk's metrics).
    """
    init, chunk = _compiled_ril(ril_config.decaying_over(steps), policy_config)
    k_init, k_train = jax.random.split(key)
    state = init(k_init, relay)
    bar = common.Progress(steps, desc=ril_config.method, disable=not progress)
    metrics_path = Path(run_dir) / "metrics.jsonl" if run_dir is not None else None
    if metrics_path is not None and metrics_path.exists():
        metrics_path.unlink()
    metrics_log = logging_tb.MetricsLog(metrics_path, "step", tensorboard) if metrics_path is not None else None
    done, last, t0 = 0, {}, time.time()
    while done < steps:
        n = min(chunk_steps, steps - done)
        state, metrics = chunk(state, relay, jax.random.fold_in(k_train, done), num_steps=n)
        done += n
        last = common.scalars(metrics)
        if metrics_log is not None:
            metrics_log.append({"step": done, "time": time.time() - t0, **last})
        bar.update(n, last)
    bar.close()
    if metrics_log is not None:
        metrics_log.close()
    if run_dir is not None:
        ckpt = common.Checkpointer(Path(run_dir) / "checkpoints", keep=1)
        ckpt.save(done, state.params, common.policy_meta(state.params, method=ril_config.method, **(meta or {})))
        ckpt.close()
    return state.params, last


def ril_initialisation(config: Any, relay, version: str, log=print):
    """The RIL policy to fine-tune: --ril-checkpoint, else the cache entry for (data, settings), else train
    it into the cache. Returns (HierarchicalParams, where it came from)."""
    if config.ril_checkpoint:
        params, _ = common.load_policy(config.ril_checkpoint)
        return params, config.ril_checkpoint
    key = common.config_hash(config.ril, config.policy, config.data.w_low, config.data.w_high, config.ril_steps,
                             config.ril_chunk_steps, config.seed)
    cache = Path(config.data.cache_dir) / "ril" / f"{version}-{key}"
    if common.checkpoint_meta(cache / "checkpoints") is not None:
        params, _ = common.load_policy(cache / "checkpoints")
        log(f"RIL initialisation from the cache: {cache}")
        return params, str(cache)
    t0 = time.time()
    # Train into a folder of this process's own and move it into place when done: runs started together (the
    # variants side by side on one card) all miss the cache, and orbax writers sharing one folder collide.
    remove_dead_staging(cache)
    staging = cache.parent / f".{cache.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    params, last = train_imitation(config.ril, config.policy, relay, jax.random.PRNGKey(config.seed),
                                   config.ril_steps, config.ril_chunk_steps, run_dir=staging,
                                   meta={"data_version": version, "seed": config.seed}, progress=config.progress)
    log(f"RIL trained ({config.ril_steps} steps, {time.time() - t0:.0f}s; low nll "
        f"{last.get('ril/low_nll', float('nan')):.3f}, high nll {last.get('ril/high_nll', float('nan')):.3f}) "
        f"-> {cache}")
    if not _publish(staging, cache):
        log(f"another run cached the same RIL first; kept {cache}, this run fine-tunes its own (same data, "
            "settings and seed)")
    return params, str(cache)


def stored_ril(run_dir: Path, policy_config: PolicyConfig, resume: bool) -> tuple[Any, str] | None:
    """(RIL params, where they came from) stored in the newest checkpoint of a goal-batched run (`rpl_all` keeps its
    RIL initialisation there as the checkpoint's policy), for a resume: a run carried to another machine then goes
    on from its own RIL, not from a cache entry trained again there (on a GPU RIL need not repeat bit for bit, and
    the distillation starts from it and the report evaluates it). The source is the one the run started from.
    None without `resume` or a checkpoint."""
    ckpts = Path(run_dir) / "checkpoints"
    if not resume or common.checkpoint_meta(ckpts) is None:
        return None
    template = jax.eval_shape(lambda: init_hierarchical(jax.random.PRNGKey(0), policy_config))
    params, meta = common.load_policy(ckpts, template=template)
    return params, meta.get("ril_init") or str(ckpts)


def resume_placeholder(run_dir: Path, resume: bool) -> tuple[Any, str] | None:
    """(zeros in the shapes of the newest intact checkpoint's policy, the RIL source the run started from) for a
    one-goal run's resume, whose checkpoint holds the whole fine-tuning state: init only needs the shapes before
    that state is restored over it, so no RIL is trained again where its cache entry is not (another machine) and
    nothing is read but the checkpoint's meta. The shapes are the checkpoint's own (a --ril-checkpoint's policy may
    have other sizes than --policy). None without `resume` or a checkpoint."""
    found = common.checkpoint_meta(Path(run_dir) / "checkpoints") if resume else None
    if found is None:
        return None
    template = common.policy_template(found[1])
    return jax.tree.map(lambda s: jax.numpy.zeros(s.shape, s.dtype), template), found[1].get("ril_init", "unknown")


def remove_dead_staging(cache: Path) -> list[Path]:
    """Remove the staging folders (`.<entry>.<pid>.<random>`) of `cache` whose process is gone (a run killed while
    it trained the RIL); a live process's folder is kept. Returns the folders removed."""
    removed = []
    for folder in cache.parent.glob(f".{cache.name}.*.*"):
        pid = folder.name[len(cache.name) + 2:].split(".")[0]
        if folder.is_dir() and pid.isdigit() and not _process_alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _publish(staging: Path, cache: Path) -> bool:
    """Move a finished cache entry into place (rename: atomic, never half there). False if another process's
    complete entry is already there (ours is dropped); a stale incomplete one is replaced."""
    for _ in range(2):
        try:
            os.rename(staging, cache)
            return True
        except OSError:
            if common.checkpoint_meta(cache / "checkpoints") is not None:
                shutil.rmtree(staging, ignore_errors=True)
                return False
            shutil.rmtree(cache, ignore_errors=True)  # left by a killed run: no complete checkpoint inside
    raise OSError(f"could not move the RIL cache entry {staging} to {cache}")


@functools.lru_cache(maxsize=4)
def compiled_rrf(env: KitchenEnv, rrf_config: RRFConfig, iters_per_chunk: int):
    """(init, jitted chunk of `iters_per_chunk` iterations) for an env and RRFConfig, memoised so that runs in
    one process share the traced and compiled program (the goal is part of the state, not of the program)."""
    init, train_iteration, _ = make_rrf(env, rrf_config)
    return init, jax.jit(make_chunk(train_iteration, iters_per_chunk), donate_argnums=0)


def host_chunk(env: KitchenEnv, update, num_iterations: int, num_rollouts: int, num_steps: int, high_period: int,
               *, roll_key=rollout_key, sample_of=None, num_threads: int = 0, members: bool = False,
               high_mean: bool = False):
    """`train.make_host_chunk` with its programs jitted here: `update`, the sampling step
    `c_rollout.sample_step(high_period, sample_of, high_mean)` (sample_of None: the relay policy; high_mean: its
    high level acts with its mean) and the env's scorer (`evaluation.c_scorer`, shared with the C evaluations).
    Call it once per program and keep the chunk (`host_rrf` memoises it; compare keeps it in `Context.programs`)."""
    sample = jax.jit(c_rollout.sample_step(high_period, sample_of, high_mean))
    return make_host_chunk(env, jax.jit(update), sample, c_scorer(env), num_iterations, num_rollouts, num_steps,
                           high_period, roll_key=roll_key, num_threads=num_threads, members=members)


@functools.lru_cache(maxsize=4)
def host_rrf(env: KitchenEnv, rrf_config: RRFConfig, iters_per_chunk: int, num_threads: int = 0):
    """(init, chunk) as `compiled_rrf`'s, with each iteration's rollout stepped by C MuJoCo on the host and its
    update (`make_rrf(...).update`) jitted (`host_chunk`): only the physics engine differs from the MJX chunk."""
    init, _, update = make_rrf(env, rrf_config)
    return init, host_chunk(env, update, iters_per_chunk, rrf_config.num_rollouts, rrf_config.num_steps,
                            rrf_config.high_period, num_threads=num_threads,
                            high_mean=rrf_config.high_rollout == "mean")


def restore_driver(ckpt: common.Checkpointer, state: DriverState, rrf_config: RRFConfig) -> tuple[int, DriverState]:
    """(iteration, state) of the newest checkpoint, shaped like `state` (init's), whose constant parts it keeps
    (`rrf_store.stored_state`). Checkpoints written before those parts were left out restore whole."""
    slim = state.replace(rrf=stored_state(state.rrf, rrf_config))
    if slim.rrf.relay_data is not state.rrf.relay_data and _stores_whole_relay_data(ckpt):
        start, got, _ = ckpt.restore_train_state(state)
        return start, got
    start, got, _ = ckpt.restore_train_state(slim)
    return start, got.replace(rrf=restored_state(got.rrf, state.rrf, rrf_config))


def check_resume_data(run_dir: Path, resume: bool, version: str) -> None:
    """A resumed run goes on with the play data it trained on: its newest checkpoint's data_version must be
    `version`, since a resume rebuilds DAPG's demos and the goal states from the data (the run's settings name the
    file, not its contents; the stock set made again from its seed differs between processors). Otherwise
    `PlayDataMismatch`, before anything trains or is written."""
    found = common.checkpoint_meta(Path(run_dir) / "checkpoints") if resume else None
    stored = found[1].get("data_version") if found else None
    if stored and stored != version:
        raise PlayDataMismatch(
            f"{run_dir} trained on play data {stored}, not {version}: resume it with the file it trained on (carry "
            "the play data with the run; made again on another processor, the same seed can give other demos)")


def open_run(run_dir: Path, state: DriverState, rrf_config: RRFConfig, resume: bool, keep: int,
             log=print) -> tuple[common.Checkpointer, int, DriverState]:
    """(the run's Checkpointer, the iteration it starts at, its state) for a fine-tuning run in `run_dir`: with
    `resume` the newest intact checkpoint restored into `state` (`restore_driver`), else `state` at 0. Rows of
    metrics.jsonl past the start belong to iterations about to be redone and are dropped (from scratch: all of
    them, the iteration-0 evaluation included)."""
    ckpt = common.Checkpointer(Path(run_dir) / "checkpoints", keep=keep)
    start = 0
    if resume and ckpt.latest_step() is not None:
        start, state = restore_driver(ckpt, state, rrf_config)
        log(f"resumed {run_dir} at iteration {start}")
    metrics_path = Path(run_dir) / "metrics.jsonl"
    if start == 0:
        metrics_path.unlink(missing_ok=True)
    else:
        common.truncate_metrics(metrics_path, start, key="iteration")
    return ckpt, start, state


def _stores_whole_relay_data(ckpt: common.Checkpointer) -> bool:
    """Whether the newest checkpoint holds the relay data's sampling tables, i.e. was written before
    `rrf_store.stored_state` left out the demos and tables (or all of DAPG's relay data)."""
    paths = ckpt.stored_paths() or []
    return any("'relay_data', 'cum_low'" in p for p in paths)


def run_finetuning(chunk: Callable, state: Any, start: int, config: Any, on_chunk: Callable,
                   close: Sequence[Callable[[], Any]], *, started: float, log=print) -> tuple[Any, int, bool]:
    """A fine-tuning driver's loop (`train.run_chunks` over `config`'s iterations, chunk size, checkpoint spacing,
    --stop-after and --stop-after-seconds, counted from `started`, the invocation's `time.time()` at its start), then
    `close` (progress bar, checkpoint manager, ...) whatever ends it, an interruption too: the bar's line ends before
    any message and the manager's threads stop. A stop logs why and how to go on. Returns (state, iterations done,
    stopped)."""
    limit = config.stop_after_seconds
    deadline = started + limit if limit else 0.0
    try:
        state, it, stopped = run_chunks(chunk, state, start, config.iterations, config.iters_per_chunk, on_chunk,
                                        checkpoint_every=config.checkpoint_every, stop_after=config.stop_after,
                                        deadline=deadline)
    finally:
        for fn in close:
            fn()
    if stopped:
        counted = bool(config.stop_after) and it - start >= config.stop_after
        why = (f"--stop-after {config.stop_after}" if counted else
               f"--stop-after-seconds {limit:g}: one more chunk would end past it; checkpointed")
        log(f"stopped after iteration {it} ({why}); continue with --resume")
    return state, it, stopped
