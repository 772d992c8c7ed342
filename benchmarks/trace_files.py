"""Which files of the library one RRF iteration of `experiments.rpl` runs (the README, "Layout": at most 8).

    python -m benchmarks.trace_files                                   # C and MJX physics, NPG and DAPG
    python -m benchmarks.trace_files --physics c --variants dapg       # one combination
    python -m benchmarks.trace_files --physics c -- --data.dataset=play.npz --ril-steps=20   # extra rpl flags

Each combination runs `experiments.rpl --preset tiny` for one iteration (one chunk of one iteration, no evaluation,
no video) in a fresh subprocess, so that no program another combination traced is reused from a cache. The
driver's `run_chunks` is wrapped so that `sys.setprofile` (every thread's, where Python has
`threading.setprofile_all_threads`) records the Python functions called while the first chunk is traced and run,
and nothing before (play data, RIL, the model, the initial state) or after. Printed per combination: the `rpl_jax/`
files whose functions ran, their count, and the other repository files (the driver's) that ran.

With C physics the chunk is `train.make_host_chunk`'s: C MuJoCo rollouts on the host and the jitted update, traced
on its first call; with MJX physics it is the jitted `train.make_chunk`, whose whole iteration is traced (and
compiled: minutes on a CPU, unless JAX's persistent cache holds it) on the first call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
LIBRARY = REPO / "rpl_jax"
PHYSICS = ("c", "mjx")
VARIANTS = ("npg", "dapg", "iril")


def _set_profile(fn) -> None:
    """Profile function `fn` (None: off) for this thread and, where Python allows it, every running thread."""
    if hasattr(threading, "setprofile_all_threads"):
        threading.setprofile_all_threads(fn)
    else:
        threading.setprofile(fn)
        sys.setprofile(fn)


def traced_files(rpl_args: list[str]) -> list[str]:
    """Runs `experiments.rpl` with `rpl_args` in this process and returns the repository files (paths relative to
    the repository root, sorted) whose Python functions were called during its first chunk."""
    import jax

    from experiments import rpl, training

    seen: set[str] = set()
    lock = threading.Lock()

    def profile(frame, event, arg):
        if event == "call":
            name = frame.f_code.co_filename
            if name not in seen:
                with lock:
                    seen.add(name)

    inner_run_chunks = training.run_chunks  # the loop rpl's run_finetuning calls
    traced = [False]

    def run_chunks(chunk, state, *args, **kwargs):
        def first_traced(s):
            if traced[0]:
                return chunk(s)
            traced[0] = True
            _set_profile(profile)
            try:
                return jax.block_until_ready(chunk(s))
            finally:
                _set_profile(None)

        return inner_run_chunks(first_traced, state, *args, **kwargs)

    training.run_chunks = run_chunks
    try:
        rpl.cli(rpl_args)
    finally:
        training.run_chunks = inner_run_chunks
    out = []
    for name in seen:
        try:
            path = Path(name).resolve()
        except (OSError, ValueError):
            continue
        if path.is_file() and REPO in path.parents and path != Path(__file__).resolve():
            out.append(str(path.relative_to(REPO)))
    return sorted(out)


def one_iteration_args(physics: str, variant: str, run_dir: str, extra: list[str]) -> list[str]:
    """`experiments.rpl` flags of one RRF iteration at the tiny preset, with physics and variant, into run_dir."""
    return ["--preset=tiny", f"--physics={physics}", f"--variant={variant}", "--iterations=1", "--iters-per-chunk=1",
            "--checkpoint-every=1", "--no-evaluate", "--no-video", "--no-progress", f"--run-dir={run_dir}", *extra]


def library_files(files: list[str]) -> list[str]:
    """The library's files among repository paths: rpl_jax/... without the package's __init__."""
    return [f for f in files if f.startswith("rpl_jax/") and f != "rpl_jax/__init__.py"]


def trace_in_subprocess(physics: str, variant: str, extra: list[str]) -> list[str]:
    """`traced_files` of one combination, run in a fresh `python -m benchmarks.trace_files --one` process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "files.json"
        cmd = [sys.executable, "-m", "benchmarks.trace_files", "--one", "--physics", physics, "--variants", variant,
               "--out", str(out), "--", *extra]
        proc = subprocess.run(cmd, cwd=REPO, env=dict(os.environ), capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n"
                               f"{proc.stderr[-4000:]}")
        return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--physics", nargs="+", choices=PHYSICS, default=list(PHYSICS))
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["npg", "dapg"])
    parser.add_argument("--one", action="store_true", help="trace one combination in this process (internal)")
    parser.add_argument("--out", default="", help="with --one: write the file list here as JSON")
    parser.add_argument("extra", nargs="*", help="further experiments.rpl flags (after --)")
    args = parser.parse_args(argv)
    if args.one:
        with tempfile.TemporaryDirectory() as tmp:
            files = traced_files(one_iteration_args(args.physics[0], args.variants[0], str(Path(tmp) / "run"),
                                                    args.extra))
        if args.out:
            Path(args.out).write_text(json.dumps(files))
        return
    for physics in args.physics:
        for variant in args.variants:
            files = trace_in_subprocess(physics, variant, args.extra)
            lib = library_files(files)
            others = [f for f in files if f not in lib]
            print(f"physics {physics}, variant {variant}: {len(lib)} library files")
            print("  " + ", ".join(Path(f).stem if f.count("/") == 1 else f for f in lib))
            print("  other repository files: " + (", ".join(others) or "none"))


if __name__ == "__main__":
    main()
