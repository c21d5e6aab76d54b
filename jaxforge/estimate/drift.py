"""Drift of the line from its twin: two-sided CUSUM tests per zone, on what the estimator sees.

The estimator (:mod:`jaxforge.estimate.enkf`) follows the line with the twin as its model; when the line
changes (a coil wears, an air gap opens, a converter loses its calibration) two things show it:

* the **innovations**: the twin's predicted pyrometer readings minus the readings, over the predicted
  standard deviation (ensemble spread and pyrometer noise), before the period's correction.  On a line
  that matches its twin they are centred; right after a sudden change the readings of the zone's
  pyrometers (and those after it) are colder or hotter than predicted;
* the **zone gains**: the estimator carries a gain per zone (the fraction of the measured power that heats
  the bar) which absorbs efficiency drift.  Within a bar or two of a change the gain has followed it and
  the innovations are centred again: a drift shows longer, and a slow one only, in the gains.

The detector runs a two-sided CUSUM (Page 1954) per zone on each:

* innovations, every control period: ``e = (z - mean) / std``, where ``z`` is the sum of the zone's
  normalised innovations over the square root of their count (the pyrometers of a zone:
  ``LineDescription.pyrometer_zones()``), with the no-drift ``mean`` and ``std`` of ``z``;
  ``colder = max(0, colder + e - k)``, ``hotter = max(0, hotter - e - k)``;
* gains, once per finished bar (at a bar's end every zone has seen it): the zone's ensemble-mean gain
  against the mean of this run's earlier bar-end gains (from bar ``reference_skip`` on; armed once
  ``reference_bars`` bars are in it), ``e = (g - reference) / std``, with the no-drift ``std`` of that
  difference; ``colder = max(0, colder - e - k)``, ``hotter = max(0, hotter + e - k)``.

Why the gains are compared with the run's own reference and not with their calibrated prior (1, the
twin's efficiency): the filter's heat-loss scale has no random walk and settles in the first bars at a
value that differs from run to run, and the zone gains settle with it.  On the calibrated twin (its own
physics, faulty pyrometers) zone 2's gain settled at 0.954-1.010 in five runs (loss scale 0.79-1.13),
a spread of 2/3 of what a 10 % efficiency drop does to it (-0.085), while within a run it scatters by
0.014 from bar to bar.  A comparison with the prior flags runs, not drifts (bench/drift.py,
docs/deployment.md).  The price: a line that is off its twin from the start (the test plant) is not a
change; it shows in the estimator's learnt gains (``Estimator.line_drift``), not in this alarm.

A zone alarms when one of its statistics reaches the alarm level ``h``; the alarm is latched (a drifted
line stays drifted until the twin is recalibrated and :func:`reset` is called, or the controller
restarts).  Direction: ``-1`` (the zone heats the bar less than its twin: an efficiency drop, readings
colder than predicted), ``+1`` (more).

Thresholds come from no-drift runs (:func:`thresholds_from_record`): the statistics standardise each
signal, the allowance ``k`` is half the shift the test is tuned for, the alarm level ``h`` a margin over
the largest statistic the no-drift runs reached; a zone whose gain wanders (not pinned down by the
readings) gets no gain test.

Everything is pure and jittable: a :class:`DriftState` pytree, a static :class:`DriftConfig` and a
:class:`DriftThresholds` pytree; the edge controller carries the state across bars like the estimator's
gains.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.estimate.enkf import OUTLIER, USED, Estimator, EstimatorParams, EstimatorState, Measurement, _strict
from jaxforge.physics import temperature

SIGNALS = ("innovation", "gain", "both")
COLDER, HOTTER = -1, 1
DIRECTION_NAMES = {COLDER: "heats less than the twin", HOTTER: "heats more than the twin"}
INNOVATION_CLIP = 5.0  # |normalised innovation| counted at most (a single wild reading moves the test little)
NEVER = 1e9  # the alarm level of a test that is off


# ------------------------------------------------------------------------------------------ innovations
class Innovation(NamedTuple):
    """One period's innovations, before the correction (the twin's prediction of the period)."""

    value: jnp.ndarray  # (n_pyrometers,) K, predicted reading minus reading (positive: the line is colder)
    std: jnp.ndarray  # (n_pyrometers,) K, predicted standard deviation (ensemble spread and pyrometer noise)
    used: jnp.ndarray  # (n_pyrometers,) bool, a valid reading of a bar: status USED or OUTLIER


def prior_innovation(estimator: Estimator, params: EstimatorParams, predicted: EstimatorState,
                     m: Measurement) -> Innovation:
    """The innovation of every reading on the predicted state (before any reading of the period corrects
    it): the same predicted reading as the filter's ``correct`` computes for its first reading."""
    lp = params.line
    segment, _ = estimator.line.segment_at(lp, predicted.tail, lp.pyrometer_position)
    h = estimator.surface_enthalpy(predicted)[:, segment]  # (members, pyrometers): the surface they see
    y = temperature(h, lp.cp_scale) + predicted.bias
    n = y.shape[0]
    mean = jnp.mean(y, axis=0)
    var = jnp.sum((y - mean) ** 2, axis=0) / (n - 1) + params.noise**2
    reading = jnp.asarray(m.pyrometer, jnp.float32)
    value = jnp.where(jnp.isfinite(reading), mean - reading, 0.0)
    return Innovation(value=value, std=jnp.sqrt(var), used=jnp.zeros(reading.shape, bool))


def update_with_innovation(estimator: Estimator, params: EstimatorParams, state: EstimatorState,
                           m: Measurement) -> tuple[EstimatorState, Innovation]:
    """``estimator.update`` and the period's prior innovations in one call.  The state is the one
    ``update`` returns (the same functions in the same order; tests/test_drift.py checks it bit for bit)."""
    tail = jnp.asarray(m.tail, jnp.float32)
    m = m._replace(tail=jnp.where(jnp.isfinite(tail), tail, state.tail))
    screened = estimator.screen(params, state, m)
    predicted = estimator.predict(params, state, m)
    new = _strict(estimator.correct(params, predicted, m, screened))
    innovation = prior_innovation(estimator, params, predicted, m)
    # A reading the gate called an outlier is evidence of drift too (it is far from the twin); invalid,
    # stuck and absent ones are not readings of the bar.
    used = (new.status == USED) | (new.status == OUTLIER)
    return new, innovation._replace(used=used)


# ------------------------------------------------------------------------------------------ detector
@dataclasses.dataclass(frozen=True)
class DriftConfig:
    """Static configuration of the detector (changes the compiled graph)."""

    pyrometer_zone: tuple
    """The zone (0-based) each pyrometer belongs to: ``LineDescription.pyrometer_zones()``."""
    n_zones: int
    """Zones of the line."""
    signals: str = "both"
    """Which statistics may raise an alarm: "innovation", "gain" or "both"."""
    reference_skip: int = 2
    """Finished bars not taken into the gain reference (the filter's gains and loss scale settle first)."""
    reference_bars: int = 5
    """Bars in the gain reference before the gain test is armed."""

    def __post_init__(self):
        if self.signals not in SIGNALS:
            raise ValueError(f"DriftConfig.signals must be one of {SIGNALS}, got {self.signals!r}")
        if not isinstance(self.n_zones, int) or self.n_zones < 1:
            raise ValueError(f"DriftConfig.n_zones must be an integer >= 1, got {self.n_zones!r}")
        zones = np.asarray(self.pyrometer_zone)
        if zones.ndim != 1 or zones.size == 0 or np.any(zones < 0) or np.any(zones >= self.n_zones):
            raise ValueError(f"DriftConfig.pyrometer_zone must list one zone in [0, {self.n_zones - 1}] per "
                             f"pyrometer, got {self.pyrometer_zone!r}")
        for name in ("reference_skip", "reference_bars"):
            v = getattr(self, name)
            if not isinstance(v, int) or not (0 if name == "reference_skip" else 1) <= v <= 1000:
                raise ValueError(f"DriftConfig.{name} must be an integer in [{0 if name == 'reference_skip' else 1}, "
                                 f"1000] bars, got {v!r}")

    @staticmethod
    def for_line(line, signals: str = "both", **kw) -> "DriftConfig":
        """The detector of a line description (``jaxforge.twin.load_line``)."""
        return DriftConfig(tuple(int(z) for z in line.pyrometer_zones()), line.n_zones, signals, **kw)

    @property
    def membership(self) -> np.ndarray:
        """(n_pyrometers, n_zones) 1 where the pyrometer belongs to the zone."""
        z = np.asarray(self.pyrometer_zone)
        return (z[:, None] == np.arange(self.n_zones)[None, :]).astype(np.float32)


@struct.dataclass
class DriftThresholds:
    """What a line without drift looks like, and when to alarm (a pytree).  Per zone: (n_zones,)."""

    innovation_mean: jnp.ndarray  # mean of the zone's innovation statistic z without drift
    innovation_std: jnp.ndarray  # its standard deviation
    innovation_k: jnp.ndarray  # drift allowance, in standard deviations
    innovation_h: jnp.ndarray  # alarm level of the innovation CUSUMs (NEVER: off)
    gain_std: jnp.ndarray  # standard deviation of a bar-end gain minus the run's reference, without drift
    gain_k: jnp.ndarray  # drift allowance, in those standard deviations
    gain_h: jnp.ndarray  # alarm level of the gain CUSUMs (NEVER: off, a gain the readings do not pin down)


FIELD_RANGES = dict(innovation_mean=(-100.0, 100.0), innovation_std=(1e-6, 100.0), innovation_k=(0.0, 10.0),
                    innovation_h=(1e-3, NEVER), gain_std=(1e-6, 1.0), gain_k=(0.0, 100.0), gain_h=(1e-3, NEVER))


def drift_thresholds(n_zones: int, innovation_mean=0.0, innovation_std=1.0, innovation_k=0.5, innovation_h=20.0,
                     gain_std=0.02, gain_k=1.25, gain_h=5.0) -> DriftThresholds:
    """Validated thresholds (one value for every zone, or one per zone); errors name the field."""
    values = dict(innovation_mean=innovation_mean, innovation_std=innovation_std, innovation_k=innovation_k,
                  innovation_h=innovation_h, gain_std=gain_std, gain_k=gain_k, gain_h=gain_h)
    out = {}
    for name, value in values.items():
        v = np.asarray(value, np.float64)
        if v.ndim == 0:
            v = np.full(n_zones, float(v))
        lo, hi = FIELD_RANGES[name]
        if v.shape != (n_zones,) or not np.all(np.isfinite(v)) or np.any(v < lo) or np.any(v > hi):
            raise ValueError(f"DriftThresholds.{name} must be one value or {n_zones} values (one per zone) in "
                             f"[{lo:g}, {hi:g}], got {np.asarray(value).tolist()}")
        out[name] = jnp.asarray(v, jnp.float32)
    return DriftThresholds(**out)


#: The thresholds of the default line (jaxforge/data/lines/default.toml), from ``python bench/drift.py``:
#: no-drift runs of the calibrated twin (its own physics, every bar the nominal one, faulty pyrometers as in
#: the "mismatch" scenario, the recipe powers, 40 segments, 32 members), calibration seeds 0-4, 200 bars each
#: (bench/drift.json, "thresholds").  Only zone 2's gain is tested: the others wander (lag-1
#: autocorrelation 0.84-0.94 from bar to bar, against zone 2's -0.12).
DEFAULT_THRESHOLDS = dict(
    innovation_mean=[0.0496337, -0.0138476, -0.0102095, -0.0112032, 0.0138823],
    innovation_std=[1.02241, 1.2519, 1.30358, 1.26698, 1.23958],
    innovation_k=[0.5, 0.5, 0.5, 0.5, 0.5],
    innovation_h=[65.8776, 76.2394, 87.8635, 126.376, 89.1422],
    gain_std=[0.0629434, 0.014122, 0.0631796, 0.0541207, 0.0876628],
    gain_k=[0.397182, 1.77028, 0.395698, 0.461931, 0.285184],
    gain_h=[NEVER, 4, NEVER, NEVER, NEVER],
)


def default_thresholds(n_zones: int) -> DriftThresholds:
    """The shipped thresholds: the default line's (:data:`DEFAULT_THRESHOLDS`) for a line of its zone count,
    else, for every zone, the most conservative of them (measure a line's own with bench/drift.py and give
    them to ``control --drift-thresholds``)."""
    values = dict(DEFAULT_THRESHOLDS)
    if n_zones != len(values["gain_std"]):
        values = {k: (0.0 if k == "innovation_mean" else min(v) if k.endswith("_k") else max(v))
                  for k, v in values.items()}
    return drift_thresholds(n_zones, **values)


@struct.dataclass
class DriftState:
    """The detector's memory, per zone (n_zones,)."""

    innovation_colder: jnp.ndarray  # CUSUM: readings colder than predicted
    innovation_hotter: jnp.ndarray  # CUSUM: readings hotter than predicted
    gain_colder: jnp.ndarray  # CUSUM: gain below the run's reference
    gain_hotter: jnp.ndarray  # CUSUM: gain above it
    reference_sum: jnp.ndarray  # sum of the bar-end gains in the reference
    reference_bars: jnp.ndarray  # int32, bars in it
    alarm: jnp.ndarray  # bool, latched
    direction: jnp.ndarray  # int32, COLDER / HOTTER of the first alarm, 0 before
    periods: jnp.ndarray  # int32, control periods seen
    bars: jnp.ndarray  # int32, finished bars seen


def init(config: DriftConfig) -> DriftState:
    z = jnp.zeros(config.n_zones, jnp.float32)
    return DriftState(innovation_colder=z, innovation_hotter=z, gain_colder=z, gain_hotter=z, reference_sum=z,
                      reference_bars=jnp.asarray(0, jnp.int32), alarm=jnp.zeros(config.n_zones, bool),
                      direction=jnp.zeros(config.n_zones, jnp.int32), periods=jnp.asarray(0, jnp.int32),
                      bars=jnp.asarray(0, jnp.int32))


def reset(config: DriftConfig, state: DriftState) -> DriftState:
    """After a recalibration: statistics, reference and alarms cleared, the counters kept."""
    return init(config).replace(periods=state.periods, bars=state.bars)


def zone_innovation(config: DriftConfig, innovation: Innovation):
    """(z, count): per zone the sum of its used normalised innovations over the square root of their count
    (a standard normal if the filter's predicted spread is right), and the count (0: z is 0)."""
    e = jnp.clip(innovation.value / innovation.std, -INNOVATION_CLIP, INNOVATION_CLIP)
    e = jnp.where(innovation.used, e, 0.0)
    member = jnp.asarray(config.membership)
    count = innovation.used.astype(jnp.float32) @ member
    return (e @ member) / jnp.sqrt(jnp.maximum(count, 1.0)), count


def _tests(config: DriftConfig, thr: DriftThresholds, s: DriftState):
    """[(statistic / alarm level, direction)] of the tests the configuration lets alarm."""
    out = []
    if config.signals in ("innovation", "both"):
        out += [(s.innovation_colder / thr.innovation_h, COLDER), (s.innovation_hotter / thr.innovation_h, HOTTER)]
    if config.signals in ("gain", "both"):
        out += [(s.gain_colder / thr.gain_h, COLDER), (s.gain_hotter / thr.gain_h, HOTTER)]
    return out


def _alarm(config: DriftConfig, thr: DriftThresholds, s: DriftState) -> DriftState:
    colder = jnp.zeros_like(s.alarm)
    hotter = jnp.zeros_like(s.alarm)
    for ratio, direction in _tests(config, thr, s):
        if direction == COLDER:
            colder = colder | (ratio >= 1.0)
        else:
            hotter = hotter | (ratio >= 1.0)
    new = (colder | hotter) & ~s.alarm
    direction = jnp.where(new, jnp.where(colder, COLDER, HOTTER), s.direction).astype(jnp.int32)
    return s.replace(alarm=s.alarm | colder | hotter, direction=direction)


def cycle(config: DriftConfig, thr: DriftThresholds, state: DriftState, innovation: Innovation) -> DriftState:
    """One control period: the innovation CUSUMs of every zone with a used reading."""
    z, count = zone_innovation(config, innovation)
    e = (z - thr.innovation_mean) / thr.innovation_std
    seen = count > 0
    colder = jnp.where(seen, jnp.maximum(0.0, state.innovation_colder + e - thr.innovation_k), state.innovation_colder)
    hotter = jnp.where(seen, jnp.maximum(0.0, state.innovation_hotter - e - thr.innovation_k), state.innovation_hotter)
    s = state.replace(innovation_colder=colder, innovation_hotter=hotter, periods=state.periods + 1)
    return _alarm(config, thr, s)


def gain_deviation(config: DriftConfig, state: DriftState, gain):
    """(armed, deviation): the bar-end ``gain`` minus the mean of the run's reference bars, and whether the
    reference has its ``reference_bars`` bars yet."""
    n = state.reference_bars
    reference = state.reference_sum / jnp.maximum(n, 1).astype(jnp.float32)
    return n >= config.reference_bars, jnp.asarray(gain, jnp.float32) - reference


def bar_end(config: DriftConfig, thr: DriftThresholds, state: DriftState, gain) -> DriftState:
    """A finished bar: the gain CUSUMs with each zone's ensemble-mean gain (``Estimator.line_drift``), then
    the gain joins the run's reference (from bar ``reference_skip`` on)."""
    gain = jnp.asarray(gain, jnp.float32)
    armed, deviation = gain_deviation(config, state, gain)
    e = deviation / thr.gain_std
    colder = jnp.where(armed, jnp.maximum(0.0, state.gain_colder - e - thr.gain_k), state.gain_colder)
    hotter = jnp.where(armed, jnp.maximum(0.0, state.gain_hotter + e - thr.gain_k), state.gain_hotter)
    take = state.bars >= config.reference_skip
    s = state.replace(gain_colder=colder, gain_hotter=hotter,
                      reference_sum=state.reference_sum + jnp.where(take, gain, 0.0),
                      reference_bars=state.reference_bars + take.astype(jnp.int32), bars=state.bars + 1)
    return _alarm(config, thr, s)


def statistic(config: DriftConfig, thr: DriftThresholds, state: DriftState):
    """(n_zones,) the largest of each zone's statistics as a fraction of its alarm level (>= 1: alarm),
    signed by direction (negative: the zone heats less than the twin)."""
    parts = _tests(config, thr, state)
    values = jnp.stack([p for p, _ in parts])
    signs = jnp.asarray([d for _, d in parts], jnp.float32)
    i = jnp.argmax(values, axis=0)
    return values[i, jnp.arange(config.n_zones)] * signs[i]


# -------------------------------------------------------------------------------------- thresholds
def cusum_max(e, k, axis=0):
    """The largest value the one-sided CUSUM ``max(0, S + e - k)`` reaches over ``e`` (along ``axis``; NaN
    entries are skipped).  Numpy, for thresholds from a record."""
    e = np.moveaxis(np.asarray(e, np.float64), axis, 0)
    s = np.zeros(e.shape[1:])
    top = np.zeros(e.shape[1:])
    for x in e:
        s = np.where(np.isfinite(x), np.maximum(0.0, s + np.nan_to_num(x) - k), s)
        top = np.maximum(top, s)
    return top


def reference_deviations(bar_gain, config: DriftConfig) -> np.ndarray:
    """(runs, bars, zones) each bar-end gain minus the mean of the run's reference bars before it, NaN
    while the reference is not armed: what :func:`bar_end` tests (numpy)."""
    g = np.asarray(bar_gain, np.float64)
    out = np.full(g.shape, np.nan)
    skip = config.reference_skip
    for b in range(skip + config.reference_bars, g.shape[1]):
        out[:, b] = g[:, b] - np.mean(g[:, skip:b], axis=1)
    return out


def thresholds_from_record(zone_innovation, innovation_count, bar_gain, config: DriftConfig | None = None,
                           innovation_k=0.5, gain_shift=0.05, margin=1.5, innovation_h_min=10.0, gain_h_min=4.0,
                           max_autocorrelation=0.5) -> tuple[DriftThresholds, dict]:
    """Thresholds from no-drift runs of the calibrated line (a twin that matches its plant).

    ``zone_innovation``, ``innovation_count``: (runs, periods, zones) :func:`zone_innovation` of every period
    (count 0: the zone had no reading, skipped); ``bar_gain``: (runs, bars, zones) the ensemble-mean gain at
    each bar's end, from the detector's start (``config``: its reference bars; default
    ``DriftConfig(reference_skip=2, reference_bars=5)``).  Independent runs (seeds) along the first axis.

    * innovations: the mean and standard deviation of each zone's statistic over every run and period;
      ``k = innovation_k`` (0.5: tuned for a shift of one standard deviation);
    * gains: the standard deviation of each zone's bar-end gain minus its run's reference
      (:func:`reference_deviations`), over every run and armed bar; ``k = gain_shift / (2 std)``: tuned for a
      change of ``gain_shift`` (0.05: 5 % of the zone's heat), so that a zone whose gain scatters little
      flags that change in few bars and a noisy one needs more;
    * ``h``, per zone and test: ``margin`` times the largest value either side's CUSUM of that zone reached
      on the record (any run), at least ``innovation_h_min`` / ``gain_h_min``: the record never alarms,
      with room for runs it did not see.  Per zone, because the zones are not alike;
    * a zone whose bar-end gain wanders (lag-1 autocorrelation above ``max_autocorrelation`` on the
      record: the readings do not pin it down, it drifts on its own like a random walk) gets no gain test
      (``gain_h = NEVER``): on the default line zones 1, 3, 4 and 5 (0.85-0.94), while zone 2's gain is
      independent from bar to bar (-0.12).

    Returns the thresholds and a dict of what they came from (for the log and the docs).
    """
    z = np.asarray(zone_innovation, np.float64)
    c = np.asarray(innovation_count)
    g = np.asarray(bar_gain, np.float64)
    if z.ndim != 3 or c.shape != z.shape or g.ndim != 3 or g.shape[-1] != z.shape[-1]:
        raise ValueError(f"thresholds_from_record needs zone_innovation and innovation_count of shape (runs, "
                         f"periods, zones) and bar_gain (runs, bars, zones), got {z.shape}, {c.shape}, {g.shape}")
    if not (margin >= 1 and innovation_k >= 0 and 0 < gain_shift < 1):
        raise ValueError(f"thresholds_from_record: margin must be >= 1, innovation_k >= 0 and gain_shift in (0, 1), "
                         f"got margin {margin}, innovation_k {innovation_k}, gain_shift {gain_shift}")
    n_zones = z.shape[-1]
    config = config or DriftConfig(tuple(range(n_zones)), n_zones)
    if g.shape[1] < config.reference_skip + config.reference_bars + 2:
        raise ValueError(f"thresholds_from_record needs more than {config.reference_skip + config.reference_bars + 1} "
                         f"bars per run (the gain reference's), got {g.shape[1]}")
    zs = np.where(c > 0, z, np.nan)
    seen = np.sum(c > 0, axis=(0, 1))
    with warnings.catch_warnings():  # an all-NaN zone (never read) is handled below
        warnings.simplefilter("ignore", RuntimeWarning)
        i_mean = np.where(seen > 1, np.nanmean(zs, axis=(0, 1)), 0.0)
        i_std = np.where(seen > 1, np.nanstd(zs, axis=(0, 1)), 1.0)
    i_mean, i_std = np.nan_to_num(i_mean), np.maximum(np.nan_to_num(i_std, nan=1.0), 1e-3)
    dev = reference_deviations(g, config)
    g_std = np.maximum(np.nanstd(dev, axis=(0, 1)), 1e-4)
    gain_k = np.minimum(gain_shift / (2.0 * g_std), 100.0)
    settled = g[:, config.reference_skip:] - np.mean(g[:, config.reference_skip:], axis=1, keepdims=True)
    autocorrelation = np.sum(settled[:, 1:] * settled[:, :-1], axis=(0, 1)) / np.maximum(
        np.sum(settled**2, axis=(0, 1)), 1e-12)
    e_i = (zs - i_mean) / i_std
    e_g = dev / g_std
    top_i = np.max([np.maximum(cusum_max(e_i[r], innovation_k), cusum_max(-e_i[r], innovation_k))
                    for r in range(z.shape[0])], axis=0)
    top_g = np.max([np.maximum(cusum_max(e_g[r], gain_k), cusum_max(-e_g[r], gain_k)) for r in range(g.shape[0])],
                   axis=0)
    gain_h = np.where(autocorrelation <= max_autocorrelation, np.maximum(gain_h_min, margin * top_g), NEVER)
    thr = drift_thresholds(n_zones, innovation_mean=i_mean, innovation_std=i_std, innovation_k=innovation_k,
                           innovation_h=np.minimum(np.maximum(innovation_h_min, margin * top_i), NEVER),
                           gain_std=np.minimum(g_std, 1.0), gain_k=gain_k, gain_h=gain_h)
    info = {"runs": int(z.shape[0]), "periods": int(z.shape[1]), "bars": int(g.shape[1]),
            "innovation_max_cusum": top_i.round(3).tolist(), "gain_max_cusum": top_g.round(3).tolist(),
            "gain_autocorrelation": autocorrelation.round(3).tolist(),
            "gain_tested_zones": [int(k) + 1 for k in np.flatnonzero(autocorrelation <= max_autocorrelation)],
            "margin": margin, "innovation_k": innovation_k, "gain_shift": gain_shift,
            "reference_skip": config.reference_skip, "reference_bars": config.reference_bars}
    return thr, info


def thresholds_to_dict(thr: DriftThresholds) -> dict:
    return {k: [float(f"{v:.6g}") for v in np.asarray(getattr(thr, k))] for k in DriftThresholds.__dataclass_fields__}


def thresholds_from_dict(n_zones: int, values: dict) -> DriftThresholds:
    """Thresholds from :func:`thresholds_to_dict` (a JSON file), validated."""
    unknown = set(values) - set(DriftThresholds.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown DriftThresholds field(s) {sorted(unknown)}; known: "
                         f"{sorted(DriftThresholds.__dataclass_fields__)}")
    return drift_thresholds(n_zones, **values)


def alarm_text(alarm, direction, statistic_values, zone_names=None) -> str:
    """What the alarm says, from host arrays (the state's ``alarm`` and ``direction``, :func:`statistic`):
    "zone 2 heats less than the twin (statistic 1.30)", or "" without an alarm.  Numpy only: no JAX
    operation runs (and compiles) in the control cycle that raises the alarm."""
    alarm, direction = np.asarray(alarm), np.asarray(direction)
    if not alarm.any():
        return ""
    stat = np.asarray(statistic_values)
    names = zone_names or [f"zone {k + 1}" for k in range(alarm.size)]
    return ", ".join(f"{names[k]} {DIRECTION_NAMES.get(int(direction[k]), 'drifts')} (statistic "
                     f"{abs(float(stat[k])):.2f})" for k in np.flatnonzero(alarm))
