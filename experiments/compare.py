"""RPL against the fine-tuning baselines and ablations of paper Section 5 (Fig. 5 and Fig. 6), one table.

  python -m experiments.compare                                  # tiny CPU setting (3 methods, 1 goal)
  python -m experiments.compare --methods rpl_npg hiro nearest --goals microwave,kettle,light,slider --seeds 0 1
  python -m experiments.compare --preset paper                   # Fig. 5: every baseline, 17 goals, 2 seeds (GPU)
  python -m experiments.compare --preset ablations               # Fig. 6: W_l in {15, 30, 60, 120}, rewards
  python -m experiments.compare --preset paper --physics c ...   # any of them in C MuJoCo on the CPU's cores
  python -m experiments.compare --merge results/compare_a.json results/compare_b.json --tag fig5   # one report

Every method gets the same env, play data, goals, seeds, fine-tuning budget (`--iterations` x `--num-rollouts`
rollouts of `--num-steps` steps per goal, the RRF flags being the shared settings) and evaluation: the policy means
(open-loop replay for nearest neighbour) on `--eval-rollouts` worlds per goal every `--eval-every` iterations, with
the same evaluation keys for every method. Per (method, seed) the imitation initialisation is trained once
(`experiments.training.train_imitation`, or `baselines.make_oracle_ril`) and shared by the goals, which are
fine-tuned at once (`train.make_goal_batched`, one jitted chunk of `--eval-every` iterations).

Methods (`METHODS`): the RPL variants (rpl_npg, rpl_dapg, rpl_iril); flat fine-tuning (bc_npg, gcbc_npg,
dapg_bc, dapg_gcbc); oracle-segmentation hierarchical imitation + RRF (oracle); on-policy HIRO from scratch
(hiro); pre-train-low-level (pretrain_low); nearest neighbour (nearest); the window ablation rpl_w15, rpl_w30,
rpl_w60, rpl_w120 (W_l of imitation and the high-level period of fine-tuning) and the reward ablation
rpl_sparse, rpl_euclidean, rpl_elementwise (Appendix B) and rpl_sparse_end (the sparse reward paid only at each
segment's last step, `RRFConfig.low_reward_timing`; not in the paper).

Writes `<out-dir>/compare_<tag>.md` (summary table; the final success also as FrankaKitchen-v1 counts its tasks,
`evaluation.TASK_METRICS`), `.png` (success and step completion vs iteration: mean and
+- one std over goals x seeds) and `.json` (every curve), each with the command and the commit, after every
method (a run killed part-way keeps the methods it finished). Methods run in separate processes or on separate
machines (same goals, seeds, budget, evaluation and data) are combined into one report by `--merge`. Each
finished method's final policies go to `<out-dir>/compare_<tag>.policies/<method>/seed<S>/<goal>/`, one plain
policy checkpoint per (seed, goal) that `experiments.evaluate` loads alone (e.g. `--physics reference`: the
transfer check in FrankaKitchen-v1), for the methods it runs as compare does (`SAVED_KINDS`: RPL, oracle, flat).

Resuming. Within a method, every `--checkpoint-every` iterations (default: every chunk) the method's training
state (the stacked (seed, goal) `DriverState` its chunk carries, PRNG key included) and the curves it has so far go
to `<out-dir>/compare_<tag>.checkpoints/<method>/` (`MethodCheckpoints`: orbax, atomic, SHA256SUMS, the newest two
kept); once the method is in the report its folder is removed, so a finished run leaves only the report.
`--resume` (the same flags) keeps the methods of the report's JSON, restarts the method in progress from its
newest intact checkpoint and runs the rest; on CPU the result is the uninterrupted run's, number for number.
`--stop-after N` ends an invocation once it has run N fine-tuning iterations (all methods together), at a chunk's
end, as if interrupted: it checkpoints the method in progress and prints one line saying where it stopped and the
command that goes on, so a run too long for one sitting (Fig. 5 on a GPU limited to minutes per call) runs in
pieces. A resume whose settings differ from the run's (`fingerprint`: all but `_RESUME_FREE`) is refused in one
line, as is a --resume with nothing to resume and a fresh run over a stopped run's checkpoints or partial report.

A run holds a lock on its report (`<out-dir>/.compare_<tag>.lock`, removed when it ends): a second run writing
the same report (or its checkpoints) fails in one line naming the first's pid, while runs of other tags share the
out-dir freely (the kernel drops the lock of a killed process). Ctrl-C or SIGTERM end a run with one line saying
which methods it finished, where the method in progress was checkpointed and how to go on (exit status 130 / 143).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from experiments import checkpoints, common  # common sets XLA's CPU flags; jax starts no backend yet
from experiments.compare_methods import ABLATIONS, FIG5, METHODS, Context, build_runner
from experiments.evaluation import make_goal_eval, make_goal_eval_c
from experiments.compare_report import (_VOLATILE, _info, _results_of, _union, aggregate, merge, output_stem,
                                        read_merge, write_report)
from experiments.finetune_config import ExperimentConfig
from experiments.datasets import DataConfig, goal_states_meta, load_relay_data, make_goals
from experiments.training import host_chunk
from rpl_jax.train import DriverState, index_tree, make_chunk, make_goal_batched, run_chunks
from rpl_jax import baselines as BL
from rpl_jax import kitchen_rules as KR
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.pg import NPGConfig
from rpl_jax.rrf import LOW_REWARDS, RRFConfig

# Settings a --resume may change; every other one must be the run's own (`fingerprint`).
_RESUME_FREE = ("resume", "stop_after", "stop_after_seconds", "checkpoint_every", "iters_per_chunk", "progress",
                "physics_threads", "data.cache_dir")
KEEP_CHECKPOINTS = 2  # a method's newest checkpoints kept (one to fall back on if the newest is damaged)
PHYSICS = ("mjx", "c")


@dataclasses.dataclass(frozen=True)
class CompareConfig(ExperimentConfig):
    """A comparison run. Defaults are the `tiny` preset (a CPU smoke run on the MJX kitchen). The settings shared
    with the other drivers (iterations, eval_rollouts, progress, data, ril, policy) are `ExperimentConfig`'s.

    Attributes:
      methods: names from METHODS.
      goals: compound goals (comma-separated element names each); empty: the 17 evaluation goals.
      num_goals: use the first N of them (0: all).
      seeds: seeds; each trains every method's imitation and fine-tuning anew.
      batch_seeds: fine-tune all seeds' (seed, goal) problems as one goal-batched program (faster on an
        accelerator; a seed's random stream then depends on the seeds beside it) instead of one seed after another.
      iterations: fine-tuning iterations per goal (a multiple of eval_every).
      eval_every: iterations between evaluations.
      iters_per_chunk: fine-tuning iterations per jitted chunk (a divisor of eval_every; 0: eval_every, one chunk per
        evaluation). The key travels in the state, so any cut gives the same run; a smaller one lets
        --stop-after-seconds stop nearer its limit.
      eval_rollouts: evaluation worlds per goal (policy means).
      imitation_steps: Adam steps of every imitation initialisation (RIL, GCBC, BC, oracle).
      imitation_chunk_steps: imitation steps per jitted chunk.
      oracle_threshold: Appendix C's epsilon.
      hiro_period: HIRO's high-level period (10).
      hiro_low_reward: HIRO's low-level reward ("euclidean" is HIRO's -||s + g - s'||).
      flat_reward: the flat baselines' compound-goal reward (`baselines.GOAL_REWARDS`).
      flat_log_std: the flat baselines' log-std at the start of fine-tuning (`FlatConfig.finetune_log_std`;
        None: the one imitation learned, about -2). Give it --finetune-log-std's value for a like-for-like
        comparison: that flag sets only the relay low level's.
      physics: "mjx": every rollout in KitchenEnv, each chunk one jitted program (the GPU path); "c": every
        method's rollouts and evaluations stepped by C MuJoCo on this machine's cores (`c_rollout`; the updates
        jitted), one (seed, goal) problem after another, as `experiments.rpl --physics c` does (the CPU path).
      physics_threads: threads stepping the C MuJoCo worlds (0: one per core; results do not depend on it).
      merge: instead of running anything, combine the methods of these compare_*.json files (runs of the same
        goals, seeds, budget, evaluation and settings, e.g. one method per process or machine) into one table and
        figure; a run of rpl_X with --high-rollout mean merges as the method rpl_X_high_mean.
      tag: output name compare_<tag>.*; empty: a hash of the settings.
      out_dir: where the outputs go.
      resume: continue the stopped or killed run of this report (the same flags): the methods in its JSON are
        kept, the method in progress restarts from its newest intact checkpoint, the others run.
      stop_after: end this invocation once it has run this many fine-tuning iterations, all methods together (a
        multiple of eval_every; 0: never), at a chunk's end, as if interrupted: --resume goes on from there.
      stop_after_seconds: end this invocation, checkpointed, at the last chunk's end that keeps it within this many
        seconds of its start (0: never): after each chunk it stops if one more, as long as that one, would end past
        it, and before a method or seed group if its longest chunk so far (a compile included) would. A piece of a
        wall-clock-limited run (a GPU call's limit) then loses no work to a kill.
      checkpoint_every: iterations between a method's checkpoints (a multiple of eval_every; 0: after every
        chunk); a --stop-after stop checkpoints whatever this says.
      progress: progress bars.
      data: play data and relabelling windows.
      ril: imitation settings (the method is set per entry).
      policy: network shape of every policy (flat ones are the low-level network).
      env: the kitchen (its episode length must cover --num-steps).
      rrf: the shared fine-tuning settings (flags without prefix: --num-rollouts, --num-steps, --delta, ...);
        the method sets variant, finetune and, for ablations, low_reward and high_period.
    """

    methods: tuple[str, ...] = ("rpl_npg", "gcbc_npg", "nearest")
    goals: tuple[str, ...] = ()
    num_goals: int = 1
    seeds: tuple[int, ...] = (0,)
    batch_seeds: bool = True
    eval_every: int = 1
    iters_per_chunk: int = 0
    imitation_steps: int = 200
    imitation_chunk_steps: int = 100
    oracle_threshold: float = 0.3
    hiro_period: int = 10
    hiro_low_reward: str = "euclidean"
    flat_reward: str = "progress"
    flat_log_std: float | None = None
    physics: str = "mjx"
    physics_threads: int = 0
    merge: tuple[str, ...] = ()
    tag: str = ""
    out_dir: str = "results"
    resume: bool = False
    stop_after: int = 0
    stop_after_seconds: float = 0.0
    checkpoint_every: int = 0
    env: KitchenConfig = KitchenConfig(episode_length=30)  # noqa: RUF009 (frozen)
    rrf: Annotated[RRFConfig, tyro.conf.OmitArgPrefixes, tyro.conf.AvoidSubcommands] = RRFConfig(  # noqa: RUF009
        num_rollouts=2, num_steps=30, demo_batch_size=32, iril_capacity=4)


_PAPER = CompareConfig(
    methods=FIG5, num_goals=0, seeds=(0, 1), iterations=300, eval_every=10, eval_rollouts=100,
    imitation_steps=20_000, imitation_chunk_steps=1_000, data=DataConfig(num_demos=400), env=KitchenConfig(),
    rrf=RRFConfig(npg=NPGConfig(delta=0.05)))
PRESETS: dict[str, CompareConfig] = {
    "tiny": CompareConfig(),
    "paper": _PAPER,
    "ablations": dataclasses.replace(_PAPER, methods=ABLATIONS),
}


def goal_names(config: CompareConfig) -> list[tuple[str, ...]]:
    names = [KR.parse_goal(g) for g in config.goals] if config.goals else [tuple(g) for g in KR.EVAL_GOALS]
    return names[: config.num_goals] if config.num_goals else names


def validate(config: CompareConfig) -> None:
    """Every check that needs no compile (ValueError / FileNotFoundError, one line)."""
    req = common.require
    if config.merge:
        req(not config.resume and not config.stop_after, "--merge runs no method: drop --resume and --stop-after")
        for path in config.merge:
            if not Path(path).is_file():
                raise FileNotFoundError(f"--merge {path}: no such file")
        read_merge(config.merge)  # refuses files of different comparisons before anything is written
        check_report_free(config)
        return
    valid = ", ".join(METHODS)
    bad = [m for m in config.methods if m not in METHODS]
    req(not bad, f"unknown method(s) {', '.join(bad)}; valid methods: {valid}")
    req(bool(config.methods), f"no methods given; valid methods: {valid}")
    req(len(set(config.methods)) == len(config.methods), f"methods repeat: {', '.join(config.methods)}")
    req(config.physics in PHYSICS, f"--physics must be one of {', '.join(PHYSICS)}, got {config.physics!r}")
    req(config.physics_threads >= 0, f"--physics-threads must be >= 0, got {config.physics_threads}")
    req(bool(config.seeds) and len(set(config.seeds)) == len(config.seeds),
        f"--seeds must be distinct and not empty, got {config.seeds}")
    req(config.num_goals >= 0, f"--num-goals must be >= 0, got {config.num_goals}")
    names = goal_names(config)
    req(bool(names) and len(set(names)) == len(names), f"goals empty or repeated: {names}")
    for name in ("iterations", "eval_every", "eval_rollouts", "imitation_steps", "imitation_chunk_steps",
                 "hiro_period"):
        req(getattr(config, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(config, name)}")
    req(config.iterations % config.eval_every == 0,
        f"--iterations ({config.iterations}) must be a multiple of --eval-every ({config.eval_every})")
    for name in ("stop_after", "checkpoint_every"):
        v = getattr(config, name)
        req(v >= 0 and v % config.eval_every == 0,
            f"--{name.replace('_', '-')} ({v}) must be 0 or a positive multiple of --eval-every ({config.eval_every})")
    per_chunk = config.iters_per_chunk
    req(per_chunk >= 0 and (per_chunk == 0 or config.eval_every % per_chunk == 0),
        f"--iters-per-chunk ({config.iters_per_chunk}) must be 0 or a divisor of --eval-every ({config.eval_every})")
    common.require_time_limit(config.stop_after_seconds)
    req(config.oracle_threshold > 0, f"--oracle-threshold must be > 0, got {config.oracle_threshold}")
    req(config.flat_reward in BL.GOAL_REWARDS,
        f"--flat-reward must be one of {', '.join(BL.GOAL_REWARDS)}, got {config.flat_reward!r}")
    req(config.hiro_low_reward in LOW_REWARDS,
        f"--hiro-low-reward must be one of {', '.join(LOW_REWARDS)}, got {config.hiro_low_reward!r}")
    req(config.env.episode_length >= config.rrf.num_steps,
        f"--env.episode-length ({config.env.episode_length}) must be >= --num-steps ({config.rrf.num_steps})")
    windows = [METHODS[m].window for m in config.methods if METHODS[m].window] + [config.data.w_low]
    req(max(windows) <= config.data.w_high,
        f"W_l up to {max(windows)} needs --data.w-high >= it, got {config.data.w_high}")
    if any(METHODS[m].variant == "iril" for m in config.methods):
        req(config.rrf.iril_capacity >= config.rrf.num_rollouts,
            f"--iril-capacity ({config.rrf.iril_capacity}) must be >= --num-rollouts ({config.rrf.num_rollouts})")
    if config.data.dataset:
        common.check_dataset("--data.dataset", config.data.dataset)
    check_report_free(config)
    check_saved_run(config)


def report_path(config: CompareConfig) -> Path:
    """The report's JSON (every curve), which --resume keeps the finished methods from."""
    return Path(config.out_dir) / f"{output_stem(config)}.json"


def checkpoint_root(config: CompareConfig) -> Path:
    """`<out-dir>/compare_<tag>.checkpoints/`: a folder per method in progress (`MethodCheckpoints`), beside the
    report; removed once every method is in the report."""
    return Path(config.out_dir) / f"{output_stem(config)}.checkpoints"


def policies_root(config: CompareConfig) -> Path:
    """`<out-dir>/compare_<tag>.policies/`: each finished method's final policies as plain policy checkpoints,
    `<method>/seed<S>/<goal slug>/` (`save_final_policies`), beside the report."""
    return Path(config.out_dir) / f"{output_stem(config)}.policies"


# The method kinds whose policies `experiments.evaluate` runs as compare evaluates them (the relay policy step with
# the method's H, or the flat one): their final policies are saved for the transfer check in other physics. HRL
# baselines (their own action rule) and nearest neighbour (replayed demos: `experiments.evaluate nearest`) are not.
SAVED_KINDS = ("rpl", "oracle", "flat")


def save_final_policies(config: CompareConfig, name: str, seeds: tuple[int, ...], policies: Any,
                        high_period: int, goals: KR.Goal) -> None:
    """Method `name`'s final policies of the seed group `seeds`, [S K] seed-major, one plain checkpoint per (seed,
    goal) under `policies_root` that `experiments.evaluate` loads alone: its meta names the goal, method, seed,
    physics and this run's settings, with the method's H as rrf.high_period, and the goal's state ([K] `goals`)."""
    names = goal_names(config)
    stored = common.to_jsonable(config)
    stored["rrf"] = {**stored["rrf"], "high_period": high_period}
    host = jax.device_get(policies)
    for i, seed in enumerate(seeds):
        for j, goal in enumerate(names):
            member = index_tree(host, i * len(names) + j)
            common.save_policy(policies_root(config) / name / f"seed{seed}" / KR.goal_slug(goal), config.iterations,
                               member, common.policy_meta(member, goal=list(goal), method=name, seed=seed,
                                                          **goal_states_meta(names, goals, only=j),
                                                          variant=METHODS[name].variant, physics=config.physics,
                                                          iteration=config.iterations, config=stored))


def fingerprint(fields: dict) -> str:
    """Hash of the settings a --resume must share with the run it continues, from a config as JSON (this run's
    `common.to_jsonable(config)`, or the "config" a report stored): every field but `_VOLATILE` and
    `_RESUME_FREE` (dotted names one level down, e.g. data.cache_dir)."""
    free = set(_VOLATILE) | set(_RESUME_FREE)
    kept = {}
    for k, v in common.without_added_defaults(fields).items():
        if k not in free:
            kept[k] = {kk: vv for kk, vv in v.items() if f"{k}.{kk}" not in free} if isinstance(v, dict) else v
    return common.config_hash(kept)


def _other_settings(path: Path, old: str | None, new: str) -> str:
    flags = ", ".join(f"--{n.replace('_', '-')}" for n in _RESUME_FREE)
    return (f"--resume: {path} was written with other settings (fingerprint {old} != {new}); only {flags} may "
            "change on resume")


def read_report(path: Path) -> dict:
    """A report's JSON ({"info", "config", "methods", ...}); ValueError (one line) if it does not read as one."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the report {path}: {' '.join(str(err).split())}") from None
    missing = [k for k in ("info", "config", "methods") if not isinstance(saved, dict) or k not in saved]
    common.require(not missing, f"the report {path} lacks {', '.join(missing)}: not a compare report")
    return saved


def check_saved_run(config: CompareConfig) -> None:
    """ValueError (one line) where what is saved of this report's run and the flags disagree; reads, writes
    nothing. --resume needs the report or a method's checkpoint to continue, written with this run's settings
    (`fingerprint`), and each method's newest checkpoint intact (methods in the report need none). Without
    --resume, a stopped run's checkpoints or its partial report (fewer methods than --methods, same settings) are
    never overwritten: pass --resume, or remove them."""
    req = common.require
    report, root = report_path(config), checkpoint_root(config)
    fp = fingerprint(common.to_jsonable(config))
    scans = {m: checkpoints.scan(root / m) for m in config.methods}
    scans = {m: s for m, s in scans.items() if s.steps}
    if not config.resume:
        req(not scans, f"{root} holds the checkpoints of a stopped run (methods {', '.join(scans)}); pass --resume "
            "to continue it, or remove that folder to start afresh (nothing was deleted)")
        try:
            saved = read_report(report) if report.is_file() else None
        except ValueError:
            saved = None  # not a report this run could continue: rewritten, as before --resume existed
        if saved is not None and fingerprint(saved["config"]) == fp:
            done = [m for m in config.methods if m in saved["methods"]]
            req(len(done) == len(config.methods), f"{report} holds {len(done)} of the {len(config.methods)} methods "
                "of a stopped run of these settings; pass --resume to continue it, or remove it to start afresh "
                "(nothing was deleted)")
        return
    saved = read_report(report) if report.is_file() else None
    if saved is None and not scans:
        raise ValueError(f"--resume: {report} does not exist and {root} holds no checkpoint, so there is nothing to "
                         "resume; give the --tag and --out-dir of the run to continue, or drop --resume to start a "
                         "fresh run")
    if saved is not None:
        old = fingerprint(saved["config"])
        req(old == fp, _other_settings(report, old, fp))
    for m, found in scans.items():
        if saved is not None and m in saved["methods"]:
            continue  # finished: its checkpoints are left from a kill just after the report, and are removed
        if found.intact is None:
            raise ValueError(f"--resume: {root / m} has no intact checkpoint to resume from: "
                             f"{checkpoints.describe_damaged(found.damaged)} (nothing was changed)")
        old = found.intact.meta.get("fingerprint")
        req(old == fp, _other_settings(root / m, old, fp))


# ------------------------------------------------------------------------------------------ report lock


def report_lock_path(config: CompareConfig) -> Path:
    """The lock file of the report a run writes: one per report, so runs of other tags share the out-dir."""
    return Path(config.out_dir) / f".{output_stem(config)}.lock"


def report_holder(config: CompareConfig) -> str | None:
    """Who holds the lock of the report `config` writes ("process 123 on host h since ..."), or None when it is
    free (`common.lock_holder`)."""
    return common.lock_holder(report_lock_path(config))


def _in_use(config: CompareConfig, holder: str) -> str:
    stem = output_stem(config)
    return (f"{Path(config.out_dir) / stem}.* is being written by {holder}; wait for it to end or choose another "
            f"--tag or --out-dir (lock file {report_lock_path(config)})")


def check_report_free(config: CompareConfig) -> None:
    """ValueError (one line naming the other process) when a live run writes the report `config` would write."""
    holder = report_holder(config)
    common.require(holder is None, _in_use(config, holder))


class ReportLock:
    """An exclusive flock on `report_lock_path` held while a run writes its report; a context manager. Released,
    the lock file is removed (while still locked: a run that opened it meanwhile finds it gone and retries on a new
    file, so two runs never hold two files of one name); one left by a killed run blocks nothing."""

    def __init__(self, config: CompareConfig, tries: int = 20):
        import fcntl

        path = report_lock_path(config)
        path.parent.mkdir(parents=True, exist_ok=True)
        for attempt in range(tries):
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:  # held, or another process's probe for an instant
                os.close(fd)
                if attempt == tries - 1:
                    raise common.RunDirInUse(_in_use(config, common.lock_text(path))) from None
                time.sleep(0.05)
                continue
            try:
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # removed by the run that held it, after we opened it: lock the new file
        else:
            raise common.RunDirInUse(_in_use(config, common.lock_text(path)))
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} on host {os.uname().nodename} since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n".encode())
        self._fd, self.path = fd, path

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self._fd)  # drops the flock
            self._fd = None

    def __enter__(self) -> ReportLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _kept(config: CompareConfig, finished: list[str]) -> str:
    n = len(config.methods)
    if not finished:
        return f"none of the {n} methods finished"
    return f"{len(finished)} of {n} methods finished ({', '.join(finished)}), in {report_path(config)}"


def interrupted_message(config: CompareConfig, finished: list[str], position: Position) -> str:
    """The line an interrupted run prints: where it was, the methods it finished (in its report), where the method
    in progress goes on from, and how to go on."""
    if config.merge:
        return "interrupted while merging (the files merged are unchanged); run it again"
    n = len(config.methods)
    where = position.where(config, bool(finished))
    if all(m in finished for m in config.methods):
        return f"interrupted {where}; all {n} methods finished, in {report_path(config)}"
    if not finished and position.checkpoint is None:
        return (f"interrupted {where}, before any of the {n} methods finished or was checkpointed; start it again "
                "without --resume")
    return f"interrupted {where}; {_kept(config, finished)}; continue with --resume{position.restart(config)}"


def resume_command() -> str:
    """This process's command with --resume: the one that goes on where it stopped."""
    import shlex

    command = common.command_line()
    return command if "--resume" in shlex.split(command) else f"{command} --resume"


def stopped_message(config: CompareConfig, finished: list[str], where: str, counted: bool = True) -> str:
    """The line a run ended by --stop-after (`counted`) or --stop-after-seconds prints: where it stopped, what is
    kept, the command that goes on."""
    why = (f"--stop-after {config.stop_after}" if counted else
           f"--stop-after-seconds {config.stop_after_seconds:g}: one more chunk would end past it")
    return f"stopped {where} ({why}); {_kept(config, finished)}; continue with --resume: {resume_command()}"


# --------------------------------------------------------------------------------------------- resuming


def seed_groups(config: CompareConfig) -> list[tuple[int, ...]]:
    """The seed groups a method fine-tunes one after another: all seeds in one program (--batch-seeds), else
    each seed alone."""
    return [tuple(config.seeds)] if config.batch_seeds else [(seed,) for seed in config.seeds]


def fine_tunes(name: str) -> bool:
    """Whether method `name` trains (nearest neighbour replays demos: no iterations, nothing to checkpoint)."""
    return METHODS[name].kind != "nearest"


class StopAfter:
    """This invocation's limits: --stop-after's count (the fine-tuning iterations it has run, all methods together)
    and --stop-after-seconds' `deadline` (a time.time(); 0: none), with the longest chunk seen so far."""

    def __init__(self, limit: int, deadline: float = 0.0):
        self.limit, self.done, self.deadline, self.longest = limit, 0, deadline, 0.0

    def counted(self) -> bool:
        return bool(self.limit) and self.done >= self.limit

    def reached(self) -> bool:
        """Whether to stop before a new method or seed group: the count is reached, or its first chunk (a compile
        included), taking as long as the longest so far, would end past the deadline."""
        return self.counted() or bool(self.deadline and self.longest and time.time() + self.longest > self.deadline)


@dataclasses.dataclass
class Position:
    """How far this invocation got, for the line a stopped or interrupted run ends with.

    Attributes:
      method: the method in progress (None: between methods).
      seeds: its seed group in progress.
      iteration: that group's iterations done (None: none yet, in this invocation or a checkpoint).
      checkpoint: (seeds, iteration) of the method's newest checkpoint, None if it has none.
    """

    method: str | None = None
    seeds: tuple[int, ...] = ()
    iteration: int | None = None
    checkpoint: tuple[tuple[int, ...], int] | None = None

    @staticmethod
    def _seed(config: CompareConfig, seeds: tuple[int, ...]) -> str:
        return f" (seed {seeds[0]})" if len(seed_groups(config)) > 1 else ""

    def where(self, config: CompareConfig, finished: bool, before: bool = False) -> str:
        if self.method is None:
            return "after its last method" if finished else "before the first method"
        if before:
            return f"before method {self.method}{self._seed(config, self.seeds)}"
        if self.iteration is None:
            return f"in method {self.method}{self._seed(config, self.seeds)}"
        return (f"in method {self.method}{self._seed(config, self.seeds)} after iteration {self.iteration} of "
                f"{config.iterations}")

    def restart(self, config: CompareConfig) -> str:
        """Where a resume takes the method in progress up again, when that is not where it is now."""
        if self.method is None or self.checkpoint == (self.seeds, self.iteration):
            return ""
        if self.checkpoint is None:
            return f" (method {self.method} from its start)"
        seeds, it = self.checkpoint
        return f" (method {self.method} from its checkpoint of iteration {it}{self._seed(config, seeds)})"


def _seed_result_of(saved: dict) -> dict:
    """One seed's results as `run_method` returns them, from their JSON (a checkpoint's meta)."""
    return {"points": saved["points"], "seconds": saved["seconds"], "info": saved["info"],
            "curves": {k: np.asarray(v, np.float64) for k, v in saved["curves"].items()}}


class MethodCheckpoints:
    """One method's checkpoints, `<checkpoint_root>/<method>/` (`common.Checkpointer`, the newest
    `KEEP_CHECKPOINTS` kept), and what --resume reads of them.

    Step g I + i (I = --iterations) is seed group g of `seed_groups` after its iteration i. With 0 < i < I it holds
    the group's `DriverState` (the part `Runner.store` keeps) as its train_state, and in its meta the curves so far:
    the groups before g whole ("done", per seed as `run_method` returns them) and g's evaluations and training
    success up to i, with the seconds spent. With i = I (written at a group's end when another group follows) group
    g is done too, and there is no train_state. The policy item holds the members' policies. The meta's fingerprint,
    commit and device say which settings, code and device wrote it (the last two joined over the invocations).

    Args:
      config: the run's settings.
      name: the method.
      fingerprint: the run's `fingerprint`.
      position: the invocation's `Position`, told of the checkpoint a resume starts from and of every save.
    """

    def __init__(self, config: CompareConfig, name: str, fingerprint: str, position: Position):
        self.directory = checkpoint_root(config) / name
        self.config, self.name, self.fingerprint, self.position = config, name, fingerprint, position
        self._ckpt: common.Checkpointer | None = None
        latest = common.checkpoint_meta(self.directory) if config.resume else None
        self.meta = latest[1] if latest else None  # the newest intact checkpoint's: where a resume goes on
        self.done = [_seed_result_of(r) for r in self.meta["done"]] if self.meta else []
        self.seen = {"commit": common.git_commit(), "device": jax.devices()[0].device_kind}
        if self.meta:
            self.seen = {k: _union([self.meta[k], v]) for k, v in self.seen.items()}
            position.checkpoint = (tuple(self.meta["seeds"]), self.meta["iteration"])

    def first_group(self) -> int:
        """The first seed group not done."""
        return len(self.done) // len(seed_groups(self.config)[0])

    def resumes(self, group: int) -> bool:
        """Whether seed group `group` goes on from a checkpoint part-way."""
        return self.meta is not None and self.meta["group"] == group and self.meta["iteration"] < self.config.iterations

    def restore(self, fresh: DriverState, store: Callable,
                restore: Callable) -> tuple[int, DriverState, list, list, float]:
        """(iteration, state, evaluations, training success, seconds) of the group `resumes` names: the newest intact
        checkpoint's train_state, shaped like store(fresh), with what `store` left out taken from `fresh`."""
        template = fresh.replace(rrf=store(fresh.rrf))
        _, got, meta = self._open().restore_train_state(template)
        evals = [{k: np.asarray(v, np.float64) for k, v in e.items()} for e in meta["evals"]]
        train = [np.asarray(t, np.float64) for t in meta["train"]]
        return meta["iteration"], got.replace(rrf=restore(got.rrf, fresh.rrf)), evals, train, float(meta["seconds"])

    def save(self, group: int, seeds: tuple[int, ...], iteration: int, policy: Any, state: DriverState | None,
             evals: list = (), train: list = (), seconds: float = 0.0) -> None:
        """Write step group I + iteration (see the class); `state` None at a group's end."""
        meta = {"kind": "compare_method", "method": self.name, "fingerprint": self.fingerprint, "group": group,
                "seeds": list(seeds), "iteration": iteration, "done": self.done, "evals": list(evals),
                "train": list(train), "seconds": seconds, **self.seen}
        self._open().save(group * self.config.iterations + iteration, jax.device_get(policy), meta,
                          train_state=None if state is None else jax.device_get(state))
        self.position.checkpoint = (tuple(seeds), iteration)

    def finish_group(self, group: int, seeds: tuple[int, ...], policy: Any, results: list[dict]) -> None:
        """Seed group `group` is done with `results` (per seed); checkpointed when another group follows."""
        self.done = self.done + results
        if group < len(seed_groups(self.config)) - 1:
            self.save(group, seeds, self.config.iterations, policy, None)

    def _open(self) -> common.Checkpointer:
        if self._ckpt is None:  # on first use: a method that never saves leaves no folder
            self._ckpt = common.Checkpointer(self.directory, keep=KEEP_CHECKPOINTS)
        return self._ckpt

    def close(self) -> None:
        if self._ckpt is not None:
            self._ckpt.close()
            self._ckpt = None

    def remove(self) -> None:
        """Delete the folder: the method is in the report."""
        self.close()
        remove_method_checkpoints(self.config, self.name)


def remove_method_checkpoints(config: CompareConfig, name: str) -> None:
    """Delete method `name`'s checkpoints (it is in the report), and `checkpoint_root` once it is empty."""
    root = checkpoint_root(config)
    shutil.rmtree(root / name, ignore_errors=True)
    if root.is_dir() and not any(root.iterdir()):
        root.rmdir()


# ------------------------------------------------------------------------------------- running a method


def _concat(trees: list) -> Any:
    """Trees with a leading [K] axis each -> one tree [len(trees) K] (seed-major)."""
    return trees[0] if len(trees) == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *trees)


def run_method(name: str, ctx: Context, seeds: tuple[int, ...], saved: MethodCheckpoints | None = None,
               group: int = 0, stop: StopAfter | None = None, position: Position | None = None) -> list[dict] | None:
    """Fine-tune (or just evaluate) one method on every goal for `seeds` together: one curves dict per seed,
    [K, P] / [K, I].

    All (seed, goal) problems are one goal-batched program of S K members (`--batch-seeds`, the default with more
    than one seed): an accelerator runs S K x B worlds in little more time than K x B. Each seed keeps its own
    imitation initialisation and baselines; the iteration and evaluation keys come from the first seed's stream
    and the member index, so a seed's numbers depend on which seeds run beside it (not on the method: every
    method uses the same keys). With `--no-batch-seeds` each seed runs alone from its own stream, as one
    `--seeds` entry of a separate run would.

    With `saved` (the method's checkpoints; `seeds` its seed group number `group`) the group goes on from its
    checkpoint where it has one, and is checkpointed every --checkpoint-every iterations, where `stop` (--stop-after)
    ends it (returning None) and at its end when another group follows; `position` follows its iterations.
    """
    c = ctx.config
    per_chunk = c.iters_per_chunk or c.eval_every  # fine-tuning iterations per jitted chunk
    t0 = time.time()
    position = Position(name) if position is None else position
    position.seeds, position.iteration = tuple(seeds), None
    runners = [build_runner(name, ctx, seed) for seed in seeds]
    runner, k = runners[0], ctx.goals.state.shape[0]
    goals = _concat([ctx.goals] * len(seeds))
    states = None if runner.states is None else _concat([r.states for r in runners])
    if runner.states is None:  # nothing trained (nearest neighbour): the seeds' fixed policies, stacked once
        fixed = _concat([r.policy(None) for r in runners])
        policy = lambda _: fixed  # noqa: E731
    else:
        policy = runner.policy
    # A method's programs depend on its settings and batch size only (the seeds are in the states and keys), so a
    # later call with as many members reuses the jitted chunk and evaluation: no retrace, no recompile.
    if name not in ctx.programs and c.physics == "c":
        chunk = None
        if runner.update is not None:
            chunk = host_chunk(ctx.env, runner.update, per_chunk, c.rrf.num_rollouts, c.rrf.num_steps,
                               runner.high_period, roll_key=runner.roll_key, sample_of=runner.sample_of,
                               num_threads=c.physics_threads, members=True, high_mean=runner.high_mean)
        ctx.programs[name] = (chunk, make_goal_eval_c(ctx.env, runner.act, c.eval_rollouts))
    if name not in ctx.programs:
        chunk = None
        if runner.iteration is not None:
            chunk = jax.jit(make_chunk(make_goal_batched(runner.iteration), per_chunk), donate_argnums=0)
        ctx.programs[name] = (chunk, make_goal_eval(runner.rollout, c.eval_rollouts))
    chunk, evaluate = ctx.programs[name]
    eval_root = jax.random.fold_in(jax.random.PRNGKey(seeds[0]), 0x5EED)  # the same keys for every method

    def eval_at(point: int, states) -> dict:
        host = jax.device_get(evaluate(policy(states), goals, jax.random.fold_in(eval_root, point)))
        return {k.split("/")[1]: np.asarray(v, np.float64) for k, v in host.items()}

    points = list(range(0, c.iterations + 1, c.eval_every))
    ds = None if chunk is None else DriverState(rrf=states, key=jax.random.fold_in(jax.random.PRNGKey(seeds[0]), 2))
    if chunk is not None and saved is not None and saved.resumes(group):
        it, ds, evals, train, before = saved.restore(ds, runner.store, runner.restore)
        position.iteration = it
    else:
        it, evals, train, before = 0, [eval_at(0, states)], [], 0.0
    if chunk is not None:
        label = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))}"
        bar = common.Progress(c.iterations, desc=f"{name} {label}", initial=it, disable=not c.progress)
        # --stop-after counts all methods together: what is left of it when this method starts
        left = stop.limit - stop.done if stop is not None and stop.limit else 0

        def on_chunk(it, ds, metrics, seconds, checkpoint):
            train.append(np.asarray(jax.device_get(metrics[runner.train_success]), np.float64))  # [C, S K]
            if it % c.eval_every == 0:
                evals.append(eval_at(it, ds.rrf))
            position.iteration = it
            bar.update(per_chunk, {"eval/success": float(evals[-1]["success"].mean())})
            if stop is not None:
                stop.done += per_chunk
                stop.longest = max(stop.longest, seconds)
            if saved is not None and it < c.iterations and checkpoint:
                saved.save(group, seeds, it, policy(ds.rrf), ds.replace(rrf=runner.store(ds.rrf)), evals, train,
                           before + time.time() - t0)

        try:
            ds, it, stopped = run_chunks(chunk, ds, it, c.iterations, per_chunk, on_chunk,
                                         checkpoint_every=c.checkpoint_every or c.eval_every, stop_after=left,
                                         checkpoint_on_stop=True, deadline=stop.deadline if stop is not None else 0.0)
        finally:  # an interruption too: the bar's line ends before the message
            bar.close()
        if stopped:
            return None
    else:
        evals += [eval_at(p, None) for p in points[1:]]
    curves = {key: np.stack([e[key] for e in evals], axis=1) for key in evals[0]}  # [S K, P]
    curves["train_success"] = (np.concatenate(train, axis=0).T if train
                               else np.full((len(goals.state), 0), np.nan))  # [S K, I]
    seconds = (before + time.time() - t0) / len(seeds)
    results = [{"points": points, "curves": {key: v[i * k:(i + 1) * k] for key, v in curves.items()},
                "seconds": seconds, "info": r.info} for i, r in enumerate(runners)]
    final = policy(states if ds is None else ds.rrf)
    if METHODS[name].kind in SAVED_KINDS:
        save_final_policies(c, name, tuple(seeds), final, runner.high_period or c.rrf.high_period, ctx.goals)
    if saved is not None and chunk is not None:
        saved.finish_group(group, seeds, final, results)
    return results


def main(config: CompareConfig, env: Any = None) -> dict:
    """Validate, lock the report (a second run writing it fails in one line naming this process) and run the
    comparison (`_run`) or the merge; `env` replaces KitchenEnv(config.env) (any env of the same protocol; tests).
    Ctrl-C or SIGTERM end it with one line on stderr, the methods finished, where the method in progress goes on
    from and how to go on, and the shell's status of the signal (130 for SIGINT, 143 for SIGTERM) instead of a
    traceback."""
    validate(config)
    common.git_commit()  # the commit of the code this process imported (read once)
    try:
        lock = ReportLock(config)
    except common.RunDirInUse as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    finished, position = [], Position()
    try:
        with lock, common.signals_raise():
            if config.merge:
                return merge(config)
            return _run(config, env, finished, position)
    except KeyboardInterrupt as err:
        common.interrupted_exit(err, interrupted_message(config, finished, position))


def _run(config: CompareConfig, env: Any, finished: list[str], position: Position) -> dict:
    """The comparison of `main`, its report locked; `finished` and `position` follow the methods.

    With --resume the methods of the report are kept (not run again) and the method in progress goes on from its
    newest intact checkpoint (`MethodCheckpoints`); with --stop-after the run ends once it has run that many
    fine-tuning iterations, before the next chunk or the next method that fine-tunes, with one line
    (`stopped_message`), and returns {"stopped_at": {"method", "iteration"}, "results"}."""
    t_start = time.time()
    log = print
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    names = goal_names(config)
    fp = fingerprint(common.to_jsonable(config))
    results, earlier = {}, {"commit": "", "device": "", "seconds": 0.0}  # earlier invocations' (--resume)
    if config.resume and report_path(config).is_file():
        report = read_report(report_path(config))
        results = {m: _results_of(report["methods"][m]) for m in config.methods if m in report["methods"]}
        earlier = {k: report["info"].get(k, v) for k, v in earlier.items()}
        finished.extend(results)
        for name in results:  # in the report: checkpoints left by a kill just after writing it are done with
            remove_method_checkpoints(config, name)
        log(f"resuming {report_path(config)}: {len(results)} of {len(config.methods)} methods in it"
            + (f" ({', '.join(results)})" if results else ""))
    relay, play, version, _ = load_relay_data(config.data, log=log)
    env = KitchenEnv(config.env) if env is None else env
    goals = make_goals(names, play, config.data.goal_state, log=log)
    ctx = Context(config, env, goals, relay, play, log=log)
    limit = config.stop_after_seconds
    stop, groups = StopAfter(config.stop_after, t_start + limit if limit else 0.0), seed_groups(config)

    def stopped(where: str) -> dict:
        log(stopped_message(config, finished, where, counted=stop.counted()))
        return {"stopped_at": {"method": position.method, "iteration": position.iteration or 0},
                "results": results}

    paths = None
    for name in config.methods:
        if name in results:
            continue
        position.method, position.checkpoint = name, None
        saved = MethodCheckpoints(config, name, fp, position) if fine_tunes(name) else None
        per_seed = list(saved.done) if saved else []
        if saved and saved.meta:
            it, seed = saved.meta["iteration"], saved.meta["seeds"][0]
            at = f"seed {seed} done" if it == config.iterations else f"iteration {it}" + (
                f" of seed {seed}" if len(groups) > 1 else "")
            log(f"resuming {name} from {saved.directory} ({at})")
            earlier.update({k: _union(t for t in (earlier[k], v) if t) for k, v in saved.seen.items()})
        try:
            for g in range(saved.first_group() if saved else 0, len(groups)):
                if fine_tunes(name) and stop.reached():
                    position.seeds, position.iteration = groups[g], None
                    return stopped(position.where(config, bool(finished), before=True))
                out = run_method(name, ctx, groups[g], saved, g, stop, position)
                if out is None:
                    return stopped(position.where(config, bool(finished)))
                per_seed += out
        finally:
            if saved:
                saved.close()
        results[name] = aggregate(per_seed)
        r = results[name]
        log(f"{name}: success {100 * r['success_mean'][0]:.1f} % -> {100 * r['success_mean'][-1]:.1f} % "
            f"({r['seconds']:.0f}s)")
        info = _info(config, names, version, play.num, t_start, len(results), earlier)
        paths, text = write_report(config, results, info)  # after every method: a killed run keeps what it finished
        finished.append(name)
        if saved:
            saved.remove()  # in the report now
    position.method = None
    if paths is None:  # every method was in the report already: written again, its numbers as they were
        info = _info(config, names, version, play.num, t_start, len(results), earlier)
        paths, text = write_report(config, results, info)
    log(text)
    log(f"wrote {paths['md']}, {paths['png']} and {paths['json']}")
    return {"results": results, "info": info, "paths": paths}


def cli(args: list[str] | None = None):
    return common.run_preset_cli(main, CompareConfig, validate, PRESETS, "tiny",
                                 f"RPL vs the fine-tuning baselines; methods: {', '.join(METHODS)}", args)


if __name__ == "__main__":
    cli()
