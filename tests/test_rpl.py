"""experiments.rpl's command line: bad input fails fast in one error line (in process, compile-free: counted with
jax.monitoring; and in a subprocess, for the exact stderr and exit status), and --help lists the flags and their
choices. The runs themselves are tests/test_experiments.py's."""

from __future__ import annotations

import time

import pytest

from experiments import rpl

from synthetic import CLI_SECONDS, one_error_line, run_cli_subprocess  # noqa: E402
from synthetic import COMPILES as _COMPILES  # noqa: E402
from synthetic import VALID_ELEMENTS as _VALID_ELEMENTS  # noqa: E402


@pytest.mark.parametrize("args, expected", [
    (["--goal=bogus"], ("bogus",) + _VALID_ELEMENTS),
    (["--goal=kettle,light,kettle"], ("twice", "kettle") + _VALID_ELEMENTS),
    (["--goal="], ("empty goal",) + _VALID_ELEMENTS),
    (["--variant=bogus"], ("bogus", "npg", "dapg", "iril")),
    (["--finetune=bogus"], ("low", "both")),
    (["--preset=bogus"], ("bogus", "tiny", "paper")),
    (["--preset"], ("--preset", "tiny", "paper")),
    (["--no-such-flag=1"], ("--no-such-flag", "--help")),
    (["--varient=dapg"], ("--varient", "did you mean --variant?")),
    (["--iterations=abc"], ("--iterations", "abc")),
    (["--iterations=3", "--iters-per-chunk=2"], ("--iterations", "multiple")),
    (["--env.episode-length=30"], ("--env.episode-length", "--num-steps")),
    (["--ril.method=gcbc"], ("ril", "experiments.imitation")),
    (["--data.dataset=/nonexistent/play.npz"], ("/nonexistent/play.npz", "does not exist")),
    (["--ril-checkpoint=/nonexistent/ckpt"], ("--ril-checkpoint", "no checkpoint")),
    (["--data.goal-state=bogus"], ("--data.goal-state", "play", "init")),
    (["--ril.lr-schedule=bogus"], ("lr_schedule", "cosine", "constant")),
    (["--physics=gpu"], ("--physics", "auto", "mjx", "c")),
    (["--physics-threads=-1"], ("--physics-threads", ">= 0")),
    (["--env.model.engine=cuda"], ("engine", "auto", "jax", "warp")),
    (["--env.model.engine=warp"], ("engine='warp'", "engine='jax'")),  # no GPU here (or no warp-lang)
    (["--env.model.scene=stock", "--env.model.engine=jax", "--physics=mjx"], ("scene='stock' needs engine='warp'",
                                                                              "--physics c")),
    (["--data.scene=full"], ("--data.scene", "edited", "stock")),
])
def test_rpl_bad_input_fails_fast_in_one_line(args, expected, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rpl, "main", lambda config: pytest.fail(f"{args} reached main"))
    run_dir = tmp_path / "run"
    compiles, t0 = _COMPILES[0], time.time()
    with pytest.raises(SystemExit) as err:
        rpl.cli(args + [f"--run-dir={run_dir}", f"--data.cache-dir={tmp_path / 'cache'}"])
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles, "a compile happened before the error"
    assert time.time() - t0 < CLI_SECONDS
    assert not run_dir.exists() and not (tmp_path / "cache").exists()


def test_cli_error_subprocess_one_stderr_line(tmp_path):
    """The real command line: exit status 2 and exactly one stderr line, fast (imports included)."""
    proc, seconds = run_cli_subprocess("experiments.rpl", ["--goal=microwave,bogus", f"--run-dir={tmp_path / 'r'}"])
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "kettle" in lines[0], proc.stderr
    assert seconds < CLI_SECONDS
    assert not (tmp_path / "r").exists()


def test_help_works():
    proc, _ = run_cli_subprocess("experiments.rpl", ["--help"])
    assert proc.returncode == 0, proc.stderr
    for flag in ("--goal", "--variant", "--resume", "--stop-after", "--num-rollouts", "--data.dataset", "tiny|cpu|paper"):
        assert flag in proc.stdout, flag
    # The choice flags list their choices (typing.Literal fields, one tuple of names each).
    for choices in ("--variant {npg,dapg,iril}", "--physics {auto,mjx,c}", "--finetune {low,both}",
                    "--low-reward {sparse,euclidean,elementwise}", "--low-reward-timing {step,segment_end}"):
        assert choices in proc.stdout, choices


def test_stock_scene_in_c_mujoco_passes_the_engine_check(tmp_path, monkeypatch):
    """C MuJoCo steps the stock scene on any engine setting: `--physics c` (and "auto" on a CPU) reaches main."""
    monkeypatch.setattr(rpl, "main", lambda config: config)
    for physics in (["--physics=c"], []):
        config = rpl.cli(["--env.model.scene=stock", "--env.model.engine=jax", f"--run-dir={tmp_path / 'run'}",
                          f"--data.cache-dir={tmp_path / 'cache'}"] + physics)
        assert config.env.model.scene == "stock"
