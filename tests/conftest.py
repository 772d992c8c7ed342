"""Test-wide settings: CPU JAX, and XLA's CPU fusion emitters off (MJX kinematics ~100x faster on CPU)."""

import os
import pathlib

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

# A persistent JAX compilation cache for the whole session and the subprocesses it starts (they inherit the
# environment): a program compiled once (the MJX rollouts take minutes on a CPU) is loaded, not recompiled,
# by a later identical compile, e.g. the --resume run of test_experiments.py, and by the next pytest session.
# It lives in pytest's cache directory (.pytest_cache/d/jax_compilation_cache; `pytest --cache-clear` or
# RPL_NO_COMPILATION_CACHE=1 for a cold run); a JAX_COMPILATION_CACHE_DIR set outside wins.
_TESTS_DIR = pathlib.Path(__file__).resolve().parent

if not os.environ.get("RPL_NO_COMPILATION_CACHE") and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _JAX_CACHE = _TESTS_DIR.parent / ".pytest_cache" / "d" / "jax_compilation_cache"
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_JAX_CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")


def pytest_configure(config):
    """Apply the cache settings above even if something imported JAX before this conftest."""
    cache_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not cache_dir or os.environ.get("RPL_NO_COMPILATION_CACHE"):
        return
    import jax

    os.makedirs(cache_dir, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")))


# Test files by their measured cost on the 2-core CI machine (warm compilation cache; 2026-12-19, the files added
# on 2026-12-22 placed by their own timings), heaviest first. With `--dist loadfile --no-loadscope-reorder` (pyproject.toml) the workers take files in this order, so
# the last file to start is a short one; xdist's own order (most tests first) left test_scripted_mjx.py's single
# 150 s test to start last on one worker while the other sat idle. Unlisted files keep their place after these.
_HEAVY_FILES = ("test_experiments.py", "test_env.py", "test_cli_robustness.py", "test_driver_robustness.py",
                "test_scripted_mjx.py", "test_kill_trials.py",
                "test_compare.py", "test_rrf.py", "test_engine.py", "test_gym_env.py", "test_rpl_all.py",
                "test_brax.py", "test_checkpoints.py", "test_env_throughput.py",
                "test_repeatability.py", "test_scripted.py", "test_scripted_stock.py", "test_blas_pin.py",
                "test_plot_runs.py", "test_multigoal.py", "test_baselines.py", "test_c_rollout.py",
                "test_render_play.py", "test_tensorboard.py")


def pytest_collection_modifyitems(session, config, items):
    """Heaviest files first (a stable sort: each file's tests stay together and in their order)."""
    # A renamed or deleted file would silently lose its place in the order: say so instead.
    missing = [name for name in _HEAVY_FILES if not (_TESTS_DIR / name).is_file()]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py: _HEAVY_FILES names {missing}, not in tests/; valid names are "
                                f"the test_*.py files there: {sorted(f.name for f in _TESTS_DIR.glob('test_*.py'))}")
    rank = {name: i for i, name in enumerate(_HEAVY_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
