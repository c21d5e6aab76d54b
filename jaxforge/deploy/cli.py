"""``python -m jaxforge.deploy {serve-twin, control, plot}``: the twin as an OPC-UA PLC, the edge
controller that drives a line (or the twin) with trained policies, and plots of its log."""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import logging
import sys
from pathlib import Path

import numpy as np

from jaxforge.deploy.nodes import DEFAULT_ENDPOINT, SetupError


def build_parser():
    p = argparse.ArgumentParser(prog="python -m jaxforge.deploy", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("serve-twin", help="run the twin behind an OPC-UA server (the line's PLC)")
    s.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    s.add_argument("--speedup", type=float, default=1.0, help="line seconds per wall second (default 1: real time)")
    s.add_argument("--mode", choices=("normal", "warm-hold"), default="normal",
                   help="'warm-hold': every bar goes through a downstream stop and warm hold")
    s.add_argument("--scenario", default="train", help="distribution the bars are drawn from (default train)")
    s.add_argument("--line", default="default", metavar="FILE",
                   help="line description file of the line the twin plays (default: the shipped line)")
    s.add_argument("--seed", type=int, default=0, help="seed of the bar draws")
    s.add_argument("--bars", type=int, default=None, help="stop after this many bars (default: run until Ctrl-C)")
    s.add_argument("--recipe", type=float, nargs="+", default=None, metavar="MW",
                   help="recipe powers (MW), one per controlled zone, the PLC runs at start and when its watchdog "
                        "trips (default: the line file's production_power_mw)")
    t = s.add_argument_group("a test plant that is not the controller's twin (all off by default)")
    t.add_argument("--plant", default=None, metavar="FILE",
                   help="line description whose physics the twin plays underneath --line (same layout; e.g. "
                        "jaxforge/data/lines/mismatched.toml: 4 %% lower efficiency above Curie, in-coil emissivity "
                        "0.15, 2 mm more diameter, axial conduction)")
    t.add_argument("--pyrometer-noise", type=float, default=0.0, metavar="K", help="white noise (standard deviation)")
    t.add_argument("--pyrometer-bias", type=float, default=0.0, metavar="K",
                   help="one pyrometer per zone (drawn per bar) off by +-K")
    t.add_argument("--pyrometer-dropout", type=float, default=0.0, metavar="P",
                   help="probability that a reading is NaN")
    t.add_argument("--pyrometer-stuck", type=float, default=0.0, metavar="P",
                   help="probability per cycle that a pyrometer freezes at its last reading (6 cycles on average)")
    t.add_argument("--scale", type=float, default=0.0, metavar="FRACTION",
                   help="fraction of the bar surface with scale (emissivity 15 %% below the pyrometers' setting: "
                        "they read low there)")
    t.add_argument("--soft-sensor", action="store_true",
                   help="also publish the twin's own segment temperatures (SegmentTemperature, SegmentOnLine), as "
                        "the paper's demonstration does; a real line has no such nodes")
    t.add_argument("--drift", default=None, metavar="ZONE:FRACTION:ONSET_S:RAMP_S",
                   help="a plant that drifts from the twin: zone ZONE's efficiency above the Curie point changes by "
                        "FRACTION of its value (in (-0.5, 0.5)), from ONSET_S s of line time on, linearly over "
                        "RAMP_S s (0: a step); e.g. 2:-0.10:600:3600")
    c = sub.add_parser("control", help="drive the line's OPC-UA server with trained policies")
    c.add_argument("run_dir", type=Path, help="DRL_n run directory (train.py)")
    c.add_argument("--hold-run", type=Path, default=None, help="DRL_wh run directory, used from a warm hold on")
    c.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    c.add_argument("--log", type=Path, default=Path("deploy_log.csv"), help="per-cycle CSV log")
    c.add_argument("--bars", type=int, default=None, help="stop after this many finished bars (default: never)")
    c.add_argument("--recipe", type=float, nargs="+", default=None, metavar="MW",
                   help="fallback recipe powers (MW), one per controlled zone, for stale data (default: the line "
                        "file's production_power_mw)")
    c.add_argument("--line", default=None, metavar="FILE",
                   help="line description file of the line to drive; must have the layout the run was trained "
                        "for (default: the run's own line)")
    c.add_argument("--stale-periods", type=float, default=3.0, help="control periods without data before the fallback")
    c.add_argument("--shadow", action="store_true",
                   help="shadow mode: compute and log what would be written, beside the line's own setpoints, and "
                        "write nothing (to build trust before handing over)")
    c.add_argument("--soft-sensor", action="store_true",
                   help="read the twin PLC's own segment temperatures (serve-twin --soft-sensor) instead of "
                        "estimating them from the pyrometers (the paper's demonstration only)")
    c.add_argument("--drift-thresholds", type=Path, default=None, metavar="JSON",
                   help="the drift detector's thresholds (bench/drift.py's output, or its 'thresholds' entry alone; "
                        "default: the shipped ones of the default line)")
    g = sub.add_parser("plot", help="figures of a controller log: exit temperature per piece, powers over time")
    g.add_argument("log", type=Path, help="the line log written by `control --log` (and its .pieces.csv)")
    g.add_argument("--out", type=Path, default=None, help="folder for the PNGs (default: beside the log)")
    g.add_argument("--line", default="default", metavar="FILE",
                   help="line description of the logged line: which pyrometer is after each controlled zone "
                        "(default: the shipped line)")
    return p


def _mw(values):
    return None if values is None else np.asarray(values) * 1e6


def _serve(args) -> int:
    from jaxforge.deploy.plc import EfficiencyDrift, TwinPLC
    from jaxforge.experiment import Experiment, build_env
    from jaxforge.twin import resolve_line

    # The drift flag first: a typo is an error at once, not after the env is built.
    drift = EfficiencyDrift.parse(args.drift, resolve_line(args.line).n_zones) if args.drift else None
    exp = Experiment().replace(line={"file": args.line}, env={"mode": args.mode, "scenario": args.scenario})
    faults = dict(noise=args.pyrometer_noise, zone_bias=args.pyrometer_bias, dropout=args.pyrometer_dropout,
                  stuck_rate=args.pyrometer_stuck, scale_fraction=args.scale)
    if not 0 <= args.pyrometer_bias <= 500:
        raise ValueError(f"--pyrometer-bias must be in [0, 500] K, got {args.pyrometer_bias}")
    faulty = any(v != 0 for v in faults.values())
    env, params = build_env(exp.validate(), observation="full", sensors="faulty" if faulty else "ideal",
                            plant=args.plant, pyrometer_faults=faults if faulty else None)
    plc = TwinPLC(env, params, endpoint=args.endpoint, speedup=args.speedup, seed=args.seed,
                  recipe_w=_mw(args.recipe), soft_sensor=args.soft_sensor, drift=drift)

    async def main():
        await plc.start_server()
        try:
            await plc.run(bars=args.bars)
        finally:
            await plc.stop_server()

    asyncio.run(main())
    print(json.dumps({"bars": len(plc.finished), "rejected_writes": plc.rejected}))
    return 0


def _control(args) -> int:
    from jaxforge.deploy.edge import EdgeController, PolicyModel

    normal = PolicyModel.load(args.run_dir)
    hold = PolicyModel.load(args.hold_run) if args.hold_run else None
    if args.line is not None:
        from jaxforge.twin import load_line

        load_line(args.line).check_layout(normal.plant, "--line")  # the layout the run was trained for
    thresholds = None
    if args.drift_thresholds is not None:
        from jaxforge.estimate.drift import thresholds_from_dict

        data = json.loads(args.drift_thresholds.read_text())
        thresholds = thresholds_from_dict(normal.plant.n_zones, data.get("thresholds", data))
    ctl = EdgeController(normal, hold, endpoint=args.endpoint, recipe_w=_mw(args.recipe), log_csv=args.log,
                         stale_periods=args.stale_periods, shadow=args.shadow, soft_sensor=args.soft_sensor,
                         drift_thresholds=thresholds)
    try:
        summary = asyncio.run(ctl.run(bars=args.bars))
    except KeyboardInterrupt:
        summary = ctl.summary()
    print(json.dumps(summary, indent=2))
    return 0


def plot_log(log_path: Path, out_dir: Path, line="default") -> list[Path]:
    """Figures of a controller's line log (jaxforge.twin.linelog): the exit temperature per piece of every
    finished bar (``<log>.pieces.csv``) and, over line time, what the controller wrote to each controlled zone
    with the pyrometer after it (``line``: the line description that says which one that is)."""
    from jaxforge.evaluate.figures import plot_exit_per_piece
    from jaxforge.twin import resolve_line
    from jaxforge.twin.linelog import pieces_path
    from jaxforge.twin.plot import _pyplot

    plant = resolve_line(line)

    if not log_path.is_file():
        raise FileNotFoundError(f"log file {log_path} does not exist")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    ppath = pieces_path(log_path)
    if ppath.is_file():
        rows = [(int(float(r["bar"])), int(float(r["piece"])), float(r["exit_temperature_c"]))
                for r in csv.DictReader(open(ppath, newline=""))]
        if rows:
            bars = sorted({b for b, _, _ in rows})
            n = max(k for _, k, _ in rows) + 1
            exit_t = np.full((len(bars), n), np.nan)
            for b, k, t in rows:
                exit_t[bars.index(b), k] = t
            written.append(plot_exit_per_piece({"deployed controller": exit_t},
                                               out_dir / "deploy_exit_per_piece.png"))
    with open(log_path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("status") in ("ok", "shadow")]
    if rows:
        plt = _pyplot()
        t = np.array([float(r["time_s"]) for r in rows])
        fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 6), sharex=True, layout="constrained")
        zones = [int(k[len("setpoint_"):-len("_w")]) for k in rows[0] if k.startswith("setpoint_") and k.endswith("_w")]
        value = lambda r, k: float(r[k]) if r.get(k, "") != "" else np.nan  # noqa: E731
        after = dict(zip((z + 1 for z in plant.controlled_zones), plant.pyrometer_after_zone()))
        for z in zones:
            a0.plot(t, [value(r, f"setpoint_{z}_w") / 1e6 for r in rows], label=f"zone {z}")
            if z in after and f"pyrometer_{after[z] + 1}_c" in rows[0]:
                j = after[z] + 1
                a1.plot(t, [value(r, f"pyrometer_{j}_c") for r in rows], label=f"pyrometer {j} (after zone {z})")
        a0.set_ylabel("setpoint (MW)")
        a1.set_ylabel("temperature (C)")
        a1.set_xlabel("line time (s)")
        a0.legend(fontsize=8)
        a1.legend(fontsize=8)
        fig.savefig(out_dir / "deploy_cycles.png", dpi=110)
        plt.close(fig)
        written.append(out_dir / "deploy_cycles.png")
    return written


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    try:
        if args.command == "serve-twin":
            return _serve(args)
        if args.command == "control":
            return _control(args)
        for path in plot_log(args.log, args.out or args.log.parent, args.line):
            print(f"wrote {path}")
        return 0
    except (ValueError, FileNotFoundError, SetupError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ImportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
