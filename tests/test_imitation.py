"""experiments.imitation's command line: bad input fails fast in one error line, compile-free (counted with
jax.monitoring), before any folder is made. The Table 1 run itself is tests/test_experiments.py's."""

from __future__ import annotations

import pytest

from experiments import imitation

from synthetic import one_error_line  # noqa: E402
from synthetic import COMPILES as _COMPILES  # noqa: E402
from synthetic import VALID_ELEMENTS as _VALID_ELEMENTS  # noqa: E402


@pytest.mark.parametrize("args, expected", [
    (["--methods", "ril", "bogus"], ("bogus", "ril", "gcbc_relabel", "gcbc")),
    (["--methods", "ril", "ril"], ("repeat",)),
    (["--goals", "kettle,bogus"], ("bogus",) + _VALID_ELEMENTS),
    (["--preset=bogus"], ("tiny", "paper")),
    (["--steps=0"], ("--steps",)),
    (["--eval-physics=gpu"], ("--eval-physics", "mjx", "c")),
    (["--high-period=-1"], ("--high-period", "W_l")),
])
def test_imitation_bad_input_fails_fast_in_one_line(args, expected, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(imitation, "main", lambda config: pytest.fail(f"{args} reached main"))
    compiles = _COMPILES[0]
    with pytest.raises(SystemExit) as err:
        imitation.cli(args + [f"--run-dir={tmp_path / 'runs'}", f"--out-dir={tmp_path / 'out'}"])
    one_error_line(err, capsys, *expected)
    assert _COMPILES[0] == compiles
    assert not (tmp_path / "runs").exists() and not (tmp_path / "out").exists()
