"""The digital twin of the heating line: state, the pure scan step, and whole-schedule simulation.

``HeatingLine(config)`` is stateless (like a gymnax environment): it holds only the static
:class:`LineConfig`.  Everything that changes lives in :class:`LineState`; every physical value in
:class:`LineParams`.  ``step`` and ``simulate`` are pure and work unchanged under ``jit`` and ``vmap``.

Model (paper 3.3-3.4, with the fixes of docs/physics.md): a 1-D bar of equal segments with uniform
temperature and no conduction between them.  Coil power reaches a segment by overlap; the coil-bar
efficiency switches at the Curie point of the segment; free convection and grey radiation cool every
segment, with a reduced effective emissivity inside the refractory-lined coils.  The enthalpy is
stepped, and ``T(h)`` read back from the EN 1993-1-2 table.

This module must not know about rewards, observations or agents (that is the env layer).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.physics import (
    above_curie_weight,
    advance_across_curie,
    coil_amounts_per_segment,
    convective_loss,
    enthalpy,
    materialise,
    radiative_loss,
    temperature,
)
from jaxforge.physics.material import temperature_and_heat_capacity
from jaxforge.physics.radial import (
    electrical_resistivity,
    induce_and_conduct,
    relative_permeability,
    ring_area_fractions,
    ring_geometry,
    ring_max,
    ring_power_fractions,
    ring_sum,
    skin_depth,
    thermal_conductivity_en1993,
)
from jaxforge.twin.config import LineConfig, LineParams, default_params, validate_params

#: Movement modes of the movement manager.
NORMAL, WARM_HOLD, STOPPED = 0, 1, 2
MODE_NAMES = {NORMAL: "normal", WARM_HOLD: "warm hold", STOPPED: "stopped"}


@struct.dataclass
class EnergyAccount:
    """Energy (J) integrated since the initial state, over the bar segments still in the line."""

    electrical: jnp.ndarray  # coil power falling on the bar's footprint (what the converters deliver to it)
    absorbed: jnp.ndarray  # k * electrical: heat induced in the bar
    convection: jnp.ndarray  # lost by free convection
    radiation: jnp.ndarray  # lost by radiation


@struct.dataclass
class LineState:
    """Everything that changes along an episode.  Shapes: (n_bars,) and (n_bars, n_segments)."""

    time: jnp.ndarray  # s since the start
    mode: jnp.ndarray  # int32: NORMAL, WARM_HOLD or STOPPED
    mode_time: jnp.ndarray  # s in the current mode
    hold_done: jnp.ndarray  # bool: the automatic warm hold (params.hold_start) has happened
    tail: jnp.ndarray  # (n_bars,) m, position of each bar's tail (rear end); head = tail + bar_length
    enthalpy: jnp.ndarray  # (n_bars, n_segments) J/kg relative to 0 C; with rings (n_radial, n_bars, n_segments), core
    #                         first (ring axis first: each ring a contiguous slab, docs/physics.md)
    max_temperature: jnp.ndarray  # (n_bars, n_segments) C, highest temperature each segment (its hottest ring) reached
    exit_temperature: jnp.ndarray  # (n_bars, n_segments) C, surface temperature at the shear (valid where sheared)
    exit_core: jnp.ndarray  # (n_bars, n_segments) C, core (axis) temperature at the shear; = exit_temperature in 1-D
    exit_mean: jnp.ndarray  # (n_bars, n_segments) C, temperature of the piece's mean enthalpy (what it equalises
    #                          to) at the shear; = exit_temperature in 1-D
    sheared: jnp.ndarray  # (n_bars, n_segments) bool: the piece has passed the shear and left the line
    peak_temperature: jnp.ndarray  # C, highest temperature of any element so far
    peak_position: jnp.ndarray  # m, where that peak occurred
    initial_heat: jnp.ndarray  # J, enthalpy content of all segments at the initial state
    energy: EnergyAccount
    power_faults: jnp.ndarray  # int32, number of zone-power requests that were NaN or out of range


class StepRecord(NamedTuple):
    """What one control step reports (the rows of the history returned by ``simulate``)."""

    time: jnp.ndarray  # s, at the end of the step
    mode: jnp.ndarray  # mode at the end of the step
    tail: jnp.ndarray  # (n_bars,) m
    temperature: jnp.ndarray  # (n_bars, n_segments) C
    zone_power: jnp.ndarray  # (n_zones,) W actually applied (after clipping)
    power_fault: jnp.ndarray  # (n_zones,) bool, the request was NaN or outside [0, zone_max_power]


class Movement(NamedTuple):
    """What the movement manager decides for one sub-step (before the heat balance)."""

    mode: jnp.ndarray  # mode during the sub-step
    mode_time: jnp.ndarray  # s in that mode at the start of the sub-step
    hold_done: jnp.ndarray  # the automatic warm hold has started (now or before)
    tail: jnp.ndarray  # (n_bars,) m, bar tails at the start of the sub-step
    move: jnp.ndarray  # m, displacement over the sub-step (every bar moves with the line)


def sanitize_zone_powers(zone_powers, zone_max_power):
    """Documented handling of zone-power requests: NaN -> 0, then clipped to [0, zone_max_power].

    Returns ``(applied, fault)``; ``fault`` marks every request that was NaN or out of range, so
    callers can report it.  Bad requests never reach the temperatures.
    """
    zone_powers = jnp.asarray(zone_powers, dtype=zone_max_power.dtype)
    nan = jnp.isnan(zone_powers)
    fault = nan | (zone_powers < 0) | (zone_powers > zone_max_power)
    applied = jnp.clip(jnp.where(nan, 0.0, zone_powers), 0.0, zone_max_power)
    return applied, fault


def warm_hold_travel(params: LineParams, mode_time, repeat: bool = False):
    """Displacement (m) of the bar after ``mode_time`` s of warm holding (exact, piecewise linear).

    Strokes alternate direction, the first one backwards (into the coils, away from the shear).
    After the last stroke the bar stands still; with ``repeat`` (static: ``LineConfig.hold_repeat``) the
    pattern starts again every ``params.hold_cycle`` s, so that a hold of any length runs it (a stop longer
    than one pattern, in production), each cycle moving the bars by the pattern's net travel (0 for the
    paper's pattern).
    """
    turns = params.hold_turns
    ends = jnp.cumsum(turns)
    starts = ends - turns
    direction = jnp.where(jnp.arange(turns.shape[-1]) % 2 == 0, -1.0, 1.0)
    if not repeat:
        moved = jnp.clip(mode_time - starts, 0.0, turns)
        return params.hold_speed * jnp.sum(direction * moved)
    cycles = jnp.floor(mode_time / params.hold_cycle)
    moved = jnp.clip(mode_time - cycles * params.hold_cycle - starts, 0.0, turns)
    return params.hold_speed * (cycles * jnp.sum(direction * turns) + jnp.sum(direction * moved))


class HeatingLine:
    """The twin of the induction heating line for a given static configuration."""

    def __init__(self, config: LineConfig = LineConfig()):
        self.config = config
        self._coil_zone = config.coil_zone  # numpy: static, never traced

    # ----------------------------------------------------------------------------------------- setup
    def default_params(self, **overrides) -> LineParams:
        return default_params(self.config, **overrides)

    def validate(self, params: LineParams) -> None:
        validate_params(params, self.config)

    def segment_length(self, params: LineParams):
        return params.bar_length / self.config.n_segments

    def segment_centres(self, params: LineParams, tail):
        """(n_bars, n_segments) positions of the segment centres for bar tails ``tail`` (n_bars,)."""
        dx = self.segment_length(params)
        offsets = (jnp.arange(self.config.n_segments) + 0.5) * dx
        return tail[..., :, None] + offsets

    def pyrometer_positions(self, params: LineParams):
        """(n_pyrometers,) m: where the line's pyrometers look at the bar (the line file's ``[pyrometers]``)."""
        return params.pyrometer_position

    def pyrometer_view(self, params: LineParams, tail, temperature, sheared):
        """What each pyrometer looks at on one bar (tail ``tail`` m, segment ``temperature`` C and
        ``sheared`` flags, shapes (n_segments,)): the true surface temperature under it (ambient where no
        bar is), whether a bar is under it, and the segment index it sees (clipped into the bar)."""
        i, on_bar = self.segment_at(params, tail, params.pyrometer_position)
        present = on_bar & ~sheared[i]
        return jnp.where(present, temperature[i], params.ambient_temperature), present, i

    def segment_at(self, params: LineParams, tail, position):
        """The segment of a bar with its tail at ``tail`` that lies at ``position`` (m; clipped into the bar),
        and whether the position is on the bar at all."""
        n = self.config.n_segments
        i = jnp.floor((position - tail) / self.segment_length(params)).astype(jnp.int32)
        return jnp.clip(i, 0, n - 1), (i >= 0) & (i < n)

    def initial_state(self, params: LineParams, temperature_c=None, head_position=0.0,
                      ring_temperature_c=None) -> LineState:
        """Bars at rest at ``temperature_c`` (scalar, or (n_bars, n_segments)), C; ambient by default.  Every
        ring of a segment starts at its temperature; or, with ``ring_temperature_c`` instead ((n_bars,
        n_segments, n_radial) C, core first, the layout of :meth:`ring_temperature`: an estimate of the rings),
        each ring at its own.

        The first bar's head is at ``head_position`` (0 = at the line entry); the following bars queue
        behind it, ``params.bar_gap`` apart (continuous production).
        """
        cfg = self.config
        dtype = params.bar_length.dtype
        shape = (cfg.n_bars, cfg.n_segments)
        if ring_temperature_c is not None:
            if temperature_c is not None:
                raise ValueError("initial_state takes temperature_c or ring_temperature_c, not both")
            rings = jnp.asarray(ring_temperature_c, dtype)
            if rings.ndim < 1 or rings.shape[-1] != cfg.n_radial:
                raise ValueError(f"ring_temperature_c must end in the ring axis of LineConfig.n_radial = "
                                 f"{cfg.n_radial}, got shape {rings.shape}")
            rings = jnp.moveaxis(jnp.broadcast_to(rings, shape + (cfg.n_radial,)), -1, 0)  # ring axis first
            t0 = jnp.max(rings, axis=0)  # each element's running maximum starts at its hottest ring
        else:
            if temperature_c is None:
                temperature_c = params.ambient_temperature
            t0 = jnp.broadcast_to(jnp.asarray(temperature_c, dtype), shape)
            rings = None  # every ring of a segment at its temperature: one look-up per segment, below
        pitch = params.bar_length + params.bar_gap
        tail = head_position - params.bar_length - pitch * jnp.arange(cfg.n_bars, dtype=dtype)
        segment_mass = params.mass_per_metre * self.segment_length(params)
        if cfg.n_radial == 1:
            h0 = enthalpy(t0, params.cp_scale)  # the one ring's temperature (its own maximum)
            initial_heat = jnp.sum(h0) * segment_mass
        else:
            h0 = (jnp.broadcast_to(enthalpy(t0, params.cp_scale), (cfg.n_radial,) + shape) if rings is None
                  else enthalpy(rings, params.cp_scale))
            initial_heat = jnp.sum(h0 * self._ring_area_fraction(dtype)) * segment_mass
        zero = jnp.zeros((), dtype)
        return LineState(
            time=zero,
            mode=jnp.asarray(NORMAL, jnp.int32),
            mode_time=zero,
            hold_done=jnp.asarray(False),
            tail=tail,
            enthalpy=h0,
            max_temperature=t0,
            exit_temperature=jnp.full_like(t0, jnp.nan),
            exit_core=jnp.full_like(t0, jnp.nan),
            exit_mean=jnp.full_like(t0, jnp.nan),
            sheared=jnp.zeros(t0.shape, bool),
            peak_temperature=jnp.max(t0),
            peak_position=zero + head_position,
            initial_heat=initial_heat,
            energy=EnergyAccount(zero, zero, zero, zero),
            power_faults=jnp.asarray(0, jnp.int32),
        )

    def queue_pitch(self, params: LineParams):
        """m from one bar's tail to the next one's: a bar length and the gap (``[bar] gap_m``)."""
        return params.bar_length + params.bar_gap

    def feed(self, params: LineParams, state: LineState, temperature_c) -> LineState:
        """Continuous production: every bar slot whose bar has left the line (all its pieces sheared) takes a
        new bar at ``temperature_c`` ((n_bars, n_segments) C, read where a slot is refilled), queued a pitch
        (bar length + gap) behind the last bar on the line, in slot order.  The heat of the bar that left is
        exchanged for the new one's in ``initial_heat``, so the energy balance still closes; exit records and
        running maxima of a refilled slot start afresh.  Needs at least one bar slot still on the line (the
        queue's end); with ``n_bars`` slots covering the line and one bar waiting, there always is one."""
        cfg = self.config
        dtype = state.tail.dtype
        done = jnp.all(state.sheared, axis=-1)  # (n_bars,)
        last = jnp.min(jnp.where(done, jnp.inf, state.tail))
        rank = jnp.cumsum(done) - 1  # 0 for the first refilled slot
        tail = jnp.where(done, last - self.queue_pitch(params) * (rank + 1).astype(dtype), state.tail)
        t0 = jnp.broadcast_to(jnp.asarray(temperature_c, dtype), (cfg.n_bars, cfg.n_segments))
        segment_mass = params.mass_per_metre * self.segment_length(params)
        if cfg.n_radial == 1:
            h_new = enthalpy(t0, params.cp_scale)
            per_bar = lambda h: jnp.sum(h, axis=-1)  # noqa: E731
            refill = done[:, None]
        else:
            h_new = jnp.broadcast_to(enthalpy(t0, params.cp_scale), (cfg.n_radial,) + t0.shape)
            per_bar = lambda h: jnp.sum(h * self._ring_area_fraction(dtype), axis=(0, 2))  # noqa: E731
            refill = done[None, :, None]
        h = jnp.where(refill, h_new, state.enthalpy)
        exchanged = jnp.sum(jnp.where(done, per_bar(h_new) - per_bar(state.enthalpy), 0.0)) * segment_mass
        nan = jnp.full_like(t0, jnp.nan)
        return state.replace(
            tail=tail, enthalpy=h,
            max_temperature=jnp.where(done[:, None], t0, state.max_temperature),
            exit_temperature=jnp.where(done[:, None], nan, state.exit_temperature),
            exit_core=jnp.where(done[:, None], nan, state.exit_core),
            exit_mean=jnp.where(done[:, None], nan, state.exit_mean),
            sheared=state.sheared & ~done[:, None],
            initial_heat=state.initial_heat + exchanged,
        )

    # ------------------------------------------------------------------------------------- dynamics
    def temperature(self, params: LineParams, state: LineState):
        """(n_bars, n_segments) segment temperatures, C: the surface (outer ring) with ``n_radial > 1``, what
        the pyrometers see."""
        if self.config.n_radial == 1:
            return temperature(state.enthalpy, params.cp_scale)
        return temperature(state.enthalpy[-1], params.cp_scale)

    def ring_temperature(self, params: LineParams, state: LineState):
        """(n_bars, n_segments, n_radial) C, every ring of every segment, core first (one ring in 1-D)."""
        if self.config.n_radial == 1:
            return temperature(state.enthalpy, params.cp_scale)[..., None]
        return jnp.moveaxis(temperature(state.enthalpy, params.cp_scale), 0, -1)

    def core_temperature(self, params: LineParams, state: LineState):
        """(n_bars, n_segments) C on the bar's axis (the segment temperature in 1-D)."""
        if self.config.n_radial == 1:
            return temperature(state.enthalpy, params.cp_scale)
        return temperature(state.enthalpy[0], params.cp_scale)

    def mean_temperature(self, params: LineParams, state: LineState):
        """(n_bars, n_segments) C of each segment's mass-weighted mean enthalpy (the temperature it would
        equalise to; the segment temperature in 1-D)."""
        if self.config.n_radial == 1:
            return temperature(state.enthalpy, params.cp_scale)
        h = ring_sum(state.enthalpy, ring_area_fractions(self.config.n_radial))
        return temperature(h, params.cp_scale)

    def _ring_area_fraction(self, dtype):
        """(n_radial, 1, 1): each ring's share of the cross-section, shaped against the ring-first enthalpy."""
        return jnp.asarray(ring_area_fractions(self.config.n_radial), dtype)[:, None, None]

    def coil_powers(self, params: LineParams, zone_power):
        """Power of every coil (W): each zone's power shared among its coils in proportion to length."""
        length = params.coil_end - params.coil_start
        zone_length = jax.ops.segment_sum(length, self._coil_zone, num_segments=self.config.n_zones)
        return zone_power[self._coil_zone] * length / zone_length[self._coil_zone]

    def _displacement(self, params, mode, mode_time, dt):
        repeat = self.config.hold_repeat
        hold = warm_hold_travel(params, mode_time + dt, repeat) - warm_hold_travel(params, mode_time, repeat)
        return jnp.select([mode == NORMAL, mode == WARM_HOLD], [params.line_speed * dt, hold], 0.0)

    def _move(self, params: LineParams, state: LineState, dt) -> Movement:
        """The movement manager over one sub-step: automatic warm hold at ``params.hold_start``, automatic
        restart at its end, and the displacement of the bars.  Needs no temperatures."""
        enter_hold = (state.mode == NORMAL) & ~state.hold_done & (state.time >= params.hold_start)
        leave_hold = (state.mode == WARM_HOLD) & (state.mode_time >= params.hold_duration)
        mode = jnp.where(enter_hold, WARM_HOLD, jnp.where(leave_hold, NORMAL, state.mode))
        mode_time = jnp.where(enter_hold | leave_hold, 0.0, state.mode_time)
        move = self._displacement(params, mode, mode_time, dt)
        return Movement(mode=mode, mode_time=mode_time, hold_done=state.hold_done | enter_hold, tail=state.tail,
                        move=move)

    def _coil_amounts(self, params: LineParams, zone_power, movements: Movement):
        """Coil power, k-weighted power and coil coverage per segment at every sub-step of a control step.

        ``movements`` holds one row per sub-step; returns three ``(n_substeps, n_bars, n_segments)`` arrays.
        The overlap is taken at the mid-step position: exact while the overlap is linear in the position,
        i.e. whenever a segment does not pass a coil edge within the sub-step.  Each zone's power is shared
        among its coils in proportion to length (``coil_powers``): the same W per metre of coil across the
        zone.  Above the Curie point each zone couples with its own efficiency: a k-weighted power.
        All sub-steps at once: one pass over the edges and one product (see ``coil_amounts_per_segment``).
        """
        cfg = self.config
        dx = self.segment_length(params)
        start = params.coil_start.reshape(cfg.n_zones, cfg.coils_per_zone)
        end = params.coil_end.reshape(cfg.n_zones, cfg.coils_per_zone)
        per_metre = zone_power / jnp.sum(end - start, axis=-1)
        columns = [per_metre, per_metre * params.efficiency_above_curie, jnp.ones_like(per_metre)]
        if cfg.n_radial > 1:  # the power-weighted converter frequency, for the penetration depth
            columns.append(per_metre * params.frequency)
        density = jnp.stack(columns, -1)
        mid_tail = movements.tail + 0.5 * movements.move[:, None]  # (n_substeps, n_bars)
        edges = mid_tail[..., None] + dx * jnp.arange(cfg.n_segments + 1)
        amounts = coil_amounts_per_segment(edges, start, end, density)
        power, power_above, covered = amounts[:3]
        if cfg.n_radial == 1:
            return power, power_above, covered / dx
        frequency = amounts[3] / jnp.where(power > 0, power, 1.0)
        return power, power_above, covered / dx, frequency

    def _heat(self, params: LineParams, state: LineState, m: Movement, power, power_above, inside, dt, frequency=None):
        """One sub-step of the heat balance and the shear, for a movement ``m`` of the bars and the coil
        amounts at it (``_coil_amounts``)."""
        if self.config.n_radial > 1:
            return self._heat_radial(params, state, m, power, power_above, inside, frequency, dt)
        dx = self.segment_length(params)
        tail_new = state.tail + m.move
        active = ~state.sheared
        power = jnp.where(active, power, 0.0)
        power_above = jnp.where(active, power_above, 0.0)
        t_now = temperature(state.enthalpy, params.cp_scale)
        area = math.pi * params.diameter * dx
        mass = params.mass_per_metre * dx
        eps = params.emissivity * (1.0 - inside) + params.liner_emissivity * inside
        conv = convective_loss(
            t_now, params.ambient_temperature, area, params.convection_coefficient, params.convection_exponent
        )
        rad = radiative_loss(t_now, params.ambient_temperature, area, eps)
        loss = conv + rad
        if self.config.axial_conduction:
            loss = loss - self._conduction(params, t_now, active, dx)

        gain_below = params.efficiency_below_curie * power  # W absorbed below the Curie point
        h_curie = enthalpy(params.curie_temperature, params.cp_scale)
        h_sharp, t_below, t_above, t_held = advance_across_curie(
            state.enthalpy, h_curie, (gain_below - loss) / mass, (power_above - loss) / mass, dt
        )
        absorbed_sharp = gain_below * t_below + power_above * t_above + loss * t_held
        w_above = above_curie_weight(t_now, params.curie_temperature, params.curie_width)
        gain_smooth = gain_below + (power_above - gain_below) * w_above
        smooth = params.curie_width > 0
        h_new = jnp.where(smooth, state.enthalpy + (gain_smooth - loss) * dt / mass, h_sharp)
        absorbed = jnp.where(smooth, gain_smooth * dt, absorbed_sharp)
        h_new = jnp.where(active, h_new, state.enthalpy)
        if self.config.materialise_enthalpy:
            h_new = materialise(h_new)
        t_new = temperature(h_new, params.cp_scale)

        # The shear: a piece is cut when its centre passes the line end; its temperature there is
        # interpolated within the sub-step.  Cut pieces leave the line and are no longer simulated.
        centre_old = self.segment_centres(params, state.tail)
        centre_new = self.segment_centres(params, tail_new)
        cut = active & (centre_new >= params.line_length)
        span = jnp.where(cut, centre_new - centre_old, 1.0)
        frac = jnp.clip((params.line_length - centre_old) / span, 0.0, 1.0)
        t_cut = t_now + frac * (t_new - t_now)
        t_seen = jnp.where(cut, t_cut, t_new)
        exit_temperature = jnp.where(cut, t_cut, state.exit_temperature)
        max_temperature = jnp.where(active, jnp.maximum(state.max_temperature, t_seen), state.max_temperature)

        flat = jnp.where(active, t_seen, -jnp.inf).reshape(-1)
        # The new peak and where it is (the furthest down the line among exact ties): a max and a masked max,
        # which XLA vectorises; an argmax is a variadic reduction it does not vectorise (bench/NOTES.md).
        peak_now = jnp.max(flat)
        is_new_peak = peak_now > state.peak_temperature
        position = jnp.where(cut, params.line_length, centre_new).reshape(-1)
        centre_peak = jnp.max(jnp.where(flat == peak_now, position, -jnp.inf))

        active_f = active.astype(power.dtype)
        energy = EnergyAccount(
            electrical=state.energy.electrical + jnp.sum(power) * dt,
            absorbed=state.energy.absorbed + jnp.sum(absorbed * active_f),
            convection=state.energy.convection + jnp.sum(conv * active_f) * dt,
            radiation=state.energy.radiation + jnp.sum(rad * active_f) * dt,
        )
        return state.replace(
            time=state.time + dt,
            mode=m.mode,
            mode_time=m.mode_time + dt,
            hold_done=m.hold_done,
            tail=tail_new,
            enthalpy=h_new,
            max_temperature=max_temperature,
            exit_temperature=exit_temperature,
            exit_core=exit_temperature,
            exit_mean=exit_temperature,
            sheared=state.sheared | cut,
            peak_temperature=jnp.where(is_new_peak, peak_now, state.peak_temperature),
            peak_position=jnp.where(is_new_peak, centre_peak, state.peak_position),
            energy=energy,
        )

    def _heat_radial(self, params: LineParams, state: LineState, m: Movement, power, power_above, inside,
                     frequency, dt):
        """One sub-step of the heat balance with ``n_radial`` rings per segment (docs/physics.md, "Surface and
        core"), and the shear.

        The coil-bar efficiency switches on the surface temperature at the start of the sub-step (sharp, or
        the logistic weight of width ``curie_width``); the induced power is shared over the rings by the
        penetration depth at the surface temperature and the segment's converter frequency; convection and
        radiation leave from the surface ring at its start-of-sub-step temperature; conduction between the
        rings is implicit (``induce_and_conduct``).  Energy is conserved exactly: each ring's enthalpy changes by
        the heat the step gives it."""
        n = self.config.n_radial
        dx = self.segment_length(params)
        dtype = state.enthalpy.dtype
        tail_new = state.tail + m.move
        active = ~state.sheared
        power = jnp.where(active, power, 0.0)
        power_above = jnp.where(active, power_above, 0.0)
        # Ring temperatures and the specific heat the implicit step linearises on (the table's own slope).
        t_rings, c_rings = temperature_and_heat_capacity(state.enthalpy, params.cp_scale)  # (n, n_bars, n_segments)
        t_now = t_rings[-1]  # surface
        radius = 0.5 * params.diameter
        area = math.pi * params.diameter * dx
        eps = params.emissivity * (1.0 - inside) + params.liner_emissivity * inside
        conv = convective_loss(
            t_now, params.ambient_temperature, area, params.convection_coefficient, params.convection_exponent
        )
        rad = radiative_loss(t_now, params.ambient_temperature, area, eps)
        loss = conv + rad

        gain_below = params.efficiency_below_curie * power
        # The logistic transition (curie_width > 0) blends the two efficiencies on the start-of-step surface
        # temperature; the sharp switch is resolved within the step (``induce_and_conduct``).
        w_above = above_curie_weight(t_now, params.curie_temperature, params.curie_width)
        smooth = params.curie_width > 0
        gain_smooth = gain_below + (power_above - gain_below) * w_above
        depth = skin_depth(electrical_resistivity(t_now),
                           relative_permeability(t_now, params.relative_permeability, params.curie_temperature),
                           frequency)
        share = ring_power_fractions(depth, radius, n)  # (n, n_bars, n_segments)

        _, geometry = ring_geometry(n, radius, dx)
        area_fraction = self._ring_area_fraction(dtype)
        mass = params.mass_per_metre * dx * area_fraction  # (n, 1, 1) kg per ring
        # Conductivity at the mean of the two nodes' start-of-sub-step temperatures (lagged: the step stays linear).
        t_face = 0.5 * (t_rings[1:] + t_rings[:-1])
        conductance = thermal_conductivity_en1993(t_face) * geometry.astype(dtype)[:, None, None]
        heat, gain = induce_and_conduct(t_rings, mass * c_rings, share, jnp.where(smooth, gain_smooth, gain_below),
                                        jnp.where(smooth, gain_smooth, power_above), loss, conductance,
                                        params.curie_temperature, dt)
        # No materialise hint here: with rings it cost time (bench/NOTES.md, "The radial model").
        h_new = jnp.where(active, state.enthalpy + heat * (1.0 / mass), state.enthalpy)
        # The same call as the next sub-step's start (XLA computes it once for both).
        t_rings_new, _ = temperature_and_heat_capacity(h_new, params.cp_scale)

        # The shear, as in 1-D: every ring, the surface, the core and the mean enthalpy interpolated within the
        # sub-step to the moment the piece's centre passes the line end.
        centre_old = self.segment_centres(params, state.tail)
        centre_new = self.segment_centres(params, tail_new)
        cut = active & (centre_new >= params.line_length)
        span = jnp.where(cut, centre_new - centre_old, 1.0)
        frac = jnp.clip((params.line_length - centre_old) / span, 0.0, 1.0)
        t_cut = t_rings + frac * (t_rings_new - t_rings)
        fractions = ring_area_fractions(n)
        h_mean_old = ring_sum(state.enthalpy, fractions)
        h_mean_new = ring_sum(h_new, fractions)
        t_mean_cut = temperature(h_mean_old + frac * (h_mean_new - h_mean_old), params.cp_scale)
        t_seen = jnp.where(cut, t_cut, t_rings_new)
        hottest = ring_max(t_seen)  # the 1100 C limit holds for the hottest ring
        exit_temperature = jnp.where(cut, t_cut[-1], state.exit_temperature)
        exit_core = jnp.where(cut, t_cut[0], state.exit_core)
        exit_mean = jnp.where(cut, t_mean_cut, state.exit_mean)
        max_temperature = jnp.where(active, jnp.maximum(state.max_temperature, hottest), state.max_temperature)

        flat = jnp.where(active, hottest, -jnp.inf).reshape(-1)
        peak_now = jnp.max(flat)
        is_new_peak = peak_now > state.peak_temperature
        position = jnp.where(cut, params.line_length, centre_new).reshape(-1)
        centre_peak = jnp.max(jnp.where(flat == peak_now, position, -jnp.inf))

        active_f = active.astype(power.dtype)
        energy = EnergyAccount(
            electrical=state.energy.electrical + jnp.sum(power) * dt,
            absorbed=state.energy.absorbed + jnp.sum(gain * active_f) * dt,
            convection=state.energy.convection + jnp.sum(conv * active_f) * dt,
            radiation=state.energy.radiation + jnp.sum(rad * active_f) * dt,
        )
        return state.replace(
            time=state.time + dt,
            mode=m.mode,
            mode_time=m.mode_time + dt,
            hold_done=m.hold_done,
            tail=tail_new,
            enthalpy=h_new,
            max_temperature=max_temperature,
            exit_temperature=exit_temperature,
            exit_core=exit_core,
            exit_mean=exit_mean,
            sheared=state.sheared | cut,
            peak_temperature=jnp.where(is_new_peak, peak_now, state.peak_temperature),
            peak_position=jnp.where(is_new_peak, centre_peak, state.peak_position),
            energy=energy,
        )

    def _conduction(self, params: LineParams, t_now, active, dx):
        """Heat flowing into each segment (W) by conduction along the bar from its neighbours (explicit,
        stable while k dt / (rho c dx^2) < 1/2: about 0.002 on the default line).  No flow across a bar's
        ends or into a piece that was cut off."""
        g = params.axial_conductivity * params.cross_section / dx  # W/K between neighbouring centres
        link = active[..., 1:] & active[..., :-1]
        flow = jnp.where(link, g * (t_now[..., 1:] - t_now[..., :-1]), 0.0)  # from segment i+1 to i
        zero = jnp.zeros_like(flow[..., :1])
        return jnp.concatenate([flow, zero], -1) - jnp.concatenate([zero, flow], -1)

    def step(self, params: LineParams, state: LineState, zone_powers) -> tuple[LineState, StepRecord]:
        """Advance one control period with the requested zone powers (W, shape (n_zones,)).

        Requests are sanitised as documented in :func:`sanitize_zone_powers`: NaN counts as 0, values
        are clipped to ``[0, params.zone_max_power]``, and every bad request is counted in
        ``state.power_faults`` and flagged in the record.  Pure and scan-able.
        """
        dt = params.control_period / self.config.n_substeps
        # The movement of every sub-step first (it needs no temperatures), then the heat balance.
        moved, movements = state, []
        for _ in range(self.config.n_substeps):
            m = self._move(params, moved, dt)
            movements.append(m)
            moved = moved.replace(time=moved.time + dt, mode=m.mode, mode_time=m.mode_time + dt,
                                  hold_done=m.hold_done, tail=m.tail + m.move)
        movements = jax.tree.map(lambda *x: jnp.stack(x), *movements)
        return self._advance(params, state, zone_powers, movements)

    def step_measured(self, params: LineParams, state: LineState, zone_powers, displacement, mode):
        """One control period with the movement measured instead of simulated: the line moved the bars by
        ``displacement`` (m, at constant speed over the period) in mode ``mode``; the movement manager
        (automatic warm hold, hold pattern) is not used.  What a soft sensor beside a real line runs: the
        line reports where the bar is, the twin supplies the temperatures.  Zone powers are sanitised as
        in :meth:`step`."""
        n = self.config.n_substeps
        dt = params.control_period / n
        move = jnp.asarray(displacement, state.tail.dtype) / n
        k = jnp.arange(n, dtype=state.tail.dtype)
        mode = jnp.asarray(mode, jnp.int32)
        mode_time0 = jnp.where(mode != state.mode, 0.0, state.mode_time)
        movements = Movement(
            mode=jnp.broadcast_to(mode, (n,)),
            mode_time=mode_time0 + dt * k,
            hold_done=jnp.broadcast_to(state.hold_done | (mode == WARM_HOLD), (n,)),
            tail=state.tail + (k * move)[:, None],
            move=jnp.broadcast_to(move, (n,)),
        )
        return self._advance(params, state, zone_powers, movements)

    def _advance(self, params: LineParams, state: LineState, zone_powers, movements: Movement):
        """The heat balance of one control period for given per-sub-step movements (leading axis: sub-step)."""
        applied, fault = sanitize_zone_powers(zone_powers, params.zone_max_power)
        dt = params.control_period / self.config.n_substeps
        # The coil amounts of all sub-steps at once, then the heat balance sub-step by sub-step
        # (unrolled: the counts are static).
        amounts = self._coil_amounts(params, applied, movements)
        power, power_above, inside = amounts[:3]
        for k in range(self.config.n_substeps):
            m = Movement(*(x[k] for x in movements))
            frequency = amounts[3][k] if self.config.n_radial > 1 else None
            state = self._heat(params, state, m, power[k], power_above[k], inside[k], dt, frequency)
        state = state.replace(power_faults=state.power_faults + jnp.sum(fault).astype(jnp.int32))
        record = StepRecord(
            time=state.time,
            mode=state.mode,
            tail=state.tail,
            temperature=self.temperature(params, state),
            zone_power=applied,
            power_fault=fault,
        )
        return state, record

    def simulate(self, params: LineParams, state: LineState, power_schedule) -> tuple[LineState, StepRecord]:
        """Run a whole schedule of zone powers (n_steps, n_zones) W with ``lax.scan``.

        Returns the final state and the history (a :class:`StepRecord` with a leading time axis).
        """
        return jax.lax.scan(lambda s, p: self.step(params, s, p), state, power_schedule)

    # ------------------------------------------------------------------------------------- analysis
    def heat_content(self, params: LineParams, state: LineState):
        """Enthalpy content (J) of every segment of every bar, relative to 0 C."""
        if self.config.n_radial == 1:
            return jnp.sum(state.enthalpy) * params.mass_per_metre * self.segment_length(params)
        weighted = jnp.sum(state.enthalpy * self._ring_area_fraction(state.enthalpy.dtype))
        return weighted * params.mass_per_metre * self.segment_length(params)

    def energy_balance_residual(self, params: LineParams, state: LineState):
        """(change of heat content - (absorbed - lost)) / absorbed: 0 for a conservative integration."""
        e = state.energy
        change = self.heat_content(params, state) - state.initial_heat
        return (change - (e.absorbed - e.convection - e.radiation)) / jnp.maximum(e.absorbed, 1e-30)

    def bar_done(self, state: LineState):
        """True when every piece of every bar has passed the shear."""
        return jnp.all(state.sheared)

    def steps_to_clear(self, params: LineParams, head_position=0.0) -> int:
        """Control steps for the last bar's tail to pass the shear at line speed (concrete params)."""
        pitch = float(params.bar_length + params.bar_gap)
        distance = float(params.line_length) - head_position + float(params.bar_length) + pitch * (
            self.config.n_bars - 1
        )
        return int(np.ceil(distance / (float(params.line_speed) * float(params.control_period)))) + 1


def constant_schedule(zone_power, n_steps: int):
    """A schedule holding the zone powers (W) constant for ``n_steps`` control steps."""
    zone_power = jnp.asarray(zone_power, dtype=jnp.result_type(float))
    return jnp.broadcast_to(zone_power, (n_steps,) + zone_power.shape)
