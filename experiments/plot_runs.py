"""Overlay the learning curves of several `experiments.rpl` runs (their metrics.jsonl) in one PNG.

    python -m experiments.plot_runs results/rpl_goal_a_variants/iril_metrics.jsonl:IRIL-RPL \
        results/rpl_goal_a_variants/lowstd_metrics.jsonl:"IRIL-RPL, log-std -3" --out curves.png

Each argument is PATH[:LABEL] (the label defaults to the file name). One panel per key (`--keys`): by default
the evaluation success and step completion of the policy means, and the training rollouts' low-level reward and
step completion, all against the iteration; a key a run never logged is left out of its panel.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from experiments import common

DEFAULT_KEYS = ("eval/mean_success", "eval/mean_step_completion", "rrf/low_reward", "rrf/step_completion")


@dataclasses.dataclass(frozen=True)
class PlotConfig:
    """Overlaid learning curves of several runs.

    Attributes:
      runs: PATH[:LABEL] of each run's metrics.jsonl.
      keys: the metrics to plot, one panel each.
      out: the PNG to write.
      title: the figure's title.
    """

    runs: tyro.conf.Positional[tuple[str, ...]]
    keys: tuple[str, ...] = DEFAULT_KEYS
    out: str = "curves.png"
    title: str = ""


def read_runs(specs: tuple[str, ...]) -> list[tuple[str, list[dict]]]:
    """[(label, rows)] for PATH[:LABEL] specs; a missing or empty file raises (FileNotFoundError, ValueError)."""
    runs = []
    for spec in specs:
        path, _, label = spec.partition(":")
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"{path}: no such metrics file")
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
        if not rows:
            raise ValueError(f"{path}: no metrics rows")
        runs.append((label or p.stem, rows))
    return runs


def plot_runs(runs: list[tuple[str, list[dict]]], keys: tuple[str, ...], path: str | Path, title: str = "") -> list[str]:
    """One panel per key that some run logged, a line per run against "iteration"; returns the keys plotted."""
    plotted = common.plot_runs_curves(runs, keys, path, x="iteration", title=title)
    if not plotted:
        raise ValueError(f"none of the keys {', '.join(keys) or '(none)'} is in any run")
    return plotted


def validate(config: PlotConfig) -> None:
    """Every check before plotting (one-line errors): runs given, files there and not empty, some key logged."""
    common.require(bool(config.runs), "no runs given: pass PATH[:LABEL] of one or more metrics.jsonl files")
    runs = read_runs(config.runs)
    common.require(any(k in r for _, rows in runs for r in rows for k in config.keys),
                   f"none of the keys {', '.join(config.keys)} is in any run")


def main(config: PlotConfig) -> list[str]:
    keys = plot_runs(read_runs(config.runs), config.keys, config.out, config.title)
    print(f"wrote {config.out} ({', '.join(keys)})")
    return keys


def cli(args: list[str] | None = None) -> list[str]:
    return common.run_cli(main, PlotConfig, validate, args=args, description="Overlay experiments.rpl learning curves.")


if __name__ == "__main__":
    cli()
