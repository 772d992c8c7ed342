"""The settings the learning drivers share, defined once so that a flag means the same thing in each:
`ExperimentConfig` (every driver that trains from play data and evaluates: `experiments.rpl`, `experiments.rpl_all`,
`experiments.compare`) and `FineTuneConfig` (the fine-tuning drivers with checkpoints: `experiments.rpl`,
`experiments.rpl_all`). Each driver's config subclasses one and adds its own fields."""

from __future__ import annotations

import dataclasses

from experiments.datasets import DataConfig
from rpl_jax.networks import PolicyConfig
from rpl_jax.ril import RILConfig


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """What every learning driver shares. The defaults are the drivers' `tiny` presets (CPU smoke runs).

    Attributes:
      iterations: fine-tuning iterations in total (per goal).
      eval_rollouts: rollouts per goal of each evaluation (policy means; observation noise makes them differ).
      progress: show progress bars.
      data: play data and relabelling windows.
      ril: imitation settings.
      policy: network shape of every policy (both levels; flat policies are the low-level network).
    """

    iterations: int = 2
    eval_rollouts: int = 2
    progress: bool = True
    data: DataConfig = DataConfig(num_demos=23)  # noqa: RUF009 (frozen)
    ril: RILConfig = RILConfig()  # noqa: RUF009 (frozen)
    policy: PolicyConfig = PolicyConfig()  # noqa: RUF009 (frozen)


@dataclasses.dataclass(frozen=True)
class FineTuneConfig(ExperimentConfig):
    """The fine-tuning drivers' settings beyond `ExperimentConfig` (checkpoints, resume, the RIL initialisation).

    Attributes:
      iterations: RRF iterations in total (a resumed run may raise it).
      iters_per_chunk: iterations per jitted lax.scan chunk (one host round trip each).
      checkpoint_every: iterations between checkpoints (a multiple of iters_per_chunk).
      keep_checkpoints: newest checkpoints kept.
      seed: seed of RIL, fine-tuning and evaluation.
      run_dir: output directory; empty: a folder under runs/ named after the run's settings.
      resume: continue from the newest checkpoint in run_dir.
      stop_after: stop after this many iterations of this invocation, as if killed (0: never; tests).
      stop_after_seconds: end this invocation, with a checkpoint, at the last chunk's end that keeps it within this
        many seconds of its start (0: never): after each chunk it stops if one more, as long as that one, would end
        past it. A piece of a wall-clock-limited run (a GPU call's limit) then loses no work to a kill.
      ril_steps: Adam steps of the RIL initialisation.
      ril_chunk_steps: RIL steps per jitted chunk.
      ril_checkpoint: initialise from this checkpoint (load_policy) instead of the cached RIL.
      ril: imitation settings (method must be "ril").
      tensorboard: also write TensorBoard event files beside metrics.jsonl, its rows' numbers flushed as they
        come, to watch a long run live (`tensorboard --logdir runs`; experiments/logging_tb.py).
    """

    iters_per_chunk: int = 1
    checkpoint_every: int = 1
    keep_checkpoints: int = 3
    seed: int = 0
    run_dir: str = ""
    resume: bool = False
    stop_after: int = 0
    stop_after_seconds: float = 0.0
    ril_steps: int = 200
    ril_chunk_steps: int = 100
    ril_checkpoint: str = ""
    tensorboard: bool = False
