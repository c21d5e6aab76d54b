"""What the line's pyrometers read: the bar's surface temperature under each, seen through a real sensor.

A pyrometer looks at one spot of the bar (``LineParams.pyrometer_position``).  Without faults it reads the
temperature of the segment under it, and the ambient temperature where no bar is (a hot-metal detector,
``present``, says which).  :class:`PyrometerFaults` adds what a real one does, each off at zero:

* white noise of ``noise`` K (standard deviation) on every reading;
* a fixed ``bias`` (K, one per pyrometer: a calibration error that stays);
* dropouts: with probability ``dropout`` a reading is NaN (dirty lens, steam, a lost frame);
* sticking: with probability ``stuck_rate`` per control period a pyrometer freezes at its last reading
  for ``stuck_periods`` periods on average (a hung transmitter);
* scale on the bar surface: a fraction ``scale_fraction`` of the segments carries scale whose emissivity
  is ``scale_emissivity_ratio`` times what the pyrometer is set for, so it reads low there (Wien's law at
  the pyrometer's ``wavelength``: ``1/T_read = 1/T - wavelength ln(ratio) / c2``, temperatures in K).

Everything is a pure function of a :class:`PyrometerState` (what the sensors remember: the last reading and
how long each stays stuck, the current bar's scale patches) and a PRNG key, so a plant with faulty
sensors runs under ``jit`` and ``vmap`` like the twin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

C2 = 1.4388e-2  # m K, second radiation constant
KELVIN = 273.15


@struct.dataclass
class PyrometerFaults:
    """How the line's pyrometers deviate from the truth (a pytree: vmappable, e.g. over episodes)."""

    noise: jnp.ndarray  # K, standard deviation of the white noise on each reading
    bias: jnp.ndarray  # (n_pyrometers,) K, fixed offset of each pyrometer
    dropout: jnp.ndarray  # probability that a reading is NaN
    stuck_rate: jnp.ndarray  # probability per control period that a working pyrometer freezes
    stuck_periods: jnp.ndarray  # mean number of control periods a frozen pyrometer stays frozen
    scale_fraction: jnp.ndarray  # fraction of a bar's segments covered with scale
    scale_emissivity_ratio: jnp.ndarray  # emissivity of scale / the emissivity the pyrometer is set for
    wavelength: jnp.ndarray  # m, the pyrometer's wavelength (1 um: a short-wave pyrometer)

    @staticmethod
    def none(n_pyrometers: int) -> "PyrometerFaults":
        """Perfect pyrometers."""
        return make_faults(n_pyrometers)


def make_faults(n_pyrometers: int, noise=0.0, bias=0.0, dropout=0.0, stuck_rate=0.0, stuck_periods=6.0,
                scale_fraction=0.0, scale_emissivity_ratio=0.85, wavelength=1.0e-6) -> PyrometerFaults:
    """Validated fault settings (``bias``: one value for all, or one per pyrometer).  Errors name the field."""
    bias = np.broadcast_to(np.asarray(bias, np.float64), (n_pyrometers,)) if np.ndim(bias) == 0 else \
        np.asarray(bias, np.float64)
    checks = {
        "noise": (noise, lambda v: 0 <= v <= 100, "in [0, 100] K"),
        "dropout": (dropout, lambda v: 0 <= v <= 1, "in [0, 1]"),
        "stuck_rate": (stuck_rate, lambda v: 0 <= v <= 1, "in [0, 1]"),
        "stuck_periods": (stuck_periods, lambda v: 1 <= v <= 1e6, "in [1, 1e6] control periods"),
        "scale_fraction": (scale_fraction, lambda v: 0 <= v <= 1, "in [0, 1]"),
        "scale_emissivity_ratio": (scale_emissivity_ratio, lambda v: 0.05 <= v <= 20, "in [0.05, 20]"),
        "wavelength": (wavelength, lambda v: 1e-7 <= v <= 2e-5, "in [1e-7, 2e-5] m"),
    }
    for name, (value, ok, allowed) in checks.items():
        v = float(value)
        if not (np.isfinite(v) and ok(v)):
            raise ValueError(f"PyrometerFaults.{name} must be {allowed}, got {value!r}")
    if bias.shape != (n_pyrometers,) or not np.all(np.isfinite(bias)) or np.any(np.abs(bias) > 500):
        raise ValueError(f"PyrometerFaults.bias must be one value or {n_pyrometers} values (one per pyrometer) "
                         f"within +-500 K, got {bias.tolist()}")
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return PyrometerFaults(noise=f(noise), bias=f(bias), dropout=f(dropout), stuck_rate=f(stuck_rate),
                           stuck_periods=f(stuck_periods), scale_fraction=f(scale_fraction),
                           scale_emissivity_ratio=f(scale_emissivity_ratio), wavelength=f(wavelength))


def one_biased_per_zone(key, pyrometer_zone: np.ndarray, magnitude):
    """(n_pyrometers,) K: in each zone one pyrometer (drawn at random) off by +-``magnitude`` (random sign),
    the others exact.  ``pyrometer_zone``: the zone (0-based) each pyrometer belongs to (static)."""
    pyrometer_zone = np.asarray(pyrometer_zone)
    n_zones = int(pyrometer_zone.max()) + 1
    k_pick, k_sign = jax.random.split(key)
    u = jax.random.uniform(k_pick, (pyrometer_zone.size,))
    # The pyrometer with the largest draw in its zone is the biased one.
    zone_max = jax.ops.segment_max(u, jnp.asarray(pyrometer_zone), num_segments=n_zones)
    picked = u >= zone_max[pyrometer_zone]
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (n_zones,)), 1.0, -1.0)[pyrometer_zone]
    return jnp.where(picked, sign * magnitude, 0.0).astype(jnp.float32)


@struct.dataclass
class PyrometerState:
    last: jnp.ndarray  # (n_pyrometers,) C, the last reading each pyrometer gave
    stuck_left: jnp.ndarray  # (n_pyrometers,) int32, control periods each stays frozen (0: working)
    scale: jnp.ndarray  # (n_segments,) bool, the current bar's segments with scale


def initial_state(key, faults: PyrometerFaults, n_pyrometers: int, n_segments: int, ambient=20.0) -> PyrometerState:
    """Working pyrometers reading ambient, and a new bar's scale patches."""
    return PyrometerState(last=jnp.full(n_pyrometers, ambient, jnp.float32),
                          stuck_left=jnp.zeros(n_pyrometers, jnp.int32), scale=new_bar_scale(key, faults, n_segments))


def new_bar_scale(key, faults: PyrometerFaults, n_segments: int):
    """Which segments of a new bar carry scale (each with probability ``scale_fraction``)."""
    return jax.random.uniform(key, (n_segments,)) < faults.scale_fraction


def apparent_temperature(temperature_c, emissivity_ratio, wavelength):
    """What a pyrometer set for the wrong emissivity reads (C): Wien's approximation of Planck's law."""
    t = jnp.asarray(temperature_c) + KELVIN
    return 1.0 / (1.0 / t - wavelength * jnp.log(emissivity_ratio) / C2) - KELVIN


def read(key, faults: PyrometerFaults, state: PyrometerState, temperature, present, segment, ambient):
    """One control period's readings (C, NaN for a dropout) and the sensors' new state.

    ``temperature``: (n_pyrometers,) C, the true surface temperature under each pyrometer;
    ``present``: whether a bar is under it; ``segment``: the segment index it sees (for the scale patches);
    ``ambient``: what it reads with no bar.
    """
    n = temperature.shape[-1]
    k_noise, k_drop, k_stick, k_len = jax.random.split(key, 4)
    scaled = present & state.scale[jnp.clip(segment, 0, state.scale.shape[-1] - 1)]
    seen = jnp.where(scaled, apparent_temperature(temperature, faults.scale_emissivity_ratio, faults.wavelength),
                     temperature)
    seen = jnp.where(present, seen, ambient)
    reading = seen + faults.bias + faults.noise * jax.random.normal(k_noise, (n,))
    # Sticking: a frozen pyrometer repeats its last reading; a working one may freeze now.
    frozen = state.stuck_left > 0
    freeze = ~frozen & jax.random.bernoulli(k_stick, faults.stuck_rate, (n,))
    length = jnp.ceil(-jnp.log(jax.random.uniform(k_len, (n,), minval=1e-6, maxval=1.0)) * faults.stuck_periods)
    stuck_left = jnp.where(frozen, state.stuck_left - 1, jnp.where(freeze, length.astype(jnp.int32), 0))
    reading = jnp.where(frozen | freeze, state.last, reading)
    dropped = jax.random.bernoulli(k_drop, faults.dropout, (n,))
    out = jnp.where(dropped & ~(frozen | freeze), jnp.nan, reading).astype(jnp.float32)
    last = jnp.where(jnp.isnan(out), state.last, out)
    return out, state.replace(last=last, stuck_left=stuck_left)
