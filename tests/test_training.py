"""experiments.training: the RIL initialisation's cache entry appears whole, a concurrent run's entry is kept, and
the folders that killed runs leave are replaced or removed (a tiny RIL on synthetic play data, no physics)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from experiments import common, datasets, rpl, training

from synthetic import synthetic_play_data  # noqa: E402


def test_ril_cache_entry_appears_whole_and_a_concurrent_winner_is_kept(tmp_path, monkeypatch):
    # Runs started together all miss the RIL cache; each trains into its own staging folder and the first to
    # finish publishes (an orbax folder shared by two writers crashed both, 2026-12-13 on the GPU).
    synthetic_play_data(tmp_path / "play.npz", num=3, horizon=40)
    relay, _, _, _ = datasets.load_relay_data(datasets.DataConfig(dataset=str(tmp_path / "play.npz"),
                                                                    cache_dir=str(tmp_path / "c")), log=lambda *_: None)
    config = dataclasses.replace(rpl.PRESETS["tiny"], ril_steps=4, ril_chunk_steps=2, progress=False,
                                 data=datasets.DataConfig(cache_dir=str(tmp_path / "cache")))
    logs = []
    params, where = training.ril_initialisation(config, relay, "v1", log=logs.append)
    cache = Path(where)
    assert common.checkpoint_meta(cache / "checkpoints") is not None
    assert [p.name for p in cache.parent.iterdir()] == [cache.name]  # no staging folder left
    again, _ = training.ril_initialisation(config, relay, "v1", log=logs.append)
    assert "from the cache" in logs[-1]
    jax.tree.map(np.testing.assert_array_equal, params, again)

    # Another process publishes the same entry while this one trains: its entry is kept, ours dropped.
    real = training.train_imitation

    def racing(*args, run_dir, **kw):
        out = real(*args, run_dir=run_dir, **kw)
        shutil.copytree(run_dir, Path(run_dir).parent / Path(run_dir).name[1:].rsplit(".", 2)[0])
        return out

    monkeypatch.setattr(training, "train_imitation", racing)
    seed1 = dataclasses.replace(config, seed=1)
    _, where1 = training.ril_initialisation(seed1, relay, "v1", log=logs.append)
    assert "another run cached the same RIL first" in logs[-1]
    assert sorted(p.name for p in cache.parent.iterdir()) == sorted([cache.name, Path(where1).name])

    # A folder left by a killed run (no complete checkpoint) is replaced.
    monkeypatch.setattr(training, "train_imitation", real)
    seed2 = dataclasses.replace(config, seed=2)
    key = common.config_hash(seed2.ril, seed2.policy, seed2.data.w_low, seed2.data.w_high, seed2.ril_steps,
                             seed2.ril_chunk_steps, seed2.seed)
    stale = cache.parent / f"v1-{key}"
    (stale / "checkpoints" / "000000000002.orbax-checkpoint-tmp").mkdir(parents=True)
    # So are the staging folders of killed runs (a pid no process has); a live process's staging folder is kept.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (cache.parent / f".v1-{key}.{dead.pid}.0123abcd" / "checkpoints").mkdir(parents=True)
    live = cache.parent / f".v1-{key}.{os.getppid()}.4567cdef"
    live.mkdir()
    _, where2 = training.ril_initialisation(seed2, relay, "v1", log=logs.append)
    assert Path(where2) == stale and common.checkpoint_meta(stale / "checkpoints") is not None
    assert [p for p in cache.parent.iterdir() if p.name.startswith(".")] == [live]


def test_a_resume_placeholder_has_the_checkpoints_shapes_and_ril_source(tmp_path):
    # A one-goal run's resume needs no RIL: its checkpoint holds the whole state. The placeholder takes the
    # checkpoint's own policy sizes (a --ril-checkpoint's may differ from --policy) and keeps the RIL source.
    from rpl_jax.networks import PolicyConfig, init_hierarchical

    run = tmp_path / "run"
    assert training.resume_placeholder(run, resume=True) is None  # nothing to resume
    small = init_hierarchical(jax.random.PRNGKey(1), PolicyConfig(hidden=(16, 8)))
    common.save_policy(run / "checkpoints", 3, small, common.policy_meta(small, ril_init="cache/ril/x", iteration=3))
    assert training.resume_placeholder(run, resume=False) is None
    params, source = training.resume_placeholder(run, resume=True)
    assert source == "cache/ril/x"
    assert jax.tree.structure(params) == jax.tree.structure(small)
    assert [x.shape for x in jax.tree.leaves(params)] == [x.shape for x in jax.tree.leaves(small)]
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(params))
