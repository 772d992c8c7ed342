"""Videos (experiments.video, through experiments.common's names, and experiments.rpl's record_video): skipped in
one line without a working GL backend, a relative output path, and the render child (no jax imported, dies with
its driver)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import common, rpl
from rpl_jax import kitchen_rules as KR

from synthetic import REPO  # noqa: E402


def test_video_skipped_in_one_line_without_gl(monkeypatch, tmp_path):
    monkeypatch.setattr(common, "find_gl_backend", lambda *a, **k: (None, "egl: no display; osmesa: missing"))
    lines = []
    assert rpl.record_video(np.zeros((3, KR.STATE_SIZE)), tmp_path, None, log=lines.append) is None
    assert len(lines) == 1 and lines[0].startswith("video skipped") and "\n" not in lines[0]
    assert list(tmp_path.iterdir()) == []

    def broken(*args, **kwargs):
        raise RuntimeError("rendering with MUJOCO_GL=egl failed:\nSegmentation fault")

    monkeypatch.setattr(common, "find_gl_backend", lambda *a, **k: ("egl", ""))
    monkeypatch.setattr(common, "save_video", broken)
    lines.clear()
    assert rpl.record_video(np.zeros((3, KR.STATE_SIZE)), tmp_path, None, log=lines.append) is None
    assert len(lines) == 1 and lines[0].startswith("video skipped") and "\n" not in lines[0]


def test_save_video_relative_path(tmp_path, monkeypatch):
    """The render child runs in the repository root: a relative output path must still land in our cwd."""
    backend, why = common.find_gl_backend()
    if backend is None:
        pytest.skip(f"no MuJoCo GL backend: {why}")
    monkeypatch.chdir(tmp_path)
    path = common.save_video(np.tile(KR.INIT_QPOS, (3, 1)), Path("out") / "rollout", backend, size=(64, 48))
    assert path.parent == tmp_path / "out" and path.stat().st_size > 0


def test_render_child_imports_no_jax():
    # The video's child process starts without jax (rpl_jax's names load lazily, kitchen_model needs only mujoco).
    code = "import experiments.video, rpl_jax.kitchen_model, sys; print('jax' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.split()[-1] == "False", proc.stderr[-1000:]


def test_render_child_dies_with_its_driver(tmp_path):
    """The render child is started with `video._die_with_parent`: a driver killed with -9 takes it along."""
    import signal
    import time

    code = ("import subprocess, sys, time\nfrom experiments import video\n"
            "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], "
            "preexec_fn=video._die_with_parent)\nprint(p.pid, flush=True)\ntime.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    child = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    for _ in range(100):
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        if Path(f"/proc/{child}/stat").exists() and Path(f"/proc/{child}/stat").read_text().split()[2] == "Z":
            break  # exited, not yet reaped by init
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the render child outlived its killed parent")
