"""The evaluation of one saved policy on its compound goal(s), over seeds and start-noise levels, in any physics:
`experiments.evaluate`'s core (its command line and usage are there), shared with `experiments.transfer`, which runs
it for every final policy of a run."""


from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Annotated, Any

import jax
import numpy as np
import tyro

from experiments import common, datasets  # before any rpl_jax import: it sets XLA_FLAGS before a backend starts
from experiments.datasets import DataConfig, make_goals
from experiments.evaluation import evaluate_policy, evaluate_replay
from experiments.physics import EVAL_PHYSICS, EvalPhysics
from experiments.physics import resolve as resolve_physics
from rpl_jax import baselines as BL
from rpl_jax import kitchen_rules as KR
from rpl_jax.relabel import make_relay_data
from rpl_jax.env_mjx import KitchenConfig

NEAREST = "nearest"


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    """The evaluation of one saved policy.

    Attributes:
      checkpoint: a run's checkpoint folder (its newest checkpoint is used), one checkpoint, or "nearest" (the
        nearest-neighbour baseline on --goal).
      goal: compound goal (comma-separated element names); empty: the one stored with the checkpoint, or every goal
        of a distilled multi-goal policy (`experiments.rpl_all`'s student/), evaluated together.
      dataset: play data for the goal state (`DataConfig.goal_state`) and nearest neighbour's demos; empty: the
        checkpoint's run's (for nearest: scripted play, generated once into the cache).
      physics: "mjx" (KitchenEnv), "c" (C MuJoCo on the host's cores, the run's own model), "reference"
        (gymnasium-robotics' FrankaKitchen-v1 itself: its control loop, noise, stock model and physics, in C MuJoCo;
        the transfer check of a policy trained in KitchenEnv), "auto" (mjx on a GPU/TPU, c on a CPU).
      eval_rollouts: worlds per (noise level, seed).
      seeds: evaluation seeds per noise level (observation noise, and the start noise when there is some).
      seed: the first evaluation seed.
      reset_noise: arm-joint noise levels at reset, radians (0: the fixed start of FrankaKitchen-v1).
      num_steps: control steps per episode (280: the paper's).
      high_period: a relay policy's H, steps per subgoal; 0: the checkpoint's run's (30 where it stores none).
      out: write the results as JSON here (nothing written if empty).
      allow_other_data: evaluate a policy that stores no goal states toward goal states made from play data other
        than its own (its meta's data_version; another goal input than in training), instead of failing.
    """

    checkpoint: Annotated[str, tyro.conf.Positional]
    goal: str = ""
    dataset: str = ""
    physics: EvalPhysics = "auto"
    eval_rollouts: int = 100
    seeds: int = 3
    seed: int = 0
    reset_noise: tuple[float, ...] = (0.0,)
    num_steps: int = 280
    high_period: int = 0
    out: str = ""
    allow_other_data: bool = False


def _task_counts(ev: dict) -> dict:
    """FrankaKitchen-v1's own count of one evaluation (`rollout.score_worlds`' "success_tasks", "tasks_completed":
    every goal element reached at some step, each counted when first reached), where its path gives them."""
    if "eval/mean_success_tasks" not in ev:
        return {}
    return {"success_tasks": 100.0 * float(ev["eval/mean_success_tasks"]),
            "tasks_completed": float(ev["eval/mean_tasks_completed"]),
            "per_goal_success_tasks": [100.0 * float(x) for x in np.atleast_1d(ev["eval/success_tasks"])]}


def validate(config: EvaluateConfig) -> None:
    req = common.require
    req(config.physics in EVAL_PHYSICS, f"--physics must be one of {', '.join(EVAL_PHYSICS)}, got {config.physics!r}")
    req(config.eval_rollouts >= 1, f"--eval-rollouts must be >= 1, got {config.eval_rollouts}")
    req(config.seeds >= 1, f"--seeds must be >= 1, got {config.seeds}")
    req(config.num_steps >= 1, f"--num-steps must be >= 1, got {config.num_steps}")
    req(config.high_period >= 0, f"--high-period must be >= 0 (0: the checkpoint's), got {config.high_period}")
    req(bool(config.reset_noise) and all(r >= 0 for r in config.reset_noise),
        f"--reset-noise needs one or more levels >= 0, got {list(config.reset_noise)}")
    if config.checkpoint == NEAREST:
        req(bool(config.goal), "nearest neighbour needs --goal (comma-separated element names)")
        KR.parse_goal(config.goal)
    else:
        found = common.checkpoint_meta(config.checkpoint, strict=True)  # a damaged one: one line naming it
        if found is None:
            raise FileNotFoundError(f"{config.checkpoint}: neither a checkpoint nor a folder of checkpoints "
                                    f"(nor '{NEAREST}')")
        _, meta = found
        req(bool(config.goal or meta.get("goal") or meta.get("goals")),
            f"{config.checkpoint} stores no goal (an imitation checkpoint?): pass --goal")
        goal_list(config, meta)
    if config.dataset:  # read whole, as the training drivers check --data.dataset: one line naming the file
        datasets.check_dataset("--dataset", config.dataset)
    elif (config.checkpoint != NEAREST and meta.get("config", {}).get("data", {}).get("dataset")
          and not datasets.stores_goal_states(meta, goal_list(config, meta))):
        stored = meta["config"]["data"]["dataset"]  # the run's own play data, read again for the goal state
        try:
            datasets.read_dataset(stored)
        except (ValueError, FileNotFoundError) as err:
            raise type(err)(f"{config.checkpoint}'s run read its play data from {stored} (its --data.dataset), "
                            f"which fails now: {' '.join(str(err).split())}; pass --dataset to give the file") from None
    if config.out:
        req(not Path(config.out).is_dir(), f"--out {config.out} is a folder; give a .json file path")


def goal_list(config: EvaluateConfig, meta: dict) -> list[tuple[str, ...]]:
    """The goals to evaluate: --goal, else the checkpoint's goal, else all of its goals (a distilled multi-goal
    policy, `experiments.rpl_all`'s student/, stores the list)."""
    if config.goal:
        return [KR.parse_goal(config.goal)]
    if meta.get("goal"):
        return [KR.parse_goal(meta["goal"])]
    return [KR.parse_goal(g) for g in meta["goals"]]


def run_env_config(meta: dict) -> KitchenConfig:
    """The KitchenConfig the checkpoint's run trained in (the defaults where it stores none)."""
    return common.from_jsonable(KitchenConfig, meta.get("config", {}).get("env", {}))


def main(config: EvaluateConfig) -> dict[str, Any]:
    validate(config)
    common.git_commit()  # the commit of the code this process imported (read once)
    nearest = config.checkpoint == NEAREST
    if nearest:
        params, meta = None, {"goal": list(KR.parse_goal(config.goal)), "physics": "-", "iteration": None}
    else:
        params, meta = common.load_policy(config.checkpoint)
    stored = meta.get("config", {})
    data = common.from_jsonable(DataConfig, stored.get("data", {}))
    if config.dataset:
        data = dataclasses.replace(data, dataset=config.dataset)
    goal_set = goal_list(config, meta)
    goal_names = goal_set[0]
    if nearest:
        play, source = datasets.load_or_generate_play_data(data.dataset or None, data.num_demos, data.data_seed,
                                                         data.cache_dir, physics=data.physics, scene=data.scene)
        goals = make_goals(goal_set, play, data.goal_state)  # [K]
        relay = make_relay_data(play.states, play.actions, play.lengths, w_low=data.w_low, w_high=data.w_high)
        params, demo = BL.nearest_neighbour_actions(relay, jax.tree.map(lambda x: x[0], goals))
        meta["demo"] = int(demo)
    else:
        goals, source = datasets.policy_goals(meta, goal_set, data, config.allow_other_data)  # [K]
    physics = resolve_physics(config.physics)
    base_env = run_env_config(meta)
    what = (f"nearest neighbour (demo {meta['demo']} replayed open loop)" if nearest else
            f"{config.checkpoint} (iteration {meta.get('iteration', '?')}, trained with "
            f"{meta.get('physics', 'mjx')} physics)")
    on = ", ".join(goal_names) if len(goal_set) == 1 else f"{len(goal_set)} goals"
    print(f"{what} on {on}: {physics} physics, {config.eval_rollouts} rollouts x {config.seeds} seeds"
          + ("" if len(goal_set) == 1 else " per goal"))
    high_period = config.high_period or int(stored.get("rrf", {}).get("high_period", 30))
    evaluate = evaluate_replay if nearest else functools.partial(evaluate_policy, high_period=high_period)
    rows = []
    for noise in config.reset_noise:
        env = common.kitchen_env(dataclasses.replace(base_env, episode_length=config.num_steps,
                                                     reset_noise=float(noise)))
        per_seed = []
        for s in range(config.seeds):
            t0 = time.time()
            ev = evaluate(env, params, jax.random.fold_in(jax.random.PRNGKey(config.seed), s), goals,
                          config.eval_rollouts, physics)
            per_seed.append({"seed": config.seed + s, "success": 100.0 * float(ev["eval/mean_success"]),
                             "step_completion": float(ev["eval/mean_step_completion"]),
                             "per_goal_success": [100.0 * float(x) for x in np.atleast_1d(ev["eval/success"])],
                             **_task_counts(ev), "seconds": time.time() - t0})
        tasks = [r["success_tasks"] for r in per_seed if "success_tasks" in r]
        succ = np.array([r["success"] for r in per_seed])
        comp = np.array([r["step_completion"] for r in per_seed])
        per_goal = np.array([r["per_goal_success"] for r in per_seed]).mean(axis=0)  # [K], mean over seeds
        row = {"reset_noise": float(noise), "success_mean": float(succ.mean()), "success_std": float(succ.std()),
               "step_completion_mean": float(comp.mean()), "per_goal_success_mean": per_goal.tolist(),
               "per_seed": per_seed}
        if tasks:  # FrankaKitchen-v1's own count (every goal element reached at some step), where the path gives it
            row["success_tasks_mean"] = float(np.mean(tasks))
            row["tasks_completed_mean"] = float(np.mean([r["tasks_completed"] for r in per_seed]))
            row["per_goal_success_tasks_mean"] = np.mean([r["per_goal_success_tasks"] for r in per_seed],
                                                         axis=0).tolist()
        rows.append(row)
        print(f"  reset noise {noise:g} rad: success {row['success_mean']:.1f} +- {row['success_std']:.1f} % "
              f"(seeds: {', '.join(f'{v:.0f}' for v in succ)}), step completion {comp.mean():.2f} of "
              f"{len(goal_names)}" + ("" if len(goal_set) == 1 else
                                      f"; lowest goal {per_goal.min():.0f} % ({', '.join(goal_set[int(per_goal.argmin())])})")
              + ("" if not tasks else f"; FrankaKitchen-v1's task count (each element when first reached): success "
                                      f"{row['success_tasks_mean']:.1f} %, {row['tasks_completed_mean']:.2f} tasks"),
              flush=True)
    result = {"checkpoint": str(config.checkpoint), "iteration": meta.get("iteration"), "demo": meta.get("demo"),
              "trained_physics": meta.get("physics", "mjx"), "physics": physics, "goal": list(goal_names),
              "goals": [list(g) for g in goal_set],
              "play_data": source, "eval_rollouts": config.eval_rollouts, "num_steps": config.num_steps,
              "high_period": None if nearest else high_period,
              "rows": rows, "command": common.command_line(), "commit": common.git_commit(),
              "jax_backend": jax.default_backend(), "date": time.strftime("%Y-%m-%d")}
    if config.out:
        common.write_json(Path(config.out), result)
        print(f"wrote {config.out}")
    return result
