"""Does a comparison repeat bit for bit? Digests of its imitation policies and first evaluations, per process.

    XLA_FLAGS=--xla_gpu_deterministic_ops=false python -m benchmarks.repeatability --preset paper \
        --methods rpl_npg --seeds 0 1 --goals 'microwave,kettle,light switch,slide cabinet' \
        --data.dataset .data/play_c400.npz --tag a      # XLA's default GPU ops
    python -m benchmarks.repeatability ... --tag det     # experiments.common's default: deterministic GPU ops
    python -m benchmarks.repeatability --merge repeat_a.json repeat_det.json   # where two processes differ

Why: on the GPU two `experiments.compare` runs that share one imitation and the evaluation keys differed at
iteration 0 by 0.8 and 2.5 points of success (BENCHMARKS, "GPU runs with XLA's defaults"), while on the CPU
they agree to the digit. This runs `experiments.compare`'s own code (its `Context` and `run_method`, the same
keys) twice in one process for each of `--methods`, with `--iterations` fine-tuning iterations (1 is enough; the
evaluation comes after each of them), each pass training the imitation afresh and reusing the first pass's
compiled programs. It records a SHA-256 digest of every imitation policy's parameters, the largest parameter
difference from the first pass, and every evaluation member's success and step completion with their digest. So
one process tells whether repeats in a process agree (a nondeterministic op: atomics in reductions or
scatter-adds), two processes whether they agree across processes (per-process choices such as autotuned kernels),
and an `XLA_FLAGS` run whether XLA's deterministic ops remove the difference. Writes
`--out-dir`/repeat_<tag>.json and prints a Markdown summary; `--merge A.json B.json ...` (no run) prints, per
method and seed, whether the files' digests agree. Measured (results/repeatability_gpu): with XLA's default GPU ops
the imitation differs between processes and the evaluations even between passes; deterministic ops remove both,
on an H100 and an H200 alike, which is why experiments.common turns them on.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import common
from experiments import compare as C
from experiments.datasets import load_relay_data, make_goals
from rpl_jax.env_mjx import KitchenEnv

PASSES = 2


def tree_digest(tree: Any) -> str:
    """SHA-256 (16 hex digits) of every array leaf's dtype, shape and bytes, in tree order."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def max_abs_diff(a: Any, b: Any) -> float:
    """Largest |a - b| over the leaves of two trees of the same structure."""
    diffs = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)),
                                                   initial=0.0)), jax.device_get(a), jax.device_get(b))
    return max(jax.tree.leaves(diffs), default=0.0)


def one_pass(config: C.CompareConfig, env: Any, goals, relay, play, programs: dict | None) -> tuple[dict, Any]:
    """One fresh `compare.Context` through every method. Returns ({method: {"success", "step_completion": [S K, P]
    lists, "eval_digest"}, "imitation": {"method/seed/W_l": digest}}, the Context: its programs and imitations)."""
    ctx = C.Context(config, env, goals, relay, play, log=lambda *_: None)
    if programs is not None:
        ctx.programs = programs  # the same jitted programs: a pass differs only in what it computes
    out = {}
    for name in config.methods:
        runs = C.run_method(name, ctx, config.seeds)
        curves = C.aggregate(runs)
        evals = {k: np.asarray(curves[k]) for k in ("success", "step_completion")}
        out[name] = {"success": evals["success"].tolist(), "step_completion": evals["step_completion"].tolist(),
                     "eval_digest": tree_digest(evals)}
    out["imitation"] = {"/".join(map(str, k)): tree_digest(v) for k, v in ctx.imitations.items()}
    return out, ctx


def summary(result: dict) -> str:
    """Markdown: per pass, the imitation digests and each method's iteration-0 and last evaluation."""
    lines = ["| pass | what | digest | success per point (mean %) | step completion per point (mean) |",
             "|---|---|---|---|---|"]
    for i, p in enumerate(result["passes"]):
        for key, d in p["imitation"].items():
            diff = result["imitation_max_abs_diff"][i].get(key, 0.0)
            lines.append(f"| {i} | imitation {key} | {d} (max abs diff from pass 0: {diff:.3g}) | | |")
        for name in result["config"]["methods"]:
            m = p[name]
            s = " / ".join(f"{100 * v:.1f}" for v in np.mean(m["success"], axis=0))
            c = " / ".join(f"{v:.3f}" for v in np.mean(m["step_completion"], axis=0))
            lines.append(f"| {i} | {name} evaluations | {m['eval_digest']} | {s} | {c} |")
    lines += ["", f"- in-process repeats identical: {result['repeats_identical']}",
              f"- device {result['device']}; XLA_FLAGS {result['xla_flags']!r}; commit {result['commit']}; "
              f"{result['seconds']:.0f} s"]
    return "\n".join(lines) + "\n"


def compare_files(paths: tuple[str, ...]) -> str:
    """Whether the runs' first-pass digests agree, per imitation and method (Markdown)."""
    runs = [json.loads(Path(p).read_text()) for p in paths]
    keys = sorted({k for r in runs for k in r["passes"][0]["imitation"]})
    methods = sorted({m for r in runs for m in r["config"]["methods"]})
    head = "| what | " + " | ".join(f"{Path(p).name} ({r['xla_flags'] or 'no flags'})" for p, r in zip(paths, runs))
    lines = [head + " | all equal |", "|---|" + "---|" * (len(runs) + 1)]
    for what, get in ([(f"imitation {k}", lambda r, k=k: r["passes"][0]["imitation"].get(k)) for k in keys]
                      + [(f"{m} evaluations", lambda r, m=m: r["passes"][0].get(m, {}).get("eval_digest"))
                         for m in methods]):
        vals = [get(r) for r in runs]
        lines.append(f"| {what} | " + " | ".join(v or "-" for v in vals) + f" | {len(set(vals)) == 1} |")
    return "\n".join(lines) + "\n"


def validate(config: C.CompareConfig) -> None:
    """compare's checks (one line each); --merge takes repeat_*.json files, so only their existence is checked."""
    if not config.merge:
        return C.validate(config)
    for path in config.merge:
        if not Path(path).is_file():
            raise FileNotFoundError(f"--merge {path}: no such file")


def main(config: C.CompareConfig, env: Any = None) -> dict:
    validate(config)
    if config.merge:
        text = compare_files(config.merge)
        print(text)
        return {"text": text}
    t0 = time.time()
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    relay, play, version, _ = load_relay_data(config.data)
    env = KitchenEnv(config.env) if env is None else env
    goals = make_goals(C.goal_names(config), play, config.data.goal_state)
    passes, contexts, programs = [], [], None
    for _ in range(PASSES):
        p, ctx = one_pass(config, env, goals, relay, play, programs)
        programs = ctx.programs
        passes.append(p)
        contexts.append(ctx)
    diffs = [{"/".join(map(str, k)): max_abs_diff(contexts[0].imitations[k], v) for k, v in ctx.imitations.items()}
             for ctx in contexts]
    result = {"config": {"methods": list(config.methods), "seeds": list(config.seeds),
                         "iterations": config.iterations, "physics": config.physics,
                         "eval_rollouts": config.eval_rollouts, "imitation_steps": config.imitation_steps},
              "data_version": version, "device": jax.devices()[0].device_kind,
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "commit": common.git_commit(),
              "command": common.command_line(), "passes": passes, "imitation_max_abs_diff": diffs,
              "repeats_identical": all(p == passes[0] for p in passes[1:]), "seconds": time.time() - t0}
    text = summary(result)
    print(text)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    common.atomic_write_bytes(out / f"repeat_{config.tag}.json", json.dumps(result, indent=1).encode())
    return result


if __name__ == "__main__":
    common.run_preset_cli(main, C.CompareConfig, validate, C.PRESETS, "tiny",
                          "Repeatability of experiments.compare's imitation and evaluations", None)

