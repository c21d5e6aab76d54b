"""``python -m jaxforge.twin [--line FILE] --powers P ...``: one bar through the line at constant zone
powers, summarised (one power per controlled zone, in MW; the fixed zones run at their line-file powers)."""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from jaxforge.twin.config import MW, line_config, line_params
from jaxforge.twin.description import LineDescription, resolve_line
from jaxforge.twin.line import HeatingLine, constant_schedule

KWH = 3.6e6


def where_on_line(params, position: float, coils_per_zone: int, zone_names=None) -> str:
    """A readable location: the zone and coil (or gap) at ``position`` (m)."""
    start, end = np.asarray(params.coil_start), np.asarray(params.coil_end)
    name = lambda z: zone_names[z] if zone_names else f"zone {z + 1}"  # noqa: E731
    for j, (a, b) in enumerate(zip(start, end)):
        if a <= position <= b:
            return f"{name(j // coils_per_zone)}, coil {j % coils_per_zone + 1}"
    if position < start[0]:
        return f"before {name(0)}"
    if position > end[-1]:
        return "after the last coil"
    j = int(np.searchsorted(end, position)) - 1
    return f"gap after {name(j // coils_per_zone)}, coil {j % coils_per_zone + 1}"


def run_constant(line: HeatingLine, params, zone_power_w, head_position: float = 0.0):
    """Simulate one line-full (every bar through the shear) at constant zone powers (W)."""
    n_steps = line.steps_to_clear(params, head_position)
    state = line.initial_state(params, head_position=head_position)
    final, history = jax.jit(line.simulate)(params, state, constant_schedule(zone_power_w, n_steps))
    return final, history


def summarise(line: HeatingLine, params, final, history, plant: LineDescription | None = None) -> dict:
    """The figures of one run as plain Python values (temperatures in C, energies in kWh)."""
    exit_t = np.asarray(final.exit_temperature, dtype=np.float64)
    sheared = np.asarray(final.sheared)
    pieces = exit_t[sheared]
    mass = float(params.bar_mass) * line.config.n_bars
    e = final.energy
    plant = plant or resolve_line(None)
    frac = plant.spec.fractions(pieces)
    peak_pos = float(final.peak_position)
    radial = {}
    if line.config.n_radial > 1:  # the core and the mean at the shear, and the through-heating criterion
        core = np.asarray(final.exit_core, np.float64)[sheared]
        mean = np.asarray(final.exit_mean, np.float64)[sheared]
        th = plant.spec.through_heated(pieces, core)
        radial = {"exit_core_mean": float(np.mean(core)) if core.size else float("nan"),
                  "exit_mean_mean": float(np.mean(mean)) if mean.size else float("nan"),
                  "fraction_through_heated": th["through_heated"], "core_to_surface_max": th["core_to_surface_max"]}
    return {
        "exit_temperatures": [round(float(t), 3) for t in exit_t.reshape(-1)],
        "exit_min": float(np.min(pieces)) if pieces.size else float("nan"),
        "exit_mean": float(np.mean(pieces)) if pieces.size else float("nan"),
        "exit_max": float(np.max(pieces)) if pieces.size else float("nan"),
        "pieces": int(pieces.size),
        "pieces_total": int(exit_t.size),
        "fraction_desired": frac["desired"],
        "fraction_required": frac["required"],
        "peak_temperature": float(final.peak_temperature),
        "peak_position": peak_pos,
        "peak_location": where_on_line(params, peak_pos, line.config.coils_per_zone, plant.zone_names),
        "electrical_kwh": float(e.electrical) / KWH,
        "absorbed_kwh": float(e.absorbed) / KWH,
        "convection_kwh": float(e.convection) / KWH,
        "radiation_kwh": float(e.radiation) / KWH,
        "kwh_per_tonne": float(e.electrical) / KWH / (mass / 1000.0),
        "energy_balance_residual": float(line.energy_balance_residual(params, final)),
        "power_faults": int(final.power_faults),
        "duration_s": float(final.time),
        **radial,
    }


def _format(summary: dict, zone_power_mw, plant: LineDescription) -> str:
    s = summary
    SPEC = plant.spec
    lines = [
        "zone powers (MW): " + ", ".join(f"{n} {p:.3g}" for n, p in zip(plant.zone_names, zone_power_mw)),
        f"pieces at the shear: {s['pieces']} of {s['pieces_total']}   (after {s['duration_s']:.0f} s)",
        f"exit temperature (C): min {s['exit_min']:.1f}  mean {s['exit_mean']:.1f}  max {s['exit_max']:.1f}",
        f"in desired {SPEC.desired_low:.0f}-{SPEC.desired_high:.0f} C: {100 * s['fraction_desired']:.1f} %   "
        f"in required {SPEC.required_low:.0f}-{SPEC.required_high:.0f} C: {100 * s['fraction_required']:.1f} %",
        f"peak temperature: {s['peak_temperature']:.1f} C at {s['peak_position']:.2f} m ({s['peak_location']})"
        + (f"   ** above the {SPEC.max_temperature:.0f} C limit **" if s["peak_temperature"] > SPEC.max_temperature else ""),
        f"energy (kWh): electrical {s['electrical_kwh']:.1f}, absorbed {s['absorbed_kwh']:.1f}, "
        f"convection {s['convection_kwh']:.2f}, radiation {s['radiation_kwh']:.2f}",
        f"specific energy: {s['kwh_per_tonne']:.1f} kWh/t   energy-balance residual: {s['energy_balance_residual']:.2e}",
    ]
    if "exit_core_mean" in s:
        lines.insert(3, f"core at the shear (C): mean {s['exit_core_mean']:.1f}, mean enthalpy's {s['exit_mean_mean']:.1f};"
                        f" heated through (core within {SPEC.core_to_surface:.0f} K): {100 * s['fraction_through_heated']:.1f} %"
                        f" (largest difference {s['core_to_surface_max']:.1f} K)")
    if s["power_faults"]:
        lines.append(f"note: {s['power_faults']} zone-power requests were out of range or NaN and were clipped")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxforge.twin", description=__doc__)
    ap.add_argument("--line", default=None, metavar="FILE",
                    help="line description file (TOML; default: jaxforge/data/lines/default.toml)")
    ap.add_argument("--powers", nargs="+", type=float, metavar="MW", required=True,
                    help="constant power of each controlled zone in MW, in line order (clipped to [0, max_power_mw] "
                         "as documented; the default line: zones 3, 4, 5)")
    ap.add_argument("--fixed", nargs="+", type=float, metavar="MW", default=None,
                    help="powers of the fixed zones in MW, in line order (default: the line file's "
                         "production_power_mw; the default line: zone 1 = 2, zone 2 = 4.2)")
    ap.add_argument("--segments", type=int, default=40, help="segments per bar (default 40)")
    ap.add_argument("--substeps", type=int, default=2, help="sub-steps per 5 s control period (default 2)")
    ap.add_argument("--bars", type=int, default=1, help="bars end to end (continuous production; default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    ap.add_argument("--plot", metavar="FILE", help="write temperature over position and time to FILE (PNG)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        plant = resolve_line(args.line)
        config = line_config(plant, n_segments=args.segments, n_substeps=args.substeps, n_bars=args.bars)
        line = HeatingLine(config)
        params = line_params(plant, config)
        zone_power_mw = (plant.recipe_power / MW).tolist()
        for flag, zones, values in (("--powers", plant.controlled_zones, args.powers),
                                    ("--fixed", plant.fixed_zones, args.fixed)):
            if values is None:
                continue
            if len(values) != len(zones):
                raise ValueError(f"{flag} takes {len(zones)} value(s) for this line "
                                 f"({', '.join(plant.zone_names[z] for z in zones)}), got {len(values)}")
            for z, v in zip(zones, values):
                zone_power_mw[z] = v
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    final, history = run_constant(line, params, np.asarray(zone_power_mw) * MW)
    summary = summarise(line, params, final, history, plant)
    summary["zone_powers_mw"] = zone_power_mw
    if args.plot:
        from jaxforge.twin.plot import plot_position_time

        centres = line.segment_centres(params, history.tail)
        plot_position_time(args.plot, np.asarray(history.time), np.asarray(centres), np.asarray(history.temperature),
                           np.asarray(params.coil_start), np.asarray(params.coil_end), float(params.line_length),
                           config.coils_per_zone,
                           title="Controlled zones at " + " / ".join(f"{p:g}" for p in args.powers) + " MW")
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(_format(summary, zone_power_mw, plant))
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0
