"""Shared pieces of the driver tests: synthetic play data (random walks near the kitchen's initial pose, in the
play-data format), the tiny-run flag set, the checks of a refusal (one error line) and of untouched files, a
command run in a subprocess, a count of this process's backend compiles, and leaf-by-leaf equality of pytrees."""

import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

from rpl_jax import kitchen_rules as KR
from rpl_jax import play_data
from rpl_jax.play_data import PlayData, save_play_data

REPO = Path(__file__).resolve().parent.parent
CLI_SECONDS = 20.0  # a bad flag must fail within this, compile-free
# The kitchen's elements the drivers' goal errors list as the valid choices.
VALID_ELEMENTS = ("microwave", "kettle", "light switch", "slide cabinet")

# Backend compiles in this process (a persistent-cache hit does not count): a check that compiles nothing compares
# COMPILES[0] before and after.
COMPILES = [0]


def _on_duration(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_on_duration)


def write_random_walk_play(path: Path, num: int, horizon: int, step: float, seed: int = 0) -> Path:
    """`num` full-length demos of `horizon` steps: states a random walk of `step` per step from INIT_QPOS, actions
    uniform in [-1, 1], sequences the first `num` of the 23 (cycled). Writes and returns `path`."""
    rng = np.random.default_rng(seed)
    states = np.asarray(KR.INIT_QPOS, np.float32) + np.cumsum(step * rng.standard_normal((num, horizon, 30)), 1)
    actions = rng.uniform(-1, 1, (num, horizon, 9)).astype(np.float32)
    data = PlayData(states=states.astype(np.float32), actions=actions, lengths=np.full(num, horizon, np.int32),
                    sequences=tuple(KR.SEQUENCES[i % len(KR.SEQUENCES)] for i in range(num)),
                    generator="test-synthetic", seed=seed)
    save_play_data(path, data)
    return path


def synthetic_play_data(path: Path, num: int = 4, horizon: int = 80, seed: int = 0) -> Path:
    """A small rpl_jax.play_data .npz: random walks around the kitchen's initial state."""
    rng = np.random.default_rng(seed)
    states, actions = [], []
    for i in range(num):
        n = horizon - 10 * (i % 2)
        walk = np.cumsum(rng.normal(0.0, 0.01, (n, KR.STATE_SIZE)), axis=0)
        states.append((KR.INIT_QPOS[None] + walk).astype(np.float32))
        actions.append(rng.uniform(-0.5, 0.5, (n, KR.ACTION_SIZE)).astype(np.float32))
    seqs = [KR.SEQUENCES[i % len(KR.SEQUENCES)] for i in range(num)]
    data = play_data.make_play_data(states, actions, seqs, generator="synthetic-test", seed=seed, horizon=horizon)
    play_data.save_play_data(path, data)
    return path


def tiny_rpl_work(root: Path, steps: int, *extra: str) -> dict:
    """A play-data file in `root` and the tiny `experiments.rpl` flags the driver tests share (`--preset tiny`, the
    CLI's default being `cpu`; 40-step episodes, a short RIL, 2 iterations, 2 evaluation rollouts) plus `extra`:
    {"root", "dataset", "cache", "base"}."""
    dataset = synthetic_play_data(root / "play.npz")
    cache = root / "cache"
    base = ["--preset=tiny", "--goal=microwave,kettle,light,slider", f"--data.dataset={dataset}",
            f"--data.cache-dir={cache}", f"--num-steps={steps}", f"--env.episode-length={steps}", "--ril-steps=20",
            "--ril-chunk-steps=20", "--iterations=2", "--eval-rollouts=2", "--seed=3", "--no-progress", *extra]
    return {"root": root, "dataset": dataset, "cache": cache, "base": base}


def one_error_line(err, capsys, *expected: str) -> str:
    """A refusal as the drivers report bad input: exit status 2 and one stderr line "error: ..." with `expected`."""
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for word in expected:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def snapshot(directory: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every file under `directory` -> (size, mtime_ns, contents)."""
    return {str(p.relative_to(directory)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(directory.rglob("*")) if p.is_file()}


def run_cli_subprocess(module: str, args: list[str], timeout: float = 600) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ)
    env.pop("JAX_LOG_COMPILES", None)
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)
    return proc, time.time() - t0


def tree_leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b)
            and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)))


def kill9_when(child: subprocess.Popen, ready, timeout: float, interval: float = 0.1) -> None:
    """SIGKILL `child` once `ready()` holds, within `timeout` seconds from now; the child must not exit first
    (the assertion shows the end of its stderr). On any failure the child is killed too."""
    import signal

    deadline = time.time() + timeout
    try:
        while not ready():
            assert child.poll() is None, child.communicate()[1][-3000:]
            assert time.time() < deadline, f"the child did not get there within {timeout} s"
            time.sleep(interval)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
