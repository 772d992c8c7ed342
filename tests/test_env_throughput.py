"""benchmarks.env_throughput on CPU at a tiny size: the row plan, the worker argv filter and the C MuJoCo reference
timer (the MJX rows are the GPU benchmark's; their rollout program is the env's own scan, tested in test_env)."""

import argparse
import subprocess
import sys
from pathlib import Path

from benchmarks import env_throughput as E

ROOT = Path(__file__).resolve().parents[1]


def test_plan_puts_the_paper_sizes_first():
    other = next(v for v in E.VARIANTS if v != E.DEFAULT)
    args = argparse.Namespace(variants=f"{E.DEFAULT},{other}", batches="1,100,1700,8192", variant_batches="100",
                              steps=280, variant_steps=56, big_steps=40)
    rows = E.plan(args)
    assert [(r["variant"] == E.DEFAULT, r["batch"], r["steps"]) for r in rows] == [
        (True, 100, 280), (True, 1700, 280), (False, 100, 56), (True, 1, 280), (True, 8192, 40)]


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
