"""The rough edges of `python -m experiments.rpl` and what it shares in experiments.common: --resume with
nothing to resume, corrupted data files, Ctrl-C and SIGTERM, two runs in one run directory, unbounded sizes, and a
resume that trains no iteration.

Cost model: the refusals run in process with `rpl.main` replaced by a failure (they must happen in the checks,
before anything is created or compiled). The runs use the C MuJoCo physics (no MJX compile) at the tiny preset's
shapes with 40-step episodes on a small synthetic play-data file: one finished run of 2 iterations in process, its
resume, and two interrupted runs in subprocesses (`python -m experiments.rpl`, for the real signals and exit status),
which share the RIL cache entry the finished run trained.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import common, rpl
from rpl_jax import kitchen_rules as KR

from synthetic import one_error_line, snapshot, synthetic_play_data, tiny_rpl_work  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
STEPS = 40


def refused(args: list[str], monkeypatch, capsys, *expected: str) -> str:
    """rpl.cli(args) must stop in its checks with one error line (main, which creates the run directory, never
    starts)."""
    monkeypatch.setattr(rpl, "main", lambda config: pytest.fail(f"{args} reached main"))
    with pytest.raises(SystemExit) as err:
        rpl.cli(args)
    return one_error_line(err, capsys, *expected)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    return tiny_rpl_work(tmp_path_factory.mktemp("cli_robustness"), STEPS, "--physics=c", "--no-video")


@pytest.fixture(scope="module")
def finished_run(work) -> dict:
    run_dir = work["root"] / "finished"
    summary = rpl.cli(work["base"] + [f"--run-dir={run_dir}"])
    return {"dir": run_dir, "summary": summary}


def hold_lock_in_child(run_dir: Path) -> subprocess.Popen:
    """A process holding `run_dir`'s lock (common.lock_run_dir) until it is killed."""
    code = ("import sys, time; from experiments import common; lock = common.lock_run_dir(sys.argv[1]); "
            "print('locked', flush=True); time.sleep(600)")
    child = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "locked"
    return child


@pytest.fixture(scope="module")
def resumed_finished(work, finished_run) -> dict:
    """--resume of the finished run (it starts at its final checkpoint), after a process that held the run
    directory's lock was killed with SIGKILL."""
    run_dir = finished_run["dir"]
    before = (run_dir / "summary.json").read_text()
    child = hold_lock_in_child(run_dir)
    child.kill()
    child.wait(timeout=60)
    stale = (run_dir / common.LOCK_FILE).read_text()
    temporary = run_dir / "checkpoints" / ".summary.json.k1l2m3.tmp"  # an atomic write a kill -9 cut short
    temporary.write_text("cut short")
    summary = rpl.cli(work["base"] + [f"--run-dir={run_dir}", "--resume"])
    return {"summary": summary, "before": before, "stale": stale, "child_pid": child.pid,
            "temporary_left": temporary.exists()}


# ------------------------------------------------------------------------------------ 1: nothing to resume


@pytest.mark.parametrize("existing", [False, True])
def test_resume_with_nothing_to_resume_is_one_line(existing, work, tmp_path, monkeypatch, capsys):
    # A path that does not exist, or an existing empty directory: not a fresh run trained under --resume.
    run_dir = tmp_path / "no_such_run"
    if existing:
        run_dir.mkdir()
    line = refused(work["base"] + [f"--run-dir={run_dir}", "--resume"], monkeypatch, capsys,
                   str(run_dir), "nothing to resume", "--resume")
    assert ("holds no checkpoint" if existing else "does not exist") in line
    assert run_dir.exists() == existing and (not existing or not any(run_dir.iterdir()))


# --------------------------------------------------------------------------------- 2: corrupted data files


def _truncated_npz(path: Path) -> None:
    whole = synthetic_play_data(path.with_suffix(".whole.npz")).read_bytes()
    path.write_bytes(whole[: len(whole) // 2])


def _bad_content_npz(key: str, value) -> callable:
    def make(path: Path) -> None:
        src = synthetic_play_data(path.with_suffix(".src.npz"))
        with np.load(src) as f:
            arrays = dict(f)
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    return make


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _hdf5(path: Path, **datasets) -> None:
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f[k] = v


_NAN_STATES = np.full((4, 80, KR.STATE_SIZE), np.nan, np.float32)
BAD_FILES = {
    "random_bytes.npz": (lambda p: p.write_bytes(np.random.default_rng(0).bytes(100)), ("not a play-data .npz",)),
    "truncated.npz": (_truncated_npz, ("not a play-data .npz",)),
    "bare_array.npz": (lambda p: p.write_bytes(_npy_bytes(np.zeros(3))), (".npy array",)),
    "missing_key.npz": (_bad_content_npz("actions", None), ("lacks keys", "actions")),
    "wrong_shape.npz": (_bad_content_npz("states", np.zeros((4, 80, 7), np.float32)), ("states must be",)),
    "nan_states.npz": (_bad_content_npz("states", _NAN_STATES), ("NaN",)),
    "empty.npz": (lambda p: p.write_bytes(b""), ("not a play-data .npz",)),
    "random_bytes.hdf5": (lambda p: p.write_bytes(np.random.default_rng(0).bytes(100)), ("not an HDF5 file",)),
    "no_actions.hdf5": (lambda p: _hdf5(p, observations=np.zeros((5, 60)), terminals=np.zeros(5)),
                        ("lacks dataset 'actions'",)),
    "flat_obs.hdf5": (lambda p: _hdf5(p, observations=np.zeros(5), actions=np.zeros((5, 9)), terminals=np.zeros(5)),
                      ("observations must be",)),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_bad_dataset_is_one_line_before_anything_is_created(name, work, tmp_path, monkeypatch, capsys):
    make, words = BAD_FILES[name]
    bad = tmp_path / name
    make(bad)
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    args = [a for a in work["base"] if not a.startswith(("--data.dataset", "--data.cache-dir"))]
    line = refused(args + [f"--data.dataset={bad}", f"--data.cache-dir={cache}", f"--run-dir={run_dir}"],
                   monkeypatch, capsys, "--data.dataset", str(bad), *words)
    if name.endswith(("bytes.npz", "truncated.npz", "empty.npz", "bytes.hdf5", "no_actions.hdf5")):
        assert "expected" in line
    assert not run_dir.exists() and not cache.exists()


def test_bad_dataset_in_imitation_is_one_line(tmp_path, monkeypatch, capsys):
    # experiments.imitation reads --data.dataset through the same check.
    from experiments import imitation

    bad = tmp_path / "x.npz"
    bad.write_bytes(np.random.default_rng(2).bytes(100))
    monkeypatch.setattr(imitation, "main", lambda config: pytest.fail("reached main"))
    with pytest.raises(SystemExit) as err:
        imitation.cli([f"--data.dataset={bad}", f"--run-dir={tmp_path / 'runs'}", f"--out-dir={tmp_path / 'out'}"])
    one_error_line(err, capsys, "--data.dataset", str(bad), "not a zip archive", "expected")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()


def test_bad_dataset_subprocess_exit_status_and_nothing_created(tmp_path):
    # The report as typed: 100 random bytes named x.npz gave a 38-line traceback and an empty run directory.
    bad = tmp_path / "x.npz"
    bad.write_bytes(np.random.default_rng(1).bytes(100))
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "experiments.rpl", f"--data.dataset={bad}", f"--run-dir={run_dir}",
                           f"--data.cache-dir={tmp_path / 'cache'}"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith("error: --data.dataset") and str(bad) in lines[0] and "expected" in lines[0]
    assert not run_dir.exists() and not (tmp_path / "cache").exists()


# --------------------------------------------------------------------------------- 3, 4: signals and the lock


def newest_checkpoint(run_dir: Path) -> int | None:
    """The newest complete checkpoint's iteration, read while a run may be writing (and deleting old) ones."""
    try:
        meta = common.checkpoint_meta(run_dir / "checkpoints")
    except (OSError, ValueError):
        return None
    return None if meta is None else meta[0]


def start_run(args: list[str], run_dir: Path) -> subprocess.Popen:
    """`python -m experiments.rpl args` until its first checkpoint is written. A parent that ignores SIGINT (a
    background job, some test runners) passes SIG_IGN down, and Python then installs no KeyboardInterrupt handler:
    here SIGINT has a handler while the child starts, which exec resets to the default in the child."""
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        child = subprocess.Popen([sys.executable, "-m", "experiments.rpl", *args, f"--run-dir={run_dir}"], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    t0 = time.time()
    while newest_checkpoint(run_dir) is None:
        if child.poll() is not None:
            pytest.fail(f"the run ended before its first checkpoint: {child.communicate()[1][-3000:]}")
        if time.time() - t0 > 300:
            child.kill()
            pytest.fail("no checkpoint within 300 s")
        time.sleep(0.1)
    return child


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_is_one_line_with_the_signal_status(signum, status, work, finished_run, tmp_path, monkeypatch,
                                                      capsys):
    run_dir = tmp_path / "run"
    args = [a for a in work["base"] if a != "--iterations=2"] + ["--iterations=100000"]
    child = start_run(args, run_dir)
    try:
        # While it trains, a second run into its directory (a resume or not) is refused, naming it; the lock file
        # alone says who holds it.
        for extra in (["--resume"], []):
            refused(args + [f"--run-dir={run_dir}", *extra], monkeypatch, capsys,
                    f"process {child.pid}", str(run_dir), "in use")
        child.send_signal(signum)
        _, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == status, err[-3000:]
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1, err[-3000:]
    m = re.fullmatch(r"interrupted after iteration (\d+); continue with --resume"
                     r"( \(from the checkpoint of iteration (\d+)\))?", lines[0])
    assert m, lines[0]
    done = int(m.group(1))
    newest = common.checkpoint_meta(run_dir / "checkpoints")[0]
    assert newest == int(m.group(3) or done) and 1 <= newest <= done
    # The lock went with the process: --resume may go on (its checks pass).
    assert common.run_dir_holder(run_dir) is None
    monkeypatch.setattr(rpl, "main", lambda config: "validated")
    assert rpl.cli(args + [f"--run-dir={run_dir}", "--resume"]) == "validated"


NATIVE_CALLBACK_CHILD = """
import os, signal, sys, time, traceback
from experiments import common
signum = int(sys.argv[1])
# A background job of a non-interactive shell inherits SIGINT ignored, and signals_raise leaves it so: start from
# Python's own Ctrl-C handler, as in a terminal, whatever launched the tests.
signal.signal(signal.SIGINT, signal.default_int_handler)
namespace = {}
fake = os.path.join(os.sep, "site", *common.NATIVE_CALLBACK_FILES)
exec(compile("def callback(body):\\n    return body()\\n", fake, "exec"), namespace)

def spin(seconds):
    t0 = time.time()
    while time.time() - t0 < seconds:
        pass

def body():
    os.kill(os.getpid(), signum)
    spin(0.3)  # the handler runs here, inside the "callback", and defers

def where(f):
    try:
        f()
    except KeyboardInterrupt as err:
        inside = any(frame.filename == fake for frame in traceback.extract_tb(err.__traceback__))
        return ("inside" if inside else "after") + "-" + type(err).__name__
    return "never"

before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
with common.signals_raise():
    print(where(lambda: (namespace["callback"](body), spin(5.0))))  # raised once the callback has returned
    print(where(lambda: (os.kill(os.getpid(), signum), spin(5.0))))  # outside a callback: at once
print((signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before)
"""


@pytest.mark.parametrize("signum, raised", [(signal.SIGINT, "KeyboardInterrupt"), (signal.SIGTERM, "Terminated")])
def test_a_signal_inside_a_native_callback_is_raised_after_it(signum, raised):
    """MJX's Warp engine steps through warp's FFI handler, a ctypes callback that lets a KeyboardInterrupt escape (and
    ctypes then hands XLA an undefined result: the process aborts). A signal landing in code of that file is raised
    only once the callback has returned; elsewhere at once. In a child process, so that no stray signal can reach
    the test runner."""
    out = subprocess.run([sys.executable, "-c", NATIVE_CALLBACK_CHILD, str(int(signum))], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == [f"after-{raised}", f"after-{raised}", "True"], out.stdout + out.stderr[-3000:]


def test_interrupted_message_says_how_to_go_on():
    msg = common.interrupted_message
    assert msg(7, 7) == "interrupted after iteration 7; continue with --resume"
    assert msg(7, 5) == "interrupted after iteration 7; continue with --resume (from the checkpoint of iteration 5)"
    assert "without --resume" in msg(0, None) and "without --resume" in msg(None, None)
    assert msg(None, 4).endswith("continue with --resume (from the checkpoint of iteration 4)")


def test_run_dir_in_use_is_refused_and_left_untouched(work, finished_run, monkeypatch, capsys):
    run_dir = finished_run["dir"]
    with common.lock_run_dir(run_dir):
        before = snapshot(run_dir)
        for extra in (["--resume"], []):
            refused(work["base"] + [f"--run-dir={run_dir}", *extra], monkeypatch, capsys,
                    f"process {os.getpid()}", str(run_dir), "in use", "--run-dir")
        # A run that passed its checks just before the other took the lock: main's own lock fails the same way.
        monkeypatch.undo()
        monkeypatch.setattr(common, "run_dir_holder", lambda run_dir: None)
        with pytest.raises(SystemExit) as err:
            rpl.cli(work["base"] + [f"--run-dir={run_dir}", "--resume"])
        one_error_line(err, capsys, f"process {os.getpid()}", "in use")
        assert snapshot(run_dir) == before


def test_resume_removes_the_temporaries_a_killed_run_left(resumed_finished):
    assert not resumed_finished["temporary_left"]


def test_stale_lock_of_a_killed_process_does_not_block(resumed_finished, finished_run):
    assert f"process {resumed_finished['child_pid']} " in resumed_finished["stale"]
    assert resumed_finished["summary"]["final_eval"] == finished_run["summary"]["final_eval"]
    assert f"process {os.getpid()} " in (finished_run["dir"] / common.LOCK_FILE).read_text()
    assert common.run_dir_holder(finished_run["dir"]) is None  # released at the end of the run


# ------------------------------------------------------------------------------------- 5: unbounded sizes


@pytest.mark.parametrize("flag, expected", [
    ("--num-rollouts=10000000", ("--num-rollouts 10_000_000", "GiB", "available")),
    ("--eval-rollouts=10000000", ("--eval-rollouts 10_000_000", "GiB", "available")),
    ("--iterations=100000000", ("--iterations", "10_000_000", "100_000_000")),
])
def test_unbounded_sizes_are_refused_up_front(flag, expected, work, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(common, "available_memory", lambda: 16 * 2**30)
    run_dir = tmp_path / "run"
    refused(work["base"] + [flag, f"--run-dir={run_dir}"], monkeypatch, capsys, *expected)
    assert not run_dir.exists()


def test_rollout_memory_bound_admits_the_paper_setting():
    common.check_rollout_memory("--num-rollouts", 100, 280, 2**30)  # the paper's batch: ~9 MB by the bound
    with pytest.raises(ValueError, match="--num-rollouts 1_000_000"):
        common.check_rollout_memory("--num-rollouts", 10**6, 280, 2**30)
    common.check_rollout_memory("--num-rollouts", 10**9, 280, None)  # unknown memory: no refusal
    assert common.available_memory() > 0


# --------------------------------------------------------------------------------------------- 6: .gitignore


def test_venv_is_ignored():
    lines = (REPO / ".gitignore").read_text().splitlines()
    assert "/.venv/" in lines


# -------------------------------------------------------------------------------- 7: resume of a finished run


def test_resume_of_a_finished_run_keeps_the_training_metrics(resumed_finished, finished_run):
    import json

    old = json.loads(resumed_finished["before"])
    new = json.loads((finished_run["dir"] / "summary.json").read_text())
    assert old["last_train_metrics"] and old["last_train_metrics"]["iteration"] == 2
    assert new["last_train_metrics"] == old["last_train_metrics"]
    assert resumed_finished["summary"]["last_train_metrics"] == old["last_train_metrics"]
    assert new["final_eval"] == old["final_eval"]


def test_last_train_metrics_from_the_metrics_rows(tmp_path):
    # Without a summary.json (killed during the final evaluation), the row of that iteration minus its evaluation.
    for row in ({"iteration": 1, "npg/kl": 0.1}, {"iteration": 2, "npg/kl": 0.2, "eval/mean_success": 0.5}):
        common.append_metrics(tmp_path / "metrics.jsonl", row)
    assert rpl.last_train_metrics(tmp_path, 2) == {"iteration": 2, "npg/kl": 0.2}
    assert rpl.last_train_metrics(tmp_path, 3) == {}


@pytest.mark.parametrize("var, value, line", [
    ("SCENE", "stok", "SCENE must be one of stock, edited; got 'stok'"),
    ("SETTINGS", "papr", "SETTINGS must be one of tuned, paper; got 'papr'"),
    ("JOB", "fig5", "JOB must be one of rpl_all, compare; got 'fig5'"),
    ("STEP", "0.01", "STEP must be one of 0.008, 0.004, 0.002; got '0.01'"),
])
def test_paper_pipeline_refuses_an_unknown_choice(tmp_path, var, value, line):
    """experiments/paper_pipeline.sh with a mistyped SCENE, SETTINGS, JOB or STEP: exit 2, one line naming the choices, nothing
    created."""
    env = {**os.environ, var: value, "RUN": str(tmp_path / "run"), "DATA": str(tmp_path / "play.npz")}
    out = subprocess.run(["bash", str(REPO / "experiments" / "paper_pipeline.sh")], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [line]
    assert list(tmp_path.iterdir()) == []
