"""Synthetic play data for the driver tests: random walks near the kitchen's initial pose, in the play-data format."""

from pathlib import Path

import numpy as np

from rpl_jax import goals as G
from rpl_jax.play_data import PlayData, save_play_data


def write_random_walk_play(path: Path, num: int, horizon: int, step: float, seed: int = 0) -> Path:
    """`num` full-length demos of `horizon` steps: states a random walk of `step` per step from INIT_QPOS, actions
    uniform in [-1, 1], sequences the first `num` of the 23 (cycled). Writes and returns `path`."""
    rng = np.random.default_rng(seed)
    states = np.asarray(G.INIT_QPOS, np.float32) + np.cumsum(step * rng.standard_normal((num, horizon, 30)), 1)
    actions = rng.uniform(-1, 1, (num, horizon, 9)).astype(np.float32)
    data = PlayData(states=states.astype(np.float32), actions=actions, lengths=np.full(num, horizon, np.int32),
                    sequences=tuple(G.SEQUENCES[i % len(G.SEQUENCES)] for i in range(num)),
                    generator="test-synthetic", seed=seed)
    save_play_data(path, data)
    return path
