"""``python bench/calibrate_radial.py``: the calibration on the radial line (jaxforge/data/lines/radial.toml, 16 rings)
against the same on the 1-D default line (docs/digital-twin.md, "On a radial line").

For each line: a plant whose hidden parameters differ from the line (every zone's efficiency above the Curie
point x 0.97, 0.95, 0.93, 1.04, 0.96, in-coil emissivity 0.15 instead of 0.10, diameter 132 mm instead of 130, as
bench/calibrate.py) logs ``--bars`` bars (stock-yard spread, controlled zones stepping around the recipe,
pyrometer noise 3 K, 1 % dropouts; warm holds in ``--holds`` of the bars: the synthetic plant holds at
production power, which at few segments overheats past the log's 1500 C, so none by default);
``k_hot,emissivity_coil,diameter`` is fitted from the line itself (``--starts``, Levenberg-Marquardt, at most
``--iterations``); as many further bars of the same log predict the exits.
Reported: fit time (the compiles included), every parameter's error in its standard deviations and in %, the
held-out exit RMS of the fitted and of the uncalibrated twin.  Prints JSON and writes bench/calibrate_radial.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from throughput import machine  # noqa: E402

from jaxforge.calibrate import (CalibrationConfig, Calibrator, PlantRun, exit_errors, parse_fit,  # noqa: E402
                                replays_from_logs, rms, write_log)
from jaxforge.twin import default_line, load_line  # noqa: E402
from jaxforge.twin.description import with_param_values  # noqa: E402
from jaxforge.twin.linelog import read_log  # noqa: E402

RADIAL = Path(__file__).resolve().parents[1] / "jaxforge" / "data" / "lines" / "radial.toml"
SCALES = np.array([0.97, 0.95, 0.93, 1.04, 0.96])
FIT = "k_hot,emissivity_coil,diameter"


def case(base, args, folder: Path) -> dict:
    eff = np.asarray([z.efficiency_above_curie for z in base.zones]) * SCALES
    plant = with_param_values(base, {"efficiency_above_curie": eff, "liner_emissivity": 0.15, "diameter": 0.132})
    truth = {f"efficiency_above_curie[{k + 1}]": float(v) for k, v in enumerate(eff)}
    truth.update(liner_emissivity=0.15, diameter=0.132)
    folder = Path(tempfile.mkdtemp(dir=folder))  # a log of its own (LogWriter continues an existing one)
    n = args.segments
    t0 = time.perf_counter()
    # One log, its first bars fitted and the rest held out: the same shapes, so the held-out prediction reuses the
    # fit's compiled Jacobian (a compile through 16 rings costs about a minute on 2 cores).
    write_log(plant, folder / "log.csv", PlantRun(n_segments=n, n_bars=2 * args.bars, hold_probability=args.holds,
                                                  seed=1000 + args.seed))
    every = replays_from_logs([read_log(folder / "log.csv", base)], base.line_speed, base.control_period, n)
    bars, vbars = every.select(range(args.bars)), every.select(range(args.bars, 2 * args.bars))
    simulated = time.perf_counter() - t0
    cal = Calibrator(base, parse_fit(FIT, base), CalibrationConfig(seed=args.seed, n_starts=args.starts,
                                                                   iterations=args.iterations), n_segments=n)
    t0 = time.perf_counter()
    res = cal.calibrate(bars, progress=lambda d, t, loss, s: print(f"  {base.name}: iteration {d}  loss "
                                                                   f"{np.nanmin(loss):.6g}  {s:.0f} s", flush=True))
    seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    # Each held-out bar's entry profile from its own pyrometers: 5 Gauss-Newton iterations (the exits move by less
    # than 1e-4 K from 5 to 30 on the 4-ring test).
    held = {"fitted": rms(exit_errors(cal.predict(res.estimate, vbars, iterations=5), vbars)),
            "base": rms(exit_errors(cal.predict(cal.base_values, vbars, iterations=5), vbars))}
    out = {"line": str(base.source), "rings": base.radial_rings, "segments": n, "bars": args.bars,
           "held_out_bars": args.bars, "starts": args.starts,
           "iterations": args.iterations, "simulate_seconds": simulated, "fit_seconds": seconds,
           "predict_seconds": time.perf_counter() - t0, "held_out_exit_rms_k": held, "s2": res.s2,
           "start_losses": [float(v) for v in res.start_losses], "notes": res.notes, "parameters": {}}
    for name, e, s, ok in zip(res.names, res.estimate, res.std, res.identified):
        t = truth[name]
        out["parameters"][name] = {"truth": t, "estimate": float(e), "std": float(s), "identified": bool(ok),
                                   "error_in_std": float((e - t) / s), "error_percent": float(100 * (e - t) / t)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=20)
    ap.add_argument("--bars", type=int, default=8)
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--holds", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lines", default="radial,default", help="radial, default or both (comma separated)")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("calibrate_radial.json"))
    args = ap.parse_args(argv)
    lines = {"radial": lambda: load_line(RADIAL), "default": default_line}
    results = {"machine": machine(), "settings": vars(args) | {"out": str(args.out)}, "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.lines.split(","):
            r = case(lines[name](), args, Path(tmp))
            results["cases"].append(r)
            print(json.dumps({"line": name, "fit_s": round(r["fit_seconds"], 1),
                              "z": {k: round(v["error_in_std"], 2) for k, v in r["parameters"].items()},
                              "pct": {k: round(v["error_percent"], 3) for k, v in r["parameters"].items()},
                              "held_out_exit_rms": r["held_out_exit_rms_k"]}), flush=True)
    args.out.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
