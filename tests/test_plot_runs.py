"""experiments.plot_runs: several runs' metrics.jsonl overlaid in one PNG; one-line errors for bad input."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import plot_runs

ROOT = Path(__file__).resolve().parents[1]


def _run(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_overlays_runs_and_leaves_out_keys_no_run_logged(tmp_path):
    a = _run(tmp_path / "a.jsonl", [{"iteration": 0, "eval/mean_success": 0.1},
                                    {"iteration": 1, "rrf/low_reward": 0.03}, {"iteration": 2, "rrf/low_reward": 0.05}])
    b = _run(tmp_path / "b.jsonl", [{"iteration": 0, "eval/mean_success": 0.2}])
    runs = plot_runs.read_runs((f"{a}:first", str(b)))
    assert [label for label, _ in runs] == ["first", "b"] and len(runs[0][1]) == 3
    out = tmp_path / "figs" / "c.png"
    keys = plot_runs.main(plot_runs.PlotConfig(runs=(f"{a}:first", str(b)), out=str(out)))
    assert keys == ["eval/mean_success", "rrf/low_reward"]  # step completion: in no run
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(out.parent.glob(".*"))


def test_per_goal_values_are_plotted_with_their_mean(tmp_path):
    # rpl_all logs one value per goal: a list per row; the panel gets a bold mean line over a thin line per goal.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = _run(tmp_path / "a.jsonl", [{"iteration": i, "rrf/success": [0.1 * i, 0.3 * i, 0.2 * i]} for i in range(3)])
    captured = {}
    close = plt.close
    plt.close = lambda fig: captured.setdefault("fig", fig)
    try:
        keys = plot_runs.main(plot_runs.PlotConfig(runs=(f"{a}:all",), keys=("rrf/success",),
                                                   out=str(tmp_path / "c.png")))
    finally:
        plt.close = close
    assert keys == ["rrf/success"] and (tmp_path / "c.png").is_file()
    lines = captured["fig"].axes[0].get_lines()
    assert len(lines) == 4  # the mean, then one per goal
    assert lines[0].get_label() == "all (mean of 3)"
    assert list(lines[0].get_ydata()) == pytest.approx([0.0, 0.2, 0.4])
    assert list(lines[3].get_ydata()) == pytest.approx([0.0, 0.2, 0.4]) and lines[1].get_linewidth() < 1
    close(captured["fig"])


@pytest.mark.parametrize("args, needle", [
    ([], "no runs given"),
    (["missing.jsonl"], "missing.jsonl: no such metrics file"),
    (["EMPTY"], "no metrics rows"),
    (["A", "--keys", "nope"], "none of the keys nope is in any run"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, args, needle, capsys, monkeypatch):
    # In process (the CLI's own parse-validate-run), and the first case also as the real command line.
    (tmp_path / "empty.jsonl").write_text("")
    _run(tmp_path / "a.jsonl", [{"iteration": 0, "eval/mean_success": 0.1}])
    subs = {"EMPTY": str(tmp_path / "empty.jsonl"), "A": str(tmp_path / "a.jsonl")}
    out = tmp_path / "out.png"
    argv = [subs.get(a, a) for a in args] + ["--out", str(out)]
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as err:
        plot_runs.cli(argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1 and lines[0].startswith("error") and needle in lines[0], lines
    assert not out.exists()
    if not args:
        proc = subprocess.run([sys.executable, "-m", "experiments.plot_runs", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error")]
        assert len(lines) == 1 and needle in lines[0], proc.stderr
        assert not out.exists()
