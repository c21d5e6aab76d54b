"""Continuous production as an MDP core: a shift of line time, bars end to end, stops nobody announces.

``ProductionEnv(EnvConfig(mode="production"))`` is gymnax-shaped like :class:`~jaxforge.env.heating.HeatingEnv`
and goes through the same wrappers (:func:`jaxforge.env.wrap`: physics per shift, safety filter, time limit,
episode metrics, auto-reset).  What differs from the paper's one-bar episode:

* **Bars end to end.**  The twin carries ``n_slots`` bars (enough to cover the line with one waiting at the
  entry, :func:`production_slots`); a bar whose every piece has passed the shear is replaced by a new one
  queued a pitch (bar length + ``[bar] gap_m``) behind the last (:meth:`HeatingLine.feed`).  Each new bar has
  its own stock temperature and profile drawn from the scenario (the bar-to-bar spread of a stock yard);
  the line's physics (coil efficiency, emissivity, diameter, grade, air) is drawn once per shift.
* **A shift starts in production:** the bars already in the heater on the nominal trajectory (the env's target
  profile), each one's stock deviation fading along the line; pieces that left before the shift do not count.
* **Unannounced stops** (``[production]`` of the line file): production runs for an exponentially distributed
  time (mean ``mean_time_between_stops_s``: a stop can come at any moment, wherever the bars are), then the line
  stops for a log-uniform draw from ``stop_duration_s`` and the warm-hold strokes repeat (``LineConfig.hold_repeat``,
  period the pattern's ``duration_s``) until the operator restarts; the fixed zones run at their hold powers.
  The controller is told that the line is stopped and for how long it has been, never how long it will be.
* **Judged on every piece of every bar:** ``info`` carries the shift's running counts: pieces, in the desired
  and required windows, and the same for the pieces that were in the heater (between the first coil and the
  shear) during a stop; the electrical energy and the tonnes sheared (kWh/t).

Observation (``"full"``: the twin's temperatures on a grid along the line; ``"pyrometer"``: the line's
pyrometers; ``"tracked"``: the bar tracker's temperatures on the same grid, built from what the line measures), each point's deviation from the target profile (20 K per unit, clipped) and whether a bar is there,
then four numbers: time into the shift, the stop flag, time into the stop (per the longest stop), time since the
restart (per 600 s).  Reward: R_even over every element in the line, R_exit over the pieces cut in the period,
R_heat when any element is above the limit; no R_move (the line moves the bars itself).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.env.heating import OBS_CLIP, OBS_TEMPERATURE_SCALE, EnvParams, EnvState, HeatingEnv, stock_profile
from jaxforge.env.spaces import Box
from jaxforge.estimate.tracking import BarTracker, TrackedMeasurement, TrackerParams, tracker_params
from jaxforge.twin import NORMAL, HeatingLine, LineParams

#: m between the points of the "full" production observation.
GRID_SPACING = 0.5
#: s: the time since a restart is observed in units of this (clipped at 1).
RESTART_SCALE = 600.0
#: K above the recipe's trajectory where a tracker started on a running line puts the pieces no reading has seen
#: yet: a bar's stock deviation fades along the heater (the held-out stock's is within 10 K of the trajectory in
#: zones 3-5), and these pieces are seen within a period or two (a pyrometer after every coil).
PRIOR_MARGIN = 20.0
#: Names of the per-shift figures in ``info["episode"]`` (the EpisodeMetrics wrapper) of a production env.
PRODUCTION_METRICS = ("desired", "required", "overheated", "desired_stop", "desired_no_stop", "stops")


def production_slots(line_length: float, bar_length: float, bar_gap: float) -> int:
    """Bar slots the twin needs for continuous production: every bar that can be on the line at once and one
    waiting behind the entry (a pitch is a bar length plus the gap)."""
    pitch = bar_length + bar_gap
    return int(math.ceil((line_length + bar_length) / pitch)) + 1


def max_stops(shift_s: float, mean_interval_s: float) -> int:
    """Stops drawn per shift (static): the shift over the mean time between stops, three times over, plus two;
    a Poisson count above it has a probability below 1e-4 at the default line's figures."""
    return int(math.ceil(3.0 * shift_s / mean_interval_s)) + 2


@struct.dataclass
class Shift:
    """What a production episode keeps besides the twin: the stops drawn for it, and its running figures."""

    stop_gap: jnp.ndarray  # (n_stops + 1,) s of production before each stop (from the shift start, then each restart)
    stop_duration: jnp.ndarray  # (n_stops + 1,) s each stop lasts (the last entry never starts: gap inf)
    stop_index: jnp.ndarray  # int32, the stop that comes next (or is under way)
    in_stop: jnp.ndarray  # (n_slots, n_segments) bool: the piece was in the heater during a stop
    bar_number: jnp.ndarray  # (n_slots,) int32 serial number of the bar in each slot (0 = the front one at the start)
    next_bar: jnp.ndarray  # int32 serial number of the next bar to enter
    fixed_scale: jnp.ndarray  # (n_fixed,) this period's factor on the fixed zones' powers (the line's interlock,
    #                           set by the safety filter; 1 without it)
    counts: dict  # running figures of the shift (see ``ProductionEnv.COUNTS``)


class ProductionEnv(HeatingEnv):
    """The MDP core of continuous production over :class:`~jaxforge.twin.HeatingLine` (module docstring)."""

    COUNTS = ("pieces", "pieces_desired", "pieces_required", "pieces_stop", "pieces_stop_desired",
              "pieces_stop_required", "abs_error_sum", "stops_started", "tonnes")

    def __init__(self, config):
        if config.mode != "production":
            raise ValueError(f"ProductionEnv needs EnvConfig.mode 'production', got {config.mode!r}")
        super().__init__(config)
        plant = config.plant
        self.n_slots = production_slots(plant.line_length, plant.bar_length, plant.bar_gap)
        self.line = HeatingLine(dataclasses.replace(config.line, n_bars=self.n_slots, hold_repeat=True))
        self.n_stops = max_stops(plant.shift_duration, plant.stop_interval)
        self.n_grid = int(math.ceil(plant.line_length / GRID_SPACING))
        self.episode_metric_names = PRODUCTION_METRICS
        #: The safety filter (when on) protects the fixed zones too: a warm-hold stroke takes pieces that have
        #: passed zone 2 back under it, and at the restart zone 2's production power would take them over the
        #: limit (the controlled zones cannot help).  The line's interlock.
        self.interlocks_fixed_zones = True
        #: The bar tracker (:mod:`jaxforge.estimate.tracking`), carried in ``state.extras["tracker"]`` and updated
        #: with what the line reports of each period when the observation or the safety filter reads it.
        self.tracker = BarTracker(self.line)
        self.tracking = config.observation == "tracked" or config.safety_state == "tracked"

    def zone_powers(self, state: EnvState, params: EnvParams, controlled):
        """As :meth:`HeatingEnv.zone_powers`, the fixed zones times this period's interlock factor."""
        power = super().zone_powers(state, params, controlled)
        if state.production is None:
            return power
        scale = jnp.ones(self.config.plant.n_zones, power.dtype).at[np.asarray(self.config.fixed, int)].set(
            state.production.fixed_scale) if self.config.fixed else jnp.ones_like(power)
        return power * scale

    # ------------------------------------------------------------------------------------ params
    def default_params(self, scenario="train", **overrides) -> EnvParams:
        """As :meth:`HeatingEnv.default_params`, with the time limit one shift (``[production] shift_s``).  The
        reward weight ``move`` is accepted and unused (the production reward has no R_move)."""
        shift_steps = int(math.ceil(self.config.plant.shift_duration / self.config.plant.control_period))
        overrides.setdefault("max_steps", shift_steps)
        return super().default_params(scenario, **overrides)

    # ------------------------------------------------------------------------------------ spaces
    def observation_size(self) -> int:
        points = self.config.plant.n_pyrometers if self.config.observation == "pyrometer" else self.n_grid
        return 2 * points + 4

    def observation_space(self, params=None) -> Box:
        n = self.observation_size()
        points = (n - 4) // 2
        low = np.full(n, -OBS_CLIP, np.float32)
        high = np.full(n, OBS_CLIP, np.float32)
        low[points:], high[points:] = 0.0, 1.0
        return Box(low, high, (n,))

    def grid_positions(self, lp: LineParams):
        """(n_grid,) m: the points of the "full" observation, cell centres from the entry to the shear."""
        return (jnp.arange(self.n_grid) + 0.5) * (lp.line_length / self.n_grid)

    # ----------------------------------------------------------------------------------- tracker
    def tracker_params(self, params: EnvParams) -> TrackerParams:
        """The bar tracker's assumptions for ``params``: between readings the twin at the safety filter's hottest
        corner of ``params.safety_uncertainty`` around the controller's twin (efficiency, emissivity, air), at the
        four corners of the bar's diameter and specific heat, the pattern's cycle as a shift sets it; a new bar at the scenario's
        hottest stock (mean, half the gradient and the ripple at their largest); exact readings (the production
        env's pyrometers are ideal)."""
        from jaxforge.env.wrappers import worst_case_line

        # Around the controller's twin (the estimator's line: the line file's, whatever a shift draws for the
        # plant underneath), so that a shift's start and its steps assume the same.
        nominal = params.estimator.line
        lp = nominal.replace(hold_cycle=nominal.hold_duration)
        s, u = params.scenario, params.safety_uncertainty
        hottest = (s.bar_temperature[..., 1] + 0.5 * jnp.max(jnp.abs(s.profile_gradient), axis=-1)
                   + jnp.max(jnp.abs(s.profile_ripple), axis=-1))
        hot = worst_case_line(lp, nominal, u)
        # Over a period a piece's temperature change is (heat in - heat out) / (mass x specific heat): with the
        # diameter d and the specific heat c at the ends of their ranges the hottest outcome is at one of the four
        # corners (thin and low c while a coil heats, thick and high c while it cools, the mixed ones in between).
        d = jnp.stack([u.diameter_scale[..., 0], u.diameter_scale[..., 0], u.diameter_scale[..., 1],
                       u.diameter_scale[..., 1]])
        c = jnp.stack([u.cp_scale[..., 0], u.cp_scale[..., 1], u.cp_scale[..., 0], u.cp_scale[..., 1]])
        corners = jax.vmap(lambda d_k, c_k: hot.replace(diameter=nominal.diameter * d_k,
                                                        cp_scale=nominal.cp_scale * c_k))(d, c)
        return tracker_params(hot, corners, hottest, 0.0)

    @staticmethod
    def front_slot(ls, bar_number):
        """The slot of the front bar (the next to be cut: the lowest serial number with a piece still on the
        line): what the line reports as "the bar"."""
        done = jnp.all(ls.sheared, axis=1)
        return jnp.argmin(jnp.where(done, jnp.iinfo(bar_number.dtype).max, bar_number))

    def line_measurement(self, state: EnvState, zone_power) -> TrackedMeasurement:
        """What the line reports at the end of a period (the twin PLC publishes the same): the pyrometers, the
        zone powers ``zone_power`` (W) applied in it, the front bar (the next to be cut: serial number and tail),
        the line's mode and for how long it has been stopped or running."""
        ls, sh = state.line, state.production
        readings, present = self.measured_pyrometers(state)
        front = self.front_slot(ls, sh.bar_number)
        return TrackedMeasurement(pyrometer=readings.astype(jnp.float32), present=present,
                                  zone_power=jnp.asarray(zone_power, jnp.float32),
                                  front_tail=ls.tail[front].astype(jnp.float32), front_bar=sh.bar_number[front],
                                  mode=ls.mode.astype(jnp.int32), mode_time=ls.mode_time.astype(jnp.float32))

    def tracker_prior(self, params: EnvParams, tp: TrackerParams, m: TrackedMeasurement):
        """(n_slots, n_segments) C: the bars a tracker starts with on a running line, ``PRIOR_MARGIN`` above the
        recipe's trajectory (the target profile) in the heater and at the entry temperature before it; the
        readings then correct them."""
        centres = self._start_centres(tp, m)
        return jnp.where(centres > 0.0, self.target_at(centres, tp.line, params) + PRIOR_MARGIN, tp.entry_temperature)

    def _start_centres(self, tp: TrackerParams, m: TrackedMeasurement):
        """(n_slots, n_segments) m: the segment centres of the bars a tracker started on ``m`` holds."""
        return self.line.segment_centres(tp.line, self.tracker.tails(tp, self.tracker.start_serials(m), m))

    def start_tracker(self, params: EnvParams, m: TrackedMeasurement):
        """A tracker started on the line's first report ``m`` (the edge's first cycle): the pieces in the heater on
        the prior (:meth:`tracker_prior`), no bound until a reading has set them."""
        tp = self.tracker_params(params)
        return self.tracker.init(tp, m, self.tracker_prior(params, tp, m))

    def shift_start_bound(self, params: EnvParams, tp: TrackerParams, m: TrackedMeasurement):
        """(n_slots, n_segments) C: a bound of every piece at a shift's start, :meth:`reset`'s own heater (the
        target trajectory plus the stock's deviation fading along the line) with every bar at the hottest stock
        (``tp.entry_temperature``): that heater rises with the stock, so it lies above every shift the scenario
        draws."""
        return self._shift_heater(tp.line, params, self._start_centres(tp, m), tp.entry_temperature)

    def shift_tracker(self, params: EnvParams, m: TrackedMeasurement):
        """The tracker of a shift's start (:meth:`reset`): a shift is a stretch of production with the edge
        already running, so every piece starts bounded (:meth:`shift_start_bound`), as a tracker that has followed
        the bars since they entered holds them.  Where the edge itself starts (:meth:`start_tracker`) the pieces
        in the heater are at the filter's limit until a reading sets them: docs/production.md gives what that
        start costs."""
        tp = self.tracker_params(params)
        return self.tracker.init(tp, m, self.shift_start_bound(params, tp, m), bounded=True)

    # ------------------------------------------------------------------------------------- reset
    def _shift_heater(self, lp: LineParams, params: EnvParams, centres, stock):
        """(n_slots, n_segments) C: the heater a shift starts with, the segments at ``centres`` (m) of bars of
        ``stock`` (C): the target trajectory plus the stock's deviation from its entry value, fading to nothing at
        the shear; the stock itself before the entry.  Rises with ``stock``."""
        along = jnp.clip(centres / lp.line_length, 0.0, 1.0)
        start = self.target_at(0.0, lp, params)
        warm = self.target_at(centres, lp, params) + (stock - start) * (1.0 - along)
        return jnp.where(centres < 0.0, stock, warm)

    def _stock(self, key, scenario, n_bars: int):
        """(n_bars, n_segments) C: the stock profiles of ``n_bars`` new bars, each its own draw."""
        keys = jax.random.split(key, n_bars)
        return jax.vmap(lambda k: stock_profile(k, scenario, self.config.line.n_segments))(keys)

    def _stops(self, key, plant):
        k_gap, k_dur = jax.random.split(key)
        gap = -plant.stop_interval * jnp.log(jax.random.uniform(k_gap, (self.n_stops,), minval=1e-7, maxval=1.0))
        lo, hi = plant.stop_duration
        duration = jnp.exp(jax.random.uniform(k_dur, (self.n_stops,), minval=math.log(lo), maxval=math.log(hi)))
        inf = jnp.full((1,), jnp.inf)
        return jnp.concatenate([gap, inf]), jnp.concatenate([duration, jnp.full((1,), hi)])

    def reset(self, key, params: EnvParams):
        """A shift: the heater full of bars in production, the first stop drawn (module docstring)."""
        plant = self.config.plant
        k_draw, k_place, k_stops, k_bars = jax.random.split(key, 4)
        gap, duration = self._stops(k_stops, plant)
        lp = params.line
        lp = lp.replace(hold_cycle=lp.hold_duration, hold_start=gap[0].astype(lp.hold_start.dtype),
                        hold_duration=duration[0].astype(lp.hold_duration.dtype))
        n, pitch = self.n_slots, self.line.queue_pitch(lp)
        u = jax.random.uniform(k_place, ())
        tail = lp.line_length - pitch * (jnp.arange(n) + u)  # the front bar is partly past the shear
        stock = self._stock(k_bars, params.scenario, n)
        centres = self.line.segment_centres(lp, tail)
        temperature = self._shift_heater(lp, params, centres, stock)
        ls = self.line.initial_state(lp, temperature_c=temperature)
        gone = centres >= lp.line_length  # left before the shift: not judged
        ls = ls.replace(tail=tail, sheared=gone, peak_temperature=jnp.max(jnp.where(gone, -jnp.inf, temperature)),
                        initial_heat=self.line.heat_content(lp, ls.replace(tail=tail)))
        zeros = {k: jnp.asarray(0.0, jnp.float32) for k in self.COUNTS}
        shift = Shift(stop_gap=gap, stop_duration=duration, stop_index=jnp.asarray(0, jnp.int32),
                      in_stop=jnp.zeros(ls.sheared.shape, bool), bar_number=jnp.arange(n, dtype=jnp.int32),
                      next_bar=jnp.asarray(n, jnp.int32), counts=zeros,
                      fixed_scale=jnp.ones(len(self.config.fixed), jnp.float32))
        state = EnvState(line=ls, params=lp, upstream_scale=jnp.ones(len(self.config.fixed), jnp.float32),
                         step=jnp.asarray(0, jnp.int32), extras={}, production=shift)
        if self.tracking:
            m = self.line_measurement(state, jnp.zeros(self.config.plant.n_zones, jnp.float32))
            state = state.replace(extras={"tracker": self.shift_tracker(params, m)})
        return self.observation(state, params), state

    # ------------------------------------------------------------------------------ observation
    def _at_points(self, lp: LineParams, ls, positions):
        """The surface temperature at ``positions`` (m) on whichever bar is there, and whether one is."""
        temps = self.line.temperature(lp, ls)  # (n_slots, n_segments)
        i, on_bar = self.line.segment_at(lp, ls.tail[:, None], positions[None, :])  # (n_slots, n_points)
        live = on_bar & ~jnp.take_along_axis(ls.sheared, i, axis=1)
        t = jnp.take_along_axis(temps, i, axis=1)
        present = jnp.any(live, axis=0)
        value = jnp.sum(jnp.where(live, t, 0.0), axis=0) / jnp.maximum(jnp.sum(live, axis=0), 1)
        return jnp.where(present, value, lp.ambient_temperature), present

    def measured_pyrometers(self, state: EnvState):
        """What the pyrometers read (C; ambient where no bar is) and whether a bar is under each: the bar under
        each pyrometer, whichever it is."""
        return self._at_points(state.params, state.line, self.line.pyrometer_positions(state.params))

    def pyrometer_readings(self, lp, ls):
        return self._at_points(lp, ls, self.line.pyrometer_positions(lp))

    def observation(self, state: EnvState, params: EnvParams):
        lp, ls = state.params, state.line
        if self.config.observation == "tracked":
            return self.observation_from_tracker(params, state.extras["tracker"], ls.time, ls.mode != NORMAL,
                                                 ls.mode_time)
        if self.config.observation == "pyrometer":
            positions = self.line.pyrometer_positions(lp)
        else:
            positions = self.grid_positions(lp)
        temps, present = self._at_points(lp, ls, positions)
        return self._observe(params, lp, positions, temps, present, ls.time, ls.mode != NORMAL, ls.mode_time)

    def _observe(self, params: EnvParams, lp: LineParams, positions, temps, present, shift_time, stopped, mode_time):
        """The observation from the temperatures at ``positions`` and the line's state: ``shift_time`` s into the
        shift, ``stopped``, ``mode_time`` s into the stop (stopped) or since the restart (running)."""
        dev = jnp.clip((temps - self.target_at(positions, lp, params)) / OBS_TEMPERATURE_SCALE, -OBS_CLIP, OBS_CLIP)
        stopped = jnp.asarray(stopped, bool)
        horizon = params.max_steps.astype(jnp.float32) * lp.control_period
        longest = self.config.plant.stop_duration[1]
        extra = jnp.stack([
            jnp.clip(shift_time / horizon, 0.0, 1.0),
            stopped.astype(jnp.float32),
            jnp.where(stopped, jnp.clip(mode_time / longest, 0.0, 1.0), 0.0),
            jnp.where(stopped, 0.0, jnp.clip(mode_time / RESTART_SCALE, 0.0, 1.0)),
        ])
        return jnp.concatenate([jnp.where(present, dev, 0.0), present.astype(jnp.float32), extra]).astype(jnp.float32)

    def observation_from_measurements(self, params: EnvParams, lp: LineParams, temperature, present, tail, time,
                                      in_hold, hold_time):
        """The observation from what the line measures (the edge controller builds it from OPC-UA values; the
        same function as :meth:`observation`): ``temperature``/``present`` the pyrometer readings (C) and whether
        a bar is under each (a non-finite reading is no reading), ``time`` s into the shift (``ShiftTime``),
        ``in_hold`` the line is stopped, ``hold_time`` s in the line's state: into the stop (``HoldTime``) while
        stopped, since the restart (``RunTime``) while running.  ``tail`` is not used: several bars are in the
        heater.  Only for a ``"pyrometer"`` observation: the ``"full"`` one is the twin's grid along the line,
        which nothing on a real line measures."""
        if self.config.observation != "pyrometer":
            raise ValueError(f"a production observation {self.config.observation!r} is the twin's temperatures on a "
                             f"grid along the line: only 'pyrometer' is built from measurements")
        temperature = jnp.asarray(temperature, jnp.float32)
        present = jnp.asarray(present, bool) & jnp.isfinite(temperature)
        temps = jnp.where(present, temperature, lp.ambient_temperature)
        return self._observe(params, lp, self.line.pyrometer_positions(lp), temps, present,
                             jnp.asarray(time, jnp.float32), in_hold, jnp.asarray(hold_time, jnp.float32))

    def observation_from_tracker(self, params: EnvParams, tracker_state, time, stopped, mode_time):
        """The ``"tracked"`` observation: the bar tracker's temperatures (:mod:`jaxforge.estimate.tracking`, built
        from the pyrometers, the zone powers and the bar positions) on the grid of the ``"full"`` one, and the
        line's state (``time`` s into the shift, ``stopped``, ``mode_time`` s into the stop or since the restart).
        The env and the edge controller build it with this function from their own trackers."""
        tp = self.tracker_params(params)
        lp = params.line
        positions = self.grid_positions(lp)
        temps, present = self._at_points(tp.line, tracker_state.line, positions)
        return self._observe(params, lp, positions, temps, present, jnp.asarray(time, jnp.float32),
                             jnp.asarray(stopped, bool), jnp.asarray(mode_time, jnp.float32))

    # ------------------------------------------------------------------------ a line that runs on
    def without_stops(self, state: EnvState) -> EnvState:
        """The shift ``state`` with no stop ever (``serve-twin --stops off``)."""
        lp, sh = state.params, state.production
        return state.replace(params=lp.replace(hold_start=jnp.full_like(lp.hold_start, jnp.inf)),
                             production=sh.replace(stop_gap=jnp.full_like(sh.stop_gap, jnp.inf)))

    def continue_stops(self, key, state: EnvState) -> EnvState:
        """For a line that runs on past one shift (the twin PLC): while a stop is under way, the stops after it
        are drawn afresh from ``key`` (the same distributions as a shift's), so that the restart takes its next
        production time and stop length from them and the stops never run out (a shift draws ``n_stops``)."""
        sh = state.production
        gap, duration = self._stops(key, self.config.plant)
        renew = (state.line.mode != NORMAL) & (sh.stop_index > 0)
        return state.replace(production=sh.replace(
            stop_gap=jnp.where(renew, gap, sh.stop_gap).astype(sh.stop_gap.dtype),
            stop_duration=jnp.where(renew, duration, sh.stop_duration).astype(sh.stop_duration.dtype),
            stop_index=jnp.where(renew, 0, sh.stop_index).astype(sh.stop_index.dtype)))

    # -------------------------------------------------------------------------------------- step
    def in_heater(self, lp: LineParams, tail):
        """(n_slots, n_segments) True for the pieces between the first coil's start and the shear."""
        centres = self.line.segment_centres(lp, tail)
        return (centres >= lp.coil_start[0]) & (centres < lp.line_length)

    def reward(self, state_old: EnvState, state: EnvState, params: EnvParams):
        lp, ls, old = state.params, state.line, state_old.line
        w = params.reward
        temps = self.line.temperature(lp, ls)
        centres = self.line.segment_centres(lp, ls.tail)
        in_line = ~ls.sheared & (centres >= 0.0)
        weight = jnp.where(in_line, self.zone_weight_at(centres, lp, w.zone_weights), 0.0)
        err = jnp.abs(temps - self.target_at(centres, lp, params))
        mean_err = jnp.sum(weight * err) / jnp.maximum(jnp.sum(weight), 1e-6)
        r_even = jnp.where(jnp.sum(weight) > 0, jnp.clip(-jnp.log10(jnp.maximum(mean_err, 1e-6)), -2.0, 1.0), 0.0)
        cut = ls.sheared & ~old.sheared
        n_cut = jnp.sum(cut)
        exit_err = jnp.sum(jnp.where(cut, jnp.abs(ls.exit_temperature - params.target), 0.0)) / jnp.maximum(n_cut, 1)
        r_exit = jnp.where(n_cut > 0, jnp.clip(-jnp.log10(jnp.maximum(exit_err, 1e-6)), -2.0, 1.0), 0.0)
        overheated = jnp.max(jnp.where(~old.sheared, ls.max_temperature, -jnp.inf)) > self.spec.max_temperature
        r_heat = jnp.where(overheated, -w.heat_penalty, 0.0)
        total = w.even * r_even + w.heat * r_heat + w.exit * r_exit
        return total, {"r_even": r_even, "r_heat": r_heat, "r_move": jnp.asarray(0.0), "r_exit": r_exit,
                       "overheated": overheated}

    def objective_terms(self, state_old: EnvState, state: EnvState, params: EnvParams) -> dict:
        ls, old = state.line, state_old.line
        cut = ls.sheared & ~old.sheared
        t_exit = jnp.where(cut, ls.exit_temperature, params.target)
        limit = self.spec.max_temperature - 3.0
        excess = lambda t: jnp.sum(jax.nn.relu(t - limit) ** 2)  # noqa: E731
        return {"exit_sq_error": jnp.sum(jnp.where(cut, ((t_exit - params.target) / 5.0) ** 2, 0.0)),
                "pieces_cut": jnp.sum(cut).astype(jnp.float32),
                "overheat_sq": excess(jnp.where(old.sheared, -jnp.inf, ls.max_temperature))
                - excess(jnp.where(old.sheared, -jnp.inf, old.max_temperature))}

    def step(self, key, state: EnvState, action, params: EnvParams):
        """One control period of the shift: new bars into the slots that emptied, the twin's period, the stop
        bookkeeping (the next stop drawn at a restart), observation, reward and the shift's running figures."""
        lp, shift = state.params, state.production
        spec = self.spec
        # New bars where the last one left (their stock drawn from this period's key).
        emptied = jnp.all(state.line.sheared, axis=-1)
        stock = self._stock(jax.random.fold_in(key, 0xFEED), params.scenario, self.n_slots)
        fed_line = self.line.feed(lp, state.line, stock)
        serial = shift.next_bar + jnp.cumsum(emptied) - 1
        shift = shift.replace(bar_number=jnp.where(emptied, serial, shift.bar_number).astype(jnp.int32),
                              next_bar=shift.next_bar + jnp.sum(emptied).astype(jnp.int32),
                              in_stop=shift.in_stop & ~emptied[:, None])
        fed = state.replace(line=fed_line, production=shift)

        controlled, fault = self.action_to_power(action, params)
        zone_power = self.zone_powers(fed, params, controlled)
        ls, record = self.line.step(lp, fed_line, zone_power)
        # A piece in the heater while the line was stopped at any time of the period.
        stopped = (ls.mode != NORMAL) | (fed_line.mode != NORMAL) | (ls.hold_done & ~fed_line.hold_done)
        in_stop = shift.in_stop | (stopped & ~fed_line.sheared & (self.in_heater(lp, fed_line.tail)
                                                                  | self.in_heater(lp, ls.tail)))
        started = ls.hold_done & ~fed_line.hold_done
        # After a restart the next stop comes after its own production time (the stop index moves on).
        restarted = ls.hold_done & (ls.mode == NORMAL)
        k = jnp.minimum(shift.stop_index + restarted.astype(jnp.int32), self.n_stops)
        lp_next = lp.replace(
            hold_start=jnp.where(restarted, ls.time + shift.stop_gap[k], lp.hold_start).astype(lp.hold_start.dtype),
            hold_duration=jnp.where(restarted, shift.stop_duration[k], lp.hold_duration).astype(lp.hold_duration.dtype))
        ls = ls.replace(hold_done=ls.hold_done & ~restarted)

        cut = ls.sheared & ~fed_line.sheared
        exit_t = jnp.where(cut, ls.exit_temperature, jnp.nan)
        desired = cut & (exit_t >= spec.desired_low) & (exit_t <= spec.desired_high)
        required = cut & (exit_t >= spec.required_low) & (exit_t <= spec.required_high)
        c = shift.counts
        piece_mass = lp.mass_per_metre * self.line.segment_length(lp) / 1000.0  # t
        f = lambda x: jnp.sum(x).astype(jnp.float32)  # noqa: E731
        counts = dict(
            pieces=c["pieces"] + f(cut), pieces_desired=c["pieces_desired"] + f(desired),
            pieces_required=c["pieces_required"] + f(required), pieces_stop=c["pieces_stop"] + f(cut & in_stop),
            pieces_stop_desired=c["pieces_stop_desired"] + f(desired & in_stop),
            pieces_stop_required=c["pieces_stop_required"] + f(required & in_stop),
            abs_error_sum=c["abs_error_sum"] + jnp.sum(jnp.where(cut, jnp.abs(exit_t - spec.target), 0.0)),
            stops_started=c["stops_started"] + started.astype(jnp.float32),
            tonnes=c["tonnes"] + f(cut) * piece_mass)
        shift = shift.replace(in_stop=in_stop, counts=counts, stop_index=k,
                              fixed_scale=jnp.ones_like(shift.fixed_scale))
        stepped = state.replace(line=ls, params=lp_next, step=state.step + 1, production=shift)
        if self.tracking:  # what the line reports of the period: the tracker's update
            tracker = self.tracker.update(self.tracker_params(params), state.extras["tracker"],
                                          self.line_measurement(stepped, zone_power))
            stepped = stepped.replace(extras=dict(stepped.extras, tracker=tracker))

        reward, parts = self.reward(fed, stepped, params)
        obs = self.observation(stepped, params)
        info = dict(parts)
        info.update(self.objective_terms(fed, stepped, params))
        info.update(
            zone_power=zone_power, power_fault=fault,
            pieces=counts["pieces"], pieces_desired=counts["pieces_desired"],
            pieces_required=counts["pieces_required"], pieces_stop=counts["pieces_stop"],
            pieces_stop_desired=counts["pieces_stop_desired"], pieces_stop_required=counts["pieces_stop_required"],
            abs_error_sum=counts["abs_error_sum"], stops_started=counts["stops_started"],
            tonnes=counts["tonnes"], pieces_cut_now=f(cut), exit_temperature=exit_t, exit_in_stop=cut & in_stop,
            bar_number=shift.bar_number,
            episode_overheated=ls.peak_temperature > spec.max_temperature,
            peak_temperature=ls.peak_temperature,
            energy_j=ls.energy.electrical,
            energy_kwh_per_tonne=ls.energy.electrical / 3.6e6 / jnp.maximum(counts["tonnes"], 1e-6),
            stopped=ls.mode != NORMAL,
        )
        return obs, stepped, reward, jnp.asarray(False), jnp.asarray(False), info

    def episode_metrics(self, info) -> dict:
        """The shift's figures so far: fractions of its pieces in the windows (all, in a stop, never in one),
        whether an element went above the limit, and the stops that began."""
        pieces = jnp.maximum(info["pieces"], 1.0)
        stop = jnp.maximum(info["pieces_stop"], 1.0)
        no_stop = jnp.maximum(info["pieces"] - info["pieces_stop"], 1.0)
        return {"desired": info["pieces_desired"] / pieces, "required": info["pieces_required"] / pieces,
                "overheated": info["episode_overheated"].astype(jnp.float32),
                "desired_stop": jnp.where(info["pieces_stop"] > 0, info["pieces_stop_desired"] / stop, jnp.nan),
                "desired_no_stop": (info["pieces_desired"] - info["pieces_stop_desired"]) / no_stop,
                "stops": info["stops_started"]}
