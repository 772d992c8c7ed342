"""The README's bound on the library files one RRF iteration runs: one DAPG iteration of `experiments.rpl` with C
MuJoCo physics (`benchmarks.trace_files`, on synthetic play data and a short RIL) runs at most 8 of them, and neither
MJX engine file (`env_mjx`, `rollout`): the C path shares only the kitchen's rules, the policies and the update."""

from __future__ import annotations

from benchmarks import trace_files

from synthetic import synthetic_play_data  # noqa: E402


def test_one_c_physics_dapg_iteration_runs_at_most_8_library_files(tmp_path):
    dataset = synthetic_play_data(tmp_path / "play.npz")
    extra = [f"--data.dataset={dataset}", f"--data.cache-dir={tmp_path / 'cache'}", "--ril-steps=20",
             "--ril-chunk-steps=20", "--num-steps=40", "--env.episode-length=40", "--physics-threads=2"]
    files = trace_files.trace_in_subprocess("c", "dapg", extra)
    library = trace_files.library_files(files)
    # The profiler saw the iteration: the loop, the update and the C rollout ran.
    assert {"rpl_jax/train.py", "rpl_jax/pg.py", "rpl_jax/c_rollout.py", "rpl_jax/relabel.py"} <= set(library), files
    assert len(library) <= 8, library
    assert not {"rpl_jax/env_mjx.py", "rpl_jax/rollout.py"} & set(library), library
