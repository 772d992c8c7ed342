"""KitchenEnv: the edited model, MJX vs C MuJoCo, parity with FrankaKitchen-v1, API, NaN isolation, goal parsing."""

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from rpl_jax import kitchen_rules as KR
from rpl_jax import kitchen_c, kitchen_model
from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

# Parity tolerances, set from the measured errors (BENCHMARKS.md, "Parity"): max |qpos error| over the rollout.
# Default physics (0.008 s x 10, NEWTON 4/8) vs FrankaKitchen-v1 (0.002 s x 40, NEWTON 100/50, stock geoms).
_FREE_MOTION_TOL = 0.05      # robot, smooth random actions away from self-contact (measured <= 0.026)
_SELF_CONTACT_TOL = 0.25     # robot, random actions that fold the arm into its base (measured <= 0.154)
_CONTACT_ROBOT_TOL = 0.15    # robot, pushing microwave handle / slide door / kettle (measured <= 0.11)
_CONTACT_OBJECT_TOL = 0.10   # objects, same sequences (measured <= 0.07; the slide door moves 0.36)
_EDITS_ONLY_TOL = 0.04       # the edits alone at the reference physics (measured <= 0.036, slide push)


@pytest.fixture(scope="module")
def reference():
    return kitchen_c.make_reference_env()


@pytest.fixture(scope="module")
def contact_actions():
    return {n: kitchen_c.scripted_contact_actions(n, 150) for n in ("microwave", "slide", "kettle")}


def test_model_edits_keep_dynamics():
    model, stock = kitchen_model.build_model(), kitchen_model.load_stock_model()
    assert (model.nq, model.nv, model.nu) == (30, 29, 9)
    mats = []
    for m in (model, stock):
        d = mujoco.MjData(m)
        d.qpos[:] = KR.INIT_QPOS
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        mats.append((full, d.qfrc_bias.copy()))
    np.testing.assert_allclose(mats[0][0], mats[1][0], atol=1e-10)
    np.testing.assert_allclose(mats[0][1], mats[1][1], atol=1e-10)
    assert len(kitchen_model.candidate_pairs(model)) < 250  # stock: ~3,700
    render = kitchen_model.build_model(render=True)
    assert render.ngeom > model.ngeom and render.nq == model.nq
    mjx.put_model(model)  # the stock model is rejected; ours must load


def test_model_config_errors():
    with pytest.raises(ValueError, match="solver"):
        kitchen_model.KitchenModelConfig(solver="pgs")
    with pytest.raises(ValueError, match="timestep"):
        kitchen_model.KitchenModelConfig(timestep=0.003)
    with pytest.raises(ValueError, match="reward must be one of"):
        KitchenConfig(reward="dense")


def test_assets_override(monkeypatch, tmp_path):
    monkeypatch.delenv(kitchen_model.ASSETS_ENV_VAR, raising=False)
    package_assets = kitchen_model.assets_dir()
    monkeypatch.setenv(kitchen_model.ASSETS_ENV_VAR, str(package_assets))
    assert kitchen_model.assets_dir() == package_assets
    monkeypatch.setenv(kitchen_model.ASSETS_ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="RPL_KITCHEN_ASSETS"):
        kitchen_model.assets_dir()


def test_stock_twin_is_the_reference(reference):
    """CKitchen on the stock model reproduces FrankaKitchen-v1 exactly: it is a valid CPU reference."""
    actions = kitchen_c.smooth_random_actions(0, 30)
    ref = kitchen_c.reference_rollout(reference, actions)
    sim = kitchen_c.CKitchen(kitchen_model.load_stock_model())
    np.testing.assert_allclose(sim.rollout(actions), ref, atol=1e-12)


# Seeds 0/3/5/8 never touch anything in the stock model; 1/2/4/6 fold the arm into its base (self-contact), which
# our capsule-fitted arm collision shapes resolve only approximately.
@pytest.mark.parametrize("seed,robot_tol", [(0, _FREE_MOTION_TOL), (3, _FREE_MOTION_TOL), (5, _FREE_MOTION_TOL),
                                            (8, _FREE_MOTION_TOL), (1, _SELF_CONTACT_TOL), (2, _SELF_CONTACT_TOL),
                                            (4, _SELF_CONTACT_TOL), (6, _SELF_CONTACT_TOL)])
def test_parity_random_actions(reference, seed, robot_tol):
    actions = kitchen_c.smooth_random_actions(seed, 100, scale=0.3)
    ref = kitchen_c.reference_rollout(reference, actions)
    sim = kitchen_c.CKitchen(kitchen_model.build_model())
    err = np.abs(sim.rollout(actions) - ref)
    assert err[:, :9].max() < robot_tol, err[:, :9].max()
    assert err[:, 9:].max() < _CONTACT_OBJECT_TOL


@pytest.mark.parametrize("name", ["microwave", "slide", "kettle"])
def test_parity_contact(reference, contact_actions, name):
    actions = contact_actions[name]
    ref = kitchen_c.reference_rollout(reference, actions)
    moved = np.abs(ref[-1, 9:] - KR.INIT_QPOS[9:]).max()
    if name != "microwave":
        assert moved > 0.05  # the sequence really pushes its element
    for config, robot_tol, obj_tol in [
        (kitchen_model.KitchenModelConfig(), _CONTACT_ROBOT_TOL, _CONTACT_OBJECT_TOL),
        (kitchen_model.KitchenModelConfig(timestep=0.002, iterations=100, ls_iterations=50), _EDITS_ONLY_TOL,
         _EDITS_ONLY_TOL),
    ]:
        sim = kitchen_c.CKitchen(kitchen_model.build_model(config))
        err = np.abs(sim.rollout(actions) - ref)
        assert err[:, :9].max() < robot_tol, (config, err[:, :9].max())
        assert err[:, 9:].max() < obj_tol, (config, err[:, 9:].max())


# ---------------------------------------------------------------- MJX (few steps: MJX is slow on this CPU)

@pytest.fixture(scope="module")
def env():
    return KitchenEnv(KitchenConfig(robot_noise_ratio=0.0, object_noise_ratio=0.0))


@pytest.fixture(scope="module")
def batched(env):
    reset = jax.jit(chex.assert_max_traces(lambda keys: jax.vmap(env.reset)(keys), n=1))
    step = jax.jit(chex.assert_max_traces(lambda s, a: jax.vmap(env.step)(s, a), n=1))
    return reset, step


def test_mjx_matches_c_and_api(env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    chex.assert_shape([state.obs["state"], state.obs["goal"]], (2, 30))
    assert state.obs["state"].dtype == jnp.float32 and state.reward.shape == (2,)
    assert env.observation_size == {"state": (30,), "goal": (30,)} and env.action_size == 9
    actions = kitchen_c.smooth_random_actions(3, 4, scale=0.5).astype(np.float32)
    sim = kitchen_c.CKitchen(env.mj_model)
    for t in range(4):
        state = step(state, jnp.stack([actions[t]] * 2))
        sim.step(actions[t])
    qpos = np.asarray(state.data.qpos)
    assert np.isfinite(qpos).all()
    np.testing.assert_allclose(qpos[0], qpos[1])  # vmapped worlds with equal inputs agree
    np.testing.assert_allclose(qpos[0, :9], sim.data.qpos[:9], atol=2e-3)  # float32 MJX vs float64 C MuJoCo
    # Objects: the kettle settling onto the stove agrees to 1e-4 (it rests on corner spheres, margins zero); the
    # largest error is the slide door, which starts 0.5 mm outside its joint limit: 1.5 mm after 4 steps, measured.
    np.testing.assert_allclose(qpos[0, 9:], sim.data.qpos[9:], atol=2e-3)
    assert np.asarray(state.info["step"]).tolist() == [4, 4]
    assert set(state.metrics) >= {"success", "step_completion", "invalid", "element/microwave"}
    # jit-once: another call with new values does not retrace (assert_max_traces raises otherwise)
    step(state, jnp.zeros((2, 9)))


def test_mjx_and_c_see_the_same_contacts(env):
    """The kettle at rest: both engines report the same active contacts (edits 3 and 7 of kitchen_model)."""
    m = env.mj_model
    assert np.all(m.geom_margin == 0.0)  # MJX's convex colliders ignore margins: none anywhere
    d = mujoco.MjData(m)
    d.qpos[:], d.ctrl[:] = KR.INIT_QPOS, KR.INIT_QPOS[:9]
    for _ in range(300):  # the kettle settles onto the stove
        mujoco.mj_step(m, d)
    c_contacts = {tuple(sorted((int(c.geom1), int(c.geom2)))): c.dist for c in d.contact[:d.ncon]}
    kettle = m.body("kettle").id
    assert sum(m.geom_bodyid[g] == kettle for pair in c_contacts for g in pair) == 4  # four corner spheres
    dx = mjx.make_data(env.mjx_model).replace(qpos=jnp.asarray(d.qpos, jnp.float32), ctrl=jnp.asarray(d.ctrl))
    con = jax.jit(mjx.forward)(env.mjx_model, dx)._impl.contact
    active = np.asarray(con.dist) < np.asarray(con.includemargin)
    mjx_contacts = {tuple(sorted(map(int, g))): float(x)
                    for g, x in zip(np.asarray(con.geom)[active], np.asarray(con.dist)[active])}
    assert mjx_contacts.keys() == c_contacts.keys()
    for pair, dist in c_contacts.items():
        assert abs(mjx_contacts[pair] - dist) < 1e-5, pair


def test_nan_world_is_isolated(env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(1), 2))
    bad_qvel = state.data.qvel.at[0].set(jnp.nan)
    state = state.replace(data=state.data.replace(qvel=bad_qvel))
    state = step(state, jnp.zeros((2, 9)))
    assert np.asarray(state.metrics["invalid"]).tolist() == [1.0, 0.0]
    assert np.asarray(state.done).tolist() == [1.0, 0.0]
    assert np.isfinite(np.asarray(state.data.qpos[1])).all()
    assert np.isfinite(np.asarray(state.reward)).all()


def test_rewards_and_metrics():
    goal = KR.make_goal("microwave,kettle,light,slider")
    qpos = jnp.asarray(KR.INIT_QPOS, jnp.float32)
    done_qpos = qpos
    for e in ("microwave", "kettle", "light switch", "slide cabinet"):
        done_qpos = done_qpos.at[np.asarray(KR.ELEMENT_INDICES[e])].set(jnp.asarray(KR.ELEMENT_GOALS[e]))
    partial = qpos.at[22].set(-0.75)
    for reward, expect in [("sparse", (0.0, 0.0, 1.0)), ("elementwise", (0.0, 1.0, 4.0))]:
        env = KitchenEnv.__new__(KitchenEnv)
        env.config = KitchenConfig(reward=reward)
        got = [float(env.reward_and_metrics(q, goal)[0]) for q in (qpos, partial, done_qpos)]
        assert got == list(expect), (reward, got)
    env.config = KitchenConfig(reward="euclidean")
    r0, m0 = env.reward_and_metrics(qpos, goal)
    r1, m1 = env.reward_and_metrics(done_qpos, goal)
    assert float(r0) < float(r1) == pytest.approx(0.0, abs=1e-6)
    assert float(m1["step_completion"]) == 4.0 and float(m1["success"]) == 1.0
    assert float(m0["element/bottom_burner"]) == 0.0 and float(m1["element/kettle"]) == 1.0


def test_success_is_judged_on_the_element_targets_not_the_goal_state():
    # goal.state is only what the policy sees: any state (here a play-style one) gives the same judgement.
    names = "microwave,kettle,light,slider"
    goal = KR.make_goal(names)
    other = goal.replace(state=goal.state + 0.2 * jax.random.normal(jax.random.PRNGKey(0), (30,)))
    qpos = jnp.asarray(KR.target_state())
    env = KitchenEnv.__new__(KitchenEnv)
    for reward in ("sparse", "elementwise", "euclidean"):
        env.config = KitchenConfig(reward=reward)
        for q in (jnp.asarray(KR.INIT_QPOS, jnp.float32), qpos.at[22].set(-0.5), qpos):
            (r0, m0), (r1, m1) = env.reward_and_metrics(q, goal), env.reward_and_metrics(q, other)
            assert float(r0) == pytest.approx(float(r1)) and float(m0["success"]) == float(m1["success"])
    assert float(env.reward_and_metrics(qpos, other)[1]["step_completion"]) == 4.0


def test_every_reward_traces_under_jit_with_the_goal_made_inside():
    # make_goal's arrays are traced under jit; the euclidean reward's target must stay a host constant.
    env = KitchenEnv.__new__(KitchenEnv)
    qpos = jnp.asarray(KR.target_state())
    for reward in ("sparse", "elementwise", "euclidean"):
        env.config = KitchenConfig(reward=reward)
        jitted = jax.jit(lambda q: env.reward_and_metrics(q, KR.make_goal("microwave,kettle"))[0])
        assert float(jitted(qpos)) == pytest.approx(float(env.reward_and_metrics(qpos, KR.make_goal("microwave,kettle"))[0]))
    assert KR.target_state().dtype == np.float32 and KR.target_state().shape == (30,)


def test_play_goal_is_the_mean_final_state_of_the_demos_that_did_it():
    rng = np.random.default_rng(0)
    n, t = 6, 12
    states = np.tile(np.asarray(KR.INIT_QPOS, np.float32), (n, t, 1)) + rng.normal(0, 0.01, (n, t, 30)).astype(
        np.float32)
    lengths = np.array([12, 10, 8, 12, 9, 11])
    seq_a, seq_b = ("microwave", "kettle"), ("kettle", "microwave")
    sequences = [seq_a, seq_b, seq_a, (), (), ()]
    for i in range(n):  # every demo ends with the microwave and the kettle at their targets
        states[i, lengths[i] - 1, 22] = -0.7
        states[i, lengths[i] - 1, 23:30] = KR.ELEMENT_GOALS["kettle"]
    goal = KR.play_goal("microwave,kettle", states, lengths, sequences)
    np.testing.assert_allclose(goal.state, (states[0, 11] + states[2, 7]) / 2, rtol=1e-6)
    np.testing.assert_array_equal(goal.elements, KR.make_goal(seq_a).elements)
    # Without sequence labels: every demo whose final state completes exactly {microwave, kettle}.
    unlabelled = KR.play_goal("kettle,microwave", states, lengths, None)
    np.testing.assert_allclose(unlabelled.state, states[np.arange(n), lengths - 1].mean(0), rtol=1e-5)
    assert KR.play_goal("kettle", states, lengths, sequences) is None  # no demo ends with the kettle alone
    # The drivers fall back to make_goal for it, saying so in one line.
    from experiments.datasets import make_goals
    from rpl_jax.play_data import PlayData

    play = PlayData(states=states, actions=np.zeros((n, t, 9), np.float32), lengths=lengths.astype(np.int32),
                    sequences=tuple(sequences), generator="test", seed=-1)
    lines = []
    goals = make_goals([seq_a, ("kettle",)], play, "play", log=lines.append)
    np.testing.assert_allclose(goals.state[0], goal.state)
    np.testing.assert_allclose(goals.state[1], KR.make_goal("kettle").state)
    assert len(lines) == 1 and "kettle" in lines[0]
    np.testing.assert_allclose(make_goals([seq_a], play, "init").state[0], KR.make_goal(seq_a).state)


def test_goal_parsing():
    assert KR.parse_goal("microwave,kettle,light,slider") == KR.PAPER_GOAL_A
    assert KR.parse_goal("topknob, bottomknob,switch,hinge") == (
        "top burner", "bottom burner", "light switch", "hinge cabinet")
    assert KR.parse_goal(["Slide Cabinet", "bottom_burner"]) == ("slide cabinet", "bottom burner")
    with pytest.raises(ValueError, match="valid names:.*microwave"):
        KR.parse_goal("microwave,toaster")
    with pytest.raises(ValueError, match="twice"):
        KR.parse_goal("light,switch")
    with pytest.raises(ValueError, match="empty goal"):
        KR.parse_goal(" , ")
    goal = KR.make_goal("kettle")
    assert goal.state.shape == (30,) and float(goal.elements.sum()) == 1.0
    np.testing.assert_allclose(goal.state[23:30], KR.ELEMENT_GOALS["kettle"], atol=1e-6)
    assert len(KR.SEQUENCES) == 23 and len(KR.EVAL_GOALS) == 17 and len(set(KR.SEQUENCES)) == 23


def test_reset_noise_perturbs_the_arm_only():
    with pytest.raises(ValueError, match="reset_noise"):
        KitchenConfig(reset_noise=-0.1)
    env = KitchenEnv(KitchenConfig(reset_noise=0.1, robot_noise_ratio=0.0, object_noise_ratio=0.0))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3))
    qpos, init = np.asarray(states.data.qpos), np.asarray(KR.INIT_QPOS, np.float32)
    arm = qpos[:, :7] - init[:7]
    assert np.abs(arm).max() <= 0.1 + 1e-6 and np.abs(arm).min(axis=1).max() > 0.0
    assert not np.allclose(arm[0], arm[1])  # each key its own start
    # The rest as at the fixed start (the kettle's quaternion, normalised by the forward pass, alike in every world).
    np.testing.assert_allclose(qpos[:, 7:26], np.broadcast_to(init[7:26], (3, 19)), atol=1e-6)
    np.testing.assert_allclose(qpos[:, 26:], np.broadcast_to(qpos[0, 26:], (3, 4)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(states.data.ctrl), qpos[:, :9], atol=1e-6)  # the target starts there
    np.testing.assert_allclose(np.asarray(states.obs["state"]), qpos, atol=1e-6)
    # C MuJoCo worlds draw the same kind of start from their own generators, reproducibly.
    from rpl_jax.c_rollout import CWorlds

    worlds = CWorlds(env.mj_model, 2, 0.0, 0.0, num_threads=1, reset_noise=0.1)
    a = worlds.reset([1, 2])
    b = CWorlds(env.mj_model, 2, 0.0, 0.0, num_threads=1, reset_noise=0.1).reset([1, 2])
    np.testing.assert_array_equal(a, b)
    assert 0.0 < np.abs(a[:, :7] - init[:7]).max() <= 0.1 + 1e-6
    fixed = CWorlds(env.mj_model, 1, 0.0, 0.0, num_threads=1).reset([1])
    np.testing.assert_allclose(a[:, 7:], np.broadcast_to(fixed[0, 7:], (2, 23)), atol=1e-6)
    np.testing.assert_allclose(fixed[0, :26], init[:26], atol=1e-6)
