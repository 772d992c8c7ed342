"""experiments.render_play: backend choice, model layout check, GIF and plot writers, and the CLI end to end (in a
child process: mujoco fixes its GL backend when first imported, and this test process may have imported it)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import gl
from experiments import render_play as R

ROOT = Path(__file__).resolve().parents[1]


def test_choose_backend_order_and_one_line_error(monkeypatch):
    tried = []

    def fake(candidates, timeout=60.0):
        tried.append(list(candidates))
        return None, "; ".join(f"{b}: no display" for b in candidates)

    monkeypatch.setattr(gl, "find_gl_backend", fake)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(SystemExit) as err:
        R.choose_backend(None)
    assert tried[-1] == ["egl", "osmesa"]
    msg = str(err.value)
    assert "\n" not in msg and "MUJOCO_GL=egl" in msg and "osmesa: no display" in msg
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(SystemExit):
        R.choose_backend(None)
    assert tried[-1] == ["osmesa"]  # $MUJOCO_GL is honoured, not overridden by the probe order
    with pytest.raises(SystemExit):
        R.choose_backend("egl")
    assert tried[-1] == ["egl"]
    monkeypatch.setattr(gl, "find_gl_backend", lambda c, timeout=60.0: (c[0], ""))
    assert R.choose_backend("egl") == "egl"


def test_find_gl_backend_reports_each_failure():
    backend, why = gl.find_gl_backend(("no_such_backend",), timeout=60)
    assert backend is None and why.startswith("no_such_backend: ") and "\n" not in why


def test_use_gl_backend_sets_what_gl_env_sets(monkeypatch):
    for var in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        monkeypatch.setenv(var, "stale")
    for backend in ("egl", "osmesa", "glfw"):
        gl.use_gl_backend(backend)
        want = gl.gl_env(backend)
        assert {v: os.environ.get(v) for v in ("MUJOCO_GL", "PYOPENGL_PLATFORM")} == \
               {v: want.get(v) for v in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    assert os.environ["MUJOCO_GL"] == "glfw" and "PYOPENGL_PLATFORM" not in os.environ  # GLFW picks its own


def test_check_same_layout():
    import mujoco

    from rpl_jax import kitchen_model

    physics, render = kitchen_model.build_model(), kitchen_model.build_model(render=True)
    R.check_same_layout(physics, render)  # the two kitchen models share qpos
    other = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='hinge'/><geom size='0.1'/></body></worldbody></mujoco>")
    with pytest.raises(ValueError, match="qpos layout"):
        R.check_same_layout(physics, other)


def test_save_gif_and_plot(tmp_path):
    from PIL import Image

    from rpl_jax import kitchen_rules as KR

    frames = [np.full((12, 16, 3), 40 * i, np.uint8) for i in range(5)]
    path = R.save_gif(frames, tmp_path / "a.gif", fps=12)
    with Image.open(path) as im:
        assert im.n_frames == 5 and im.size == (16, 12)
        assert abs(im.info["duration"] - 1000 / 12) < 10  # GIF delays are whole centiseconds
    qpos = np.tile(KR.INIT_QPOS, (40, 1))
    png = R.plot_distances(qpos, KR.SEQUENCES[0], True, tmp_path / "d.png", seed=3)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "d.png"]  # no temporaries left


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "experiments.render_play", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env=env)


def test_bad_input_one_line_and_nothing_written(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "choose_backend", lambda requested: "egl")
    for var in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):  # main sets them; restored after the test
        monkeypatch.setenv(var, os.environ.get(var, "egl"))
    out = tmp_path / "never"
    for kw, expect in (({"elements": ("toaster",)}, "unknown elements ['toaster']"),
                       ({"sequence": 99}, "--sequence must lie in [0, ")):
        with pytest.raises(SystemExit) as err:
            R.main(R.Config(out_dir=str(out), **kw))
        assert expect in str(err.value) and "\n" not in str(err.value)
        assert not out.exists()
    blocker = tmp_path / "file"
    blocker.write_text("kept")
    with pytest.raises(SystemExit, match="--out-dir .* cannot create it") as err:
        R.main(R.Config(out_dir=str(blocker / "sub"), elements=("kettle",)))
    assert "\n" not in str(err.value) and blocker.read_text() == "kept"


def test_cli_renders_one_element(tmp_path):
    backend, why = gl.find_gl_backend(("egl", "osmesa"))
    if backend is None:
        pytest.skip(f"no offscreen GL here: {why}")
    from PIL import Image

    env = gl.gl_env(backend)
    proc = _cli("--out-dir", str(tmp_path), "--elements", "light switch", "--width", "48", "--height", "36", env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "element done: True" in proc.stdout and "replay gate kept" in proc.stdout
    with Image.open(tmp_path / "light_switch.gif") as im:
        assert im.size == (48, 36) and im.n_frames > 10
        im.seek(im.n_frames // 2)
        assert np.asarray(im.convert("RGB")).std() > 5  # a rendered scene, not a blank frame
    assert (tmp_path / "demo_elements.png").stat().st_size > 10_000
