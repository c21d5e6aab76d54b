"""``python bench/calibrate.py``: the calibration's targets, measured over seeds (issue: closing the twin loop).

For each seed: a plant whose hidden parameters differ from the default line (every zone's efficiency above
the Curie point off by -7 to +4 %, in-coil emissivity 0.15 instead of 0.10, diameter 132 mm instead of 130)
logs 20 bars (stock-yard spread, controlled zones stepping around the recipe, warm holds in 30 % of the
bars, pyrometer noise 3 K, 1 % dropouts); ``k_hot,emissivity_coil,diameter`` is fitted from the default line;
10 further bars of the same plant are held out.  Reported per seed: fit time, every parameter's error in
its standard deviations and in %, the held-out exit RMS of the fitted and of the uncalibrated twin.  A
second case fits the shipped test plant (jaxforge/data/lines/mismatched.toml, which also has axial
conduction that the default twin lacks) with and without ``axial_conductivity`` among the parameters.

Prints JSON and writes bench/calibrate.json.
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
from jaxforge.twin import MISMATCHED_LINE_FILE, default_line, load_line  # noqa: E402
from jaxforge.twin.description import with_param_values  # noqa: E402
from jaxforge.twin.linelog import read_log  # noqa: E402

SCALES = np.array([0.97, 0.95, 0.93, 1.04, 0.96])


def case(plant, base, fit_text, truth: dict, seed: int, folder: Path, n_bars=20, n_val=10) -> dict:
    folder = Path(tempfile.mkdtemp(dir=folder))  # a log of its own (LogWriter continues an existing one)
    fit_log, val_log = folder / f"fit{seed}.csv", folder / f"val{seed}.csv"
    write_log(plant, fit_log, PlantRun(n_bars=n_bars, seed=1000 + seed))
    write_log(plant, val_log, PlantRun(n_bars=n_val, seed=2000 + seed))
    bars = replays_from_logs([read_log(fit_log, base)], base.line_speed, base.control_period, 40)
    vbars = replays_from_logs([read_log(val_log, base)], base.line_speed, base.control_period, 40)
    cal = Calibrator(base, parse_fit(fit_text, base), CalibrationConfig(seed=seed))
    t0 = time.perf_counter()
    res = cal.calibrate(bars)
    seconds = time.perf_counter() - t0
    out = {"seed": seed, "bars": n_bars, "held_out_bars": n_val, "fit_seconds": seconds, "parameters": {},
           "held_out_exit_rms_k": {"fitted": rms(exit_errors(cal.predict(res.estimate, vbars), vbars)),
                                   "base": rms(exit_errors(cal.predict(cal.base_values, vbars), vbars))},
           "notes": res.notes}
    for n, e, s, ok in zip(res.names, res.estimate, res.std, res.identified):
        t = truth.get(n)
        out["parameters"][n] = {"estimate": float(e), "std": float(s), "identified": bool(ok),
                                **({"truth": t, "error_in_std": float((e - t) / s),
                                    "error_percent": float(100 * (e - t) / t)} if t is not None else {})}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("calibrate.json"))
    args = ap.parse_args(argv)
    base = default_line()
    eff = np.asarray([z.efficiency_above_curie for z in base.zones]) * SCALES
    plant = with_param_values(base, {"efficiency_above_curie": eff, "liner_emissivity": 0.15, "diameter": 0.132})
    truth = {f"efficiency_above_curie[{k + 1}]": float(v) for k, v in enumerate(eff)}
    truth.update(liner_emissivity=0.15, diameter=0.132)
    results = {"machine": machine(), "hidden_parameters": [], "mismatched_plant": []}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            r = case(plant, base, "k_hot,emissivity_coil,diameter", truth, seed, Path(tmp))
            results["hidden_parameters"].append(r)
            print(json.dumps({"seed": seed, "fit_s": round(r["fit_seconds"], 1),
                              "z": {k: round(v.get("error_in_std", 0), 2) for k, v in r["parameters"].items()},
                              "held_out_exit_rms": r["held_out_exit_rms_k"]}), flush=True)
        mism = load_line(MISMATCHED_LINE_FILE)
        mtruth = {f"efficiency_above_curie[{k + 1}]": z.efficiency_above_curie for k, z in enumerate(mism.zones)}
        mtruth.update(liner_emissivity=mism.liner_emissivity, diameter=mism.diameter,
                      axial_conductivity=mism.axial_conductivity)
        for fit_text in ("k_hot,emissivity_coil,diameter", "k_hot,emissivity_coil,diameter,axial_conductivity"):
            r = case(mism, base, fit_text, mtruth, 0, Path(tmp))
            r["fit"] = fit_text
            results["mismatched_plant"].append(r)
            print(json.dumps({"mismatched": fit_text, "fit_s": round(r["fit_seconds"], 1),
                              "z": {k: round(v.get("error_in_std", 0), 2) for k, v in r["parameters"].items()},
                              "held_out_exit_rms": r["held_out_exit_rms_k"]}), flush=True)
    hp = results["hidden_parameters"]
    ident = [(k, v) for r in hp for k, v in r["parameters"].items() if v["identified"]]
    results["summary"] = {
        "seeds": len(hp),
        "fit_seconds_median": float(np.median([r["fit_seconds"] for r in hp])),
        "fit_seconds_max": float(np.max([r["fit_seconds"] for r in hp])),
        "identified_within_2_std": f"{sum(abs(v['error_in_std']) <= 2 for _, v in ident)}/{len(ident)}",
        "identified_within_5_percent": f"{sum(abs(v['error_percent']) <= 5 for _, v in ident)}/{len(ident)}",
        "all_within_2_std": f"{sum(abs(v['error_in_std']) <= 2 for r in hp for v in r['parameters'].values())}/"
                            f"{sum(len(r['parameters']) for r in hp)}",
        "held_out_exit_rms_fitted_k": [r["held_out_exit_rms_k"]["fitted"] for r in hp],
        "held_out_exit_rms_base_k": [r["held_out_exit_rms_k"]["base"] for r in hp],
    }
    print(json.dumps(results["summary"], indent=2))
    args.out.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
