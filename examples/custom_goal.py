"""Relay fine-tuning (RRF) on your own compound goal and config, under your own jax.jit / lax.scan.

    python -m examples.custom_goal --goal=kettle,light --iterations=2

`make_rrf(env, config, goal)` returns pure `init`, `train_iteration(state, key) -> (state, metrics)` and `update`;
nothing is jitted for you, so the loop is yours: here `lax.scan` over iterations, then `evaluate`, all in
one `jax.jit`. The sizes are tiny (2 rollouts x 30 steps, a random relay policy) so that it runs anywhere;
the paper's are 100 x 280 from a RIL-trained policy (`experiments/rpl.py`). `env` defaults to the MJX
kitchen (on CPU its compile takes minutes); any env with the KitchenEnv reset/step/State protocol works,
which is how the tests run this file on a toy env. For K goals at once, `jax.vmap(train_iteration)` over
K stacked `RRFState`s.
"""

from __future__ import annotations

import argparse

import jax

from rpl_jax import (KitchenEnv, NPGConfig, PolicyConfig, RRFConfig, evaluate, init_hierarchical, make_goal,
                     make_rrf, stack_goals)


def main(env=None, iterations: int = 2, goal: str = "microwave,kettle,light switch,slide cabinet",
         num_rollouts: int = 2, num_steps: int = 30, seed: int = 0) -> dict[str, jax.Array]:
    """Runs `iterations` NPG-RPL iterations on `goal`; returns per-iteration training metrics ([iterations]
    arrays, "rrf/*", "npg/*", "value/*") and the final deterministic evaluation ("eval/*")."""
    env = KitchenEnv() if env is None else env
    target = make_goal(goal)  # Goal(state [30], elements [7])
    config = RRFConfig(variant="npg", finetune="low", low_reward="euclidean", num_rollouts=num_rollouts,
                       num_steps=num_steps, high_period=30, npg=NPGConfig(delta=0.05))
    init, train_iteration, _ = make_rrf(env, config, target)
    k_policy, k_init, k_train, k_eval = jax.random.split(jax.random.PRNGKey(seed), 4)
    params = init_hierarchical(k_policy, PolicyConfig())  # or the HierarchicalParams of a RIL run
    state = init(k_init, params)  # dapg / iril: init(k_init, params, relay_data)

    @jax.jit
    def run(state, k_train, k_eval):
        state, history = jax.lax.scan(train_iteration, state, jax.random.split(k_train, iterations))
        scores = evaluate(env, state.params, k_eval, stack_goals([target]), num_rollouts, num_steps,
                          high_period=config.high_period)
        return state, {**history, **scores}

    state, metrics = run(state, k_train, k_eval)
    return metrics


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--goal", default="microwave,kettle,light switch,slide cabinet")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--num-rollouts", type=int, default=2)
    parser.add_argument("--num-steps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = main(iterations=args.iterations, goal=args.goal, num_rollouts=args.num_rollouts,
               num_steps=args.num_steps, seed=args.seed)
    for name in ("rrf/low_return", "rrf/step_completion", "npg/kl"):
        print(name, jax.device_get(out[name]))
    print("eval/mean_success", float(out["eval/mean_success"]))
