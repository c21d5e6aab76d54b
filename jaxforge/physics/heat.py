"""Heat sources and losses of a 1-D lumped bar segment, as pure functions of arrays.

Everything here works on one bar's segments (arrays over segments) and knows nothing of movement,
zones or episodes; the twin composes these functions into its step.

Conventions: temperatures in C, lengths in m, powers in W, specific enthalpy in J/kg.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxforge.physics.material import KELVIN, STEFAN_BOLTZMANN


def coil_amounts_per_segment(edges, coil_start, coil_end, densities):
    """Amounts of zone-distributed quantities falling on each segment between consecutive ``edges``.

    ``coil_start``/``coil_end`` (``(..., n_zones, coils_per_zone)``) are the coils of each zone, and
    ``densities`` (``(..., n_zones, n_quantities)``) what each zone puts on a metre of its coils (a power
    in W/m, a k-weighted power, or 1 to measure coverage).  The amount of quantity ``q`` on segment ``i``
    is ``sum_j q_zone(j) * o_ij``, with ``o_ij`` the length of coil ``j`` under the segment: the overlap
    formula of the physics notes, exact for any segment length.  Returns a tuple of ``n_quantities``
    arrays ``(..., n_segments)``.

    Computed from the coverage ``C_z(x) = sum_{j in z} clip(x - a_j, 0, L_j)`` (the length of zone
    ``z``'s coils upstream of ``x``) at the edges: its difference at consecutive edges is zone ``z``'s
    coil length under each segment, and the quantities are weighted sums of those over the zones.  The
    loops over zones and coils are unrolled (the counts are static): a pass over the edges, no
    (segments x coils) overlap matrix and no search over sorted coil edges.

    The coverage goes through a product with the identity over the zones.  It changes no value; it makes
    XLA:CPU compute the 20-coil sum once and write it to memory.  Without it the sum is fused into every
    consumer of the amounts (the twin's heat balance reads them in several fusions) and computed once in
    each.  A loop over the sub-steps would keep the sum apart too, but XLA:CPU stops vectorising its body
    at three sub-steps (bench/NOTES.md).
    """
    edges = jnp.asarray(edges)
    n_zones = coil_start.shape[-2]
    length = coil_end - coil_start
    covered = []
    for z in range(n_zones):
        c = jnp.zeros_like(edges)
        for j in range(coil_start.shape[-1]):
            c = c + jnp.clip(edges - coil_start[..., z, j, None], 0.0, length[..., z, j, None])
        covered.append(c)
    covered = jnp.einsum("z...,zy->y...", jnp.stack(covered), jnp.eye(n_zones, dtype=edges.dtype))
    under = covered[:, ..., 1:] - covered[:, ..., :-1]  # (n_zones, ..., n_segments)
    return tuple(sum(under[z] * densities[..., z, q, None] for z in range(n_zones))
                 for q in range(densities.shape[-1]))


def convective_loss(temperature_c, ambient_c, area, coefficient, exponent):
    """Free convection ``A * h * (Ts - Ta)^n`` in W (paper eq. 2; h = 1.86, n = 1.33 from Rudnev).

    The power is taken as ``exp(n log |dT|)`` because XLA's general ``pow`` handles any base and any
    exponent element by element and is slower (bench/NOTES.md); the values agree with the power law to
    1e-6 relative.  The inner ``where`` keeps the gradient finite at ``dT = 0``.
    """
    dt = temperature_c - ambient_c
    mag = jnp.abs(dt)
    warm = mag > 0
    power = jnp.where(warm, jnp.exp(exponent * jnp.log(jnp.where(warm, mag, 1.0))), 0.0)
    return area * coefficient * jnp.sign(dt) * power


def radiative_loss(temperature_c, ambient_c, area, emissivity):
    """Net grey-body radiation ``A * sigma * eps * (Ts^4 - Ta^4)`` in W (paper eq. 3, temperatures in K)."""
    ts = temperature_c + KELVIN
    ta = ambient_c + KELVIN
    return area * STEFAN_BOLTZMANN * emissivity * (ts**4 - ta**4)


def above_curie_weight(temperature_c, curie_c, width_c):
    """Logistic weight (0 below, 1 above) of the efficiency above the Curie point, width ``width_c``."""
    s = jnp.clip((temperature_c - curie_c) / jnp.maximum(width_c, 1e-6), -60.0, 60.0)
    return 1.0 / (1.0 + jnp.exp(-s))


def advance_across_curie(h, h_curie, rate_below, rate_above, dt):
    """Exact integration of ``dh/dt = rate_below if h < h_curie else rate_above`` over ``dt``.

    The rates (W/kg) are held constant over the step (losses at the start-of-step temperature), so
    the only non-smooth part is the jump of the efficiency at the Curie point.  Integrating across it
    exactly, instead of switching on the start-of-step temperature, keeps the exit temperature
    independent of the step size.  When the rate on the far side pushes back (the bar is held at the
    Curie point: more loss above it than gain), the enthalpy stays at ``h_curie``.

    Returns ``(h_new, time_below, time_above, held_time)``: the new enthalpy, and how the step's ``dt``
    splits into time below the Curie point, time above it and time held at it (the three add up to
    ``dt``), from which the caller computes the energy absorbed: the gain below the Curie point times
    ``time_below``, the gain above it times ``time_above``, and the losses times ``held_time`` (while held,
    the absorbed power exactly balances the losses).
    """
    below = h < h_curie
    rate_now = jnp.where(below, rate_below, rate_above)
    rate_next = jnp.where(below, rate_above, rate_below)
    h_free = h + rate_now * dt
    crosses = jnp.where(below, h_free > h_curie, h_free < h_curie)
    safe_rate = jnp.where(rate_now == 0.0, 1.0, rate_now)
    t_cross = jnp.clip((h_curie - h) / safe_rate, 0.0, dt)
    held = jnp.where(below, rate_next <= 0.0, rate_next >= 0.0)
    h_crossed = jnp.where(held, h_curie, h_curie + rate_next * (dt - t_cross))
    h_new = jnp.where(crosses, h_crossed, h_free)
    # The split of dt for the energy account: the time before the crossing (or all of dt) on the starting
    # side, then, after a crossing, either held at the Curie point or moving on the far side.
    time_first = jnp.where(crosses, t_cross, dt)
    time_rest = dt - time_first
    held_time = jnp.where(crosses & held, time_rest, 0.0)
    moving_rest = time_rest - held_time
    time_below = jnp.where(below, time_first, moving_rest)
    time_above = jnp.where(below, moving_rest, time_first)
    return h_new, time_below, time_above, held_time
