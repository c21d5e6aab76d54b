"""Evaluation of controllers on the same episodes: the trained policy against the recipe, PID control
and the gradient optimum through the twin (``python -m jaxforge.evaluate RUN_DIR``).

Application layer: uses env and agents, never the other way round.
"""

from jaxforge.evaluate.controllers import pid, policy, recipe, schedule, search_recipe, tune_pid
from jaxforge.evaluate.optimum import OptimumConfig, optimise
from jaxforge.evaluate.rollout import Controller, cost, episode_keys, metrics, run_episodes
from jaxforge.evaluate.suite import EvalConfig, evaluate

__all__ = ["Controller", "EvalConfig", "OptimumConfig", "cost", "episode_keys", "evaluate", "metrics", "optimise",
           "pid", "policy", "recipe", "run_episodes", "schedule", "search_recipe", "tune_pid"]
