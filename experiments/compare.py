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
fine-tuned at once (`multigoal.make_goal_batched`, one jitted chunk of `--eval-every` iterations).

Methods (`METHODS`): the RPL variants (rpl_npg, rpl_dapg, rpl_iril); flat fine-tuning (bc_npg, gcbc_npg,
dapg_bc, dapg_gcbc); oracle-segmentation hierarchical imitation + RRF (oracle); on-policy HIRO from scratch
(hiro); pre-train-low-level (pretrain_low); nearest neighbour (nearest); the window ablation rpl_w15, rpl_w30,
rpl_w60, rpl_w120 (W_l of imitation and the high-level period of fine-tuning) and the reward ablation
rpl_sparse, rpl_euclidean, rpl_elementwise (Appendix B) and rpl_sparse_end (the sparse reward paid only at each
segment's last step, `RRFConfig.low_reward_timing`; not in the paper).

Writes `<out-dir>/compare_<tag>.md` (summary table), `.png` (success and step completion vs iteration: mean and
+- one std over goals x seeds) and `.json` (every curve), each with the command and the commit, after every
method (a run killed part-way keeps the methods it finished). Methods run in separate processes or on separate
machines (same goals, seeds, budget, evaluation and data) are combined into one report by `--merge`.

A run holds a lock on its report (`<out-dir>/.compare_<tag>.lock`, removed when it ends): a second run writing
the same report fails in one line naming the first's pid, while runs of other tags share the out-dir freely (the
kernel drops the lock of a killed process). Ctrl-C or SIGTERM end a run with one line saying which methods it
finished and how to go on (exit status 130 / 143); there is no --resume: run the methods it did not finish (their
report gets a name of its own) and `--merge` the two reports.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from experiments import common  # sets XLA's CPU flags; importing jax starts no backend yet
from experiments.finetune_config import ExperimentConfig
from experiments.datasets import DataConfig, load_relay_data, make_goals
from experiments.evaluation import evaluate_act_c
from experiments.training import train_imitation
from rpl_jax.train import DriverState, make_chunk, make_host_chunk
from rpl_jax import baselines as BL
from rpl_jax import c_rollout
from rpl_jax import goals as G
from rpl_jax import multigoal as MG
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv
from rpl_jax.networks import init_hierarchical
from rpl_jax.npg import NPGConfig
from rpl_jax.relabel import make_relay_data
from rpl_jax.rollout import flat_rollout, hierarchical_rollout
from rpl_jax.rrf import LOW_REWARDS, RRFConfig, make_rrf
from rpl_jax.rrf import rollout_key as rrf_rollout_key

_VOLATILE = ("progress", "out_dir", "tag", "merge")
# What runs must share to be merged into one table: the same comparison, apart from the methods.
_MERGE_KEYS = ("seeds", "batch_seeds", "goals", "iterations", "num_rollouts", "num_steps", "eval_rollouts",
               "imitation_steps", "data_version", "physics")
_MERGE_DEFAULTS = {"physics": "mjx"}
# Config fields runs of one comparison may differ in (where and how they ran, which methods, how often they were
# evaluated); every other setting (reset noise, fine-tuning flags, networks, ...) must be equal.
_MERGE_FREE = _VOLATILE + ("methods", "physics_threads", "eval_every", "data.dataset", "data.cache_dir")
# The shared fine-tuning settings the flat and hierarchical baselines read (the relay methods read all of them).
_RRF_READ = {
    "flat": ("rrf.eps", "rrf.num_rollouts", "rrf.num_steps", "rrf.demo_batch_size", "rrf.npg."),
    "hrl": ("rrf.eps", "rrf.num_rollouts", "rrf.num_steps", "rrf.low_reward", "rrf.high_reward", "rrf.high_period",
            "rrf.npg.", "rrf.npg_high"),
}
PHYSICS = ("mjx", "c")


@dataclasses.dataclass(frozen=True)
class Method:
    """One entry of the comparison.

    Attributes:
      kind: "rpl" (imitation -> RRF), "flat", "oracle", "hrl" (HIRO / pre-train-low) or "nearest".
      label: what the table calls it.
      imitation: the `ril` method of the initialisation ("ril", "gcbc", "gcbc_relabel"; "" none).
      variant: RRF / flat variant.
      low_reward: RRF low-level reward (None: the shared --low-reward).
      low_reward_timing: when it is paid (None: the shared --low-reward-timing).
      window: W_l of imitation and H of fine-tuning (None: --data.w-low and --high-period).
      relabel: flat DAPG demo tuples relabelled (GCBC) or with the demo's final state (BC).
      relative_goals, finetune: `baselines.HRLConfig` fields.
      high_rollout: `RRFConfig.high_rollout` of a relay method (None: the shared --high-rollout).
    """

    kind: str
    label: str
    imitation: str = "ril"
    variant: str = "npg"
    low_reward: str | None = None
    low_reward_timing: str | None = None
    window: int | None = None
    relabel: bool = True
    relative_goals: bool = False
    finetune: str = "both"
    high_rollout: str | None = None


WINDOWS = (15, 30, 60, 120)
METHODS: dict[str, Method] = {
    "rpl_npg": Method("rpl", "NPG-RPL"),
    "rpl_dapg": Method("rpl", "DAPG-RPL", variant="dapg"),
    "rpl_iril": Method("rpl", "IRIL-RPL", variant="iril"),
    "bc_npg": Method("flat", "BC + NPG", imitation="gcbc", relabel=False),
    "gcbc_npg": Method("flat", "GCBC + NPG", imitation="gcbc_relabel"),
    "dapg_bc": Method("flat", "DAPG-BC", imitation="gcbc", variant="dapg", relabel=False),
    "dapg_gcbc": Method("flat", "DAPG-GCBC", imitation="gcbc_relabel", variant="dapg"),
    "oracle": Method("oracle", "oracle segmentation + RRF", imitation="oracle"),
    "hiro": Method("hrl", "HIRO (NPG, from scratch)", imitation="", relative_goals=True, finetune="both"),
    "pretrain_low": Method("hrl", "pre-train low level", relative_goals=False, finetune="high"),
    "nearest": Method("nearest", "nearest neighbour (open loop)", imitation=""),
    **{f"rpl_w{w}": Method("rpl", f"NPG-RPL, W_l = {w}", window=w) for w in WINDOWS},
    **{f"rpl_{r}": Method("rpl", f"NPG-RPL, {r} reward", low_reward=r) for r in LOW_REWARDS},
    "rpl_sparse_end": Method("rpl", "NPG-RPL, sparse reward at segment ends", low_reward="sparse",
                             low_reward_timing="segment_end"),
}
# Our departure (not in the paper): the fixed high level proposes its mean subgoal in the training rollouts.
METHODS.update({f"{n}_high_mean": dataclasses.replace(METHODS[n], label=f"{METHODS[n].label}, high-level mean in "
                                                      "rollouts", high_rollout="mean")
                for n in ("rpl_npg", "rpl_dapg", "rpl_iril")})
FIG5 = ("rpl_npg", "rpl_dapg", "rpl_iril", "bc_npg", "gcbc_npg", "dapg_bc", "dapg_gcbc", "oracle", "hiro",
        "pretrain_low", "nearest")
ABLATIONS = tuple(f"rpl_w{w}" for w in WINDOWS) + tuple(f"rpl_{r}" for r in LOW_REWARDS) + ("rpl_sparse_end",)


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
      eval_every: iterations between evaluations (one jitted chunk each).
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
    env: KitchenConfig = KitchenConfig(episode_length=30)  # noqa: RUF009 (frozen)
    rrf: Annotated[RRFConfig, tyro.conf.OmitArgPrefixes, tyro.conf.AvoidSubcommands] = RRFConfig(  # noqa: RUF009
        num_rollouts=2, num_steps=30, demo_batch_size=32, iril_capacity=4)


_PAPER = CompareConfig(
    methods=FIG5, num_goals=0, seeds=(0, 1), iterations=200, eval_every=10, eval_rollouts=100,
    imitation_steps=20_000, imitation_chunk_steps=1_000, data=DataConfig(num_demos=400), env=KitchenConfig(),
    rrf=RRFConfig(npg=NPGConfig(delta=0.05)))
PRESETS: dict[str, CompareConfig] = {
    "tiny": CompareConfig(),
    "paper": _PAPER,
    "ablations": dataclasses.replace(_PAPER, methods=ABLATIONS),
}


def goal_names(config: CompareConfig) -> list[tuple[str, ...]]:
    names = [G.parse_goal(g) for g in config.goals] if config.goals else [tuple(g) for g in G.EVAL_GOALS]
    return names[: config.num_goals] if config.num_goals else names


def validate(config: CompareConfig) -> None:
    """Every check that needs no compile (ValueError / FileNotFoundError, one line)."""
    req = common.require
    if config.merge:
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


def output_stem(config: CompareConfig) -> str:
    if config.tag:
        return f"compare_{config.tag}"
    fields = {k: v for k, v in common.without_added_defaults(common.to_jsonable(config)).items() if k not in _VOLATILE}
    return f"compare_{common.config_hash(fields, length=8)}"


# ------------------------------------------------------------------------------------------ report lock


def report_lock_path(config: CompareConfig) -> Path:
    """The lock file of the report a run writes: one per report, so runs of other tags share the out-dir."""
    return Path(config.out_dir) / f".{output_stem(config)}.lock"


def _holder_text(path: Path) -> str:
    try:
        text = " ".join(path.read_text().split())
    except OSError:
        text = ""
    return text or "another process"


def report_holder(config: CompareConfig) -> str | None:
    """Who holds the lock of the report `config` writes ("process 123 on host h since ..."), or None when it is
    free (as `common.run_dir_holder`: a shared flock for an instant, nothing changed)."""
    import fcntl

    path = report_lock_path(config)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder_text(path)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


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
                    raise common.RunDirInUse(_in_use(config, _holder_text(path))) from None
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
            raise common.RunDirInUse(_in_use(config, _holder_text(path)))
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


def interrupted_message(config: CompareConfig, finished: list[str], current: str | None) -> str:
    """The line an interrupted run prints: the methods it finished (in its report) and how to go on."""
    if config.merge:
        return "interrupted while merging (the files merged are unchanged); run it again"
    n = len(config.methods)
    todo = [m for m in config.methods if m not in finished]
    where = f"in method {current}" if current else "after its last method" if finished else "before the first method"
    if not finished:
        return (f"interrupted {where}, before any of the {n} methods finished (compare has no --resume); run it "
                "again")
    report = f"{Path(config.out_dir) / output_stem(config)}.json"
    if not todo:
        return f"interrupted {where}; all {n} methods finished, in {report}"
    return (f"interrupted {where}; {len(finished)} of {n} methods finished ({', '.join(finished)}), in {report}; "
            f"compare has no --resume: run the others (--methods {' '.join(todo)}) and --merge the two reports")


# --------------------------------------------------------------------------------------------- runners


@dataclasses.dataclass
class Runner:
    """One method on K goals and one seed.

    Attributes:
      states: training states [K] (None: nothing is trained).
      iteration: one goal's (state, key) -> (state, metrics), or None.
      policy: states -> what `rollout` acts with, [K] leading axis.
      rollout: (policy of one goal, key, goal [R]) -> deterministic `Rollout`.
      train_success: the metric of the training rollouts' success.
      info: what to report about the run (e.g. the oracle period).
      update: (state, rollout, key) -> (state, metrics): `iteration` after its rollout, given the same
        iteration key (the C MuJoCo path).
      roll_key: iteration key -> the key `iteration` makes its rollout with.
      act: `c_rollout`'s act function of the deterministic rollout (C MuJoCo evaluation), jitted (numpy for
        the replay), or None.
      sample_of: params -> one world's sampling act (`c_rollout.sample_step`'s act_of; None: the relay policy's).
      high_period: the rollouts' H (0: a flat policy).
      high_mean: the relay high level proposes its mean in the training rollouts (`RRFConfig.high_rollout`).
    """

    states: Any
    iteration: Callable | None
    policy: Callable
    rollout: Callable
    train_success: str = ""
    info: dict = dataclasses.field(default_factory=dict)
    update: Callable | None = None
    roll_key: Callable = BL.rollout_key
    act: Callable | None = None
    sample_of: Callable | None = None
    high_period: int = 0
    high_mean: bool = False


class Context:
    """What the runners share within one `main`: env, goals, data, and the imitation initialisations."""

    def __init__(self, config: CompareConfig, env: Any, goals: G.Goal, relay, play, log=print):
        self.config, self.env, self.goals, self.play, self.log = config, env, goals, play, log
        self._relay = {config.data.w_low: relay}
        self._imitation: dict = {}
        self.programs: dict = {}  # method -> (jitted chunk or None, jitted evaluation), shared by the seeds

    @property
    def imitations(self) -> dict:
        """The imitation initialisations trained so far: {(method, seed, W_l): params (oracle: (params, data))}."""
        return dict(self._imitation)

    def relay(self, w_low: int | None = None):
        w = self.config.data.w_low if w_low is None else w_low
        if w not in self._relay:
            p = self.play
            self._relay[w] = make_relay_data(p.states, p.actions, p.lengths, w_low=w, w_high=self.config.data.w_high)
        return self._relay[w]

    def imitation(self, method: str, seed: int, w_low: int | None = None):
        """The imitation policy of (method, seed, W_l), trained on first use."""
        key = (method, seed, self.config.data.w_low if w_low is None else w_low)
        if key not in self._imitation:
            c = self.config
            t0 = time.time()
            k = jax.random.fold_in(jax.random.PRNGKey(seed), 11)
            if method == "oracle":
                data = BL.make_oracle_data(self.relay(w_low), c.oracle_threshold)
                init, train_chunk = BL.make_oracle_ril(c.ril.decaying_over(c.imitation_steps), c.policy)
                chunk = jax.jit(train_chunk, static_argnames="num_steps", donate_argnums=0)
                k_init, k_train = jax.random.split(k)
                state, done = jax.jit(init)(k_init, data), 0
                while done < c.imitation_steps:
                    n = min(c.imitation_chunk_steps, c.imitation_steps - done)
                    state, _ = chunk(state, data, jax.random.fold_in(k_train, done), num_steps=n)
                    done += n
                self._imitation[key] = (state.params, data)
            else:
                params, _ = train_imitation(dataclasses.replace(c.ril, method=method), c.policy, self.relay(w_low), k,
                                            c.imitation_steps, c.imitation_chunk_steps, progress=c.progress)
                self._imitation[key] = params
            self.log(f"imitation {method} (seed {seed}, W_l {key[2]}): {time.time() - t0:.0f}s")
        return self._imitation[key]


def _stack_inits(init, key: jax.Array, goals: G.Goal, *args) -> Any:
    """K states init(fold_in(key, k), *args, goal=goal k), stacked (as multigoal.init_goals)."""
    k = goals.state.shape[0]
    return MG.stack_trees([init(jax.random.fold_in(key, i), *args, goal=MG.index_tree(goals, i)) for i in range(k)])


def build_runner(name: str, ctx: Context, seed: int) -> Runner:
    """The `Runner` of method `name` for one seed (trains its imitation initialisation if not done yet)."""
    m, c, env = METHODS[name], ctx.config, ctx.env
    t_len = c.rrf.num_steps
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)

    def hierarchical(h):
        return lambda p, k, g: hierarchical_rollout(env, p, k, g, t_len, h, deterministic=True)

    if m.kind in ("rpl", "oracle"):
        h = m.window or c.rrf.high_period
        low_reward = m.low_reward or c.rrf.low_reward
        timing = m.low_reward_timing or c.rrf.low_reward_timing
        if m.kind == "oracle":
            params, odata = ctx.imitation("oracle", seed)
            h = BL.oracle_period(odata, t_len)
            relay = None
        else:
            params, relay = ctx.imitation("ril", seed, m.window), ctx.relay(m.window)
        rrf_config = dataclasses.replace(c.rrf, variant=m.variant, finetune="low", low_reward=low_reward,
                                         low_reward_timing=timing, high_period=h, w_low=None, w_high=None,
                                         high_rollout=m.high_rollout or c.rrf.high_rollout)
        init, iteration, update = make_rrf(env, rrf_config)
        states = _stack_inits(init, key, ctx.goals, params, relay if rrf_config.uses_demos else None)
        return Runner(states, iteration, lambda s: s.params, hierarchical(h), "rrf/success", {"high_period": h},
                      update=update, roll_key=rrf_rollout_key, act=jax.jit(c_rollout.policy_step(True, h)),
                      high_period=h, high_mean=rrf_config.high_rollout == "mean")
    if m.kind == "flat":
        params = ctx.imitation(m.imitation, seed)
        flat_config = BL.FlatConfig(variant=m.variant, relabel=m.relabel, reward=c.flat_reward, eps=c.rrf.eps,
                                    num_rollouts=c.rrf.num_rollouts, num_steps=t_len, npg=c.rrf.npg,
                                    demo_batch_size=c.rrf.demo_batch_size, finetune_log_std=c.flat_log_std)
        init, iteration, update = BL.make_flat_finetune(env, flat_config)
        relay = ctx.relay() if m.variant == "dapg" else None
        states = _stack_inits(init, key, ctx.goals, params, relay)
        return Runner(states, iteration, lambda s: s.params,
                      lambda p, k, g: flat_rollout(env, p, k, g, t_len, deterministic=True), "flat/success",
                      update=update, act=jax.jit(c_rollout.policy_step(False)),
                      sample_of=lambda p: BL.act_fn("flat", p))
    if m.kind == "hrl":
        h = c.hiro_period if m.relative_goals else c.rrf.high_period
        if m.imitation:
            params = BL.pretrain_low_params(jax.random.fold_in(key, 7), ctx.imitation(m.imitation, seed))
        else:
            params = init_hierarchical(jax.random.fold_in(key, 7), c.policy)
        hrl_config = BL.HRLConfig(relative_goals=m.relative_goals, finetune=m.finetune,
                                  low_reward=c.hiro_low_reward if m.relative_goals else c.rrf.low_reward,
                                  high_reward=c.rrf.high_reward, eps=c.rrf.eps, num_rollouts=c.rrf.num_rollouts,
                                  num_steps=t_len, high_period=h, npg=c.rrf.npg, npg_high=c.rrf.npg_high)
        init, iteration, update = BL.make_hrl(env, hrl_config)
        states = _stack_inits(init, key, ctx.goals, params)
        rel = m.relative_goals
        kind = "relative" if rel else "hierarchical"
        return Runner(states, iteration, lambda s: s.params,
                      lambda p, k, g: BL.hrl_rollout(env, p, k, g, t_len, h, rel, deterministic=True),
                      "hrl/success", {"high_period": h}, update=update,
                      act=jax.jit(c_rollout.mean_step(lambda p: BL.act_fn(kind, p, h, deterministic=True))),
                      sample_of=lambda p: BL.act_fn(kind, p, h), high_period=h)
    if m.kind == "nearest":
        relay = ctx.relay()
        actions, index = jax.jit(jax.vmap(lambda g: BL.nearest_neighbour_actions(relay, g)))(ctx.goals)
        return Runner(None, None, lambda s: actions,
                      lambda a, k, g: BL.replay_rollout(env, a, k, g, t_len), "",
                      {"demos": [int(i) for i in np.asarray(index)]}, act=c_rollout.replay_act)
    raise ValueError(f"unknown method kind {m.kind!r}")


def make_goal_eval(rollout: Callable, num_rollouts: int) -> Callable:
    """Jitted (policies [K], goals [K], key) -> {"eval/success", "eval/success_ever", "eval/step_completion"} [K]."""
    def one(policy, goal, key):
        ro = rollout(policy, key, jax.tree.map(lambda x: jnp.broadcast_to(x, (num_rollouts,) + x.shape), goal))
        out = BL.episode_metrics(ro, "eval")
        return {k: out[k] for k in ("eval/success", "eval/success_ever", "eval/step_completion")}

    return jax.jit(lambda p, g, k: jax.vmap(one)(p, g, jax.random.split(k, g.state.shape[0])))


def make_goal_eval_c(env: Any, act: Callable, num_rollouts: int) -> Callable:
    """`make_goal_eval` in C MuJoCo: (policies [K], goals [K], key) -> the same metrics [K] as numpy, member k
    evaluated by `evaluation.evaluate_act_c` with the k-th of split(key, K) (so the seeds differ from MJX's)."""
    def evaluate(policies, goals, key):
        keys = jax.random.split(key, goals.state.shape[0])
        rows = [evaluate_act_c(env, act, jax.device_get(MG.index_tree(policies, i)), k_i,
                               MG.stack_trees([MG.index_tree(goals, i)]), num_rollouts) for i, k_i in enumerate(keys)]
        return {name: np.concatenate([r[name] for r in rows])
                for name in ("eval/success", "eval/success_ever", "eval/step_completion")}

    return evaluate


def _concat(trees: list) -> Any:
    """Trees with a leading [K] axis each -> one tree [len(trees) K] (seed-major)."""
    return trees[0] if len(trees) == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *trees)


def run_method(name: str, ctx: Context, seeds: tuple[int, ...]) -> list[dict]:
    """Fine-tune (or just evaluate) one method on every goal for `seeds` together: one curves dict per seed,
    [K, P] / [K, I].

    All (seed, goal) problems are one goal-batched program of S K members (`--batch-seeds`, the default with more
    than one seed): an accelerator runs S K x B worlds in little more time than K x B. Each seed keeps its own
    imitation initialisation and baselines; the iteration and evaluation keys come from the first seed's stream
    and the member index, so a seed's numbers depend on which seeds run beside it (not on the method: every
    method uses the same keys). With `--no-batch-seeds` each seed runs alone from its own stream, as one
    `--seeds` entry of a separate run would.
    """
    c = ctx.config
    t0 = time.time()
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
            chunk = make_host_chunk(ctx.env, runner.update, c.eval_every, c.rrf.num_rollouts, c.rrf.num_steps,
                                    runner.high_period, roll_key=runner.roll_key, sample_of=runner.sample_of,
                                    num_threads=c.physics_threads, members=True, high_mean=runner.high_mean)
        ctx.programs[name] = (chunk, make_goal_eval_c(ctx.env, runner.act, c.eval_rollouts))
    if name not in ctx.programs:
        chunk = None
        if runner.iteration is not None:
            chunk = jax.jit(make_chunk(MG.make_goal_batched(runner.iteration), c.eval_every), donate_argnums=0)
        ctx.programs[name] = (chunk, make_goal_eval(runner.rollout, c.eval_rollouts))
    chunk, evaluate = ctx.programs[name]
    eval_root = jax.random.fold_in(jax.random.PRNGKey(seeds[0]), 0x5EED)  # the same keys for every method

    def eval_at(point: int, states) -> dict:
        host = jax.device_get(evaluate(policy(states), goals, jax.random.fold_in(eval_root, point)))
        return {k.split("/")[1]: np.asarray(v, np.float64) for k, v in host.items()}

    points = list(range(0, c.iterations + 1, c.eval_every))
    evals = [eval_at(0, states)]
    train = []
    if chunk is not None:
        ds = DriverState(rrf=states, key=jax.random.fold_in(jax.random.PRNGKey(seeds[0]), 2))
        label = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))}"
        bar = common.Progress(c.iterations, desc=f"{name} {label}", disable=not c.progress)
        for point in points[1:]:
            ds, metrics = chunk(ds)
            train.append(np.asarray(jax.device_get(metrics[runner.train_success]), np.float64))  # [C, S K]
            evals.append(eval_at(point, ds.rrf))
            bar.update(c.eval_every, {"eval/success": float(evals[-1]["success"].mean())})
        bar.close()
    else:
        evals += [eval_at(p, None) for p in points[1:]]
    curves = {key: np.stack([e[key] for e in evals], axis=1) for key in evals[0]}  # [S K, P]
    curves["train_success"] = (np.concatenate(train, axis=0).T if train
                               else np.full((len(goals.state), 0), np.nan))  # [S K, I]
    seconds = (time.time() - t0) / len(seeds)
    return [{"points": points, "curves": {key: v[i * k:(i + 1) * k] for key, v in curves.items()},
             "seconds": seconds, "info": r.info} for i, r in enumerate(runners)]


# --------------------------------------------------------------------------------------------- reports


def aggregate(per_seed: list[dict]) -> dict:
    """Runs of one method over seeds -> curves [S K, P] and mean / std over goals x seeds."""
    out = {"points": per_seed[0]["points"], "seconds": float(sum(r["seconds"] for r in per_seed)),
           "info": [r["info"] for r in per_seed]}
    for k in ("success", "success_ever", "step_completion", "train_success"):
        runs = np.concatenate([r["curves"][k] for r in per_seed], axis=0)
        out[k] = runs
        out[f"{k}_mean"] = runs.mean(axis=0) if runs.size else np.zeros(runs.shape[1])
        out[f"{k}_std"] = runs.std(axis=0) if runs.size else np.zeros(runs.shape[1])
    return out


def format_table(results: dict[str, dict], info: dict) -> str:
    lines = [f"# {info['title']}", "",
             ("| method | success at iteration 0 | final success | change in success | best success | "
              "final step completion | change in step completion | last training success | seconds |"),
             "|---|---|---|---|---|---|---|---|---|"]

    def pm(r, k, i, scale=100.0, unit=" %"):
        return f"{scale * r[f'{k}_mean'][i]:.1f} +- {scale * r[f'{k}_std'][i]:.1f}{unit}"

    def change(r, k, scale=100.0, unit=" pts", digits=1):
        # Each member's last evaluation minus its own first: a run's policies at iteration 0 move with rounding
        # (GPU processes, processors: BENCHMARKS), so the paired change is the fairer comparison between runs.
        d = scale * (np.asarray(r[k])[:, -1] - np.asarray(r[k])[:, 0])
        mean = float(np.round(d.mean(), digits)) + 0.0  # + 0.0: no "-0.0"
        return f"{mean:+.{digits}f} +- {d.std():.{digits}f}{unit}"

    for name, r in results.items():
        best = int(np.argmax(r["success_mean"]))
        train = (f"{100 * r['train_success_mean'][-1]:.1f} %" if r["train_success"].shape[1] else "-")
        lines.append(f"| {METHODS[name].label} (`{name}`) | {pm(r, 'success', 0)} | {pm(r, 'success', -1)} | "
                     f"{change(r, 'success')} | {100 * r['success_mean'][best]:.1f} % (it. {r['points'][best]}) | "
                     f"{pm(r, 'step_completion', -1, 1.0, '')} | {change(r, 'step_completion', 1.0, '', 2)} | "
                     f"{train} | {r['seconds']:.0f} |")
    seeds = ", ".join(map(str, info["seeds"]))
    lines += ["", (f"- {info['num_goals']} goals x {len(info['seeds'])} seeds ({seeds}); mean +- std over goals x "
                   "seeds; success: every goal element done at the last step of an evaluation episode "
                   f"({info['eval_rollouts']} worlds per goal, policy means; the same evaluation keys for every "
                   "method)"),
              (f"- fine-tuning budget per goal: {info['iterations']} iterations x {info['num_rollouts']} rollouts x "
               f"{info['num_steps']} steps; imitation: {info['imitation_steps']} Adam steps"),
              f"- goals: {'; '.join(info['goals'])}",
              f"- data: {info['data_version']} ({info['num_demos']} demos); device {info['device']}; physics "
              f"{'C MuJoCo on the host' if info.get('physics') == 'c' else 'MJX (KitchenEnv)'}",
              f"- commit {info['commit']}", f"- command: `{info['command']}`", ""]
    return "\n".join(lines)


def curve_colours(n: int) -> list[tuple[float, float, float]]:
    """n distinct colours for the learning curves, in legend order.

    More methods than the default cycle's 10 colours (Fig. 5 has 11) take tab20's ten dark colours first, then its
    light ones: tab20 lists each dark colour beside its light one, so in its own order neighbours look alike.
    """
    from matplotlib import colormaps

    if n <= 10:
        return list(colormaps["tab10"].colors[:n])
    tab20 = colormaps["tab20"].colors
    ordered = tab20[0::2] + tab20[1::2]
    # Past 20 (all of METHODS at once) colours repeat; the legend and the table still name every curve.
    return [ordered[i % len(ordered)] for i in range(n)]


def plot(results: dict[str, dict], info: dict, path: Path) -> None:
    """Success and step completion vs iteration, mean +- std over goals x seeds, command and commit below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), squeeze=False)
    panels = (("success", "success rate", 1.0), ("step_completion", "step completion", np.inf))
    colours = curve_colours(len(results))
    for ax, (key, ylabel, top) in zip(axes[0], panels):
        for i, (name, r) in enumerate(results.items()):
            x, mean, std = np.asarray(r["points"]), r[f"{key}_mean"], r[f"{key}_std"]
            (line,) = ax.plot(x, mean, marker="o" if len(x) < 30 else None, label=name, color=colours[i])
            # The spread band stays within what the metric can take (a rate in [0, 1], a count >= 0).
            ax.fill_between(x, np.clip(mean - std, 0.0, top), np.clip(mean + std, 0.0, top), color=line.get_color(),
                            alpha=0.2)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(info["title"], fontsize=10)
    footer = textwrap.fill(f"commit {info['commit']}  |  {info['command']}", width=190)
    fig.text(0.01, 0.01, footer, fontsize=6, family="monospace")
    # A merged table's command runs to several lines: keep them clear of the axis labels.
    fig.tight_layout(rect=(0, min(0.3, 0.035 * (footer.count("\n") + 1) + 0.02), 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    common.atomic_write_bytes(path, buf.getvalue())


def main(config: CompareConfig, env: Any = None) -> dict:
    """Validate, lock the report (a second run writing it fails in one line naming this process) and run the
    comparison (`_run`) or the merge; `env` replaces KitchenEnv(config.env) (any env of the same protocol; tests).
    Ctrl-C or SIGTERM end it with one line on stderr, the methods finished and how to go on, and the shell's status
    of the signal (130 for SIGINT, 143 for SIGTERM) instead of a traceback."""
    validate(config)
    common.git_commit()  # the commit of the code this process imported (read once)
    try:
        lock = ReportLock(config)
    except common.RunDirInUse as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    finished, current = [], [None]
    try:
        with lock, common.sigterm_raises():
            if config.merge:
                return merge(config)
            return _run(config, env, finished, current)
    except KeyboardInterrupt as err:
        common.interrupted_exit(err, interrupted_message(config, finished, current[0]))


def _run(config: CompareConfig, env: Any, finished: list[str], current: list) -> dict:
    """The comparison of `main`, its report locked; `finished` and `current[0]` follow the methods."""
    t_start = time.time()
    log = print
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    names = goal_names(config)
    relay, play, version, _ = load_relay_data(config.data, log=log)
    env = KitchenEnv(config.env) if env is None else env
    goals = make_goals(names, play, config.data.goal_state, log=log)
    ctx = Context(config, env, goals, relay, play, log=log)
    results = {}
    for name in config.methods:
        current[0] = name
        groups = [config.seeds] if config.batch_seeds else [(seed,) for seed in config.seeds]
        results[name] = aggregate([r for seeds in groups for r in run_method(name, ctx, seeds)])
        r = results[name]
        log(f"{name}: success {100 * r['success_mean'][0]:.1f} % -> {100 * r['success_mean'][-1]:.1f} % "
            f"({r['seconds']:.0f}s)")
        info = _info(config, names, version, play.num, t_start, done=len(results))
        paths, text = write_report(config, results, info)  # after every method: a killed run keeps what it finished
        finished.append(name)
    current[0] = None
    log(text)
    log(f"wrote {paths['md']}, {paths['png']} and {paths['json']}")
    return {"results": results, "info": info, "paths": paths}


def _title(done: int, todo: int, num_goals: int, num_seeds: int) -> str:
    """A report's title; `done` of the `todo` methods have finished (a partial report says so)."""
    def n(count: int, noun: str) -> str:
        return f"{count} {noun}" + ("" if count == 1 else "s")

    methods = n(todo, "method") if done == todo else f"{done} of {n(todo, 'method')}"
    return f"RPL vs baselines: {methods}, {n(num_goals, 'goal')}, {n(num_seeds, 'seed')}"


def _info(config: CompareConfig, names, version: str, num_demos: int, t_start: float, done: int) -> dict:
    """The report's settings; `done` methods of config.methods have finished."""
    return {"title": _title(done, len(config.methods), len(names), len(config.seeds)),
            "command": common.command_line(), "commit": common.git_commit(), "seeds": list(config.seeds),
            "batch_seeds": config.batch_seeds and len(config.seeds) > 1,
            "num_goals": len(names), "goals": [", ".join(g) for g in names], "iterations": config.iterations,
            "num_rollouts": config.rrf.num_rollouts, "num_steps": config.rrf.num_steps,
            "eval_rollouts": config.eval_rollouts, "imitation_steps": config.imitation_steps,
            "data_version": version, "num_demos": num_demos, "device": jax.devices()[0].device_kind,
            "physics": config.physics, "seconds": time.time() - t_start}


def write_report(config: CompareConfig, results: dict[str, dict], info: dict,
                 sources: list[dict] | None = None, run_config: dict | None = None) -> tuple[dict, str]:
    """Writes <out-dir>/<stem>.md, .png and .json for the methods in `results` (called after every method, so a
    run killed part-way keeps the methods it finished). The JSON's "config" is `run_config` if given (a merge:
    the settings of the runs merged, not of the merging command), else `config`. Returns (paths, Markdown
    table)."""
    out = Path(config.out_dir)
    stem = output_stem(config)
    paths = {"md": out / f"{stem}.md", "png": out / f"{stem}.png", "json": out / f"{stem}.json"}
    text = format_table(results, info)
    if sources:
        text += "".join(f"- merged from `{s['file']}`: commit {s['commit']}, device {s['device']}, "
                        f"command `{s['command']}`\n" for s in sources)
    common.atomic_write_text(paths["md"], text)
    plot(results, info, paths["png"])
    body = {"info": info, "config": run_config if run_config is not None else common.to_jsonable(config),
            "methods": {k: {"label": METHODS[k].label, **v} for k, v in results.items()}}
    if sources:
        body["sources"] = sources
    common.write_json(paths["json"], body)
    return {k: str(v) for k, v in paths.items()}, text


def _flat_fields(fields: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in fields.items():
        if isinstance(v, dict):
            out.update(_flat_fields(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _as_named_methods(saved: dict) -> tuple[dict, dict]:
    """(methods, config) of a saved run with `--high-rollout mean` given to every method written as the methods
    that name it (rpl_iril -> rpl_iril_high_mean, the config's high_rollout back to "sample"), so such a run merges
    beside the paper's RPL. Left as saved where a method it changed has no such name (e.g. the oracle)."""
    methods, config = saved["methods"], saved["config"]
    if config.get("rrf", {}).get("high_rollout", "sample") != "mean":
        return methods, config
    renamed = {}
    for name, r in methods.items():
        m = METHODS.get(name)
        if m is not None and m.kind in ("rpl", "oracle") and m.high_rollout is None:
            if f"{name}_high_mean" not in METHODS:
                return methods, config
            name = f"{name}_high_mean"
        renamed[name] = r
    return renamed, {**config, "rrf": {**config["rrf"], "high_rollout": "sample"}}


def _reads(kind: str, field: str) -> bool:
    """Whether a method of `kind` depends on the config field (dotted): a run of nearest neighbour merges beside
    RPL runs of any fine-tuning flags, as it fine-tunes nothing."""
    top = field.split(".")[0]
    if top in _MERGE_FREE or field in _MERGE_FREE:
        return False
    if top in ("ril", "policy", "imitation_steps", "imitation_chunk_steps"):
        return kind != "nearest"
    if top == "rrf":
        return kind in ("rpl", "oracle") or any(field.startswith(p) for p in _RRF_READ.get(kind, ()))
    only = {"hiro_period": "hrl", "hiro_low_reward": "hrl", "flat_reward": "flat", "flat_log_std": "flat",
            "oracle_threshold": "oracle"}
    return only.get(field, kind) == kind


def read_merge(paths: tuple[str, ...]) -> tuple[dict, list[dict], dict, dict]:
    """The compare_*.json files of one comparison: (results by method, sources, the first run's info, the runs'
    config with every method). ValueError (one line) where they are not runs of the same comparison: the same
    goals, seeds, budget and evaluation (`_MERGE_KEYS` of their info), and the same value of every setting that
    methods of two files both depend on (`_reads`; not where they ran or which methods: `_MERGE_FREE`)."""
    results, sources, ref, run_config = {}, [], None, None
    seen: dict[str, tuple] = {}  # setting -> (value, file) of the first file whose methods depend on it
    for path in paths:
        saved = json.loads(Path(path).read_text())
        info = saved["info"]
        methods, config = _as_named_methods(saved)
        if ref is None:
            ref, run_config = info, {**config, "methods": []}
        for k in _MERGE_KEYS:
            # Runs written before a key existed held its first value (every run before --physics was MJX).
            mine, theirs = info.get(k, _MERGE_DEFAULTS.get(k)), ref.get(k, _MERGE_DEFAULTS.get(k))
            if mine != theirs:
                raise ValueError(f"--merge: {path} differs from {paths[0]} in {k} "
                                 f"({mine!r} vs {theirs!r}); only runs of the same comparison merge")
        # A run written before a setting existed ran with its old-behaviour value.
        fields = {**common.ADDED_FIELDS, **_flat_fields(config)}
        kinds = {METHODS[n].kind for n in methods if n in METHODS}
        for k, v in sorted(fields.items()):
            if not any(_reads(kind, k) for kind in kinds):
                continue
            first, where = seen.setdefault(k, (v, path))
            if v != first:
                raise ValueError(f"--merge: {path} differs from {where} in setting {k} ({v!r} vs {first!r}); "
                                 "only runs of the same settings merge")
        for name, r in methods.items():
            if name in results:
                raise ValueError(f"--merge: method {name} is in more than one file ({path})")
            if name not in METHODS:
                raise ValueError(f"--merge: {path} has unknown method {name!r}; valid methods: {', '.join(METHODS)}")
            results[name] = {k: (v if k in ("points", "info", "seconds", "label") else np.asarray(v, np.float64))
                             for k, v in r.items() if k != "label"}
        sources.append({"file": str(path), "commit": info["commit"], "device": info["device"],
                        "command": info["command"]})
    # The registry's order, not the files': a table merged from runs of W_l = 30 and of 15 / 60 / 120 reads 15 ... 120.
    results = {name: results[name] for name in METHODS if name in results}
    run_config["methods"] = list(results)
    return results, sources, ref, run_config


def _union(joined) -> str:
    """", "-joined lists (a merged file's commits or devices) as one list, each item once, in first-seen order."""
    return ", ".join(dict.fromkeys(item for text in joined for item in text.split(", ")))


def merge(config: CompareConfig, log=print) -> dict:
    """Combines the methods of several compare_*.json files of the same comparison into one report."""
    results, sources, ref, run_config = read_merge(config.merge)
    merged = {**ref, "title": _title(len(results), len(results), ref["num_goals"], len(ref["seeds"])),
              "command": common.command_line(), "commit": _union(s["commit"] for s in sources),
              "device": _union(s["device"] for s in sources)}
    paths, text = write_report(config, results, merged, sources=sources, run_config=run_config)
    log(text)
    log(f"wrote {paths['md']}, {paths['png']} and {paths['json']}")
    return {"results": results, "info": merged, "paths": paths}


def cli(args: list[str] | None = None):
    return common.run_preset_cli(main, CompareConfig, validate, PRESETS, "tiny",
                                 f"RPL vs the fine-tuning baselines; methods: {', '.join(METHODS)}", args)


if __name__ == "__main__":
    cli()
