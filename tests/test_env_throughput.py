"""The device benchmarks on CPU at tiny sizes, so a device call does not die on a bug: env_throughput's row plan,
worker argv filter and C MuJoCo reference timer, and train_throughput's --small RIL and C rows (their MJX rows are
the GPU's; the programs they time are the library's own, tested in test_env, test_rrf and test_multigoal)."""

import argparse
import subprocess
import sys
from pathlib import Path

from benchmarks import env_throughput as E
from rpl_jax.relabel import SEARCH_METHODS

ROOT = Path(__file__).resolve().parents[1]


def test_plan_puts_the_paper_sizes_first():
    other = next(v for v in E.VARIANTS if v != E.DEFAULT and E.VARIANTS[v][0].scene == "edited")
    args = argparse.Namespace(variants=f"{E.DEFAULT},{other}", batches="1,100,1700,8192", variant_batches="100",
                              steps=280, variant_steps=56, big_steps=40, engines="jax", warp_batches="")
    rows = E.plan(args)
    assert [(r["variant"] == E.DEFAULT, r["batch"], r["steps"]) for r in rows] == [
        (True, 100, 280), (True, 1700, 280), (False, 100, 56), (True, 1, 280), (True, 8192, 40)]
    assert {r["engine"] for r in rows} == {"jax"}


def test_plan_engines_and_the_stock_scene_on_warp_only():
    args = argparse.Namespace(variants=f"{E.DEFAULT},{E.STOCK_REF}", batches="100", variant_batches="100",
                              steps=28, variant_steps=28, big_steps=28, engines="jax,warp", warp_batches="100,32768")
    rows = [(r["engine"], r["variant"], r["batch"]) for r in E.plan(args)]
    assert ("jax", E.STOCK_REF, 100) not in rows  # MJX's JAX engine rejects the stock meshes
    assert {("jax", E.DEFAULT, 100), ("warp", E.DEFAULT, 100), ("warp", E.DEFAULT, 32768),
            ("warp", E.STOCK_REF, 100)} == set(rows)
    args.variants = "default_graph_jax,stock_graph_none"  # capture modes exist on Warp only
    assert {(r["engine"], r["variant"]) for r in E.plan(args)} == {("warp", "default_graph_jax"),
                                                                  ("warp", "stock_graph_none")}
    assert E.VARIANTS["stock_graph_none"][0].warp_graph_mode == "none"


def test_strip_removes_flags_and_values():
    argv = ["--batches", "1,100", "--out", "a.json", "--jobs=4", "--cache", "/c", "--check"]
    assert E._strip(argv, ("--out", "--jobs", "--cache")) == ["--batches", "1,100", "--check"]


def test_time_c_reference_and_stock_model():
    for stock in (True, False):  # FrankaKitchen-v1's own model, and ours, in C MuJoCo
        r = E.time_c(stock, steps=20, processes=1)
        assert r["processes"] == 1 and r["steps_per_s"] > 0


def test_unknown_variant_is_a_one_line_error_before_any_work(tmp_path):
    out = tmp_path / "sub" / "r.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks.env_throughput", "--variants", "warp", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and last.startswith("unknown variant(s) ['warp']") and E.DEFAULT in last
    assert not out.exists()


def test_train_throughput_small_ril_and_c_rows(tmp_path):
    """The device benchmark's CPU smoke size, its MJX rows skipped (each would compile the scene for ~40 s)."""
    import json

    out = tmp_path / "deep" / "t.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks.train_throughput", "--small", "--skip",
                           "eval,rrf,multigoal", "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["c_reference"]["steps_per_s"] > 0
    assert {r["search"] for r in res["ril"]} == set(SEARCH_METHODS)
    assert all(r["steps"] == 50 and r["steps_per_s"] > 0 for r in res["ril"])
    bad = subprocess.run([sys.executable, "-m", "benchmarks.train_throughput", "--variants", "ppo", "--out",
                          str(tmp_path / "x.json")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and bad.stderr.strip().splitlines()[-1].startswith("unknown variant(s) ['ppo']")
    bad = subprocess.run([sys.executable, "-m", "benchmarks.train_throughput", "--physics", "0.008,8", "--out",
                          str(tmp_path / "y.json")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    last = bad.stderr.strip().splitlines()[-1]
    assert bad.returncode != 0 and last.startswith("--physics must be TIMESTEP,ITERATIONS,LS_ITERATIONS")
    assert not (tmp_path / "y.json").exists()
