"""Scripted play on the STOCK FrankaKitchen-v1 model (C MuJoCo, 0.002 s x 40, every collision): the primitives
with `SCENE_TUNINGS["stock"]`, chains that replay open loop in the stock model, and C stepping == the gymnasium env.

The stock model steps ~10x slower than the edited one (~400 env steps/s on one core); this file runs in ~30 s.
"""

import numpy as np
import pytest

from rpl_jax import goals as G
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


@pytest.mark.parametrize("name", G.ELEMENTS)
def test_stock_primitive_from_initial_state(stock, name):
    """Each primitive completes its element on the stock model, closed loop and in open-loop replay."""
    k = G.ELEMENTS.index(name)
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
    seq, seed = G.SEQUENCES[i], i * 3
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

    demo = S.run_sequence(stock, G.SEQUENCES[4], 12, tuning=STOCK, max_steps=60)
    actions = demo.actions.astype(np.float64)
    sim = CKitchen(stock)
    sim.reset()
    np.testing.assert_array_equal(sim.rollout(actions), kitchen_c.reference_rollout(kitchen_c.make_reference_env(),
                                                                                    actions))
