"""The report of `experiments.compare`: a method's curves over seeds (`aggregate`), the Markdown table, the
figure and the JSON it writes after every method (`write_report`, named by `output_stem`), and `--merge`, which
checks that compare_*.json files are runs of one comparison (`read_merge`) and writes them as one report
(`merge`).

Kept apart from the command (`compare`: its config, resuming and training loop), which no other module imports,
so `config` (a `compare.CompareConfig`) is typed `Any` here."""

from __future__ import annotations

import io
import json
import textwrap
import time
from pathlib import Path
from typing import Any

from experiments import common  # first: it sets XLA_FLAGS

import jax
import numpy as np

from experiments.compare_methods import METHODS

# Settings that change neither a run's numbers nor its report's name (`output_stem`).
_VOLATILE = ("progress", "out_dir", "tag", "merge", "resume", "stop_after", "stop_after_seconds",
             "checkpoint_every", "iters_per_chunk")
# What runs must share to be merged into one table: the same comparison, apart from the methods.
_MERGE_KEYS = ("seeds", "batch_seeds", "goals", "iterations", "num_rollouts", "num_steps", "eval_rollouts",
               "imitation_steps", "data_version", "physics")
_MERGE_DEFAULTS = {"physics": "mjx"}
# Config fields runs of one comparison may differ in (where and how they ran, which methods, how often they were
# evaluated); every other setting (reset noise, fine-tuning flags, networks, ...) must be equal.
_MERGE_FREE = _VOLATILE + ("methods", "physics_threads", "eval_every", "data.dataset", "data.cache_dir")
# The shared fine-tuning settings the flat and hierarchical baselines read (the relay methods read all of them).
_RRF_READ = {
    "flat": ("rrf.eps", "rrf.num_rollouts", "rrf.num_steps", "rrf.demo_batch_size", "rrf.npg."),
    "hrl": ("rrf.eps", "rrf.num_rollouts", "rrf.num_steps", "rrf.low_reward", "rrf.high_reward", "rrf.high_period",
            "rrf.npg.", "rrf.npg_high"),
}


def output_stem(config: Any) -> str:
    if config.tag:
        return f"compare_{config.tag}"
    fields = {k: v for k, v in common.without_added_defaults(common.to_jsonable(config)).items() if k not in _VOLATILE}
    return f"compare_{common.config_hash(fields, length=8)}"


def aggregate(per_seed: list[dict]) -> dict:
    """Runs of one method over seeds -> curves [S K, P] and mean / std over goals x seeds. FrankaKitchen-v1's task
    count ("success_tasks") comes along where every seed's evaluation reported it (the kitchen; not a toy env, not
    a method checkpointed before compare recorded it)."""
    out = {"points": per_seed[0]["points"], "seconds": float(sum(r["seconds"] for r in per_seed)),
           "info": [r["info"] for r in per_seed]}
    keys = ["success", "success_ever", "step_completion", "train_success"]
    if all("success_tasks" in r["curves"] for r in per_seed):
        keys.append("success_tasks")
    for k in keys:
        runs = np.concatenate([r["curves"][k] for r in per_seed], axis=0)
        out[k] = runs
        out[f"{k}_mean"] = runs.mean(axis=0) if runs.size else np.zeros(runs.shape[1])
        out[f"{k}_std"] = runs.std(axis=0) if runs.size else np.zeros(runs.shape[1])
    return out


def format_table(results: dict[str, dict], info: dict) -> str:
    lines = [f"# {info['title']}", "",
             ("| method | success at iteration 0 | final success | change in success | best success | "
              "final success, tasks counted as FrankaKitchen-v1 | "
              "final step completion | change in step completion | last training success | seconds |"),
             "|---|---|---|---|---|---|---|---|---|---|"]

    def pm(r, k, i, scale=100.0, unit=" %"):
        return f"{scale * r[f'{k}_mean'][i]:.1f} +- {scale * r[f'{k}_std'][i]:.1f}{unit}"

    def change(r, k, scale=100.0, unit=" pts", digits=1):
        # Each member's last evaluation minus its own first: a run's policies at iteration 0 move with rounding
        # (GPU processes, processors: BENCHMARKS), so the paired change is the fairer comparison between runs.
        d = scale * (np.asarray(r[k])[:, -1] - np.asarray(r[k])[:, 0])
        mean = float(np.round(d.mean(), digits)) + 0.0  # + 0.0: no "-0.0"
        return f"{mean:+.{digits}f} +- {d.std():.{digits}f}{unit}"

    for name, r in results.items():
        best = int(np.argmax(r["success_mean"]))
        train = (f"{100 * r['train_success_mean'][-1]:.1f} %" if r["train_success"].shape[1] else "-")
        tasks = pm(r, "success_tasks", -1) if "success_tasks" in r else "-"
        lines.append(f"| {METHODS[name].label} (`{name}`) | {pm(r, 'success', 0)} | {pm(r, 'success', -1)} | "
                     f"{change(r, 'success')} | {100 * r['success_mean'][best]:.1f} % (it. {r['points'][best]}) | "
                     f"{tasks} | "
                     f"{pm(r, 'step_completion', -1, 1.0, '')} | {change(r, 'step_completion', 1.0, '', 2)} | "
                     f"{train} | {r['seconds']:.0f} |")
    seeds = ", ".join(map(str, info["seeds"]))
    lines += ["", (f"- {info['num_goals']} goals x {len(info['seeds'])} seeds ({seeds}); mean +- std over goals x "
                   "seeds; success: every goal element done at the last step of an evaluation episode "
                   f"({info['eval_rollouts']} worlds per goal, policy means; the same evaluation keys for every "
                   "method); tasks counted as FrankaKitchen-v1: every goal element reached at some step of the "
                   "episode, each once when first reached (its remove_task_when_completed=True)"),
              (f"- fine-tuning budget per goal: {info['iterations']} iterations x {info['num_rollouts']} rollouts x "
               f"{info['num_steps']} steps; imitation: {info['imitation_steps']} Adam steps"),
              f"- goals: {'; '.join(info['goals'])}",
              f"- data: {info['data_version']} ({info['num_demos']} demos); device {info['device']}; physics "
              f"{'C MuJoCo on the host' if info.get('physics') == 'c' else 'MJX (KitchenEnv)'}",
              f"- commit {info['commit']}", f"- command: `{info['command']}`", ""]
    return "\n".join(lines)


def curve_colours(n: int) -> list[tuple[float, float, float]]:
    """n distinct colours for the learning curves, in legend order.

    More methods than the default cycle's 10 colours (Fig. 5 has 11) take tab20's ten dark colours first, then its
    light ones: tab20 lists each dark colour beside its light one, so in its own order neighbours look alike.
    """
    from matplotlib import colormaps

    if n <= 10:
        return list(colormaps["tab10"].colors[:n])
    tab20 = colormaps["tab20"].colors
    ordered = tab20[0::2] + tab20[1::2]
    # Past 20 (all of METHODS at once) colours repeat; the legend and the table still name every curve.
    return [ordered[i % len(ordered)] for i in range(n)]


def plot(results: dict[str, dict], info: dict, path: Path) -> None:
    """Success and step completion vs iteration, mean +- std over goals x seeds, command and commit below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), squeeze=False)
    panels = (("success", "success rate", 1.0), ("step_completion", "step completion", np.inf))
    colours = curve_colours(len(results))
    for ax, (key, ylabel, top) in zip(axes[0], panels):
        for i, (name, r) in enumerate(results.items()):
            x, mean, std = np.asarray(r["points"]), r[f"{key}_mean"], r[f"{key}_std"]
            (line,) = ax.plot(x, mean, marker="o" if len(x) < 30 else None, label=name, color=colours[i])
            # The spread band stays within what the metric can take (a rate in [0, 1], a count >= 0).
            ax.fill_between(x, np.clip(mean - std, 0.0, top), np.clip(mean + std, 0.0, top), color=line.get_color(),
                            alpha=0.2)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(info["title"], fontsize=10)
    footer = textwrap.fill(f"commit {info['commit']}  |  {info['command']}", width=190)
    fig.text(0.01, 0.01, footer, fontsize=6, family="monospace")
    # A merged table's command runs to several lines: keep them clear of the axis labels.
    fig.tight_layout(rect=(0, min(0.3, 0.035 * (footer.count("\n") + 1) + 0.02), 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    common.atomic_write_bytes(path, buf.getvalue())


def _title(done: int, todo: int, num_goals: int, num_seeds: int) -> str:
    """A report's title; `done` of the `todo` methods have finished (a partial report says so)."""
    def n(count: int, noun: str) -> str:
        return f"{count} {noun}" + ("" if count == 1 else "s")

    methods = n(todo, "method") if done == todo else f"{done} of {n(todo, 'method')}"
    return f"RPL vs baselines: {methods}, {n(num_goals, 'goal')}, {n(num_seeds, 'seed')}"


def _info(config: Any, names, version: str, num_demos: int, t_start: float, done: int,
          earlier: dict | None = None) -> dict:
    """The report's settings; `done` methods of config.methods have finished. `earlier`: the commits, devices and
    seconds of the invocations a --resume continues (joined with this one's)."""
    info = {"title": _title(done, len(config.methods), len(names), len(config.seeds)),
            "command": common.command_line(), "commit": common.git_commit(), "seeds": list(config.seeds),
            "batch_seeds": config.batch_seeds and len(config.seeds) > 1,
            "num_goals": len(names), "goals": [", ".join(g) for g in names], "iterations": config.iterations,
            "num_rollouts": config.rrf.num_rollouts, "num_steps": config.rrf.num_steps,
            "eval_rollouts": config.eval_rollouts, "imitation_steps": config.imitation_steps,
            "data_version": version, "num_demos": num_demos, "device": jax.devices()[0].device_kind,
            "physics": config.physics, "seconds": time.time() - t_start}
    if earlier:
        for k in ("commit", "device"):
            info[k] = _union(t for t in (earlier.get(k, ""), info[k]) if t)
        info["seconds"] += earlier.get("seconds", 0.0)
    return info


def write_report(config: Any, results: dict[str, dict], info: dict,
                 sources: list[dict] | None = None, run_config: dict | None = None) -> tuple[dict, str]:
    """Writes <out-dir>/<stem>.md, .png and .json for the methods in `results` (called after every method, so a
    run killed part-way keeps the methods it finished). The JSON's "config" is `run_config` if given (a merge:
    the settings of the runs merged, not of the merging command), else `config`. Returns (paths, Markdown
    table)."""
    out = Path(config.out_dir)
    stem = output_stem(config)
    paths = {"md": out / f"{stem}.md", "png": out / f"{stem}.png", "json": out / f"{stem}.json"}
    text = format_table(results, info)
    if sources:
        text += "".join(f"- merged from `{s['file']}`: commit {s['commit']}, device {s['device']}, "
                        f"command `{s['command']}`\n" for s in sources)
    common.atomic_write_text(paths["md"], text)
    plot(results, info, paths["png"])
    body = {"info": info, "config": run_config if run_config is not None else common.to_jsonable(config),
            "methods": {k: {"label": METHODS[k].label, **v} for k, v in results.items()}}
    if sources:
        body["sources"] = sources
    common.write_json(paths["json"], body)
    return {k: str(v) for k, v in paths.items()}, text


# ---------------------------------------------------------------------------------------------- merging


def _flat_fields(fields: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in fields.items():
        if isinstance(v, dict):
            out.update(_flat_fields(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _as_named_methods(saved: dict) -> tuple[dict, dict]:
    """(methods, config) of a saved run with `--high-rollout mean` given to every method written as the methods
    that name it (rpl_iril -> rpl_iril_high_mean, the config's high_rollout back to "sample"), so such a run merges
    beside the paper's RPL. Left as saved where a method it changed has no such name (e.g. the oracle)."""
    methods, config = saved["methods"], saved["config"]
    if config.get("rrf", {}).get("high_rollout", "sample") != "mean":
        return methods, config
    renamed = {}
    for name, r in methods.items():
        m = METHODS.get(name)
        if m is not None and m.kind in ("rpl", "oracle") and m.high_rollout is None:
            if f"{name}_high_mean" not in METHODS:
                return methods, config
            name = f"{name}_high_mean"
        renamed[name] = r
    return renamed, {**config, "rrf": {**config["rrf"], "high_rollout": "sample"}}


def _reads(kind: str, field: str) -> bool:
    """Whether a method of `kind` depends on the config field (dotted): a run of nearest neighbour merges beside
    RPL runs of any fine-tuning flags, as it fine-tunes nothing."""
    top = field.split(".")[0]
    if top in _MERGE_FREE or field in _MERGE_FREE:
        return False
    if top in ("ril", "policy", "imitation_steps", "imitation_chunk_steps"):
        return kind != "nearest"
    if top == "rrf":
        return kind in ("rpl", "oracle") or any(field.startswith(p) for p in _RRF_READ.get(kind, ()))
    only = {"hiro_period": "hrl", "hiro_low_reward": "hrl", "flat_reward": "flat", "flat_log_std": "flat",
            "oracle_threshold": "oracle"}
    return only.get(field, kind) == kind


def _results_of(saved: dict) -> dict:
    """One method's results as `aggregate` returns them, from a report's JSON (its curves as float64 arrays)."""
    return {k: (v if k in ("points", "info", "seconds") else np.asarray(v, np.float64))
            for k, v in saved.items() if k != "label"}


def read_merge(paths: tuple[str, ...]) -> tuple[dict, list[dict], dict, dict]:
    """The compare_*.json files of one comparison: (results by method, sources, the first run's info, the runs'
    config with every method). ValueError (one line) where they are not runs of the same comparison: the same
    goals, seeds, budget and evaluation (`_MERGE_KEYS` of their info), and the same value of every setting that
    methods of two files both depend on (`_reads`; not where they ran or which methods: `_MERGE_FREE`)."""
    results, sources, ref, run_config = {}, [], None, None
    seen: dict[str, tuple] = {}  # setting -> (value, file) of the first file whose methods depend on it
    for path in paths:
        saved = json.loads(Path(path).read_text())
        info = saved["info"]
        methods, config = _as_named_methods(saved)
        if ref is None:
            ref, run_config = info, {**config, "methods": []}
        for k in _MERGE_KEYS:
            # Runs written before a key existed held its first value (every run before --physics was MJX).
            mine, theirs = info.get(k, _MERGE_DEFAULTS.get(k)), ref.get(k, _MERGE_DEFAULTS.get(k))
            if mine != theirs:
                raise ValueError(f"--merge: {path} differs from {paths[0]} in {k} "
                                 f"({mine!r} vs {theirs!r}); only runs of the same comparison merge")
        # A run written before a setting existed ran with its old-behaviour value.
        fields = {**common.ADDED_FIELDS, **_flat_fields(config)}
        kinds = {METHODS[n].kind for n in methods if n in METHODS}
        for k, v in sorted(fields.items()):
            if not any(_reads(kind, k) for kind in kinds):
                continue
            first, where = seen.setdefault(k, (v, path))
            if v != first:
                raise ValueError(f"--merge: {path} differs from {where} in setting {k} ({v!r} vs {first!r}); "
                                 "only runs of the same settings merge")
        for name, r in methods.items():
            if name in results:
                raise ValueError(f"--merge: method {name} is in more than one file ({path})")
            if name not in METHODS:
                raise ValueError(f"--merge: {path} has unknown method {name!r}; valid methods: {', '.join(METHODS)}")
            results[name] = _results_of(r)
        sources.append({"file": str(path), "commit": info["commit"], "device": info["device"],
                        "command": info["command"]})
    # The registry's order, not the files': a table merged from runs of W_l = 30 and of 15 / 60 / 120 reads 15 ... 120.
    results = {name: results[name] for name in METHODS if name in results}
    run_config["methods"] = list(results)
    return results, sources, ref, run_config


def _union(joined) -> str:
    """", "-joined lists (a merged file's commits or devices) as one list, each item once, in first-seen order."""
    return ", ".join(dict.fromkeys(item for text in joined for item in text.split(", ")))


def merge(config: Any, log=print) -> dict:
    """Combines the methods of several compare_*.json files of the same comparison into one report."""
    results, sources, ref, run_config = read_merge(config.merge)
    merged = {**ref, "title": _title(len(results), len(results), ref["num_goals"], len(ref["seeds"])),
              "command": common.command_line(), "commit": _union(s["commit"] for s in sources),
              "device": _union(s["device"] for s in sources)}
    paths, text = write_report(config, results, merged, sources=sources, run_config=run_config)
    log(text)
    log(f"wrote {paths['md']}, {paths['png']} and {paths['json']}")
    return {"results": results, "info": merged, "paths": paths}
