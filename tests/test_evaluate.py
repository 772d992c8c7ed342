"""experiments.evaluate's command line errors that need no run (a `nearest` without a goal, a path that is no
checkpoint). Its evaluations of a run's checkpoint, and its flag checks against one, are tests/test_experiments.py's
(they take that module's run)."""

from __future__ import annotations

import pytest

from experiments import evaluate

from synthetic import one_error_line  # noqa: E402


def test_evaluate_nearest_needs_a_goal_one_line(capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.cli(["nearest"])
    one_error_line(err, capsys, "--goal")


def test_evaluate_missing_checkpoint_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.cli([str(tmp_path / "nothing")])
    one_error_line(err, capsys, "neither a checkpoint")
