"""Scripted play data are the same on every x86-64 processor: OpenBLAS's kernels are pinned (rpl_jax/_blas.py)
before numpy loads. Child processes: this one has loaded numpy already."""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from rpl_jax import _blas

ROOT = Path(__file__).resolve().parents[1]
# `make_play_data --num 4 --seed 0` with the Haswell kernels (also what the Zen kernels and an AMD EPYC give; an
# AVX-512 Xeon's own SkylakeX kernels gave ...-36ad916e2e before the pin).
GOLDEN_N4 = "scripted-v2-seed0-n4-805b57274e"

x86 = pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="OpenBLAS pin is x86-64's")


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    return {**env, **extra}


def _child(code, env):
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()[-1]


@x86
def test_packages_pin_before_numpy_and_keep_a_users_choice():
    for pkg in ("rpl_jax", "experiments", "benchmarks"):
        code = f"import {pkg}, os; print(os.environ.get('OPENBLAS_CORETYPE'))"
        assert _child(code, _env()) == _blas.CORETYPE
        assert _child(code, _env(OPENBLAS_CORETYPE="Zen")) == "Zen"
    assert _child("import experiments.gl, sys; print('mujoco' in sys.modules)", _env()) == "False"


def test_package_import_is_lazy_and_every_public_name_resolves():
    # `import rpl_jax` (and so `import experiments`) pins OpenBLAS only: jax and mujoco load on a public name's use.
    code = "import rpl_jax, experiments, sys; print(sorted({'jax', 'mujoco', 'numpy'} & set(sys.modules)))"
    assert _child(code, _env()) == "[]"
    import importlib

    import rpl_jax
    for name in rpl_jax.__all__:
        value = getattr(rpl_jax, name)
        module = importlib.import_module(f"rpl_jax.{rpl_jax._MODULE_OF[name]}") if name in rpl_jax._MODULE_OF else None
        assert module is None or getattr(module, name) is value, name
    assert set(rpl_jax.__all__) <= set(dir(rpl_jax))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        rpl_jax.nope  # noqa: B018


@x86
@pytest.mark.parametrize("coretype", [None, "Zen"])
def test_play_data_digest_is_the_same_on_every_processor(tmp_path, coretype):
    out = tmp_path / "p.npz"
    env = _env() if coretype is None else _env(OPENBLAS_CORETYPE=coretype)
    proc = subprocess.run([sys.executable, "-m", "experiments.make_play_data", "--num", "4", "--seed", "0", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    code = (f"from experiments import datasets; from rpl_jax import play_data as P; "
            f"print(datasets.play_data_version(P.load_play_data({str(out)!r})))")
    assert _child(code, env) == GOLDEN_N4


def test_pin_reports_too_late_when_numpy_is_loaded(monkeypatch):
    monkeypatch.delenv("OPENBLAS_CORETYPE", raising=False)
    monkeypatch.setattr(_blas.platform, "machine", lambda: "x86_64")
    assert _blas.pin_openblas_core() is False and "OPENBLAS_CORETYPE" not in os.environ  # numpy is loaded here
    monkeypatch.setattr(_blas.platform, "machine", lambda: "aarch64")
    assert _blas.pin_openblas_core() is False
