"""The K-goal program's configuration and its stages after fine-tuning, shared by `experiments.rpl_all` (the
whole pipeline) and `experiments.distill` (a finished run's teachers distilled again): the settings
(`RPLAllConfig`, its presets), the goal list, the distillation rounds and the evaluation of every stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import jax
import jax.numpy as jnp
import tyro

from experiments import common
from experiments.datasets import DataConfig, goal_states_meta
from experiments.evaluation import make_goal_evaluator
from experiments.finetune_config import FineTuneConfig
from rpl_jax import kitchen_rules as KR
from rpl_jax.distill import DistillConfig, add_samples, empty_buffer, label_goals, make_distill
from rpl_jax.env_mjx import KitchenConfig
from rpl_jax.pg import NPGConfig
from rpl_jax.rollout import hierarchical_rollout
from rpl_jax.rrf import RRFConfig
from rpl_jax.train import index_tree

# fold_in(PRNGKey(seed), .) of each stage after fine-tuning (experiments.distill derives them the same way)
DISTILL_KEY, EVAL_KEY = 3, 4


@dataclasses.dataclass(frozen=True)
class RPLAllConfig(FineTuneConfig):
    """RPL on many compound goals at once. Defaults are the `tiny` preset (a CPU smoke run); the settings shared
    with experiments.rpl are in `FineTuneConfig` (iterations, checkpoints, seed, run_dir, RIL, data, policy, ...).

    Attributes:
      goals: compound goals (each comma-separated element names); empty: the 17 evaluation goals.
      num_goals: use only the first N of `goals` (0: all).
      keep_checkpoints: newest checkpoints kept.
      success_target: a goal counts as reached at the first iteration whose training success >= this.
      distill_rollouts: rollouts per goal per distillation round.
      out_dir: where all_goals.md/json are copied.
      final_stage_seconds: with stop_after_seconds, the seconds the distillation and the final evaluations need (one
        stage that cannot stop midway); an invocation whose fine-tuning ends with less than this left of its limit
        stops there, the last iteration checkpointed, and the next (--resume) does only them, whatever its limit (0:
        always go on).
      env: kitchen environment (its episode_length must cover the RRF path length).
      rrf: fine-tuning settings (flags without prefix: --variant, --num-rollouts, ...).
      distill: distillation settings.
    """

    keep_checkpoints: int = 2
    goals: tuple[str, ...] = ()
    num_goals: int = 2
    success_target: float = 0.9
    distill_rollouts: int = 2
    out_dir: str = "results"
    final_stage_seconds: float = 0.0
    env: KitchenConfig = KitchenConfig(episode_length=30)  # noqa: RUF009 (frozen)
    rrf: Annotated[RRFConfig, tyro.conf.OmitArgPrefixes, tyro.conf.AvoidSubcommands] = RRFConfig(  # noqa: RUF009
        num_rollouts=2, num_steps=30, demo_batch_size=32, iril_capacity=4)
    distill: DistillConfig = DistillConfig(  # noqa: RUF009 (frozen)
        batch_size=64, capacity=4096, dagger_rounds=1, steps_per_round=20)


PRESETS: dict[str, RPLAllConfig] = {
    "tiny": RPLAllConfig(),
    "paper": RPLAllConfig(
        num_goals=0, iterations=300, iters_per_chunk=5, checkpoint_every=10, eval_rollouts=100,
        distill_rollouts=100, out_dir="results", ril_steps=20_000, ril_chunk_steps=1_000,
        data=DataConfig(num_demos=400), env=KitchenConfig(), rrf=RRFConfig(npg=NPGConfig(delta=0.05)),
        # 20,000 Adam steps per round, not DistillConfig's 2,000: on the stock run's 17 teachers 2,000 left the
        # student at 22.5-31 % and 20,000 reached 38 % (100,000: 36 %; results/distill_stock_17goals).
        distill=DistillConfig(steps_per_round=20_000)),
}


def goal_names(config: RPLAllConfig) -> list[tuple[str, ...]]:
    names = [KR.parse_goal(g) for g in config.goals] if config.goals else [tuple(g) for g in KR.EVAL_GOALS]
    return names[: config.num_goals] if config.num_goals else names


def broadcast_params(params, k: int):
    """One policy -> the same policy stacked K times, so shared and per-goal policies use one compiled program."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), params)


def distill_teachers(env, config: RPLAllConfig, teachers, student, goals, key, log=print):
    """Round 0 on teacher rollouts, then DAgger rounds on student rollouts; returns (student, metrics list)."""
    r, t, h = config.distill_rollouts, config.rrf.num_steps, config.rrf.high_period
    k_goals = goals.state.shape[0]

    def rollouts(params, key):
        def one(p, g, k):
            ro = hierarchical_rollout(env, p, k, jax.tree.map(lambda x: jnp.broadcast_to(x, (r,) + x.shape), g),
                                      t, h, deterministic=False)
            return ro.states[:-1], ro.subgoals, ro.valid

        return jax.vmap(one)(params, goals, jax.random.split(key, k_goals))

    # One compiled program for both: the student is broadcast to K copies.
    collect = jax.jit(rollouts)
    label = jax.jit(lambda states, subgoals, valid: label_goals(teachers, states, goals.state, subgoals, valid))
    init, train_chunk = make_distill(config.distill)
    chunk = jax.jit(train_chunk, static_argnames="num_steps")
    state = init(student)
    buffer = empty_buffer(config.distill.capacity)
    history = []
    for round_ in range(config.distill.dagger_rounds + 1):
        k_roll, k_train = jax.random.split(jax.random.fold_in(key, round_))
        states, subgoals, valid = collect(teachers if round_ == 0 else broadcast_params(state.params, k_goals),
                                          k_roll)
        buffer = jax.jit(add_samples)(buffer, label(states, subgoals, valid))
        state, metrics = chunk(state, buffer, k_train, num_steps=config.distill.steps_per_round)
        m = common.scalars(metrics)
        history.append({"round": round_, **m})
        log(f"distill round {round_} ({'teacher' if round_ == 0 else 'student'} rollouts): loss "
            f"{m['distill/loss']:.3f}, low KL {m['distill/low_kl']:.3f}, high KL {m['distill/high_kl']:.3f}")
    return state.params, history


def evaluate_stages(env, config: RPLAllConfig, names, goals, ril_params, teachers, student, root) -> list[dict]:
    """Each stage's policy on every goal, policy means, `config.eval_rollouts` worlds per goal and one key
    (fold_in(root, EVAL_KEY)) for all three: the RIL policy, teacher k on goal k, the student on every goal.
    Returns one row per goal (`names` [K]): success and step completion of each stage."""
    k = len(names)
    evaluate = make_goal_evaluator(env, config.eval_rollouts, config.rrf.num_steps, config.rrf.high_period)
    k_eval = jax.random.fold_in(root, EVAL_KEY)
    ev_ril = jax.device_get(evaluate(broadcast_params(ril_params, k), goals, k_eval))
    ev_ft = jax.device_get(evaluate(teachers, goals, k_eval))
    ev_st = jax.device_get(evaluate(broadcast_params(student, k), goals, k_eval))
    tasks = "eval/success_tasks" in ev_ft  # FrankaKitchen-v1's own count, where the env reports its elements
    return [{"goal": ", ".join(g), "ril_success": float(ev_ril["eval/success"][j]),
             "finetuned_success": float(ev_ft["eval/success"][j]),
             "distilled_success": float(ev_st["eval/success"][j]),
             "finetuned_step_completion": float(ev_ft["eval/step_completion"][j]),
             "distilled_step_completion": float(ev_st["eval/step_completion"][j]),
             **({"ril_success_tasks": float(ev_ril["eval/success_tasks"][j]),
                 "finetuned_success_tasks": float(ev_ft["eval/success_tasks"][j]),
                 "distilled_success_tasks": float(ev_st["eval/success_tasks"][j])} if tasks else {})}
            for j, g in enumerate(names)]


def save_goal_policies(root, names: list[tuple[str, ...]], goals: KR.Goal, policies, meta: dict) -> None:
    """Each goal's policy of `policies` ([K] stacked, the goals `names` / `goals` in order) as a plain policy
    checkpoint `root/<goal slug>/` at step meta["iteration"], with `meta` plus its goal and goal state: what
    `experiments.evaluate` and `experiments.transfer` load alone, without the play data."""
    host = jax.device_get(policies)
    for j, g in enumerate(names):
        policy = index_tree(host, j)
        common.save_policy(Path(root) / KR.goal_slug(g), meta["iteration"], policy,
                           common.policy_meta(policy, goal=list(g), **goal_states_meta(names, goals, only=j), **meta))
