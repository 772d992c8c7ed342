"""Render scripted play: a short GIF per element manipulation and a plot of one demo's element distances.

  MUJOCO_GL=egl python -m experiments.render_play              # docs/play/<element>.gif + demo_elements.png
  python -m experiments.render_play --out-dir /tmp/play --sequence 13 --seed 2

Each GIF shows one primitive of `rpl_jax.scripted` performed from the reference initial state in C MuJoCo on the
env's physics model; the frames are rendered offscreen (`mujoco.Renderer`) from the render model
(`kitchen_model.build_model(render=True)`, all visual geoms), its qpos set to the physics run's qpos step by step.
The two models are checked to share the qpos layout (joint names, types and addresses) before anything is drawn.
The plot shows, for one full demo of `kitchen_rules.SEQUENCES[--sequence]`, every element's distance to its goal
over the control steps (the four goal elements solid, the done threshold 0.3 dashed) and whether the demo passes the
open-loop C MuJoCo replay gate.

Rendering needs an offscreen OpenGL: MUJOCO_GL=egl (libEGL) or MUJOCO_GL=osmesa. Without MUJOCO_GL set, each is
probed in a child process (a broken GL stack can abort the process that tries it) and the first that renders is
used; if none does, the script exits with a one-line message.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import tyro

from experiments import gl

_BACKENDS = ("egl", "osmesa")  # offscreen only: a GIF script has no window to draw in
# Free camera per element: (lookat, distance, azimuth, elevation).
_VIEWS = {
    "bottom burner": ((-0.27, 0.6, 2.26), 0.9, 75.0, -15.0),
    "top burner": ((-0.27, 0.6, 2.3), 0.9, 75.0, -15.0),
    "light switch": ((-0.36, 0.6, 2.28), 0.9, 70.0, -15.0),
    "slide cabinet": ((0.0, 0.6, 2.55), 1.4, 80.0, -15.0),
    "hinge cabinet": ((-0.35, 0.5, 2.5), 1.5, 70.0, -20.0),
    "microwave": ((-0.75, 0.3, 1.85), 1.4, 110.0, -25.0),
    "kettle": ((-0.3, 0.45, 1.75), 1.4, 50.0, -35.0),
}


@dataclasses.dataclass(frozen=True)
class Config:
    """render_play options.

    Attributes:
      out_dir: where the GIFs and the plot go.
      seed: seed of the scripted demos (style and observation noise).
      sequence: index into goals.SEQUENCES of the demo whose element distances are plotted.
      width: GIF frame width in pixels.
      height: GIF frame height in pixels.
      fps: GIF frame rate (one frame per control step of 0.08 s: 12 fps is about real time).
      elements: elements to film (default: all seven).
      backend: MUJOCO_GL to use; default $MUJOCO_GL, else the first of egl, osmesa that renders here.
    """

    out_dir: str = "docs/play"
    seed: int = 0
    sequence: int = 0
    width: int = 240
    height: int = 180
    fps: int = 12
    elements: tuple[str, ...] = ()
    backend: str | None = None


def choose_backend(requested: str | None) -> str:
    """The MUJOCO_GL backend to render with: the requested one, else $MUJOCO_GL, else the first of egl, osmesa
    that renders in a child process (`experiments.gl`). SystemExit with a one-line message when none works."""
    candidates = [requested] if requested else ([os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else
                                                list(_BACKENDS))
    backend, why = gl.find_gl_backend(candidates, timeout=120)
    if backend is None:
        raise SystemExit("render_play: no offscreen OpenGL works here; install libEGL and run with MUJOCO_GL=egl, "
                         f"or OSMesa with MUJOCO_GL=osmesa (tried {why})")
    return backend


def check_same_layout(physics, render) -> None:
    """Raise ValueError unless both models have the same joints at the same qpos addresses."""
    def layout(m):
        return [(m.joint(j).name, int(m.jnt_type[j]), int(m.jnt_qposadr[j])) for j in range(m.njnt)]

    if physics.nq != render.nq or layout(physics) != layout(render):
        raise ValueError("render model and physics model differ in qpos layout; cannot set render states from the "
                         "physics run")


def _camera(video, mujoco, element: str):
    lookat, distance, azimuth, elevation = _VIEWS[element]
    return video.free_camera(mujoco, lookat, distance, azimuth, elevation)


def save_gif(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """Frames -> an optimised, looping GIF (adaptive 96-colour palette per frame, a few hundred kB)."""
    from PIL import Image

    images = [Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE, colors=96) for f in frames]
    from rpl_jax.files import atomic_open

    with atomic_open(path) as f:
        images[0].save(f, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                       loop=0, optimize=True)
    return path


def plot_distances(qpos: np.ndarray, sequence: tuple[str, ...], kept: bool, path: Path, seed: int) -> Path:
    """Each element's distance to its goal over a demo's steps -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rpl_jax import kitchen_rules as KR

    fig, ax = plt.subplots(figsize=(7.5, 3.8), dpi=100)
    t = np.arange(1, len(qpos) + 1)
    for name in sequence + tuple(e for e in KR.ELEMENTS if e not in sequence):
        d = np.linalg.norm(qpos[:, list(KR.ELEMENT_INDICES[name])] - np.asarray(KR.ELEMENT_GOALS[name]), axis=-1)
        if name in sequence:
            ax.plot(t, d, lw=2, label=f"{sequence.index(name) + 1}. {name}")
        else:
            ax.plot(t, d, lw=1, ls=":", color="0.6")
    ax.axhline(KR.BONUS_THRESH, color="k", ls="--", lw=1, label=f"done < {KR.BONUS_THRESH}")
    ax.set_xlabel("control step (0.08 s)")
    ax.set_ylabel("distance to goal")
    ax.set_xlim(0, 280)
    ax.set_title(f"scripted demo, seed {seed}: {', '.join(sequence)}\n"
                 f"C MuJoCo replay gate: {'kept' if kept else 'dropped'} (other elements dotted)", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    from rpl_jax.files import atomic_open

    with atomic_open(path) as f:
        fig.savefig(f, format="png")
    plt.close(fig)
    return path


def main(cfg: Config) -> list[Path]:
    backend = choose_backend(cfg.backend)
    gl.use_gl_backend(backend)  # read when mujoco is first imported, which happens below
    import mujoco

    # The video helpers from their own module: experiments.common is the training runs' plumbing.
    from experiments import video

    from rpl_jax import kitchen_rules as KR
    from rpl_jax import kitchen_model
    from rpl_jax import scripted as S

    unknown = [e for e in cfg.elements if e not in KR.ELEMENTS]
    if unknown:
        raise SystemExit(f"render_play: unknown elements {unknown}; valid: {', '.join(KR.ELEMENTS)}")
    if not 0 <= cfg.sequence < len(KR.SEQUENCES):
        raise SystemExit(f"render_play: --sequence must lie in [0, {len(KR.SEQUENCES) - 1}], got {cfg.sequence}")
    physics = kitchen_model.build_model()
    render = kitchen_model.build_model(render=True)
    check_same_layout(physics, render)
    out = Path(cfg.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SystemExit(f"render_play: --out-dir {cfg.out_dir}: cannot create it ({err})") from None
    written = []
    for name in cfg.elements or KR.ELEMENTS:
        demo = S.run_sequence(physics, (name,), cfg.seed)
        qpos = np.concatenate([KR.INIT_QPOS[None], demo.qpos])
        frames = video.render_frames(mujoco, render, qpos, _camera(video, mujoco, name), cfg.width, cfg.height)
        path = save_gif(frames, out / f"{name.replace(' ', '_')}.gif", cfg.fps)
        written.append(path)
        print(f"{path}: {len(frames)} frames, {path.stat().st_size / 1e3:.0f} kB, element done: {demo.success}")
    seq = KR.SEQUENCES[cfg.sequence]
    demo = S.run_sequence(physics, seq, cfg.seed)
    kept = demo.success and S.replay_c(physics, demo.actions, seq, seed=cfg.seed + 7)
    path = plot_distances(demo.qpos, seq, kept, out / "demo_elements.png", cfg.seed)
    written.append(path)
    print(f"{path}: {len(demo.actions)} steps of {', '.join(seq)}, replay gate {'kept' if kept else 'dropped'}")
    return written


if __name__ == "__main__":
    main(tyro.cli(Config))
