"""``python -m jaxforge.calibrate LOG... --line base.toml --fit k_hot,emissivity_coil,diameter --out fitted.toml``

Reads and validates the logs (jaxforge/twin/linelog.py, docs/line-log.md), replays them through the base
twin, fits the chosen parameters (jaxforge/calibrate/fit.py) and writes:

* ``--out`` the fitted line file (the base line with the fitted values, the fit in its header comment);
* ``<out>.report.json`` every parameter's estimate, standard deviation, base value and bounds, the
  correlation matrix, identifiability notes, residuals before and after, and the validation on
  ``--validate`` logs (exit temperatures predicted for bars the fit never saw);
* ``<out>.report.png`` parity of predicted vs logged temperatures, residuals over the line and over time.

Bad logs and options fail before anything compiles, naming the file, row and column (exit code 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path

import numpy as np

from jaxforge.twin import LineFileError, resolve_line
from jaxforge.twin.description import line_to_toml, with_param_values
from jaxforge.twin.linelog import LogFileError, one_bar_at_a_time, read_log


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jaxforge.calibrate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", type=Path, help="cycle logs (each with its .pieces.csv beside it)")
    p.add_argument("--line", default="default", metavar="FILE", help="the base line file (default: the shipped one)")
    p.add_argument("--fit", default="efficiency_above_curie,liner_emissivity,diameter",
                   help="parameters to fit, comma separated (default %(default)s; aliases k_hot, k_cold, "
                        "emissivity_coil, emissivity_air; one zone: efficiency_above_curie[3])")
    p.add_argument("--out", type=Path, default=Path("fitted.toml"), help="the fitted line file (default %(default)s)")
    p.add_argument("--validate", nargs="*", type=Path, default=[], metavar="LOG",
                   help="held-out logs: exit temperatures predicted by the base and the fitted twin")
    p.add_argument("--from-time", type=float, default=None, metavar="S",
                   help="fit only the bars whose first row is at or after S s of log time (e.g. since a drift alarm; "
                        "the --validate logs are not filtered)")
    p.add_argument("--pyrometer-noise", type=float, default=3.0, metavar="K", help="pyrometer noise (default 3)")
    p.add_argument("--exit-noise", type=float, default=3.0, metavar="K", help="exit temperature noise (default 3)")
    p.add_argument("--starts", type=int, default=4, help="starting points, vmapped (default 4)")
    p.add_argument("--iterations", type=int, default=40, help="iterations per start (default 40)")
    p.add_argument("--method", choices=("lm", "lbfgs"), default="lm",
                   help="Levenberg-Marquardt (default) or optax L-BFGS")
    p.add_argument("--segments", type=int, default=None, help="twin segments (default: the logs' pieces per bar)")
    p.add_argument("--keep-unidentified", action="store_true",
                   help="write the estimate of a parameter the logs do not determine (default: keep its base value)")
    p.add_argument("--no-plot", action="store_true", help="skip the report figure")
    return p


def _logs(paths, line, what):
    logs = [read_log(p, line) for p in paths]
    for log in logs:
        one_bar_at_a_time(log, line)
    pieces = {log.n_pieces for log in logs} - {None}
    if len(pieces) > 1:
        raise LogFileError(f"{what}: the logs have different pieces per bar ({sorted(pieces)})")
    return logs, (pieces.pop() if pieces else None)


def run(args) -> dict:
    from jaxforge.calibrate.fit import (CalibrationConfig, Calibrator, exit_errors, parse_fit, pyrometer_errors,
                                        rms)
    from jaxforge.calibrate.replay import replays_from_logs

    line = resolve_line(args.line)
    fit = parse_fit(args.fit, line)
    config = CalibrationConfig(pyrometer_noise=args.pyrometer_noise, exit_noise=args.exit_noise,
                               n_starts=args.starts, iterations=args.iterations, method=args.method)
    logs, n_pieces = _logs(args.logs, line, "logs")
    val_logs, val_pieces = _logs(args.validate, line, "--validate logs") if args.validate else ([], None)
    n_segments = args.segments or n_pieces or val_pieces or 40
    for n in (n_pieces, val_pieces):
        if n is not None and n != n_segments:
            raise LogFileError(f"--segments {n_segments} differs from the logs' {n} pieces per bar")
    if not args.out.parent.is_dir():
        raise FileNotFoundError(f"--out {args.out}: the folder {args.out.parent} does not exist")
    bars = replays_from_logs(logs, line.line_speed, line.control_period, n_segments, from_time_s=args.from_time)
    print(f"calibrate: {bars.n_bars} bars from {len(logs)} log(s), fitting {', '.join(p.name for p in fit)} "
          f"({config.n_starts} starts, {config.method})", flush=True)
    cal = Calibrator(line, fit, config, n_segments=n_segments)

    def progress(done, total, losses, seconds):
        print(f"\r  iteration {done}/{total}  best loss {np.nanmin(losses):.6g}  {seconds:.0f} s", end="", flush=True)

    result = cal.calibrate(bars, progress=progress)
    print()
    base_pred = cal.predict(cal.base_values, bars)
    report = result.summary()
    report.update(
        line=str(line.source), logs=[str(p) for p in args.logs], bars=bars.n_bars, segments=n_segments,
        fit_residuals_k={"pyrometer_rms": {"base": rms(pyrometer_errors(base_pred, bars)),
                                           "fitted": rms(pyrometer_errors(result.prediction, bars))},
                         "exit_rms": {"base": rms(exit_errors(base_pred, bars)),
                                      "fitted": rms(exit_errors(result.prediction, bars))}})
    val = None
    if val_logs:
        vbars = replays_from_logs(val_logs, line.line_speed, line.control_period, n_segments)
        val = {"fitted": cal.predict(result.estimate, vbars), "base": cal.predict(cal.base_values, vbars)}
        report["validation"] = {
            "logs": [str(p) for p in args.validate], "bars": vbars.n_bars,
            "exit_rms_k": {k: rms(exit_errors(v, vbars)) for k, v in val.items()},
            "pyrometer_rms_k": {k: rms(pyrometer_errors(v, vbars)) for k, v in val.items()},
            "pieces": int(exit_errors(val["fitted"], vbars).size)}
        val["bars"] = vbars
    # A parameter the logs do not determine keeps its base value in the fitted file (its estimate is wherever
    # the optimiser stopped inside the bounds; a condition the logs lack, a warm hold say, would expose it).
    keep = result.unidentified & (not args.keep_unidentified)
    values = {}
    for p, v, k in zip(fit, result.estimate, keep):
        if k:
            continue
        if p.zone is None:
            values[p.field] = float(v)
        else:
            values.setdefault(p.field, [z.efficiency_above_curie for z in line.zones])[p.zone] = float(v)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = [f"Fitted by python -m jaxforge.calibrate on {stamp} from {bars.n_bars} bars "
              f"({', '.join(str(p) for p in args.logs)}), base line {line.source}:"]
    header += [f"  {n} = {e:.6g} +- {s:.2g} (base {b:.6g})" + (", not identified: base value written" if no and
                                                                 not args.keep_unidentified else "")
               for n, e, s, b, no in zip(result.names, result.estimate, result.std, result.base, result.unidentified)]
    header += [f"  note: {n}" for n in result.notes]
    fitted = with_param_values(line, values, str(args.out))
    now = fitted.param_values()
    report["written"] = {p.name: float(now[p.field] if p.zone is None else np.asarray(now[p.field])[p.zone])
                         for p in fit}
    fitted = dataclasses.replace(fitted, name=f"{line.name}-fitted",
                                 description=f"{line.description} (fitted to {bars.n_bars} logged bars)")
    args.out.write_text(line_to_toml(fitted, "\n".join(header)))
    report_path = args.out.with_suffix(".report.json")
    report_path.write_text(json.dumps(_finite(report), indent=2, allow_nan=False))
    if not args.no_plot:
        from jaxforge.calibrate.report import report_figure

        report_figure(result, bars, args.out.with_suffix(".report.png"), validation=val)
    for n, e, s, b in zip(result.names, result.estimate, result.std, result.base):
        print(f"  {n:28s} {e:10.5g} +- {s:.2g}   (base {b:.5g})")
    for n in result.notes:
        print(f"  note: {n}")
    for n, no in zip(result.names, result.unidentified):
        if no and not args.keep_unidentified:
            print(f"  {n}: not identified, the fitted line keeps the base value (--keep-unidentified writes the estimate)")
    r = report["fit_residuals_k"]
    print(f"  pyrometer RMS {r['pyrometer_rms']['base']:.2f} K -> {r['pyrometer_rms']['fitted']:.2f} K, exit RMS "
          f"{r['exit_rms']['base']:.2f} K -> {r['exit_rms']['fitted']:.2f} K ({result.seconds:.0f} s)")
    if val is not None:
        v = report["validation"]["exit_rms_k"]
        print(f"  held-out ({report['validation']['bars']} bars): exit RMS base {v['base']:.2f} K, fitted "
              f"{v['fitted']:.2f} K")
    print(f"wrote {args.out}, {report_path}")
    return report


def _finite(x):
    """The report with NaN/inf as null (valid JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        run(args)
    except (LogFileError, LineFileError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0
