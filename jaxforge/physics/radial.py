"""Heat conduction across the bar and the depth induction puts its power at: the radial model of a segment.

A segment of the bar is split into ``n`` rings by a vertex-centred finite volume in r: node ``j`` sits at
``r_j = j R / (n - 1)`` (node 0 on the axis: the core, node ``n - 1`` on the surface), and its ring runs
between the midpoints to its neighbours (the core a disc of radius ``R / (2 (n - 1))``, the surface ring a
half-width annulus).  The surface node's temperature is then the surface temperature the pyrometers see,
and the core node's the temperature on the axis, both to second order in the ring width.

Material functions (all carbon steel, temperatures in C):

* thermal conductivity: EN 1993-1-2 section 3.4.1.3;
* electrical resistivity: the tabulated values of :data:`RESISTIVITY_TABLE` (0.23 % C steel, BISRA);
* relative permeability: ``1 + (mu_r0 - 1) m(T / T_Curie)`` with ``m`` the reduced saturation magnetisation of
  the mean-field (Weiss) model, which falls to 0 at the Curie point; at the field strengths of an induction
  coil the steel is saturated, so ``B = mu_0 H + J_s(T)`` and ``mu_r - 1`` is proportional to ``J_s(T)``.

Pure functions of arrays (the ring axis last); nothing here knows of the line.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxforge.physics.material import KELVIN

#: Permeability of free space, H/m.
MU_0 = 4.0e-7 * math.pi

#: Electrical resistivity of a carbon steel (0.23 % C), C -> micro-ohm m, from the BISRA tables ("Physical
#: constants of some commercial steels at elevated temperatures", British Iron and Steel Research
#: Association, Butterworths 1953), as reproduced in the induction-heating literature; interpolated linearly,
#: held constant outside the table.  The slope changes at the Curie point (the magnetic contribution ends)
#: and the resistivity of austenite rises slowly above it.
RESISTIVITY_TABLE = np.array([
    (20.0, 0.169), (100.0, 0.219), (200.0, 0.292), (300.0, 0.381), (400.0, 0.487), (500.0, 0.612),
    (600.0, 0.758), (700.0, 0.925), (800.0, 1.094), (900.0, 1.135), (1000.0, 1.167), (1100.0, 1.194),
    (1200.0, 1.219), (1300.0, 1.239),
])


def thermal_conductivity_en1993(temperature_c):
    """Thermal conductivity of carbon steel, W/m/K, EN 1993-1-2 section 3.4.1.3: ``54 - 3.33e-2 T`` from 20
    to 800 C, 27.3 above (the linear branch is used as is below 20 C)."""
    t = jnp.asarray(temperature_c)
    return jnp.where(t < 800.0, 54.0 - 3.33e-2 * t, 27.3)


def specific_heat(temperature_c, cp_scale=1.0):
    """EN 1993-1-2 specific heat (J/kg/K, times ``cp_scale``) as a JAX function: the slope ``dh/dT`` of
    :func:`jaxforge.physics.enthalpy` away from the table's ends (the implicit radial step linearises on it)."""
    t = jnp.clip(jnp.asarray(temperature_c), 0.0, 1500.0)
    cubic = 425.0 + 0.773 * t - 1.69e-3 * t**2 + 2.22e-6 * t**3
    rising = 666.0 + 13002.0 / (738.0 - jnp.minimum(t, 737.999))
    falling = 545.0 + 17820.0 / (jnp.maximum(t, 731.001) - 731.0)
    c = jnp.where(t < 600.0, cubic, jnp.where(t < 735.0, rising, jnp.where(t < 900.0, falling, 650.0)))
    return cp_scale * c


def electrical_resistivity(temperature_c):
    """Electrical resistivity of carbon steel, ohm m (:data:`RESISTIVITY_TABLE`)."""
    t = jnp.asarray(temperature_c)
    table = RESISTIVITY_TABLE.astype(np.float64)
    return 1e-6 * jnp.interp(t, jnp.asarray(table[:, 0], t.dtype), jnp.asarray(table[:, 1], t.dtype))


def _mean_field_magnetisation(n: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """Reduced saturation magnetisation ``m(t)`` of the Weiss mean-field model (spin 1/2): the positive root of
    ``m = tanh(m / t)`` for ``t = T / T_Curie`` (absolute temperatures) in [0, 1], 0 at and above 1."""
    t = np.linspace(0.0, 1.0, n)
    m = np.ones_like(t)
    inner = t[1:-1]
    mm = np.ones_like(inner)
    for _ in range(200):  # Newton on f(m) = m - tanh(m / t), started at 1 (monotone convergence)
        th = np.tanh(mm / inner)
        f = mm - th
        df = 1.0 - (1.0 - th**2) / inner
        mm = np.clip(mm - f / df, 1e-12, 1.0)
    m[1:-1] = mm
    m[-1] = 0.0
    return t, m


REDUCED_TEMPERATURE, REDUCED_MAGNETISATION = _mean_field_magnetisation()


def relative_permeability(temperature_c, permeability_cold, curie_c):
    """Relative permeability of carbon steel at the field strength of an induction coil:
    ``1 + (mu_r0 - 1) m(T / T_Curie)`` (temperatures in K inside ``m``), ``mu_r0`` the cold value; exactly 1 at
    and above the Curie point."""
    t = jnp.asarray(temperature_c)
    reduced = jnp.clip((t + KELVIN) / (curie_c + KELVIN), 0.0, 1.0)
    m = jnp.interp(reduced, jnp.asarray(REDUCED_TEMPERATURE, t.dtype), jnp.asarray(REDUCED_MAGNETISATION, t.dtype))
    return 1.0 + (permeability_cold - 1.0) * m


def skin_depth(resistivity, permeability, frequency):
    """Electromagnetic penetration depth, m: ``sqrt(rho / (pi f mu_0 mu_r))`` (= 503 sqrt(rho / (mu_r f)))."""
    return jnp.sqrt(resistivity / (math.pi * MU_0 * permeability * jnp.maximum(frequency, 1e-9)))


def ring_faces(n: int) -> np.ndarray:
    """(n + 1,) radii of the ring boundaries as fractions of the bar radius: 0, the midpoints between the
    nodes ``j / (n - 1)``, and 1 (``n >= 2``)."""
    if n < 2:
        raise ValueError(f"a radial model needs n_radial >= 2 rings, got {n}")
    nodes = np.arange(n) / (n - 1)
    return np.concatenate([[0.0], 0.5 * (nodes[1:] + nodes[:-1]), [1.0]])


def ring_area_fractions(n: int) -> np.ndarray:
    """(n,) share of the cross-section in each ring (they add up to 1)."""
    f = ring_faces(n)
    return f[1:] ** 2 - f[:-1] ** 2


def ring_geometry(n: int, radius, length):
    """Mass share and conduction geometry of the ``n`` rings of a segment of radius ``radius`` and length
    ``length`` (m): ``(area_fraction (n,), conductance_per_conductivity (..., n - 1))``, the latter the
    ``2 pi r_face L / dr`` (m) between neighbouring nodes, so that the conductance is ``lambda`` times it."""
    faces = ring_faces(n)
    area_fraction = faces[1:] ** 2 - faces[:-1] ** 2
    inner = jnp.asarray(faces[1:-1]) * (n - 1)  # r_face / dr, dr = R / (n - 1): the radius cancels
    return area_fraction, 2.0 * math.pi * inner * jnp.asarray(length)[..., None]


def ring_power_fractions(depth, radius, n: int):
    """(..., n) share of a segment's induced power in each ring, for a penetration depth ``depth`` (m, shape
    (...)) in a bar of radius ``radius`` (m).

    The induced power density falls off as ``exp(-2 (R - r) / delta)`` from the surface (the current density as
    ``exp(-(R - r) / delta)``: the plane-wave solution of the diffusion of the field into a conductor).  Each
    ring's share is the exact integral of that density times ``2 pi r`` over the ring, divided by the sum over
    the rings, so that the shares add up to 1 to rounding and the induced power is conserved.  The plane-wave
    profile is the large-``R / delta`` limit of the Bessel-function solution for a solid cylinder; where
    ``delta`` approaches ``R`` (above the Curie point at low frequency) it puts somewhat too little power
    near the axis (docs/physics.md)."""
    faces = jnp.asarray(ring_faces(n), jnp.result_type(depth, float)) * radius[..., None]
    a = 2.0 / jnp.maximum(depth, 1e-6 * radius)[..., None]  # 1/m
    # F(r) = integral of r exp(a (r - R)) dr = exp(a (r - R)) (r / a - 1 / a^2)
    big_f = jnp.exp(a * (faces - radius[..., None])) * (faces / a - 1.0 / a**2)
    share = big_f[..., 1:] - big_f[..., :-1]
    return share / jnp.sum(share, axis=-1, keepdims=True)


def solve_tridiagonal(lower, diag, upper, rhs):
    """Thomas algorithm over the last axis (length ``n``, static, unrolled): solves ``lower_j x_{j-1} + diag_j
    x_j + upper_j x_{j+1} = rhs_j`` (``lower_0`` and ``upper_{n-1}`` are ignored).  Stable without pivoting for
    the diagonally dominant systems of the implicit conduction step."""
    n = diag.shape[-1]
    c_prime = [upper[..., 0] / diag[..., 0]]
    d_prime = [rhs[..., 0] / diag[..., 0]]
    for j in range(1, n):
        denom = diag[..., j] - lower[..., j] * c_prime[j - 1]
        c_prime.append(upper[..., j] / denom if j < n - 1 else jnp.zeros_like(denom))
        d_prime.append((rhs[..., j] - lower[..., j] * d_prime[j - 1]) / denom)
    x = [None] * n
    x[n - 1] = d_prime[n - 1]
    for j in range(n - 2, -1, -1):
        x[j] = d_prime[j] - c_prime[j] * x[j + 1]
    return jnp.stack(x, axis=-1)


def conduct_radially(temperature_c, heat_capacity, source, conductance, dt):
    """One implicit (backward Euler, linearised) step of conduction between the rings of a segment.

    ``temperature_c`` (..., n) at the start of the step, ``heat_capacity`` (..., n) J/K of each ring (its mass
    times the specific heat at that temperature), ``source`` (..., n) W put into each ring over the step
    (induced power minus the surface losses on the outer ring), ``conductance`` (..., n - 1) W/K between
    neighbouring nodes.  The temperature change ``y`` solves ``C y / dt = source + div(G grad(T + y))``, a
    symmetric diagonally dominant tridiagonal system; unconditionally stable.

    Returns ``(heat, flow)``: the heat (J) each ring gains over the step, ``dt (source + inflow)``, with the
    inflow computed from the new temperatures' fluxes, so that the heat of the rings adds up to ``dt *
    sum(source)`` whatever the solver's rounding (conduction only moves heat between rings); and the flow
    (W, (..., n - 1)) from each node to the one inside it.  The caller adds ``heat / mass`` to the enthalpy,
    so the step conserves energy exactly even though ``T(h)`` is linearised on the specific heat at the start
    of the step.
    """
    g = conductance
    zero = jnp.zeros_like(g[..., :1])
    g_in = jnp.concatenate([zero, g], -1)  # to the node inside (none for the core)
    g_out = jnp.concatenate([g, zero], -1)  # to the node outside (none for the surface)
    t = temperature_c
    flow = g * (t[..., 1:] - t[..., :-1])  # W from node j+1 to node j at the start-of-step temperatures
    inflow = jnp.concatenate([flow, zero], -1) - jnp.concatenate([zero, flow], -1)
    y = solve_tridiagonal(-g_in, heat_capacity / dt + g_in + g_out, -g_out, source + inflow)
    t_new = t + y
    flow = g * (t_new[..., 1:] - t_new[..., :-1])
    inflow = jnp.concatenate([flow, zero], -1) - jnp.concatenate([zero, flow], -1)
    return dt * (source + inflow), flow
