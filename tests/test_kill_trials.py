"""benchmarks/kill_trials.py at its smallest: `python -m experiments.rpl` (2 iterations, a checkpoint after each)
killed with SIGKILL right after its first metrics row, its --resume killed once the final checkpoint is committed
(before summary.json), and a second --resume to completion: the metrics rows, summary, config, checkpoints and policy
of an uninterrupted run, no process of the runs' groups left, no temporary file left.

Four fresh processes (an uninterrupted reference, two killed runs, the completing one), each ~15 s of imports on a
2-core CPU before it computes: 190 s on the shared 2-core machine of 2026-12-23, far over a minute, so it is marked
slow (`pytest -m slow tests/test_kill_trials.py`); the full 24-trial run is results/robustness/kill_trials.json."""

from __future__ import annotations

import pytest

from benchmarks import kill_trials


@pytest.mark.slow
def test_two_kills_then_resume_end_where_an_uninterrupted_run_ends(tmp_path):
    plans = [{"event": "iteration", "k": 1, "checkpoint_every": 1, "then": {"event": "final_checkpoint"}}]
    report = kill_trials.run(0, 0, 2, tmp_path, plans=plans, log=lambda *a: None)
    (trial,) = report["trials"]
    assert [k["killed"] for k in trial["kills"]] == [True, True], trial["kills"]
    assert trial["kills"][0]["state"]["last_row"] >= 1
    assert trial["kills"][1]["state"]["checkpoints"][-1] == f"{2:012d}" and not trial["kills"][1]["state"]["summary"]
    assert trial["completion"] == "resume" and trial["completion_rc"] == 0
    assert trial["problems"] == {} and trial["ok"], trial["problems"]
    assert all(v is None for v in trial["checks"].values()), trial["checks"]
    assert report["outcome"]["failed"] == 0
    assert "| 0 | after row 1, then final_checkpoint | 1 |" in report["table"]
