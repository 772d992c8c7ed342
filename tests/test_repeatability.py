"""benchmarks.repeatability on the toy env: repeats of compare's imitation and evaluations agree on the CPU, a
perturbed repeat is caught, and --merge tells which digests two processes share."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from test_compare import _config
from test_rollout import ToyKitchen

from benchmarks import repeatability as R
from experiments import compare, compare_methods

ROOT = Path(__file__).resolve().parents[1]


def test_tree_digest_sees_values_dtype_and_shape():
    a = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32)}
    d = R.tree_digest(a)
    assert d == R.tree_digest(jax.tree.map(np.copy, a)) and len(d) == 16
    assert R.tree_digest({**a, "b": np.array([0, 0, 1e-7], np.float32)}) != d
    assert R.tree_digest({**a, "w": a["w"].astype(np.float64)}) != d
    assert R.tree_digest({**a, "w": a["w"].reshape(3, 2)}) != d
    assert R.max_abs_diff(a, {**a, "b": np.array([0, -0.5, 0.25], np.float32)}) == 0.5


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("repeat")
    mp = pytest.MonkeyPatch()
    mp.setattr(compare.common, "git_commit", lambda: "abc1234")
    try:
        config = _config(tmp, methods=("rpl_npg", "gcbc_npg"), goals=("microwave,kettle",), iterations=1, tag="a")
        result = R.main(config, env=ToyKitchen())
    finally:
        mp.undo()
    return tmp, config, result


def test_repeats_in_one_process_agree_on_cpu(run):
    tmp, config, result = run
    assert result["repeats_identical"] and len(result["passes"]) == R.PASSES
    first = result["passes"][0]
    assert set(first["imitation"]) == {"ril/0/10", "ril/1/10", "gcbc_relabel/0/10", "gcbc_relabel/1/10"}
    assert all(d == 0.0 for p in result["imitation_max_abs_diff"] for d in p.values())
    for name in config.methods:  # [S K, P]: 2 seeds x 1 goal, iterations 0 and 1
        assert np.asarray(first[name]["success"]).shape == (2, 2)
        assert np.asarray(first[name]["step_completion"]).shape == (2, 2)
    saved = json.loads((tmp / "results" / "repeat_a.json").read_text())
    assert saved["passes"] == result["passes"] and saved["xla_flags"] == result["xla_flags"]


def test_digest_is_of_compares_own_imitation(run, monkeypatch):
    # A plain compare Context trains the same policy: the digest names compare's imitation, not a copy of it.
    tmp, config, result = run
    relay, play, _, _ = compare.load_relay_data(config.data)
    goals = compare.make_goals(compare.goal_names(config), play, config.data.goal_state)
    ctx = compare.Context(config, ToyKitchen(), goals, relay, play, log=lambda *_: None)
    assert R.tree_digest(ctx.imitation("ril", 1)) == result["passes"][0]["imitation"]["ril/1/10"]


def test_a_perturbed_repeat_is_caught(tmp_path, monkeypatch):
    # Stand-in for a nondeterministic op: the second training of each imitation moves one weight by 1e-6.
    monkeypatch.setattr(compare.common, "git_commit", lambda: "abc1234")
    train, seen = compare_methods.train_imitation, set()  # what Context.imitation calls

    def perturbed(cfg, policy, relay, key, *a, **k):
        params, metrics = train(cfg, policy, relay, key, *a, **k)
        tag = (cfg.method, int(np.asarray(key).sum()))
        if tag in seen:
            leaves, tree = jax.tree.flatten(params)
            leaves[0] = leaves[0] + 1e-6
            params = jax.tree.unflatten(tree, leaves)
        seen.add(tag)
        return params, metrics

    monkeypatch.setattr(compare_methods, "train_imitation", perturbed)
    config = _config(tmp_path, methods=("rpl_npg",), goals=("microwave,kettle",), seeds=(0,), iterations=1, tag="p")
    result = R.main(config, env=ToyKitchen())
    assert not result["repeats_identical"]
    assert result["passes"][0]["imitation"]["ril/0/10"] != result["passes"][1]["imitation"]["ril/0/10"]
    assert result["imitation_max_abs_diff"][1]["ril/0/10"] == pytest.approx(1e-6, rel=1e-2)


def test_merge_reports_which_digests_agree(run, tmp_path, capsys):
    tmp, config, result = run
    a = tmp / "results" / "repeat_a.json"
    other = json.loads(a.read_text())
    other["xla_flags"] = "--xla_gpu_deterministic_ops=true"
    other["passes"][0]["rpl_npg"]["eval_digest"] = "0" * 16
    b = tmp_path / "repeat_b.json"
    b.write_text(json.dumps(other))
    text = R.main(dataclasses.replace(config, merge=(str(a), str(b))))["text"]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()}
    assert rows["imitation ril/0/10"].endswith("| True |")
    assert rows["rpl_npg evaluations"].endswith("| False |")
    assert rows["gcbc_npg evaluations"].endswith("| True |")
    assert "--xla_gpu_deterministic_ops=true" in text.splitlines()[0]
    with pytest.raises(FileNotFoundError, match="--merge"):
        R.main(dataclasses.replace(config, merge=(str(a), str(tmp_path / "missing.json"))))


def test_cli_merge_and_one_line_error(run, tmp_path):
    tmp, _, result = run
    assert "in-process repeats identical: True" in R.summary(result)
    a = str(tmp / "results" / "repeat_a.json")
    ok = subprocess.run([sys.executable, "-m", "benchmarks.repeatability", "--merge", a, a], cwd=ROOT,
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "| imitation ril/0/10 |" in ok.stdout and "| False |" not in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "benchmarks.repeatability", "--merge", a, str(tmp_path / "x.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "no such file" in bad.stderr
