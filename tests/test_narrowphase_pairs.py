"""benchmarks.narrowphase_pairs on the stock scene: the pair filter, the broadphase replay, the random-pose check."""

import json

import numpy as np

from benchmarks import narrowphase_pairs as NP
from benchmarks import warp_profile as WP
from rpl_jax import kitchen_model
from rpl_jax import kitchen_rules as KR


def test_stock_pairs_broadphase_and_self_contacts(tmp_path):
    cfg = kitchen_model.KitchenModelConfig(scene="stock")
    model = kitchen_model.build_model(cfg)
    pairs = kitchen_model.geom_pairs(model)
    names = {NP._bodies(model, a, b) for a, b in pairs}
    # link0 is welded to the world, so the parent-child filter keeps link0-link1; link1-link2 it drops
    assert "panda0_link0 -- panda0_link1" in names and "panda0_link1 -- panda0_link2" not in names
    cut = kitchen_model.geom_pairs(WP.variant_model(cfg, "exclude_untouchable_links"))
    assert len(cut) == len(pairs) - 5
    assert "panda0_link0 -- panda0_link1" not in {NP._bodies(model, a, b) for a, b in cut}

    report = NP.state_report(model, np.asarray(KR.INIT_QPOS, np.float64)[None])
    assert report["by_body_pair"]["panda0_link0 -- panda0_link1"] == {"passing": 1.0, "in_contact": 0.0}
    assert report["by_geom_types"]["mesh -- mesh"] >= 2  # link0-link1 and link5-link7 at the start pose
    assert report["by_body_pair"]["kettleroot -- ovenroot"]["in_contact"] == 1.0  # the kettle rests on the oven

    touching = NP.self_penetration(model, 400, 0)
    assert touching.get("panda0_link5 -- panda0_link7", 0) > 0.05
    assert not {" -- ".join(p) for p in kitchen_model.UNTOUCHABLE_LINK_PAIRS} & set(touching)

    out = tmp_path / "p.json"
    NP.main(["--scene", "stock", "--random-poses", "20", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["states"] == 1 and "self_penetration" in saved and saved["command"].endswith(str(out))
