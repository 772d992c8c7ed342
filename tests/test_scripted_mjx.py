"""Scripted play generated closed loop in KitchenEnv (rpl_jax.scripted_mjx): a few lockstep MJX steps on CPU."""

import jax
import numpy as np
import pytest

from rpl_jax import kitchen_rules as KR
from rpl_jax import play_generation as PG
from rpl_jax import scripted as S
from rpl_jax import scripted_mjx as SM


@pytest.fixture(scope="module")
def env():
    from rpl_jax.env_mjx import KitchenEnv

    return KitchenEnv()


@pytest.fixture(scope="module")
def fns(env):
    return SM.BatchFns(*map(jax.jit, SM.batch_fns(env)))


def test_lockstep_batch_records_kitchenenv_trajectories(env, fns):
    jobs = [(KR.SEQUENCES[0], 11), (KR.SEQUENCES[5], 12)]
    t = 3
    demos, info = SM.run_batch(env, fns, jobs, jax.random.PRNGKey(4), max_steps=t)
    assert info["errors"] == [] and info["steps"] == t  # both worlds stepped together, once per control step
    for demo in demos:
        assert demo.actions.shape == (t, 9) and demo.states.shape == (t, 30) and not demo.success
        # The controller's MjData followed the MJX world: its qpos after step k is the env's next observation
        # up to the observation noise (<= 1e-3 rad robot, 5e-4 x amplitude objects).
        np.testing.assert_allclose(demo.qpos[:-1], demo.states[1:], atol=2e-3)
    # The style of a demo comes from its seed alone: the first action equals the C MuJoCo controller's (same
    # state, same seed), since nothing has moved yet.
    c_demo = S.run_sequence(env.mj_model, *jobs[0], max_steps=1)
    np.testing.assert_allclose(demos[0].actions[0, 7:], c_demo.actions[0, 7:], atol=1e-6)
    # The recorded pairs are KitchenEnv's: replaying the actions from the same reset keys (the MJX gate,
    # `verify_in_mjx`, whose keys are split(PRNGKey(seed), N) as run_batch's) reproduces the states, the first
    # one included: a demo starts at the env's reset observation of its world's key, noise included.
    kept, replayed = PG.verify_in_mjx(jax.jit(PG.mjx_replay(env)), np.stack([d.states for d in demos]),
                                     np.stack([d.actions for d in demos]), np.array([t, t]), [j[0] for j in jobs],
                                     seed=4)
    assert replayed.shape == (2, t, 30) and replayed.dtype == np.float32
    np.testing.assert_allclose(replayed, np.stack([d.states for d in demos]), atol=1e-4)
    np.testing.assert_allclose(replayed[:, 0], np.stack([d.states[0] for d in demos]), atol=1e-6)  # reset obs
    assert kept.shape == (2,) and kept.dtype == bool and not kept.any()  # three steps complete nothing
    # KitchenEnv's reset is the reference initial state as C MuJoCo's is (up to observation noise), except the
    # kettle's quaternion (qpos 26:30): the reference's is not unit length (w = 1.006); KitchenEnv's reset observes
    # it normalised, C MuJoCo only after its first step.
    np.testing.assert_allclose(replayed[0, 0, :26], c_demo.states[0, :26], atol=5e-3)
    q = c_demo.states[0, 26:30]
    np.testing.assert_allclose(replayed[0, 0, 26:30], q / np.linalg.norm(q), atol=5e-3)


def test_a_failing_controller_does_not_hang_the_batch(env, fns, monkeypatch):
    calls = []

    def run_sequence(model, seq, seed, max_steps, sim):
        sim.reset()
        if seed == 1:
            raise ValueError("boom")
        for _ in range(2):
            calls.append(seed)
            sim.step(np.zeros(9))
        return None

    monkeypatch.setattr(S, "run_sequence", run_sequence)
    demos, info = SM.run_batch(env, fns, [(KR.SEQUENCES[0], 1), (KR.SEQUENCES[1], 2)], jax.random.PRNGKey(0),
                               max_steps=2)
    assert len(info["errors"]) == 1 and "boom" in info["errors"][0]
    assert calls == [2, 2] and info["steps"] == 2


def test_generate_play_data_mjx_retries_failed_slots(monkeypatch):
    """Waves: a slot that fails is retried with its next attempt seed; kept demos become PlayData in slot order."""
    waves = []

    def run_batch(env, fns, jobs, key, max_steps):
        waves.append(jobs)
        demos = []
        for seq, seed in jobs:
            ok = seed % 3 == 1 or seq == KR.SEQUENCES[0]  # slot 1 fails at attempt 0, passes at attempt 1
            t = 4 + seed % 2
            demos.append(S.Demo(sequence=seq, seed=seed, states=np.full((t, 30), seed, np.float32),
                                actions=np.zeros((t, 9), np.float32), qpos=np.zeros((t, 30)), success=ok))
        return demos, {"steps": 5, "seconds": 0.1, "step_seconds": 0.05, "errors": []}

    monkeypatch.setattr(SM, "run_batch", run_batch)
    data, report = SM.generate_play_data_mjx(None, None, num=2, seed=0, max_tries=3, max_steps=8)
    # seeds (seed * 1_000_003 + i) * max_tries + attempt, as scripted.generate_play_data draws them
    assert [[s for _, s in w] for w in waves] == [[0, 3], [4]]
    assert report["generated"] == 3 and report["kept"] == 2 and data.num == 2
    assert data.sequences == (KR.SEQUENCES[0], KR.SEQUENCES[1])
    np.testing.assert_array_equal(data.states[:, 0, 0], [0, 4])
    assert data.generator.endswith("+mjx") and report["per_sequence"][",".join(KR.SEQUENCES[1])] == 1
