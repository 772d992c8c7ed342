"""FrankaKitchenMJXVectorEnv: FrankaKitchen-v1's spaces, numpy batches, parity with FrankaKitchen-v1,
next-step autoreset, make_vec by id, task-name errors.

Every env here has one configuration (num_envs=2, noise off, the default tasks), so the jitted program is
compiled once for the file (gym_env._programs is cached per configuration; max_episode_steps is an argument).
"""

import gymnasium
import numpy as np
import pytest
from gymnasium.vector.utils import batch_space

from rpl_jax import gym_env, kitchen_c
from rpl_jax.gym_env import ENV_ID, FrankaKitchenMJXVectorEnv

TASKS = list(gym_env.TASKS)  # FrankaKitchen-v1's default, all seven, as make_reference_env builds it
NOISE_OFF = dict(robot_noise_ratio=0.0, object_noise_ratio=0.0)
# Our default physics (edited collision geoms, 0.008 s x 10 substeps) vs FrankaKitchen-v1's (stock model,
# 0.002 s x 40): after 3 steps of free arm motion the qpos differ by ~1e-3 (the gap grows with the rollout:
# test_env.py allows 0.05 over 100+ steps), so 5e-3 tolerates the integrators but not a wrong control law,
# observation layout or action order (one step moves a joint by up to 0.1 rad).
_PARITY_TOL = 5e-3
_STEPS = 3


@pytest.fixture(scope="module")
def envs():
    env = FrankaKitchenMJXVectorEnv(2, tasks_to_complete=TASKS, seed=0, **NOISE_OFF)
    yield env
    env.close()


@pytest.fixture(scope="module")
def reference():
    env = kitchen_c.make_reference_env(**NOISE_OFF)
    yield env
    env.close()


@pytest.fixture(scope="module")
def actions():
    return np.stack([kitchen_c.smooth_random_actions(seed, _STEPS) for seed in (1, 2)], axis=1)  # [T, 2, 9]


def _qpos(obs: np.ndarray) -> np.ndarray:
    """[..., 59] noiseless observation (robot qpos, qvel, object qpos, qvel) -> [..., 30] qpos."""
    return np.concatenate([obs[..., :9], obs[..., 18:39]], axis=-1)


def test_spaces_equal_franka_kitchen(envs, reference):
    assert envs.single_observation_space == reference.observation_space
    assert envs.single_action_space == reference.action_space
    assert envs.observation_space == batch_space(reference.observation_space, 2)
    assert envs.action_space == batch_space(reference.action_space, 2)
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP


def test_reset_step_numpy_batches(envs, actions):
    obs, info = envs.reset(seed=0)
    assert obs in envs.observation_space
    assert obs["observation"].shape == (2, 59) and obs["observation"].dtype == np.float64
    assert set(obs["achieved_goal"]) == set(TASKS) and obs["achieved_goal"]["kettle"].shape == (2, 7)
    np.testing.assert_array_equal(obs["desired_goal"]["microwave"], [[-0.75], [-0.75]])
    assert sorted(info["tasks_to_complete"][0]) == sorted(TASKS) and info["_tasks_to_complete"].all()
    assert list(info["step_task_completions"]) == [[], []]
    obs, reward, terminated, truncated, info = envs.step(actions[0])
    assert obs in envs.observation_space
    for x, dtype in ((reward, np.float64), (terminated, np.bool_), (truncated, np.bool_)):
        assert isinstance(x, np.ndarray) and x.shape == (2,) and x.dtype == dtype
    np.testing.assert_array_equal(reward, 0.0)  # nothing is reached in one step from the start
    assert not terminated.any() and not truncated.any()
    assert set(info) >= {"tasks_to_complete", "step_task_completions", "episode_task_completions", "invalid"}


def test_parity_with_franka_kitchen(envs, reference, actions):
    obs, _ = envs.reset(seed=0)
    ref_obs, _ = reference.reset(seed=0)
    # The start agrees but for the kettle's quaternion (obs 35:39): INIT_QPOS's has norm 1.006, which MJX's
    # reset normalizes and C MuJoCo keeps until its first step normalizes it too.
    keep = np.r_[0:35, 39:59]
    np.testing.assert_allclose(obs["observation"][0, keep], ref_obs["observation"][keep], atol=1e-6)
    ours, theirs = [], []
    for a in actions:
        obs, *_ = envs.step(a)
        ref_obs, *_ = reference.step(a[0])
        ours.append(_qpos(obs["observation"]))
        theirs.append(_qpos(ref_obs["observation"]))
        np.testing.assert_allclose(theirs[-1], reference.unwrapped.data.qpos, atol=1e-12)  # the layout
    err = np.abs(np.stack(ours)[:, 0] - np.stack(theirs)).max()  # over [T, 30] qpos, robot and objects
    assert err < _PARITY_TOL, err
    for task in TASKS:  # achieved_goal reads the qpos entries that FrankaKitchen-v1's does
        np.testing.assert_allclose(obs["achieved_goal"][task][0], ref_obs["achieved_goal"][task],
                                   atol=_PARITY_TOL)
    # world 1 got other actions and went elsewhere: the worlds are independent
    assert np.abs(np.stack(ours)[:, 1] - np.stack(ours)[:, 0]).max() > _PARITY_TOL


def test_next_step_autoreset_and_partial_reset(actions):
    env = FrankaKitchenMJXVectorEnv(2, tasks_to_complete=TASKS, max_episode_steps=2, **NOISE_OFF)
    start, _ = env.reset(seed=[3, 4])
    env.step(actions[0])
    _, reward, terminated, truncated, _ = env.step(actions[1])
    assert truncated.all() and not terminated.any()
    obs, reward, terminated, truncated, info = env.step(actions[2])  # actions ignored: both worlds reset
    np.testing.assert_allclose(obs["observation"], start["observation"], atol=1e-6)
    assert not reward.any() and not terminated.any() and not truncated.any()
    assert sorted(info["tasks_to_complete"][1]) == sorted(TASKS)
    moved, *_ = env.step(actions[0])
    obs, _ = env.reset(options={"reset_mask": np.array([False, True])})
    np.testing.assert_allclose(obs["observation"][0], moved["observation"][0], atol=1e-6)  # kept
    np.testing.assert_allclose(obs["observation"][1], start["observation"][1], atol=1e-6)  # reset


def test_make_vec_by_id(envs):
    vec = gymnasium.make_vec(ENV_ID, num_envs=2, tasks_to_complete=TASKS, **NOISE_OFF)
    assert isinstance(vec.unwrapped, FrankaKitchenMJXVectorEnv)
    assert vec.unwrapped.max_episode_steps == 280  # FrankaKitchen-v1's time limit, from the registration
    assert vec.unwrapped._advance is envs._advance  # the same compiled program
    obs, _ = vec.reset(seed=1)
    assert obs in vec.observation_space


def test_bad_task_name():
    with pytest.raises(ValueError, match="valid tasks: 'bottom burner'.*'kettle'") as err:
        FrankaKitchenMJXVectorEnv(2, tasks_to_complete=["microwave", "toaster"])
    assert "'toaster'" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="valid tasks"):
        gym_env.parse_tasks([])


def test_velocity_noise_is_the_references(reference):
    """The observation's velocity noise amplitudes (kitchen_rules.Rules.vel_noise, the one copy) are
    FrankaKitchen-v1's: robot ratio x vel_noise_amp[:9], object ratio x vel_noise_amp[9:]."""
    from rpl_jax.kitchen_rules import Rules

    ref = reference.unwrapped
    amp = ref.robot_env.robot_vel_noise_amp
    rules = Rules(np, 30, 0.01, 0.0005)
    np.testing.assert_allclose(rules.vel_noise, np.concatenate([0.01 * amp[:9], 0.0005 * amp[9:]]))
    assert rules.vel_noise[:9].max() > 0  # a real amplitude, not zeros
    qvel, u = np.zeros(29), np.ones(29)
    np.testing.assert_allclose(rules.observe_velocity(qvel, u), rules.vel_noise)
