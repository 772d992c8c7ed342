"""experiments.distill on the toy env: a finished rpl_all run's policies/ distilled again from the folder alone
(its fine-tuning checkpoints deleted) gives rpl_all's own student with the same settings, another student with
other settings, and one-line errors that write nothing."""

import dataclasses
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import distill, rpl_all
from experiments.common import load_policy

sys.path.insert(0, str(Path(__file__).parent))
from test_rollout import ToyKitchen  # noqa: E402
from test_rpl_all import _config  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distill")
    report = rpl_all.main(_config(tmp, iterations=2), env=ToyKitchen())
    shutil.rmtree(tmp / "run" / "checkpoints")  # only the final policies are needed
    return tmp, report


def _distill_config(tmp: Path, out: Path, **kw) -> distill.DistillRunConfig:
    stored = rpl_all.PRESETS["tiny"].distill
    fields = dict(teachers=str(tmp / "run" / "policies"), out=str(out), distill=stored, distill_rollouts=2,
                  eval_rollouts=rpl_all.PRESETS["tiny"].eval_rollouts)
    fields.update(kw)
    return distill.DistillRunConfig(**fields)


def _leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params)]


def test_same_settings_give_the_runs_own_student(run, tmp_path):
    tmp, report = run
    out = tmp_path / "same"
    again = distill.main(_distill_config(tmp, out), env=ToyKitchen())
    a, meta = load_policy(out / "student")
    b, _ = load_policy(tmp / "run" / "student")
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a), _leaves(b)))
    assert [r["goal"] for r in again["rows"]] == [r["goal"] for r in report["rows"]]
    for key in ("ril_success", "finetuned_success", "distilled_success", "distilled_step_completion"):
        assert [r[key] for r in again["rows"]] == [r[key] for r in report["rows"]]
    assert meta["goals"] == [r["goal"].split(", ") for r in report["rows"]]
    assert list(meta["goal_states"]) == [",".join(g) for g in meta["goals"]]
    text = (out / "distill.md").read_text()
    assert "| **mean** |" in text and "command:" in text and (out / "distill.json").exists()
    assert not list(tmp_path.glob(".same.partial-*"))  # the staging folder is gone


def test_other_settings_give_another_student(run, tmp_path):
    tmp, report = run
    cfg = _distill_config(tmp, tmp_path / "more",
                          distill=dataclasses.replace(rpl_all.PRESETS["tiny"].distill, steps_per_round=40,
                                                      dagger_rounds=2))
    again = distill.main(cfg, env=ToyKitchen())
    assert len(again["info"]["distill_history"]) == 3 and len(report["info"]["distill_history"]) == 2
    assert [r["finetuned_success"] for r in again["rows"]] == [r["finetuned_success"] for r in report["rows"]]
    a, _ = load_policy(tmp_path / "more" / "student")
    b, _ = load_policy(tmp / "run" / "student")
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(a), _leaves(b)))


def test_bad_input_fails_in_one_line_and_writes_nothing(run, tmp_path, capsys):
    tmp, _ = run
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("an earlier result")
    args = [str(tmp / "run" / "policies"), "--distill-rollouts=2", "--eval-rollouts=2"]
    cases = [
        (args + [f"--out={full}"], "exists and is not empty"),
        ([str(tmp_path / "nowhere"), f"--out={tmp_path / 'a'}"], "does not exist"),
        ([str(tmp / "run"), f"--out={tmp_path / 'b'}"], "policy checkpoint folder"),  # the run, not its policies/
        (args + [f"--out={tmp_path / 'c'}", "--distill-rollouts=0"], "--distill-rollouts must be >= 1"),
        (args + [f"--out={tmp_path / 'd'}", "--distill.capacity=10"], "--distill.capacity (10) must hold"),
    ]
    for argv, needle in cases:
        with pytest.raises(SystemExit) as err:
            distill.cli(argv)
        assert err.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (argv, lines)
    assert (full / "keep.txt").read_text() == "an earlier result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]


def test_another_seed_keeps_the_teachers_imitation(run, tmp_path):
    # --seed draws other rollouts, minibatches and evaluation worlds; the student still starts from the RIL policy
    # the teachers were fine-tuned from: no second RIL is trained into the cache, the stored seed is the run's.
    tmp, report = run
    before = sorted(p.name for p in (tmp / "cache" / "ril").iterdir())
    again = distill.main(_distill_config(tmp, tmp_path / "seed5", seed=5), env=ToyKitchen())
    assert sorted(p.name for p in (tmp / "cache" / "ril").iterdir()) == before and len(before) == 1
    assert again["info"]["seed"] == 5
    _, meta = load_policy(tmp_path / "seed5" / "student")
    assert meta["config"]["seed"] == rpl_all.PRESETS["tiny"].seed


def test_goal_conditioned_student_saves_loads_and_evaluates(run, tmp_path):
    # --distill.goal-input: the student's low level also sees the goal; its checkpoint rebuilds that shape and
    # experiments.evaluate steps it in C MuJoCo (c_rollout's relay rule feeds the goal to the low level too).
    from experiments import evaluate

    tmp, _ = run
    cfg = _distill_config(tmp, tmp_path / "goal",
                          distill=dataclasses.replace(rpl_all.PRESETS["tiny"].distill, goal_input=True))
    report = distill.main(cfg, env=ToyKitchen())
    assert len(report["rows"]) == 2
    params, meta = load_policy(tmp_path / "goal" / "student")
    assert meta["policy_config"]["low_sees_goal"] is True
    s, g = params.low.config.obs_dim, params.low.config.goal_dim
    assert params.low.net["hidden_0"]["kernel"].shape[0] == s + 2 * g
    assert params.high.net["hidden_0"]["kernel"].shape[0] == s + g
    out = evaluate.cli([str(tmp_path / "goal" / "student"), "--physics=c", "--eval-rollouts=2", "--seeds=1",
                        "--num-steps=12"])
    assert len(out["rows"][0]["per_seed"][0]["per_goal_success"]) == 2
