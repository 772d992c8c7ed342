"""experiments.rpl_all, experiments.imitation and experiments.compare handle a run directory in use and Ctrl-C / SIGTERM
as experiments.rpl does (test_cli_robustness.py), and experiments.evaluate checks --dataset before anything runs.

- A second run into a run directory in use (compare: writing a report in use) is refused in one line naming the
  process that holds it, in the checks and, for a run that passed them just before the other took the lock, in
  `main`; nothing of the first run is touched. compare's lock is per report: another --tag in the same --out-dir runs.
- SIGINT and SIGTERM end a run (a subprocess, for the real signals and exit status) with one stderr line, no
  traceback, exit status 130 / 143; the lock goes with it. rpl_all and imitation (--resume) then continue to the
  result of an uninterrupted run; compare (no --resume) keeps a whole report of the methods it finished.

Cost model: rpl_all and compare run on the toy env (`test_rollout.ToyKitchen`, patched in for KitchenEnv in the
subprocesses too), imitation on a tiny C MuJoCo evaluation; each signal test waits for the first checkpoint (or
report) before it signals.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import common, compare, evaluate, imitation, rpl_all

from synthetic import one_error_line, snapshot, synthetic_play_data, write_random_walk_play  # noqa: E402
from test_rollout import ToyKitchen  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
# The drivers' CLI in a subprocess with the toy env in place of KitchenEnv (experiments.common first: it sets the
# XLA flags before JAX starts).
CHILD = ("import sys, importlib; import experiments.common; sys.path.insert(0, sys.argv[1]); "
         "from test_rollout import ToyKitchen; m = importlib.import_module(sys.argv[2]); "
         "m.KitchenEnv = lambda config: ToyKitchen(); m.cli(sys.argv[3:])")
STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("driver_robustness")
    return {"root": root, "play40": write_random_walk_play(root / "play40.npz", num=12, horizon=40, step=0.02),
            "play30": write_random_walk_play(root / "play30.npz", num=8, horizon=30, step=0.03),
            "cache": root / "cache"}


def data_args(work, dataset: str) -> list[str]:
    return [f"--data.dataset={work[dataset]}", f"--data.cache-dir={work['cache']}", "--data.w-low=10",
            "--data.w-high=30"]


def rpl_all_args(work, run_dir: Path, iterations: int) -> list[str]:
    return [f"--run-dir={run_dir}", f"--out-dir={run_dir}_out", "--no-progress", f"--iterations={iterations}",
            "--ril-steps=20", "--ril-chunk-steps=10", "--num-rollouts=2", "--num-steps=12", "--high-period=4",
            "--demo-batch-size=8", *data_args(work, "play40")]


def imitation_args(work, run_dir: Path, out_dir: Path) -> list[str]:
    return ["--preset", "tiny", "--methods", "ril", "gcbc", "--steps=20", "--chunk-steps=10", "--eval-rollouts=1",
            "--env.episode-length=20", "--goals", "microwave,kettle", "--eval-physics=c", "--no-progress",
            f"--run-dir={run_dir}", f"--out-dir={out_dir}", *data_args(work, "play40")]


def compare_args(work, out_dir: Path, tag: str) -> list[str]:
    return ["--methods", "nearest", "rpl_npg", "--goals", "microwave,kettle", "--iterations=2",
            "--imitation-steps=20", "--imitation-chunk-steps=10", f"--tag={tag}", f"--out-dir={out_dir}",
            "--no-progress", "--num-rollouts=2", "--num-steps=12", "--high-period=4", "--demo-batch-size=8",
            *data_args(work, "play30")]


def refused(cli, args: list[str], monkeypatch, capsys, *expected: str, module=None) -> str:
    """cli(args) must stop in its checks with one error line (the driver's main never starts)."""
    with monkeypatch.context() as m:
        m.setattr(module, "main", lambda config: pytest.fail(f"{args} reached main"))
        with pytest.raises(SystemExit) as err:
            cli(args)
    return one_error_line(err, capsys, *expected)


def start_child(module: str, args: list[str], ready, what: str) -> subprocess.Popen:
    """`module`'s CLI with `args` in a subprocess (toy env), once `ready()` is true. As test_cli_robustness's
    start_run: SIGINT gets a handler while the child starts, so that a parent ignoring it does not pass SIG_IGN
    down (Python would then install no KeyboardInterrupt handler)."""
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(TESTS), module, *args], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    t0 = time.time()
    while not ready():
        if child.poll() is not None:
            pytest.fail(f"{module} ended before {what}: {child.communicate()[1][-3000:]}")
        if time.time() - t0 > 400:
            child.kill()
            pytest.fail(f"no {what} within 400 s")
        time.sleep(0.05)
    # Held (SIGSTOP) until `interrupt`: a child that ran on while the test checked the lock could finish first
    # and exit 0 (seen on a busy 2-core machine); a stopped process still holds its run directory.
    child.send_signal(signal.SIGSTOP)
    return child


def interrupt(child: subprocess.Popen, signum) -> str:
    """Send `signum`; the child must end with the signal's status and one stderr line without a traceback."""
    try:
        child.send_signal(signum)  # pending while the child is stopped, handled as it goes on
        child.send_signal(signal.SIGCONT)
        _, err = child.communicate(timeout=180)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == STATUS[signum], err[-3000:]
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1, err[-3000:]
    return lines[0]


def newest_checkpoint(directory: Path) -> int | None:
    try:
        meta = common.checkpoint_meta(directory)
    except (OSError, ValueError):
        return None
    return None if meta is None else meta[0]


@pytest.fixture
def toy_kitchen(monkeypatch):
    """KitchenEnv -> the toy env in the drivers' modules, for their in-process CLI runs."""
    for module in (rpl_all, compare):
        monkeypatch.setattr(module, "KitchenEnv", lambda config: ToyKitchen())


# --------------------------------------------------------------------------------------------------- rpl_all


def test_rpl_all_run_dir_in_use_is_refused_and_left_untouched(work, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text('{"iteration": 1}\n')
    args = rpl_all_args(work, run_dir, 2)
    with common.lock_run_dir(run_dir):
        before = snapshot(run_dir)
        for extra in (["--resume"], []):
            refused(rpl_all.cli, args + extra, monkeypatch, capsys, "in use", str(run_dir), f"process {os.getpid()}",
                    "--run-dir", module=rpl_all)
        # A run that passed its checks just before the other took the lock: main's own lock fails the same way.
        monkeypatch.setattr(common, "run_dir_holder", lambda run_dir: None)
        with pytest.raises(SystemExit) as err:
            rpl_all.cli(args)
        one_error_line(err, capsys, "in use", f"process {os.getpid()}")
        assert snapshot(run_dir) == before
        assert not Path(f"{run_dir}_out").exists()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_rpl_all_interrupt_is_one_line_and_resumes(signum, work, tmp_path, monkeypatch, capsys, toy_kitchen):
    run_dir = tmp_path / "run"
    ckpts = run_dir / "checkpoints"
    child = start_child("experiments.rpl_all", rpl_all_args(work, run_dir, 100_000),
                        lambda: newest_checkpoint(ckpts) is not None, "its first checkpoint")
    try:
        for extra in (["--resume"], []):  # while it trains, a second run into its directory is refused
            refused(rpl_all.cli, rpl_all_args(work, run_dir, 100_000) + extra, monkeypatch, capsys,
                    f"process {child.pid}", str(run_dir), "in use", module=rpl_all)
    except BaseException:
        child.kill()
        raise
    line = interrupt(child, signum)
    m = re.fullmatch(r"interrupted after iteration (\d+); continue with --resume"
                     r"( \(from the checkpoint of iteration (\d+)\))?", line)
    assert m, line
    newest = newest_checkpoint(ckpts)
    assert newest == int(m.group(3) or m.group(1)) and 1 <= newest <= int(m.group(1))
    assert common.run_dir_holder(run_dir) is None
    if signum == signal.SIGINT:  # the lock went with the process: --resume passes its checks
        monkeypatch.setattr(rpl_all, "main", lambda config: "validated")
        assert rpl_all.cli(rpl_all_args(work, run_dir, newest + 1) + ["--resume"]) == "validated"
        return
    # --resume (to two iterations past the checkpoint) ends where an uninterrupted run of as many iterations does,
    # and removes what a kill -9 in the middle of an atomic write leaves.
    total = newest + 2
    stale = [run_dir / ".all_goals.json.x1y2z3.tmp", ckpts / f"{newest:012d}" / ".SHA256SUMS.a1b2c3.tmp"]
    for path in stale:
        path.write_text("cut short")
    resumed = rpl_all.cli(rpl_all_args(work, run_dir, total) + ["--resume"])
    assert not any(path.exists() for path in stale)
    whole_dir = tmp_path / "whole"
    whole = rpl_all.cli(rpl_all_args(work, whole_dir, total))
    assert (run_dir / "metrics.jsonl").read_text() == (whole_dir / "metrics.jsonl").read_text()
    assert resumed["rows"] == whole["rows"]
    capsys.readouterr()


# ------------------------------------------------------------------------------------------------- imitation


def test_imitation_run_dir_in_use_is_refused_and_left_untouched(work, tmp_path, monkeypatch, capsys):
    run_dir, out_dir = tmp_path / "run", tmp_path / "out"
    run_dir.mkdir()
    (run_dir / "note").write_text("x")
    args = imitation_args(work, run_dir, out_dir)
    with common.lock_run_dir(run_dir):
        before = snapshot(run_dir)
        refused(imitation.cli, args, monkeypatch, capsys, "in use", str(run_dir), f"process {os.getpid()}",
                "--run-dir", module=imitation)
        monkeypatch.setattr(common, "run_dir_holder", lambda run_dir: None)
        with pytest.raises(SystemExit) as err:
            imitation.cli(args)
        one_error_line(err, capsys, "in use", f"process {os.getpid()}")
        assert snapshot(run_dir) == before
        assert not out_dir.exists()


def test_imitation_resume_refusals_are_one_line(work, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "run"
    refused(imitation.cli, imitation_args(work, run_dir, tmp_path / "out") + ["--resume"], monkeypatch, capsys,
            str(run_dir), "does not exist", "nothing to resume", module=imitation)
    assert not run_dir.exists()


@pytest.fixture(scope="module")
def imitation_whole(work, tmp_path_factory) -> dict:
    """An uninterrupted tiny imitation run (ril, gcbc), in process."""
    root = tmp_path_factory.mktemp("imitation_whole")
    report = imitation.cli(imitation_args(work, root / "run", root / "out"))
    return {"root": root, "report": report}


def _trained_numbers(report: dict) -> dict:
    """A table1 report without its timings."""
    return {m: {k: v for k, v in r.items() if not k.endswith("_seconds")} for m, r in report["ours"].items()}


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_imitation_interrupt_is_one_line_and_resumes(signum, work, imitation_whole, tmp_path, monkeypatch, capsys):
    run_dir, out_dir = tmp_path / "run", tmp_path / "out"
    args = imitation_args(work, run_dir, out_dir)
    child = start_child("experiments.imitation", args,
                        lambda: newest_checkpoint(run_dir / "ril" / "checkpoints") is not None, "ril's checkpoint")
    try:
        refused(imitation.cli, args + ["--resume"], monkeypatch, capsys, f"process {child.pid}", "in use",
                module=imitation)
    except BaseException:
        child.kill()
        raise
    line = interrupt(child, signum)
    assert re.fullmatch(r"interrupted in the (training|evaluation) of (ril|gcbc) \(method [12] of 2\); trained: "
                        r"ril(, gcbc)?; continue with --resume \(keeps them, trains the others\)", line), line
    assert common.run_dir_holder(run_dir) is None
    # Without --resume the trained method is not overwritten.
    refused(imitation.cli, args, monkeypatch, capsys, "already holds a trained ril policy", "--resume",
            module=imitation)
    if signum == signal.SIGINT:
        monkeypatch.setattr(imitation, "main", lambda config: "validated")
        assert imitation.cli(args + ["--resume"]) == "validated"
        return
    stale = run_dir / "ril" / "checkpoints" / ".metrics.jsonl.q1w2e3.tmp"
    stale.write_text("cut short")
    resumed = imitation.cli(args + ["--resume"])
    assert "ril: kept the policy trained before" in capsys.readouterr().out
    assert not stale.exists()
    whole = imitation_whole["report"]
    assert _trained_numbers(resumed) == _trained_numbers(whole)
    assert resumed["per_goal"] == whole["per_goal"]
    assert json.loads((out_dir / "table1.json").read_text())["per_goal"] == whole["per_goal"]


def test_imitation_resume_refuses_other_settings(work, imitation_whole, monkeypatch, capsys):
    root = imitation_whole["root"]
    args = imitation_args(work, root / "run", root / "out2")
    refused(imitation.cli, args + ["--resume", "--steps=30"], monkeypatch, capsys, "--resume", "other settings",
            str(root / "run" / "ril"), module=imitation)
    monkeypatch.setattr(imitation, "main", lambda config: "validated")
    # Evaluation settings may change on resume: every method is evaluated again.
    assert imitation.cli(args + ["--resume", "--eval-rollouts=3"]) == "validated"


# --------------------------------------------------------------------------------------------------- compare


def test_compare_report_in_use_is_refused_other_tags_run(work, tmp_path, monkeypatch, capsys):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    (out_dir / "compare_t.json").write_text("{}")
    args = compare_args(work, out_dir, "t")
    config = compare.CompareConfig(tag="t", out_dir=str(out_dir))
    with compare.ReportLock(config) as lock:
        assert lock.path == out_dir / ".compare_t.lock"
        before = snapshot(out_dir)
        refused(compare.cli, args, monkeypatch, capsys, "being written",
                f"process {os.getpid()}", str(out_dir / "compare_t"), "--tag", module=compare)
        with monkeypatch.context() as m:
            m.setattr(compare, "main", lambda config: "validated")
            assert compare.cli(compare_args(work, out_dir, "other")) == "validated"
        monkeypatch.setattr(compare, "report_holder", lambda config: None)
        with pytest.raises(SystemExit) as err:
            compare.cli(args)
        one_error_line(err, capsys, "being written", f"process {os.getpid()}")
        assert snapshot(out_dir) == before
    assert not (out_dir / ".compare_t.lock").exists()  # released: the lock file goes
    # A lock file left by a killed run blocks nothing.
    (out_dir / ".compare_t.lock").write_text("process 1 on host h since then\n")
    assert compare.report_holder(config) is None
    with compare.ReportLock(config):
        pass


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_compare_interrupt_is_one_line_and_keeps_the_report(signum, work, tmp_path, monkeypatch, capsys):
    out_dir = tmp_path / "out"
    report = out_dir / "compare_t.json"
    child = start_child("experiments.compare", compare_args(work, out_dir, "t"), report.exists,
                        "its first method's report")
    try:
        refused(compare.cli, compare_args(work, out_dir, "t"), monkeypatch, capsys, f"process {child.pid}",
                "being written", module=compare)
    except BaseException:
        child.kill()
        raise
    line = interrupt(child, signum)
    assert line == (f"interrupted in method rpl_npg; 1 of 2 methods finished (nearest), in {report}; continue with "
                    "--resume (method rpl_npg from its start)"), line
    saved = json.loads(report.read_text())
    assert list(saved["methods"]) == ["nearest"] and "1 of 2 methods" in saved["info"]["title"]
    assert not (out_dir / ".compare_t.lock").exists()
    kept = sorted(p.name for p in out_dir.iterdir())
    assert set(kept) - {"compare_t.checkpoints"} == {"compare_t.json", "compare_t.md", "compare_t.png"}, kept
    # No checkpoint was written before the interruption (its one chunk never ended): nothing half-made is left.
    assert not any((out_dir / "compare_t.checkpoints").rglob("*.orbax-checkpoint-tmp*"))


def test_compare_interrupted_message_says_how_to_go_on():
    # Where the run was and how to go on (the mid-method cases: tests/test_compare.py).
    config = compare.CompareConfig(methods=("a", "b", "c"), tag="x", out_dir="res")
    msg = compare.interrupted_message
    assert "before any of the 3 methods" in msg(config, [], compare.Position("a"))
    assert msg(config, ["a", "b", "c"], compare.Position()) == "interrupted after its last method; all 3 methods " \
        "finished, in res/compare_x.json"
    assert msg(config, ["a"], compare.Position("b")).endswith("continue with --resume (method b from its start)")
    assert "merging" in msg(dataclasses.replace(config, merge=("x.json",)), [], compare.Position())


# -------------------------------------------------------------------------------------------------- evaluate


@pytest.fixture(scope="module")
def saved_policy(work) -> dict:
    """A checkpoint as experiments.rpl writes them (goal and data settings in its meta), its run's play data
    since deleted."""
    import jax

    from rpl_jax.networks import PolicyConfig, init_hierarchical

    gone = work["root"] / "gone.npz"
    params = init_hierarchical(jax.random.PRNGKey(0), PolicyConfig())
    ckpt = common.Checkpointer(work["root"] / "eval_run" / "checkpoints", keep=1)
    ckpt.save(1, params, common.policy_meta(params, goal=["microwave", "kettle"], iteration=1,
                                             config={"data": {"dataset": str(gone)}}))
    ckpt.close()
    return {"dir": work["root"] / "eval_run" / "checkpoints", "gone": gone}


def _bad_npz(path: Path) -> Path:
    path.write_bytes(np.random.default_rng(3).bytes(100))
    return path


def _no_actions_npz(path: Path) -> Path:
    src = synthetic_play_data(path.with_suffix(".src.npz"))
    with np.load(src) as f:
        arrays = {k: v for k, v in f.items() if k != "actions"}
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


@pytest.mark.parametrize("target", ["nearest", "checkpoint"])
@pytest.mark.parametrize("make, words", [
    (lambda p: p, ("does not exist",)),
    (_bad_npz, ("not a play-data .npz", "expected")),
    (_no_actions_npz, ("lacks keys", "actions")),
], ids=["missing", "random_bytes", "no_actions"])
def test_evaluate_bad_dataset_is_one_line_before_anything(target, make, words, saved_policy, tmp_path, monkeypatch,
                                                          capsys):
    bad = make(tmp_path / "x.npz")
    out = tmp_path / "eval.json"
    head = ["nearest", "--goal=microwave,kettle"] if target == "nearest" else [str(saved_policy["dir"])]
    refused(evaluate.cli, head + [f"--dataset={bad}", f"--out={out}"], monkeypatch, capsys, "--dataset", str(bad),
            *words, module=evaluate)
    assert not out.exists()


def test_evaluate_checkpoint_whose_play_data_is_gone_is_one_line(saved_policy, tmp_path, monkeypatch, capsys):
    # No --dataset: the run's own file is read for the goal state, and checked first as well.
    out = tmp_path / "eval.json"
    line = refused(evaluate.cli, [str(saved_policy["dir"]), f"--out={out}"], monkeypatch, capsys,
                   str(saved_policy["gone"]), "does not exist", "--dataset", module=evaluate)
    assert str(saved_policy["dir"]) in line
    assert not out.exists()
    # A good --dataset in its place passes the checks.
    monkeypatch.setattr(evaluate, "main", lambda config: "validated")
    good = synthetic_play_data(tmp_path / "good.npz")
    assert evaluate.cli([str(saved_policy["dir"]), f"--dataset={good}"]) == "validated"
