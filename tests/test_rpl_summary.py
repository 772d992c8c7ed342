"""The end of `python -m experiments.rpl`: a few summary lines (what the run reached, what to expect at its size, the
command of the paper's size), printed and kept in summary.json; and the CLI's default preset (`cpu`, the README's
main job) against `RPLConfig()` (`tiny`, the tests' size).

Cost: one tiny experiments.rpl run in C MuJoCo (the tiny_rpl_work flags, 40-step episodes, 2 iterations, an
evaluation at each); the rest builds configs only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import pytest
from synthetic import tiny_rpl_work

from experiments import rpl

STEPS = 40


def test_cli_default_is_the_cpu_preset_and_tiny_is_the_dataclass_default(monkeypatch, tmp_path):
    got = []
    monkeypatch.setattr(rpl, "main", got.append)
    run_dir = f"--run-dir={tmp_path / 'run'}"
    rpl.cli([run_dir])
    rpl.cli(["--preset=tiny", run_dir])
    assert got == [dataclasses.replace(rpl.PRESETS[p], run_dir=str(tmp_path / "run")) for p in ("cpu", "tiny")]
    assert rpl.PRESETS["tiny"] == rpl.RPLConfig() and rpl.CLI_PRESET == "cpu"
    assert rpl.preset_of(rpl.PRESETS["cpu"]) == "cpu" and rpl.preset_of(rpl.PRESETS["paper"]) == "paper"
    assert rpl.preset_of(dataclasses.replace(rpl.PRESETS["cpu"], iterations=25)) is None


def rows(*evals: tuple[int, float, float]) -> list[dict]:
    return [{"iteration": i, "rrf/success": 0.0, "eval/mean_success": s, "eval/mean_step_completion": c}
            for i, s, c in evals]


def test_summary_lines_per_preset():
    cpu = rpl.summary_lines(rpl.PRESETS["cpu"], rows((0, 0.1, 2.5), (5, 0.3, 3.0), (10, 0.4, 3.1), (15, 0.45, 3.2),
                                                     (20, 0.5, 3.25)), 480.0)
    assert cpu[0] == ("summary: dapg-RPL on microwave, kettle, light switch, slide cabinet, 20 iterations of 48 "
                      "rollouts x 280 steps (preset cpu's size), 8.0 min")
    assert "RIL 10 % -> 50 % after 20 iterations; step completion 2.50 -> 3.25 of 4" in cpu[1]
    assert "at iterations 0/5/10/15/20: 10, 30, 40, 45, 50 %" in cpu[1]
    assert cpu[2] == f"  expect at this size: {rpl.EXPECTED['cpu']}"
    assert "python -m experiments.rpl --goal='microwave,kettle,light switch,slide cabinet' --preset paper" in cpu[3]
    assert len(cpu) == 4

    other = rpl.summary_lines(dataclasses.replace(rpl.PRESETS["cpu"], goal="kettle,light"), rows((0, 0.0, 1.0)), 60)
    assert "(measured with dapg on microwave, kettle, light switch, slide cabinet)" in other[2]
    assert "--goal=kettle,light --preset paper" in other[3]
    assert "0 % success is expected" in rpl.summary_lines(rpl.PRESETS["tiny"], rows((2, 0.0, 0.5)), 30)[2]
    paper = rpl.summary_lines(rpl.PRESETS["paper"], [], 3600)
    assert len(paper) == 2 and "86 %" in paper[1]  # no evaluations: no success line; no paper-size command


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> dict:
    work = tiny_rpl_work(tmp_path_factory.mktemp("summary"), STEPS, "--physics=c", "--no-video", "--eval-every=1")
    run_dir = work["root"] / "run"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        summary = rpl.cli(work["base"] + [f"--run-dir={run_dir}"])
    return {"dir": run_dir, "summary": summary, "stdout": out.getvalue().splitlines()}


def test_tiny_run_ends_with_the_summary(tiny_run):
    lines = tiny_run["summary"]["summary"]
    assert tiny_run["stdout"][-len(lines):] == lines  # the last lines printed
    assert json.loads((tiny_run["dir"] / "summary.json").read_text())["summary"] == lines
    assert lines[0].startswith("summary: npg-RPL on microwave, kettle, light switch, slide cabinet, 2 iterations of "
                               "2 rollouts x 40 steps (custom size), ")
    assert lines[1].startswith("  success (policy means, 2 rollouts): RIL ")
    assert "of 4; at iterations 0/1/2: " in lines[1]
    assert lines[2] == f"  expect at this size: at --preset cpu's size: {rpl.EXPECTED['cpu']}"
    assert lines[3].endswith(f"--goal=microwave,kettle,light,slider {rpl.PAPER_FLAGS}")
