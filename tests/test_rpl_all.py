"""experiments.rpl_all end to end on the toy env (RIL -> goal-batched RRF -> distillation -> table), kill/resume
bit-for-bit, and one-line errors before any compile. The MJX kitchen path of the same code is the KitchenEnv that
`main` builds when no env is given (covered by test_env, test_experiments and the GPU runs)."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import datasets, rpl_all

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import write_random_walk_play  # noqa: E402
from test_rollout import ToyKitchen  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _dataset(path: Path) -> Path:
    """12 synthetic 40-step demos (random walks near the initial pose) in the play-data format."""
    return write_random_walk_play(path, num=12, horizon=40, step=0.02)


def _config(tmp: Path, **kw) -> rpl_all.RPLAllConfig:
    base = rpl_all.PRESETS["tiny"]
    fields = dict(run_dir=str(tmp / "run"), out_dir=str(tmp / "results"), progress=False, iterations=4,
                  iters_per_chunk=2, checkpoint_every=2, ril_steps=20, ril_chunk_steps=10,
                  data=datasets.DataConfig(dataset=str(_dataset(tmp / "play.npz")), cache_dir=str(tmp / "cache"),
                                          w_low=10, w_high=30),
                  rrf=rpl_all.RRFConfig(num_rollouts=2, num_steps=12, high_period=4, demo_batch_size=8,
                                        variant="dapg"))
    fields.update(kw)
    import dataclasses

    return dataclasses.replace(base, **fields)


def _assert_same_student(a: Path, b: Path) -> None:
    """The distilled policies of the runs under `a` and `b` are equal, bit for bit."""
    import jax

    from experiments.common import load_policy

    sa, _ = load_policy(a / "run" / "student")
    sb, _ = load_policy(b / "run" / "student")
    for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    env = ToyKitchen()
    full_dir = tmp_path_factory.mktemp("full")
    full = rpl_all.main(_config(full_dir), env=env)
    part_dir = tmp_path_factory.mktemp("part")
    stopped = rpl_all.main(_config(part_dir, stop_after=2), env=env)
    resumed = rpl_all.main(_config(part_dir, resume=True), env=env)
    return full_dir, full, part_dir, stopped, resumed


def test_pipeline_writes_table_and_student(runs):
    full_dir, full, *_ = runs
    assert len(full["rows"]) == 2
    for row in full["rows"]:
        for k in ("ril_success", "finetuned_success", "distilled_success"):
            assert 0.0 <= row[k] <= 1.0
    text = (full_dir / "results" / "all_goals.md").read_text()
    assert "| **mean** |" in text and "command:" in text
    # FrankaKitchen-v1's own count beside it (the toy env reports its elements as the kitchen does).
    assert "Success as FrankaKitchen-v1 counts it" in text
    for row in full["rows"]:
        for stage in ("ril", "finetuned", "distilled"):
            assert row[f"{stage}_success_tasks"] >= row[f"{stage}_success"]
    history = full["info"]["distill_history"]
    assert len(history) == 2  # teacher round + 1 DAgger round
    # Distillation did something: the DAgger round's loss is far below the first round's (2.93 -> 0.28 on this
    # toy), and the student is not the RIL policy it started from (the one entry of the run's RIL cache).
    assert history[1]["distill/loss"] < 0.5 * history[0]["distill/loss"]
    from experiments.common import load_policy

    student, meta = load_policy(full_dir / "run" / "student")
    assert meta["kind"] == "hierarchical" and len(meta["goals"]) == 2
    (ril_dir,) = (full_dir / "cache" / "ril").glob("*/checkpoints")
    ril, _ = load_policy(ril_dir)
    import jax

    assert any(not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(student), jax.tree.leaves(ril)))
    # The scoring did something: some rollout completed a step of its goal (0.5 and 1.0 of the second goal here).
    assert max(max(r["finetuned_step_completion"], r["distilled_step_completion"]) for r in full["rows"]) > 0
    lines = (full_dir / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4


def test_kill_and_resume_is_bit_identical(runs):
    full_dir, full, part_dir, stopped, resumed = runs
    assert stopped == {"stopped_at": 2}
    a = (full_dir / "run" / "metrics.jsonl").read_text()
    b = (part_dir / "run" / "metrics.jsonl").read_text()
    assert a == b
    assert [r["finetuned_success"] for r in full["rows"]] == [r["finetuned_success"] for r in resumed["rows"]]
    # The run in two pieces reports both pieces' wall time; the uninterrupted one, its one invocation.
    pieces = [json.loads(x) for x in (part_dir / "run" / "pieces.jsonl").read_text().splitlines()]
    assert [(p["from_iteration"], p["to_iteration"]) for p in pieces] == [(0, 2), (2, 4)]
    assert resumed["info"]["pieces"] == 2 and full["info"]["pieces"] == 1
    assert resumed["info"]["pipeline_seconds"] >= pieces[0]["seconds"] + resumed["info"]["seconds"] - 1e-6
    assert "over 2 invocations" in (part_dir / "results" / "all_goals.md").read_text()
    assert len((full_dir / "run" / "pieces.jsonl").read_text().splitlines()) == 1
    _assert_same_student(full_dir, part_dir)


def test_resume_takes_the_ril_from_the_run_not_the_cache(runs, tmp_path, capsys):
    """A run carried to a machine without its RIL cache (a GPU machine starts bare) resumes from the RIL its
    checkpoint stores: nothing is trained again, and the student (distilled from that RIL) is the uninterrupted
    run's, bit for bit. The resume also spaces its checkpoints otherwise (paper_pipeline.sh's pieces checkpoint
    every chunk), which changes nothing either."""
    full_dir, *_ = runs
    env = ToyKitchen()
    rpl_all.main(_config(tmp_path, stop_after=2), env=env)
    shutil.rmtree(tmp_path / "cache" / "ril")
    capsys.readouterr()
    rpl_all.main(_config(tmp_path, resume=True, checkpoint_every=4), env=env)
    out = capsys.readouterr().out
    assert "RIL initialisation from the run's checkpoint" in out and "RIL trained" not in out
    assert not any((tmp_path / "cache" / "ril").glob("*"))
    _assert_same_student(full_dir, tmp_path)


def test_a_time_limited_piece_stops_at_a_chunk_end_checkpointed(runs, tmp_path, capsys):
    """--stop-after-seconds (paper_pipeline.sh's pieces): with a limit the first chunk already uses up, the run
    stops after it with a checkpoint there, though --checkpoint-every would not write one, records its piece and
    says why; the resume, in chunks of one iteration (the pipeline's cut), finishes the run with the uninterrupted
    run's student, bit for bit."""
    full_dir, *_ = runs
    env = ToyKitchen()
    capsys.readouterr()
    stopped = rpl_all.main(_config(tmp_path, stop_after_seconds=1e-3, checkpoint_every=4), env=env)
    out = capsys.readouterr().out
    assert stopped == {"stopped_at": 2}
    assert "stopped after iteration 2 (--stop-after-seconds 0.001: one more chunk would end past it" in out
    assert sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()) == [2]
    pieces = [json.loads(line) for line in (tmp_path / "run" / "pieces.jsonl").read_text().splitlines()]
    assert [(p["from_iteration"], p["to_iteration"]) for p in pieces] == [(0, 2)]
    report = rpl_all.main(_config(tmp_path, resume=True, stop_after_seconds=1e6, checkpoint_every=4,
                                  iters_per_chunk=1), env=env)
    assert report["info"]["pieces"] == 2
    _assert_same_student(full_dir, tmp_path)


def test_a_piece_short_of_the_final_stage_stops_after_the_last_iteration(runs, tmp_path, capsys):
    """--final-stage-seconds (paper_pipeline.sh's FINAL_STAGE): a piece that finishes the fine-tuning with less than
    that left of its --stop-after-seconds stops there, the last iteration checkpointed, no policy or report written;
    the next piece, which only distils, goes on under the same limit and ends with the uninterrupted run's student,
    bit for bit."""
    full_dir, *_ = runs
    env = ToyKitchen()
    capsys.readouterr()
    limited = dict(stop_after_seconds=1e6, final_stage_seconds=2e6)
    stopped = rpl_all.main(_config(tmp_path, **limited), env=env)
    out = capsys.readouterr().out
    assert stopped == {"stopped_at": 4}
    assert "fine-tuning done at iteration 4, checkpointed; stopped before the distillation" in out
    assert 4 in [int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()]
    assert not (tmp_path / "run" / "student").exists() and not (tmp_path / "run" / "all_goals.json").exists()
    report = rpl_all.main(_config(tmp_path, resume=True, **limited), env=env)
    assert report["info"]["pieces"] == 2
    _assert_same_student(full_dir, tmp_path)


_KILLED = """
import os, sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from experiments import rpl_all
from test_rpl_all import ToyKitchen, _config

record = rpl_all.Pieces.record
def record_then_die(self, done, final=False):  # SIGKILL's effect: no Python runs after the checkpoint of 2
    record(self, done, final)
    if done["iteration"] == 2 and not final:
        os._exit(137)
rpl_all.Pieces.record = record_then_die
rpl_all.main(_config(Path({tmp!r})), env=ToyKitchen())
"""


def test_a_killed_piece_still_counts_up_to_its_last_checkpoint(tmp_path):
    """A piece killed outright (SIGKILL at the budget, a machine taken back) leaves its pieces.jsonl row as of its
    last checkpoint, open; the resume keeps that row, closes its own, and reports both pieces' time."""
    script = _KILLED.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 137, proc.stderr[-3000:]
    path = tmp_path / "run" / "pieces.jsonl"
    killed = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(killed) == 1 and killed[0]["open"] is True
    assert (killed[0]["from_iteration"], killed[0]["to_iteration"]) == (0, 2)
    assert killed[0]["seconds"] > 0
    report = rpl_all.main(_config(tmp_path, resume=True), env=ToyKitchen())
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert rows[0] == killed[0] and "open" not in rows[1]
    assert (rows[1]["from_iteration"], rows[1]["to_iteration"]) == (2, 4)
    assert report["info"]["pieces"] == 2
    assert report["info"]["pipeline_seconds"] >= killed[0]["seconds"] + report["info"]["seconds"] - 1e-6


def test_existing_run_is_not_overwritten(runs):
    full_dir, *_ = runs
    cfg = _config(full_dir)
    before = sorted(p.name for p in (full_dir / "run" / "checkpoints").iterdir())
    with pytest.raises(ValueError, match="--resume"):
        rpl_all.validate(cfg)
    assert sorted(p.name for p in (full_dir / "run" / "checkpoints").iterdir()) == before


def test_finished_run_is_distilled_again_from_its_teachers(runs, tmp_path):
    # A copy of a finished run resumed with other distillation settings redoes only the distillation and the
    # evaluations: the same teachers and fine-tuned scores, no new iteration, a new student; the original untouched.
    full_dir, full, *_ = runs
    copy = tmp_path / "copy"
    shutil.copytree(full_dir, copy)
    before = (full_dir / "run" / "student").stat().st_mtime_ns
    # Another run directory (and cache) is the same run: only the play file's path is kept, as the run names it.
    cfg = _config(copy, resume=True, run_dir=str(copy / "run"), out_dir=str(copy / "results"),
                  data=dataclasses.replace(_config(full_dir).data, cache_dir=str(copy / "cache")),
                  distill=rpl_all.DistillConfig(batch_size=64, capacity=4096, dagger_rounds=2, steps_per_round=40))
    again = rpl_all.main(cfg, env=ToyKitchen())
    assert len(again["info"]["distill_history"]) == 3 and len(full["info"]["distill_history"]) == 2
    assert [r["finetuned_success"] for r in again["rows"]] == [r["finetuned_success"] for r in full["rows"]]
    assert (copy / "run" / "metrics.jsonl").read_text() == (full_dir / "run" / "metrics.jsonl").read_text()
    pieces = [json.loads(x) for x in (copy / "run" / "pieces.jsonl").read_text().splitlines()]
    assert (pieces[-1]["from_iteration"], pieces[-1]["to_iteration"], pieces[-1]["stage"]) == (4, 4, "evaluation")
    from experiments.common import load_policy

    a, _ = load_policy(full_dir / "run" / "student")
    b, _ = load_policy(copy / "run" / "student")
    import jax

    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert (full_dir / "run" / "student").stat().st_mtime_ns == before
    # Fine-tuning settings still may not change on resume.
    with pytest.raises(ValueError, match="other settings"):
        rpl_all.validate(dataclasses.replace(cfg, seed=5))


def test_run_with_the_older_fingerprint_still_resumes(tmp_path, monkeypatch):
    # Runs started before run_dir, the cache and the distillation's settings were volatile carry the older hash in
    # their checkpoints' meta: the same settings resume them, other distillation settings are a change of settings.
    cfg = _config(tmp_path, stop_after=2)
    current = rpl_all.fingerprint
    assert current(cfg, legacy=True) != current(cfg)
    monkeypatch.setattr(rpl_all, "fingerprint", lambda c, legacy=False: current(c, legacy=True))
    assert rpl_all.main(cfg, env=ToyKitchen()) == {"stopped_at": 2}
    monkeypatch.undo()
    resumed = dataclasses.replace(cfg, resume=True, stop_after=0)
    rpl_all.validate(resumed)
    # The settings it stored decide: moved to another run_dir and distilled otherwise it still resumes...
    shutil.copytree(tmp_path / "run", tmp_path / "moved")
    moved = dataclasses.replace(resumed, run_dir=str(tmp_path / "moved"),
                                distill=dataclasses.replace(cfg.distill, steps_per_round=7))
    rpl_all.validate(moved)
    assert rpl_all.main(moved, env=ToyKitchen())["info"]["pieces"] == 2
    # ...and a fine-tuning setting changed does not.
    with pytest.raises(ValueError, match="other settings"):
        rpl_all.validate(dataclasses.replace(resumed, seed=3))


@pytest.mark.parametrize("flag,needle", [("--goals=kettle,lamp", "valid"), ("--variant=ppo", "dapg"),
                                         ("--preset=huge", "tiny, paper"), ("--iterations=3", "multiple"),
                                         ("--stop-after-seconds=-5", "--stop-after-seconds must be >= 0"),
                                         ("--final-stage-seconds=-1", "--final-stage-seconds must be >= 0"),
                                         ("--final-stage-seconds=300", "needs --stop-after-seconds")])
def test_bad_flags_fail_in_one_line(flag, needle, tmp_path, capsys, monkeypatch):
    # In process with main replaced (no flag may reach it), and the first case also as the real command line.
    args = [flag, "--run-dir", str(tmp_path / "r")] + (["--iters-per-chunk=2"] if flag.startswith("--iter") else [])
    monkeypatch.setattr(rpl_all, "main", lambda config: pytest.fail(f"{flag} reached main"))
    with pytest.raises(SystemExit) as err:
        rpl_all.cli(args)
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], lines
    assert not (tmp_path / "r").exists()
    if flag.startswith("--goals"):
        proc = subprocess.run([sys.executable, "-m", "experiments.rpl_all", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr[-2000:]
        err = [ln for ln in proc.stderr.strip().splitlines() if "warp" not in ln.lower()]
        assert len(err) == 1 and err[0].startswith("error:") and needle in err[0], proc.stderr
        assert not (tmp_path / "r").exists()


def test_final_policies_evaluate_alone(runs, tmp_path):
    """Each goal's fine-tuned policy (policies/<goal>/) and the distilled one (student/) are plain policy
    checkpoints that experiments.evaluate loads alone: the fine-tuned one on its goal, the student on all goals."""
    from experiments import common, evaluate
    from rpl_jax import kitchen_rules as KR

    full_dir, full, *_ = runs
    names = [KR.parse_goal(r["goal"]) for r in full["rows"]]
    folders = sorted(p.name for p in (full_dir / "run" / "policies").iterdir())
    assert folders == sorted(KR.goal_slug(g) for g in names)
    args = ["--physics=c", "--eval-rollouts=2", "--seeds=1", "--num-steps=12"]
    one = evaluate.cli([str(full_dir / "run" / "policies" / KR.goal_slug(names[1]))] + args)
    assert one["goals"] == [list(names[1])] and one["iteration"] == 4
    assert len(one["rows"][0]["per_goal_success_mean"]) == 1
    both = evaluate.cli([str(full_dir / "run" / "student")] + args + [f"--out={tmp_path / 'student.json'}"])
    assert both["goals"] == [list(g) for g in names] and len(both["rows"][0]["per_seed"][0]["per_goal_success"]) == 2
    # A stage run again (a resume after it) replaces its policy checkpoint instead of failing on the step.
    params, meta = common.load_policy(full_dir / "run" / "student")
    again = tmp_path / "again"
    common.save_policy(again, 4, params, meta)
    common.save_policy(again, 4, params, {**meta, "note": "second"})
    assert common.load_policy(again)[1]["note"] == "second"


def test_a_checkpoints_goal_policies_are_the_runs_own(runs, tmp_path, capsys):
    """experiments.goal_policies writes each goal's policy of a checkpoint as a plain policy checkpoint: at the
    last iteration they are the run's final policies/<goal>/ (arrays, goal, goal state), at an earlier one another
    policy; experiments.evaluate loads them alone. Bad input is one line that writes nothing."""
    import jax

    from experiments import common, evaluate, goal_policies
    from rpl_jax import kitchen_rules as KR
    from synthetic import one_error_line

    full_dir, full, *_ = runs
    run = full_dir / "run"
    names = [KR.parse_goal(r["goal"]) for r in full["rows"]]
    shutil.rmtree(run / "checkpoint_policies", ignore_errors=True)
    capsys.readouterr()
    newest = goal_policies.cli([str(run)])
    assert newest == run / "checkpoint_policies" / "000004"
    assert "iteration 4" in capsys.readouterr().out
    assert sorted(p.name for p in newest.iterdir()) == sorted(KR.goal_slug(g) for g in names)
    for g in names:
        got, meta = common.load_policy(newest / KR.goal_slug(g))
        final, final_meta = common.load_policy(run / "policies" / KR.goal_slug(g))
        assert all(np.array_equal(np.asarray(a), np.asarray(b))
                   for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(final)))
        assert meta["goal"] == final_meta["goal"] == list(g) and meta["goal_states"] == final_meta["goal_states"]
        assert meta["iteration"] == 4 and meta["variant"] == "dapg" and meta["config"] == final_meta["config"]
    earlier = goal_policies.cli([str(run), "--iteration=2", f"--out={tmp_path / 'at2'}"])
    at2, meta2 = common.load_policy(earlier / KR.goal_slug(names[0]))
    final, _ = common.load_policy(run / "policies" / KR.goal_slug(names[0]))
    assert meta2["iteration"] == 2 and not all(np.array_equal(np.asarray(a), np.asarray(b))
                                               for a, b in zip(jax.tree.leaves(at2), jax.tree.leaves(final)))
    named = goal_policies.cli([str(run / "checkpoints" / f"{2:012d}"), f"--out={tmp_path / 'named'}"])
    assert common.load_policy(named / KR.goal_slug(names[0]))[1]["iteration"] == 2
    # transfer lists only the folders that hold checkpoints (an earlier check's transfer/ is none of them).
    from experiments import transfer

    (earlier / "transfer").mkdir()
    listed = transfer.policies(transfer.TransferConfig(str(earlier), student=False, out_dir=str(tmp_path / "t")))
    assert [name for name, _ in listed] == sorted(KR.goal_slug(g) for g in names)
    one = evaluate.cli([str(earlier / KR.goal_slug(names[1])), "--physics=c", "--eval-rollouts=2", "--seeds=1",
                        "--num-steps=12", f"--out={tmp_path / 'one.json'}"])
    assert one["goals"] == [list(names[1])] and one["iteration"] == 2
    # One line each, nothing written: the folder exists, no such checkpoint, not a goal-batched run, no run.
    before = sorted(p.name for p in (run / "checkpoint_policies").iterdir())
    bad = [([str(run)], "exists"), ([str(run), "--iteration=3"], "has no such checkpoint; it has 2, 4"),
           ([str(run / "student")], "'hierarchical' checkpoint, not an experiments.rpl_all run's"),
           ([str(tmp_path / "nothing")], "no checkpoints/ folder"), ([str(run), "--iteration=-1"], ">= 0")]
    for args, needle in bad:
        with pytest.raises(SystemExit) as err:
            goal_policies.cli(args)
        one_error_line(err, capsys, needle)
    assert sorted(p.name for p in (run / "checkpoint_policies").iterdir()) == before
    assert not (tmp_path / "nothing").exists()


def test_final_policies_store_their_goal_states(runs, tmp_path, capsys):
    """Every final policy stores the goal states it trained toward, and evaluation uses them; a policy without
    them whose play data the machine rebuilds otherwise (another data_version) is a one-line error that writes
    nothing, unless --allow-other-data."""
    from experiments import common, datasets, evaluate
    from rpl_jax import kitchen_rules as KR

    full_dir, full, *_ = runs
    names = [KR.parse_goal(r["goal"]) for r in full["rows"]]
    _, meta = common.load_policy(full_dir / "run" / "student")
    data = common.from_jsonable(datasets.DataConfig, meta["config"]["data"])
    play, _ = datasets.load_or_generate_play_data(data.dataset or None, data.num_demos, data.data_seed,
                                                 data.cache_dir, physics=data.physics, scene=data.scene)
    made = np.asarray(datasets.make_goals(names, play, data.goal_state).state)
    assert list(meta["goal_states"]) == [",".join(g) for g in names]
    np.testing.assert_array_equal(np.asarray(list(meta["goal_states"].values()), np.float32), made)
    params, one = common.load_policy(full_dir / "run" / "policies" / KR.goal_slug(names[1]))
    assert list(one["goal_states"]) == [",".join(names[1])]
    # The stored states are what the policy is evaluated toward, even where the play data now differ.
    shifted = {",".join(names[1]): (made[1] + 0.25).tolist()}
    goals, source = datasets.policy_goals({**one, "goal_states": shifted, "data_version": "other"}, [names[1]], data)
    np.testing.assert_allclose(np.asarray(goals.state)[0], made[1] + 0.25, rtol=0, atol=1e-6)
    assert source == "the checkpoint's goal states"
    assert np.asarray(goals.elements)[0].sum() == len(names[1])
    # Without stored states: the play data must be the policy's.
    bare = {k: v for k, v in one.items() if k != "goal_states"}
    common.save_policy(tmp_path / "bare", 4, params, {**bare, "data_version": "scripted-v2-seed0-n9-0123456789"})
    args = [str(tmp_path / "bare"), "--physics=c", "--eval-rollouts=2", "--seeds=1", "--num-steps=12",
            f"--out={tmp_path / 'bare.json'}"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        evaluate.cli(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1, err
    assert "is not the policy's (scripted-v2-seed0-n9-0123456789)" in err[0] and "--allow-other-data" in err[0]
    assert not (tmp_path / "bare.json").exists()
    allowed = evaluate.cli(args + ["--allow-other-data"])
    stored = evaluate.cli([str(full_dir / "run" / "policies" / KR.goal_slug(names[1]))] + args[1:-1])
    assert allowed["rows"][0]["per_seed"][0]["step_completion"] == stored["rows"][0]["per_seed"][0]["step_completion"]


def test_transfer_check_of_every_final_policy(runs, tmp_path, capsys):
    """experiments.transfer evaluates each fine-tuned policy and the student in two physics (C MuJoCo on the run's
    model, FrankaKitchen-v1 itself), one file per pair, and tables them; run again it keeps what it wrote, and a
    file of other settings or a bad flag is a one-line error that writes nothing."""
    from experiments import transfer

    full_dir, full, *_ = runs
    run, out = full_dir / "run", tmp_path / "transfer"
    args = [str(run), "--physics", "c", "reference", "--eval-rollouts=2", "--seeds=1", "--num-steps=12",
            "--reset-noise", "0", "0.1", f"--out-dir={out}"]
    summary = transfer.cli(args)
    files = sorted(p.name for p in out.iterdir())
    names = sorted(p.name for p in (run / "policies").iterdir()) + ["student"]
    assert files == sorted([f"{n}.{p}.json" for n in names for p in ("c", "reference")]
                           + ["transfer.json", "transfer.md"])
    assert len(summary["rows"]) == 2 * 2 * 2  # (fine-tuned, distilled) x 2 goals x 2 starts
    assert {(m["policy"], m["reset_noise"]) for m in summary["means"]} == {
        (k, n) for k in ("fine-tuned", "distilled") for n in (0.0, 0.1)}
    for r in summary["rows"]:
        assert set(r["success"]) == {"c", "reference"} and all(0 <= v <= 100 for v in r["success"].values())
        assert r["ratio"] is None or r["ratio"] == r["success"]["reference"] / r["success"]["c"]
        # FrankaKitchen-v1's own count (each task once reached) is never below the success at the end.
        assert r["tasks"] >= r["success"]["reference"]
    text = (out / "transfer.md").read_text()
    assert "| fine-tuned | fixed |" in text and "| distilled | 0.1 rad |" in text
    assert "reference, FrankaKitchen-v1's count" in text
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.*.json")}
    capsys.readouterr()
    again = transfer.cli(args)
    assert again["rows"] == summary["rows"] and "evaluated before, kept" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.*.json")} == stamps

    bad_cases = [
        (args[:-1] + ["--eval-rollouts=3", f"--out-dir={out}"], "was evaluated with other settings"),
        ([str(run), "--physics", "c", "warp", f"--out-dir={tmp_path / 'n1'}"], "--physics must be two or more of"),
        ([str(run), "--physics", "c", f"--out-dir={tmp_path / 'n2'}"], "needs two or more different choices"),
        ([str(tmp_path), f"--out-dir={tmp_path / 'n3'}"], "not a finished experiments.rpl_all run"),
    ]
    for bad, needle in bad_cases:
        with pytest.raises(SystemExit) as exc:
            transfer.cli(bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and needle in err[0], err
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.*.json")} == stamps
    assert not any((tmp_path / n).exists() for n in ("n1", "n2", "n3"))

    # A folder of per-goal checkpoints alone (experiments.compare's <tag>.policies/<method>/seed<S>/ layout): the
    # fine-tuned rows only, the same numbers for the same policies.
    seed_dir = tmp_path / "compare_x.policies" / "method" / "seed0"
    shutil.copytree(run / "policies", seed_dir)
    alone = transfer.cli([str(seed_dir), "--no-student"] + args[1:-1] + [f"--out-dir={tmp_path / 'alone'}"])
    assert [r for r in alone["rows"]] == [r for r in summary["rows"] if r["policy"] == "fine-tuned"]
    # its default out-dir, <folder>/transfer/, is not taken for a goal's policy when run again
    for _ in range(2):
        default = transfer.cli([str(seed_dir), "--no-student"] + args[1:-1])
        assert default["rows"] == alone["rows"]
    with pytest.raises(SystemExit):
        transfer.cli([str(seed_dir)] + args[1:-1] + [f"--out-dir={tmp_path / 'n4'}"])
    assert "has no student/" in capsys.readouterr().err and not (tmp_path / "n4").exists()


def test_transfer_table_ratios(tmp_path):
    """transfer.summarise on made-up evaluations: per-goal ratio last / first physics, None where the first is 0,
    means over the goals and the count of goals at >= 0.9x."""
    from experiments import transfer

    run = tmp_path / "run"
    for g in ("a", "b"):
        (run / "policies" / g / f"{1:012d}").mkdir(parents=True)  # a folder with a checkpoint step: a policy
    (run / "student").mkdir()
    config = transfer.TransferConfig(run_dir=str(run), physics=("c", "reference"), reset_noise=(0.0, 0.1))

    def result(goals, per_noise):  # per_noise: [noise level][goal] success %
        return {"goals": goals, "rows": [{"per_goal_success_mean": row} for row in per_noise]}

    results = {("a", "c"): result([["kettle"]], [[80.0], [40.0]]),
               ("a", "reference"): result([["kettle"]], [[76.0], [20.0]]),
               ("b", "c"): result([["microwave"]], [[0.0], [10.0]]),
               ("b", "reference"): result([["microwave"]], [[5.0], [10.0]]),
               ("student", "c"): result([["kettle"], ["microwave"]], [[50.0, 50.0], [20.0, 0.0]]),
               ("student", "reference"): result([["kettle"], ["microwave"]], [[50.0, 40.0], [10.0, 0.0]])}
    s = transfer.summarise(config, results)
    by = {(r["policy"], tuple(r["goal"]), r["reset_noise"]): r["ratio"] for r in s["rows"]}
    assert by[("fine-tuned", ("kettle",), 0.0)] == 0.95 and by[("fine-tuned", ("kettle",), 0.1)] == 0.5
    assert by[("fine-tuned", ("microwave",), 0.0)] is None and by[("fine-tuned", ("microwave",), 0.1)] == 1.0
    assert by[("distilled", ("microwave",), 0.0)] == 0.8 and by[("distilled", ("microwave",), 0.1)] is None
    means = {(m["policy"], m["reset_noise"]): m for m in s["means"]}
    assert means[("fine-tuned", 0.0)]["success"] == {"c": 40.0, "reference": 40.5}
    assert means[("fine-tuned", 0.0)]["goals_at_target"] == 1 and means[("fine-tuned", 0.1)]["goals_at_target"] == 1
    assert means[("distilled", 0.0)]["ratio"] == 0.9 and means[("distilled", 0.0)]["goals_at_target"] == 1
    assert "| distilled | fixed | 50 % | 45 % | 0.90 | 1 of 2 |" in transfer.markdown(s)


def test_resume_refuses_other_play_data_under_the_same_name(tmp_path):
    """A run resumed on other demos under the file name it trained on (its play data made again on another
    processor) is refused before anything trains or is written: a resume rebuilds DAPG's demos and the goal states
    from the data, and the run's settings name only the file."""
    env = ToyKitchen()
    cfg = _config(tmp_path, stop_after=2)
    rpl_all.main(cfg, env=env)
    run = tmp_path / "run"
    def files():  # the run's files but its lock (each invocation takes it)
        return {p.name: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file() and p.name != "run.lock"}

    before = files()
    write_random_walk_play(tmp_path / "play.npz", num=12, horizon=40, step=0.03)  # other demos, the same name
    with pytest.raises(datasets.PlayDataMismatch, match=r"trained on play data .* not .*: resume it with the file"):
        rpl_all.main(dataclasses.replace(cfg, resume=True, stop_after=0), env=env)
    assert files() == before
