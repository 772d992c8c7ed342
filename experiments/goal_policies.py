"""The fine-tuned policy of every goal of an `experiments.rpl_all` run at one of its checkpoints, as plain policy
checkpoints, so that a run in progress can be evaluated and checked in FrankaKitchen-v1 while it goes on:

    python -m experiments.goal_policies runs/paper_dapg_stock_0.002         # -> <run>/checkpoint_policies/<iteration>/
    python -m experiments.evaluate runs/paper_dapg_stock_0.002/checkpoint_policies/000107/<goal> --physics reference
    python -m experiments.transfer runs/paper_dapg_stock_0.002/checkpoint_policies/000107 --no-student

A goal-batched checkpoint stores the K goals' policies [K, ...] in its training state and the run's RIL policy as
its policy (what a resume and the distillation start from), so `experiments.evaluate` does not read it itself. Each
`<out>/<goal slug>/` written here is what the run writes to `policies/<goal>/` after its last iteration (the same
meta: goal, goal state, variant, settings, iteration), taken from the newest intact checkpoint, or `--iteration N`'s.
Nothing but the checkpoint is read (the goal states travel in it). The folder is written beside `<out>` and renamed
into place when whole; an `<out>` that exists is never touched.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from pathlib import Path
from typing import Annotated

import jax
import jax.numpy as jnp
import tyro
from flax import serialization

from experiments import common  # before any rpl_jax import: it sets XLA_FLAGS before a backend starts
from experiments import checkpoints
from experiments.all_goals import RPLAllConfig, save_goal_policies
from rpl_jax import kitchen_rules as KR
from rpl_jax.networks import init_hierarchical

GOAL_BATCHED = "goal_batched_rrf"


@dataclasses.dataclass(frozen=True)
class GoalPoliciesConfig:
    """The per-goal policies of one checkpoint of an rpl_all run.

    Attributes:
      run_dir: an `experiments.rpl_all` run folder (its checkpoints/), its checkpoints/, or one `{step:012d}/`
        checkpoint.
      iteration: the checkpoint of this iteration (0: the newest intact one).
      out: the folder to write (one sub-folder per goal); empty: <run>/checkpoint_policies/<iteration, 6 digits>.
    """

    run_dir: Annotated[str, tyro.conf.Positional]
    iteration: int = 0
    out: str = ""


def _checkpoints(config: GoalPoliciesConfig) -> Path:
    """The folder of checkpoints: the run's checkpoints/, or run_dir itself where it holds them (a checkpoint
    named itself: its folder)."""
    run = Path(config.run_dir)
    if checkpoints.is_checkpoint_dir(run):
        return run.parent
    return run if checkpoints.step_dirs(run) and not (run / "checkpoints").is_dir() else run / "checkpoints"


def _run_folder(config: GoalPoliciesConfig) -> Path:
    return _checkpoints(config).parent


def source(config: GoalPoliciesConfig, say: bool = False) -> checkpoints.Intact:
    """The checkpoint to read: --iteration's, else the newest intact one (with `say`, each damaged newer one is
    reported in one line on stderr)."""
    ckpts, run = _checkpoints(config), Path(config.run_dir)
    if config.iteration or checkpoints.is_checkpoint_dir(run):
        step = ckpts / f"{config.iteration:012d}" if config.iteration else run
        return checkpoints.newest_intact(step)[0]
    intact, damaged = checkpoints.newest_intact(ckpts)
    for where, cause in damaged if say else ():
        print(f"warning: checkpoint {where} is damaged ({cause}); reading {intact.path}, the newest intact one",
              file=sys.stderr)
    return intact


def out_dir(config: GoalPoliciesConfig, iteration: int) -> Path:
    return Path(config.out) if config.out else _run_folder(config) / "checkpoint_policies" / f"{iteration:06d}"


def validate(config: GoalPoliciesConfig) -> None:
    """Every check before anything is read in full or written (one line each)."""
    req = common.require
    req(config.iteration >= 0, f"--iteration must be >= 0 (0: the newest checkpoint), got {config.iteration}")
    ckpts = _checkpoints(config)
    req(ckpts.is_dir(), f"{config.run_dir}: no checkpoints/ folder (not an experiments.rpl_all run, or it has not "
                        f"checkpointed yet)")
    if config.iteration:
        req((ckpts / f"{config.iteration:012d}").is_dir(),
            f"--iteration {config.iteration}: {ckpts} has no such checkpoint; it has "
            f"{', '.join(str(int(p.name)) for p in checkpoints.step_dirs(ckpts)) or 'none'}")
    found = source(config)
    kind = found.meta.get("kind")
    req(kind == GOAL_BATCHED,
        f"{found.path} is a {kind!r} checkpoint, not an experiments.rpl_all run's ({GOAL_BATCHED!r}); "
        f"experiments.evaluate reads a {kind!r} policy itself")
    out = out_dir(config, found.step)
    req(not out.exists(), f"{out} exists: remove it or give another --out")


def main(config: GoalPoliciesConfig) -> Path:
    found = source(config, say=True)
    meta = found.meta
    names = [tuple(g) for g in meta["goals"]]
    run_config = common.from_jsonable(RPLAllConfig, meta["config"])
    params, goal = read_goal_batched(found.path, run_config, len(names))
    out = out_dir(config, found.step)
    staging = out.parent / f".{out.name}.{os.getpid()}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    saved = {"variant": meta["variant"], "physics": "mjx", "iteration": found.step,
             "data_version": meta.get("data_version"), "config": meta["config"], "run_checkpoint": str(found.path)}
    try:
        save_goal_policies(staging, names, goal, params, saved)
        os.rename(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(f"wrote the {len(names)} goals' policies of {found.path} (iteration {found.step}) to {out}/: "
          + ", ".join(KR.goal_slug(g) for g in names[:3]) + (", ..." if len(names) > 3 else ""))
    return out


def read_goal_batched(checkpoint: Path, run_config: RPLAllConfig, k: int) -> tuple[object, KR.Goal]:
    """(params, goal) of a goal-batched checkpoint's training state ([K] stacked: `HierarchicalParams`,
    `kitchen_rules.Goal`), restored into their structure from the run's policy settings; the rest of the state
    (baselines, optimiser moments, IRIL buffers) is read but not kept."""
    raw = checkpoints.read_train_state(checkpoint)
    one = init_hierarchical(jax.random.PRNGKey(0), run_config.policy)
    template = jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), one)
    params = serialization.from_state_dict(template, raw["rrf"]["params"])
    goal = KR.Goal(state=jnp.asarray(raw["rrf"]["goal"]["state"]), elements=jnp.asarray(raw["rrf"]["goal"]["elements"]))
    for got, want in zip(jax.tree.leaves(params), jax.tree.leaves(template)):
        if got.shape != want.shape:
            raise checkpoints.CheckpointError(f"{checkpoint}: a policy array of shape {got.shape} where the run's "
                                              f"settings give {want.shape}")
    return params, goal


def cli(args: list[str] | None = None):
    return common.run_cli(main, GoalPoliciesConfig, validate, args=args,
                          description="The per-goal policies of an rpl_all run's checkpoint, as plain policy "
                                      "checkpoints for experiments.evaluate and experiments.transfer.")


if __name__ == "__main__":
    cli()
