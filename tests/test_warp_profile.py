"""benchmarks.warp_profile: its start states, its trace flattening, its one-line error, and (where warp-lang is
installed) a run of MuJoCo Warp on the CPU for a few steps of the edited model."""

import importlib.util
import json

import numpy as np
import pytest

from benchmarks import warp_profile as WP
from rpl_jax import kitchen_rules as KR
from rpl_jax.play_data import PlayData, save_play_data


def test_play_starts_take_demo_states_and_a_later_target(tmp_path):
    t, n = 40, 3
    states = np.arange(n * t * KR.STATE_SIZE, dtype=np.float32).reshape(n, t, KR.STATE_SIZE)
    path = tmp_path / "play.npz"
    save_play_data(path, PlayData(states=states, actions=np.zeros((n, t, 9), np.float32),
                                  lengths=np.full(n, t, np.int32), sequences=((),) * n,
                                  generator="test", seed=0))
    qpos, target = WP.play_starts(str(path), 16, 0, KR.STATE_SIZE)
    assert qpos.shape == (16, KR.STATE_SIZE) and target.shape == (16, 9)
    # every start is a demo state and its target that demo's robot qpos 12 steps later
    flat = states.reshape(n * t, KR.STATE_SIZE)
    idx = [int(np.flatnonzero((flat == q).all(1))[0]) for q in qpos]
    np.testing.assert_array_equal(target, flat[np.asarray(idx) + 12, :9])
    again, _ = WP.play_starts(str(path), 16, 0, KR.STATE_SIZE)
    np.testing.assert_array_equal(qpos, again)  # the seed decides
    fixed, _ = WP.play_starts(None, 2, 0, KR.STATE_SIZE)
    np.testing.assert_allclose(fixed[1], KR.INIT_QPOS)


def test_flatten_sums_repeated_calls_per_stage():
    trace = {"step": ((1.0,), {"collision": ((0.25, 0.5), {"nxn": ((0.25,), {})}), "solve": ((0.25,), {})})}
    assert WP._flatten(trace, max_depth=2) == {"step": 1.0, "step/collision": 0.75, "step/solve": 0.25}
    assert WP._flatten(trace, max_depth=3)["step/collision/nxn"] == 0.25


def test_unknown_variant_is_one_line_error():
    with pytest.raises(SystemExit, match=r"unknown variant\(s\) \['fast'\]; choose from \['default'"):
        WP.main(["--variants", "default,fast"])


@pytest.mark.skipif(importlib.util.find_spec("warp") is None, reason="warp-lang not installed")
def test_profile_runs_on_the_cpu(tmp_path):
    out = tmp_path / "p.json"
    WP.main(["--scene", "edited", "--worlds", "2", "--variants", "default,broadphase_sap_tile", "--warmup", "1",
             "--steps", "2", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["variant"] for r in rows] == ["default", "broadphase_sap_tile"]
    assert all(r["ms_per_physics_step"] > 0 and r["overflow"] == 0 for r in rows)
    assert rows[1]["max_abs_qpos_vs_first"] < 1e-5  # the broadphase leaves the physics as it is


def test_untouchable_links_variant_leaves_the_stock_physics_as_it_is():
    """`exclude_untouchable_links` drops only its five link pairs from the stock scene's collisions; those pairs
    cannot touch within the joint limits (random poses; link5-link7, kept, does), and a scripted chain stepped in
    C MuJoCo is bit for bit the same in both models."""
    import mujoco

    from rpl_jax import kitchen_model
    from rpl_jax import scripted as S
    from rpl_jax.kitchen_c import CKitchen

    cfg = kitchen_model.KitchenModelConfig(scene="stock", timestep=0.002, iterations=100, ls_iterations=50)
    stock = kitchen_model.build_model(cfg)
    cut = WP.variant_model(cfg, "exclude_untouchable_links")
    assert cut.nexclude == 5 and (cut.nq, cut.nv, cut.nu) == (stock.nq, stock.nv, stock.nu)
    assert len(kitchen_model.candidate_pairs(cut)) == len(kitchen_model.candidate_pairs(stock)) - 5
    assert cut.opt.timestep == stock.opt.timestep and cut.opt.iterations == stock.opt.iterations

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
    assert ("panda0_link5", "panda0_link7") in touching  # the check sees a self-contact where there is one
    assert not touching & set(WP.MODEL_EXCLUDES["exclude_untouchable_links"])

    demo = S.run_sequence(stock, KR.SEQUENCES[4], 12, tuning=S.SCENE_TUNINGS["stock"], max_steps=40)
    states = []
    for model in (stock, cut):
        sim = CKitchen(model)
        sim.reset()
        states.append(sim.rollout(demo.actions.astype(np.float64)))
    np.testing.assert_array_equal(states[0], states[1])
