"""Distil a folder of fine-tuned per-goal relay policies into one multi-goal policy, and score every stage.

    python -m experiments.distill results/rpl_all_stock_17goals/policies --out runs/distill_20000 \\
        --distill.steps-per-round 20000 --dataset runs/play400_stock.npz

The teachers are `experiments.rpl_all`'s final policies, `<run>/policies/<goal>/` (the committed ones of
results/ included): a distillation needs only them, not the run's fine-tuning checkpoints. Everything else comes
from the settings the run stored in the teachers' checkpoints (the environment and its physics, the play data, the
RIL settings, H and the path length), so the student is what `rpl_all` would have distilled with the
`--distill.*` and `--distill-rollouts` given here: the same RIL initialisation (from the cache, or trained
again from the same data, settings and the run's seed), the same stage keys (`all_goals.DISTILL_KEY`,
`EVAL_KEY`), the same rounds (`all_goals.distill_teachers`) and the same evaluation (`all_goals.evaluate_stages`:
RIL, each teacher on its goal, the student on every goal, policy means).

Writes `<out>/student/` (a plain policy checkpoint: `experiments.evaluate` reads it) and
`<out>/distill.md` / `.json` (per goal: RIL, fine-tuned and distilled success; the rounds' losses; wall time and
card). `--out` must be new or empty: an earlier distillation is never overwritten.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import Annotated, Any

import jax
import numpy as np
import tyro

from experiments import common  # before any rpl_jax import: it sets XLA_FLAGS before a backend starts
from experiments import all_goals as AG
from experiments.datasets import goal_states_meta, load_relay_data, make_goals
from experiments.training import ril_initialisation
from rpl_jax import kitchen_rules as KR
from rpl_jax.distill import DistillConfig
from rpl_jax.env_mjx import KitchenEnv


@dataclasses.dataclass(frozen=True)
class DistillRunConfig:
    """A distillation of a run's per-goal policies into one multi-goal policy.

    Attributes:
      teachers: a folder with one policy checkpoint folder per goal (`experiments.rpl_all`'s <run>/policies/).
      out: where student/ and distill.md/json go; must not exist or be empty.
      distill: the distillation's settings (rpl_all's paper preset by default; `--distill.goal-input`: a
        student whose low level also sees the goal).
      distill_rollouts: rollouts per goal per round.
      eval_rollouts: evaluation rollouts per goal and stage.
      seed: the PRNG root of the distillation's rollouts and minibatches and of the evaluation (-1: the
        teachers' run's seed). The student always starts from the teachers' own RIL policy (the run's seed):
        another RIL seed starts it from an imitation the teachers never saw (low-level KL ~2-3x higher).
      dataset: the play data file (empty: the one the run names).
      cache_dir: the data and RIL cache (empty: the run's).
      progress: a progress bar in RIL training (if it is trained again).
    """

    teachers: Annotated[str, tyro.conf.Positional]
    out: str
    distill: DistillConfig = AG.PRESETS["paper"].distill  # noqa: RUF009 (frozen)
    distill_rollouts: int = 100
    eval_rollouts: int = 100
    seed: int = -1
    dataset: str = ""
    cache_dir: str = ""
    progress: bool = False


def teacher_folders(config: DistillRunConfig) -> list[Path]:
    """The teachers' checkpoint folders, in name order (each holds a `{step:012d}/` checkpoint)."""
    root = Path(config.teachers)
    common.require(root.is_dir(), f"teachers folder {root} does not exist")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and common.checkpoint_meta(p) is not None)
    common.require(len(folders) >= 2, f"{root} holds {len(folders)} policy checkpoint folder(s); expected one per "
                   "goal, at least 2 (experiments.rpl_all's <run>/policies/)")
    return folders


def run_config(config: DistillRunConfig, metas: list[dict]) -> AG.RPLAllConfig:
    """The teachers' run's RPLAllConfig with this command's distillation, evaluation and data paths (its seed
    stays the run's: it names the RIL initialisation)."""
    stored = [m.get("config") for m in metas]
    common.require(all(isinstance(c, dict) and "distill" in c and "rrf" in c for c in stored),
                   f"the policies in {config.teachers} were not written by experiments.rpl_all (their checkpoints "
                   "store no rpl_all settings); distillation needs rpl_all's policies/<goal>/ folders")
    common.require(all(m.get("kind") == "hierarchical" and m.get("goal") for m in metas),
                   f"every teacher in {config.teachers} must be one goal's relay (hierarchical) policy")
    same = lambda c: {k: v for k, v in c.items() if k not in ("resume", "run_dir", "out_dir")}  # noqa: E731
    common.require(all(same(c) == same(stored[0]) for c in stored),
                   f"the teachers in {config.teachers} come from runs with different settings")
    common.require(len({m.get("data_version") for m in metas}) == 1,
                   f"the teachers in {config.teachers} were trained on different play data")
    base = common.from_jsonable(AG.RPLAllConfig, stored[0])
    data = base.data
    if config.dataset:
        data = dataclasses.replace(data, dataset=config.dataset)
    if config.cache_dir:
        data = dataclasses.replace(data, cache_dir=config.cache_dir)
    return dataclasses.replace(
        base, distill=config.distill, distill_rollouts=config.distill_rollouts, eval_rollouts=config.eval_rollouts,
        data=data, progress=config.progress)


def validate(config: DistillRunConfig) -> None:
    """Every check that needs no compile: the flags, the output folder, the teachers' checkpoints and settings."""
    req = common.require
    req(config.distill_rollouts >= 1, f"--distill-rollouts must be >= 1, got {config.distill_rollouts}")
    req(config.eval_rollouts >= 1, f"--eval-rollouts must be >= 1, got {config.eval_rollouts}")
    out = Path(config.out)
    req(not out.exists() or (out.is_dir() and not any(out.iterdir())),
        f"--out {out} exists and is not empty; choose a new folder (an earlier distillation is never overwritten)")
    metas = [common.checkpoint_meta(p)[1] for p in teacher_folders(config)]
    cfg = run_config(config, metas)
    goals = [KR.parse_goal(m["goal"]) for m in metas]
    req(len(set(goals)) == len(goals), f"two teachers in {config.teachers} share a goal")
    samples = len(goals) * cfg.distill_rollouts * cfg.rrf.num_steps
    req(samples <= cfg.distill.capacity, f"--distill.capacity ({cfg.distill.capacity}) must hold one round of "
        f"samples ({len(goals)} goals x {cfg.distill_rollouts} rollouts x {cfg.rrf.num_steps} steps = {samples})")
    from rpl_jax.engine import check_engines

    check_engines(cfg)  # the run's engine must run here, before anything compiles


def format_table(rows: list[dict], info: dict) -> str:
    lines = [f"# Distillation of {len(rows)} fine-tuned relay policies into one", "",
             "| goal | RIL success | fine-tuned success | distilled success | distilled step completion |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['goal']} | {100 * r['ril_success']:.0f} % | {100 * r['finetuned_success']:.0f} % | "
                     f"{100 * r['distilled_success']:.0f} % | {r['distilled_step_completion']:.2f} |")
    mean = lambda k: 100 * float(np.mean([r[k] for r in rows]))  # noqa: E731
    lines.append(f"| **mean** | {mean('ril_success'):.1f} % | {mean('finetuned_success'):.1f} % | "
                 f"{mean('distilled_success'):.1f} % | |")
    d = info["distill"]
    rounds = ", ".join(f"{h['distill/low_kl']:.2f}" for h in info["distill_history"])
    lines += ["", f"- teachers: {info['teachers']} ({info['variant']}-RPL, {info['iterations']} iterations); "
              f"{info['eval_rollouts']} evaluation rollouts per goal and stage (policy means), seed {info['seed']}",
              f"- distillation: {d['dagger_rounds'] + 1} rounds of {info['distill_rollouts']} rollouts per goal, "
              f"{d['steps_per_round']} Adam steps of batch {d['batch_size']} per round (lr {d['learning_rate']:g}); "
              f"low-level KL after each round: {rounds}",
              f"- wall-clock: distillation {info['distill_seconds']:.0f} s, total {info['seconds']:.0f} s on "
              f"{info['device']}",
              f"- data: {info['data_version']}; commit {info['commit']}", f"- command: `{info['command']}`", ""]
    return "\n".join(lines)


def main(config: DistillRunConfig, env: Any = None) -> dict:
    """Validate, distil, evaluate, write `<out>/student/` and `<out>/distill.{md,json}`; `env` replaces the
    KitchenEnv of the run's settings (tests)."""
    validate(config)
    t_start = time.time()
    commit = common.git_commit()
    folders = teacher_folders(config)
    loaded = [common.load_policy(p) for p in folders]
    cfg = run_config(config, [m for _, m in loaded])
    # The run's own goal order (its rollout keys are split over the goal axis): the same teachers and settings give
    # rpl_all's student itself.
    order = {g: i for i, g in enumerate(AG.goal_names(cfg))}
    loaded.sort(key=lambda pm: order.get(KR.parse_goal(pm[1]["goal"]), len(order)))
    metas = [m for _, m in loaded]
    names = [KR.parse_goal(m["goal"]) for m in metas]
    common.enable_compilation_cache(Path(cfg.data.cache_dir) / "jax")
    relay, play, version, source = load_relay_data(cfg.data)
    common.require(version == metas[0]["data_version"],
                   f"the play data ({source}: {version}) is not the teachers' ({metas[0]['data_version']}); pass "
                   "--dataset with the file they trained on")
    ril_params, _ = ril_initialisation(cfg, relay, version)
    env = KitchenEnv(cfg.env) if env is None else env
    goals = make_goals(names, play, cfg.data.goal_state)
    teachers = jax.tree.map(lambda *x: np.stack(x), *[p for p, _ in loaded])  # [K]
    seed = cfg.seed if config.seed < 0 else config.seed
    root = jax.random.PRNGKey(seed)
    t_d = time.time()
    student, history = AG.distill_teachers(env, cfg, teachers, ril_params, goals,
                                           jax.random.fold_in(root, AG.DISTILL_KEY))
    distill_seconds = time.time() - t_d
    # Everything is written into a staging folder beside --out and moved into place at the end: an interrupted
    # distillation leaves no half-written --out (the staging folder is removed).
    out = Path(config.out)
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    try:
        saved = {"variant": cfg.rrf.variant, "physics": metas[0].get("physics", "mjx"),
                 "iteration": metas[0].get("iteration"), "data_version": version,
                 "config": common.to_jsonable(cfg), "teachers": str(config.teachers)}
        common.save_policy(staging / "student", int(metas[0].get("iteration") or 0), student,
                           common.policy_meta(student, goals=[list(g) for g in names], **saved,
                                              **goal_states_meta(names, goals)))
        rows = AG.evaluate_stages(env, cfg, names, goals, ril_params, teachers, student, root)
        info = {"command": common.command_line(), "teachers": str(config.teachers), "variant": cfg.rrf.variant,
                "iterations": metas[0].get("iteration"), "eval_rollouts": cfg.eval_rollouts, "seed": seed,
                "distill": common.to_jsonable(cfg.distill), "distill_rollouts": cfg.distill_rollouts,
                "distill_history": history, "distill_seconds": distill_seconds, "seconds": time.time() - t_start,
                "device": jax.devices()[0].device_kind, "data_version": version, "data_source": source,
                "commit": commit, "date": time.strftime("%Y-%m-%d")}
        report = {"rows": rows, "info": info}
        text = format_table(rows, info)
        common.write_json(staging / "distill.json", report)
        common.atomic_write_text(staging / "distill.md", text)
        if out.exists():
            out.rmdir()  # empty (validate), unless another process filled it meanwhile: then this fails, loses nothing
        staging.rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(text)
    return report


def cli(args: list[str] | None = None):
    return common.run_cli(main, DistillRunConfig, validate, args,
                          description="Distil fine-tuned per-goal relay policies into one multi-goal policy")


if __name__ == "__main__":
    cli()
