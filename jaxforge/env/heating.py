"""The heating line as a functional MDP core (paper 3.5), gymnax-1.0 shaped.

``env = HeatingEnv(EnvConfig(...))`` is stateless.  ``reset(key, params) -> (obs, state)`` draws the
bar's initial state (stock temperature and profile, head position, when the stop comes) from
``params.scenario`` on the line ``params.line``; ``step(key, state, action, params) -> (obs, state,
reward, terminated, truncated, info)`` is one control period: dynamics, observation, reward.  It never
resets and never truncates.  What is not the MDP lives in :mod:`jaxforge.env.wrappers`: domain
randomisation of the line's physics, the safety shield, the time limit, episode metrics and the
automatic reset (with ``info["final_obs"]`` and the reset pool); :func:`jaxforge.env.wrappers.wrap`
assembles the standard stack.

The plant is data: the line description (``EnvConfig.plant``, a line file) says which zones the
controller drives (one action entry each), which run at fixed powers, where the pyrometers are, the
recipe and the temperature windows.

* Action: the controlled zones' powers in ``[-1, 1]^n``, mapped linearly to ``[0, P_max]``.  Actions
  outside ``[-1, 1]`` are clipped, NaN counts as 0 W; both are reported in ``info["power_fault"]``.
  Fixed zones run at their line-file powers (reduced holding powers during a warm hold).
* Observation ``"full"`` (paper): segment temperatures, head and tail position, time, plus the warm-hold
  flag and hold progress; ``"pyrometer"``: the pyrometer readings and whether a bar is under each (what
  the real line measures) instead of the segment temperatures.  Temperatures are normalised as their
  deviation from the target profile at their position (20 K per unit), positions by the line length,
  time by the time limit.
* Reward (paper): ``R_even = clip(-log10(mean |T - T_target(zone)|), -2, 1)``, ``R_heat = -5`` when any
  element is above the limit, ``R_move`` = head position scaled to [0, 3]; plus ``R_exit`` (same form as
  R_even, over the pieces cut in the step), which the paper does not have (weight 0 in ``--preset paper``).
* Process objective (for gradient methods, not a reward): ``info`` carries differentiable per-step terms,
  ``exit_sq_error`` (sum over the pieces cut in the step of ``((T_exit - target) / 5 K)^2``), ``pieces_cut``
  and ``overheat_sq`` (this step's growth of ``sum(relu(T_max - (limit - 3 K))^2)`` over the elements'
  running maxima); :func:`episode_objective` turns an episode's sums into one number.  The gradient optimum
  (:mod:`jaxforge.evaluate.optimum`) and the gradient fine-tuning (:mod:`jaxforge.agents.finetune`) minimise it.

The env layer knows the twin, never the agents.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.env import scenarios as scn
from jaxforge.env.spaces import Box
from jaxforge.estimate import Estimator, EstimatorConfig, EstimatorParams, EstimatorState, estimator_params, measurement
from jaxforge.twin import (WARM_HOLD, HeatingLine, LineConfig, LineDescription, LineParams, LineState,
                           constant_schedule, default_line, line_params)
from jaxforge.twin import pyrometers as pyr

MODES = ("normal", "warm-hold", "production")
OBSERVATIONS = ("full", "pyrometer", "estimated", "tracked")
#: The observations that are the "full" one read from an estimate instead of the twin's own temperatures: the
#: same grid, the same layout and scale ("estimated": the ensemble filter's segment temperatures of one bar;
#: "tracked": the bar tracker's bound along the line).  A policy trained on "full" reads them as they are
#: (``--init-from`` carries it over, docs/training.md).
READS_FULL = ("estimated", "tracked")
SENSORS = ("ideal", "faulty")
SHIELDS = ("auto", "on", "off")
SAFETY_FILTERS = ("on", "off")
#: Which zones the safety filter may reduce: the controlled ones, or every zone (the line's interlock on the
#: fixed zones too, as continuous production always has).
SAFETY_ZONES = ("controlled", "all", "fixed")
#: Where the safety filter's prediction of the controlled zones starts: the twin's own state (the truth in
#: simulation) or the bar tracker's bound built from what the line measures (continuous production, as the edge
#: controller runs it: :mod:`jaxforge.estimate.tracking`).
SAFETY_STATES = ("twin", "tracked")
#: K above the required window's top (1090 C on the default line) that the safety filter lets an element under a
#: controlled zone reach (every mode).  A piece hotter than that there leaves the shear above the window: the tracked
#: policy's 22 scrapped pieces of 200 held-out shifts all peaked at 1094.7-1096.3 C (under the 1097 C the temperature
#: limit allows) and left at 1090.0-1091.8 C; held at 1093 C none did (docs/production.md).  A single bar's scrap
#: after a warm hold is the same kind (docs/training.md, "The window's top in every mode").
WINDOW_MARGIN_K = 3.0


def check_tracked(mode: str, observation: str, safety_filter: str, safety_zones: str, safety_state: str,
                  where: str = "") -> None:
    """ValueError unless the bar tracker's settings fit: the observation or safety state "tracked" needs continuous
    production (several bars), and "tracked" safety the filter on with a controlled zone to filter.  ``where``
    prefixes the field names ("EnvConfig.")."""
    if observation == "tracked" and mode != "production":
        raise ValueError(f"{where}observation 'tracked' is the bar tracker of continuous production (several bars): "
                         f"it needs mode 'production', got {mode!r} (one bar: 'estimated')")
    if safety_state == "tracked" and (mode != "production" or safety_filter != "on" or safety_zones == "fixed"):
        raise ValueError(f"{where}safety_state 'tracked' is the filter on the bar tracker of continuous production: "
                         f"it needs mode 'production' (got {mode!r}), safety_filter 'on' (got {safety_filter!r}) and "
                         f"safety_zones 'controlled' or 'all' (got {safety_zones!r}: 'fixed' filters no controlled "
                         f"zone)")


PROFILE_POINTS = 301  # target profile grid (0.1 m on the 30 m line)
OBS_TEMPERATURE_SCALE = 20.0  # K per unit of observed temperature deviation
OBS_CLIP = 5.0
EXIT_ERROR_SCALE = 5.0  # K: an exit error of this size is one unit of the objective's tracking term
OVERHEAT_MARGIN = 3.0  # K below the maximum temperature where the objective's overheat term starts
OBJECTIVE_TERMS = ("exit_sq_error", "pieces_cut", "overheat_sq")  # info keys summed for episode_objective


def episode_objective(exit_sq_error, pieces_cut, overheat_sq, overheat_weight=10.0):
    """One episode's process objective from the sums of its per-step ``info`` terms (lower is better):
    the mean squared exit error of its pieces in units of 5 K, plus ``overheat_weight`` times the summed
    squared excess of every element's maximum over 1097 C (a margin the discrete shear and the sub-step
    sampling cannot eat)."""
    return exit_sq_error / jnp.maximum(pieces_cut, 1.0) + overheat_weight * overheat_sq


def stock_profile(key, scenario: scn.Scenario, n_segments: int):
    """(n_segments,) C, tail to head: a bar from the stock yard drawn from ``scenario`` with ``key`` (its mean
    temperature, a linear head-to-tail gradient and a sine ripple of random period and phase)."""
    k_draw, k_phase = jax.random.split(key)
    d = scn.sample(k_draw, scenario)
    u = (jnp.arange(n_segments) + 0.5) / n_segments  # 0 at the tail, 1 at the head
    periods, phase = jax.random.uniform(k_phase, (2,), minval=jnp.array([0.5, 0.0]),
                                        maxval=jnp.array([2.0, 2 * jnp.pi]))
    return d["bar_temperature"] + d["profile_gradient"] * (u - 0.5) + d["profile_ripple"] * jnp.sin(
        2 * jnp.pi * periods * u + phase)


def _default_plant() -> LineDescription:
    return default_line()


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of the environment (changes the compiled graph)."""

    line: LineConfig = LineConfig()
    """The twin's static configuration (segments, sub-steps, ...); its zones and coils match ``plant``."""
    mode: str = "normal"
    """"normal" (DRL_n) or "warm-hold" (DRL_wh: production, warm hold, restart)."""
    observation: str = "full"
    """"full" (segment temperatures, as in the paper), "pyrometer" (pyrometer readings only) or "estimated"
    (the segment temperatures as the estimator (:mod:`jaxforge.estimate`) infers them from the pyrometers,
    the powers and the movement: what a ``full`` policy is given on a real line); in continuous production
    "tracked": the bar tracker's bound of every bar's temperatures (:mod:`jaxforge.estimate.tracking`) on the
    ``full`` observation's grid, from what the line measures."""
    sensors: str = "ideal"
    """"ideal" pyrometers read the true surface temperature; "faulty" ones read it through
    :mod:`jaxforge.twin.pyrometers` with ``EnvParams.pyrometer_faults`` (noise, bias, dropouts, sticking,
    scale).  What the "pyrometer" and "estimated" observations and the PID controller see."""
    estimator_members: int = 32
    """Ensemble size of the estimator ("estimated" observation)."""
    shield: str = "auto"
    """Safety shield (:class:`jaxforge.env.wrappers.Shield`): "auto" (on for bars longer than 10 m), "on", "off"."""
    safety_filter: str = "off"
    """Predictive safety filter (:class:`jaxforge.env.wrappers.SafetyFilter`): "on" or "off".  Off here so that
    a bare ``EnvConfig()`` keeps the env's numerics; an experiment (``EnvSection.safety_filter``) turns it on."""
    safety_zones: str = "controlled"
    """Zones the safety filter may reduce: "controlled" (the policy's), or "all": the fixed zones too, the line's
    interlock (their recipe can overheat a held-out bar before the controlled zones reach it); continuous
    production filters all zones with either; "fixed": the line's interlock alone, the controlled zones as the
    policy asks (what the twin PLC runs under a controller without a filter of its own)."""
    safety_state: str = "twin"
    """Where the filter's prediction of the controlled zones starts: "twin" (the twin's own temperatures: the
    truth in simulation) or "tracked" (continuous production only: the bar tracker's upper bound of every bar's
    temperatures from the pyrometers, the zone powers and the bar positions, what the edge controller has; the
    line's interlock on the fixed zones stays on the twin's state, the PLC's own).  Evaluates a production policy as
    it is deployed."""
    safety_iterations: int = 1
    """Secant refinements of the filter's per-zone power scale after its two bracketing predictions (one
    twin period each): 1 costs three predicted periods per control step."""
    plant: LineDescription = dataclasses.field(default_factory=_default_plant)
    """The line description (``jaxforge.twin.load_line``): zones, controlled zones, pyrometers, limits."""

    def __post_init__(self):
        for name, allowed in (("mode", MODES), ("observation", OBSERVATIONS), ("shield", SHIELDS),
                              ("sensors", SENSORS), ("safety_filter", SAFETY_FILTERS),
                              ("safety_zones", SAFETY_ZONES), ("safety_state", SAFETY_STATES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        check_tracked(self.mode, self.observation, self.safety_filter, self.safety_zones, self.safety_state,
                      "EnvConfig.")
        if not isinstance(self.safety_iterations, int) or not 1 <= self.safety_iterations <= 8:
            raise ValueError(f"EnvConfig.safety_iterations must be an integer in [1, 8], got {self.safety_iterations!r}")
        if self.line.n_bars != 1:
            raise ValueError(f"EnvConfig.line.n_bars must be 1 (one bar per episode; production sets its own bar "
                             f"slots from the line file), got {self.line.n_bars}")
        if self.mode == "production":
            if self.observation == "estimated" or self.sensors == "faulty":
                raise ValueError("EnvConfig.mode 'production' runs on ideal sensors with the 'full' or 'pyrometer' "
                                 f"observation (the estimator follows one bar), got observation "
                                 f"{self.observation!r}, sensors {self.sensors!r}")
            if max(self.line.n_radial, self.plant.radial_rings) > 1:
                raise ValueError("EnvConfig.mode 'production' needs a lumped twin (radial_rings = 1) for now, got "
                                 f"{max(self.line.n_radial, self.plant.radial_rings)} rings")
        layout = (self.plant.n_zones, self.plant.coils_per_zone)
        if (self.line.n_zones, self.line.coils_per_zone) != layout:
            raise ValueError(f"EnvConfig.line has {self.line.n_zones} zones x {self.line.coils_per_zone} coils, the "
                             f"line {self.plant.source} {layout[0]} x {layout[1]}: build it with "
                             "jaxforge.twin.line_config(plant)")

    @property
    def controlled(self) -> tuple:
        return self.plant.controlled_zones

    @property
    def sensing(self) -> bool:
        """The state carries pyrometer readings (faulty sensors or an estimator in the loop)."""
        return self.sensors == "faulty" or self.observation == "estimated"

    @property
    def model(self) -> LineConfig:
        """The controller's twin (the estimator's model): ``line`` without the physics the line file of
        ``plant`` does not have (a test plant may add axial conduction)."""
        return dataclasses.replace(self.line, axial_conduction=self.plant.axial_conductivity > 0,
                                   n_radial=self.plant.radial_rings)

    @property
    def fixed(self) -> tuple:
        return self.plant.fixed_zones

    @property
    def spec(self):
        return self.plant.spec


def _pick(x, idx: tuple):
    """``x[..., idx]`` for static indices: a slice where they are contiguous."""
    if idx == tuple(range(idx[0], idx[0] + len(idx))):
        return x[..., idx[0]:idx[0] + len(idx)]
    return x[..., np.asarray(idx)]


@struct.dataclass
class RewardWeights:
    even: jnp.ndarray  # weight of R_even
    heat: jnp.ndarray  # weight of R_heat
    move: jnp.ndarray  # weight of R_move
    exit: jnp.ndarray  # weight of R_exit (not in the paper)
    heat_penalty: jnp.ndarray  # R_heat when overheated (-5 in the paper, given here as 5)
    move_scale: jnp.ndarray  # R_move at the line end (3)
    zone_weights: jnp.ndarray  # (n_zones,) weight of each zone's segments in the mean of R_even


@struct.dataclass
class EnvParams:
    line: LineParams  # nominal line; the scenario perturbs it at every reset
    scenario: scn.Scenario
    reward: RewardWeights
    target_profile: jnp.ndarray  # (n,) C, target temperature along the line (R_even), on a uniform grid 0..line_length
    target: jnp.ndarray  # C, target exit temperature (R_exit)
    production_power: jnp.ndarray  # (n_fixed,) W, the fixed zones in production
    hold_power: jnp.ndarray  # (n_fixed,) W, the fixed zones during a warm hold
    max_steps: jnp.ndarray  # int32, time limit (truncation)
    shield_margin: jnp.ndarray  # K below the maximum temperature at which the shield cuts a zone
    safety_margin: jnp.ndarray  # K below the maximum temperature the safety filter keeps every predicted element
    window_margin: jnp.ndarray  # K above the required window's top the safety filter lets an element under a
    #                             controlled zone reach (every mode, on the twin or the bar tracker; inf: the
    #                             temperature limit alone)
    safety_uncertainty: scn.Uncertainty  # the physics ranges the safety filter holds against (default: the scenario's)
    estimator: EstimatorParams  # the estimator's assumptions; its ``line`` is the controller's twin
    pyrometer_faults: pyr.PyrometerFaults  # what "faulty" pyrometers do (EnvConfig.sensors)
    zone_bias: jnp.ndarray  # K: with faulty sensors, one pyrometer per zone (drawn per episode) is off by +-this


@struct.dataclass
class Sensing:
    """What the line's sensors and the estimator remember within an episode (``EnvConfig.sensing``)."""

    faults: pyr.PyrometerFaults  # this episode's pyrometers (the per-zone biases drawn)
    pyrometers: pyr.PyrometerState
    reading: jnp.ndarray  # (n_pyrometers,) C, this period's readings (NaN: dropout)
    present: jnp.ndarray  # (n_pyrometers,) a bar under each pyrometer
    estimator: EstimatorState | None  # None unless the observation is "estimated"


@struct.dataclass
class EnvState:
    line: LineState
    params: LineParams  # this episode's line (randomised at reset by the DomainRandomization wrapper)
    upstream_scale: jnp.ndarray  # (n_fixed,) this episode's delivered fraction of the fixed zones' power
    step: jnp.ndarray  # int32 control steps in this episode
    extras: dict  # what the wrappers keep per episode (episode return, ...), by wrapper
    sensing: Sensing | None = None  # pyrometers and estimator (EnvConfig.sensing), else None
    production: object = None  # the shift's stops and running figures (jaxforge.env.production.Shift), else None


def _zone_regions(line_params: LineParams, coils_per_zone: int):
    """Start of each zone's region along the line (zone z runs to the start of zone z+1)."""
    return line_params.coil_start[::coils_per_zone]



@functools.lru_cache(maxsize=16)
def _jitted_simulate(line_config: LineConfig):
    """``jit(HeatingLine(line_config).simulate)``, one per line configuration: every env built on a line (an
    evaluation builds several) traces its nominal run once, the parameters being arguments."""
    return jax.jit(HeatingLine(line_config).simulate)


class HeatingEnv:
    """The MDP core over :class:`~jaxforge.twin.HeatingLine` with one bar per episode."""

    def __init__(self, config: EnvConfig | None = None):
        config = config or EnvConfig()
        self.config = config
        self.line = HeatingLine(config.line)
        self.spec = config.plant.spec
        # The estimator's members are the controller's twin, rings included (its temperature is the surface,
        # what the "full" observation of a radial line is too).
        self.estimator = Estimator(EstimatorConfig(line=config.model, n_members=config.estimator_members))
        self._pyrometer_zones = config.plant.pyrometer_zones()

    # ------------------------------------------------------------------------------------ params
    def default_params(self, scenario: str | scn.Scenario = "train", **overrides) -> EnvParams:
        """Default parameters; ``overrides`` may name any EnvParams field or reward weight."""
        plant = self.config.plant
        line_p = overrides.pop("line", None) or line_params(plant, self.config.line)
        # The controller's twin: the line file's own parameters unless a test plant differs from it.
        model_p = overrides.pop("model_line", None) or line_p
        scenario_name = scenario if isinstance(scenario, str) else "train"
        faults = dict(scn.SENSOR_FAULTS.get(scenario_name, {}))
        faults.update(overrides.pop("pyrometer_faults", {}) or {})
        zone_bias = faults.pop("zone_bias", 0.0)
        estimator = overrides.pop("estimator", None) or estimator_params(model_p)
        uncertainty = overrides.pop("safety_uncertainty", None)
        if isinstance(scenario, str) and scenario not in scn.SCENARIOS:
            raise ValueError(f"scenario must be one of {sorted(scn.SCENARIOS)}, got {scenario!r}")
        scenario_v = scn.SCENARIOS[scenario] if isinstance(scenario, str) else scenario
        scn.validate_scenario(scenario_v)
        uncertainty = scn.Uncertainty.from_scenario(scenario_v) if uncertainty is None else uncertainty
        scn.validate_uncertainty(uncertainty)
        reward_fields = {f for f in RewardWeights.__dataclass_fields__}
        reward = dict(even=1.0, heat=1.0, move=1.0, exit=1.0, heat_penalty=5.0, move_scale=3.0,
                      zone_weights=tuple(1.0 if z.controlled else 0.0 for z in plant.zones))
        for k in list(overrides):
            if k in reward_fields:
                reward[k] = overrides.pop(k)
        steps = self.line.steps_to_clear(line_p, head_position=0.0) + 8
        if self.config.mode == "warm-hold":
            steps += int(math.ceil(float(line_p.hold_duration) / float(line_p.control_period)))
        values = dict(
            target_profile=self.nominal_profile(model_p),
            target=self.spec.target,
            production_power=tuple(plant.recipe_power[list(self.config.fixed)]),
            hold_power=tuple(plant.hold_power[list(self.config.fixed)]),
            max_steps=steps,
            shield_margin=10.0,
            safety_margin=3.0,
            window_margin=WINDOW_MARGIN_K,
        )
        unknown = set(overrides) - set(values)
        if unknown:
            raise ValueError(f"unknown EnvParams field(s) {sorted(unknown)}; known: {sorted(values) + sorted(reward)}")
        values.update(overrides)
        self._validate_values(values, reward, plant)
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return EnvParams(
            line=line_p,
            scenario=scenario_v,
            reward=RewardWeights(**{k: f(v) for k, v in reward.items()}),
            target_profile=f(values["target_profile"]),
            target=f(values["target"]),
            production_power=f(values["production_power"]),
            hold_power=f(values["hold_power"]),
            max_steps=jnp.asarray(values["max_steps"], jnp.int32),
            shield_margin=f(values["shield_margin"]),
            safety_margin=f(values["safety_margin"]),
            window_margin=f(values["window_margin"]),
            safety_uncertainty=uncertainty,
            estimator=estimator,
            pyrometer_faults=pyr.make_faults(plant.n_pyrometers, **faults),
            zone_bias=f(zone_bias),
        )

    @staticmethod
    def _validate_values(values, reward, plant: LineDescription):
        def bad(name, allowed, v):
            raise ValueError(f"EnvParams.{name} must be {allowed}, got {v}")

        for name in ("even", "heat", "move", "exit", "heat_penalty", "move_scale"):
            v = np.asarray(reward[name], np.float64)
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                bad(f"reward.{name}", "finite and >= 0", v)
        zw = np.asarray(reward["zone_weights"], np.float64)
        if zw.shape != (plant.n_zones,) or np.any(zw < 0) or not np.any(zw > 0):
            bad("reward.zone_weights", f"{plant.n_zones} weights >= 0 (one per zone), not all 0", zw)
        if int(values["max_steps"]) < 1:
            bad("max_steps", ">= 1", values["max_steps"])
        for name in ("production_power", "hold_power"):
            v = np.asarray(values[name], np.float64)
            n_fixed = len(plant.fixed_zones)
            if v.shape != (n_fixed,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                bad(name, f"{n_fixed} finite powers >= 0 W (the fixed zones {plant.fixed_zones})", v)
        for name in ("shield_margin", "safety_margin"):
            if not 0 <= float(values[name]) <= 200:
                bad(name, "in [0, 200] K", values[name])
        if not (0 <= float(values["window_margin"]) <= 200 or float(values["window_margin"]) == math.inf):
            bad("window_margin", "in [0, 200] K or inf (off)", values["window_margin"])

    def nominal_profile(self, line_params: LineParams, n_points: int = PROFILE_POINTS) -> np.ndarray:
        """Target temperature along the line: the nominal recipe's trajectory, ending at 1070 C at the shear.

        The paper's R_even compares each element with "the target temperature at each zone"; the
        natural target inside a zone is where the nominal line (the recipe on the calibrated line) has the
        bar at that position, so the target is that trajectory, shifted so that it ends at the 1070 C exit
        target.  Zones with zero weight in ``reward.zone_weights`` are ignored.  The recipe is the line
        file's ``production_power_mw`` of every zone.
        """
        model = HeatingLine(self.config.model)
        n = model.steps_to_clear(line_params)
        recipe = jnp.asarray(self.config.plant.recipe_power)
        final, hist = _jitted_simulate(self.config.model)(line_params, model.initial_state(line_params),
                                                          constant_schedule(recipe, n))
        mid = self.config.line.n_segments // 2
        centres = np.asarray(model.segment_centres(line_params, hist.tail))[:, 0, mid]
        temps = np.asarray(hist.temperature)[:, 0, mid]
        keep = centres <= float(line_params.line_length)
        grid = np.linspace(0.0, float(line_params.line_length), n_points)
        profile = np.interp(grid, centres[keep], temps[keep])
        offset = self.spec.target - float(np.asarray(final.exit_temperature)[0, mid])
        return profile + offset

    def target_at(self, position, lp: LineParams, params: EnvParams):
        """Target temperature (C) at ``position`` (m along the line): ``params.target_profile`` sampled
        uniformly from the entry to the shear, linear in between, its end values outside.

        The same values as ``jnp.interp`` on the uniform grid, found by an index computation instead of a
        search (it runs for every segment at every step).
        """
        profile = params.target_profile
        n = profile.shape[-1]
        u = jnp.clip(position / lp.line_length * (n - 1), 0.0, n - 1.0)
        i = jnp.minimum(jnp.floor(u).astype(jnp.int32), n - 2)
        return profile[i] + (u - i) * (profile[i + 1] - profile[i])

    def zone_weight_at(self, position, lp: LineParams, zone_weights):
        """R_even weight of the zone region each position lies in (zone z runs from its first coil to
        the first coil of zone z+1; before the first zone counts as the first, after the last as the last)."""
        starts = _zone_regions(lp, self.config.line.coils_per_zone)
        weight = jnp.full(jnp.shape(position), zone_weights[0])
        for z in range(1, starts.shape[-1]):  # a comparison per zone: no search, no gather
            weight = jnp.where(position >= starts[z], zone_weights[z], weight)
        return weight

    # ------------------------------------------------------------------------------------ spaces
    @property
    def num_actions(self) -> int:
        """One action per controlled zone."""
        return len(self.config.controlled)

    def action_space(self, params: EnvParams | None = None) -> Box:
        return Box.uniform(-1.0, 1.0, (self.num_actions,))

    def observation_size(self) -> int:
        n = 2 * self.config.plant.n_pyrometers if self.config.observation == "pyrometer" else self.config.line.n_segments
        return n + 5

    def observation_space(self, params: EnvParams | None = None) -> Box:
        n = self.observation_size()
        low = np.full(n, -OBS_CLIP, np.float32)
        high = np.full(n, OBS_CLIP, np.float32)
        if self.config.observation == "pyrometer":
            low[self.config.plant.n_pyrometers:-5] = 0.0
            high[self.config.plant.n_pyrometers:-5] = 1.0
        low[-5:] = (-1.0, -1.0, 0.0, 0.0, 0.0)
        high[-5:] = (1.5, 1.5, 1.0, 1.0, 1.0)
        return Box(low, high, (n,))

    # ------------------------------------------------------------------------------------- reset
    def episode_line(self, lp: LineParams, draw: dict) -> LineParams:
        """This episode's line: ``lp`` with the stop of a warm-hold episode set from the scenario draw
        (the hold starts when the head reaches the drawn position); no stop in normal mode."""
        if self.config.mode == "warm-hold":
            period = lp.control_period
            hold_start = jnp.round((draw["hold_head_position"] - draw["head_position"]) / lp.line_speed / period) * period
            return lp.replace(hold_start=jnp.maximum(hold_start, period))
        return lp.replace(hold_start=jnp.asarray(jnp.inf, lp.hold_start.dtype))

    def reset(self, key, params: EnvParams):
        """A bar at the entry drawn from ``params.scenario`` (stock temperature, profile, head position),
        on the line ``params.line`` as it is (the physics is randomised by the DomainRandomization wrapper,
        from the same draw: ``scenarios.sample(split(key)[0], scenario)``)."""
        k_draw, _ = jax.random.split(key)
        d = scn.sample(k_draw, params.scenario)
        lp = self.episode_line(params.line, d)
        profile = stock_profile(key, params.scenario, self.config.line.n_segments)
        line_state = self.line.initial_state(lp, temperature_c=profile[None, :], head_position=d["head_position"])
        upstream_scale = jnp.ones(len(self.config.fixed), jnp.float32)
        state = EnvState(line=line_state, params=lp, upstream_scale=upstream_scale, step=jnp.asarray(0, jnp.int32),
                         extras={})
        if self.config.sensing:
            # Its own stream (folded in), so that adding sensors changes no other draw of the episode.
            state = state.replace(sensing=self._start_sensing(jax.random.fold_in(key, 0x5E45), state, params))
        return self.observation(state, params), state

    # ---------------------------------------------------------------------------------- sensing
    def _start_sensing(self, key, state: EnvState, params: EnvParams) -> Sensing:
        k_bias, k_pyro, k_read, k_est = jax.random.split(key, 4)
        faults = params.pyrometer_faults
        if self.config.sensors == "faulty":
            faults = faults.replace(bias=faults.bias + pyr.one_biased_per_zone(k_bias, self._pyrometer_zones,
                                                                               params.zone_bias))
        else:
            faults = pyr.PyrometerFaults.none(self.config.plant.n_pyrometers)
        ps = pyr.initial_state(k_pyro, faults, self.config.plant.n_pyrometers, self.config.line.n_segments,
                               state.params.ambient_temperature)
        reading, present, ps = self._read(k_read, faults, ps, state)
        est = None
        if self.config.observation == "estimated":
            est = self.estimator.init(params.estimator, k_est, state.line.tail[0])
        return Sensing(faults=faults, pyrometers=ps, reading=reading, present=present, estimator=est)

    def _read(self, key, faults, ps, state: EnvState):
        lp, ls = state.params, state.line
        true, present, segment = self.line.pyrometer_view(lp, ls.tail[0], self.line.temperature(lp, ls)[0],
                                                          ls.sheared[0])
        reading, ps = pyr.read(key, faults, ps, true, present, segment, lp.ambient_temperature)
        return reading, present, ps

    def _sense(self, key, state: EnvState, params: EnvParams, zone_power) -> Sensing:
        """The period's readings, and the estimator's update with them and the period's powers and movement."""
        sensing = state.sensing
        reading, present, ps = self._read(key, sensing.faults, sensing.pyrometers, state)
        est = sensing.estimator
        if est is not None:
            ls = state.line
            est = self.estimator.update(params.estimator, est,
                                        measurement(reading, present, zone_power, ls.tail[0], ls.mode))
        return sensing.replace(pyrometers=ps, reading=reading, present=present, estimator=est)

    def measured_pyrometers(self, state: EnvState):
        """What the line's pyrometers report now (C, NaN for a dropout) and whether a bar is under each:
        the faulty sensors' readings with ``EnvConfig.sensing``, else the true surface temperatures."""
        if state.sensing is not None:
            return state.sensing.reading, state.sensing.present
        return self.pyrometer_readings(state.params, state.line)

    # ------------------------------------------------------------------------------ observation
    def observation(self, state: EnvState, params: EnvParams):
        """Normalised observation.  Temperatures enter as their deviation from the target profile at
        their position, in units of ``OBS_TEMPERATURE_SCALE`` K (clipped to +-``OBS_CLIP``): a 1 K error
        then is a visible input, where ``T / 1000`` would bury it under the 20-1100 C swing along the line.
        """
        lp, ls = state.params, state.line
        if self.config.observation == "pyrometer":
            temps, present = self.measured_pyrometers(state)
        elif self.config.observation == "estimated":
            temps = self.estimator.temperature(params.estimator, state.sensing.estimator)[0]
            present = self.estimator.on_line(state.sensing.estimator)
        else:
            temps, present = self.line.temperature(lp, ls)[0], ~ls.sheared[0]
        return self.observation_from_measurements(params, lp, temps, present, ls.tail[0], ls.time,
                                                  ls.mode == WARM_HOLD, ls.mode_time)

    def observation_from_measurements(self, params: EnvParams, lp: LineParams, temperature, present, tail, time,
                                      in_hold, hold_time):
        """The observation from what is measured (the deployed controller builds it from OPC-UA values).

        ``temperature``/``present``: the pyrometer readings (C) and whether a bar is under each
        (``"pyrometer"``), or the segment temperatures and whether each segment is still on the line
        (``"full"``); ``tail`` (m), ``time`` (s since the bar's episode began), ``in_hold`` and
        ``hold_time`` (s into the warm hold).
        """
        if self.config.observation == "pyrometer":
            pos = self.line.pyrometer_positions(lp)
            present = present & jnp.isfinite(temperature)  # a dropout reads as no reading
            dev = jnp.where(present, jnp.where(present, temperature, 0.0) - self.target_at(pos, lp, params), 0.0)
            temps = jnp.concatenate([jnp.clip(dev / OBS_TEMPERATURE_SCALE, -OBS_CLIP, OBS_CLIP),
                                     present.astype(jnp.float32)])
        else:
            centres = self.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
            dev = temperature - self.target_at(centres, lp, params)
            temps = jnp.where(present, jnp.clip(dev / OBS_TEMPERATURE_SCALE, -OBS_CLIP, OBS_CLIP), 0.0)
        horizon = params.max_steps.astype(jnp.float32) * lp.control_period
        in_hold = jnp.asarray(in_hold).astype(jnp.float32)
        hold_progress = jnp.where(in_hold > 0, hold_time / lp.hold_duration, 0.0)
        return jnp.concatenate([
            temps,
            jnp.stack([(tail + lp.bar_length) / lp.line_length, tail / lp.line_length,
                       time / horizon, in_hold, hold_progress]),
        ]).astype(jnp.float32)

    def pyrometer_readings(self, lp: LineParams, ls: LineState):
        """Temperature seen by each (perfect) pyrometer (C) and whether a bar is under it (ambient where none is)."""
        temps, present, _ = self.line.pyrometer_view(lp, ls.tail[0], self.line.temperature(lp, ls)[0], ls.sheared[0])
        return temps, present

    # -------------------------------------------------------------------------------------- step
    def action_fault(self, action):
        """True for every action entry that is NaN or outside [-1, 1]."""
        action = jnp.asarray(action, jnp.float32)
        return jnp.isnan(action) | (action < -1.0) | (action > 1.0)

    def action_to_power(self, action, params: EnvParams):
        """Map policy actions in [-1, 1] to the controlled zones' powers in [0, P_max] W; clip and flag bad
        actions."""
        action = jnp.asarray(action, jnp.float32)
        fault = self.action_fault(action)
        a = jnp.clip(jnp.where(jnp.isnan(action), -1.0, action), -1.0, 1.0)
        p_max = _pick(params.line.zone_max_power, self.config.controlled)
        return 0.5 * (a + 1.0) * p_max, fault

    def power_to_action(self, zone_power, params: EnvParams):
        """Inverse of :meth:`action_to_power`: the controlled zones' powers (W) as actions in [-1, 1]."""
        p_max = _pick(params.line.zone_max_power, self.config.controlled)
        return jnp.clip(2.0 * jnp.asarray(zone_power, jnp.float32) / p_max - 1.0, -1.0, 1.0)

    def controlled_power(self, zone_power):
        """The controlled zones' entries of a (..., n_zones) array of zone powers."""
        return _pick(zone_power, self.config.controlled)

    def zone_powers(self, state: EnvState, params: EnvParams, controlled):
        """All zones' powers (W): the fixed zones at their production or warm-hold power (times this
        episode's converter drift), the controlled zones at ``controlled``."""
        holding = self.is_holding(state)
        upstream = jnp.where(holding, params.hold_power, params.production_power) * state.upstream_scale
        fixed, ctrl = self.config.fixed, self.config.controlled
        if fixed + ctrl == tuple(range(self.config.plant.n_zones)):
            return jnp.concatenate([upstream, controlled])
        order = np.argsort(np.asarray(fixed + ctrl))
        return jnp.concatenate([upstream, controlled])[order]

    def reward(self, state_old: EnvState, state: EnvState, params: EnvParams):
        lp, ls = state.params, state.line
        w = params.reward
        temps = self.line.temperature(lp, ls)[0]
        centres = self.line.segment_centres(lp, ls.tail)[0]
        in_line = ~ls.sheared[0] & (centres >= 0.0)
        weight = jnp.where(in_line, self.zone_weight_at(centres, lp, w.zone_weights), 0.0)
        err = jnp.abs(temps - self.target_at(centres, lp, params))
        mean_err = jnp.sum(weight * err) / jnp.maximum(jnp.sum(weight), 1e-6)
        r_even = jnp.where(jnp.sum(weight) > 0, jnp.clip(-jnp.log10(jnp.maximum(mean_err, 1e-6)), -2.0, 1.0), 0.0)
        cut = ls.sheared[0] & ~state_old.line.sheared[0]
        n_cut = jnp.sum(cut)
        deviation = jnp.abs(ls.exit_temperature[0] - params.target)
        if self.line.config.n_radial > 1:  # a piece not heated through is off by its excess over the criterion
            deviation = deviation + self.through_heating_excess(ls)
        exit_err = jnp.sum(jnp.where(cut, deviation, 0.0)) / jnp.maximum(n_cut, 1)
        r_exit = jnp.where(n_cut > 0, jnp.clip(-jnp.log10(jnp.maximum(exit_err, 1e-6)), -2.0, 1.0), 0.0)
        overheated = jnp.max(jnp.where(~state_old.line.sheared[0], ls.max_temperature[0], -jnp.inf)) > \
            self.spec.max_temperature
        r_heat = jnp.where(overheated, -w.heat_penalty, 0.0)
        head = ls.tail[0] + lp.bar_length
        r_move = w.move_scale * jnp.clip(head / lp.line_length, 0.0, 1.0)
        total = w.even * r_even + w.heat * r_heat + w.move * r_move + w.exit * r_exit
        return total, {"r_even": r_even, "r_heat": r_heat, "r_move": r_move, "r_exit": r_exit,
                       "overheated": overheated}

    def through_heating_excess(self, ls):
        """(n_segments,) K by which each piece's core-to-surface difference at the shear exceeds the line's
        through-heating criterion (``[limits] core_to_surface_c``); 0 where it meets it or is not cut yet.  Only
        a radial twin (``n_radial > 1``) has a core apart from the surface."""
        diff = jnp.abs(ls.exit_temperature[0] - ls.exit_core[0])
        return jnp.where(ls.sheared[0], jax.nn.relu(diff - self.spec.core_to_surface), 0.0)

    def objective_terms(self, state_old: EnvState, state: EnvState, params: EnvParams) -> dict:
        """The differentiable per-step terms of the process objective (see :func:`episode_objective`)."""
        ls, old = state.line, state_old.line
        cut = ls.sheared[0] & ~old.sheared[0]
        t_exit = jnp.where(cut, ls.exit_temperature[0], params.target)  # no NaN reaches the gradient
        if self.line.config.n_radial > 1:  # the through-heating excess counts as an exit error (radial twin)
            excess_k = jnp.where(cut, self.through_heating_excess(ls), 0.0)
            t_exit = t_exit + jnp.where(t_exit >= params.target, excess_k, -excess_k)
        limit = self.spec.max_temperature - OVERHEAT_MARGIN
        excess = lambda t: jnp.sum(jax.nn.relu(t - limit) ** 2)  # noqa: E731
        return {
            "exit_sq_error": jnp.sum(jnp.where(cut, ((t_exit - params.target) / EXIT_ERROR_SCALE) ** 2, 0.0)),
            "pieces_cut": jnp.sum(cut).astype(jnp.float32),
            "overheat_sq": excess(ls.max_temperature[0]) - excess(old.max_temperature[0]),
        }

    def is_holding(self, state: EnvState):
        """True while the line is in warm hold, or enters it within the coming control period."""
        ls, lp = state.line, state.params
        return (ls.mode == WARM_HOLD) | ((ls.time >= lp.hold_start) & ~ls.hold_done)

    def step(self, key, state: EnvState, action, params: EnvParams):
        """One control period (gymnax's ``step_env``): never resets, never truncates (``truncated`` is
        False; the TimeLimit wrapper sets it).  After the episode's end the state simply goes on (the bar
        is past the shear), which is what an evaluation or a gradient through a whole episode wants.
        ``key`` drives the faulty pyrometers (``EnvConfig.sensing``); the twin is deterministic once the
        episode is drawn."""
        controlled, fault = self.action_to_power(action, params)
        zone_power = self.zone_powers(state, params, controlled)
        line_state, record = self.line.step(state.params, state.line, zone_power)
        stepped = state.replace(line=line_state, step=state.step + 1)
        if self.config.sensing:
            stepped = stepped.replace(sensing=self._sense(key, stepped, params, record.zone_power))
        reward, parts = self.reward(state, stepped, params)
        terminated = self.line.bar_done(line_state)
        obs = self.observation(stepped, params)

        spec = self.spec
        exit_t = line_state.exit_temperature[0]
        cut = line_state.sheared[0]
        info = dict(parts)
        info.update(self.objective_terms(state, stepped, params))
        good = cut
        if self.line.config.n_radial > 1:  # radial twin: a piece counts only if heated through as well
            through = cut & (jnp.abs(exit_t - line_state.exit_core[0]) <= spec.core_to_surface)
            good = through
            info.update(exit_core=jnp.where(cut, line_state.exit_core[0], jnp.nan),
                        pieces_through_heated=jnp.sum(through))
        info.update(
            zone_power=zone_power,
            power_fault=fault,
            pieces=jnp.sum(cut),
            pieces_desired=jnp.sum(good & (exit_t >= spec.desired_low) & (exit_t <= spec.desired_high)),
            pieces_required=jnp.sum(good & (exit_t >= spec.required_low) & (exit_t <= spec.required_high)),
            episode_overheated=line_state.peak_temperature > spec.max_temperature,
            exit_temperature=jnp.where(cut, exit_t, jnp.nan),
            peak_temperature=line_state.peak_temperature,
            energy_kwh_per_tonne=line_state.energy.electrical / 3.6e6 / (state.params.bar_mass / 1000.0),
        )
        if self.config.observation == "estimated":
            info.update(self.estimate_errors(state, stepped, params))
        return obs, stepped, reward, terminated, jnp.asarray(False), info

    def estimate_errors(self, state_old: EnvState, state: EnvState, params: EnvParams) -> dict:
        """How far the estimate is from the truth this period (K, NaN where there is nothing to compare):
        at the shear (``estimate_error_exit``, per piece cut in the period: estimated minus true exit
        temperature; on a radial line with a radial estimator also ``estimate_error_exit_core``, of the
        core) and at the end of the last fixed zone (``estimate_error_upstream``: the segment's surface
        there), with the readings the estimator rejected (``pyrometers_rejected``)."""
        est = state.sensing.estimator
        ls, lp = state.line, state.params
        cut = ls.sheared[0] & ~state_old.line.sheared[0]
        err_exit = jnp.where(cut, self.estimator.exit_temperature(est) - ls.exit_temperature[0], jnp.nan)
        mean, _ = self.estimator.temperature(params.estimator, est)
        cpz, first = self.config.line.coils_per_zone, self.config.controlled[0]
        x = lp.coil_end[max(first, 1) * cpz - 1]  # end of the zone before the first controlled one
        i, inside = self.line.segment_at(lp, ls.tail[0], x)
        t_true = self.line.temperature(lp, ls)[0]
        err_up = jnp.where(inside & ~ls.sheared[0, i], mean[i] - t_true[i], jnp.nan)
        rejected = jnp.sum(est.rejected - state_old.sensing.estimator.rejected)
        errors = {"estimate_error_exit": err_exit, "estimate_error_upstream": err_up, "pyrometers_rejected": rejected}
        if self.line.config.n_radial > 1 and self.estimator.n_rings > 1:  # the core, never measured, at the shear
            errors["estimate_error_exit_core"] = jnp.where(cut, self.estimator.exit_core(est) - ls.exit_core[0],
                                                           jnp.nan)
        return errors

    def episode_metrics(self, info) -> dict:
        """Per-episode figures to log at an episode's end (the EpisodeMetrics wrapper reads them from the
        last step's ``info``): fractions of the pieces in the desired and required windows, overheating."""
        pieces = jnp.maximum(info["pieces"], 1).astype(jnp.float32)
        return {"desired": info["pieces_desired"] / pieces, "required": info["pieces_required"] / pieces,
                "overheated": info["episode_overheated"].astype(jnp.float32)}
