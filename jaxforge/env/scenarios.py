"""Scenario distributions: the randomised but realistic conditions an episode starts from.

A scenario is a pytree of ``(low, high)`` ranges.  ``reset`` draws one episode's conditions from it
and applies them to the nominal :class:`~jaxforge.twin.LineParams` (domain randomisation through the
params pytree).  Training and evaluation can use different scenarios: ``SCENARIOS["held-out"]`` is
wider than ``SCENARIOS["train"]`` in every range, so generalisation is measured.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Scenario:
    """Ranges ``(low, high)`` of everything randomised at reset (uniform draws)."""

    bar_temperature: jnp.ndarray  # C, mean temperature of the bar entering the line (from the stock yard)
    profile_gradient: jnp.ndarray  # K, head-to-tail difference of a linear initial profile
    profile_ripple: jnp.ndarray  # K, amplitude of a sine ripple along the bar (one random period, phase)
    head_position: jnp.ndarray  # m, where the bar's head is at the start (before the first coil)
    diameter_scale: jnp.ndarray  # x nominal bar diameter (stock tolerance)
    cp_scale: jnp.ndarray  # x the EN 1993-1-2 specific-heat curve (steel grade)
    efficiency_scale: jnp.ndarray  # x nominal coil efficiency above the Curie point (coil wear, air gap)
    emissivity: jnp.ndarray  # open-air emissivity (scale state)
    ambient_temperature: jnp.ndarray  # C
    upstream_power_scale: jnp.ndarray  # x the power delivered by the fixed zones marked power_drift in the line file (converter drift)
    hold_head_position: jnp.ndarray  # m, head position at which the downstream stop starts the warm hold

    @staticmethod
    def fixed(**values) -> "Scenario":
        """A scenario with every range collapsed to one value (defaults: the nominal line)."""
        nominal = dict(
            bar_temperature=20.0, profile_gradient=0.0, profile_ripple=0.0, head_position=0.0,
            diameter_scale=1.0, cp_scale=1.0, efficiency_scale=1.0, emissivity=0.8, ambient_temperature=20.0,
            upstream_power_scale=1.0, hold_head_position=22.0,
        )
        nominal.update(values)
        return Scenario(**{k: jnp.asarray([v, v], jnp.float32) for k, v in nominal.items()})

    @staticmethod
    def ranges(**ranges) -> "Scenario":
        base = Scenario.fixed()
        return base.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in ranges.items()})


def validate_scenario(scenario: Scenario) -> None:
    """ValueError naming the field if a range is not ``low <= high`` with finite values."""
    for name in Scenario.__dataclass_fields__:
        v = np.asarray(getattr(scenario, name), dtype=np.float64)
        if v.shape[-1] != 2 or not np.all(np.isfinite(v)) or np.any(v[..., 0] > v[..., 1]):
            raise ValueError(f"Scenario.{name} must be a finite (low, high) pair with low <= high, got {v}")
    for name in ("diameter_scale", "cp_scale", "efficiency_scale"):
        v = np.asarray(getattr(scenario, name))
        if np.any(v <= 0):
            raise ValueError(f"Scenario.{name} must be > 0, got {v}")
    e = np.asarray(scenario.emissivity)
    if np.any((e < 0) | (e > 1)):
        raise ValueError(f"Scenario.emissivity must be within [0, 1], got {e}")


SCENARIOS = {
    # Training distribution: stock at shop temperature with modest profiles, small material and line drift.
    "train": Scenario.ranges(
        bar_temperature=(10.0, 40.0),
        profile_gradient=(-20.0, 20.0),
        profile_ripple=(0.0, 8.0),
        head_position=(0.0, 4.0),
        diameter_scale=(0.985, 1.015),
        cp_scale=(0.98, 1.02),
        efficiency_scale=(0.97, 1.03),
        emissivity=(0.7, 0.9),
        ambient_temperature=(10.0, 35.0),
        upstream_power_scale=(0.99, 1.01),
        hold_head_position=(16.0, 28.0),
    ),
    # Held out: wider everything (warmer and colder stock, stronger profiles, more drift).
    "held-out": Scenario.ranges(
        bar_temperature=(0.0, 60.0),
        profile_gradient=(-30.0, 30.0),
        profile_ripple=(0.0, 12.0),
        head_position=(0.0, 4.4),
        diameter_scale=(0.98, 1.02),
        cp_scale=(0.97, 1.03),
        efficiency_scale=(0.96, 1.04),
        emissivity=(0.6, 0.95),
        ambient_temperature=(0.0, 40.0),
        upstream_power_scale=(0.985, 1.015),
        hold_head_position=(14.0, 28.5),
    ),
    # The nominal line with no randomisation (the calibration case).
    "nominal": Scenario.fixed(),
}
# Wider physics for a policy that must hold on a line a few per cent off its twin (coil efficiency -8 to +4 %,
# stock diameter -1.5 to +3 %): the training bar conditions, a plant drawn from further around the twin.
SCENARIOS["wide"] = SCENARIOS["train"].replace(
    efficiency_scale=jnp.asarray((0.92, 1.04), jnp.float32), diameter_scale=jnp.asarray((0.985, 1.03), jnp.float32),
    emissivity=jnp.asarray((0.65, 0.9), jnp.float32))
# The training ranges with the fixed zones' converters drifting +-6 % instead of +-1 %: the bars reach zone 3 from
# 45 K below to 54 K above the target profile (bench/entry_spread.py: 10,000 episodes at the recipe; the training
# ranges alone: -32 to +36 K, held-out: -45 to +53 K), a spread of entry temperatures that the controlled zones
# must take out.  A policy trained on "train" met bars entering more than
# 41 K hot (held-out's hot corner: up to 52 K) by raising zones 4-5 in 2 of 5 seeds (docs/training.md, "Bars that
# enter hot").
SCENARIOS["upstream-drift"] = SCENARIOS["train"].replace(
    upstream_power_scale=jnp.asarray((0.94, 1.06), jnp.float32))
# The training scenario's bars (stock temperature, profile, head and hold positions) on physics that do not
# change from bar to bar: a plant with fixed hidden parameters, the case a calibration fits (bench/twin_loop.py).
SCENARIOS["stock"] = Scenario.fixed().replace(
    **{k: getattr(SCENARIOS["train"], k) for k in ("bar_temperature", "profile_gradient", "profile_ripple",
                                                   "head_position", "hold_head_position")})
# A plant that is not the controller's twin (the experiment layer puts the test plant's physics,
# jaxforge/data/lines/mismatched.toml, under it): the training ranges of the bar and the line around it.
SCENARIOS["mismatch"] = SCENARIOS["train"]


#: What "faulty" pyrometers (``EnvConfig.sensors``) do in each scenario: keyword arguments of
#: :func:`jaxforge.twin.pyrometers.make_faults`, plus ``zone_bias`` (K: one pyrometer per zone, drawn per
#: episode, off by +- this).  "mismatch" is the issue's test condition: 3 K noise, one pyrometer per zone
#: 5 K off, 1 % of the readings dropped.
SENSOR_FAULTS = {
    "train": dict(noise=3.0, zone_bias=5.0, dropout=0.01, stuck_rate=0.002),
    "held-out": dict(noise=4.0, zone_bias=6.0, dropout=0.02, stuck_rate=0.005),
    "nominal": {},
    "mismatch": dict(noise=3.0, zone_bias=5.0, dropout=0.01),
}
SENSOR_FAULTS["wide"] = SENSOR_FAULTS["train"]
SENSOR_FAULTS["stock"] = SENSOR_FAULTS["train"]
SENSOR_FAULTS["upstream-drift"] = SENSOR_FAULTS["train"]


@struct.dataclass
class Uncertainty:
    """Ranges ``(low, high)`` of the line's physics that the safety filter
    (:class:`jaxforge.env.wrappers.SafetyFilter`) must hold against: the same fields and meanings as in
    :class:`Scenario`.  In simulation the scenario's own ranges (:meth:`from_scenario`); on a real line the
    calibration's or the estimator's (``Uncertainty.ranges(efficiency_scale=(0.97, 1.04), ...)``)."""

    diameter_scale: jnp.ndarray  # x nominal bar diameter
    cp_scale: jnp.ndarray  # x the specific-heat curve
    efficiency_scale: jnp.ndarray  # x the zones' coil efficiency above the Curie point
    emissivity: jnp.ndarray  # open-air emissivity
    ambient_temperature: jnp.ndarray  # C
    upstream_power_scale: jnp.ndarray  # x the power the fixed zones marked power_drift deliver

    @staticmethod
    def from_scenario(scenario: Scenario) -> "Uncertainty":
        return Uncertainty(**{k: jnp.asarray(getattr(scenario, k), jnp.float32)
                              for k in Uncertainty.__dataclass_fields__})

    @staticmethod
    def ranges(**ranges) -> "Uncertainty":
        """The nominal line (no uncertainty) with the named ranges; ValueError for a bad range."""
        u = Uncertainty.from_scenario(Scenario.fixed()).replace(
            **{k: jnp.asarray(v, jnp.float32) for k, v in ranges.items()})
        validate_uncertainty(u)
        return u


def validate_uncertainty(u: Uncertainty) -> None:
    """ValueError naming the field if a range is not a finite ``low <= high`` pair inside the physics' domain."""
    for name in Uncertainty.__dataclass_fields__:
        v = np.asarray(getattr(u, name), dtype=np.float64)
        if v.shape[-1:] != (2,) or not np.all(np.isfinite(v)) or np.any(v[..., 0] > v[..., 1]):
            raise ValueError(f"Uncertainty.{name} must be a finite (low, high) pair with low <= high, got {v}")
        if name.endswith("_scale") and np.any(v <= 0):
            raise ValueError(f"Uncertainty.{name} must be > 0, got {v}")
    e = np.asarray(u.emissivity)
    if np.any((e < 0) | (e > 1)):
        raise ValueError(f"Uncertainty.emissivity must be within [0, 1], got {e}")


def sample(key, scenario: Scenario) -> dict:
    """One draw of every range: a dict of scalars with the field names."""
    names = list(Scenario.__dataclass_fields__)
    u = jax.random.uniform(key, (len(names),))
    out = {}
    for i, name in enumerate(names):
        lo, hi = getattr(scenario, name)[..., 0], getattr(scenario, name)[..., 1]
        out[name] = lo + (hi - lo) * u[i]
    return out
