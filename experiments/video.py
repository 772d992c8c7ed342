"""Videos of kitchen trajectories: the render child and the frames it draws.

`save_video` runs `python -m experiments.video QPOS.npy OUT CONFIG_JSON FPS W H` with MUJOCO_GL set to a backend
that `experiments.gl` probed: MuJoCo fixes its GL backend when first imported, and a broken GL stack can abort the
process that tries it, which must not take a training run with it. This module imports neither jax nor (at module
level) mujoco, so the child starts in about a second (`rpl_jax`'s names load lazily).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import io
from pathlib import Path
from typing import Any

import numpy as np

from experiments.gl import gl_env

_CAMERA = {"distance": 2.2, "azimuth": 70.0, "elevation": -35.0, "lookat": (-0.2, 0.5, 2.0)}


def save_video(qpos: np.ndarray, path: str | Path, backend: str, model_config: Any = None, fps: int = 12,
               size: tuple[int, int] = (320, 240)) -> Path:
    """Render a qpos trajectory [T, nq] of the kitchen (render model) with MUJOCO_GL=`backend` in a child
    process, to `path` with suffix .mp4 if imageio-ffmpeg is installed, else .gif. Returns the file written."""
    path = Path(path).absolute()  # the child runs in the repository root
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.save(buf, np.asarray(qpos, np.float64))  # through stdin: no temporary file to outlive a killed run
    cfg = json.dumps(dataclasses.asdict(model_config) if model_config is not None else {})
    cmd = [sys.executable, "-m", "experiments.video", "-", str(path), cfg, str(fps), str(size[0]), str(size[1])]
    proc = subprocess.run(cmd, env=gl_env(backend), input=buf.getvalue(), capture_output=True, timeout=1200,
                          cwd=Path(__file__).resolve().parent.parent, preexec_fn=_die_with_parent)
    proc.stdout, proc.stderr = proc.stdout.decode(errors="replace"), proc.stderr.decode(errors="replace")
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        raise RuntimeError(f"rendering with MUJOCO_GL={backend} failed: {last[-300:]}")
    return Path(proc.stdout.strip().splitlines()[-1])


def _die_with_parent() -> None:
    """In the render child, before exec: be killed when the driver dies (Linux prctl PR_SET_PDEATHSIG), so that a
    driver killed with -9 leaves no child writing into its run directory. Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG = 1


def free_camera(mujoco, lookat, distance: float, azimuth: float, elevation: float):
    """A free MjvCamera (the `mujoco` module is passed in: it must be imported after MUJOCO_GL is set)."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def render_frames(mujoco, model, qpos: np.ndarray, camera, width: int, height: int) -> list[np.ndarray]:
    """[T, nq] qpos of a render model -> T RGB frames [height, width, 3] uint8 (offscreen mujoco.Renderer)."""
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    frames = []
    try:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            # Shadows and reflections cost ~10x on a software GL (llvmpipe, OSMesa): ~0.2 s instead of ~2 s a frame.
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames


def main(qfile: str, out: str, cfg_json: str, fps: str, width: str, height: str) -> None:
    import imageio.v2 as imageio
    import mujoco

    from rpl_jax.kitchen_model import KitchenModelConfig, build_model

    fields = json.loads(cfg_json)
    config = KitchenModelConfig(**fields) if fields else KitchenModelConfig()
    model = build_model(config, render=True)
    qpos = np.load(io.BytesIO(sys.stdin.buffer.read()) if qfile == "-" else qfile)
    camera = free_camera(mujoco, **_CAMERA)  # FrankaKitchen-v1's default view
    frames = render_frames(mujoco, model, qpos, camera, int(width), int(height))
    out_path = Path(out)
    try:
        import imageio_ffmpeg  # noqa: F401

        out_path = out_path.with_suffix(".mp4")
        imageio.mimsave(out_path, frames, fps=int(fps))
    except ImportError:
        out_path = out_path.with_suffix(".gif")
        imageio.mimsave(out_path, frames, duration=1.0 / int(fps), loop=0)
    print(out_path)


if __name__ == "__main__":
    if len(sys.argv) == 7:
        main(*sys.argv[1:])
    else:
        raise SystemExit("usage: python -m experiments.video QPOS.npy|- OUT CONFIG_JSON FPS WIDTH HEIGHT")
