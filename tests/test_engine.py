"""MJX engine choice (JAX / Warp), the stock scene option, Warp's capacity checks and the quiet mjx import.

CI has no GPU: engine resolution, the error paths and the overflow logic are tested here on the JAX engine and with
a stand-in physics; the real Warp engine runs on the CPU (`RPL_WARP_ON_CPU`) for a few steps where warp-lang is
installed, against C MuJoCo on the same MjModel, with an undersized contact pool that must be caught.
"""

import dataclasses
import importlib.util
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rpl_jax import engine as E
from rpl_jax import kitchen_c, kitchen_model
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

KMC = kitchen_model.KitchenModelConfig
HAS_WARP = importlib.util.find_spec("warp") is not None


def test_resolve_engine():
    assert E.resolve_engine("jax", backend="gpu") == "jax"
    assert E.resolve_engine("auto", backend="cpu") == "jax"
    assert E.resolve_engine("auto", backend="gpu") == ("warp" if E.warp_installed() else "jax")
    with pytest.raises(ValueError, match=r"engine must be one of \['auto', 'jax', 'warp'\]"):
        E.resolve_engine("cuda")


def test_warp_without_gpu_is_one_line_error(monkeypatch):
    monkeypatch.delenv(E.WARP_ON_CPU_ENV_VAR, raising=False)
    with pytest.raises(ValueError) as err:
        E.resolve_engine("warp", backend="cpu")
    msg = str(err.value)
    assert "\n" not in msg
    assert ("needs a CUDA GPU" in msg and E.WARP_ON_CPU_ENV_VAR in msg) if E.warp_installed() else "warp-lang" in msg


def test_warp_without_warp_names_the_install(monkeypatch):
    monkeypatch.setattr(E, "warp_installed", lambda: False)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[warp\]'"):
        E.resolve_engine("warp", backend="gpu")


def test_model_config_validation():
    for bad, match in ((dict(engine="cuda"), "engine must be one of"), (dict(scene="full"), "scene must be one of"),
                       (dict(max_worlds=0), "max_worlds must be >= 1"),
                       (dict(contacts_per_world=0), "contacts_per_world must be >= 1"),
                       (dict(warp_graph_mode="graph"), r"warp_graph_mode must be one of \['warp', 'jax', 'none'")):
        with pytest.raises(ValueError, match=match):
            KMC(**bad)


def test_stock_scene_model_and_jax_engine_error():
    stock = kitchen_model.build_model(KMC(scene="stock", timestep=0.004, iterations=7, ls_iterations=9))
    ref = kitchen_model.load_stock_model()
    assert (stock.nq, stock.nv, stock.nu, stock.ngeom) == (ref.nq, ref.nv, ref.nu, ref.ngeom)  # unedited
    assert (stock.opt.timestep, stock.opt.iterations, stock.opt.ls_iterations) == (0.004, 7, 9)
    # On the JAX engine the stock-scene env serves C MuJoCo only (its mj_model, rules and judge); anything that
    # would step it in MJX, and a CLI whose physics is MJX, is the one-line error.
    env = KitchenEnv(KitchenConfig(model=KMC(scene="stock", engine="jax")))
    assert env.mj_model.ngeom == ref.ngeom
    for use in (lambda: env.mjx_model, lambda: env.reset(jax.random.PRNGKey(0))):
        with pytest.raises(ValueError, match="scene='stock' needs engine='warp'"):
            use()
    with pytest.raises(ValueError, match="scene='stock' needs engine='warp'"):
        E.check_engines(KitchenConfig(model=KMC(scene="stock", engine="jax")))
    E.check_engines(KitchenConfig(model=KMC(scene="stock", engine="jax")), mjx=False)


def test_capacity_message_names_the_setting():
    msg = E.capacity_message(E.NARROWPHASE | E.ITERATIONS)
    assert "contacts (naconmax)" in msg and "contacts_per_world" in msg and "\n" not in msg
    assert "constraints_per_world" in E.capacity_message(E.NEFC)


def test_mjx_import_prints_nothing():
    """Importing the env must not print mujoco.mjx's "Failed to import warp" lines (nor anything else), here with
    warp made unimportable; the Warp engine then reports itself as not installed."""
    code = ("import sys; sys.modules['warp'] = None\n"
            "import rpl_jax.env_mjx\nfrom rpl_jax import engine\nprint('warp', engine.warp_installed())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"}, check=True, timeout=300)
    assert "Failed to import" not in out.stdout + out.stderr
    assert out.stdout == "warp False\n"


@pytest.fixture(scope="module")
def jax_env():
    return KitchenEnv(KitchenConfig(model=KMC(engine="jax"), robot_noise_ratio=0.0, object_noise_ratio=0.0))


def test_overflow_marks_world_invalid_and_frozen(jax_env):
    """An overflow bit from the physics (stand-in for Warp's) freezes the world and marks it invalid/overflow;
    an iteration-limit bit is only counted."""
    env = jax_env
    flags = {"bits": 0}

    def physics(data, ctrl):  # moves the arm a little; no contact solve to compile
        return data.replace(qpos=data.qpos.at[:9].add(0.01), ctrl=ctrl), jnp.asarray(flags["bits"], jnp.int32)

    env2 = KitchenEnv.__new__(KitchenEnv)
    env2.__dict__.update(env.__dict__)
    env2.physics = physics
    @jax.jit
    def step(state, action, bits):
        flags["bits"] = bits  # read by the stand-in physics while tracing
        return env2.step(state, action)

    state = jax.jit(env2.reset)(jax.random.PRNGKey(0))
    action = jnp.full((9,), 0.5)
    s1 = step(state, action, E.ITERATIONS)
    assert float(s1.metrics["solver_limit"]) == 1.0 and float(s1.metrics["invalid"]) == 0.0
    assert float(s1.metrics["overflow"]) == 0.0
    assert not np.allclose(np.asarray(s1.data.qpos), np.asarray(state.data.qpos))
    s2 = step(s1, action, E.NARROWPHASE)
    assert float(s2.metrics["overflow"]) == 1.0 and float(s2.metrics["invalid"]) == 1.0 and float(s2.done) == 1.0
    np.testing.assert_array_equal(np.asarray(s2.data.qpos), np.asarray(s1.data.qpos))  # frozen
    np.testing.assert_array_equal(np.asarray(s2.data.qvel), np.asarray(s1.data.qvel))
    assert int(s1.metrics["overflow_bits"]) == 0  # the iteration bit is not a capacity bit
    assert int(s2.metrics["overflow_bits"]) == E.NARROWPHASE
    s3 = step(s2, action, E.NEFC)
    assert float(s3.metrics["overflow"]) == 1.0 and float(s3.metrics["invalid"]) == 1.0  # sticky
    assert int(s3.metrics["overflow_bits"]) == E.NARROWPHASE | E.NEFC  # OR-ed over the episode


def test_overflow_bits_reach_the_evaluation_and_the_progress_line(capsys):
    """score_worlds reports the fraction of overflowed worlds and the OR of their bits; the host's scalars OR the
    bits (not average them), and the progress bar prints one line per new kind of overflow, naming the setting."""
    from experiments import common
    from rpl_jax.rollout import score_worlds

    t, k, r = 3, 2, 2
    ones = jnp.ones((t, k * r))
    bits = jnp.zeros((t, k * r)).at[-1, 1].set(E.NARROWPHASE).at[-1, 3].set(E.NEFC)
    m = score_worlds(ones, ones, ones, ones * 0, k, r, None, bits)
    assert float(m["eval/overflow"]) == 0.5 and int(m["eval/overflow_bits"]) == E.NARROWPHASE | E.NEFC
    assert float(score_worlds(ones, ones, ones, ones * 0, k, r)["eval/overflow"]) == 0.0
    host = common.scalars({"a/overflow_bits": jnp.asarray([E.NEFC, E.NARROWPHASE, 0.0]), "b": jnp.asarray([1.0, 2.0])})
    assert host == {"a/overflow_bits": float(E.NEFC | E.NARROWPHASE), "b": 1.5}
    bar = common.Progress(3, "t")
    bar.update(1, {"eval/overflow_bits": float(E.NARROWPHASE)})
    bar.update(1, {"eval/overflow_bits": float(E.NARROWPHASE)})  # said once
    bar.update(1, {"eval/overflow_bits": float(E.NARROWPHASE | E.NEFC)})  # the new bit only
    bar.close()
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("warning:")]
    assert len(lines) == 2, lines
    assert "contacts (naconmax)" in lines[0] and "contacts_per_world" in lines[0]
    assert "constraint rows" in lines[1] and "contacts (naconmax)" not in lines[1]


def test_too_many_worlds_for_the_warp_pool_is_one_line(jax_env):
    from rpl_jax import kitchen_rules as KR
    from rpl_jax.networks import PolicyConfig, init_hierarchical
    from rpl_jax.rollout import evaluate

    env = KitchenEnv.__new__(KitchenEnv)
    env.__dict__.update(jax_env.__dict__)
    env.engine = "warp"  # the check only; nothing is stepped
    env.config = dataclasses.replace(env.config, model=dataclasses.replace(env.config.model, max_worlds=4))
    env.check_worlds(4)
    params = init_hierarchical(jax.random.PRNGKey(0), PolicyConfig(hidden=(8,)))
    goals = KR.stack_goals([KR.make_goal("kettle")] * 3)
    with pytest.raises(ValueError, match=r"6 worlds in one call exceed KitchenModelConfig.max_worlds=4 .*"
                                         r"--env.model.max-worlds"):
        evaluate(env, params, jax.random.PRNGKey(1), goals, num_rollouts=2, num_steps=2)
    jax_env.check_worlds(10**6)  # the JAX engine has no pool


def _batched_rollout(env, actions, batch):
    def run(key):
        s = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(s, a):
            s = jax.vmap(env.step)(s, jnp.broadcast_to(a, (batch, 9)))
            return s, (s.data.qpos, s.metrics["invalid"], s.metrics["overflow"], s.metrics["solver_limit"])

        return jax.lax.scan(body, s, actions)[1]

    return jax.jit(run)(jax.random.PRNGKey(0))


@pytest.mark.skipif(not HAS_WARP, reason="warp-lang not installed (pip install -e '.[test,warp]')")
def test_warp_engine_on_cpu(monkeypatch):
    """MJX's Warp engine (MuJoCo Warp on the CPU) steps the kitchen as C MuJoCo does on the same MjModel, and an
    undersized contact pool is caught: every world is marked overflowed and invalid, and stays finite."""
    monkeypatch.setenv(E.WARP_ON_CPU_ENV_VAR, "1")
    batch, steps = 2, 4
    cfg = KitchenConfig(model=KMC(engine="warp", max_worlds=batch), robot_noise_ratio=0.0, object_noise_ratio=0.0)
    env = KitchenEnv(cfg)
    assert env.engine == "warp" and env.naconmax == 64 * batch
    actions = jnp.asarray(kitchen_c.scripted_contact_actions("slide", steps), jnp.float32)
    qpos, invalid, overflow, _ = _batched_rollout(env, actions, batch)
    ref = kitchen_c.CKitchen(env.mj_model).rollout(np.asarray(actions))
    for b in range(batch):
        assert np.abs(np.asarray(qpos[:, b]) - ref).max() < 5e-3
    assert float(invalid.max()) == 0.0 and float(overflow.max()) == 0.0
    # One contact slot per world: the resting kettle alone needs more.
    small = KitchenEnv(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, contacts_per_world=1)))
    qpos, invalid, overflow, _ = _batched_rollout(small, actions, batch)
    assert float(overflow[-1].min()) == 1.0 and float(invalid[-1].min()) == 1.0
    assert np.isfinite(np.asarray(qpos)).all()


@pytest.mark.skipif(not HAS_WARP, reason="warp-lang not installed (pip install -e '.[test,warp]')")
def test_warp_console_output_is_off_unless_asked(monkeypatch):
    """warp-lang's banner and per-module load lines (~40 on a first call) are info-level: quiet_warp raises the
    threshold to warnings, RPL_WARP_VERBOSE=1 keeps them."""
    import warp

    monkeypatch.setattr(warp.config, "log_level", warp.LOG_INFO)
    monkeypatch.delenv(E.WARP_VERBOSE_ENV_VAR, raising=False)
    E.quiet_warp()
    assert warp.config.log_level == warp.LOG_WARNING
    warp.config.log_level = warp.LOG_INFO
    monkeypatch.setenv(E.WARP_VERBOSE_ENV_VAR, "1")
    E.quiet_warp()
    assert warp.config.log_level == warp.LOG_INFO
