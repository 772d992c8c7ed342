"""Every flag of every command-line job and benchmark has a description in its --help.

tyro takes a flag's help text from the config class's Google-style docstring (`Attributes:`), and only when the
docstring begins with a summary line: a docstring that opens with "Attributes:" gives every flag a bare
"(default: ...)". This checks the rendered help of each job's config class, and the argparse help of each
benchmark (its `main` with `--help`, which exits before any work), in process (nothing is compiled).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import sys

import pytest
import tyro

# (module, config class) of every job run as `python -m <module>` through tyro.
JOBS = [
    ("experiments.rpl", "RPLConfig"),
    ("experiments.rpl_all", "RPLAllConfig"),
    ("experiments.compare", "CompareConfig"),
    ("experiments.imitation", "ImitationConfig"),
    ("experiments.evaluate", "EvaluateConfig"),
    ("experiments.goal_policies", "GoalPoliciesConfig"),
    ("experiments.transfer", "TransferConfig"),
    ("experiments.distill", "DistillRunConfig"),
    ("experiments.plot_runs", "PlotConfig"),
    ("experiments.make_play_data", "Config"),
    ("experiments.render_play", "Config"),
]

# A flag (or positional metavar) followed by nothing but its default or "(required)": no description.
# rich draws the box in Unicode on a terminal or a pipe and without it under pytest's capture: either border.
# A flag starts one space after the border; a description's wrapped line starts further in.
BARE = re.compile(r"^[│ ] (--[a-z][\w.-]*(?: [^ (]+)*|[A-Z][A-Z_.{},|]*) +\((?:default: .*|required)\) *│?$",
                  re.MULTILINE)


def help_text(module: str, cls: str, monkeypatch, capsys) -> str:
    monkeypatch.setenv("COLUMNS", "200")
    config = getattr(importlib.import_module(module), cls)
    with pytest.raises(SystemExit):
        tyro.cli(config, args=["--help"])
    return capsys.readouterr().out


@pytest.mark.parametrize("module,cls", JOBS, ids=[m for m, _ in JOBS])
def test_every_flag_has_a_description(module, cls, monkeypatch, capsys):
    text = help_text(module, cls, monkeypatch, capsys)
    assert "--help" in text
    bare = [m.group(1) for m in BARE.finditer(text)]
    assert not bare, f"{module}: flags without a description: {bare}"
    assert "noqa" not in text, f"{module}: a lint comment became help text"


def test_the_check_sees_a_flag_without_description(monkeypatch, capsys):
    @dataclasses.dataclass(frozen=True)
    class NoSummary:
        """Attributes:
          rollouts: worlds per evaluation.
        """

        rollouts: int = 3

    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit):
        tyro.cli(NoSummary, args=["--help"])
    assert [m.group(1) for m in BARE.finditer(capsys.readouterr().out)] == ["--rollouts INT"]


# Every benchmark with an argparse command line (the others are tyro jobs above, or take experiments.compare's).
BENCHMARKS = ["element_gap", "engine_repeatability", "env_throughput", "kill_trials", "narrowphase_pairs", "parity",
              "play_mjx_gate", "ppo_kitchen", "reward_alignment", "trace_files", "train_throughput", "warp_profile"]

# argparse: an option (or positional) alone on its line, with no help after it on the line or wrapped below it.
ARGPARSE_BARE = re.compile(r"^  (-[^ ]+(?: [A-Z_{][^ ]*)*|[a-z_]+)\n(?! {8,}\S)", re.MULTILINE)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_option_has_a_description(name, monkeypatch, capsys):
    module = importlib.import_module(f"benchmarks.{name}")
    monkeypatch.setenv("COLUMNS", "100")
    monkeypatch.setattr(sys, "argv", [f"{name}.py", "--help"])
    with pytest.raises(SystemExit) as exit_:
        module.main()
    text = capsys.readouterr().out
    assert exit_.value.code == 0 and "--help" in text
    bare = [m.group(1) for m in ARGPARSE_BARE.finditer(text)]
    assert not bare, f"benchmarks.{name}: options without a description: {bare}"


def test_the_benchmark_check_sees_an_option_without_description(monkeypatch, capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--rollouts", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="the evaluation seed")
    monkeypatch.setenv("COLUMNS", "100")
    p.print_help()
    assert [m.group(1) for m in ARGPARSE_BARE.finditer(capsys.readouterr().out)] == ["--rollouts ROLLOUTS"]
