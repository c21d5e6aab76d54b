"""The bar's segment temperatures from what a line measures: an ensemble Kalman filter around the twin.

A real line measures the zone powers, where the bar is, the mode and a pyrometer after each coil; the
policies of the paper observe every segment's temperature.  :class:`Estimator` closes the gap: an
ensemble of twins (one ``vmap`` of :meth:`~jaxforge.twin.HeatingLine.step_measured`) is driven by the
measured powers and movement and corrected every control period by the pyrometer readings.

Why an ensemble filter and not an extended one: the twin's step has a sharp Curie switch and a tabulated
``T(h)`` (its Jacobian jumps at the Curie point, where an EKF linearises badly), the ensemble needs no
derivative at all, and a plant with conduction (or a radial model) only changes what each member steps.
The state of every member is augmented with what the line may have drifted in, so that the filter learns
it from the readings instead of being biased by it:

* a gain per zone (the fraction of the measured zone power that heats the bar: coil wear, another bar
  diameter, converter calibration; the plant's efficiency mismatch ends up here);
* a heat-loss scale (emissivity of the scale, in-coil radiation, convection);
* a bias per pyrometer (its calibration error; observable because every segment passes several of them).

The update is the serial square-root filter (EnSRF, Whitaker and Hamill 2002): one reading at a time,
deterministic (no perturbed observations), with the correction of the segments localised along the bar
(Gaspari-Cohn, ``localization_m``), a reading's bias entering only its own bias, and zone gains only
from zones the bar has passed.  Readings are screened first: NaN, inf or implausible (outside
``[-50, 1600]`` C) -> ``INVALID``; repeated bit for bit over ``stuck_periods`` periods while the bar moves
(a real pyrometer's noise never repeats) -> ``STUCK``; an innovation beyond ``gate`` standard deviations
-> ``OUTLIER``.  A screened reading is not used and is counted; the filter goes on with the others.

On a radial twin (``LineConfig.n_radial > 1``) every member carries every ring of every segment; the
pyrometers read the surface ring, and a reading corrects all rings of the segments near it (each ring at its
segment's position along the bar): the core, never measured, is corrected through its ensemble covariance
with the surface, which the members' conduction builds.  :meth:`Estimator.temperature` is the surface (what
the controller's full observation is), :meth:`Estimator.core_temperature` the axis.

Everything is a pure, jittable function of (estimator state, measurement): the evaluation runs it vmapped
over episodes, the edge controller runs it once per cycle.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.batching import batched_with
from jaxforge.physics import enthalpy, temperature
from jaxforge.twin import HeatingLine, LineConfig, LineParams, LineState

#: Status of each pyrometer's reading in the last update.
USED, NO_BAR, INVALID, STUCK, OUTLIER = 0, 1, 2, 3, 4
STATUS_NAMES = {USED: "used", NO_BAR: "no bar", INVALID: "invalid", STUCK: "stuck", OUTLIER: "outlier"}
PLAUSIBLE_C = (-50.0, 1600.0)  # readings outside are invalid whatever the estimate says
GAIN_RANGE = (0.5, 1.5)
LOSS_RANGE = (0.3, 3.0)
CP_NOMINAL = 650.0  # J/kg/K, converts the absolute process noise from K to J/kg


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Static configuration (changes the compiled graph)."""

    line: LineConfig = LineConfig()
    """The controller's twin (one bar): the model every ensemble member steps."""
    n_members: int = 32
    """Ensemble members (twins stepped in one vmap)."""
    localization_m: float = 0.6
    """Gaspari-Cohn half-width (m along the bar): one reading corrects the segments within twice this."""

    def __post_init__(self):
        if self.line.n_bars != 1:
            raise ValueError(f"EstimatorConfig.line.n_bars must be 1 (the estimator follows one bar), got "
                             f"{self.line.n_bars}")
        if not isinstance(self.n_members, int) or self.n_members < 4:
            raise ValueError(f"EstimatorConfig.n_members must be an integer >= 4, got {self.n_members!r}")
        if not self.localization_m > 0:
            raise ValueError(f"EstimatorConfig.localization_m must be > 0 m, got {self.localization_m!r}")


@struct.dataclass
class EstimatorParams:
    """What the filter assumes (a pytree: vmappable).  Temperatures in K (C differences)."""

    line: LineParams  # the controller's twin (nominal line)
    noise: jnp.ndarray  # K, assumed standard deviation of a pyrometer's noise
    bias_std: jnp.ndarray  # K, prior standard deviation of each pyrometer's bias
    gain_std: jnp.ndarray  # prior standard deviation of each zone's gain (1 = as measured)
    loss_std: jnp.ndarray  # prior standard deviation of the heat-loss scale (1 = the twin's)
    entry_temperature: jnp.ndarray  # C, expected mean temperature of a bar entering the line
    entry_std: jnp.ndarray  # K, its standard deviation
    gradient_std: jnp.ndarray  # K, standard deviation of the head-to-tail difference of an entering bar
    segment_std: jnp.ndarray  # K, independent spread of each entering segment
    process_relative: jnp.ndarray  # model error per period as a fraction of the period's temperature change
    process_std: jnp.ndarray  # K, absolute model error per period
    gain_walk: jnp.ndarray  # per-period random walk of the gains
    bias_walk: jnp.ndarray  # K, per-period random walk of the biases
    gate: jnp.ndarray  # innovations beyond this many standard deviations are outliers
    gate_floor: jnp.ndarray  # K, least innovation standard deviation the gate assumes
    stuck_periods: jnp.ndarray  # int32, identical readings in a row (bar moving) that mark a pyrometer stuck


def estimator_params(line: LineParams, **overrides) -> EstimatorParams:
    """Default assumptions (3 K pyrometer noise, biases of a few K, zone gains within a few %), validated;
    errors name the field and its allowed range."""
    values = dict(noise=3.0, bias_std=2.0, gain_std=0.1, loss_std=0.2, entry_temperature=25.0, entry_std=20.0,
                  gradient_std=20.0, segment_std=4.0, process_relative=0.01, process_std=0.1, gain_walk=0.001,
                  bias_walk=0.02, gate=5.0, gate_floor=4.0, stuck_periods=4)
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"unknown EstimatorParams field(s) {sorted(unknown)}; known: {sorted(values)}")
    values.update(overrides)
    ranges = dict(noise=(0.01, 100.0), bias_std=(0.0, 100.0), gain_std=(0.0, 0.3), loss_std=(0.0, 1.0),
                  entry_temperature=(-50.0, 1200.0), entry_std=(0.0, 300.0), gradient_std=(0.0, 300.0),
                  segment_std=(0.0, 100.0), process_relative=(0.0, 1.0), process_std=(0.0, 50.0),
                  gain_walk=(0.0, 0.1), bias_walk=(0.0, 10.0), gate=(1.0, 1e6), gate_floor=(0.0, 1000.0),
                  stuck_periods=(2, 10000))
    for name, (lo, hi) in ranges.items():
        v = float(values[name])
        if not (np.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"EstimatorParams.{name} must be in [{lo:g}, {hi:g}], got {values[name]!r}")
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return EstimatorParams(line=line, **{k: (jnp.asarray(v, jnp.int32) if k == "stuck_periods" else f(v))
                                         for k, v in values.items()})


@struct.dataclass
class EstimatorState:
    bar: LineState  # the members' bars (leading axis: member)
    gain: jnp.ndarray  # (n_members, n_zones)
    loss: jnp.ndarray  # (n_members,)
    bias: jnp.ndarray  # (n_members, n_pyrometers) K
    tail: jnp.ndarray  # m, the bar's tail at the last update (measured)
    last_reading: jnp.ndarray  # (n_pyrometers,) C, each pyrometer's previous reading (NaN: none)
    repeats: jnp.ndarray  # (n_pyrometers,) int32, identical readings in a row while the bar moved
    status: jnp.ndarray  # (n_pyrometers,) int32, USED / NO_BAR / INVALID / STUCK / OUTLIER in the last update
    rejected: jnp.ndarray  # (n_pyrometers,) int32, readings screened out since the start
    updates: jnp.ndarray  # int32, updates since the start
    key: jnp.ndarray  # PRNG key of the ensemble's process noise


class Measurement(NamedTuple):
    """One control period's measurements, as the line reports them at its end."""

    pyrometer: jnp.ndarray  # (n_pyrometers,) C, may hold NaN, inf or nonsense
    present: jnp.ndarray  # (n_pyrometers,) bool, a bar is under the pyrometer (hot-metal detector)
    zone_power: jnp.ndarray  # (n_zones,) W applied during the period
    tail: jnp.ndarray  # m, the bar's tail now
    mode: jnp.ndarray  # int32, the line's mode during the period (NORMAL, WARM_HOLD, STOPPED)


def _strict(tree):
    """Every leaf with a strong dtype: states from ``init``, ``new_bar`` and ``update`` then have identical
    types, so a jitted caller compiles once whatever the order of calls (no recompile in a control cycle)."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.asarray(x).dtype) if hasattr(x, "dtype")
                        else x, tree)


def gaspari_cohn(r):
    """Gaspari-Cohn's compactly supported correlation at ``r`` = distance / half-width (0 beyond r = 2)."""
    r = jnp.abs(r)
    a = -0.25 * r**5 + 0.5 * r**4 + 0.625 * r**3 - 5.0 / 3.0 * r**2 + 1.0
    b = r**5 / 12.0 - 0.5 * r**4 + 0.625 * r**3 + 5.0 / 3.0 * r**2 - 5.0 * r + 4.0 - 2.0 / (3.0 * r + 1e-12)
    return jnp.where(r <= 1.0, a, jnp.where(r < 2.0, b, 0.0))


class Estimator:
    """The ensemble filter for a static :class:`EstimatorConfig` (stateless, like the twin)."""

    def __init__(self, config: EstimatorConfig = EstimatorConfig()):
        self.config = config
        self.line = HeatingLine(config.line)

    # ---------------------------------------------------------------------------------- start
    def init(self, params: EstimatorParams, key, tail, temperature_c=None) -> EstimatorState:
        """A fresh filter: the line's drift unknown (gains, loss, biases drawn from their priors) and a bar
        with its tail at ``tail`` (m), at the entry temperature, or around ``temperature_c`` ((n_segments,) C:
        a filter started while a bar is already in the line).  With rings every ring of a segment starts at
        the segment's temperature."""
        m, lp = self.config.n_members, params.line
        k_gain, k_loss, k_bias, k_bar, k_next = jax.random.split(key, 5)
        n_zones, n_pyro = self.config.line.n_zones, lp.pyrometer_position.shape[-1]
        gain = 1.0 + params.gain_std * self._centred(k_gain, (m, n_zones))
        loss = 1.0 + params.loss_std * self._centred(k_loss, (m,))
        bias = params.bias_std * self._centred(k_bias, (m, n_pyro))
        state = EstimatorState(
            bar=self._entering_bars(params, k_bar, tail, temperature_c), gain=jnp.clip(gain, *GAIN_RANGE),
            loss=jnp.clip(loss, *LOSS_RANGE), bias=bias, tail=jnp.asarray(tail, jnp.float32),
            last_reading=jnp.full(n_pyro, jnp.nan, jnp.float32), repeats=jnp.zeros(n_pyro, jnp.int32),
            status=jnp.full(n_pyro, NO_BAR, jnp.int32), rejected=jnp.zeros(n_pyro, jnp.int32),
            updates=jnp.asarray(0, jnp.int32), key=k_next)
        return _strict(state)

    def new_bar(self, params: EstimatorParams, state: EstimatorState, tail) -> EstimatorState:
        """A new bar enters (tail at ``tail`` m): its temperatures from the prior, while what the filter has
        learnt about the line (gains, loss, biases) is kept."""
        k_bar, k_next = jax.random.split(state.key)
        return _strict(state.replace(bar=self._entering_bars(params, k_bar, tail),
                                     tail=jnp.asarray(tail, jnp.float32),
                                     last_reading=jnp.full_like(state.last_reading, jnp.nan),
                                     repeats=jnp.zeros_like(state.repeats), key=k_next))

    def _centred(self, key, shape):
        """Standard normal draws with the ensemble mean removed and unit ensemble spread (so the prior mean
        is exactly the nominal line)."""
        z = jax.random.normal(key, shape)
        z = z - jnp.mean(z, axis=0)
        return z / jnp.maximum(jnp.std(z, axis=0, ddof=1), 1e-6)

    def _entering_bars(self, params: EstimatorParams, key, tail, temperature_c=None) -> LineState:
        m, n = self.config.n_members, self.config.line.n_segments
        k_mean, k_grad, k_seg = jax.random.split(key, 3)
        u = (jnp.arange(n) + 0.5) / n - 0.5
        mean = params.entry_temperature if temperature_c is None else jnp.asarray(temperature_c, jnp.float32)
        t0 = (mean + params.entry_std * self._centred(k_mean, (m, 1))
              + params.gradient_std * self._centred(k_grad, (m, 1)) * u
              + params.segment_std * self._centred(k_seg, (m, n)))
        lp = params.line
        head = jnp.asarray(tail, lp.bar_length.dtype) + lp.bar_length
        return jax.vmap(lambda t: self.line.initial_state(lp, temperature_c=t[None], head_position=head))(t0)

    # ---------------------------------------------------------------------------------- rings
    @property
    def n_rings(self) -> int:
        """Rings per segment in every member (1: the lumped twin)."""
        return self.config.line.n_radial

    def ring_enthalpy(self, state: EstimatorState):
        """(n_members, n_rings, n_segments) J/kg, every member's ring enthalpies, core first and the surface
        last (one ring for the lumped twin)."""
        h = state.bar.enthalpy  # (members, 1, n_segments), or (members, n_rings, 1, n_segments) with rings
        return h if self.n_rings == 1 else h[:, :, 0, :]

    def _with_ring_enthalpy(self, bar: LineState, h) -> LineState:
        """The members' bars with the ring enthalpies ``h`` ((n_members, n_rings, n_segments))."""
        return bar.replace(enthalpy=h if self.n_rings == 1 else h[:, :, None, :])

    def surface_enthalpy(self, state: EstimatorState):
        """(n_members, n_segments) J/kg of the surface ring: what the pyrometers read (the segment in 1-D)."""
        if self.n_rings == 1:
            return state.bar.enthalpy[:, 0, :]
        return state.bar.enthalpy[:, -1, 0, :]

    # ---------------------------------------------------------------------------------- step
    def update(self, params: EstimatorParams, state: EstimatorState, m: Measurement) -> EstimatorState:
        """One control period: predict every member over it with the measured powers and movement, then
        correct by this period's pyrometer readings.  A non-finite tail position counts as no movement."""
        tail = jnp.asarray(m.tail, jnp.float32)
        m = m._replace(tail=jnp.where(jnp.isfinite(tail), tail, state.tail))
        screened = self.screen(params, state, m)
        return _strict(self.correct(params, self.predict(params, state, m), m, screened))

    def predict(self, params: EstimatorParams, state: EstimatorState, m: Measurement) -> EstimatorState:
        lp = params.line
        key, k_h, k_gain, k_bias = jax.random.split(state.key, 4)
        displacement = jnp.asarray(m.tail, jnp.float32) - state.tail
        zone_power = jnp.where(jnp.isfinite(m.zone_power), m.zone_power, 0.0)

        def member(bar, gain, loss):
            p = lp.replace(emissivity=lp.emissivity * loss, liner_emissivity=lp.liner_emissivity * loss,
                           convection_coefficient=lp.convection_coefficient * loss)
            return self.line.step_measured(p, bar, zone_power * gain, displacement, m.mode)[0]

        bar = jax.vmap(member)(state.bar, state.gain, jnp.clip(state.loss, *LOSS_RANGE))
        # Model error: a fraction of what the period changed plus a little everywhere, on the segments
        # still in the line.  With rings every ring draws its own error, of the size its own change sets
        # (the core, which changes slowly, is disturbed less than the skin the coils heat).
        h_new = self.ring_enthalpy(state.replace(bar=bar))
        dh = h_new - self.ring_enthalpy(state)
        spread = params.process_relative * jnp.abs(dh) + params.process_std * CP_NOMINAL
        h = h_new + jnp.where(bar.sheared, 0.0, spread * jax.random.normal(k_h, dh.shape))
        bar = self._with_ring_enthalpy(bar, h)
        gain = jnp.clip(state.gain + params.gain_walk * jax.random.normal(k_gain, state.gain.shape), *GAIN_RANGE)
        bias = state.bias + params.bias_walk * jax.random.normal(k_bias, state.bias.shape)
        return state.replace(bar=bar, gain=gain, bias=bias, tail=jnp.asarray(m.tail, jnp.float32), key=key)

    def screen(self, params: EstimatorParams, state: EstimatorState, m: Measurement):
        """(usable, status, repeats): which readings may correct the estimate, before the innovation gate
        (``state``: before the period's prediction, so that its tail tells whether the bar moved)."""
        reading = jnp.asarray(m.pyrometer, jnp.float32)
        present = jnp.asarray(m.present, bool)
        finite = jnp.isfinite(reading) & (reading >= PLAUSIBLE_C[0]) & (reading <= PLAUSIBLE_C[1])
        moving = jnp.abs(jnp.asarray(m.tail, jnp.float32) - state.tail) > 0
        same = finite & present & (reading == state.last_reading)
        repeats = jnp.where(moving & present, jnp.where(same, state.repeats + 1, 0), state.repeats)
        stuck = present & (repeats >= params.stuck_periods - 1)
        status = jnp.where(~present, NO_BAR, jnp.where(~finite, INVALID, jnp.where(stuck, STUCK, USED)))
        return status == USED, status, repeats

    def correct(self, params: EstimatorParams, state: EstimatorState, m: Measurement, screened) -> EstimatorState:
        """The analysis of one period's readings on the predicted state; ``screened``: :meth:`screen` of the
        state before the prediction."""
        lp = params.line
        cfg = self.config
        n_seg, n_members = cfg.line.n_segments, cfg.n_members
        n_rings = self.n_rings
        n_h = n_rings * n_seg  # the enthalpies in the state vector: ring by ring (core first), segments within
        n_zones = cfg.line.n_zones
        usable, status, repeats = screened
        reading = jnp.where(usable, jnp.asarray(m.pyrometer, jnp.float32), 0.0)
        dx = self.line.segment_length(lp)
        pos = lp.pyrometer_position
        segment, _ = self.line.segment_at(lp, state.tail, pos)
        # Localisation weights of each reading: segments by distance along the bar, the zone gains of the
        # zones upstream of the pyrometer, the loss scale always, the biases only the reading's own.  Every
        # ring of a segment lies at the segment's position along the bar.
        seg_dist = (jnp.arange(n_seg)[None, :] - segment[:, None]) * dx
        rho_seg = jnp.tile(gaspari_cohn(seg_dist / cfg.localization_m), (1, n_rings))
        zone_start = lp.coil_start[::cfg.line.coils_per_zone]
        rho_gain = (zone_start[None, :] < pos[:, None]).astype(jnp.float32)
        n_pyro = pos.shape[-1]
        rho = jnp.concatenate([rho_seg, rho_gain, jnp.ones((n_pyro, 1)), jnp.eye(n_pyro)], axis=1)
        variance = params.noise**2

        h0 = self.ring_enthalpy(state)
        x0 = jnp.concatenate([h0.reshape(n_members, n_h), state.gain, state.loss[:, None], state.bias], axis=1)
        surface = (n_rings - 1) * n_seg  # where the surface ring's segments start in the state vector

        def one(carry, j, gated=True):
            x, outlier = carry
            h_j = x[:, surface + segment[j]]  # a pyrometer sees the surface
            y = temperature(h_j, lp.cp_scale) + x[:, n_h + n_zones + 1 + j]
            y_mean = jnp.mean(y)
            ya = y - y_mean
            s = jnp.sum(ya**2) / (n_members - 1) + variance
            d = reading[j] - y_mean
            bad = usable[j] & gated & (jnp.abs(d) > params.gate * jnp.sqrt(jnp.maximum(s, params.gate_floor**2)))
            use = usable[j] & ~bad
            x_mean = jnp.mean(x, axis=0)
            xa = x - x_mean
            gain = rho[j] * (xa.T @ ya) / (n_members - 1) / s
            alpha = 1.0 / (1.0 + jnp.sqrt(variance / s))
            updated = x_mean + gain * d + xa - alpha * ya[:, None] * gain[None, :]
            x = jnp.where(use, updated, x)
            return (x, outlier.at[j].set(bad)), None

        carry0 = batched_with((x0, jnp.zeros(n_pyro, bool)), x0, reading)  # under vmap: the body traced once
        x, outlier = jax.lax.scan(one, carry0, jnp.arange(n_pyro))[0]
        # When most readings disagree with the estimate, the estimate is wrong, not the pyrometers (a
        # controller started mid-bar, a line far from its twin): use them all, as a gate cannot tell.
        n_usable = jnp.sum(usable)
        lost = (n_usable >= 2) & (2 * jnp.sum(outlier) > n_usable)
        x, outlier = jax.lax.cond(lost, lambda: jax.lax.scan(lambda c, j: one(c, j, False), carry0,
                                                             jnp.arange(n_pyro))[0], lambda: (x, outlier))
        h = x[:, :n_h].reshape(n_members, n_rings, n_seg)
        h = jnp.where(state.bar.sheared[:, None, 0, :], h0, h)  # a cut piece keeps its record
        status = jnp.where(outlier, OUTLIER, status)
        bar = self._with_ring_enthalpy(state.bar, h)
        return state.replace(
            bar=bar, gain=jnp.clip(x[:, n_h:n_h + n_zones], *GAIN_RANGE),
            loss=jnp.clip(x[:, n_h + n_zones], *LOSS_RANGE), bias=x[:, n_h + n_zones + 1:],
            last_reading=jnp.where(jnp.isfinite(m.pyrometer) & m.present, jnp.asarray(m.pyrometer, jnp.float32),
                                   state.last_reading),
            repeats=repeats, status=status,
            rejected=state.rejected + ((status == INVALID) | (status == STUCK) | (status == OUTLIER)),
            updates=state.updates + 1)

    # -------------------------------------------------------------------------------- output
    def temperature(self, params: EstimatorParams, state: EstimatorState):
        """(mean, standard deviation) of the segment temperatures over the ensemble, C and K, (n_segments,):
        the surface with rings (what the pyrometers see and the controller's full observation is)."""
        t = temperature(self.surface_enthalpy(state), params.line.cp_scale)
        return jnp.mean(t, axis=0), jnp.std(t, axis=0, ddof=1)

    def core_temperature(self, params: EstimatorParams, state: EstimatorState):
        """(mean, standard deviation) over the ensemble of the temperature on the bar's axis, C and K,
        (n_segments,): never measured, inferred through the twin's conduction (the segment in 1-D)."""
        t = temperature(self.ring_enthalpy(state)[:, 0, :], params.line.cp_scale)
        return jnp.mean(t, axis=0), jnp.std(t, axis=0, ddof=1)

    def ring_temperature(self, params: EstimatorParams, state: EstimatorState):
        """(mean, standard deviation) over the ensemble of every ring's temperature, C and K,
        (n_segments, n_rings), core first (as ``HeatingLine.ring_temperature``)."""
        t = jnp.moveaxis(temperature(self.ring_enthalpy(state), params.line.cp_scale), 1, -1)
        return jnp.mean(t, axis=0), jnp.std(t, axis=0, ddof=1)

    def exit_temperature(self, state: EstimatorState):
        """(n_segments,) C, the ensemble mean of each piece's (surface) temperature at the shear (NaN before
        its cut)."""
        return jnp.mean(state.bar.exit_temperature[:, 0, :], axis=0)

    def exit_core(self, state: EstimatorState):
        """(n_segments,) C, the ensemble mean of each piece's core temperature at the shear (NaN before its
        cut; the exit temperature in 1-D)."""
        return jnp.mean(state.bar.exit_core[:, 0, :], axis=0)

    def on_line(self, state: EstimatorState):
        """(n_segments,) segments not yet cut (the same in every member: the movement is measured)."""
        return ~state.bar.sheared[0, 0]

    def line_drift(self, state: EstimatorState) -> dict:
        """What the filter has learnt about the line: mean zone gains, loss scale and pyrometer biases (K)."""
        return {"gain": jnp.mean(state.gain, 0), "loss": jnp.mean(state.loss), "bias": jnp.mean(state.bias, 0)}


def measurement(pyrometer, present, zone_power, tail, mode) -> Measurement:
    """A :class:`Measurement` from host values (float32 arrays, as the compiled update expects)."""
    return Measurement(pyrometer=jnp.asarray(pyrometer, jnp.float32), present=jnp.asarray(present, bool),
                       zone_power=jnp.asarray(zone_power, jnp.float32), tail=jnp.asarray(tail, jnp.float32),
                       mode=jnp.asarray(mode, jnp.int32))


def enthalpy_of(temperature_c, cp_scale=1.0):
    """Specific enthalpy (J/kg) of a temperature (C): for tests and tools that set a member's state."""
    return enthalpy(jnp.asarray(temperature_c, jnp.float32), cp_scale)
