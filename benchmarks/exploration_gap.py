"""How far is the relay policy RRF samples from the one it is scored on? A CPU analysis in C MuJoCo.

    python -m benchmarks.exploration_gap --preset paper --physics c --goals 'microwave,kettle,light switch,slide cabinet' \
        --seeds 0 1 --data.dataset .data/play_c400.npz --finetune-log-std -3 [--env.reset-noise 0.1]

RRF's training rollouts sample both levels (`rollout.hierarchical_rollout`: the high level at the log-std relay
imitation gave it, the low level at `--finetune-log-std`), while every evaluation acts with both levels' means. If
the sampled policy rarely completes the goal, the low level's fine-tuning signal comes from a policy unlike the one
scored, and fine-tuning can lower the evaluated success while it raises the sampled one. For each (goal, seed) RIL
initialisation of `experiments.compare` (same data, keys and training) this scores four ways of acting on the same
evaluation worlds: means (the evaluation), high mean + low sampled, high sampled + low mean, both sampled (RRF's
training rollouts). Takes `experiments.compare`'s flags (its --methods are ignored); prints a Markdown table and
writes it, with the high level's mean std in the data's units, to `--out-dir`/exploration_gap_<tag>.{md,json}.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from experiments import compare as C
from experiments.datasets import load_relay_data, make_goals
from experiments.evaluation import evaluate_act_c
from rpl_jax import train
from rpl_jax.env_mjx import KitchenEnv
from rpl_jax.networks import hierarchical_act, policy_apply
from rpl_jax.rrf import with_log_std  # RRF's own init step: the low level samples exactly as in training

MODES = {  # name -> (high level samples, low level samples)
    "means (evaluation)": (False, False),
    "high mean, low sampled": (False, True),
    "high sampled, low mean": (True, False),
    "both sampled (RRF training)": (True, True),
}


def sampled_step(high_period: int, sample_high: bool, sample_low: bool):
    """`c_rollout.policy_step`'s act protocol for a relay policy whose levels may sample: the policy is
    (params, key), and step t acts with `hierarchical_act` (as training does) under fold_in(key, t) split over the
    B worlds. Pure; jit it once."""
    step = jax.vmap(functools.partial(hierarchical_act, high_period=high_period,
                                      deterministic=(not sample_high, not sample_low)),
                    in_axes=(None, 0, 0, 0, None, 0))

    def act(policy, states, goals, t, subgoals):
        params, key = policy
        keys = jax.random.split(jax.random.fold_in(key, t), states.shape[0])
        return step(params, keys, states, goals, t, subgoals)

    return act


def high_std(params, relay_states: np.ndarray) -> float:
    """The high level's mean std per output dimension (the data's units) at a few demo states."""
    _, log_std = jax.vmap(policy_apply, in_axes=(None, 0, 0))(params.high, relay_states, relay_states)
    return float(jnp.mean(jnp.exp(log_std)))


def main(config: C.CompareConfig, env=None) -> dict:
    C.validate(config)
    common.enable_compilation_cache(Path(config.data.cache_dir) / "jax")
    relay, play, version, _ = load_relay_data(config.data)
    env = KitchenEnv(config.env) if env is None else env
    names = C.goal_names(config)
    goals = make_goals(names, play, config.data.goal_state)
    ctx = C.Context(config, env, goals, relay, play)
    h = config.rrf.high_period
    acts = {m: jax.jit(sampled_step(h, *flags)) for m, flags in MODES.items()}
    probe = jnp.asarray(play.states[:8, 0])
    rows, t0 = [], time.time()
    for seed in config.seeds:
        params = ctx.imitation("ril", seed)
        if config.rrf.finetune_log_std is not None:
            params = with_log_std(params, config.rrf.finetune_log_std, both=False)
        eval_root = jax.random.fold_in(jax.random.PRNGKey(seed), 0x5EED)
        std = high_std(params, probe)
        for k, name in enumerate(names):
            goal = train.stack_trees([train.index_tree(goals, k)])
            row = {"seed": seed, "goal": ", ".join(name), "high_std": std}
            for m, act in acts.items():
                policy = (params, jax.random.fold_in(jax.random.PRNGKey(seed), 1000 + k))
                ev = evaluate_act_c(env, act, policy, jax.random.fold_in(eval_root, k), goal, config.eval_rollouts)
                row[m] = {"success": float(ev["eval/mean_success"]),
                          "step_completion": float(ev["eval/mean_step_completion"])}
            rows.append(row)
            print(f"seed {seed}, {row['goal']}: " + ", ".join(
                f"{m} {100 * row[m]['success']:.1f} %" for m in MODES), flush=True)
    table = format_table(rows, config, version, time.time() - t0)
    print(table)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"exploration_gap_{config.tag}"  # not Path.with_suffix: a tag like "noise0.1" has a dot
    (out / f"{stem}.md").write_text(table)
    (out / f"{stem}.json").write_text(json.dumps({"rows": rows, "commit": common.git_commit()}, indent=1))
    return {"rows": rows}


def format_table(rows: list[dict], config: C.CompareConfig, version: str, seconds: float) -> str:
    lines = ["| way of acting | success (mean +- std over goals x seeds) | step completion |", "|---|---|---|"]
    for m in MODES:
        s = np.array([r[m]["success"] for r in rows]) * 100
        c = np.array([r[m]["step_completion"] for r in rows])
        lines.append(f"| {m} | {s.mean():.1f} +- {s.std():.1f} % | {c.mean():.2f} +- {c.std():.2f} |")
    lines += ["", f"- {len(rows)} (goal, seed) RIL policies of `experiments.compare`, {config.eval_rollouts} worlds "
              f"each in C MuJoCo; reset noise {config.env.reset_noise} rad; low-level log-std "
              f"{config.rrf.finetune_log_std}; high level's mean std {np.mean([r['high_std'] for r in rows]):.3f}",
              f"- data {version}; commit {common.git_commit()}; {seconds:.0f} s"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    common.run_preset_cli(main, C.CompareConfig, C.validate, C.PRESETS, "tiny",
                          "Sampled vs mean relay policies of RIL in C MuJoCo", None)
