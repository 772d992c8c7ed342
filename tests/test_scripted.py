"""Scripted play in C MuJoCo: each primitive, chains of four within 280 steps, randomisation, gates, MJX smoke."""

import os

import numpy as np
import pytest

from rpl_jax import goals as G
from rpl_jax import kitchen_model
from rpl_jax import scripted as S
from rpl_jax.kitchen_c import CKitchen

# Primitives that complete reliably in C MuJoCo; microwave and top burner do not yet (see the report/docstring).
WORKING = ("light switch", "slide cabinet", "hinge cabinet", "kettle")
NOT_YET = ("microwave", "top burner", "bottom burner")


@pytest.fixture(scope="module")
def model():
    return kitchen_model.build_model()


def _arm(model, seed):
    rng = np.random.default_rng(seed)
    sim = CKitchen(model, 0.01, 0.0005, seed)
    return S._Arm(sim, S._draw_style(rng), rng, S.ControllerConfig(), S.MAX_STEPS, sim.reset())


def _done(arm, name):
    return bool(S.element_done(arm.d.qpos)[G.ELEMENTS.index(name)])


@pytest.mark.parametrize("name", WORKING)
def test_primitive_from_initial_state(model, name):
    for seed in range(2):
        arm = _arm(model, seed)
        S.PRIMITIVES[name](arm)
        assert _done(arm, name), (name, seed)
        assert arm.t <= 100


@pytest.mark.parametrize("first,second", [("kettle", "light switch"), ("kettle", "slide cabinet"),
                                          ("light switch", "slide cabinet"), ("light switch", "hinge cabinet")])
def test_primitive_after_another(model, first, second):
    arm = _arm(model, 3)
    S.PRIMITIVES[first](arm)
    S.PRIMITIVES[second](arm)
    assert _done(arm, second)


@pytest.mark.xfail(reason="microwave pull fails; knob lever pushes reach the threshold only for some seeds", strict=False)
@pytest.mark.parametrize("name", NOT_YET)
def test_unfinished_primitives(model, name):
    arm = _arm(model, 0)
    S.PRIMITIVES[name](arm)
    assert _done(arm, name)


@pytest.mark.parametrize("seq", [G.SEQUENCES[1], G.SEQUENCES[15], G.SEQUENCES[17], G.SEQUENCES[19]])
def test_chain_of_four_within_280(model, seq):
    passed = 0
    for seed in range(3):
        demo = S.run_sequence(model, seq, seed)
        assert len(demo.actions) <= S.MAX_STEPS and demo.states.shape == (len(demo.actions), 30)
        passed += demo.success
    assert passed >= 1, seq


def test_demos_of_one_sequence_differ(model):
    a = S.run_sequence(model, G.SEQUENCES[15], 0)
    b = S.run_sequence(model, G.SEQUENCES[15], 1)
    c = S.run_sequence(model, G.SEQUENCES[15], 0)
    n = min(len(a.actions), len(b.actions))
    assert np.abs(a.actions[:n] - b.actions[:n]).mean() > 1e-2
    np.testing.assert_array_equal(a.actions, c.actions)


def test_completed_in_order():
    done = np.zeros((4, 7), bool)
    seq = ("kettle", "light switch")
    done[1:, G.ELEMENTS.index("kettle")] = True
    done[3:, G.ELEMENTS.index("light switch")] = True
    assert S.completed_in_order(done, seq)
    assert not S.completed_in_order(done, seq[::-1])
    done[3, G.ELEMENTS.index("kettle")] = False
    assert not S.completed_in_order(done, seq)


def test_generate_and_c_gate(model):
    data, report = S.generate_play_data(16, 0, model=model, max_tries=1)
    assert report["generated"] == 16 and data.states.shape[1:] == (S.MAX_STEPS, 30)
    assert sum(report["per_sequence"].values()) == report["kept"] == data.num >= 1
    for i in range(data.num):
        n = data.lengths[i]
        np.testing.assert_array_equal(data.actions[i, n:], 0)


@pytest.mark.skipif(os.environ.get("JAX_PLATFORMS", "") not in ("cpu", ""), reason="CPU smoke test")
def test_verify_in_mjx_smoke(model):
    from rpl_jax.env_mjx import KitchenEnv

    env = KitchenEnv()
    demo = S.run_sequence(env.mj_model, G.SEQUENCES[15], 0)
    t = 3
    kept = S.verify_in_mjx(env, demo.states[None, :t], demo.actions[None, :t], np.array([t]), [demo.sequence])
    assert kept.shape == (1,) and kept.dtype == bool and not kept[0]
