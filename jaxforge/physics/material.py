"""Thermal properties of carbon steel (EN 1993-1-2) and the enthalpy tables the twin steps on.

The specific heat of carbon steel has a sharp peak near 735 C (the magnetic / eutectoid transformation).
Stepping temperature with ``dT = q / (m c(T))`` makes that peak stiff; stepping the specific enthalpy
``h`` instead and reading ``T(h)`` back from a table conserves energy exactly and is not stiff.

Pure functions of arrays only: no state, no line geometry.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

#: Stefan-Boltzmann constant, W / m^2 / K^4.
STEFAN_BOLTZMANN = 5.670374419e-8
#: Offset from degrees Celsius to kelvin.
KELVIN = 273.15

#: Temperature range covered by the enthalpy tables, C.  Below 0 C or above 1500 C the tables
#: extrapolate with the end values of c (the twin never gets there in valid operation).
TABLE_T_MIN = 0.0
TABLE_T_MAX = 1500.0
#: Table sizes: h(T) on a uniform grid in T (0.1 K steps), T(h) on a uniform grid in h, so that either
#: look-up is an index computation and two gathers.
_N_T = 15001
_N_H = 8192


def specific_heat_en1993(temperature_c: np.ndarray) -> np.ndarray:
    """Specific heat of carbon steel, J/kg/K, EN 1993-1-2 section 3.4.1.2 (temperature in C).

    Valid 20-1200 C in the standard; below 20 C the cubic is used as is, above 1200 C the 650 J/kg/K
    plateau is kept.
    """
    t = np.asarray(temperature_c, dtype=np.float64)
    cubic = 425.0 + 0.773 * t - 1.69e-3 * t**2 + 2.22e-6 * t**3
    rising = 666.0 + 13002.0 / (738.0 - np.minimum(t, 737.999))
    falling = 545.0 + 17820.0 / (np.maximum(t, 731.001) - 731.0)
    return np.where(t < 600.0, cubic, np.where(t < 735.0, rising, np.where(t < 900.0, falling, 650.0)))


def _enthalpy_reference_table() -> tuple[np.ndarray, np.ndarray]:
    """Specific enthalpy h(T) relative to 0 C on a fine uniform temperature grid (float64)."""
    t = np.linspace(TABLE_T_MIN, TABLE_T_MAX, _N_T)
    # Integrate c on a finer grid than the table (Simpson on each interval) because of the peak.
    mid = 0.5 * (t[1:] + t[:-1])
    c_lo, c_mid, c_hi = specific_heat_en1993(t[:-1]), specific_heat_en1993(mid), specific_heat_en1993(t[1:])
    dh = (t[1:] - t[:-1]) * (c_lo + 4.0 * c_mid + c_hi) / 6.0
    h = np.concatenate([[0.0], np.cumsum(dh)])
    return t, h


_T_GRID, _H_OF_T = _enthalpy_reference_table()
H_MAX = float(_H_OF_T[-1])
C_LOW = float(specific_heat_en1993(TABLE_T_MIN))
C_HIGH = float(specific_heat_en1993(TABLE_T_MAX))
_H_UNIFORM = np.linspace(0.0, H_MAX, _N_H)
_T_OF_H_UNIFORM = np.interp(_H_UNIFORM, _H_OF_T, _T_GRID)
_DH_UNIFORM = H_MAX / (_N_H - 1)
_DT_UNIFORM = (TABLE_T_MAX - TABLE_T_MIN) / (_N_T - 1)


def enthalpy_numpy(temperature_c, cp_scale=1.0):
    """Reference (float64 numpy) specific enthalpy, J/kg relative to 0 C, of a temperature in C."""
    t = np.asarray(temperature_c, dtype=np.float64)
    h = np.interp(t, _T_GRID, _H_OF_T)
    h = np.where(t < TABLE_T_MIN, (t - TABLE_T_MIN) * C_LOW, h)
    h = np.where(t > TABLE_T_MAX, H_MAX + (t - TABLE_T_MAX) * C_HIGH, h)
    return cp_scale * h


def temperature_numpy(enthalpy, cp_scale=1.0):
    """Reference (float64 numpy) inverse of :func:`enthalpy_numpy`, on the T(h) table of :func:`temperature`."""
    h = np.asarray(enthalpy, dtype=np.float64) / cp_scale
    t = np.interp(h, _H_UNIFORM, _T_OF_H_UNIFORM)
    t = np.where(h < 0.0, TABLE_T_MIN + h / C_LOW, t)
    return np.where(h > H_MAX, TABLE_T_MAX + (h - H_MAX) / C_HIGH, t)


def temperature_and_heat_capacity(specific_enthalpy: jnp.ndarray, cp_scale=1.0):
    """:func:`temperature` of a specific enthalpy and the specific heat (J/kg/K) there, the latter the slope
    of the same table (the secant ``dh / dT`` over its interval), from the same index and gathers."""
    h = jnp.asarray(specific_enthalpy) / cp_scale
    dtype = h.dtype
    table = jnp.asarray(_T_OF_H_UNIFORM, dtype)
    u = jnp.clip(h / _DH_UNIFORM, 0.0, _N_H - 1.000001)
    i = jnp.floor(u).astype(jnp.int32)
    frac = u - i
    lo, hi = table[i], table[i + 1]
    t = lo + frac * (hi - lo)
    t = jnp.where(h < 0.0, TABLE_T_MIN + h / C_LOW, t)
    t = jnp.where(h > H_MAX, TABLE_T_MAX + (h - H_MAX) / C_HIGH, t)
    c = jnp.where(h < 0.0, C_LOW, jnp.where(h > H_MAX, C_HIGH, _DH_UNIFORM / jnp.maximum(hi - lo, 1e-9)))
    return t, cp_scale * c


def enthalpy(temperature_c: jnp.ndarray, cp_scale=1.0) -> jnp.ndarray:
    """Specific enthalpy, J/kg relative to 0 C, of a temperature in C.

    ``cp_scale`` scales the whole specific-heat curve (a material parameter for domain randomisation).
    The table is uniform in T, so the look-up is an index computation and two gathers (it runs at every
    reset, which the env's auto-reset computes at every step).
    """
    t = jnp.asarray(temperature_c)
    dtype = jnp.result_type(t, float)
    t = t.astype(dtype)
    table = jnp.asarray(_H_OF_T, dtype)
    u = jnp.clip((t - TABLE_T_MIN) / _DT_UNIFORM, 0.0, _N_T - 1.000001)
    i = jnp.floor(u).astype(jnp.int32)
    frac = u - i
    h = table[i] + frac * (table[i + 1] - table[i])
    h = jnp.where(t < TABLE_T_MIN, (t - TABLE_T_MIN) * C_LOW, h)
    h = jnp.where(t > TABLE_T_MAX, H_MAX + (t - TABLE_T_MAX) * C_HIGH, h)
    return cp_scale * h


def temperature(specific_enthalpy: jnp.ndarray, cp_scale=1.0) -> jnp.ndarray:
    """Temperature in C of a specific enthalpy (J/kg): the inverse of :func:`enthalpy`.

    Hot path: the table is uniform in h, so the look-up is an index computation and two gathers.
    """
    h = jnp.asarray(specific_enthalpy) / cp_scale
    dtype = h.dtype
    table = jnp.asarray(_T_OF_H_UNIFORM, dtype)
    u = jnp.clip(h / _DH_UNIFORM, 0.0, _N_H - 1.000001)
    i = jnp.floor(u).astype(jnp.int32)
    frac = u - i
    t = table[i] + frac * (table[i + 1] - table[i])
    t = jnp.where(h < 0.0, TABLE_T_MIN + h / C_LOW, t)
    return jnp.where(h > H_MAX, TABLE_T_MAX + (h - H_MAX) / C_HIGH, t)
