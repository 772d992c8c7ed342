"""Which offscreen OpenGL backend MuJoCo can render with here, found without importing mujoco.

mujoco reads MUJOCO_GL once, when it is first imported, and a broken GL stack can abort the process that tries
it; so each backend is probed in a child process, and this module imports nothing that imports mujoco (the
callers set MUJOCO_GL from the answer before their own first import).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence

GL_BACKENDS = ("egl", "osmesa", "glfw")
PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="0.1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 8, 8)
r.update_scene(mujoco.MjData(m))
assert r.render().shape == (8, 8, 3)
r.close()
"""


def gl_env(backend: str) -> dict:
    """os.environ with MUJOCO_GL (and PyOpenGL's platform, which must agree with it) set to `backend`."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    else:
        env.pop("PYOPENGL_PLATFORM", None)
    return env


def use_gl_backend(backend: str) -> None:
    """Set `gl_env(backend)`'s two variables in this process's environment (before mujoco is first imported)."""
    env = gl_env(backend)
    for var in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        if var in env:
            os.environ[var] = env[var]
        else:
            os.environ.pop(var, None)


def find_gl_backend(backends: Sequence[str] = GL_BACKENDS, timeout: float = 60.0) -> tuple[str | None, str]:
    """The first of `backends` that renders here (each probed in a child process), and why the ones before it
    failed: (backend or None, one-line reason)."""
    errors = []
    for backend in backends:
        try:
            proc = subprocess.run([sys.executable, "-c", PROBE], env=gl_env(backend), capture_output=True,
                                  text=True, timeout=timeout, check=False)
        except subprocess.TimeoutExpired:
            errors.append(f"{backend}: timed out")
            continue
        if proc.returncode == 0:
            return backend, ""
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        errors.append(f"{backend}: {last[:120]}")
    return None, "; ".join(errors)
