"""Env layer: the heating line as a functional MDP (observation, action mapping, reward, reset)."""

from jaxforge.env.heating import (OBJECTIVE_TERMS, EnvConfig, EnvParams, EnvState, HeatingEnv, RewardWeights,
                                  episode_objective)
from jaxforge.env.scenarios import SCENARIOS, Scenario, validate_scenario
from jaxforge.env.spaces import Box

__all__ = [
    "OBJECTIVE_TERMS",
    "SCENARIOS",
    "Box",
    "EnvConfig",
    "EnvParams",
    "EnvState",
    "HeatingEnv",
    "RewardWeights",
    "Scenario",
    "episode_objective",
    "validate_scenario",
]
