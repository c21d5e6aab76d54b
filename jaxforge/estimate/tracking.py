"""Every bar in the heater from what the line measures: the bar tracker of continuous production.

In continuous production several bars are in the heater at once, and a warm-hold stroke parks pieces under
coils between the pyrometers, where nothing measures them.  The predictive safety filter needs a temperature
for every one of those pieces; the ensemble filter (:mod:`jaxforge.estimate.enkf`) follows one bar.  The tracker
follows them all with one twin, and is built to be an **upper bound** of the true temperatures, because what
reads it is the filter, whose guarantee needs one:

* **Between readings the twin runs at the corners of the physics ranges** with the measured zone powers, and
  each piece takes the hottest of them: the filter's own corner (``TrackerParams.line``,
  :func:`jaxforge.env.wrappers.worst_case_line`: thinnest bar, lowest specific heat, highest efficiency, lowest
  emissivity, warmest air), which is hottest while a coil heats the piece, and the four corners of the bar's
  diameter and specific heat (``corners``: the thickest bar with the highest specific heat is hottest while it
  cools between coils, the mixed ones in between); the movement is
  the line's own, replayed once the line has said what the period held (a stop or a restart inside it began
  ``control_period - mode_time`` s in).  So a piece the pyrometers have not seen for a while is
  over-estimated rather than under-estimated.
* **A reading sets its piece** to the reading plus ``reading_margin`` (K: the pyrometer's error bound; 0 for the
  twin's ideal pyrometers).  After each coil of the default line there is one (0.55 m apart in zones 3-5), so
  every piece is re-measured within a few periods in production and on every stroke in a stop.
* **A bar enters** at ``entry_temperature`` (the stock yard's hottest, for a bound) and is measured after its
  first coil; its pieces are bounds from the entry on (``TrackerState.bounded``), read or not.  Only a tracker
  started on a running line holds pieces that are no bound (its prior for the bars already in the heater): the
  filter takes those at its limit until a reading sets them.
* **Where the bars are** is measured: the line reports the front bar (the next to be cut: its serial number and
  tail), and bars run end to end a pitch apart (bar length + gap), so bar ``s`` has its tail at
  ``front_tail - (s - front_bar) * pitch``.  The tracker's own movement is only its guess within a period; every
  update puts the bars where the line says.  A piece is cut (leaves the tracker) once the replayed movement has
  taken it past the shear, as the line cut it: a stroke that begins inside a period takes the pieces near the
  shear back under the last coils, and those not cut must stay tracked.

1-D twin only (``LineConfig.n_radial = 1``): a surface reading gives a ring model's surface, not the core or
the rings under it, which a bound needs.

Pure, jittable functions of (tracker state, measurement): the env's safety filter carries one per episode in
the evaluation (``EnvConfig.safety_state = "tracked"``), the edge controller steps one per cycle.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.physics import enthalpy
from jaxforge.twin import NORMAL, STOPPED, WARM_HOLD, HeatingLine, LineParams, LineState

#: s: the hold length the tracker's movement assumes (nobody knows when a stop ends; the line says when it has).
UNKNOWN_HOLD_S = 1.0e9


@struct.dataclass
class TrackerParams:
    """What the tracker assumes (a pytree)."""

    line: LineParams  # the filter's corner of the physics ranges (thinnest bar, lowest specific heat, highest
    #                   efficiency, lowest emissivity, warmest air): the enthalpies are under its specific heat
    corners: LineParams  # (n_corners,) leading axis: the corners every period is stepped at, each piece taking the
    #                      hottest (the bar's diameter and specific heat at both ends of their ranges)
    entry_temperature: jnp.ndarray  # C, a bar entering the line (the hottest stock, for a bound)
    reading_margin: jnp.ndarray  # K added to a reading where it sets its piece (the pyrometers' error bound)


def tracker_params(line: LineParams, corners: LineParams, entry_temperature, reading_margin=0.0) -> TrackerParams:
    """:class:`TrackerParams`, validated (errors name the field and its range); the lines' holds are made
    unannounced (they start and end when the line says).  ``corners``: LineParams with a leading axis."""
    for name, value, lo, hi in (("entry_temperature", entry_temperature, -50.0, 1200.0),
                                ("reading_margin", reading_margin, 0.0, 100.0)):
        if isinstance(value, jax.core.Tracer):
            continue  # inside a compiled program (the env's step): the values were checked where they were built
        v = np.asarray(value, np.float64)
        if not (np.all(np.isfinite(v)) and np.all(v >= lo) and np.all(v <= hi)):
            raise ValueError(f"TrackerParams.{name} must be in [{lo:g}, {hi:g}], got {value!r}")
    unannounced = lambda lp: lp.replace(hold_start=jnp.full_like(lp.hold_start, jnp.inf),  # noqa: E731
                                        hold_duration=jnp.full_like(lp.hold_duration, UNKNOWN_HOLD_S))
    return TrackerParams(line=unannounced(line), corners=unannounced(corners),
                         entry_temperature=jnp.asarray(entry_temperature, jnp.float32),
                         reading_margin=jnp.asarray(reading_margin, jnp.float32))


@struct.dataclass
class TrackerState:
    line: LineState  # every bar slot (the twin's production slots), at the line's positions and mode
    serial: jnp.ndarray  # (n_slots,) int32, the serial number of the bar in each slot (the line's numbering)
    next_serial: jnp.ndarray  # int32, the serial number of the next bar to enter
    bounded: jnp.ndarray  # (n_slots, n_segments) bool: the piece's temperature is a bound: its bar entered the line
    #                      under this tracker (at the hottest stock, stepped at the corners since), or a reading
    #                      has set it.  Not yet for the pieces a tracker started with in the heater (a prior such as
    #                      the recipe's trajectory is no bound): the filter takes those to be at the limit.
    still: jnp.ndarray  # bool: the line reported "stopped" (held without the warm-hold strokes)
    updates: jnp.ndarray  # int32


class TrackedMeasurement(NamedTuple):
    """One control period as the line reports it at its end."""

    pyrometer: jnp.ndarray  # (n_pyrometers,) C (a non-finite reading is no reading)
    present: jnp.ndarray  # (n_pyrometers,) bool, a bar is under the pyrometer
    zone_power: jnp.ndarray  # (n_zones,) W applied during the period (NaN: unknown, taken as the zone's maximum)
    front_tail: jnp.ndarray  # m, the front bar's tail now
    front_bar: jnp.ndarray  # int32, the front bar's serial number
    mode: jnp.ndarray  # int32, the line's mode now: NORMAL, WARM_HOLD (stopped, the strokes) or STOPPED (without)
    mode_time: jnp.ndarray  # s into the stop (stopped) or since the restart (running)


def tracked_measurement(pyrometer, present, zone_power, front_tail, front_bar, mode, mode_time):
    """A :class:`TrackedMeasurement` from host values, as numpy arrays of the dtypes the compiled update expects
    (a jitted call takes numpy arguments over in one transfer; seven ``jnp.asarray`` calls cost the edge's cycle
    0.46 ms, more than half the tracker's update, bench/NOTES.md)."""
    return TrackedMeasurement(np.asarray(pyrometer, np.float32), np.asarray(present, bool),
                              np.asarray(zone_power, np.float32), np.asarray(front_tail, np.float32),
                              np.asarray(front_bar, np.int32), np.asarray(mode, np.int32),
                              np.asarray(mode_time, np.float32))


class BarTracker:
    """The tracker over a production twin ``line`` (its ``n_bars`` slots; module docstring)."""

    def __init__(self, line: HeatingLine):
        if line.config.n_radial != 1:
            raise ValueError(f"BarTracker: LineConfig.n_radial must be 1 (a surface reading bounds a lumped "
                             f"segment, not the rings under it), got {line.config.n_radial}")
        if line.config.n_bars < 2:
            raise ValueError(f"BarTracker follows bars end to end: LineConfig.n_bars must be >= 2 (the production "
                             f"slots), got {line.config.n_bars}")
        self.line = line

    def tails(self, params: TrackerParams, serial, m: TrackedMeasurement):
        """(len(serial),) m: where the bars ``serial`` have their tails when the front bar is where ``m`` says
        (bars end to end, a pitch apart)."""
        pitch = self.line.queue_pitch(params.line)
        return (m.front_tail - (serial - m.front_bar).astype(jnp.float32) * pitch).astype(jnp.float32)

    def start_serials(self, m: TrackedMeasurement):
        """(n_slots,) the bars a tracker started on ``m`` holds: the front bar and those behind it, in slot order."""
        return m.front_bar + jnp.arange(self.line.config.n_bars, dtype=jnp.int32)

    def _mode(self, ls: LineState, m: TrackedMeasurement) -> LineState:
        """The line's mode as reported, "stopped" held as a warm hold (its strokes are taken out by ``still``)."""
        stopped = jnp.asarray(m.mode) != NORMAL
        return ls.replace(mode=jnp.where(stopped, WARM_HOLD, NORMAL).astype(ls.mode.dtype),
                          mode_time=jnp.asarray(m.mode_time, ls.mode_time.dtype), hold_done=stopped)

    def init(self, params: TrackerParams, m: TrackedMeasurement, temperature_c, bounded=False) -> TrackerState:
        """A tracker started on a running line: the front bar and the ones behind it where ``m`` says, at
        ``temperature_c`` ((n_slots, n_segments) C, slot k the bar ``front_bar + k``: a prior such as the
        recipe's trajectory), then corrected by ``m``'s readings.  Pieces already past the shear are cut; pieces
        not yet in the heater are at ``entry_temperature`` (as every bar that enters later), and those in it are
        no bound (``TrackerState.bounded``) until a reading has set them, unless ``bounded`` says that
        ``temperature_c`` is one (True, or per piece: a simulated shift whose start is known to lie below it)."""
        n = self.line.config.n_bars
        lp = params.line
        serial = self.start_serials(m)
        tail = self.tails(params, serial, m)
        centres = self.line.segment_centres(lp, tail)
        before = centres < 0.0  # not yet in the heater: a bar entering, at the hottest stock
        temperature_c = jnp.where(before, params.entry_temperature, jnp.asarray(temperature_c, jnp.float32))
        ls = self.line.initial_state(lp, temperature_c=temperature_c)
        ls = self._mode(ls.replace(tail=tail, sheared=centres >= lp.line_length), m)
        state = TrackerState(line=ls, serial=serial, next_serial=m.front_bar + n,
                             bounded=before | jnp.asarray(bounded, bool), still=jnp.asarray(m.mode) == STOPPED,
                             updates=jnp.asarray(0, jnp.int32))
        return self._correct(params, state, m)

    def update(self, params: TrackerParams, state: TrackerState, m: TrackedMeasurement) -> TrackerState:
        """One control period: new bars into the slots that emptied, the period replayed at the measured zone
        powers at every corner, the bars put where the line says, the readings' pieces set."""
        lp = params.line
        ls = state.line
        emptied = jnp.all(ls.sheared, axis=-1)
        ls = self.line.feed(lp, ls, params.entry_temperature)
        serial = jnp.where(emptied, state.next_serial + jnp.cumsum(emptied) - 1, state.serial).astype(jnp.int32)
        next_serial = state.next_serial + jnp.sum(emptied).astype(jnp.int32)
        bounded = state.bounded | emptied[:, None]  # a new bar: at the hottest stock, a bound
        power = jnp.where(jnp.isfinite(m.zone_power), m.zone_power, lp.zone_max_power)  # unknown: the most
        tail = self.tails(params, serial, m)  # where the line says the bars are now
        # The period replayed as it went, now that the line has said: a stop that began inside it began
        # ``control_period - mode_time`` s in (the time into the stop now), taken at the sub-step boundary at or
        # before (the twin's movement switches there; on a real line the stop is then early, so the replay cuts no
        # piece the shear did not); a restart likewise.  Then the twin's own movement manager (line speed, the
        # strokes from the time into the stop; none while "stopped") is the line's.  Time runs from 0 in every
        # replay (float32 stays exact however long the line runs).
        dt = lp.control_period / self.line.config.n_substeps
        was_stopped = ls.mode != NORMAL
        now_stopped = jnp.asarray(m.mode) != NORMAL
        into = jnp.clip(lp.control_period - m.mode_time, 0.0, lp.control_period)
        started, ended = ~was_stopped & now_stopped, was_stopped & ~now_stopped
        still = jnp.where(now_stopped, jnp.asarray(m.mode) == STOPPED, state.still)
        start = ls.replace(time=jnp.zeros_like(ls.time))
        start_t = self.line.temperature(lp, ls)

        def period(lp_c):
            lp_c = lp_c.replace(
                hold_start=jnp.where(started, jnp.floor(into / dt + 1e-6) * dt, lp_c.hold_start).astype(
                    lp_c.hold_start.dtype),
                hold_duration=jnp.where(ended, ls.mode_time + into, lp_c.hold_duration).astype(lp_c.hold_duration.dtype),
                hold_speed=jnp.where(still, 0.0, lp_c.hold_speed).astype(lp_c.hold_speed.dtype))
            end = self.line.step(lp_c, start.replace(enthalpy=enthalpy(start_t, lp_c.cp_scale)), power)[0]
            return end.sheared, self.line.temperature(lp_c, end)

        cut_in_period, temps = jax.vmap(period)(params.corners)
        hottest = jnp.max(temps, axis=0)
        cut = ls.sheared | cut_in_period[0] | (self.line.segment_centres(lp, tail) >= lp.line_length)
        stepped = self._mode(ls.replace(enthalpy=jnp.where(ls.sheared, ls.enthalpy, enthalpy(hottest, lp.cp_scale)),
                                        tail=tail, sheared=cut, time=ls.time + lp.control_period), m)
        state = TrackerState(line=stepped, serial=serial, next_serial=next_serial, bounded=bounded,
                             still=jnp.asarray(m.mode) == STOPPED, updates=state.updates + 1)
        return self._correct(params, state, m)

    def _correct(self, params: TrackerParams, state: TrackerState, m: TrackedMeasurement) -> TrackerState:
        """Each usable reading sets the piece under its pyrometer (on whichever bar is there; the hottest where
        two pyrometers read one piece)."""
        lp, ls = params.line, state.line
        n_seg = self.line.config.n_segments
        reading = jnp.asarray(m.pyrometer, jnp.float32)
        usable = jnp.asarray(m.present, bool) & jnp.isfinite(reading)
        idx, on_bar = self.line.segment_at(lp, ls.tail[:, None], self.line.pyrometer_positions(lp)[None, :])
        live = on_bar & ~jnp.take_along_axis(ls.sheared, idx, axis=1) & usable[None, :]  # (n_slots, n_pyro)
        hit = (jnp.arange(n_seg)[None, None, :] == idx[:, :, None]) & live[:, :, None]  # (n_slots, n_pyro, n_seg)
        measured = jnp.any(hit, axis=1)
        value = jnp.max(jnp.where(hit, reading[None, :, None], -jnp.inf), axis=1)
        h = jnp.where(measured, enthalpy(value + params.reading_margin, lp.cp_scale), ls.enthalpy)
        return state.replace(line=ls.replace(enthalpy=h), bounded=state.bounded | measured)

    # -------------------------------------------------------------------------------- output
    def temperature(self, params: TrackerParams, state: TrackerState):
        """(n_slots, n_segments) C, every tracked piece (the bound)."""
        return self.line.temperature(params.line, state.line)

    def on_line(self, state: TrackerState):
        """(n_slots, n_segments) True for the pieces not yet cut."""
        return ~state.line.sheared
