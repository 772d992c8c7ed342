"""Relay policy learning for one compound goal: RIL initialisation, then relay reinforcement fine-tuning.

  python -m experiments.rpl --goal=microwave,kettle,light,slider                 # preset cpu: ~5 min on 2 cores
  python -m experiments.rpl --goal=microwave,kettle,light,slider --preset paper --variant dapg
  python -m experiments.rpl ... --resume                                         # continue a killed run

Pipeline (paper Sec. 4, Algorithm 1):
1. play data: `--data.dataset`, or scripted play generated once into the cache;
2. RIL (Eq. 1) by `rpl_jax.ril`, cached under `<cache>/ril/<data version>-<config hash>/` and reused by
   every later run with the same data and imitation settings (or `--ril-checkpoint PATH`);
3. RRF (Eq. 2-3) with `--variant npg|dapg|iril`: `rrf.make_rrf`'s `train_iteration`, `iters_per_chunk`
   iterations per jitted `lax.scan` (compiled once); between chunks the host appends metrics.jsonl rows,
   moves the progress bar, evaluates every `eval_every` iterations and checkpoints every
   `checkpoint_every` iterations (orbax, atomic, last `keep_checkpoints` kept);
4. final evaluation (policy means, `eval_rollouts` rollouts), summary.json, learning_curve.png, and a
   video of the first evaluation rollout when a MuJoCo GL backend works (skipped with a one-line message
   otherwise); evaluations and the video share one compiled program.

`--physics c` (the CPU path; `auto`, the default, picks it when JAX runs on a CPU and MJX on a GPU or TPU): every
iteration's rollouts and every evaluation step the same MjModel in C MuJoCo on the host's cores (`c_rollout`), the
policy samples through one jitted step and `make_rrf(...).update` is jitted: no MJX program is compiled, and a
paper-size iteration takes ~15 s on 2 cores. Keys are used as in the MJX path,
and checkpoints, --resume (bit-for-bit) and the outputs are the same; the physics engine differs (float64 C
MuJoCo), so the two paths' numbers agree statistically, not bit for bit.

Compiles: the RRF chunk and the evaluation are the only MJX programs (1-3 minutes each on a CPU). They are
memoised per configuration within a process and kept in JAX's persistent compilation cache under
`<data.cache_dir>/jax`, so a --resume or a rerun with another seed loads them instead of recompiling.

The PRNG key lives in the checkpointed driver state and evaluation draws its keys from a separate
stream, so `--resume` after a kill reproduces the uninterrupted run exactly (same compiled chunk, same
keys; bit-for-bit on CPU). Presets give whole settings (`tiny`, a smoke run for the tests; `cpu`, the CLI's default,
which learns on 2 CPU cores in ~5 minutes; `paper`); explicit flags override the preset's values. The run ends with a
few summary lines (also in summary.json): what it reached, what to expect at its size, the paper-size command.
Flags, goals, the dataset file (read whole) and sizes are checked before anything is created or compiled, and an
existing run directory with checkpoints is only ever continued
(`--resume`, which needs one), never overwritten. A run holds a lock on its run directory (a second run into it
fails naming the first's pid; the kernel drops the lock of a killed process), and Ctrl-C or SIGTERM end it with
one line saying where it stopped (exit status 130 / 143).
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import subprocess
import time
from pathlib import Path
from typing import Annotated, Any

import jax
import tyro

from experiments import common, logging_tb  # before any rpl_jax import: common sets XLA_FLAGS
from experiments.finetune_config import FineTuneConfig
from experiments.datasets import DataConfig, goal_states_meta, load_relay_data, make_goals
from experiments.evaluation import make_run_evaluator
from experiments.physics import PHYSICS, Physics
from experiments.physics import resolve as resolve_physics
from experiments.training import (check_resume_data, compiled_rrf, host_rrf, open_run, ril_initialisation,
                                  resume_placeholder, run_finetuning)
from rpl_jax import kitchen_rules as KR
from rpl_jax.env_mjx import KitchenConfig
from rpl_jax.pg import NPGConfig
from rpl_jax.rrf import VARIANTS, RRFConfig
from rpl_jax.rrf_store import stored_state
from rpl_jax.train import DriverState

# Settings that do not change a run's result; a resumed run must agree on all the others.
_VOLATILE = ("resume", "progress", "video", "stop_after", "stop_after_seconds", "keep_checkpoints", "iterations",
             "run_dir", "physics_threads", "tensorboard")
_VOLATILE_DATA = ("cache_dir",)


@dataclasses.dataclass(frozen=True)
class RPLConfig(FineTuneConfig):
    """RPL on one compound goal. The defaults are the `tiny` preset (a CPU smoke run; the CLI's default is the `cpu`
    preset); the settings shared with
    experiments.rpl_all are in `FineTuneConfig` (iterations, checkpoints, seed, run_dir, RIL, data, policy, ...).

    Attributes:
      goal: compound goal, comma-separated element names or aliases (microwave, kettle, light, slider,
        bottom burner, top burner, hinge cabinet, ...).
      eval_every: iterations between evaluations during training (a multiple of iters_per_chunk; 0: only
        the final one).
      evaluate: run the evaluations at all (off: training only, for tests of the loop).
      video: render a rollout of the final policy (needs a MuJoCo GL backend).
      physics: "mjx": rollouts and evaluations in KitchenEnv, the whole iteration one jitted program (the GPU
        path); "c": the same MjModel stepped by C MuJoCo on this machine's CPU cores (`c_rollout`), the
        update jitted (the CPU path: half an H100's MJX speed on 2 cores); "auto": "mjx" when JAX runs on a
        GPU or TPU, "c" on a CPU (the run's fingerprint and summary hold the resolved choice).
      physics_threads: threads stepping the C MuJoCo worlds (0: one per core; results do not depend on it).
      env: kitchen environment (its episode_length must cover the RRF path length).
      rrf: fine-tuning settings; its flags have no prefix (--variant, --num-rollouts, --delta, --gamma, ...).
    """

    goal: str = ",".join(KR.PAPER_GOAL_A)
    eval_every: int = 0
    evaluate: bool = True
    video: bool = True
    physics: Physics = "auto"
    physics_threads: int = 0
    env: KitchenConfig = KitchenConfig(episode_length=60)  # noqa: RUF009 (frozen)
    rrf: Annotated[RRFConfig, tyro.conf.OmitArgPrefixes, tyro.conf.AvoidSubcommands] = RRFConfig(  # noqa: RUF009
        num_rollouts=2, num_steps=60, demo_batch_size=32, iril_capacity=4)


PRESETS: dict[str, RPLConfig] = {
    "tiny": RPLConfig(),
    # The CLI's default (`CLI_PRESET`, the README's main job): a setting measured to learn on a 2-core CPU in under
    # 10 minutes, play generation and RIL included (results/cpu_main_job). Against the paper: 400 demos and RIL
    # 20,000 steps as the paper, 48 rollouts per iteration (100), 20 iterations, NPG step 0.1 and DAPG weight 0.01 (0.05, 1e-4),
    # and three departures measured at the paper's size or at 3 goals x 2 seeds (results/README.md): the low level's
    # subgoal reward paid at segment ends, its log-std starting at mjrl's floor (-3), and the high level proposing
    # its mean subgoal in the training rollouts.
    "cpu": RPLConfig(
        iterations=20, iters_per_chunk=5, checkpoint_every=5, eval_every=5, eval_rollouts=30,
        ril_steps=20_000, ril_chunk_steps=1_000, data=DataConfig(num_demos=400), env=KitchenConfig(),
        rrf=RRFConfig(variant="dapg", num_rollouts=48, low_reward_timing="segment_end", finetune_log_std=-3.0,
                      high_rollout="mean", npg=NPGConfig(delta=0.1, dapg_lambda0=0.01))),
    # The paper's Appendix A settings (100 rollouts of 280 steps per iteration, H = 30, gamma 0.995,
    # 400 demos). It does not give the number of iterations or the RIL training length: ours are guesses.
    "paper": RPLConfig(
        iterations=300, iters_per_chunk=5, checkpoint_every=10, eval_every=10, eval_rollouts=100,
        ril_steps=20_000, ril_chunk_steps=1_000, data=DataConfig(num_demos=400), env=KitchenConfig(),
        rrf=RRFConfig(npg=NPGConfig(delta=0.05))),
}
CLI_PRESET = "cpu"  # `python -m experiments.rpl` without --preset; RPLConfig() itself is `tiny` (the tests' size)

# What a run of each preset's size reaches, for the end-of-run summary (measured on goal (a)).
EXPECTED = {
    "tiny": "a smoke test of the pipeline (23 demos, 2 rollouts x 60 steps): 0 % success is expected; the CLI's "
            "default (--preset cpu) is the smallest size at which fine-tuning can learn",
    "cpu": "on this goal the imitation decides the run, and the processor the imitation: on one 2-core AMD EPYC "
           "seed 0 (the default) went RIL 27 % -> 80 % and seed 1 17 % -> 0 %; on another, seed 0 went 0 % -> 0 %, "
           "seed 1 10 % -> 13 % and seed 2 20 % -> 27 %; the policy means' success swings by tens of points between "
           "checkpoints (results/cpu_main_job)",
    "paper": "on a GPU DAPG-RPL reached 42 % at iteration 10 (MJX, the paper's per-step subgoal reward); with "
             "--low-reward-timing segment_end --finetune-log-std -3 DAPG-RPL 86 % at 40 and IRIL-RPL 92 % from "
             "150 on (C MuJoCo; results/README.md)",
}
PAPER_FLAGS = "--preset paper --variant dapg --low-reward-timing segment_end --finetune-log-std -3"


def run_directory(config: RPLConfig) -> Path:
    if config.run_dir:
        return Path(config.run_dir)
    return Path("runs/rpl") / f"{KR.goal_slug(KR.parse_goal(config.goal))}_{config.rrf.variant}_seed{config.seed}"


def fingerprint(config: RPLConfig) -> str:
    """Hash of the settings a resumed run must share with the run it continues."""
    fields = {k: v for k, v in common.without_added_defaults(common.to_jsonable(config)).items()
              if k not in _VOLATILE}
    fields["data"] = {k: v for k, v in fields["data"].items() if k not in _VOLATILE_DATA}
    fields["goal"] = list(KR.parse_goal(config.goal))
    # The resolved engine ("auto" must not let a resume on another backend switch engines); left out for MJX, so
    # that runs from before --physics existed keep their fingerprint.
    fields["physics"] = physics_of(config)
    if fields["physics"] == "mjx":
        del fields["physics"]
    return common.config_hash(fields)


def physics_of(config: RPLConfig) -> str:
    """The engine a run uses: --physics, with "auto" resolved for this process's JAX backend."""
    return resolve_physics(config.physics)


def validate(config: RPLConfig) -> None:
    """Every check that needs no compile: flags, goal names, the run directory, a resume's compatibility."""
    req = common.require
    KR.parse_goal(config.goal)
    req(config.rrf.variant in VARIANTS, f"--variant must be one of {', '.join(VARIANTS)}, got {config.rrf.variant!r}")
    req(config.physics in PHYSICS, f"--physics must be one of {', '.join(PHYSICS)}, got {config.physics!r}")
    req(config.physics_threads >= 0, f"--physics-threads must be >= 0, got {config.physics_threads}")
    req(config.ril.method == "ril", f"--ril.method must be 'ril' for RPL (got {config.ril.method!r}); "
        "the GCBC baselines are in experiments.imitation")
    if config.ril_checkpoint:
        ckpt = common.checkpoint_meta(config.ril_checkpoint)
        if ckpt is None:
            raise FileNotFoundError(f"--ril-checkpoint {config.ril_checkpoint}: no checkpoint there")
        req(ckpt[1].get("kind") == "hierarchical",
            f"--ril-checkpoint {config.ril_checkpoint} holds a {ckpt[1].get('kind')} policy; RPL needs a "
            "hierarchical (RIL) one")
    common.validate_driver(config, run_directory(config), fingerprint(config), _VOLATILE + _VOLATILE_DATA,
                           ("iterations", "iters_per_chunk", "checkpoint_every", "keep_checkpoints",
                            "eval_rollouts", "ril_steps", "ril_chunk_steps"))


# ------------------------------------------------------------------------------------------ pipeline


def _eval_key(config: RPLConfig, iteration: int) -> jax.Array:
    """The key of the evaluation at `iteration`: a stream of its own, so evaluating never changes the training."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(config.seed), 0x5EED), iteration)


def _logged(metrics: dict) -> dict:
    """The scalar evaluation metrics a run logs (the per-goal [K] arrays have K = 1 here)."""
    return {k: v for k, v in metrics.items() if k.startswith("eval/mean_") or k == "eval/std_step_completion"}


def _rows(metrics: dict, first_iteration: int) -> list[dict]:
    """Chunk metrics [C] per key -> C metrics.jsonl rows (iteration = iterations done after it)."""
    host = jax.device_get(metrics)
    n = len(next(iter(host.values())))
    return [{"iteration": first_iteration + i + 1, **{k: float(v[i]) for k, v in host.items()}} for i in range(n)]


def record_video(states, out: Path, model_config: Any, log=print) -> str | None:
    """The final policy's first evaluation rollout (observed states [T + 1, S]: qpos plus the kitchen's
    sub-millimetre observation noise, fine for a video) as a video in `out`, or None with a one-line message
    when no MuJoCo GL backend works here."""
    backend, why = common.find_gl_backend()
    if backend is None:
        log(f"video skipped: no MuJoCo GL backend works here (tried MUJOCO_GL={', '.join(common.GL_BACKENDS)}: "
            f"{why})")
        return None
    try:
        path = common.save_video(common.first_rollout_qpos(states), out / "rollout", backend, model_config)
    except (RuntimeError, OSError, IndexError, subprocess.SubprocessError) as err:  # must not fail a finished run
        log(f"video skipped: {' '.join(str(err).split())[:300]}")
        return None
    log(f"video: {path}")
    return str(path)


def main(config: RPLConfig) -> dict:
    """Validate, lock the run directory (a second run into it fails in one line naming this process) and run the
    pipeline (`_run`). Ctrl-C or SIGTERM end it with one line on stderr, where it stopped and how to go on, and
    the shell's status of the signal (130 for SIGINT, 143 for SIGTERM) instead of a traceback."""
    validate(config)
    run_dir = run_directory(config)
    done = {"iteration": None}  # the iterations done, for the interruption's message

    def message() -> str:
        latest = common.checkpoint_meta(run_dir / "checkpoints")
        return common.interrupted_message(done["iteration"], latest[0] if latest else None)

    return common.run_locked(run_dir, lambda: _run(config, run_dir, done), message)


def last_train_metrics(run_dir: Path, iteration: int) -> dict:
    """The training metrics of iteration `iteration` from an earlier invocation's outputs (summary.json's, else the
    metrics.jsonl row without the evaluation's): a resume that trains no iteration (it starts at the final
    checkpoint) keeps them in the summary it rewrites, rather than an empty record."""
    try:
        old = json.loads((run_dir / "summary.json").read_text()).get("last_train_metrics") or {}
    except (OSError, ValueError, AttributeError):
        old = {}
    if old.get("iteration") == iteration:
        return old
    rows = [r for r in common.read_metrics(run_dir / "metrics.jsonl") if r.get("iteration") == iteration]
    return {k: v for k, v in rows[-1].items() if not k.startswith("eval/")} if rows else {}


def _run(config: RPLConfig, run_dir: Path, done: dict) -> dict:
    """The pipeline of `main` in a locked `run_dir`; `done["iteration"]` follows the iterations done."""
    t_start = time.time()
    goal_names = KR.parse_goal(config.goal)
    log = print
    jit_cache = common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    relay, play, version, source = load_relay_data(config.data, log=log)
    check_resume_data(run_dir, config.resume, version)
    ril_params, ril_source = (resume_placeholder(run_dir, config.resume)
                              or ril_initialisation(config, relay, version, log=log))

    env = common.kitchen_env(config.env)
    physics = physics_of(config)
    if physics == "c":
        init, chunk = host_rrf(env, config.rrf, config.iters_per_chunk, config.physics_threads)
    else:
        init, chunk = compiled_rrf(env, config.rrf, config.iters_per_chunk)
    k_init, k_train = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(config.seed), 1))
    goal = jax.tree.map(lambda x: x[0], make_goals([goal_names], play, config.data.goal_state, log=log))
    state = DriverState(rrf=init(k_init, ril_params, relay, goal=goal), key=k_train)

    ckpt, start, state = open_run(run_dir, state, config.rrf, config.resume, config.keep_checkpoints, log)
    metrics_path = run_dir / "metrics.jsonl"
    done["iteration"] = start
    metrics_log = logging_tb.MetricsLog(metrics_path, "iteration", tensorboard=config.tensorboard)
    meta = {"goal": list(goal_names), "variant": config.rrf.variant, "physics": physics,
            "fingerprint": fingerprint(config),
            "data_version": version, "ril_init": ril_source, "config": common.to_jsonable(config),
            **goal_states_meta([goal_names], KR.stack_goals([goal]))}
    common.write_json(run_dir / "config.json", {**meta, "command": common.command_line()})

    evaluate = None
    if config.evaluate or config.video:
        run_eval = make_run_evaluator(env, physics, KR.stack_goals([goal]), config.eval_rollouts, config.rrf.num_steps,
                                      config.rrf.high_period, lambda i: _eval_key(config, i), config.physics_threads)

        def evaluate(params, iteration):
            metrics, states = run_eval(params, iteration)
            return _logged(metrics), states
    if start < config.iterations:
        where = ("C MuJoCo rollouts on the host, the update compiles in the first chunk" if physics == "c" else
                 f"MJX; the first chunk compiles unless cached (minutes on a CPU"
                 f"{'; cached in ' + jit_cache if jit_cache else ''})")
        log(f"fine-tuning iterations {start + 1}..{config.iterations} ({config.rrf.variant}, "
            f"{config.rrf.num_rollouts} rollouts x {config.rrf.num_steps} steps; {where})")
    bar = common.Progress(config.iterations, desc=f"rpl {config.rrf.variant}", initial=start,
                          disable=not config.progress)
    if config.evaluate and config.eval_every and start == 0:
        metrics_log.append({"iteration": 0, **common.scalars(evaluate(ril_params, 0)[0])})
    last = {}

    def on_chunk(it, state, metrics, seconds, checkpoint):
        nonlocal last
        rows = _rows(metrics, it - config.iters_per_chunk)
        done["iteration"] = it
        rows[-1]["time_per_iteration"] = seconds / config.iters_per_chunk
        if config.evaluate and config.eval_every and it % config.eval_every == 0 and it < config.iterations:
            rows[-1].update(common.scalars(evaluate(state.rrf.params, it)[0]))
        for row in rows:
            metrics_log.append(row)
        last = rows[-1]
        bar.update(config.iters_per_chunk, last)
        if checkpoint:
            ckpt.save(it, state.rrf.params, common.policy_meta(state.rrf.params, **meta, iteration=it),
                      train_state=state.replace(rrf=stored_state(state.rrf, config.rrf)))

    state, it, stopped = run_finetuning(chunk, state, start, config, on_chunk, close=(bar.close, ckpt.close), log=log,
                                        started=t_start)
    if not last and start > 0:  # a resume at the final checkpoint: no iteration trained here
        last = last_train_metrics(run_dir, start)
    if stopped:
        metrics_log.close()
        return {"stopped_at": it}

    final, states = {}, None
    if evaluate is not None:
        final, states = evaluate(state.rrf.params, config.iterations)
        final = common.scalars(final)
    if config.evaluate:
        rows = common.read_metrics(metrics_path)
        if rows and rows[-1].get("iteration") == config.iterations:
            rows[-1].update(final)
            common.atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
            metrics_log.add_scalars({"iteration": config.iterations, **final})
        else:
            metrics_log.append({"iteration": config.iterations, **final})
        log(f"final evaluation ({config.eval_rollouts} rollouts): success {final['eval/mean_success']:.3f}, "
            f"step completion {final['eval/mean_step_completion']:.2f} of {len(goal_names)}")
    else:
        final = {}
    metrics_log.close()
    curve = common.plot_curves(
        common.read_metrics(metrics_path),
        ["rrf/success", "rrf/step_completion", "eval/mean_success", "eval/mean_step_completion", "npg/kl"],
        run_dir / "learning_curve.png", x="iteration",
        title=f"{config.rrf.variant}-RPL on {', '.join(goal_names)}")
    video = record_video(states, run_dir, config.env.model, log=log) if config.video else None
    summary = {**meta, "command": common.command_line(), "iterations": config.iterations, "final_eval": final,
               "last_train_metrics": last, "learning_curve": str(run_dir / "learning_curve.png") if curve else None,
               "video": video, "play_data": source, "num_demos": play.num, "seconds": time.time() - t_start,
               "jax_backend": jax.default_backend()}
    lines = summary_lines(config, common.read_metrics(metrics_path) if config.evaluate else [], summary["seconds"])
    summary["summary"] = lines
    common.write_json(run_dir / "summary.json", summary)
    log(f"wrote {run_dir}/summary.json")
    for line in lines:
        log(line)
    return summary


def preset_of(config: RPLConfig) -> str | None:
    """The preset whose sizes (demos, RIL steps, rollouts x steps per iteration, iterations) the run has, else
    None."""
    def size(c: RPLConfig):
        return c.data.num_demos, c.ril_steps, c.rrf.num_rollouts, c.rrf.num_steps, c.iterations

    return next((name for name, p in PRESETS.items() if size(p) == size(config)), None)


def summary_lines(config: RPLConfig, rows: list[dict], seconds: float) -> list[str]:
    """The few lines a run ends with: what it reached (the evaluations' success from RIL on), what to expect at its
    size, and the command of the paper's size."""
    goal = KR.parse_goal(config.goal)
    preset = preset_of(config)
    size = f"preset {preset}'s size" if preset else "custom size"
    lines = [f"summary: {config.rrf.variant}-RPL on {', '.join(goal)}, {config.iterations} iterations of "
             f"{config.rrf.num_rollouts} rollouts x {config.rrf.num_steps} steps ({size}), {seconds / 60:.1f} min"]
    evals = [(int(r["iteration"]), r["eval/mean_success"], r.get("eval/mean_step_completion", float("nan")))
             for r in rows if "eval/mean_success" in r]
    if evals:
        (i0, s0, c0), (_, s1, c1) = evals[0], evals[-1]
        start = f"RIL {100 * s0:.0f} % -> " if i0 == 0 else ""
        curve = "/".join(str(i) for i, _, _ in evals)
        lines.append(f"  success (policy means, {config.eval_rollouts} rollouts): {start}{100 * s1:.0f} % after "
                     f"{config.iterations} iterations; step completion {c0:.2f} -> {c1:.2f} of {len(goal)}"
                     + (f"; at iterations {curve}: {', '.join(f'{100 * s:.0f}' for _, s, _ in evals)} %"
                        if len(evals) > 2 else ""))
    expected = EXPECTED.get(preset) if preset else None
    if expected is None:
        expected = f"at --preset cpu's size: {EXPECTED['cpu']}"
    elif preset == "cpu" and (config.rrf.variant, goal) != (PRESETS["cpu"].rrf.variant, KR.PAPER_GOAL_A):
        expected += f" (measured with {PRESETS['cpu'].rrf.variant} on {', '.join(KR.PAPER_GOAL_A)})"
    lines.append(f"  expect at this size: {expected}")
    if preset != "paper":
        lines.append(f"  the paper's size (100 rollouts x 280 steps per iteration, 400 demos, 300 iterations; a GPU): "
                     f"python -m experiments.rpl --goal={shlex.quote(config.goal)} {PAPER_FLAGS}")
    return lines


def cli(args: list[str] | None = None):
    return common.run_preset_cli(main, RPLConfig, validate, PRESETS, CLI_PRESET, "RPL on one compound goal", args)


if __name__ == "__main__":
    cli()
