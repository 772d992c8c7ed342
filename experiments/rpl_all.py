"""All compound goals in one program: RIL -> goal-batched RRF -> distillation -> evaluation.

  python -m experiments.rpl_all                          # tiny CPU setting (2 goals, a few minutes)
  python -m experiments.rpl_all --preset paper           # the 17 evaluation goals x 100 rollouts (GPU)
  python -m experiments.rpl_all ... --resume             # continue a killed run

1. The RIL initialisation is shared with experiments.rpl (same cache: same data and imitation settings give
   the same cached policy).
2. Fine-tuning: `train.make_goal_batched` vmaps `rrf.train_iteration` over the K goals (each with its own
   policy, baselines and IRIL buffer), the goal axis sharded over all local devices (`train.goal_mesh`;
   K padded to a multiple of the device count, padded goals dropped from every report). `iters_per_chunk`
   iterations per jitted `lax.scan`; per-goal training metrics to metrics.jsonl after every chunk;
   checkpoints (the whole goal-batched state and the PRNG key) every `checkpoint_every` iterations.
3. Distillation (`rpl_jax.distill`): round 0 labels the teachers' own rollouts, each DAgger round labels the
   student's rollouts on every goal with that goal's teacher; KL loss, Adam, jitted chunks. Deterministic
   given the fine-tuned teachers, so a resume that lands after fine-tuning simply redoes it.
4. Evaluation with the policy means: RIL, each fine-tuned teacher on its own goal, and the student, per goal;
   `<run-dir>/all_goals.md` and `.json` (and a copy in `--out-dir`, default results/), with iterations,
   wall-clock and the command.

Like experiments.rpl, a run holds a lock on its run directory (a second run into it fails in one line naming the
first's pid; the kernel drops the lock of a killed process), and Ctrl-C or SIGTERM end it with one line saying where
it stopped and that --resume continues it (exit status 130 / 143).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import common, logging_tb
from experiments.all_goals import (  # noqa: F401 (DistillConfig, RRFConfig, broadcast_params: rpl_all's names too)
    DISTILL_KEY,
    PRESETS,
    DistillConfig,
    RPLAllConfig,
    RRFConfig,
    broadcast_params,
    distill_teachers,
    evaluate_stages,
    goal_names,
    save_goal_policies,
)
from experiments.datasets import PlayDataMismatch, goal_states_meta, load_relay_data, make_goals
from experiments.training import check_resume_data, open_run, ril_initialisation, run_finetuning, stored_ril
from rpl_jax.train import (
    DriverState,
    goal_mesh,
    index_tree,
    init_goals,
    make_chunk,
    make_goal_batched,
    pad_goals,
    place_driver_state,
)
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.rrf import VARIANTS, make_rrf
from rpl_jax.rrf_store import stored_state

# The distillation's settings come after the last checkpoint: a finished run resumed with other --distill.* or
# --distill-rollouts redoes only the distillation and the evaluations from its fine-tuned teachers (it replaces the
# run's student/ and all_goals.*: copy the run directory first to keep both).
# run_dir and the data's cache_dir name places, not settings: a run copied elsewhere goes on there.
_LEGACY_VOLATILE = ("resume", "progress", "stop_after", "keep_checkpoints", "iterations", "out_dir", "tensorboard")
# checkpoint_every only spaces the checkpoints (a piece of a wall-clock-limited run checkpoints more often), and
# iters_per_chunk only cuts the iterations into jitted calls (the key travels in the state: any cut draws the same
# keys); a run from before they were volatile resumes through its checkpoint's stored settings (accepted_fingerprints).
_VOLATILE = _LEGACY_VOLATILE + ("distill", "distill_rollouts", "run_dir", "checkpoint_every", "iters_per_chunk",
                                "stop_after_seconds", "final_stage_seconds")
_VOLATILE_DATA = ("cache_dir",)


def run_directory(config: RPLAllConfig) -> Path:
    return Path(config.run_dir) if config.run_dir else Path("runs/rpl_all") / f"{config.rrf.variant}_seed{config.seed}"


def fingerprint(config: RPLAllConfig, legacy: bool = False) -> str:
    """Hash of the settings a resumed run must share with the run it continues; `legacy`: the hash of runs started
    before run_dir, the data's cache_dir and the distillation's settings were volatile (such a run still resumes
    when none of them changed, and its new checkpoints carry the current hash)."""
    return _fields_hash(common.to_jsonable(config), goal_names(config), legacy)


def _fields_hash(config_json: dict, goals, legacy: bool = False) -> str:
    volatile = _LEGACY_VOLATILE if legacy else _VOLATILE
    fields = {k: v for k, v in common.without_added_defaults(config_json).items() if k not in volatile}
    if not legacy:
        fields["data"] = {k: v for k, v in fields["data"].items() if k not in _VOLATILE_DATA}
    fields["goals"] = [list(g) for g in goals]
    return common.config_hash(fields)


def accepted_fingerprints(config: RPLAllConfig) -> tuple[str, ...]:
    """The fingerprints a checkpoint in the run directory may carry for `config` to resume it: the current hash,
    the older definition's, and the checkpoint's own where the settings it stored (its meta's config) hash the
    current way to ours (an older run moved to another run_dir or distilled again)."""
    accepted = (fingerprint(config), fingerprint(config, legacy=True))
    from experiments import checkpoints

    found = checkpoints.scan(run_directory(config) / "checkpoints")
    meta = found.intact.meta if found.intact is not None else {}
    if isinstance(meta.get("config"), dict) and "goals" in meta and "fingerprint" in meta:
        if _fields_hash(meta["config"], meta["goals"]) == accepted[0]:
            accepted += (meta["fingerprint"],)
    return accepted


def validate(config: RPLAllConfig) -> None:
    """Every check that needs no compile."""
    req = common.require
    names = goal_names(config)
    req(len(set(names)) == len(names), f"goals repeat: {[', '.join(g) for g in names]}")
    req(bool(names), "no goals")
    req(config.num_goals >= 0, f"--num-goals must be >= 0, got {config.num_goals}")
    req(config.final_stage_seconds >= 0, f"--final-stage-seconds must be >= 0, got {config.final_stage_seconds:g}")
    req(not config.final_stage_seconds or config.stop_after_seconds > 0,
        "--final-stage-seconds needs --stop-after-seconds (the limit it leaves time in)")
    req(config.rrf.variant in VARIANTS, f"--variant must be one of {', '.join(VARIANTS)}, got {config.rrf.variant!r}")
    req(config.ril.method == "ril", f"--ril.method must be 'ril' for RPL (got {config.ril.method!r})")
    samples = len(names) * config.distill_rollouts * config.rrf.num_steps
    req(samples <= config.distill.capacity, f"--distill.capacity ({config.distill.capacity}) must hold one "
        f"round of samples ({len(names)} goals x {config.distill_rollouts} rollouts x {config.rrf.num_steps} steps"
        f" = {samples})")
    common.validate_driver(config, run_directory(config), accepted_fingerprints(config),
                           _VOLATILE + _VOLATILE_DATA,
                           ("iterations", "iters_per_chunk", "checkpoint_every", "keep_checkpoints",
                            "eval_rollouts", "distill_rollouts", "ril_steps", "ril_chunk_steps"))


def format_table(rows: list[dict], info: dict) -> str:
    lines = ["# RPL on all goals: RIL -> goal-batched fine-tuning -> distillation", "",
             "| goal | RIL success | fine-tuned success | distilled success | iterations to target | "
             "fine-tuned step completion |", "|---|---|---|---|---|---|"]
    for r in rows:
        reached = r["iterations_to_target"] if r["iterations_to_target"] is not None else f"> {info['iterations']}"
        lines.append(f"| {r['goal']} | {100 * r['ril_success']:.0f} % | {100 * r['finetuned_success']:.0f} % | "
                     f"{100 * r['distilled_success']:.0f} % | {reached} | {r['finetuned_step_completion']:.2f} |")
    mean = lambda k: 100 * float(np.mean([r[k] for r in rows]))  # noqa: E731
    lines.append(f"| **mean** | {mean('ril_success'):.1f} % | {mean('finetuned_success'):.1f} % | "
                 f"{mean('distilled_success'):.1f} % | | |")
    if rows and "finetuned_success_tasks" in rows[0]:
        lines += ["", "Success as FrankaKitchen-v1 counts it (every goal element reached at some step, each counted "
                  "once, its remove_task_when_completed=True; the table above asks all four at the episode's end), "
                  f"mean over the goals: RIL {mean('ril_success_tasks'):.1f} %, fine-tuned "
                  f"{mean('finetuned_success_tasks'):.1f} %, distilled {mean('distilled_success_tasks'):.1f} %."]
    lines += ["", f"- {len(rows)} goals, {info['eval_rollouts']} evaluation rollouts per goal (policy means), "
              f"{info['iterations']} {info['variant']}-RPL iterations of {info['num_rollouts']} rollouts x "
              f"{info['num_steps']} steps per goal; iterations to target: first iteration whose training success "
              f">= {info['success_target']:.0%}",
              f"- wall-clock: fine-tuning {info['finetune_seconds']:.0f} s ({info['seconds_per_iteration']:.2f} s "
              f"per {len(rows)}-goal iteration), distillation {info['distill_seconds']:.0f} s, total "
              f"{info['seconds']:.0f} s on {info['device']} x{info['devices']}"
              + (f"; the whole pipeline {info['pipeline_seconds']:.0f} s over {info['pieces']} invocations"
                 if info.get("pieces", 1) > 1 else ""),
              f"- data: {info['data_version']} ({info['num_demos']} demos); seed {info['seed']}; commit "
              f"{info['commit']}", f"- command: `{info['command']}`", ""]
    return "\n".join(lines)


def main(config: RPLAllConfig, env: Any = None) -> dict:
    """Validate, lock the run directory (a second run into it fails in one line naming this process, as in
    experiments.rpl) and run the pipeline (`_run`); `env` replaces KitchenEnv(config.env) (any env of the same
    protocol; tests). Ctrl-C or SIGTERM end it with one line on stderr, where it stopped and how to go on, and the
    shell's status of the signal (130 for SIGINT, 143 for SIGTERM) instead of a traceback."""
    validate(config)
    common.git_commit()  # the commit of the code this process imported (read once)
    run_dir = run_directory(config)
    done = {"iteration": None, "stage": "setup"}  # how far it got, for the interruption's message

    def message() -> str:
        latest = common.checkpoint_meta(run_dir / "checkpoints")
        text = common.interrupted_message(done["iteration"], latest[0] if latest else None)
        if done["stage"] in ("distillation", "evaluation"):  # past fine-tuning: a resume redoes only this part
            text = text.replace("interrupted after iteration", f"interrupted in the {done['stage']} after "
                                "iteration", 1)
        return text

    return common.run_locked(run_dir, lambda: _run(config, run_dir, done, env), message)


PIECES = "pieces.jsonl"


class Pieces:
    """A run's invocations in `<run_dir>/pieces.jsonl`, one row each (iterations from / to, stage, wall seconds,
    device, commit), so that a run made in pieces reports its whole cost (info's `pipeline_seconds`).

    `earlier` holds the rows of the invocations before this one. This one's row is written, with "open": true and
    its seconds so far, at every checkpoint (`record`), and without "open" when it ends however it ends in Python
    (`record(final=True)`): a piece killed outright (SIGKILL, a machine taken back) keeps the row of its last
    checkpoint, and counts until then. A fresh start (no --resume) clears the file."""

    def __init__(self, run_dir: Path, resume: bool, started: float):
        self.path, self.started = Path(run_dir) / PIECES, started
        if not resume:
            self.path.unlink(missing_ok=True)
        self.earlier = common.read_metrics(self.path)

    def record(self, done: dict, final: bool = False) -> None:
        row = {"from_iteration": done.get("start"), "to_iteration": done.get("iteration"), "stage": done.get("stage"),
               "seconds": time.time() - self.started, "device": jax.devices()[0].device_kind,
               "commit": common.git_commit(), **({} if final else {"open": True})}
        common.atomic_write_text(self.path, "".join(json.dumps(common.to_jsonable(r)) + "\n"
                                                    for r in [*self.earlier, row]))

    def seconds(self) -> float:
        """The wall time of the earlier invocations and of this one so far."""
        return sum(r["seconds"] for r in self.earlier) + time.time() - self.started


def _run(config: RPLAllConfig, run_dir: Path, done: dict, env: Any = None) -> dict:
    """The pipeline of `main` in a locked `run_dir`; `done` follows the iterations done and the stage. Every
    invocation, finished, stopped or interrupted, records its wall time in `run_dir/pieces.jsonl` (`Pieces`)."""
    t_start = time.time()
    pieces = Pieces(run_dir, config.resume, t_start)
    refused = False
    try:
        return _pipeline(config, run_dir, done, env, t_start, pieces)
    except PlayDataMismatch:  # nothing ran: no piece to record
        refused = True
        raise
    finally:
        if not refused:
            pieces.record(done, final=True)


def _pipeline(config: RPLAllConfig, run_dir: Path, done: dict, env: Any, t_start: float, pieces: Pieces) -> dict:
    names = goal_names(config)
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    log = print
    relay, play, version, source = load_relay_data(config.data, log=log)
    check_resume_data(run_dir, config.resume, version)
    stored = stored_ril(run_dir, config.policy, config.resume)
    if stored is not None:
        log(f"RIL initialisation from the run's checkpoint (first from {stored[1]})")
    ril_params, ril_source = stored or ril_initialisation(config, relay, version, log=log)

    env = KitchenEnv(config.env) if env is None else env
    goals = make_goals(names, play, config.data.goal_state, log=log)
    k = len(names)
    init, train_iteration, _ = make_rrf(env, config.rrf)
    root = jax.random.PRNGKey(config.seed)
    states = init_goals(init, jax.random.fold_in(root, 1), ril_params, goals, relay)
    mesh = goal_mesh(jax.local_devices())
    padded, valid = pad_goals(states, mesh.size)
    state = DriverState(rrf=padded, key=jax.random.fold_in(root, 2))  # rrf: the [K'] goal-batched states

    ckpt, start, state = open_run(run_dir, state, config.rrf, config.resume, config.keep_checkpoints, log)
    metrics_path = run_dir / "metrics.jsonl"
    done.update(iteration=start, start=start, stage="fine-tuning")
    metrics_log = logging_tb.MetricsLog(metrics_path, "iteration", tensorboard=config.tensorboard)
    state, shardings = place_driver_state(state, mesh)
    meta = {"kind": "goal_batched_rrf", "goals": [list(g) for g in names], "variant": config.rrf.variant,
            "fingerprint": fingerprint(config), "data_version": version, "ril_init": ril_source,
            "config": common.to_jsonable(config)}
    common.write_json(run_dir / "config.json", {**meta, "command": common.command_line()})

    iteration = make_goal_batched(train_iteration, mesh if mesh.size > 1 else None)
    chunk = jax.jit(make_chunk(iteration, config.iters_per_chunk), donate_argnums=0, out_shardings=(shardings, None))
    bar = common.Progress(config.iterations, desc=f"rpl_all {config.rrf.variant} x{k}", initial=start,
                          disable=not config.progress)
    t_ft, chunk_times = time.time(), []

    def on_chunk(it, state, metrics, seconds, checkpoint):
        host = jax.device_get(metrics)
        chunk_times.append(seconds / config.iters_per_chunk)
        first = it - config.iters_per_chunk
        for i in range(config.iters_per_chunk):
            row = {"iteration": first + i + 1}
            for name in ("rrf/success", "rrf/step_completion", "npg/kl"):
                row[name] = [float(x) for x in np.asarray(host[name][i])[valid]]
            metrics_log.append(row)
        done["iteration"] = it
        now = {"success": float(np.mean(row["rrf/success"])),
               "step_completion": float(np.mean(row["rrf/step_completion"]))}
        bar.update(config.iters_per_chunk, now)
        if not config.progress:  # a log's line per chunk instead of the bar
            log(f"iteration {it}/{config.iterations}: training success {now['success']:.3f}, step completion "
                f"{now['step_completion']:.2f} (mean of {k} goals), {chunk_times[-1]:.2f} s per "
                "iteration")
        if checkpoint:
            ckpt.save(it, ril_params, {**meta, "iteration": it},
                      train_state=jax.device_get(state.replace(rrf=stored_state(state.rrf, config.rrf))))
            pieces.record(done)

    # What a piece pays before its first chunk (imports excluded): data, RIL, env, restore; the compile is in the chunk.
    log(f"fine-tuning from iteration {start}, {time.time() - t_start:.0f} s after the start")
    state, it, stopped = run_finetuning(chunk, state, start, config, on_chunk,
                                        close=(bar.close, ckpt.close, metrics_log.close), log=log, started=t_start)
    if stopped:
        return {"stopped_at": it}
    # The distillation and the evaluations cannot stop midway: a piece that fine-tuned and has less than
    # final_stage_seconds left stops here; one that only distils goes on whatever its limit (the next could do no more).
    left = t_start + config.stop_after_seconds - time.time()
    if config.final_stage_seconds and it > start and left < config.final_stage_seconds:
        log(f"fine-tuning done at iteration {it}, checkpointed; stopped before the distillation and the evaluations "
            f"({left:.0f} s left of --stop-after-seconds, --final-stage-seconds {config.final_stage_seconds:g}); "
            "continue with --resume")
        return {"stopped_at": it}
    finetune_seconds = time.time() - t_ft
    done["stage"] = "distillation"

    teachers = index_tree(jax.device_get(state.rrf.params), slice(0, k))
    # Every final policy as a plain policy checkpoint that `experiments.evaluate` loads alone (goal, data, env and
    # H from its meta): the fine-tuned one of each goal, policies/<goal>/, and the distilled one, student/.
    saved = {"variant": config.rrf.variant, "physics": "mjx", "iteration": config.iterations,
             "data_version": version, "config": common.to_jsonable(config)}
    save_goal_policies(run_dir / "policies", names, goals, teachers, saved)
    t_d = time.time()
    student, distill_history = distill_teachers(env, config, teachers, ril_params, goals,
                                                jax.random.fold_in(root, DISTILL_KEY), log=log)
    distill_seconds = time.time() - t_d
    common.save_policy(run_dir / "student", config.iterations, student,
                       common.policy_meta(student, goals=[list(g) for g in names], **goal_states_meta(names, goals),
                                          **saved))

    done["stage"] = "evaluation"
    rows = evaluate_stages(env, config, names, goals, ril_params, teachers, student, root)
    history = common.read_metrics(metrics_path)
    for j, row in enumerate(rows):
        row["iterations_to_target"] = next(
            (r["iteration"] for r in history if r["rrf/success"][j] >= config.success_target), None)
    info = {"command": common.command_line(), "iterations": config.iterations, "variant": config.rrf.variant,
            "num_rollouts": config.rrf.num_rollouts, "num_steps": config.rrf.num_steps,
            "eval_rollouts": config.eval_rollouts, "success_target": config.success_target,
            "finetune_seconds": finetune_seconds, "distill_seconds": distill_seconds,
            # The first chunk of this invocation includes the compile.
            "seconds_per_iteration": float(np.median(chunk_times[1:] or chunk_times or [float("nan")])),
            "seconds": time.time() - t_start, "device": jax.devices()[0].device_kind, "devices": mesh.size,
            # this invocation and every earlier piece of the run (pieces.jsonl): the pipeline's whole cost
            "pipeline_seconds": pieces.seconds(),
            "pieces": len(pieces.earlier) + 1,
            "data_version": version, "data_source": source, "num_demos": play.num, "seed": config.seed,
            "commit": common.git_commit(),
            "distill_history": distill_history}
    report = {"rows": rows, "info": info}
    text = format_table(rows, info)
    for out in {run_dir, Path(config.out_dir)}:
        out.mkdir(parents=True, exist_ok=True)
        common.write_json(out / "all_goals.json", report)
        common.atomic_write_text(out / "all_goals.md", text)
    log(text)
    return report


def cli(args: list[str] | None = None):
    return common.run_preset_cli(main, RPLAllConfig, validate, PRESETS, "tiny", "RPL on all goals", args)


if __name__ == "__main__":
    cli()
