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



def test_model_variant_sets_its_model_fields():
    from rpl_jax import kitchen_model

    cfg = kitchen_model.KitchenModelConfig(scene="stock", timestep=0.002, iterations=8, ls_iterations=16)
    cut = WP.variant_model(cfg, "exclude_untouchable_links")
    assert cut.nexclude == len(kitchen_model.UNTOUCHABLE_LINK_PAIRS) and cut.opt.timestep == 0.002
    assert WP.variant_model(cfg, "default").nexclude == 0
