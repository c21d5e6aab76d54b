"""Env layer: the heating line as a functional MDP core (observation, action mapping, reward, reset) and
the wrappers around it (domain randomisation, shield, time limit, episode metrics, auto-reset)."""

from jaxforge.env.heating import (OBJECTIVE_TERMS, EnvConfig, EnvParams, EnvState, HeatingEnv, RewardWeights,
                                  episode_objective)
from jaxforge.env.scenarios import SCENARIOS, Scenario, validate_scenario
from jaxforge.env.spaces import Box
from jaxforge.env.wrappers import (AutoReset, DomainRandomization, EpisodeMetrics, Shield, TimeLimit, Wrapper,
                                   hot_zones, wrap)

__all__ = [
    "AutoReset",
    "DomainRandomization",
    "EpisodeMetrics",
    "Shield",
    "TimeLimit",
    "Wrapper",
    "hot_zones",
    "wrap",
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
