"""Table 1 of the paper: relay imitation learning (RIL) against GCBC with and without relabelling.

  python -m experiments.imitation                       # paper size: 400 demos, 100 rollouts per goal
  python -m experiments.imitation --preset tiny         # 200 steps, 23 demo slots, 2 rollouts of 60 steps
                                                        # on one goal: a few minutes on a CPU

Each method is trained by `rpl_jax.ril.make_ril` (Eq. 1; Adam, batch 128, lr 0.005) in jitted chunks
of `lax.scan`ned steps, checkpointed under `<run-dir>/<method>/`, and evaluated with the policy means
on the compound goals (default: the 17 evaluation goals) by `rpl_jax.rollout.evaluate` in KitchenEnv, or on a
CPU by `rpl_jax.c_rollout.evaluate_c` in the same model stepped by C MuJoCo (`--eval-physics`). The table
(`<out-dir>/table1.md`, `.json`) lists, per method, the success rate in % (rollouts with all four goal
elements done at the last step) and the step completion of 4 (mean +- std over all rollouts), beside
the paper's numbers, with seeds, data version and the exact command. `--preset tiny|paper` picks the defaults (paper), other
flags override them. A run directory that already holds a method's checkpoints is refused (nothing is
deleted): choose another --run-dir, or pass --resume to keep the methods trained there (by a run of the same
settings) and train only the others; every method is evaluated again.

A run holds a lock on its run directory (a second run into it fails in one line naming the first's pid; the kernel
drops the lock of a killed process), and Ctrl-C or SIGTERM end it with one line saying where it stopped and how to
go on (exit status 130 / 143).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import common, datasets  # before any rpl_jax import: common sets XLA_FLAGS
from experiments.datasets import DataConfig, load_relay_data, make_goals
from experiments.evaluation import evaluate_policy
from experiments.physics import PHYSICS as EVAL_PHYSICS
from experiments.physics import Physics
from experiments.physics import resolve as resolve_physics
from experiments.training import train_imitation
from rpl_jax import kitchen_rules as KR
from rpl_jax.env_mjx import KitchenConfig
from rpl_jax.networks import PolicyConfig
from rpl_jax.ril import RILConfig

PAPER_TABLE1 = {
    "ril": {"success": 21.7, "step_completion": 2.4, "step_completion_std": 1.13},
    "gcbc_relabel": {"success": 8.8, "step_completion": 2.2, "step_completion_std": 0.95},
    "gcbc": {"success": 7.6, "step_completion": 1.78, "step_completion_std": 1.0},
}
METHODS = ("ril", "gcbc_relabel", "gcbc")
PHYSICS_NAMES = {"mjx": "KitchenEnv (MJX)", "c": "C MuJoCo (the same MjModel, `c_rollout.evaluate_c`)"}
GOAL_STATE_NAMES = {"play": "mean final state of the play demos of each goal (`kitchen_rules.play_goal`)",
                    "init": "initial state with the goal elements at their targets (`kitchen_rules.make_goal`)"}
METHOD_NAMES = {"ril": "RIL (ours)", "gcbc_relabel": "GCBC relabeling", "gcbc": "GCBC no relabeling"}


@dataclasses.dataclass(frozen=True)
class ImitationConfig:
    """Table 1 experiment.

    Attributes:
      methods: which of ril, gcbc_relabel, gcbc to train (each overrides `ril.method`).
      steps: Adam steps per method.
      chunk_steps: steps per jitted chunk (one host round trip: log line, progress bar).
      eval_rollouts: rollouts per goal in the evaluation (100 in the paper's protocol).
      goals: compound goals to evaluate, each in CLI form ("microwave,kettle,light,slider"); empty: the
        17 evaluation goals.
      seed: training and evaluation seed.
      run_dir: where each method's checkpoints and metrics.jsonl go.
      out_dir: where table1.md / table1.json go.
      progress: show progress bars.
      eval_physics: "mjx" evaluates in KitchenEnv (`rollout.evaluate`, one jitted call), "c" in the same
        MjModel stepped by C MuJoCo on the host (`c_rollout.evaluate_c`; minutes on a CPU, where MJX takes
        ~1.5 s per batched step), "auto" picks "mjx" on a GPU or TPU and "c" on a CPU.
      high_period: the relay policies' high-level period H in evaluation; 0: W_l (`--data.w-low`), the
        paper's H = W_l = 30 (the window ablation of Fig. 6 trains and evaluates RIL at each W_l).
      data: play data and relabelling.
      ril: imitation hyperparameters (its `method` is set per entry of `methods`).
      policy: network shape.
      env: evaluation environment.
      tensorboard: also write TensorBoard event files beside each method's metrics.jsonl (experiments/logging_tb.py).
      resume: keep the methods whose checkpoints are in run_dir (an interrupted run of the same settings) instead
        of refusing the run directory, and train only the others.
    """

    methods: tuple[str, ...] = METHODS
    steps: int = 20_000
    chunk_steps: int = 1_000
    eval_rollouts: int = 100
    goals: tuple[str, ...] = ()
    seed: int = 0
    run_dir: str = "runs/imitation"
    out_dir: str = "results"
    progress: bool = True
    eval_physics: Physics = "auto"
    high_period: int = 0
    tensorboard: bool = False
    resume: bool = False
    data: DataConfig = DataConfig()
    ril: RILConfig = RILConfig()
    policy: PolicyConfig = PolicyConfig()
    env: KitchenConfig = KitchenConfig()


def eval_goal_names(goals: tuple[str, ...]) -> list[tuple[str, ...]]:
    """CLI goals -> canonical element tuples (ValueError naming the valid names on a bad one)."""
    return [KR.parse_goal(g) for g in goals] if goals else [tuple(g) for g in KR.EVAL_GOALS]


def high_period(config: ImitationConfig) -> int:
    """The relay policies' evaluation period: --high-period, or W_l when it is 0."""
    return config.high_period or config.data.w_low


# Settings that do not change a trained policy: a --resume may change these (and the evaluation's) and keeps the
# methods trained before.
_TRAINING_FIELDS = ("methods", "steps", "chunk_steps", "seed", "data", "ril", "policy")
_VOLATILE_DATA = ("cache_dir",)


def fingerprint(config: ImitationConfig) -> str:
    """Hash of the settings that make the trained policies (methods, their order, steps, seed, data, imitation and
    network settings): what a --resume must share with the run whose methods it keeps."""
    fields = common.without_added_defaults(common.to_jsonable(config))
    fields = {k: v for k, v in fields.items() if k in _TRAINING_FIELDS}
    fields["data"] = {k: v for k, v in fields["data"].items() if k not in _VOLATILE_DATA}
    return common.config_hash(fields)


def method_checkpoints(config: ImitationConfig, method: str) -> Path:
    return Path(config.run_dir) / method / "checkpoints"


def trained_methods(config: ImitationConfig) -> list[str]:
    """The methods of `config.methods` with a checkpoint folder holding checkpoints in run_dir."""
    return [m for m in config.methods if any(method_checkpoints(config, m).glob("[0-9]" * 12))]


def validate(config: ImitationConfig) -> None:
    """Every check that can fail without compiling anything."""
    bad = [m for m in config.methods if m not in METHODS]
    common.require(not bad, f"unknown method(s) {bad}; valid methods: {', '.join(METHODS)}")
    common.require(len(set(config.methods)) == len(config.methods), f"methods repeat: {config.methods}")
    common.require(bool(config.methods), f"no methods given; valid methods: {', '.join(METHODS)}")
    common.require(config.steps >= 1, f"--steps must be >= 1, got {config.steps}")
    common.require(config.chunk_steps >= 1, f"--chunk-steps must be >= 1, got {config.chunk_steps}")
    common.require(config.eval_rollouts >= 1, f"--eval-rollouts must be >= 1, got {config.eval_rollouts}")
    common.require(config.eval_physics in EVAL_PHYSICS,
                   f"--eval-physics must be one of {list(EVAL_PHYSICS)}, got {config.eval_physics!r}")
    common.require(config.high_period >= 0, f"--high-period must be >= 0 (0: W_l), got {config.high_period}")
    common.require(config.data.num_demos >= 1, f"--data.num-demos must be >= 1, got {config.data.num_demos}")
    common.require(1 <= config.data.w_low <= config.data.w_high,
                   f"need 1 <= w_low <= w_high, got {config.data.w_low}, {config.data.w_high}")
    eval_goal_names(config.goals)
    if config.data.dataset:
        datasets.check_dataset("--data.dataset", config.data.dataset)
    run_dir = Path(config.run_dir)
    holder = common.run_dir_holder(run_dir)
    common.require(holder is None, f"{run_dir} is in use by {holder}; wait for it to end or choose another --run-dir "
                   f"(lock file {run_dir / common.LOCK_FILE})")
    trained = trained_methods(config)
    if not config.resume:
        if trained:
            ckpts = method_checkpoints(config, trained[0])
            raise ValueError(f"{ckpts.parent} already holds a trained {trained[0]} policy; pass --resume to keep it "
                             "and train the other methods, or choose another --run-dir (nothing was deleted)")
        return
    if not trained:
        what = "does not exist" if not run_dir.exists() else f"holds no trained {' / '.join(config.methods)} policy"
        raise ValueError(f"--resume: {run_dir} {what}, so there is nothing to resume; give the --run-dir of the run "
                         "to continue, or drop --resume to start a fresh run")
    mine = fingerprint(config)
    for method in trained:
        ckpts = method_checkpoints(config, method)
        found = common.checkpoint_meta(ckpts)
        common.require(found is not None, f"--resume: {ckpts} holds no intact checkpoint (nothing was changed)")
        old = found[1].get("fingerprint")
        common.require(old == mine, f"--resume: {ckpts.parent} was trained with other settings (fingerprint {old} "
                       f"!= {mine}); a resume must keep --methods, --steps, --chunk-steps, --seed and the data, "
                       "imitation and network settings")


def summarize(ev: dict[str, np.ndarray]) -> dict[str, float]:
    """`evaluate_policy` output -> the Table 1 numbers: success in %, step completion of 4 with its std
    over all rollouts (and over the per-goal means)."""
    return {"success": 100.0 * float(ev["eval/mean_success"]),
            "success_ever": 100.0 * float(ev["eval/mean_success_ever"]),
            "step_completion": float(ev["eval/mean_step_completion"]),
            "step_completion_std": float(ev["eval/std_step_completion"]),
            "step_completion_std_over_goals": float(np.std(ev["eval/step_completion"])),
            "invalid": float(ev["eval/mean_invalid"])}


def format_table(results: dict[str, dict], info: dict) -> str:
    """Table 1 (ours beside the paper's) as Markdown."""
    methods = list(results)
    head = "| | " + " | ".join(METHOD_NAMES[m] for m in methods) + " |"
    sep = "|---|" + "---|" * len(methods)

    def cell(r, p, key):
        if key == "success":
            return f"{r['success']:.1f} (paper {p['success']})"
        return (f"{r['step_completion']:.2f} +- {r['step_completion_std']:.2f} "
                f"(paper {p['step_completion']} +- {p['step_completion_std']})")

    rows = ["| Success rate (%) | " + " | ".join(cell(results[m], PAPER_TABLE1[m], "success") for m in methods)
            + " |",
            "| Average step completion (of 4) | "
            + " | ".join(cell(results[m], PAPER_TABLE1[m], "steps") for m in methods) + " |"]
    lines = ["# Table 1: relay imitation learning vs goal-conditioned BC", "", head, sep, *rows, "",
             f"- goals: {info['num_goals']} compound goals, {info['eval_rollouts']} rollouts each "
             f"(policy means), episode length {info['episode_length']}; physics "
             f"{PHYSICS_NAMES.get(info.get('eval_physics', 'mjx'))}; policy goal states: "
             f"{GOAL_STATE_NAMES.get(info.get('goal_state', 'init'))}",
             f"- steps per method: {info['steps']}; seed {info['seed']}; W_l {info.get('w_low', 30)}, relay "
             f"policies' high-level period {info.get('high_period', 30)}",
             f"- data: {info['data_version']} ({info['num_demos']} demos, from {info['data_source']})",
             "- step completion: number of the 4 goal elements done at the episode's last step, mean +- std over "
             "all rollouts of all goals; success: all 4 done at the last step",
             f"- device {info.get('device', '?')}, commit {info.get('commit', '?')}",
             f"- command: `{info['command']}`", ""]
    return "\n".join(lines)


def kept_method(config: ImitationConfig, method: str) -> tuple[Any, dict[str, float], float]:
    """(params, last training metrics, training seconds) of a method trained by an earlier run (--resume): its
    checkpoint and the last row of its metrics.jsonl."""
    params, _ = common.load_policy(method_checkpoints(config, method))
    rows = common.read_metrics(Path(config.run_dir) / method / "metrics.jsonl")
    last = {k: v for k, v in (rows[-1] if rows else {}).items() if k not in ("step", "time")}
    return params, last, float(rows[-1].get("time", float("nan"))) if rows else float("nan")


def interrupted_message(progress: dict) -> str:
    """The line an interrupted run prints: the method it was in, the methods done, and how to go on."""
    n, trained = progress["num_methods"], progress["trained"]
    current = progress["current"]
    where = (f"in the {progress['stage']} of {current} (method {progress['index'] + 1} of {n})" if current
             else "before the first method")
    if not trained:
        return f"interrupted {where}, before any method was trained; start it again without --resume"
    return (f"interrupted {where}; trained: {', '.join(trained)}; continue with --resume (keeps them, trains the "
            "others)")


def main(config: ImitationConfig) -> dict:
    """Validate, lock the run directory (a second run into it fails in one line naming this process) and train
    and evaluate the methods (`_run`). Ctrl-C or SIGTERM end it with one line on stderr, where it stopped and how
    to go on, and the shell's status of the signal (130 for SIGINT, 143 for SIGTERM) instead of a traceback."""
    validate(config)
    common.git_commit()  # the commit of the code this process imported (read once)
    progress = {"num_methods": len(config.methods), "trained": trained_methods(config), "current": None,
                "index": None, "stage": None}

    def message() -> str:
        progress["trained"] = trained_methods(config)  # what a --resume finds (a save may have just committed)
        return interrupted_message(progress)

    return common.run_locked(Path(config.run_dir), lambda: _run(config, progress), message)


def _run(config: ImitationConfig, progress: dict) -> dict:
    """The methods of `main` in its locked run directory; `progress` follows the method and the stage."""
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    goal_names = eval_goal_names(config.goals)
    relay, play, version, source = load_relay_data(config.data)
    goals = make_goals(goal_names, play, config.data.goal_state)
    eval_physics = resolve_physics(config.eval_physics)
    env = common.kitchen_env(config.env)
    key = jax.random.PRNGKey(config.seed)
    info = {"command": common.command_line(), "seed": config.seed, "steps": config.steps,
            "goal_state": config.data.goal_state, "ril_lr_schedule": config.ril.lr_schedule,
            "eval_physics": eval_physics, "high_period": high_period(config), "w_low": config.data.w_low,
            "eval_rollouts": config.eval_rollouts, "num_goals": len(goal_names),
            "episode_length": config.env.episode_length, "data_version": version, "data_source": source,
            "num_demos": play.num, "data_seed": config.data.data_seed, "jax_backend": jax.default_backend(),
            "device": jax.devices()[0].device_kind, "commit": common.git_commit()}
    out = Path(config.out_dir)
    results, per_goal_all, report = {}, {}, {}
    for i, method in enumerate(config.methods):
        ril_config = dataclasses.replace(config.ril, method=method)
        k_train, k_eval = jax.random.split(jax.random.fold_in(key, i))
        run_dir = Path(config.run_dir) / method
        progress.update(current=method, index=i, stage="training")
        t0 = time.time()
        if method in progress["trained"]:  # --resume: trained by the run this one continues
            params, last, train_seconds = kept_method(config, method)
            print(f"{method}: kept the policy trained before ({method_checkpoints(config, method)})")
        else:
            params, last = train_imitation(ril_config, config.policy, relay, k_train, config.steps,
                                           config.chunk_steps, run_dir,
                                           meta={"data_version": version, "seed": config.seed,
                                                 "fingerprint": fingerprint(config)},
                                           progress=config.progress, tensorboard=config.tensorboard)
            progress["trained"] = [*progress["trained"], method]
            train_seconds = time.time() - t0
        progress["stage"] = "evaluation"
        t1 = time.time()
        per_goal = evaluate_policy(env, params, k_eval, goals, config.eval_rollouts, eval_physics,
                                   high_period(config))
        results[method] = summarize(per_goal) | {"final_train_metrics": last, "train_seconds": train_seconds,
                                                 "eval_seconds": time.time() - t1}
        per_goal_all[method] = {",".join(g): {k: float(v[j]) for k, v in per_goal.items() if v.ndim == 1}
                                for j, g in enumerate(goal_names)}
        print(f"{method}: success {results[method]['success']:.1f} %, step completion "
              f"{results[method]['step_completion']:.2f} +- {results[method]['step_completion_std']:.2f} "
              f"(train {train_seconds:.0f}s, eval {time.time() - t1:.0f}s, compiles included)")
        # Written after every method, so a run cut short keeps the methods it finished.
        report = {"paper": PAPER_TABLE1, "ours": results, "per_goal": per_goal_all, "info": info,
                  "config": common.to_jsonable(config)}
        common.write_json(out / "table1.json", report)
        common.atomic_write_text(out / "table1.md", format_table(results, info))
    print(f"wrote {out / 'table1.md'} and {out / 'table1.json'}")
    return report


PRESETS: dict[str, ImitationConfig] = {
    "paper": ImitationConfig(),
    "tiny": ImitationConfig(steps=200, chunk_steps=100, eval_rollouts=2, goals=(",".join(KR.PAPER_GOAL_A),),
                            data=DataConfig(num_demos=23), env=KitchenConfig(episode_length=60)),
}


def cli(args: list[str] | None = None):
    return common.run_preset_cli(main, ImitationConfig, validate, PRESETS, "paper", "Table 1", args)


if __name__ == "__main__":
    cli()
