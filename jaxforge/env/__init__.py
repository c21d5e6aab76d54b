"""Env layer: the heating line as a functional MDP core (observation, action mapping, reward, reset) and
the wrappers around it (domain randomisation, shield, time limit, episode metrics, auto-reset)."""

from jaxforge.env.heating import (OBJECTIVE_TERMS, EnvConfig, EnvParams, EnvState, HeatingEnv, RewardWeights,
                                  episode_objective)
from jaxforge.env.production import ProductionEnv, production_slots
from jaxforge.env.scenarios import SCENARIOS, Scenario, validate_scenario
from jaxforge.env.spaces import Box
from jaxforge.env.wrappers import (AutoReset, DomainRandomization, EpisodeMetrics, Shield, TimeLimit, Wrapper,
                                   hot_zones, wrap)

def core_env(config: EnvConfig):
    """The MDP core for a static configuration: :class:`ProductionEnv` in mode "production" (a shift, bars end to
    end, unannounced stops), else :class:`HeatingEnv` (one bar per episode, the paper's setting)."""
    return ProductionEnv(config) if config.mode == "production" else HeatingEnv(config)


__all__ = [
    "ProductionEnv",
    "core_env",
    "production_slots",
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
