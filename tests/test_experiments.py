"""End-to-end tests of the experiment jobs on the kitchen (experiments.rpl, experiments.imitation,
experiments.evaluate): the tests that take this module's runs (the fixtures below) and so must share its one
process. The drivers' pieces that need no run are tested in the files named after their modules (test_rpl.py,
test_imitation.py and test_evaluate.py: command-line errors and --help; test_configs.py, test_datasets.py,
test_training.py, test_checkpoints.py, test_common.py, test_video.py, test_xla_flags.py, test_evaluation.py).

Cost model: on a CPU the MJX kitchen programs take ~20 s to trace and 1-3 minutes to compile, so the
module compiles each only once (runs in one process share the memoised jitted functions, processes share
conftest.py's persistent compilation cache). Every run uses the tiny preset's shapes (2 rollouts, H = 30)
with 40-step episodes, on a small synthetic play-data file written here (independent of the scripted
generator), and the module-scoped fixtures run, in this order:
  full_run      the uninterrupted run (RIL init, 2 RRF iterations, evaluations, plot, video): compiles the RRF
                chunk and the evaluation;
  resumed_run   the same run stopped after 1 iteration (--stop-after), a half-written checkpoint and a torn
                metrics line planted as a kill would leave them, then --resume (both in process: the resume
                restores everything from disk; the slow test below does it with kill -9 and fresh processes);
  imitation_run experiments.imitation on the same shapes, evaluated in C MuJoCo (the CPU route; its MJX
                evaluation, `evaluation.make_evaluator`, is `full_run`'s for the relay policy, and is checked for both
                policy kinds against `rollout.evaluate` on the toy env in test_evaluation.py: an MJX compile of the
                flat evaluation here cost ~90 s of the 2-core CI machine).
The C-physics run, the W_l ablation and the nearest-neighbour evaluation take `work` (its data and flags) only.
The refusals against a run (an existing run directory, a resume with other settings, experiments.evaluate's bad
flags on full_run's checkpoint) compile nothing (counted with jax.monitoring, synthetic.COMPILES) and, for the
exact stderr and exit status, one runs in a subprocess.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import common, datasets, evaluate, evaluation, imitation, rpl
from rpl_jax import baselines as BL
from rpl_jax import c_rollout
from rpl_jax import kitchen_rules as KR
from rpl_jax import play_data
from rpl_jax.networks import HierarchicalParams, PolicyConfig, PolicyParams
from rpl_jax.relabel import make_relay_data

from synthetic import CLI_SECONDS, REPO, one_error_line, run_cli_subprocess, tiny_rpl_work  # noqa: E402
from synthetic import COMPILES as _COMPILES  # noqa: E402
from synthetic import kill9_when, tree_leaves_equal  # noqa: E402

STEPS = 40  # episode length of the MJX runs


# ------------------------------------------------------------------------------------------ helpers


def run_in_process(fn, args: list[str]) -> tuple[object, str, float]:
    """fn(args) with stdout captured: (return value, stdout, seconds)."""
    out = io.StringIO()
    t0 = time.time()
    with contextlib.redirect_stdout(out):
        result = fn(args)
    return result, out.getvalue(), time.time() - t0


def snapshot(directory: Path) -> dict[str, tuple[int, int]]:
    """Every file under directory -> (size, mtime_ns)."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(directory.rglob("*")) if p.is_file()}


def named_leaves(tree) -> dict[str, np.ndarray]:
    """Leaves by path of attribute / key names, so that a dataclass pytree and its template-free orbax
    restore (nested dicts, keys sorted) compare."""
    def name(k):
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                return str(getattr(k, attr))
        return str(k)

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(name(k) for k in path): np.asarray(x) for path, x in flat}


def named_leaves_equal(a, b) -> bool:
    na, nb = named_leaves(a), named_leaves(b)
    return na.keys() == nb.keys() and all(np.array_equal(na[k], nb[k]) for k in na)


def raw_train_state(checkpoint: Path):
    """The train_state item of a `{step:012d}/` checkpoint, restored without a template (plain arrays)."""
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer().restore(checkpoint / "train_state")


def metric_rows(path: Path) -> list[dict]:
    """metrics.jsonl rows without the wall-clock entries."""
    return [{k: v for k, v in r.items() if k != "time_per_iteration"} for r in common.read_metrics(path)]


# ----------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    # The tiny preset with 40-step episodes (segments of H = 30 and 10 steps); evaluations at every iteration (and
    # the final one).
    return tiny_rpl_work(tmp_path_factory.mktemp("experiments"), STEPS, "--eval-every=1", "--physics=mjx")


@pytest.fixture(scope="module")
def full_run(work) -> dict:
    run_dir = work["root"] / "full"
    summary, out, seconds = run_in_process(rpl.cli, work["base"] + [f"--run-dir={run_dir}", "--video"])
    print(f"full run: {seconds:.0f}s")
    return {"dir": run_dir, "summary": summary, "stdout": out, "seconds": seconds}


@pytest.fixture(scope="module")
def resumed_run(work, full_run) -> dict:
    run_dir = work["root"] / "resumed"
    args = work["base"] + [f"--run-dir={run_dir}", "--no-video"]
    first, out1, s1 = run_in_process(rpl.cli, args + ["--stop-after=1"])
    ckpts = run_dir / "checkpoints"
    after_stop = {"result": first, "steps": sorted(p.name for p in ckpts.glob("[0-9]" * 12)),
                  "rows": metric_rows(run_dir / "metrics.jsonl")}
    # What a kill -9 during the next checkpoint and metrics line leaves behind: orbax's unfinished temporary
    # directory (with a corrupt item) and a torn last line.
    tmp = ckpts / "000000000002.orbax-checkpoint-tmp-1234567890"
    (tmp / "policy").mkdir(parents=True)
    (tmp / "policy" / "garbage").write_bytes(b"\x00" * 100)
    (tmp / "meta").mkdir()
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 2, "npg/kl": 0.0')
    planted = {"tmp": tmp, "newest_before_resume": common._resolve_checkpoint(ckpts).name}
    ril_init = json.loads((run_dir / "config.json").read_text())["ril_init"]

    def no_ril(*_, **__):
        raise AssertionError("a resume restores the whole state: it needs no RIL trained or loaded")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(rpl, "ril_initialisation", no_ril)
        second, out2, s2 = run_in_process(rpl.cli, args + ["--resume"])
    print(f"stopped run {s1:.0f}s, resumed run {s2:.0f}s")
    return {"dir": run_dir, "after_stop": after_stop, "planted": planted, "summary": second, "stdout": out2,
            "seconds": (s1, s2), "ril_init": ril_init}


@pytest.fixture(scope="module")
def imitation_run(work, full_run) -> dict:
    out_dir, run_dir = work["root"] / "results", work["root"] / "imitation"
    args = ["--preset", "tiny", f"--data.dataset={work['dataset']}", f"--data.cache-dir={work['cache']}",
            f"--env.episode-length={STEPS}", "--steps=20", "--chunk-steps=20", "--seed=3", "--no-progress",
            "--eval-physics=c", f"--out-dir={out_dir}", f"--run-dir={run_dir}"]
    report, out, seconds = run_in_process(imitation.cli, args)
    print(f"imitation run: {seconds:.0f}s")
    return {"report": report, "stdout": out, "out_dir": out_dir, "run_dir": run_dir, "args": args}


# ------------------------------------------------------------------------------- the RPL main job


def test_full_run_outputs(full_run):
    run_dir, summary, out = full_run["dir"], full_run["summary"], full_run["stdout"]
    rows = common.read_metrics(run_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert "eval/mean_success" in rows[0] and "rrf/success" not in rows[0]  # the RIL policy's evaluation
    for r in rows[1:]:
        assert {"rrf/success", "rrf/step_completion", "npg/kl", "eval/mean_success",
                "eval/mean_step_completion"} <= set(r)
        assert all(np.isfinite(v) for v in r.values())
    png = (run_dir / "learning_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((run_dir / "summary.json").read_text())
    assert on_disk["final_eval"] == summary["final_eval"] == {k: v for k, v in rows[-1].items()
                                                              if k.startswith("eval/")}
    assert on_disk["iterations"] == 2 and on_disk["goal"] == list(KR.PAPER_GOAL_A) and on_disk["variant"] == "npg"
    assert json.loads((run_dir / "config.json").read_text())["fingerprint"] == on_disk["fingerprint"]
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [f"{1:012d}", f"{2:012d}"]
    # The video: written, or skipped with one line saying why.
    skipped = [line for line in out.splitlines() if line.startswith("video skipped")]
    if summary["video"] is None:
        assert len(skipped) == 1, out
    else:
        assert not skipped and Path(summary["video"]).stat().st_size > 0
        assert Path(summary["video"]).suffix in (".mp4", ".gif")
    # The RIL initialisation went to the cache.
    assert any((full_run["dir"].parent / "cache" / "ril").glob("*/checkpoints/*"))


def test_load_policy_of_a_run(full_run):
    params, meta = common.load_policy(full_run["dir"] / "checkpoints")
    assert meta["kind"] == "hierarchical" and isinstance(params, HierarchicalParams)
    assert isinstance(params.low, PolicyParams) and meta["iteration"] == 2
    assert params.low.config == PolicyConfig()
    # The same arrays as the policy inside the full training state of the newest checkpoint.
    raw = raw_train_state(full_run["dir"] / "checkpoints" / f"{2:012d}")
    assert named_leaves_equal(params, raw["rrf"]["params"])
    # And the RIL start differs from the fine-tuned low level (the run did train).
    ril, _ = common.load_policy(Path(meta["ril_init"]) / "checkpoints")
    assert tree_leaves_equal(ril.high, params.high)  # finetune="low"
    assert not tree_leaves_equal(ril.low.net, params.low.net)


def test_existing_run_is_never_overwritten(work, full_run):
    before = snapshot(full_run["dir"])
    proc, seconds = run_cli_subprocess("experiments.rpl", work["base"] + [f"--run-dir={full_run['dir']}"])
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--resume" in lines[0] and "already has checkpoints" in lines[0], proc.stderr
    assert seconds < CLI_SECONDS
    assert snapshot(full_run["dir"]) == before


def test_resume_with_other_settings_is_refused(work, full_run, capsys):
    before = snapshot(full_run["dir"])
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        rpl.cli(work["base"] + [f"--run-dir={full_run['dir']}", "--resume", "--delta=0.5"])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "other settings" in lines[0], lines
    assert _COMPILES[0] == compiles and snapshot(full_run["dir"]) == before


def test_stop_then_resume_is_bit_for_bit(full_run, resumed_run):
    after_stop, planted = resumed_run["after_stop"], resumed_run["planted"]
    assert after_stop["result"] == {"stopped_at": 1}
    assert after_stop["steps"] == [f"{1:012d}"]
    assert [r["iteration"] for r in after_stop["rows"]] == [0, 1]
    assert planted["newest_before_resume"] == f"{1:012d}"  # the planted temporary directory was ignored
    assert "resumed" in resumed_run["stdout"] and "at iteration 1" in resumed_run["stdout"]
    assert not planted["tmp"].exists()  # cleaned up by the resumed run's checkpoint manager
    full, resumed = full_run["dir"] / "checkpoints", resumed_run["dir"] / "checkpoints"
    assert sorted(p.name for p in resumed.iterdir()) == [f"{1:012d}", f"{2:012d}"]
    # The final policy, and the whole training state (values, PRNG key, iteration), bit for bit.
    a, meta_a = common.load_policy(full)
    b, meta_b = common.load_policy(resumed)
    assert meta_a["fingerprint"] == meta_b["fingerprint"]
    assert tree_leaves_equal(a, b)
    assert tree_leaves_equal(raw_train_state(full / f"{2:012d}"), raw_train_state(resumed / f"{2:012d}"))
    # Every metrics row (training, evaluations, the final one); the torn line is gone.
    assert metric_rows(resumed_run["dir"] / "metrics.jsonl") == metric_rows(full_run["dir"] / "metrics.jsonl")
    assert len((resumed_run["dir"] / "metrics.jsonl").read_text().splitlines()) == 3
    summary = json.loads((resumed_run["dir"] / "summary.json").read_text())
    assert summary["final_eval"] == full_run["summary"]["final_eval"] and summary["video"] is None
    # The resume kept the RIL source the run started from (it trained no RIL of its own: the fixture forbids it).
    assert json.loads((resumed_run["dir"] / "config.json").read_text())["ril_init"] == resumed_run["ril_init"]


def test_c_physics_run_stops_and_resumes_bit_for_bit(work):
    # The CPU route of experiments.rpl: rollouts and evaluations in C MuJoCo, the update jitted. A run stopped
    # after one iteration (--physics c, one thread) and resumed (the default --physics auto, which is "c" on a CPU,
    # all cores) ends where the uninterrupted run (auto) ends.
    base = [a for a in work["base"] if a != "--physics=mjx"] + ["--no-video"]
    full_dir, part_dir = work["root"] / "c_full", work["root"] / "c_part"
    full, _, seconds = run_in_process(rpl.cli, base + [f"--run-dir={full_dir}"])
    print(f"C-physics run: {seconds:.0f}s")
    stopped, _, _ = run_in_process(rpl.cli, base + [f"--run-dir={part_dir}", "--stop-after=1", "--physics-threads=1",
                                                    "--physics=c"])
    assert stopped == {"stopped_at": 1}
    resumed, out, _ = run_in_process(rpl.cli, base + [f"--run-dir={part_dir}", "--resume"])
    assert "at iteration 1" in out
    assert full["physics"] == "c" and full["final_eval"] == resumed["final_eval"]
    assert tree_leaves_equal(common.load_policy(full_dir / "checkpoints")[0],
                             common.load_policy(part_dir / "checkpoints")[0])
    step = f"{2:012d}"
    assert tree_leaves_equal(raw_train_state(full_dir / "checkpoints" / step),
                             raw_train_state(part_dir / "checkpoints" / step))
    rows = metric_rows(full_dir / "metrics.jsonl")
    assert rows == metric_rows(part_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [0, 1, 2] and rows[1]["npg/kl"] > 0.0
    assert "eval/mean_success" in rows[0] and "eval/mean_success" in rows[2]
    # The fine-tuned policy moved away from the RIL initialisation.
    ril = common.load_policy(Path(full["ril_init"]) / "checkpoints")[0]
    assert not tree_leaves_equal(ril.low, common.load_policy(full_dir / "checkpoints")[0].low)


# ------------------------------------------------------------------------------------------- Table 1


def test_imitation_window_sets_the_relay_high_period(work, tmp_path, monkeypatch):
    # The W_l ablation: RIL relabelled with W_l = 15 is evaluated with H = W_l unless --high-period says otherwise.
    periods = []
    evaluate_policy = imitation.evaluate_policy

    def spy(*args):
        periods.append(args[-1])
        return evaluate_policy(*args)

    monkeypatch.setattr(imitation, "evaluate_policy", spy)
    base = ["--preset", "tiny", f"--data.dataset={work['dataset']}", f"--data.cache-dir={work['cache']}",
            f"--env.episode-length={STEPS}", "--steps=5", "--chunk-steps=5", "--no-progress", "--methods", "ril",
            "--eval-physics=c", "--data.w-low=15", "--eval-rollouts=1"]
    for extra, expected in (([], 15), (["--high-period=20"], 20)):
        out = tmp_path / str(expected)
        report, _, _ = run_in_process(imitation.cli, base + extra + [f"--out-dir={out}", f"--run-dir={out / 'r'}"])
        assert periods[-1] == expected and report["info"]["high_period"] == expected
        assert f"W_l 15, relay policies' high-level period {expected}" in (out / "table1.md").read_text()


def test_evaluate_checkpoint_in_c_mujoco(full_run, tmp_path):
    """experiments.evaluate from the RPL run's checkpoint alone (goal, data and env from its meta), in C MuJoCo:
    two start-noise levels x two seeds, repeatable, and each (level, seed) is `imitation.evaluate_policy` with
    that seed's key."""
    out = tmp_path / "ev.json"
    args = [str(full_run["dir"] / "checkpoints"), "--physics=c", "--eval-rollouts=2", "--seeds=2",
            f"--num-steps={STEPS}", "--reset-noise", "0", "0.1", "--seed=5"]
    result, stdout, _ = run_in_process(evaluate.cli, args + [f"--out={out}"])
    assert json.loads(out.read_text())["rows"] == result["rows"] and "reset noise 0.1 rad" in stdout
    assert result["goal"] == list(KR.PAPER_GOAL_A) and result["iteration"] == 2 and result["physics"] == "c"
    assert result["high_period"] == 30  # the run's (rrf.high_period in the checkpoint's config)
    assert [r["reset_noise"] for r in result["rows"]] == [0.0, 0.1]
    assert [[s["seed"] for s in r["per_seed"]] for r in result["rows"]] == [[5, 6], [5, 6]]

    def numbers(res):
        return [(s["success"], s["step_completion"]) for r in res["rows"] for s in r["per_seed"]]

    again, _, _ = run_in_process(evaluate.cli, args)
    assert numbers(again) == numbers(result)
    params, meta = common.load_policy(full_run["dir"] / "checkpoints")
    play = play_data.load_play_data(meta["config"]["data"]["dataset"])
    goals = datasets.make_goals([KR.PAPER_GOAL_A], play, "play")
    for row in result["rows"]:
        env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config(meta), episode_length=STEPS,
                                                     reset_noise=row["reset_noise"]))
        for s, got in enumerate(row["per_seed"]):
            ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), s), goals, 2, "c")
            assert got["success"] == 100.0 * float(ev["eval/mean_success"])
            assert got["step_completion"] == float(ev["eval/mean_step_completion"])
    # --high-period overrides the run's H (as a W_l-ablation checkpoint stores its own).
    h10, _, _ = run_in_process(evaluate.cli, args[:4] + ["--seeds=1", f"--num-steps={STEPS}", "--seed=5",
                                                         "--high-period=10"])
    env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config(meta), episode_length=STEPS))
    ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), 0), goals, 2, "c", 10)
    assert h10["high_period"] == 10
    assert h10["rows"][0]["per_seed"][0]["step_completion"] == float(ev["eval/mean_step_completion"])
    # --physics reference: the same policy acting in gymnasium-robotics' FrankaKitchen-v1 itself (the transfer
    # check), scored by the same judge with the same seeds.
    pytest.importorskip("gymnasium_robotics")
    ref, stdout, _ = run_in_process(evaluate.cli, args[:1] + ["--physics=reference", "--eval-rollouts=2", "--seeds=1",
                                                             f"--num-steps={STEPS}", "--seed=5"])
    assert ref["physics"] == "reference" and "reference physics" in stdout
    ev = imitation.evaluate_policy(env, params, jax.random.fold_in(jax.random.PRNGKey(5), 0), goals, 2, "reference")
    assert ref["rows"][0]["per_seed"][0]["step_completion"] == float(ev["eval/mean_step_completion"])


def test_element_gap_of_the_run_checkpoint(full_run, tmp_path):
    """benchmarks.element_gap on the RPL run's checkpoint in C MuJoCo: its success is `evaluate_c`'s with the same
    seed (world i seeded (seed, i) in both), it repeats, and --trace keeps the goal elements' states."""
    from benchmarks import element_gap

    ckpt = str(full_run["dir"] / "checkpoints")
    out = tmp_path / "gap.json"
    args = [ckpt, "--physics", "c", "--rollouts", "3", "--seed", "7", f"--num-steps={STEPS}", "--trace", "2"]
    report, stdout, _ = run_in_process(element_gap.main, args + ["--out", str(out)])
    row = report["physics"]["c"]
    assert json.loads(out.read_text())["physics"]["c"]["elements"] == row["elements"] and "c: success" in stdout
    assert list(row["elements"]) == list(KR.PAPER_GOAL_A)
    entries = sorted({i for e in KR.PAPER_GOAL_A for i in KR.ELEMENT_INDICES[e]})
    assert row["trace"]["entries"] == entries
    assert np.asarray(row["trace"]["states"]).shape == (STEPS // 10, 2, len(entries))
    params, meta = common.load_policy(ckpt)
    play = play_data.load_play_data(meta["config"]["data"]["dataset"])
    goals = datasets.make_goals([KR.PAPER_GOAL_A], play, "play")
    assert meta["goal_states"] == {",".join(KR.PAPER_GOAL_A): np.asarray(goals.state)[0].tolist()}
    env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config(meta), episode_length=STEPS,
                                                 reset_noise=0.0))
    act = evaluation._compiled_c_step(common.policy_kind(params) == "hierarchical")
    ev = c_rollout.evaluate_c(act, params, env, goals, 3, STEPS, seed=7, score=evaluation.c_scorer(env))
    assert row["success"] == pytest.approx(float(ev["eval/mean_success"]))
    again, _, _ = run_in_process(element_gap.main, args)
    assert again["physics"]["c"]["elements"] == row["elements"]


def test_evaluate_nearest_neighbour_in_c_mujoco(work):
    """`nearest` replays the demo whose end state is nearest the goal, open loop: in C MuJoCo the same numbers
    as stepping that demo's actions by hand in as many worlds (same seed, same noise), and repeatable."""
    args = ["nearest", "--goal=microwave,kettle,light,slider", f"--dataset={work['dataset']}", "--physics=c",
            "--eval-rollouts=2", "--seeds=1", f"--num-steps={STEPS}", "--reset-noise", "0.05"]
    result, stdout, _ = run_in_process(evaluate.cli, args)
    assert "nearest neighbour (demo" in stdout and result["iteration"] is None
    play = play_data.load_play_data(work["dataset"])
    relay = make_relay_data(play.states, play.actions, play.lengths, w_low=30, w_high=260)
    goals = datasets.make_goals([KR.PAPER_GOAL_A], play, "play")
    actions, demo = BL.nearest_neighbour_actions(relay, jax.tree.map(lambda x: x[0], goals))
    assert result["demo"] == int(demo)
    env = common.kitchen_env(dataclasses.replace(evaluate.run_env_config({}), episode_length=STEPS, reset_noise=0.05))
    seed = int(jax.random.randint(jax.random.fold_in(jax.random.PRNGKey(0), 0), (), 0, 2**31 - 1))
    ev = c_rollout.evaluate_c(c_rollout.replay_act, np.asarray(actions), env, goals, 2, STEPS, seed=seed,
                              score=evaluation.c_scorer(env))
    got = result["rows"][0]["per_seed"][0]
    assert got["success"] == 100.0 * float(ev["eval/mean_success"])
    assert got["step_completion"] == float(ev["eval/mean_step_completion"])
    again, _, _ = run_in_process(evaluate.cli, args)
    assert again["rows"][0]["per_seed"][0]["step_completion"] == got["step_completion"]


@pytest.mark.parametrize("args, expected", [
    (["--physics=gpu"], ("--physics", "auto", "mjx", "c")),
    (["--reset-noise", "-0.1"], ("--reset-noise", ">= 0")),
    (["--seeds=0"], ("--seeds", ">= 1")),
    (["--high-period=-1"], ("--high-period", ">= 0")),
    (["--goal=kettle,bogus"], ("bogus", "kettle")),
    (["--out=."], ("--out", "folder")),
])
def test_evaluate_bad_input_fails_fast_in_one_line(full_run, args, expected, capsys, monkeypatch):
    monkeypatch.setattr(evaluate, "main", lambda config: pytest.fail(f"{args} reached main"))
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        evaluate.cli([str(full_run["dir"] / "checkpoints")] + args)
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles


def test_imitation_table(imitation_run):
    out_dir, report = imitation_run["out_dir"], imitation_run["report"]
    table = (out_dir / "table1.md").read_text()
    for name in imitation.METHOD_NAMES.values():
        assert name in table
    for paper in imitation.PAPER_TABLE1.values():
        assert f"paper {paper['success']}" in table
        assert f"paper {paper['step_completion']} +- {paper['step_completion_std']}" in table
    on_disk = json.loads((out_dir / "table1.json").read_text())
    assert on_disk["paper"] == imitation.PAPER_TABLE1
    assert list(on_disk["ours"]) == list(imitation.METHODS)
    for method in imitation.METHODS:
        ours = on_disk["ours"][method]
        assert 0.0 <= ours["success"] <= 100.0 and 0.0 <= ours["step_completion"] <= 4.0
        assert on_disk["per_goal"][method].keys() == {"microwave,kettle,light switch,slide cabinet"}
        params, meta = common.load_policy(imitation_run["run_dir"] / method / "checkpoints")
        assert meta["method"] == method
        assert meta["kind"] == ("hierarchical" if method == "ril" else "flat")
    assert on_disk["info"]["eval_rollouts"] == 2 and on_disk["info"]["episode_length"] == STEPS
    # The CPU route: the evaluation in C MuJoCo on the host, said so in the table.
    assert on_disk["info"]["eval_physics"] == "c" and on_disk["info"]["goal_state"] == "play"
    assert "C MuJoCo" in table
    assert report["ours"].keys() == on_disk["ours"].keys()
    # A second run into the same run directory is refused; nothing is touched.
    before = snapshot(imitation_run["run_dir"])
    with pytest.raises(SystemExit) as err, contextlib.redirect_stderr(io.StringIO()) as errbuf:
        imitation.cli(imitation_run["args"])
    assert err.value.code == 2 and "--run-dir" in errbuf.getvalue()
    assert snapshot(imitation_run["run_dir"]) == before


@pytest.mark.slow
def test_kill9_then_resume_in_fresh_processes(work, full_run):
    """`python -m experiments.rpl` killed with SIGKILL after its first checkpoint, then `--resume` in a fresh
    process: the same final training state and metrics rows as the uninterrupted run. (The CI test above
    covers the same code path in process; this adds real kills and process boundaries. With conftest.py's
    persistent compilation cache the two processes load the programs full_run compiled.)"""
    run_dir = work["root"] / "killed"
    args = work["base"] + [f"--run-dir={run_dir}", "--no-video"]
    env = dict(os.environ)
    t0 = time.time()
    child = subprocess.Popen([sys.executable, "-m", "experiments.rpl", *args], cwd=REPO, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    kill9_when(child, (run_dir / "checkpoints" / f"{1:012d}").exists, timeout=600, interval=0.05)
    killed_after = time.time() - t0
    proc, seconds = run_cli_subprocess("experiments.rpl", args + ["--resume"])
    print(f"killed after {killed_after:.0f}s; resume in a fresh process {seconds:.0f}s")
    assert proc.returncode == 0, proc.stderr[-3000:]
    full, killed = full_run["dir"] / "checkpoints", run_dir / "checkpoints"
    assert tree_leaves_equal(raw_train_state(full / f"{2:012d}"), raw_train_state(killed / f"{2:012d}"))
    assert metric_rows(run_dir / "metrics.jsonl") == metric_rows(full_run["dir"] / "metrics.jsonl")


