"""experiments.datasets: the play-data cache (generated once), the play physics choice and its MJX route, and
stock-scene play made in C MuJoCo; the generators are replaced by fakes, so no play is simulated and no MJX
program is built."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from experiments import datasets
from rpl_jax import play_data

from synthetic import synthetic_play_data  # noqa: E402


def test_play_data_cache_generates_once(tmp_path, monkeypatch):
    from rpl_jax import play_generation

    calls = []
    src = synthetic_play_data(tmp_path / "src.npz", num=2, horizon=20)

    def fake_generate(num, seed, **kwargs):
        calls.append((num, seed))
        return play_data.load_play_data(src), {"kept": 2, "generated": 3}

    monkeypatch.setattr(play_generation, "generate_play_data", fake_generate)
    logs = []
    a, path_a = datasets.load_or_generate_play_data(None, 2, 7, tmp_path / "cache", log=logs.append)
    b, path_b = datasets.load_or_generate_play_data(None, 2, 7, tmp_path / "cache", log=logs.append)
    assert calls == [(2, 7)] and path_a == path_b and len(logs) == 1
    assert np.array_equal(a.states, b.states) and datasets.play_data_version(a) == datasets.play_data_version(b)
    assert [p.name for p in Path(path_a).parent.iterdir()] == [Path(path_a).name]


def test_play_physics_choice_and_mjx_route(tmp_path, monkeypatch):
    """`--data.physics`: bad names fail in one line naming the choices; "auto" is C MuJoCo on a CPU; "mjx" makes
    play closed loop in KitchenEnv and then gates it by replay, cached apart from the C-made play."""
    from experiments.datasets import DataConfig
    from rpl_jax import play_generation, scripted_mjx

    with pytest.raises(ValueError, match=r"--data.physics must be one of \['auto', 'mjx', 'c'\]"):
        DataConfig(physics="gpu")
    assert datasets.resolve_play_physics("auto") == "c"  # the tests run on CPU
    src = play_data.load_play_data(synthetic_play_data(tmp_path / "src.npz", num=3, horizon=20))
    calls = []

    def fake_mjx(env, fns, num, seed, log=print, **kwargs):
        calls.append(("generate", num, seed))
        return src, {"kept": 3, "generated": 3}

    def fake_gate(replay, data, seed=0):
        calls.append(("gate", seed))
        kept = np.array([True, False, True])
        return play_data.PlayData(states=data.states[kept], actions=data.actions[kept], lengths=data.lengths[kept],
                                  sequences=[q for q, k in zip(data.sequences, kept) if k],
                                  generator=data.generator, seed=data.seed), kept

    monkeypatch.setattr(scripted_mjx, "generate_play_data_mjx", fake_mjx)
    monkeypatch.setattr(play_generation, "mjx_gated", fake_gate)
    # No model build needed here: the env only has to be something the drivers can wrap (vmap, jit) lazily.
    monkeypatch.setattr("rpl_jax.env_mjx.KitchenEnv",
                        lambda *a, **k: SimpleNamespace(reset=lambda key: key, step=lambda s, a: s))
    logs = []
    data, path = datasets.load_or_generate_play_data(None, 3, 5, tmp_path / "cache", log=logs.append, physics="mjx")
    assert calls == [("generate", 3, 5), ("gate", 6)] and data.num == 2
    assert "-mjx-seed5-num3" in Path(path).name and "2 after the KitchenEnv replay gate" in logs[-1]
    assert datasets.play_data_cache_path(3, 5, tmp_path / "cache", "c") != Path(path)


def test_stock_scene_play_is_made_in_c_on_the_stock_model(tmp_path, monkeypatch):
    """--data.scene stock: generated play comes from the C generator on the stock model, under its own cache key."""
    import rpl_jax.play_generation as generation

    calls = []

    def fake_generate(num, seed, physics, verify_mjx=False, log=None, scene="edited", mjx=None):
        calls.append((physics, verify_mjx, scene, mjx))
        return generation.generate_play_data(1, seed, max_tries=1)[0], {"kept": 1, "generated": 1}

    monkeypatch.setattr(generation, "generate", fake_generate)
    _, path = datasets.load_or_generate_play_data(None, 1, 0, tmp_path, log=lambda *_: None, physics="mjx",
                                                scene="stock")
    assert calls == [("c", False, "stock", None)]
    assert path.endswith("-stock-seed0-num1.npz") and path != str(datasets.play_data_cache_path(1, 0, tmp_path, "c"))
