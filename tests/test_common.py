"""experiments.common's own plumbing: atomic JSON files, the metrics log (appended, a torn last line skipped,
truncated on resume), and the git commit read once per process."""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np

from experiments import common


def test_atomic_files_and_metrics(tmp_path):
    common.write_json(tmp_path / "a.json", {"x": np.float32(1.5), "y": jnp.arange(3), "p": tmp_path})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1.5, "y": [0, 1, 2], "p": str(tmp_path)}
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary left over
    path = tmp_path / "m.jsonl"
    for i in range(4):
        common.append_metrics(path, {"iteration": i, "v": float(i)})
    with open(path, "a") as f:
        f.write('{"iteration": 4, "v"')  # torn by a kill
    assert [r["iteration"] for r in common.read_metrics(path)] == [0, 1, 2, 3]
    common.truncate_metrics(path, 2, key="iteration")
    assert [r["iteration"] for r in common.read_metrics(path)] == [0, 1, 2]
    assert path.read_text().endswith("\n")


def test_git_commit_is_read_once_per_process(monkeypatch):
    """A run that outlasts a commit reports the commit it started from (the drivers ask at start)."""
    from experiments import common

    common.git_commit.cache_clear()
    try:
        monkeypatch.setenv("RPL_COMMIT", "aaa1111")
        assert common.git_commit() == "aaa1111"
        monkeypatch.setenv("RPL_COMMIT", "bbb2222")
        assert common.git_commit() == "aaa1111"
    finally:
        common.git_commit.cache_clear()
