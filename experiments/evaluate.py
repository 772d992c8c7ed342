"""Evaluate a saved policy on its compound goal: several evaluation seeds and start-noise levels, in MJX or in
C MuJoCo, from a checkpoint alone.

    python -m experiments.evaluate runs/rpl/microwave-kettle-light_switch-slide_cabinet_iril_seed0/checkpoints \
        --seeds 3 --reset-noise 0 0.1 --physics c --out results/eval.json

`nearest` in place of a checkpoint evaluates the nearest-neighbour baseline on --goal instead (open-loop replay
of the play demo whose end state is nearest the goal, `baselines.nearest_neighbour_actions`), with the same
seeds and noise: the reference a fine-tuned policy from perturbed starts is measured against.

The checkpoint (a run's checkpoint folder, or one `{step:012d}/` checkpoint) holds the policy and, for runs of
experiments.rpl / compare / rpl_all, the goal and the data settings that make the goal state; --goal and
--dataset override them. Each (noise level, seed) pair is `eval_rollouts` worlds with the policy means, scored
as the training runs' evaluations (`experiments.evaluation.evaluate_policy`). Use it to check that a policy
trained in one engine works in the other, or in FrankaKitchen-v1 itself (`--physics`), and how it copes with starts away from the fixed one
(`--reset-noise`: uniform noise of that many radians on the arm joints at reset). Flags, the checkpoint and the
--dataset file (read whole, as the training drivers read theirs) are checked before anything is evaluated or
written: a problem is one line naming it.
"""

from __future__ import annotations

from experiments import common  # before any rpl_jax import: it sets XLA_FLAGS before a backend starts
from experiments.checkpoint_eval import NEAREST, EvaluateConfig, goal_list, main, run_env_config, validate

__all__ = ["NEAREST", "EvaluateConfig", "cli", "goal_list", "main", "run_env_config", "validate"]


def cli(args: list[str] | None = None):
    return common.run_cli(main, EvaluateConfig, validate, args=args,
                          description="Evaluate a saved policy on its compound goal.")


if __name__ == "__main__":
    cli()
