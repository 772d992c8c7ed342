"""Which element of a goal a policy loses between two physics: per element, how often and how soon it is done.

    python -m benchmarks.element_gap results/rpl_all_stock_17goals/policies/microwave-kettle-hinge_cabinet-slide_cabinet \
        --rollouts 50 --physics c c@0.002 reference --out gap.json

`experiments.transfer` says how much success a policy keeps in gymnasium-robotics' FrankaKitchen-v1 against its
training physics; this says where it goes. One per-goal policy checkpoint, R rollouts of its policy means (the
drivers' evaluation) in each `--physics` ("c": the run's own model and solver settings stepped by C MuJoCo;
"reference": FrankaKitchen-v1's own step, control loop, noise and physics; "c@0.002": the run's model at
another timestep, to tell a timestep's part in a gap from the rest), world i seeded (seed, i) in each. For
each goal element it reports the fraction of rollouts that end with it done, that ever had it done, the mean first
step it was done, and the fraction that did the goal's elements in the goal's order; with --trace N, also the
element states of the first N worlds every 10 steps, to see a lost element's mechanism (a door that swings back,
a kettle that is dropped).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from experiments import common  # first: it sets XLA_FLAGS

import numpy as np

from experiments import datasets
from experiments.datasets import DataConfig
from experiments.checkpoint_eval import run_env_config
from experiments.evaluation import _compiled_c_step
from rpl_jax import c_rollout
from rpl_jax import kitchen_rules as KR


PHYSICS = ("c", "reference")


def parse_physics(text: str) -> tuple[str, float | None]:
    """"c", "reference" or "c@<timestep>" (the run's model at another timestep, the same 0.08 s control period:
    round(0.08 / timestep) substeps) -> (kind, timestep or None). A bad name is a one-line error."""
    kind, _, dt = text.partition("@")
    try:
        timestep = float(dt) if dt else None
    except ValueError:
        timestep = -1.0
    if kind not in PHYSICS or (dt and (kind != "c" or timestep is None or not 0 < timestep <= 0.08)):
        raise SystemExit(f"unknown physics {text!r}; choose from {list(PHYSICS)} or 'c@<timestep in s>' "
                         "(e.g. c@0.002)")
    return kind, timestep


def element_done(qpos: np.ndarray, eps: float) -> np.ndarray:
    """[T, B, S] true qpos -> [T, B, 7] bool: each element within eps of its fixed target (the judge's test)."""
    return np.asarray(KR.element_goal_distances(qpos) < eps)


def summarise(done: np.ndarray, goal: tuple[str, ...]) -> dict:
    """[T, B, 7] per-step element completion of one goal's rollouts -> per goal element: "end" (fraction done at the
    last step), "ever", "first_step" (mean first step done, over the rollouts that did it), and "in_order" (the
    fraction of rollouts whose goal elements were first done in the goal's order, each of them done)."""
    idx = [KR.ELEMENTS.index(e) for e in goal]
    first = np.where(done.any(0), done.argmax(0), -1)  # [B, 7]
    out = {}
    for e, k in zip(goal, idx):
        did = first[:, k] >= 0
        out[e] = {"end": float(done[-1, :, k].mean()), "ever": float(did.mean()),
                  "first_step": float(first[did, k].mean()) if did.any() else None}
    f = first[:, idx]
    ordered = (f >= 0).all(1) & (np.diff(f, axis=1) >= 0).all(1)
    return {"elements": out, "success": float(done[-1][:, idx].all(1).mean()), "in_order": float(ordered.mean())}


def load(checkpoint: str, dataset: str | None = None, allow_other_data: bool = False) -> tuple:
    """A per-goal checkpoint -> (params, meta, goal names, [1] goals): read once for every physics."""
    params, meta = common.load_policy(checkpoint)
    data = common.from_jsonable(DataConfig, meta.get("config", {}).get("data", {}))
    if dataset:
        data = dataclasses.replace(data, dataset=dataset)
    goal = KR.parse_goal(meta["goal"])
    goals, _ = datasets.policy_goals(meta, [goal], data, allow_other_data, log=lambda *_: None)
    return params, meta, goal, goals


def rollouts(loaded: tuple, physics: str, num: int, seed: int, reset_noise: float,
             num_steps: int = 280) -> tuple[np.ndarray, float]:
    """The policy means of a `load`ed checkpoint, `num` rollouts in `physics` (`parse_physics`) -> (true qpos
    [T, B, S], the judge's eps)."""
    kind, timestep = parse_physics(physics)
    params, meta, _, goals = loaded
    env_cfg = run_env_config(meta)
    if timestep is not None:
        env_cfg = dataclasses.replace(env_cfg, model=dataclasses.replace(env_cfg.model, timestep=timestep))
    env = common.kitchen_env(dataclasses.replace(env_cfg, episode_length=num_steps, reset_noise=reset_noise))
    high_period = int(meta.get("config", {}).get("rrf", {}).get("high_period", 30))
    act = _compiled_c_step(common.policy_kind(params) == "hierarchical", high_period)
    cfg = env.config
    goal_states = np.repeat(np.asarray(goals.state, np.float32), num, axis=0)
    qpos, _, _ = c_rollout.run_c(act, params, env.mj_model, goal_states, num_steps, seed, cfg.robot_noise_ratio,
                                 cfg.object_noise_ratio, reset_noise=reset_noise, reference=kind == "reference")
    return qpos, cfg.eps


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", help="a policy checkpoint folder (experiments.evaluate loads the same)")
    p.add_argument("--physics", nargs="+", default=list(PHYSICS),
                   help="c, reference, or c@<timestep> (the run's model at that timestep)")
    p.add_argument("--rollouts", type=int, default=50, help="rollouts per physics (the same seeds in each)")
    p.add_argument("--seed", type=int, default=0, help="world i is seeded (seed, i): its observation and start noise")
    p.add_argument("--reset-noise", type=float, default=0.0,
                   help="arm-joint noise at reset, radians (0: FrankaKitchen-v1's fixed start)")
    p.add_argument("--num-steps", type=int, default=280, help="control steps per episode (280: the paper's)")
    p.add_argument("--dataset", default=None, help="the run's play data file (default: as its checkpoint names)")
    p.add_argument("--trace", type=int, default=0, help="also keep the element states of this many worlds")
    p.add_argument("--allow-other-data", action="store_true",
                   help="a policy without stored goal states: goal states from play data other than its own")
    p.add_argument("--out", default=None, help="write the report as JSON here")
    args = p.parse_args(argv)
    for physics in args.physics:
        parse_physics(physics)
    report = {"checkpoint": args.checkpoint, "rollouts": args.rollouts, "seed": args.seed,
              "reset_noise": args.reset_noise, "num_steps": args.num_steps, "command": common.command_line(),
              "commit": common.git_commit(), "date": time.strftime("%Y-%m-%d"), "physics": {}}
    try:
        loaded = load(args.checkpoint, args.dataset, args.allow_other_data)
    except datasets.PlayDataMismatch as err:
        raise SystemExit(f"error: {err}") from None
    goal = loaded[2]
    for physics in args.physics:
        t0 = time.time()
        qpos, eps = rollouts(loaded, physics, args.rollouts, args.seed, args.reset_noise, args.num_steps)
        row = summarise(element_done(qpos, eps), goal)
        row["seconds"] = time.time() - t0
        if args.trace:
            idx = sorted({i for e in goal for i in KR.ELEMENT_INDICES[e]})
            row["trace"] = {"entries": idx, "every": 10,
                            "states": qpos[::10, :args.trace][:, :, idx].round(4).tolist()}
        report["physics"][physics] = row
        print(f"{physics}: success {100 * row['success']:.0f} %, in order {100 * row['in_order']:.0f} %; "
              + "; ".join(f"{e} end {100 * v['end']:.0f} % ever {100 * v['ever']:.0f} % "
                          f"(step {v['first_step'] if v['first_step'] is None else round(v['first_step'])})"
                          for e, v in row["elements"].items()), flush=True)
    if args.out:
        common.write_json(Path(args.out), report)
    return report


if __name__ == "__main__":
    main()
