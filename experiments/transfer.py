"""The transfer check of an `experiments.rpl_all` run: every final policy (each goal's fine-tuned one and the
distilled student) evaluated in its training physics and in gymnasium-robotics' FrankaKitchen-v1 itself, from the
fixed start and from perturbed starts, in one table.

    python -m experiments.transfer runs/paper_dapg_stock                      # C MuJoCo on this machine's cores
    python -m experiments.transfer runs/paper_dapg_stock --physics mjx reference --seeds 2
    python -m experiments.transfer results/compare_fig5.policies/gcbc_npg/seed0 --no-student   # a baseline's

Each (policy, physics) pair is one `experiments.evaluate` call (`--physics`, `--reset-noise`, `--seeds`,
`--eval-rollouts` passed on) written to `<out-dir>/<policy>.<physics>.json` when it is done; the student is one
call over all its goals. Run it again after an interruption and it skips the pairs already written (a file written
with other settings is an error naming it, never overwritten), then writes `<out-dir>/transfer.md` and `.json`:
per goal and start, the success of each policy in each physics and the ratio of the last physics to the first
(issue target: FrankaKitchen-v1 >= 0.9 x the training physics).

The first `--physics` is the ratio's denominator: "c" is the run's own model and solver settings stepped by C
MuJoCo (what a Warp- or JAX-engine run trained on, up to the engines' parity, BENCHMARKS.md "Parity"), "mjx"
KitchenEnv itself; "reference" is FrankaKitchen-v1's own `step`, control loop, noise, stock model and physics.
C MuJoCo runs ~400 env steps/s per core: 17 goals x 2 starts x 100 rollouts x 280 steps is ~20 minutes of 2 cores
per physics and policy set, ~2-3 minutes of 16.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from experiments import common  # before any rpl_jax import: it sets XLA_FLAGS before a backend starts
from experiments import checkpoint_eval as EV
from experiments import checkpoints
from experiments.physics import EVAL_PHYSICS

STUDENT = "student"
TASKS = "per_goal_success_tasks_mean"  # checkpoint_eval's per-goal FrankaKitchen-v1 count


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Every final policy of a run evaluated in several physics.

    Attributes:
      run_dir: a finished `experiments.rpl_all` run (its policies/<goal>/ and student/ checkpoints), or a folder
        of per-goal policy checkpoints (one seed of `experiments.compare`'s final policies,
        <tag>.policies/<method>/seed<S>/; with --no-student).
      physics: two or more of mjx, c, reference; the first is the ratio's denominator, the last its numerator.
      reset_noise: arm-joint noise levels at reset, radians (0: FrankaKitchen-v1's fixed start).
      seeds: evaluation seeds per (policy, physics, noise level).
      eval_rollouts: rollouts per seed (per goal for the student).
      num_steps: control steps per episode (280: the paper's).
      student: also evaluate the distilled policy.
      out_dir: where the files go; empty: <run_dir>/transfer.
      allow_other_data: policies that store no goal states, toward goal states made from other play data than
        their own (`experiments.evaluate --allow-other-data`).
    """

    run_dir: Annotated[str, tyro.conf.Positional]
    physics: tuple[str, ...] = ("c", "reference")
    reset_noise: tuple[float, ...] = (0.0, 0.1)
    seeds: int = 1
    eval_rollouts: int = 100
    num_steps: int = 280
    student: bool = True
    out_dir: str = ""
    allow_other_data: bool = False


def out_dir(config: TransferConfig) -> Path:
    return Path(config.out_dir) if config.out_dir else Path(config.run_dir) / "transfer"


def goal_policy_root(run: Path) -> Path:
    """The folder of per-goal policy checkpoints: an rpl_all run's policies/, else `run` itself (a folder of them,
    e.g. one seed of `experiments.compare`'s final policies, <tag>.policies/<method>/seed<S>/)."""
    return run / "policies" if (run / "policies").is_dir() else run


def policies(config: TransferConfig) -> list[tuple[str, Path]]:
    """(name, checkpoint) of every policy to evaluate: the per-goal checkpoints sorted, then student/."""
    run = Path(config.run_dir)
    root = goal_policy_root(run)
    out = out_dir(config).absolute()  # a folder of per-goal checkpoints holds the default out-dir, transfer/
    # A folder of per-goal checkpoints may hold other folders (an earlier check's transfer/): only those with
    # checkpoints are policies.
    found = sorted((p.name, p) for p in root.iterdir()
                   if p.is_dir() and p.name != STUDENT and p.absolute() != out
                   and checkpoints.step_dirs(p)) if root.is_dir() else []
    if config.student:
        found.append((STUDENT, run / STUDENT))
    return found


def evaluate_config(config: TransferConfig, checkpoint: Path, physics: str, out: Path) -> EV.EvaluateConfig:
    return EV.EvaluateConfig(checkpoint=str(checkpoint), physics=physics, eval_rollouts=config.eval_rollouts,
                             seeds=config.seeds, reset_noise=tuple(config.reset_noise), num_steps=config.num_steps,
                             out=str(out), allow_other_data=config.allow_other_data)


def _settings(result: dict) -> tuple:
    return (result["eval_rollouts"], result["num_steps"], len(result["rows"][0]["per_seed"]),
            tuple(r["reset_noise"] for r in result["rows"]))


def _wanted(config: TransferConfig) -> tuple:
    return (config.eval_rollouts, config.num_steps, config.seeds, tuple(float(r) for r in config.reset_noise))


def validate(config: TransferConfig) -> None:
    """Every check before anything is evaluated or written (one line each)."""
    req = common.require
    run = Path(config.run_dir)
    req(run.is_dir(), f"{config.run_dir}: no such run folder")
    goal_dirs = [path for name, path in policies(config) if name != STUDENT]
    req(bool(goal_dirs) and (goal_policy_root(run) != run
                             or any(common.checkpoint_meta(path) is not None for path in goal_dirs)),
        f"{config.run_dir} has no policies/<goal>/ checkpoints: not a finished experiments.rpl_all run "
        f"(it writes them after fine-tuning; a run in progress: experiments.goal_policies writes its checkpoint's), "
        f"nor a folder of per-goal policy checkpoints (experiments.compare's <tag>.policies/<method>/seed<S>/)")
    if config.student:
        req((run / STUDENT).is_dir(), f"{config.run_dir} has no {STUDENT}/ (the distillation has not run): "
                                      f"pass --no-student to check the fine-tuned policies alone")
    bad = [p for p in config.physics if p not in EVAL_PHYSICS or p == "auto"]
    valid = ", ".join(p for p in EVAL_PHYSICS if p != "auto")
    req(not bad, f"--physics must be two or more of {valid}; got {', '.join(bad)}")
    req(len(config.physics) >= 2 and len(set(config.physics)) == len(config.physics),
        f"--physics needs two or more different choices of {valid} (the ratio is last / first), "
        f"got {' '.join(config.physics) or 'none'}")
    req(not (out_dir(config).exists() and not out_dir(config).is_dir()), f"--out-dir {out_dir(config)} is a file")
    for name, checkpoint in policies(config):
        # The checkpoint and its play data once per policy (evaluate's own checks; the physics are checked above).
        EV.validate(evaluate_config(config, checkpoint, config.physics[0], out_dir(config) / "x.json"))
        for physics in config.physics:
            path = out_dir(config) / f"{name}.{physics}.json"
            if path.exists():
                try:
                    have = _settings(json.loads(path.read_text()))
                except (ValueError, KeyError, IndexError, TypeError):
                    raise ValueError(f"{path} is not an experiments.evaluate result; remove it or give another "
                                     f"--out-dir") from None
                req(have == _wanted(config),
                    f"{path} was evaluated with other settings (rollouts, steps, seeds, noise levels {have} "
                    f"against {_wanted(config)}); give another --out-dir or remove it")


def _per_goal(result: dict, key: str = "per_goal_success_mean") -> dict[tuple[str, ...], list[float]]:
    """goal -> success (%) per noise level, mean over the seeds (`key`: FrankaKitchen-v1's own count,
    "per_goal_success_tasks_mean", where the evaluation gives it)."""
    goals = [tuple(g) for g in result["goals"]]
    return {g: [row[key][k] for row in result["rows"]] for k, g in enumerate(goals)}


def summarise(config: TransferConfig, results: dict[tuple[str, str], dict]) -> dict[str, Any]:
    """The table: per goal x noise level, each policy kind's success in each physics and last / first."""
    first, last = config.physics[0], config.physics[-1]
    kinds = [("fine-tuned", [n for n, _ in policies(config) if n != STUDENT])]
    if config.student:
        kinds.append(("distilled", [STUDENT]))
    # The last physics' success as FrankaKitchen-v1 itself counts it (every goal element reached at some step),
    # where all its evaluations give it (checkpoint_eval: the C MuJoCo and reference paths, the MJX kitchen).
    tasks = all(TASKS in row for (_, p), res in results.items() if p == last for row in res["rows"])
    rows = []
    for kind, names in kinds:
        per_physics = {p: {} for p in config.physics}
        per_tasks = {}
        for name in names:
            for p in config.physics:
                per_physics[p].update(_per_goal(results[(name, p)]))
            if tasks:
                per_tasks.update(_per_goal(results[(name, last)], TASKS))
        for goal in per_physics[first]:
            for k, noise in enumerate(config.reset_noise):
                s = {p: per_physics[p][goal][k] for p in config.physics}
                rows.append({"policy": kind, "goal": list(goal), "reset_noise": float(noise), "success": s,
                             "ratio": s[last] / s[first] if s[first] > 0 else None,
                             **({"tasks": per_tasks[goal][k]} if tasks else {})})
    means = []
    for kind, _ in kinds:
        for noise in config.reset_noise:
            sel = [r for r in rows if r["policy"] == kind and r["reset_noise"] == float(noise)]
            m = {p: float(np.mean([r["success"][p] for r in sel])) for p in config.physics}
            means.append({"policy": kind, "reset_noise": float(noise), "success": m,
                          "ratio": m[last] / m[first] if m[first] > 0 else None,
                          "goals_at_target": sum(r["ratio"] is not None and r["ratio"] >= 0.9 for r in sel),
                          "goals": len(sel),
                          **({"tasks": float(np.mean([r["tasks"] for r in sel]))} if tasks else {})})
    return {"run_dir": config.run_dir, "physics": list(config.physics), "reset_noise": list(config.reset_noise),
            "seeds": config.seeds, "eval_rollouts": config.eval_rollouts, "num_steps": config.num_steps,
            "rows": rows, "means": means, "command": common.command_line(), "commit": common.git_commit(),
            "date": time.strftime("%Y-%m-%d")}


def markdown(summary: dict) -> str:
    physics = summary["physics"]
    first, last = physics[0], physics[-1]

    def pct(v):
        return f"{v:.0f} %"

    def ratio(v):
        return "-" if v is None else f"{v:.2f}"

    tasks = bool(summary["rows"]) and "tasks" in summary["rows"][0]
    extra = f" | {last}, FrankaKitchen-v1's count" if tasks else ""
    lines = [f"# Transfer: {summary['run_dir']}", "",
             f"{summary['date']}, commit {summary['commit']}: success of the policy means, {summary['eval_rollouts']} "
             f"rollouts x {summary['seeds']} seed(s) of {summary['num_steps']} steps per goal and start; ratio = "
             f"{last} / {first} (target >= 0.9). Success: every goal element at its target at the episode's end"
             + ("; FrankaKitchen-v1's count: every goal element reached at some step, each counted when first "
                "reached (its remove_task_when_completed=True)." if tasks else "."),
             "", f"    {summary['command']}", ""]
    head = "| policy | start | " + " | ".join(physics) + " | ratio | goals at >= 0.9x" + extra + " |"
    lines += ["Means over the goals:", "", head, "|" + "---|" * (len(physics) + 4 + tasks)]
    for m in summary["means"]:
        start = "fixed" if m["reset_noise"] == 0 else f"{m['reset_noise']:g} rad"
        lines.append(f"| {m['policy']} | {start} | " + " | ".join(pct(m["success"][p]) for p in physics)
                     + f" | {ratio(m['ratio'])} | {m['goals_at_target']} of {m['goals']}"
                     + (f" | {pct(m['tasks'])}" if tasks else "") + " |")
    lines += ["", "Per goal:", "", "| policy | goal | start | " + " | ".join(physics) + " | ratio" + extra + " |",
              "|" + "---|" * (len(physics) + 4 + tasks)]
    for r in summary["rows"]:
        start = "fixed" if r["reset_noise"] == 0 else f"{r['reset_noise']:g} rad"
        lines.append(f"| {r['policy']} | {', '.join(r['goal'])} | {start} | "
                     + " | ".join(pct(r["success"][p]) for p in physics) + f" | {ratio(r['ratio'])}"
                     + (f" | {pct(r['tasks'])}" if tasks else "") + " |")
    return "\n".join(lines) + "\n"


def main(config: TransferConfig) -> dict[str, Any]:
    validate(config)
    out = out_dir(config)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, checkpoint in policies(config):
        for physics in config.physics:
            path = out / f"{name}.{physics}.json"
            if path.exists():
                print(f"{path}: evaluated before, kept")
                results[(name, physics)] = json.loads(path.read_text())
                continue
            results[(name, physics)] = EV.main(evaluate_config(config, checkpoint, physics, path))
    summary = summarise(config, results)
    common.write_json(out / "transfer.json", summary)
    common.atomic_write_text(out / "transfer.md", markdown(summary))
    for m in summary["means"]:
        start = "fixed start" if m["reset_noise"] == 0 else f"{m['reset_noise']:g} rad"
        ratio = "-" if m["ratio"] is None else f"{m['ratio']:.2f}"
        print(f"{m['policy']}, {start}: " + ", ".join(f"{p} {m['success'][p]:.1f} %" for p in config.physics)
              + f"; ratio {ratio}, {m['goals_at_target']} of {m['goals']} goals at >= 0.9x"
              + (f"; {config.physics[-1]} as FrankaKitchen-v1 counts (each task once reached) {m['tasks']:.1f} %"
                 if "tasks" in m else ""))
    print(f"wrote {out / 'transfer.md'}")
    return summary


def cli(args: list[str] | None = None):
    return common.run_cli(main, TransferConfig, validate, args=args,
                          description="Every final policy of an rpl_all run in its training physics and in "
                                      "FrankaKitchen-v1 itself.")


if __name__ == "__main__":
    cli()
