"""Figures of one simulated episode: temperature over position and time, with the zones marked.

Needs matplotlib (the ``plot`` extra).  Takes plain numpy arrays from a history; no JAX here.
"""

from __future__ import annotations

import numpy as np

from jaxforge.twin.spec import SPEC

ZONE_COLOURS = ("#f4d8a0", "#f2b880", "#c6dbef", "#9ecae1", "#6baed6")


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("plots need matplotlib: pip install 'jaxforge[plot]'") from err
    return plt


def mark_zones(ax, coil_start, coil_end, coils_per_zone, vertical=True, label=True):
    """Shade each zone's coils on an axis whose x (or y) is the position along the line."""
    for j, (a, b) in enumerate(zip(coil_start, coil_end)):
        zone = j // coils_per_zone
        span = ax.axvspan if vertical else ax.axhspan
        span(a, b, color=ZONE_COLOURS[zone % len(ZONE_COLOURS)], alpha=0.35, lw=0,
             label=f"zone {zone + 1}" if label and j % coils_per_zone == 0 else None)


def plot_position_time(path, times, centres, temperatures, coil_start, coil_end, line_length,
                       coils_per_zone=4, title=None):
    """Save a two-panel figure: temperature of every segment over (position, time), and profiles.

    ``times`` (n_steps,), ``centres`` and ``temperatures`` (n_steps, n_pieces): the positions (m) and
    temperatures (C) of all segments at each recorded step.
    """
    plt = _pyplot()
    times = np.asarray(times)
    centres = np.asarray(centres).reshape(len(times), -1)
    temperatures = np.asarray(temperatures).reshape(len(times), -1)
    inside = (centres >= 0) & (centres <= line_length)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 8), sharex=True, layout="constrained", gridspec_kw={"height_ratios": [3, 2]})
    mark_zones(ax0, coil_start, coil_end, coils_per_zone)
    tt = np.broadcast_to(times[:, None], centres.shape)
    sc = ax0.scatter(centres[inside], tt[inside], c=temperatures[inside], s=4, cmap="inferno",
                     vmin=20, vmax=SPEC.max_temperature + 20, marker="s", lw=0)
    fig.colorbar(sc, ax=[ax0, ax1], label="temperature (C)", shrink=0.6)
    ax0.set_ylabel("time (s)")
    ax0.set_title(title or "Bar temperature over position and time")
    ax0.legend(loc="upper left", fontsize=8, ncol=5)
    mark_zones(ax1, coil_start, coil_end, coils_per_zone, label=False)
    for k in np.linspace(0, len(times) - 1, 6).astype(int):
        m = inside[k]
        if m.any():
            order = np.argsort(centres[k][m])
            ax1.plot(centres[k][m][order], temperatures[k][m][order], label=f"t = {times[k]:.0f} s")
    ax1.axhline(SPEC.max_temperature, color="k", ls=":", lw=1, label="max 1100 C")
    ax1.axhspan(SPEC.desired_low, SPEC.desired_high, color="tab:blue", alpha=0.15)
    ax1.set_xlabel("position along the line (m)")
    ax1.set_ylabel("temperature (C)")
    ax1.set_xlim(0, line_length)
    ax1.legend(fontsize=8, ncol=3)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
