"""Heat sources and losses of a 1-D lumped bar segment, as pure functions of arrays.

Everything here works on one bar's segments (arrays over segments) and knows nothing of movement,
zones or episodes; the twin composes these functions into its step.

Conventions: temperatures in C, lengths in m, powers in W, specific enthalpy in J/kg.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxforge.physics.material import KELVIN, STEFAN_BOLTZMANN


def cumulative_along_line(x, knot_positions, knot_values):
    """Piecewise-linear cumulative quantity along the line, evaluated at positions ``x``.

    ``knot_positions`` are the sorted coil start/end positions ``[a_0, b_0, a_1, b_1, ...]`` and
    ``knot_values`` the cumulative quantity there (e.g. the power of all coils upstream).  Left of the
    first knot the value is 0, right of the last it is the total.
    """
    return jnp.interp(x, knot_positions, knot_values, left=0.0, right=knot_values[-1])


def coil_knots(coil_start, coil_end, coil_quantity):
    """Knots for :func:`cumulative_along_line` of a quantity spread uniformly over each coil.

    Coil ``j`` spans ``[coil_start[j], coil_end[j]]`` and carries ``coil_quantity[j]`` (a power in W, or
    its length to measure coverage).  The cumulative function rises linearly by ``coil_quantity[j]``
    across coil ``j`` and is flat in the gaps, so the amount falling on a segment ``[x, x + dx]`` is
    ``F(x + dx) - F(x)``: the overlap formula ``sum_j q_j * o_ij / L_j`` of the physics notes, exact for any
    segment length.
    """
    positions = jnp.stack([coil_start, coil_end], axis=-1).reshape(-1)
    upstream = jnp.cumsum(coil_quantity) - coil_quantity
    values = jnp.stack([upstream, upstream + coil_quantity], axis=-1).reshape(-1)
    return positions, values


def per_segment(edges, knot_positions, knot_values):
    """Amount of a coil-distributed quantity falling on each segment between consecutive ``edges``."""
    cumulative = cumulative_along_line(edges, knot_positions, knot_values)
    return jnp.diff(cumulative, axis=-1)


def segment_coil_overlap(edges, coil_start, coil_end):
    """Length (m) of coil ``j`` covered by segment ``i``: ``(..., n_segments, n_coils)``.

    ``edges`` are the ``n_segments + 1`` segment edges along the line.  Dense (every segment against every
    coil) rather than a search over sorted knots: on a CPU the clip-and-subtract vectorises over segments,
    coils and environments, where a binary search is a chain of gathers.  Gives the same amounts as
    :func:`per_segment` with :func:`coil_knots` (``per_segment`` of a coil quantity ``q`` is
    ``overlap @ (q / coil_length)``).
    """
    covered = jnp.clip(edges[..., :, None] - coil_start, 0.0, coil_end - coil_start)
    return covered[..., 1:, :] - covered[..., :-1, :]


def convective_loss(temperature_c, ambient_c, area, coefficient, exponent):
    """Free convection ``A * h * (Ts - Ta)^n`` in W (paper eq. 2; h = 1.86, n = 1.33 from Rudnev)."""
    dt = temperature_c - ambient_c
    return area * coefficient * jnp.sign(dt) * jnp.abs(dt) ** exponent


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

    Returns ``(h_new, time_below)``: the new enthalpy and the time spent below the Curie point, from
    which the caller computes the energy absorbed.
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
    # Time below the Curie point, for the energy account.  While held at the Curie point the
    # absorbed power exactly balances the losses; the caller handles that via `held_time`.
    time_first = jnp.where(crosses, t_cross, dt)
    time_rest = dt - time_first
    held_time = jnp.where(crosses & held, time_rest, 0.0)
    moving_rest = time_rest - held_time
    time_below = jnp.where(below, time_first, moving_rest)
    time_above = jnp.where(below, moving_rest, time_first)
    return h_new, time_below, time_above, held_time
