"""rpl_jax: Relay Policy Learning (Gupta et al., CoRL 2019) in JAX/MJX."""

from rpl_jax.env_mjx import KitchenConfig, KitchenEnv, State
from rpl_jax.goals import (ELEMENTS, EVAL_GOALS, PAPER_GOAL_A, SEQUENCES, Goal, make_goal, parse_goal,
                           stack_goals)
from rpl_jax.kitchen_model import KitchenModelConfig, build_model

__all__ = [
    "ELEMENTS", "EVAL_GOALS", "PAPER_GOAL_A", "SEQUENCES", "Goal", "KitchenConfig", "KitchenEnv",
    "KitchenModelConfig", "State", "build_model", "make_goal", "parse_goal", "stack_goals",
]
