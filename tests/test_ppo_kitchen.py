"""benchmarks/ppo_kitchen.py's bookkeeping on CPU, so a GPU call does not die on a bug: the sizes it hands
ppo.train, the kitchen it builds, the curve and throughput it records from ppo.train's progress calls, and its
one-line errors. ppo.train itself on the real env is tests/test_brax.py's (docs/brax.md's example at a CPU size)."""

import json
import types

import numpy as np
import pytest

pytest.importorskip("brax")

from benchmarks import ppo_kitchen as P  # noqa: E402


def _args(*argv):
    parsed = {}

    def capture(args, write=None):
        parsed["args"] = args
        return {"curve": []}

    real, P.run = P.run, capture
    try:
        P.main(list(argv))
    finally:
        P.run = real
    return parsed["args"]


def test_sizes_the_example_small_and_flags():
    assert P.ppo_config(_args()) == P.PPO
    small = P.ppo_config(_args("--small", "--num-envs", "4"))
    assert small["num_envs"] == 4 and small["num_timesteps"] == P.SMALL["num_timesteps"]
    assert small["learning_rate"] == P.PPO["learning_rate"]  # the example's PPO settings at every size


def test_kitchen_is_the_pipeline_physics_sized_for_the_batch():
    cfg = P.kitchen_config(_args(), worlds=2048)
    assert (cfg.model.scene, cfg.model.timestep, cfg.model.iterations, cfg.model.ls_iterations) == (
        "stock", 0.008, 8, 16)
    assert cfg.model.max_worlds == 2048 and cfg.reward == "elementwise"


def test_bad_choice_is_one_line_naming_the_choices(capsys):
    with pytest.raises(SystemExit) as e:
        _args("--scene", "kitchen")
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "'stock'" in err and "'edited'" in err


def test_curve_and_throughput_from_progress_calls(monkeypatch, tmp_path):
    """A stand-in ppo.train makes two evaluations 4,000 env steps and 2 s apart: the record holds both rows, the
    success rate, the step completion per step, 2,000 env steps/s between them and the time to the first; the file
    already holds the first row, marked incomplete, when the second evaluation starts."""
    import brax.training.agents.ppo.train as ppo_train

    import rpl_jax.brax_env as BE

    clock = iter([10.0, 11.0, 13.0, 13.5])
    monkeypatch.setattr(P.time, "perf_counter", lambda: next(clock))

    class FakeEnv:
        def __init__(self, config, goal):
            self.kitchen = types.SimpleNamespace(engine="jax", config=config)
            self.goal = goal

    out_path = tmp_path / "ppo.json"

    def fake_train(env, seed, progress_fn, **cfg):
        assert env.goal == "microwave" and cfg["episode_length"] == 4
        progress_fn(0, {"eval/episode_first_success": np.float32(0.0), "eval/episode_step_completion": 0.0})
        partial = json.loads(out_path.read_text())  # a run cut here keeps its curve so far
        assert partial["complete"] is False and len(partial["curve"]) == 1 and partial["compile_s"] == 1.0
        progress_fn(4000, {"eval/episode_first_success": np.float32(0.5), "eval/episode_step_completion": 2.0,
                           "eval/episode_reward": 2.0})
        return None, {"w": np.zeros(2)}, {}

    monkeypatch.setattr(BE, "KitchenBraxEnv", FakeEnv)
    monkeypatch.setattr(ppo_train, "train", fake_train)
    P.main(["--small", "--scene", "edited", "--c-steps", "0", "--out", str(out_path)])
    out = json.loads(out_path.read_text())
    assert [r["env_steps"] for r in out["curve"]] == [0, 4000]
    assert out["curve"][1]["first_success"] == 0.5 and out["curve"][1]["step_completion"] == 0.5
    assert out["compile_s"] == 1.0 and out["train_env_steps_per_s"] == 2000 and out["final_success"] == 0.5
    assert out["physics"]["scene"] == "edited" and "c_mujoco_fk_v1" not in out and out["complete"] is True
    assert out["total_s"] == 3.5
    assert not list(tmp_path.glob("*.tmp"))
