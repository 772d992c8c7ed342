"""Scripted play on the STOCK FrankaKitchen-v1 model (C MuJoCo, 0.002 s x 40, every collision): the primitives
with `SCENE_TUNINGS["stock"]`, chains that replay open loop in the stock model, and C stepping == the gymnasium env.

The stock model steps ~10x slower than the edited one (~400 env steps/s on one core); this file runs in ~30 s.
"""

import dataclasses

import numpy as np
import pytest

from rpl_jax import kitchen_rules as KR
from rpl_jax import kitchen_model
from rpl_jax import play_generation as PG
from rpl_jax import scripted as S
from rpl_jax.kitchen_c import CKitchen

STOCK = S.SCENE_TUNINGS["stock"]


@pytest.fixture(scope="module")
def stock():
    return kitchen_model.load_stock_model()


def _replay(model, actions, seed):
    sim = CKitchen(model, 0.01, 0.0005, seed)
    sim.reset()
    return sim.rollout(np.asarray(actions, np.float64))


def test_edited_tuning_is_the_default():
    """The edited scene's primitives are the ones the edited-model tests and data hashes pin down."""
    assert S.SCENE_TUNINGS["edited"] == S.SceneTuning()
    assert set(S.SCENE_TUNINGS) == set(S.SCENES) == {"edited", "stock"}
    with pytest.raises(ValueError, match="scene must be one of"):
        PG.generate_play_data(1, 0, scene="bogus")


@pytest.mark.parametrize("name", KR.ELEMENTS)
def test_stock_primitive_from_initial_state(stock, name):
    """Each primitive completes its element on the stock model, closed loop and in open-loop replay."""
    k = KR.ELEMENTS.index(name)
    for seed in range(2):
        rng = np.random.default_rng(seed)
        sim = CKitchen(stock, 0.01, 0.0005, seed)
        arm = S._Arm(sim, S._draw_style(rng), rng, S.ControllerConfig(), S.MAX_STEPS, sim.reset(), STOCK)
        S.PRIMITIVES[name](arm)
        assert S.element_done(arm.d.qpos)[k], (name, seed)
        assert S.element_done(_replay(stock, arm.actions, seed + 100)[-1])[k], ("replay", name, seed)


@pytest.mark.parametrize("i", [4, 6])
def test_stock_chain_replays_in_stock_model(stock, i):
    """A chain of four made on the stock model completes in order, closed loop and replayed open loop in the stock
    model with fresh observation noise (slot i of `generate_play_data(seed=0)`, first attempt)."""
    seq, seed = KR.SEQUENCES[i], i * 3
    demo = S.run_sequence(stock, seq, seed, tuning=STOCK)
    assert demo.success, seq
    assert S.replay_c(stock, demo.actions, seq, seed=seed + 7), seq
    assert S.replay_c(stock, demo.actions, seq, seed=seed + 8), seq


def test_generate_play_data_on_stock_scene():
    data, report = PG.generate_play_data(3, 0, max_tries=2, scene="stock")
    assert report["scene"] == "stock" and report["kept"] == data.num == 3, report
    assert data.generator == S.GENERATOR_VERSION + "+stock"


def test_c_stepping_equals_frankakitchen(stock):
    """The stock model stepped by CKitchen is FrankaKitchen-v1 step for step (no noise): the C gate is the env's."""
    pytest.importorskip("gymnasium_robotics")
    from rpl_jax import kitchen_c

    demo = S.run_sequence(stock, KR.SEQUENCES[4], 12, tuning=STOCK, max_steps=60)
    actions = demo.actions.astype(np.float64)
    sim = CKitchen(stock)
    sim.reset()
    np.testing.assert_array_equal(sim.rollout(actions), kitchen_c.reference_rollout(kitchen_c.make_reference_env(),
                                                                                    actions))


def test_reference_worlds_are_frankakitchen_itself(stock):
    """`CWorlds(reference=True)` steps FrankaKitchen-v1 through its own `step`: without noise the very qpos of
    CKitchen on the stock model (which is the env's, above); with the env's noise the state is its noisy robot
    and object qpos; a reset-noise start moves only the arm, by at most the noise."""
    pytest.importorskip("gymnasium_robotics")
    from rpl_jax.c_rollout import CWorlds

    actions = S.run_sequence(stock, KR.SEQUENCES[4], 12, tuning=STOCK, max_steps=40).actions.astype(np.float64)
    with CWorlds(None, 2, 0.0, 0.0, num_threads=2, reference=True) as ref, CWorlds(stock, 2, 0.0, 0.0) as ours:
        np.testing.assert_array_equal(ref.reset([1, 2]), ours.reset([1, 2]))
        for a in actions[:20]:
            (s_ref, q_ref, ok), (s_ours, q_ours, _) = ref.step(np.stack([a, a])), ours.step(np.stack([a, a]))
            np.testing.assert_array_equal(q_ref, q_ours)
            np.testing.assert_allclose(s_ref, q_ref, atol=1e-6)  # no noise: the state is the true qpos
            np.testing.assert_allclose(s_ref, s_ours, atol=1e-6)
            assert ok.all()
    with CWorlds(None, 2, 0.01, 0.0005, reference=True, reset_noise=0.1) as noisy:
        start = noisy.reset([3, 4])
        qpos = np.stack([w.data.qpos[:30] for w in noisy.worlds])
        arm = np.abs(qpos[:, :7] - np.asarray(KR.INIT_QPOS)[:7])
        assert (arm <= 0.1 + 1e-9).all() and arm.max() > 0.01 and not np.allclose(qpos[0], qpos[1])
        np.testing.assert_allclose(qpos[:, 7:], np.broadcast_to(np.asarray(KR.INIT_QPOS)[7:], (2, 23)), atol=1e-9)
        assert 0 < np.abs(start - qpos).max() < 0.05  # the env's own observation noise
        again = CWorlds(None, 2, 0.01, 0.0005, reference=True, reset_noise=0.1)
        np.testing.assert_array_equal(again.reset([3, 4]), start)  # seeded: the same start and noise
        again.close()


def test_a_stock_demo_succeeds_in_the_reference_through_evaluate_c(stock):
    """The transfer check's path (`evaluate_c(reference=True)`, `experiments.evaluate --physics reference`): a
    stock-model demo replayed open loop in FrankaKitchen-v1 itself is judged done by KitchenEnv's judge; the same
    actions cut short are not."""
    pytest.importorskip("gymnasium_robotics")
    import jax
    import jax.numpy as jnp

    from rpl_jax.c_rollout import evaluate_c, replay_act, scorer
    from rpl_jax.env_mjx import KitchenConfig, KitchenEnv

    seq = KR.SEQUENCES[15]
    demo = S.run_sequence(stock, seq, 0, tuning=STOCK)
    assert demo.success
    env = KitchenEnv(KitchenConfig())  # only its judge and noise settings are used
    score = jax.jit(scorer(env))
    goals = KR.stack_goals([KR.make_goal(seq), KR.make_goal(seq).replace(state=jnp.zeros(30))])
    m = evaluate_c(replay_act, np.asarray(demo.actions), env, goals, 1, len(demo.actions), robot_noise_ratio=0.0,
                   object_noise_ratio=0.0, score=score, reference=True)
    np.testing.assert_array_equal(m["eval/success"], [1.0, 1.0])
    np.testing.assert_array_equal(m["eval/invalid"], 0.0)
    m = evaluate_c(replay_act, np.asarray(demo.actions), env, goals, 1, 30, robot_noise_ratio=0.0,
                   object_noise_ratio=0.0, score=score, reference=True)
    np.testing.assert_array_equal(m["eval/success"], [0.0, 0.0])


def test_excluding_untouchable_links_keeps_the_stock_physics(stock):
    """`exclude_untouchable_links` drops only its link pairs from the stock scene's collisions; they cannot touch
    within the joint limits (random poses; link5-link7, kept, does, so the check sees a self-contact where there is
    one), and a scripted chain stepped in C MuJoCo is bit for bit the same in both models."""
    import mujoco

    cfg = kitchen_model.KitchenModelConfig(scene="stock", timestep=0.002, iterations=100, ls_iterations=50)
    cut = kitchen_model.build_model(dataclasses.replace(cfg, exclude_untouchable_links=True))
    pairs = kitchen_model.UNTOUCHABLE_LINK_PAIRS
    assert cut.nexclude == len(pairs) and (cut.nq, cut.nv, cut.nu) == (stock.nq, stock.nv, stock.nu)
    assert len(kitchen_model.candidate_pairs(cut)) == len(kitchen_model.candidate_pairs(stock)) - len(pairs)
    assert (cut.opt.timestep, cut.opt.iterations) == (stock.opt.timestep, stock.opt.iterations)

    d, rng = mujoco.MjData(stock), np.random.default_rng(0)
    name = {stock.body(f"panda0_link{i}").id: f"panda0_link{i}" for i in range(8)}
    touching = set()
    for _ in range(2000):
        d.qpos[:] = stock.qpos0
        d.qpos[:7] = rng.uniform(stock.jnt_range[:7, 0], stock.jnt_range[:7, 1])
        mujoco.mj_forward(stock, d)
        for c in d.contact[:d.ncon]:
            b1, b2 = stock.geom_bodyid[c.geom1], stock.geom_bodyid[c.geom2]
            if b1 in name and b2 in name and c.dist < 0:
                touching.add(tuple(sorted((name[b1], name[b2]))))
    assert ("panda0_link5", "panda0_link7") in touching
    assert not touching & set(pairs)

    demo = S.run_sequence(stock, KR.SEQUENCES[4], 12, tuning=STOCK, max_steps=40)
    states = []
    for model in (stock, cut):
        sim = CKitchen(model)
        sim.reset()
        states.append(sim.rollout(demo.actions.astype(np.float64)))
    np.testing.assert_array_equal(states[0], states[1])
    edited = kitchen_model.build_model(kitchen_model.KitchenModelConfig(exclude_untouchable_links=True))
    assert edited.nexclude == len(pairs)  # harmless there: the edited model collides none of these pairs
