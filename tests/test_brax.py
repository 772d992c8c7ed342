"""KitchenBraxEnv (rpl_jax/brax_env.py): Brax's env interface over KitchenEnv, Brax's training wrappers on it, and
docs/brax.md's PPO example run as written at a CPU size.

MJX compiles dominate (CPU, 2 cores): the file compiles the kitchen's step four times (the unbatched KitchenEnv.step
that the eager checks and the example's rollout share, Brax's wrapped and vmapped step, and ppo.train's training
and eval programs), with XLA's backend optimizations off (quick_compiles); the adapter's resets skip mjx.forward
and compile in seconds.
"""

import math
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax")

from brax.envs.wrappers import training as brax_training  # noqa: E402

from rpl_jax import kitchen_rules as KR  # noqa: E402
from rpl_jax.brax_env import _STATE_FIELDS, KitchenBraxEnv  # noqa: E402
from rpl_jax.env_mjx import KitchenConfig  # noqa: E402

# docs/brax.md's configuration: a one-element goal, "elementwise" reward (for one element, 1 while it is done).
CONFIG = KitchenConfig(reward="elementwise")
GOAL = "microwave"
_STEPS = 3
DOC = Path(__file__).resolve().parents[1] / "docs" / "brax.md"
START, END = "<!-- brax-example:start -->", "<!-- brax-example:end -->"
# The example's sizes for a CPU smoke run (ppo.train: 8 training steps of 2 worlds x 4 steps x 2 minibatches).
CPU_SIZES = {"num_timesteps": 128, "num_envs": 2, "episode_length": 8, "unroll_length": 4, "batch_size": 2,
             "num_minibatches": 2, "num_updates_per_batch": 1, "num_evals": 1, "num_eval_envs": 2}


@pytest.fixture(scope="module", autouse=True)
def quick_compiles():
    """XLA's backend optimizations off for this file's programs (JAX's `jax_disable_most_optimizations`): the
    kitchen's step compiles in about half the time and runs about half as fast, which at these sizes is a fraction
    of a second. The programs compiled here are dropped from the in-memory caches afterwards, so no later test
    reuses an unoptimized one (the persistent cache keys them by their compile options)."""
    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", before)
    jax.clear_caches()


@pytest.fixture(scope="module")
def env():
    return KitchenBraxEnv(CONFIG, goal=GOAL)


@pytest.fixture(scope="module")
def actions():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.uniform(-1, 1, (_STEPS, 9)), jnp.float32)


def _assert_tree_close(a, b, atol=1e-6):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=atol), a, b)


def test_interface(env):
    assert (env.observation_size, env.action_size, env.backend) == (60, 9, "mjx")
    assert math.isclose(env.dt, 0.08)
    assert env.kitchen.config.episode_length > 10**8  # Brax's EpisodeWrapper owns the time limit
    assert env.unwrapped is env


def test_reset_and_step_equal_kitchen_env(env, actions):
    """Obs = KitchenEnv's obs["state"] ++ obs["goal"], reward, done and metrics as KitchenEnv's for the same key
    and actions; the reset's physics state (all mjx.step reads) is KitchenEnv.reset's."""
    key = jax.random.PRNGKey(7)
    state = env.reset(key)

    def kitchen_reset(k):  # KitchenEnv.reset's outputs, less the derived fields of its data
        s = env.kitchen.reset(k, env.goal)
        return s.obs, s.reward, s.done, s.metrics, s.info, {f: getattr(s.data, f) for f in _STATE_FIELDS}

    obs, reward, done, metrics, info, physics = jax.jit(kitchen_reset)(key)
    assert state.obs.shape == (60,) and state.obs.dtype == jnp.float32
    assert state.reward.shape == () and state.done.shape == ()
    _assert_tree_close(state.obs, jnp.concatenate([obs["state"], obs["goal"]]))
    np.testing.assert_array_equal(state.obs[30:], KR.make_goal(GOAL).state)
    _assert_tree_close((state.reward, state.done), (reward, done))
    _assert_tree_close({k: state.metrics[k] for k in metrics if k != "overflow_bits"},
                       {k: v for k, v in metrics.items() if k != "overflow_bits"})
    _assert_tree_close({k: state.pipeline_state.info[k] for k in info}, info)
    _assert_tree_close({f: getattr(state.pipeline_state.data, f) for f in _STATE_FIELDS}, physics)
    np.testing.assert_array_equal(state.info["rng"], info["rng"])

    # KitchenEnv's own chain from that state: env._jit_step is KitchenEnv.step, jitted, which the eager env.step
    # also runs (one compile for both).
    reference = state.pipeline_state
    for t in range(_STEPS):
        state = env.step(state, actions[t])
        reference = env._jit_step(reference, actions[t])
        assert state.obs.shape == (60,)
        _assert_tree_close(state.obs, jnp.concatenate([reference.obs["state"], reference.obs["goal"]]))
        _assert_tree_close((state.reward, state.done), (reference.reward, reference.done))
        _assert_tree_close({k: state.metrics[k] for k in ("success", "step_completion", "invalid")},
                           {k: reference.metrics[k] for k in ("success", "step_completion", "invalid")})
        assert float(state.done) == 0.0  # no time limit of its own
    assert set(state.metrics) >= {"success", "first_success", "step_completion", "invalid", "element/microwave"}
    assert "overflow_bits" not in state.metrics


def test_brax_wrappers_time_limit_and_auto_reset(env, actions):
    """brax.envs.wrappers.training.wrap (vmap, EpisodeWrapper, AutoResetWrapper): the episode ends at Brax's
    episode_length as a truncation, and the auto-reset restores physics and control reference together (the same
    action from the restored start gives the same true qpos as the first step did), with fresh observation noise."""
    wrapped = brax_training.wrap(env, episode_length=2)
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    state = reset(jax.random.split(jax.random.PRNGKey(1), 2))
    a = jnp.stack([actions[0]] * 2)
    s1 = step(state, a)
    s2 = step(s1, jnp.stack([actions[1]] * 2))
    np.testing.assert_array_equal(s1.done, [0, 0])
    np.testing.assert_array_equal(s2.done, [1, 1])
    np.testing.assert_array_equal(s2.info["truncation"], [1, 1])  # a timeout, not a termination
    _assert_tree_close(s2.obs, state.obs)  # auto-reset: back to the first observation
    s3 = step(s2, a)
    np.testing.assert_array_equal(s3.info["steps"], [1, 1])
    _assert_tree_close(s3.pipeline_state.data.qpos, s1.pipeline_state.data.qpos)
    assert not np.allclose(s3.obs[:, :30], s1.obs[:, :30], rtol=0, atol=1e-7)  # the noise key ran on
    np.testing.assert_array_equal(s3.pipeline_state.info["step"], [1, 1])


def doc_example() -> str:
    """docs/brax.md's ```python block between the example markers, its sizes cut to CPU_SIZES."""
    text = DOC.read_text()
    assert START in text and END in text, f"docs/brax.md has no {START} ... {END} block"
    match = re.search(r"```python\n(.*?)```", text.split(START, 1)[1].split(END, 1)[0], re.DOTALL)
    assert match, f"the {START} ... {END} block of docs/brax.md holds no ```python code block"
    code = match.group(1)
    for name, value in CPU_SIZES.items():
        code, n = re.subn(rf"\b{name}(\s*=\s*)[0-9_]+", rf"{name}\g<1>{value}", code)
        assert n == 1, f"docs/brax.md's example sets {name} {n} times (this test cuts it to {value}: once)"
    return code


def test_doc_example_ppo_train_smoke(env, monkeypatch, capsys):
    """docs/brax.md's example at a CPU size: ppo.train finishes with finite params and eval metrics, and the
    trained policy steps the env (eagerly: the compiled step of test_reset_and_step_equal_kitchen_env)."""
    import rpl_jax.brax_env

    def same_env(config=KitchenConfig(), goal=None):  # the fixture's env, whose compiled step the other tests made
        assert (config, goal) == (CONFIG, GOAL), "docs/brax.md's env differs from this file's CONFIG, GOAL"
        return env

    monkeypatch.setattr(rpl_jax.brax_env, "KitchenBraxEnv", same_env)
    namespace = {"__name__": "brax_doc_example"}
    exec(compile(doc_example(), str(DOC), "exec"), namespace)  # noqa: S102 (running the example is the test)
    metrics, params, state = namespace["metrics"], namespace["params"], namespace["state"]
    for name in ("eval/episode_reward", "eval/episode_success", "eval/episode_first_success",
                 "eval/avg_episode_length", "training/policy_loss", "training/v_loss"):
        assert np.isfinite(float(metrics[name])), name
    assert float(metrics["eval/avg_episode_length"]) == CPU_SIZES["episode_length"]
    assert 0 <= float(metrics["eval/episode_reward"]) <= CPU_SIZES["episode_length"]
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
    assert state.obs.shape == (60,) and int(state.pipeline_state.info["step"]) == CPU_SIZES["episode_length"]
    assert "microwave open at the end:" in capsys.readouterr().out


def test_import_rpl_jax_needs_no_brax():
    """`import rpl_jax` (and its env) never imports brax; rpl_jax.brax_env without brax says what to install."""
    code = (
        "import sys; sys.modules['brax'] = None\n"
        "import rpl_jax; rpl_jax.KitchenEnv\n"
        "assert 'brax.envs' not in sys.modules\n"
        "try:\n"
        "    import rpl_jax.brax_env\n"
        "except ImportError as e:\n"
        "    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "pip install 'rpl_jax[brax]'" in out.stdout
