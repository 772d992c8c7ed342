"""Host-side plumbing shared by the experiment CLIs: files, metrics logs, progress, plots, the run-directory lock,
interrupts, size limits and the CLI parsing; everything here touches files or the process, `rpl_jax` stays pure.

The drivers' names for code that lives in its own module are re-exported here: checkpoints
(experiments.checkpoints: layout, SHA256SUMS, damaged ones, failed writes), configs as JSON and fingerprints
(experiments.configs), videos (experiments.video). The data and the play cache are experiments.datasets.

Files (JSON, Markdown, PNG) are written to a temporary name and renamed (rpl_jax.files), so a reader never sees
half a file. `metrics.jsonl` rows are appended and flushed one line at a time. Importing this module sets the
XLA flags of experiments.xla_flags (CPU fusion emitters off; deterministic GPU ops, so that a run on MJX's JAX
engine repeats bit for bit). `enable_compilation_cache` turns on JAX's persistent compilation cache, so that a
resumed or repeated run loads its compiled programs instead of recompiling.

Videos (`save_video`) are rendered in a child process with the first of MUJOCO_GL = egl, osmesa, glfw that a probe
finds working: MuJoCo fixes its GL backend at import, and a broken GL stack can abort a process, which must not
take a training run with it.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any


from experiments import xla_flags  # noqa: F401,E402 (sets XLA_FLAGS before jax's backend starts)

import jax
import numpy as np

from experiments.checkpoints import (  # noqa: F401 (re-exported: the drivers' names for the checkpoint code)
    _POLICY_KINDS,
    CheckpointError,
    Checkpointer,
    save_policy,
    CheckpointWriteError,
    DamagedCheckpoint,
    NoIntactCheckpoint,
    _abstract,
    _data_to_keys,
    _is_key,
    _keys_to_data,
    _resolve_checkpoint,
    _uncommitted,
    checkpoint_meta,
    load_policy,
    policy_kind,
    policy_meta,
    policy_template,
)
from experiments.physics import resolve as resolve_physics
from experiments.gl import GL_BACKENDS, find_gl_backend  # noqa: F401 (re-exported)
from experiments.video import free_camera, render_frames, save_video  # noqa: F401 (re-exported)
from experiments.configs import (  # noqa: F401 (re-exported: the drivers' names)
    ADDED_FIELDS, config_hash, from_jsonable, to_jsonable, without_added_defaults)
from experiments.datasets import PlayDataMismatch, check_dataset
from rpl_jax.files import atomic_open, atomic_write_bytes, remove_stale_temporaries  # noqa: F401 (atomic_write_bytes re-exported)

# ----------------------------------------------------------------------------------------------- files


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=1, sort_keys=False) + "\n")


def command_line() -> str:
    """The command that started this process, as one could retype it."""
    import shlex

    module = sys.modules["__main__"].__spec__
    head = ["python", "-m", module.name] if module is not None else ["python", sys.argv[0]]
    return " ".join(shlex.quote(a) for a in head + sys.argv[1:])


def enable_compilation_cache(directory: str | Path, min_compile_secs: float = 1.0) -> str:
    """Turn on JAX's persistent compilation cache in `directory` (unless one is configured already, e.g. by
    JAX_COMPILATION_CACHE_DIR or a test harness): a second run of the same program, a --resume after a kill
    included, then loads the compiled executables (the MJX rollouts take minutes to compile on a CPU).
    Set RPL_NO_COMPILATION_CACHE=1 to leave it off. Returns the directory in use ("" when off)."""
    if os.environ.get("RPL_NO_COMPILATION_CACHE"):
        return ""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    return str(directory)


# --------------------------------------------------------------------------------------------- metrics


def append_metrics(path: str | Path, row: Mapping[str, Any]) -> None:
    """Append one JSON line (flushed and fsynced, so a killed run loses at most the line being written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(to_jsonable(row)) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_metrics(path: str | Path) -> list[dict]:
    """All complete rows of a metrics.jsonl (a torn last line, from a kill mid-write, is skipped)."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def truncate_metrics(path: str | Path, max_step: int, key: str = "step") -> None:
    """Drop rows past `max_step` (logged after the checkpoint a resumed run restarts from)."""
    path = Path(path)
    if path.exists():
        rows = [r for r in read_metrics(path) if r.get(key, -1) <= max_step]
        atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def scalars(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Device metrics (scalars, or per-goal vectors averaged) -> host floats, one transfer."""
    host = jax.device_get(dict(metrics))
    # Bitmasks (MuJoCo Warp's capacity bits) are OR-ed, not averaged.
    return {k: float(np.bitwise_or.reduce(np.asarray(v, np.int64).ravel())) if k.endswith("overflow_bits")
            else float(np.mean(v)) for k, v in host.items()}


class Progress:
    """A tqdm bar over iterations whose postfix shows success rate and step completion."""

    def __init__(self, total: int, desc: str, initial: int = 0, disable: bool = False):
        from tqdm import tqdm

        self._bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, disable=disable,
                         file=sys.stderr)
        self._warned = 0

    def update(self, n: int, metrics: Mapping[str, float]) -> None:
        self._warn_capacity(metrics)
        post = {}
        for name, short in (("success", "succ"), ("step_completion", "steps")):
            keys = [k for k in metrics if k.endswith(name)]
            # Evaluation numbers, when present, are the ones to show; training-rollout ones otherwise.
            keys.sort(key=lambda k: not k.startswith("eval/"))
            if keys:
                post[short] = f"{metrics[keys[0]]:.3f}"
        self._bar.set_postfix(post, refresh=False)
        self._bar.update(n)

    def close(self) -> None:
        self._bar.close()

    def _warn_capacity(self, metrics: Mapping[str, float]) -> None:
        """One line per new kind of MuJoCo Warp capacity overflow (those worlds were scored invalid)."""
        from rpl_jax.engine import capacity_message

        bits = 0
        for k, v in metrics.items():
            if k.endswith("overflow_bits"):
                bits |= int(v)
        new = bits & ~self._warned
        if new:
            self._warned |= new
            self._bar.write(f"warning: {capacity_message(new)} (those worlds are scored invalid)", file=sys.stderr)


def plot_curves(rows: Sequence[Mapping[str, Any]], keys: Sequence[str], path: str | Path,
                x: str = "step", title: str = "") -> list[str]:
    """Learning curves of `keys` (one panel each) against `x` as a PNG; returns the keys plotted."""
    return plot_runs_curves([("", rows)], keys, path, x=x, title=title)


def plot_runs_curves(runs: Sequence[tuple[str, Sequence[Mapping[str, Any]]]], keys: Sequence[str],
                     path: str | Path, x: str = "step", title: str = "") -> list[str]:
    """Curves of `keys` (one panel each, a line per (label, rows) run, a legend when the runs are labelled)
    against `x` as a PNG; a key no run logged gets no panel. A key whose values are lists (one per goal, as
    rpl_all logs them) is drawn as a thin line per entry under a bold line of their mean. Returns the keys plotted
    ([] writes nothing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in keys if any(k in r for _, rows in runs for r in rows)]
    if not keys:
        return []
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for ax, k in zip(axes[0], keys):
        for label, rows in runs:
            pts = [(r[x], r[k]) for r in rows if k in r and x in r]
            if not pts:
                continue
            xs, ys = [p[0] for p in pts], [p[1] for p in pts]
            marker = "o" if len(pts) < 30 else None
            if isinstance(ys[0], (list, tuple)):  # one value per goal: each thin, their mean bold
                line = ax.plot(xs, [sum(y) / len(y) for y in ys], marker=marker, linewidth=2,
                               label=f"{label} (mean of {len(ys[0])})" if label else None)[0]
                ax.plot(xs, ys, color=line.get_color(), linewidth=0.6, alpha=0.35)
            else:
                ax.plot(xs, ys, marker=marker, label=label or None)
        ax.set_xlabel(x)
        ax.set_title(k)
        ax.grid(alpha=0.3)
    if any(label for label, _ in runs):
        axes[0][0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path)
    finally:
        plt.close(fig)
    return keys


def atomic_savefig(fig: Any, path: str | Path, dpi: int = 100) -> None:
    """Saves a matplotlib figure as PNG through a temporary file renamed into place (no half-written PNG)."""
    with atomic_open(path) as f:
        fig.savefig(f, dpi=dpi, format="png")


# ------------------------------------------------------------------------------------------ evaluation
#
# The MJX programs take tens of seconds to trace and minutes to compile on a CPU. The environment and the
# jitted functions below are memoised per configuration, so that several runs in one process (tests, a
# notebook, the per-method loop of experiments.imitation) trace and compile each program once; across
# processes the persistent compilation cache (`enable_compilation_cache`) skips the compile.


@functools.lru_cache(maxsize=4)
def kitchen_env(config: Any):
    """The `KitchenEnv` of a `KitchenConfig` (one per configuration and process)."""
    from rpl_jax.env_mjx import KitchenEnv

    return KitchenEnv(config)


# ------------------------------------------------------------------------------------------- play data


# --------------------------------------------------------------------------------------------- videos


def first_rollout_qpos(qpos: Any) -> np.ndarray:
    """[T, B, nq] (or [T, nq]) time-major qpos -> [T, nq] of the first rollout, on the host."""
    q = np.asarray(jax.device_get(qpos))
    return q[:, 0] if q.ndim == 3 else q


def require(condition: bool, message: str) -> None:
    """Config validation that fails before any compile (ValueError, one line)."""
    if not condition:
        raise ValueError(message)


def _one_line(text: str) -> str:
    """tyro's boxed error message -> one line."""
    keep = []
    for line in text.splitlines():
        line = line.strip().strip("│|╭╮╰╯").strip()
        if line.startswith("For full helptext"):
            break
        if line and not set(line) <= set("-─+ "):
            keep.append(line)
    # The first line is the box title ("Value error", "Unrecognized options"), repeated by the body.
    return " ".join(keep[1:] if len(keep) > 1 else keep)


def _close_flags(args: Sequence[str], print_help) -> list[str]:
    """Valid flags (read from the --help text `print_help()` prints) close to the unknown ones in args."""
    import contextlib
    import difflib
    import io
    import re

    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
            print_help()
    except SystemExit:
        pass
    valid = sorted(set(re.findall(r"(?<![\w-])--[a-z][a-z0-9._-]*[a-z0-9]", buf.getvalue())))
    close = []
    for a in args:
        if a.startswith("--"):
            flag = a.split("=", 1)[0]
            if flag not in valid:
                close += [c for c in difflib.get_close_matches(flag, valid, n=2, cutoff=0.75) if c not in close]
    return close


def split_preset(args: Sequence[str], presets: Mapping[str, Any], default: str) -> tuple[str, list[str]]:
    """Take `--preset NAME` / `--preset=NAME` out of `args`: (NAME or `default`, the other args).
    An unknown or missing NAME raises ValueError naming the valid presets."""
    preset, rest, i = default, [], 0
    valid = ", ".join(presets)
    while i < len(args):
        a = args[i]
        if a == "--preset" or a.startswith("--preset="):
            if a == "--preset":
                if i + 1 >= len(args) or args[i + 1].startswith("--"):
                    raise ValueError(f"--preset needs a value; valid presets: {valid}")
                preset, i = args[i + 1], i + 2
            else:
                preset, i = a.split("=", 1)[1], i + 1
            if preset not in presets:
                raise ValueError(f"unknown --preset {preset!r}; valid presets: {valid}")
            continue
        rest.append(a)
        i += 1
    return preset, rest


def run_preset_cli(main_fn, config_cls, validate_fn, presets: Mapping[str, Any], default: str, title: str,
                   args: Sequence[str] | None = None):
    """`--preset NAME` (one of `presets`, else `default`) picks the defaults, every other flag overrides them;
    then `run_cli`. A bad preset is a one-line error naming the valid ones (exit status 2)."""
    args = sys.argv[1:] if args is None else list(args)
    try:
        preset, rest = split_preset(args, presets, default)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    description = f"{title} (preset {preset}; --preset {'|'.join(presets)} picks the defaults)."
    return run_cli(main_fn, config_cls, validate_fn, args=rest, default=presets[preset], description=description)


def require_time_limit(seconds: float) -> None:
    """--stop-after-seconds' rule, for every driver that has it."""
    require(seconds >= 0, f"--stop-after-seconds must be >= 0 (0: no limit), got {seconds:g}")


def validate_driver(config: Any, run_dir: Path, fingerprint: str | Sequence[str], volatile: Sequence[str],
                    positive: Sequence[str]) -> None:
    """The checks the fine-tuning drivers (experiments.rpl, experiments.rpl_all) share, all before any compile:
    `positive` fields >= 1; iterations, checkpoint_every, eval_every and stop_after in whole chunks; the episode
    covers the RRF path; iterations and the rollout batches of a size this machine can hold; the dataset reads as
    play data; and the run directory: no live process holds its lock, --resume needs an intact checkpoint there, and
    checkpoints there are only continued with --resume, by a run with the same `fingerprint` (only `volatile`
    settings may change; a sequence: the current hash first, then older definitions a run may carry) and not
    past them."""
    accepted = (fingerprint,) if isinstance(fingerprint, str) else tuple(fingerprint)
    for name in positive:
        require(getattr(config, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(config, name)}")
    c = config.iters_per_chunk
    for name in ("iterations", "checkpoint_every"):
        require(getattr(config, name) % c == 0,
                f"--{name.replace('_', '-')} ({getattr(config, name)}) must be a multiple of --iters-per-chunk ({c})")
    require_time_limit(config.stop_after_seconds)
    for name in ("eval_every", "stop_after"):
        if hasattr(config, name):
            v = getattr(config, name)
            require(v >= 0 and v % c == 0,
                    f"--{name.replace('_', '-')} ({v}) must be 0 or a positive multiple of --iters-per-chunk ({c})")
    require(config.env.episode_length >= config.rrf.num_steps,
            f"--env.episode-length ({config.env.episode_length}) must be >= --num-steps ({config.rrf.num_steps})")
    require(config.iterations <= MAX_ITERATIONS, f"--iterations must be <= {MAX_ITERATIONS:_}, got "
            f"{config.iterations:_}")
    available = available_memory()
    for flag, rollouts in (("--num-rollouts", config.rrf.num_rollouts), ("--eval-rollouts", config.eval_rollouts)):
        check_rollout_memory(flag, rollouts, config.rrf.num_steps, available)
    if config.data.dataset:
        check_dataset("--data.dataset", config.data.dataset)
    holder = run_dir_holder(run_dir)
    require(holder is None, f"{run_dir} is in use by {holder}; wait for it to end or choose another --run-dir "
            f"(lock file {run_dir / LOCK_FILE})")
    from experiments import checkpoints

    found = checkpoints.scan(run_dir / "checkpoints")
    if config.resume and not found.steps:
        what = "does not exist" if not run_dir.exists() else "holds no checkpoint"
        raise ValueError(f"--resume: {run_dir} {what}, so there is nothing to resume; give the --run-dir of the run "
                         "to continue, or drop --resume to start a fresh run")
    if config.resume and found.intact is None:
        raise ValueError(f"--resume: {run_dir} has no intact checkpoint to resume from: "
                         f"{checkpoints.describe_damaged(found.damaged)} (nothing was changed)")
    if found.steps and not config.resume:
        raise ValueError(f"{run_dir} already has checkpoints (newest: iteration {found.steps[-1]}); pass --resume to "
                         "continue it, or choose another --run-dir (nothing was deleted)")
    if found.intact is not None:
        # The checkpoint the resume restores (Checkpointer.restore_train_state takes the same newest intact one).
        latest = (found.intact.step, found.intact.meta)
        old = latest[1].get("fingerprint")
        require(old in accepted, f"--resume: {run_dir} was started with other settings (fingerprint {old} != "
                f"{accepted[0]}); only {', '.join(volatile)} may change on resume")
        require(latest[0] <= config.iterations, f"--resume: {run_dir} is at iteration {latest[0]}, past "
                f"--iterations {config.iterations}")


# --------------------------------------------------------------------------------------- size limits

MAX_ITERATIONS = 10**7  # ~4 months at the paper setting's ~1 s per iteration on a GPU: a typo, not a plan
# float32 numbers a rollout keeps per world and step (`rollout.Rollout`): state, subgoal, action, and eight scalars
# (reward, done, valid, success, step completion, invalid, two log-probabilities). A lower bound of what one batch
# of rollouts needs: the physics state of each world and the update's intermediates come on top.
ROLLOUT_FLOATS_PER_STEP = 30 + 30 + 9 + 8


def rollout_bytes(num_rollouts: int, num_steps: int) -> int:
    """Lower bound on the bytes of one batch of `num_rollouts` rollouts of `num_steps` steps."""
    return num_rollouts * (num_steps + 1) * ROLLOUT_FLOATS_PER_STEP * 4


def available_memory() -> int | None:
    """Bytes of memory this machine can still give a process (MemAvailable of /proc/meminfo, else the physical
    memory); None where neither is known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def check_rollout_memory(flag: str, num_rollouts: int, num_steps: int, available: int | None) -> None:
    """ValueError (one line) when `num_rollouts` x `num_steps` rollouts cannot fit in `available` bytes: rejected
    up front instead of after minutes of setup by an out-of-memory kill."""
    need = rollout_bytes(num_rollouts, num_steps)
    require(available is None or need <= available,
            f"{flag} {num_rollouts:_} x --num-steps {num_steps:_} needs at least {need / 2**30:,.1f} GiB for the "
            f"rollouts alone, more than the {(available or 0) / 2**30:,.1f} GiB of memory available here; lower "
            f"{flag} or --num-steps")


# --------------------------------------------------------------------------------------- run-dir lock

LOCK_FILE = "run.lock"


class RunDirInUse(ValueError):
    """Another live process holds the run directory's lock."""


def lock_text(path: Path) -> str:
    """What a lock file says of its holder ("process 123 on host h since ..."), or "another process"."""
    try:
        text = " ".join(path.read_text().split())
    except OSError:
        text = ""
    return text or "another process"


def lock_holder(path: str | Path) -> str | None:
    """Who holds the flock on the lock file `path` (`lock_text`), or None when it is free or there is no file. The
    kernel drops a flock when its process ends however it ends, so a file a killed run leaves behind never blocks.
    Probing takes a shared lock for an instant and changes nothing."""
    import fcntl

    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # no lock file (or no directory): nobody ran here under a lock
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return lock_text(path)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def run_dir_holder(run_dir: str | Path) -> str | None:
    """Who holds `run_dir`'s lock (`<run_dir>/run.lock`, `lock_holder`), or None when it is free."""
    return lock_holder(Path(run_dir) / LOCK_FILE)


class RunLock:
    """An exclusive lock on a run directory, held while a run writes there (`lock_run_dir`); a context manager
    that releases it. The lock file stays (with the last holder's pid): deleting it would let two runs lock two
    different files of the same name."""

    def __init__(self, fd: int):
        self._fd = fd

    def release(self) -> None:
        import fcntl

        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_run_dir(run_dir: str | Path, tries: int = 20) -> RunLock:
    """Lock `run_dir` (it must exist) for this process: RunDirInUse naming the holder when a live process holds it.
    A few short retries ride out another process's probe (`run_dir_holder`) holding its shared lock."""
    import fcntl

    path = Path(run_dir) / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    for attempt in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if attempt == tries - 1:
                os.close(fd)
                raise RunDirInUse(f"{run_dir} is in use by {lock_text(path)}; wait for it to end or choose another "
                                  f"--run-dir (lock file {path})") from None
            time.sleep(0.05)
    os.ftruncate(fd, 0)
    os.write(fd, f"process {os.getpid()} on host {socket.gethostname()} since "
                 f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n".encode())
    return RunLock(fd)


def run_locked(run_dir: str | Path, body: Callable[[], Any], interrupted: Callable[[], str]) -> Any:
    """`body()` with `run_dir` (created if missing) locked for this process: the drivers' one way in.

    A second process into a locked run directory gets one line naming the holder and exit status 2. Under the
    lock, the temporaries of atomic writes that a killed run left are removed (no writer can be alive there).
    Ctrl-C or SIGTERM end it with one line on stderr, `interrupted()` (where it stopped, how to go on), and the
    shell's status of the signal (130 / 143) instead of a traceback.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock = lock_run_dir(run_dir)
    except RunDirInUse as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    try:
        with lock, signals_raise():
            remove_stale_temporaries(run_dir)  # left by a run killed mid-write (benchmarks/kill_trials.py)
            return body()
    except KeyboardInterrupt as err:
        interrupted_exit(err, interrupted())


# ----------------------------------------------------------------------------------------- interrupts


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as a KeyboardInterrupt is for SIGINT, so one handler serves both."""

    def __init__(self, signum: int = signal.SIGTERM):
        super().__init__(signum)
        self.signum = signum


# Python code that native code calls and that an exception must not leave: MJX's Warp engine runs every `mjx.step`
# through warp's FFI handler, a ctypes callback whose `except Exception` lets a KeyboardInterrupt through; ctypes
# then hands XLA an undefined return value and the process aborts (`free(): invalid size`, seen on an H100 when
# `timeout` ended a pipeline piece). A signal that lands there is delivered again once the callback has returned.
NATIVE_CALLBACK_FILES = (os.path.join("warp", "_src", "jax", "ffi.py"),)


def in_native_callback(frame) -> bool:
    """Whether `frame` or a frame that called it is one of `NATIVE_CALLBACK_FILES`."""
    while frame is not None:
        if frame.f_code.co_filename.endswith(NATIVE_CALLBACK_FILES):
            return True
        frame = frame.f_back
    return False


def _deliver_later(signum: int):
    threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()


@contextlib.contextmanager
def signals_raise():
    """Within it, Ctrl-C raises KeyboardInterrupt and SIGTERM raises `Terminated` (in the main thread; elsewhere it
    changes nothing) instead of ending the process at once, so that a driver can say where it stopped; the previous
    handlers come back after. Neither is raised inside a native callback (`in_native_callback`): there the signal is
    delivered again 50 ms later, until it lands where an exception can unwind."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if in_native_callback(frame):
            _deliver_later(signum)
            return
        raise Terminated(signum) if signum == signal.SIGTERM else KeyboardInterrupt()

    # A signal that lands while Python runs a callback whose exceptions are "ignored" (e.g. jax's GC callback)
    # would be swallowed there and the run would go on: deliver it again, to be raised once that callback returns.
    previous_hook = sys.unraisablehook

    def redeliver(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            _deliver_later(getattr(unraisable.exc_value, "signum", signal.SIGINT))  # after the callback has returned
            return
        previous_hook(unraisable)

    # SIGINT ignored (a background job of a non-interactive shell) stays ignored.
    signums = [signal.SIGTERM] + ([signal.SIGINT] if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN else [])
    previous = {signum: signal.signal(signum, handler) for signum in signums}
    sys.unraisablehook = redeliver
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)
        sys.unraisablehook = previous_hook


def interrupted_exit(err: KeyboardInterrupt, message: str):
    """Print `message` on stderr and end the process with the shell's status of the signal: 130 for SIGINT
    (Ctrl-C), 143 for SIGTERM.

    Called once the driver's `with` blocks have closed (checkpoints written and committed, the lock released). The
    process ends with `os._exit`: a normal interpreter shutdown after an interrupt let background threads (orbax's
    async checkpointing, asyncio loops) print "Event loop is closed" tracebacks after the one line."""
    signum = err.signum if isinstance(err, Terminated) else signal.SIGINT
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(128 + int(signum))


def interrupted_message(iteration: int | None, checkpoint: int | None) -> str:
    """The line an interrupted driver prints: the iterations done and how to go on (--resume continues from the
    newest checkpoint `checkpoint`; with none there is nothing to resume)."""
    where = "before training began" if iteration is None else f"after iteration {iteration}"
    if checkpoint is None:
        return f"interrupted {where}, before the first checkpoint; start it again without --resume"
    if checkpoint != iteration:
        return f"interrupted {where}; continue with --resume (from the checkpoint of iteration {checkpoint})"
    return f"interrupted {where}; continue with --resume"


@functools.lru_cache(maxsize=None)
def git_commit() -> str:
    """Short commit of the working directory's repository, "unknown" outside one. $RPL_COMMIT wins: a copy of the
    tree on another machine (the GPU runs) may carry no or a stale .git. Read once per process: the drivers ask
    at start, so a run that outlasts a commit reports the code it imported, not the HEAD at its end."""
    if os.environ.get("RPL_COMMIT"):
        return os.environ["RPL_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             check=False)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_cli(main_fn, config_cls, validate_fn=None, args: list[str] | None = None, default: Any = None,
            description: str | None = None):
    """Parse `config_cls` with tyro, validate, run `main_fn(config)`.

    Any error in the flags or the config (unknown flag, bad value, bad goal name: everything raised before
    a compile) prints one line `error: ...` on stderr and exits with status 2; a checkpoint that cannot be
    written or read during the run (`CheckpointError`: disk full, read-only directory, damaged checkpoints)
    prints one line `error: ...` and exits with status 1; other errors during the run keep their traceback.
    """
    import contextlib
    import io

    import tyro

    args = sys.argv[1:] if args is None else list(args)
    def parse():
        return tyro.cli(config_cls, args=args, default=default, description=description)

    if any(a in ("-h", "--help") for a in args):
        parse()
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            config = parse()
        if validate_fn is not None:
            validate_fn(config)
        from rpl_jax.engine import check_engines

        # An engine that cannot run here, before anything compiles; a run whose physics is C MuJoCo (--physics c,
        # or "auto" on a CPU) steps no MJX model, so the stock scene passes there on any engine.
        physics = getattr(config, "physics", None) or getattr(config, "eval_physics", None) or "mjx"
        check_engines(config, mjx=resolve_physics(physics) == "mjx")
    except SystemExit as err:
        if err.code in (0, None):
            raise
        message = _one_line(buf.getvalue())
        hint = "--help lists the valid flags"
        if "Unrecognized options" in message:
            message = message.split(" Perhaps you meant")[0]  # tyro's suggestion, with its help text
            close = _close_flags(args, lambda: tyro.cli(config_cls, args=["--help"], default=default))
            if close:
                hint = f"did you mean {' or '.join(close)}? {hint}"
        print(f"error: {message} ({hint})", file=sys.stderr)
        raise SystemExit(2) from None
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        raise SystemExit(2) from None
    try:
        return main_fn(config)
    except PlayDataMismatch as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    except CheckpointError as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr, flush=True)
        # The failed save can leave orbax's async write coroutine unawaited; its warning would print at shutdown,
        # after the one line (seen 1 in 5 fresh-clone runs of test_driver_on_a_full_disk_is_one_line).
        import logging
        import warnings

        warnings.filterwarnings("ignore", message="coroutine .* was never awaited", category=RuntimeWarning)
        logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)  # "Task exception was never retrieved"
        raise SystemExit(1) from None

