"""Runs made before config fields were added keep their fingerprints, so `--resume` still accepts them.

The constants are the fingerprints that commit d55aa95 (before the engines, the stock scene and --tensorboard
existed) computed for the drivers' defaults and paper presets; a new field must enter
`experiments.common.ADDED_FIELDS` with its old-behaviour value (or a driver's volatile list) to keep them."""

from __future__ import annotations

import dataclasses

import pytest

from experiments import rpl, rpl_all
from rpl_jax.distill import DistillConfig
from rpl_jax.kitchen_model import KitchenModelConfig

OLD = {  # computed at d55aa95
    ("rpl", "tiny"): "b23b274846ef", ("rpl", "paper"): "ee692f8863ce",
    ("rpl_all", "tiny"): "5db509be9572", ("rpl_all", "paper"): "0e600b98ea00",
}


@pytest.mark.parametrize("driver,preset", sorted(OLD))
def test_old_runs_keep_their_fingerprint(driver, preset):
    # rpl_all's hash left out more settings later (its run_dir, cache and distillation): its older definition
    # (`legacy`, accepted on resume beside the current one) is the one such runs carry.
    # The paper preset distilled with DistillConfig's defaults then (20,000 steps per round since; the current hash
    # leaves the distillation out, and accepted_fingerprints takes such a run through its stored settings).
    mod = {"rpl": rpl, "rpl_all": rpl_all}[driver]
    config, kw = mod.PRESETS[preset], {}
    if driver == "rpl_all":
        kw = {"legacy": True}
        if preset == "paper":
            config = dataclasses.replace(config, distill=DistillConfig())
    assert mod.fingerprint(config, **kw) == OLD[(driver, preset)]


def test_the_paper_presets_distillation_leaves_the_current_fingerprint():
    old = dataclasses.replace(rpl_all.PRESETS["paper"], distill=DistillConfig())
    assert rpl_all.PRESETS["paper"].distill.steps_per_round == 20_000
    assert rpl_all.fingerprint(rpl_all.PRESETS["paper"]) == rpl_all.fingerprint(old)


def test_a_changed_model_setting_changes_the_fingerprint():
    """The added fields are left out only at their old values: another engine or scene is another run."""
    base = rpl.PRESETS["tiny"]
    for change in (dict(engine="warp"), dict(scene="stock"), dict(max_worlds=4096), dict(warp_graph_mode="jax")):
        env = dataclasses.replace(base.env, model=dataclasses.replace(base.env.model, **change))
        assert rpl.fingerprint(dataclasses.replace(base, env=env)) != OLD[("rpl", "tiny")], change
    assert KitchenModelConfig().warp_graph_mode == "warp"
