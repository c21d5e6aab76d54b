"""The environment of an experiment, assembled from its configuration (validated, nothing compiled).

``build_env(exp, scenario=None) -> (env, env_params)``: the line file, the twin's static configuration,
the warm-hold pattern of a warm-hold run, the MDP core and the standard wrappers
(:func:`jaxforge.env.wrap`), the reward weights and the scenario.
"""

from __future__ import annotations

import json
from pathlib import Path

from jaxforge.env import EnvConfig, core_env, wrap
from jaxforge.experiment.config import Experiment
from jaxforge.twin import (MW, SEARCHED_PATTERN_FILE, LineDescription, line_config, line_params, resolve_line,
                           resolve_test_plant, substeps_for)

#: Scenarios run on the test plant (``exp.line.test_plant``) instead of the controller's line.
TEST_PLANT_SCENARIOS = ("mismatch",)


def load_hold_pattern(path: str | Path, plant: LineDescription) -> tuple[dict, dict]:
    """Line and env overrides from a pattern file written by ``python -m jaxforge.search``.

    ``zone2_hold_power_mw`` (what the search writes) is the warm-hold power of the last fixed zone before
    the controlled ones (zone 2 on the default line); ``fixed_hold_power_mw`` gives every fixed zone's."""
    data = json.loads(Path(path).read_text())
    pattern = data.get("best") or data
    line = {"hold_turns": [float(x) for x in pattern["hold_turns"]]}
    for key in ("hold_speed", "hold_duration"):
        if key in pattern:
            line[key] = float(pattern[key])
    env = {}
    hold = plant.hold_power[list(plant.fixed_zones)].copy()
    if "fixed_hold_power_mw" in pattern:
        values = [float(v) * MW for v in pattern["fixed_hold_power_mw"]]
        if len(values) != len(hold):
            raise ValueError(f"{path}: fixed_hold_power_mw must have {len(hold)} entries (the fixed zones of "
                             f"{plant.source}), got {len(values)}")
        env["hold_power"] = tuple(values)
    elif "zone2_hold_power_mw" in pattern and len(hold):
        hold[-1] = float(pattern["zone2_hold_power_mw"]) * MW
        env["hold_power"] = tuple(hold)
    return line, env


def hold_pattern_file(exp: Experiment) -> str | None:
    """The pattern file of a warm-hold run (None: the line file's own pattern, or normal mode)."""
    if exp.env.mode == "normal":
        return None  # normal production never holds
    return {"paper": None, "": None, "searched": str(SEARCHED_PATTERN_FILE)}.get(exp.env.hold_pattern,
                                                                               exp.env.hold_pattern)


def hold_recipe_power(exp: Experiment) -> float:
    """Controlled-zone power (W) of the warm-hold recipe: the pattern file's ``hold_power_mw`` (the searched
    pattern: 0.15 MW), else the line file's ``hold_power_mw`` of the first controlled zone; 0 in normal mode."""
    if exp.env.mode == "normal":
        return 0.0
    plant = resolve_line(exp.line.file)
    pattern_file = hold_pattern_file(exp)
    fallback = float(plant.hold_power[plant.controlled_zones[0]])
    if pattern_file is None:
        return fallback
    data = json.loads(Path(pattern_file).read_text())
    pattern = data.get("best") or data
    return float(pattern["hold_power_mw"]) * MW if "hold_power_mw" in pattern else fallback


def test_plant_of(exp: Experiment) -> LineDescription:
    """The plant of the "mismatch" scenario: ``exp.line.test_plant``, by default the mismatched default line
    for the default line (another line needs its own)."""
    if exp.line.test_plant:
        return resolve_test_plant(exp.line.test_plant)
    if resolve_line(exp.line.file) != resolve_line("default"):
        raise ValueError(f"the 'mismatch' scenario on the line {exp.line.file} needs a test plant with its layout: "
                         "--test-plant FILE")
    return resolve_test_plant("mismatched")


def sensors_for(observation: str, sensors: str = "auto") -> str:
    """"auto" sensors: faulty when the policy reads pyrometers ("pyrometer", "estimated")."""
    if sensors != "auto":
        return sensors
    return "faulty" if observation in ("pyrometer", "estimated") else "ideal"


def env_config(exp: Experiment, observation: str | None = None, plant: LineDescription | None = None,
               sensors: str | None = None) -> tuple[EnvConfig, dict, dict]:
    """The env's static configuration and the line and env overrides of the warm-hold pattern.
    ``observation``/``sensors``: instead of the experiment's; ``plant``: the physics underneath (a test
    plant with the line's layout: its conduction switches the twin's on)."""
    physics = plant
    plant = resolve_line(exp.line.file)
    pattern_file = hold_pattern_file(exp)
    line_overrides, overrides = load_hold_pattern(pattern_file, plant) if pattern_file else ({}, {})
    static = dict(n_segments=exp.line.segments)
    if line_overrides:
        # A faster warm-hold stroke than the roller speed needs more sub-steps (validated by the twin).
        static["n_hold_turns"] = len(line_overrides["hold_turns"])
        static["n_substeps"] = max(2, substeps_for(line_overrides.get("hold_speed", 0.0), exp.line.segments,
                                                   plant.bar_length, plant.control_period, plant.line_speed))
    observation = observation or exp.env.observation
    cfg = EnvConfig(line=line_config(physics or plant, **static), mode=exp.env.mode, observation=observation,
                    shield=exp.env.shield, safety_filter=exp.env.safety_filter, safety_zones=exp.env.safety_zones,
                    safety_state=exp.env.safety_state,
                    safety_iterations=exp.env.safety_iterations, plant=plant,
                    # "auto" in production: ideal (the faulty-pyrometer model follows one bar)
                    sensors=("ideal" if exp.env.mode == "production" and (sensors or exp.env.sensors) == "auto"
                             else sensors_for(observation, sensors or exp.env.sensors)))
    return cfg, line_overrides, overrides


def build_env(exp: Experiment, scenario: str | None = None, observation: str | None = None,
              sensors: str | None = None, plant=None, pyrometer_faults: dict | None = None,
              safety_filter: str | None = None):
    """The wrapped environment and its parameters for an experiment (validated, nothing compiled).

    A scenario of :data:`TEST_PLANT_SCENARIOS` runs on the test plant (``exp.line.test_plant``) while the
    controller's twin (target profile, estimator) stays the experiment's line.  ``observation``/``sensors``
    replace the experiment's (a full policy evaluated on the estimate: ``observation="estimated"``).
    ``plant``: the physics underneath (a line file or description with the experiment line's layout), for any
    scenario; ``pyrometer_faults``: keyword arguments of ``jaxforge.twin.pyrometers.make_faults`` and
    ``zone_bias``, over the scenario's (``jaxforge.env.scenarios.SENSOR_FAULTS``).  ``safety_filter``
    replaces the experiment's ("off" for the env a twin PLC plays: a line applies what it is sent; the filter
    belongs to the controller)."""
    scenario = scenario or exp.env.scenario
    if safety_filter is not None:
        # "off": the line a twin PLC plays, which applies what it is sent; a filter on the bar tracker is the
        # controller's, so the line's env runs none (its interlock on the fixed zones stays the twin's).
        state = {"safety_state": "twin"} if safety_filter == "off" else {}
        exp = exp.replace(env={"safety_filter": safety_filter, **state}).validate()
    test_plant = resolve_test_plant(plant) if plant is not None else (
        test_plant_of(exp) if scenario in TEST_PLANT_SCENARIOS else None)
    if test_plant is not None:
        test_plant.check_layout(resolve_line(exp.line.file))
    if scenario in TEST_PLANT_SCENARIOS and sensors is None:
        sensors = "faulty"  # the scenario is a real line's: the recipe, PID and pyrometer policies read faulty sensors
    cfg, line_overrides, overrides = env_config(exp, observation, test_plant, sensors)
    env = wrap(core_env(cfg))
    lp = line_params(cfg.plant, cfg.line, **line_overrides)
    if test_plant is not None:
        overrides["model_line"] = lp
        lp = line_params(test_plant, cfg.line, **line_overrides)
    e = exp.env
    overrides.update(even=e.w_even, heat=e.w_heat, move=e.w_move, exit=e.w_exit, safety_margin=e.safety_margin,
                     window_margin=e.window_margin)
    if exp.run.preset == "paper":
        overrides["zone_weights"] = (1.0,) * cfg.plant.n_zones
    if pyrometer_faults:
        overrides["pyrometer_faults"] = dict(pyrometer_faults)
    params = env.default_params(scenario, line=lp, **overrides)
    return env, params


def describe(exp: Experiment) -> dict:
    """What the env looks like from outside (sizes and names), for the run directory and artifacts."""
    cfg, _, _ = env_config(exp)
    plant = cfg.plant
    core = core_env(cfg)
    return {"line": plant.name, "line_file": plant.source, "zones": list(plant.zone_names),
            "controlled_zones": [plant.zone_names[i] for i in plant.controlled_zones],
            "num_actions": core.num_actions, "observation_size": core.observation_size(),
            "observation": cfg.observation, "mode": cfg.mode, "n_segments": cfg.line.n_segments,
            "n_pyrometers": plant.n_pyrometers}


