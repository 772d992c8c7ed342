"""experiments.configs (through the drivers' experiments.common names): stored configs rebuild from their JSON, and
fields added since a run was made stay out of its fingerprint while they hold their old value (tests/
test_fingerprints.py pins the fingerprints themselves)."""

from __future__ import annotations

import dataclasses
import json

from experiments import common, datasets, rpl
from rpl_jax.networks import PolicyConfig


def test_stored_configs_rebuild_from_json():
    # A run's config.json / checkpoint meta back to the dataclasses: equal after a JSON round trip (tuples, nested
    # configs), newer fields at their defaults when an old file lacks them, fields since removed dropped.
    for config in (rpl.PRESETS["paper"], rpl.PRESETS["tiny"].env, PolicyConfig(hidden=(64, 32)),
                   datasets.DataConfig(dataset="x.npz", w_low=15)):
        stored = json.loads(json.dumps(common.to_jsonable(config)))
        assert common.from_jsonable(type(config), stored) == config
    old = common.to_jsonable(rpl.PRESETS["paper"].env)
    del old["reset_noise"]
    old["model"]["removed_field"] = 1
    rebuilt = common.from_jsonable(type(rpl.PRESETS["paper"].env), old)
    assert rebuilt == rpl.PRESETS["paper"].env and rebuilt.reset_noise == 0.0


def test_fingerprint_leaves_out_fields_added_at_their_old_value():
    # A run made before --env.reset-noise existed must still --resume: the field is left out of the fingerprint
    # while it is 0 (the old fixed start), and counts once it is not.
    base = rpl.PRESETS["tiny"]
    fields = common.to_jsonable(base)
    slim = common.without_added_defaults(fields)
    assert "reset_noise" in fields["env"] and "reset_noise" not in slim["env"]
    assert {k: v for k, v in slim["env"].items() if k != "model"} == {
        k: v for k, v in fields["env"].items() if k not in ("reset_noise", "model")}
    added = {k.rpartition(".")[2] for k in common.ADDED_FIELDS if k.startswith("env.model.")}
    assert slim["env"]["model"] == {k: v for k, v in fields["env"]["model"].items() if k not in added}
    noisy = dataclasses.replace(base, env=dataclasses.replace(base.env, reset_noise=0.1))
    assert "reset_noise" in common.without_added_defaults(common.to_jsonable(noisy))["env"]
    assert rpl.fingerprint(noisy) != rpl.fingerprint(base)
