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

Pure functions of arrays with the ring axis FIRST (``(n, ...)``): each ring is then a contiguous slab, and the
sweeps of the tridiagonal solve and the sums over the rings are element-wise operations XLA:CPU vectorises (the
ring axis last made the twin's radial step about twice as slow, docs/physics.md).  Nothing here knows of the
line.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxforge.physics.barrier import materialise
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


def _uniform_lookup(x, x0, step, values):
    """Linear interpolation of ``values`` (on the uniform grid ``x0 + step k``) at ``x``, held constant outside:
    an index computation and two gathers (``jnp.interp`` searches the grid, far slower on the CPU)."""
    table = jnp.asarray(values, x.dtype)
    u = jnp.clip((x - x0) / step, 0.0, len(values) - 1.000001)
    i = jnp.floor(u).astype(jnp.int32)
    return table[i] + (u - i) * (table[i + 1] - table[i])


#: :data:`RESISTIVITY_TABLE` on a uniform 10 K grid (the same piecewise-linear function: every tabulated
#: temperature is a grid point).
_RHO_T0, _RHO_STEP = 20.0, 10.0
_RHO_UNIFORM = np.interp(np.arange(_RHO_T0, RESISTIVITY_TABLE[-1, 0] + 1e-9, _RHO_STEP), RESISTIVITY_TABLE[:, 0],
                         RESISTIVITY_TABLE[:, 1])


def electrical_resistivity(temperature_c):
    """Electrical resistivity of carbon steel, ohm m (:data:`RESISTIVITY_TABLE`, linear in between, held
    constant outside)."""
    t = jnp.asarray(temperature_c)
    t = t.astype(jnp.result_type(t, float))
    return 1e-6 * _uniform_lookup(t, _RHO_T0, _RHO_STEP, _RHO_UNIFORM)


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
    t = t.astype(jnp.result_type(t, float))
    reduced = (t + KELVIN) / (curie_c + KELVIN)
    m = _uniform_lookup(reduced, 0.0, 1.0 / (len(REDUCED_TEMPERATURE) - 1), REDUCED_MAGNETISATION)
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


def ring_sum(x, weights=None):
    """Sum over the ring axis (first) of ``x`` (times ``weights`` (n,), numbers): unrolled element-wise adds.
    XLA:CPU hands a reduction over a short leading axis to a library kernel that took about 10x the time of the
    adds in the twin's step (bench/NOTES.md)."""
    terms = [x[j] if weights is None else x[j] * weights[j] for j in range(x.shape[0])]
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def ring_max(x):
    """Maximum over the ring axis (first), unrolled (as :func:`ring_sum`)."""
    out = x[0]
    for j in range(1, x.shape[0]):
        out = jnp.maximum(out, x[j])
    return out


def ring_geometry(n: int, radius, length):
    """Mass share and conduction geometry of the ``n`` rings of a segment of radius ``radius`` and length
    ``length`` (m, a scalar): ``(area_fraction (n,), conductance_per_conductivity (n - 1,))``, the latter the
    ``2 pi r_face L / dr`` (m) between neighbouring nodes, so that the conductance is ``lambda`` times it."""
    faces = ring_faces(n)
    area_fraction = faces[1:] ** 2 - faces[:-1] ** 2
    inner = jnp.asarray(faces[1:-1]) * (n - 1)  # r_face / dr, dr = R / (n - 1): the radius cancels
    return area_fraction, 2.0 * math.pi * inner * jnp.asarray(length)


def ring_power_fractions(depth, radius, n: int):
    """(n, ...) share of a segment's induced power in each ring, for a penetration depth ``depth`` (m, shape
    (...)) in a bar of radius ``radius`` (m).

    The induced power density falls off as ``exp(-2 (R - r) / delta)`` from the surface (the current density as
    ``exp(-(R - r) / delta)``: the plane-wave solution of the diffusion of the field into a conductor).  Each
    ring's share is the exact integral of that density times ``2 pi r`` over the ring, divided by the sum over
    the rings, so that the shares add up to 1 to rounding and the induced power is conserved.  The plane-wave
    profile is the large-``R / delta`` limit of the Bessel-function solution for a solid cylinder; where
    ``delta`` approaches ``R`` (above the Curie point at low frequency) it puts somewhat too little power
    near the axis (docs/physics.md)."""
    depth = jnp.asarray(depth)
    radius = jnp.asarray(radius)
    faces = ring_faces(n)
    # Depths beyond 10 R (frequencies below about 1 Hz, or a segment with no power) count as 10 R: the profile
    # is nearly flat there, and the closed form below loses its precision to cancellation for larger ones.
    depth = jnp.clip(depth, 1e-6 * radius, 10.0 * radius)
    a = 2.0 / depth  # 1/m
    # F(r) = integral of r exp(a (r - R)) dr = exp(a (r - R)) (r / a - 1 / a^2) at the faces.  The inner faces
    # are equally spaced (R - r = (n - 1/2 - k) dr), so their exponentials are powers of one: a single exp
    # and products instead of n + 1 exps (the exps were the largest cost of the twin's radial step).
    half = jnp.exp(-0.5 * a * radius / (n - 1))  # exp(-a dr / 2)
    step = half * half
    e = [None] * (n + 1)
    e[n] = jnp.ones_like(half)
    e[n - 1] = half
    for k in range(n - 2, 0, -1):
        e[k] = e[k + 1] * step
    e[0] = e[1] * half  # exp(-a R)
    inv_a = 0.5 * depth
    big_f = [e[k] * (float(faces[k]) * radius - inv_a) * inv_a for k in range(n + 1)]
    share = jnp.stack([big_f[k + 1] - big_f[k] for k in range(n)])
    return share * (1.0 / ring_sum(share))


def induce_and_conduct(temperature_c, heat_capacity, share, gain_below, gain_above, loss, conductance, curie_c, dt):
    """One implicit (backward Euler, linearised) step of conduction between the rings of a segment, with the
    induced power switching at the Curie point of the surface: ``gain_below`` (W) while the surface is below
    ``curie_c``, ``gain_above`` above it, shared over the rings by ``share`` (n, ...); ``loss`` (W) leaves the
    surface ring.  ``temperature_c`` (n, ...) at the start of the step, ``heat_capacity`` (n, ...) J/K of each
    ring (its mass times the specific heat at that temperature), ``conductance`` (n - 1, ...) W/K between
    neighbouring nodes.  The temperature change ``y`` solves ``C y / dt = source + div(G grad(T + y))``, a
    symmetric diagonally dominant tridiagonal system (Thomas, stable without pivoting); unconditionally stable.
    The heat each ring gains is ``dt (source + inflow)`` with the inflow from the new temperatures' fluxes, so the
    rings' heat adds up to ``dt * sum(source)`` whatever the solver's rounding; the caller adds ``heat / mass``
    to the enthalpy, so the step conserves energy exactly although ``T(h)`` is linearised on the specific heat
    at the start of the step.

    The new temperatures are linear in the induced power ``P``: ``T(P) = T_0 + P T_1`` (two right-hand sides of
    one tridiagonal system).  The step takes the power of the side the surface starts on, unless that takes the
    surface across the Curie point; then the step splits, by the linear estimate of when the surface crosses,
    into that power and the far side's; and if the far side's power would bring the surface back (the surface
    is held at the Curie point, as the lumped twin's exact integration holds a segment there), the power is the
    one that ends the step with the surface exactly at the Curie point, between the two.  Without this a switch
    on the start-of-step surface temperature chatters around the Curie point and the exit temperatures depend
    on the ring width and the time step by several K (docs/physics.md).

    Ring by ring (lists of ``(...)`` arrays, one stack at the end): as stacked ``(n, ...)`` arrays XLA:CPU
    fused the forward sweep into each ring's output and redid it for every ring, and the Curie decision with it;
    the decision (one value per segment) and each ring's solution are held in memory (``materialise``), and the
    two right-hand sides' back-substitutions are one, at the chosen power (``T(P)`` is linear in ``P``)
    (bench/NOTES.md, "The radial model").

    Returns ``(heat, gain)``: the heat (J) each ring gains (conserving energy, above), and
    the induced power (W) the step used.
    """
    n = temperature_c.shape[0]
    t = [temperature_c[j] for j in range(n)]
    g = [conductance[j] for j in range(n - 1)]  # W/K between node j and node j + 1
    src = [share[j] for j in range(n)]

    def inflow(temp):
        """W into each node by conduction from its neighbours at temperatures ``temp``."""
        flow = [g[j] * (temp[j + 1] - temp[j]) for j in range(n - 1)]  # from node j + 1 into node j
        return [(flow[j] if j < n - 1 else 0.0) - (flow[j - 1] if j > 0 else 0.0) for j in range(n)]

    # The tridiagonal system (C / dt + G) y = rhs, its forward sweep (Thomas) for both right-hand sides: no
    # induction (conduction at the start temperatures, the surface's loss) and one watt shared by ``share``.
    lower = [None] + [-g[j - 1] for j in range(1, n)]
    upper = [-g[j] for j in range(n - 1)] + [None]
    diag = [heat_capacity[j] / dt + (g[j - 1] if j > 0 else 0.0) + (g[j] if j < n - 1 else 0.0) for j in range(n)]
    base = inflow(t)
    base[-1] = base[-1] - loss
    inv = 1.0 / diag[0]
    c_prime = [upper[0] * inv]
    d0, d1 = [base[0] * inv], [src[0] * inv]
    for j in range(1, n):
        inv = 1.0 / (diag[j] - lower[j] * c_prime[j - 1])  # one division per row
        c_prime.append(upper[j] * inv if j < n - 1 else None)
        d0.append((base[j] - lower[j] * d0[j - 1]) * inv)
        d1.append((src[j] - lower[j] * d1[j - 1]) * inv)
    surface0 = t[-1] + d0[-1]  # surface at the end of the step without induction
    per_watt = jnp.maximum(d1[-1], 1e-30)  # K per W of induced power (> 0: the system is an M-matrix)
    below = t[-1] < curie_c
    first = jnp.where(below, gain_below, gain_above)
    other = jnp.where(below, gain_above, gain_below)
    end_first = surface0 + first * per_watt
    crosses = jnp.where(below, end_first > curie_c, end_first < curie_c)
    travel = end_first - t[-1]
    before = jnp.clip((curie_c - t[-1]) / jnp.where(travel == 0, 1.0, travel), 0.0, 1.0)
    split = before * first + (1.0 - before) * other
    end_split = surface0 + split * per_watt
    held = jnp.where(below, end_split < curie_c, end_split > curie_c)
    # Between the two powers (it is, up to rounding; and 0 where the segment gets no power at all).
    hold = jnp.clip((curie_c - surface0) / per_watt, jnp.minimum(first, other), jnp.maximum(first, other))
    gain = materialise(jnp.where(crosses, jnp.where(held, hold, split), first))
    # Back-substitution of d0 + gain d1: the new temperatures at that power, each ring's held in memory (else
    # the stacked heat below recomputes the chain from the surface for every ring).
    x = [None] * n
    x[n - 1] = d0[n - 1] + gain * d1[n - 1]
    for j in range(n - 2, -1, -1):
        x[j] = materialise(d0[j] + gain * d1[j] - c_prime[j] * x[j + 1])
    q = inflow([t[j] + x[j] for j in range(n)])
    heat = [dt * (gain * src[j] + q[j]) for j in range(n)]
    heat[-1] = heat[-1] - dt * loss
    return jnp.stack(heat), gain
