"""``python bench/mpc_shifts.py RUN_DIR [--shifts 1000]``: the shift planner (MPC over every bar in the heater) on
the held-out shifts of a continuous-production run, beside that run's evaluation on the same shifts.

The MPC row of ``python -m jaxforge.evaluate RUN_DIR --mpc`` alone (:func:`jaxforge.evaluate.shifts.run_shifts` with
:func:`jaxforge.evaluate.controllers.mpc`: from the bar tracker's bound where the run tracks the bars, behind the
run's own safety filter), on the evaluation's shift keys (``--seed``: the evaluation seed, by default the run's seed
+ 1000003, as the evaluation takes it), so that its figures pair with an eval.json of the same run and seed
(``--against``: its policy, recipe and PID rows are put beside, on the same shifts, when it covers them).  The
policies' 1000-shift evaluation takes a quarter of the MPC's time; this runs only the MPC.

Prints JSON, writes bench/mpc_shifts.json and its section of bench/RESULTS.md.  About 4 s per shift on the 2-core
CPU (5 Adam steps through 12 periods of every bar at each of a shift's 720 periods): 65 min for 1000.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
MARK = "<!-- bench/mpc_shifts.py -->"
ROWS = ("drl", "drl_deterministic", "recipe", "pid", "mpc")


def run(run_dir: Path, shifts: int, scenario: str, seed: int | None, horizon: int, iterations: int) -> dict:
    import jax

    from jaxforge.control import MpcConfig
    from jaxforge.evaluate import controllers as ctl
    from jaxforge.evaluate.rollout import episode_keys
    from jaxforge.evaluate.shifts import MPC_BATCH, run_shifts, shift_metrics
    from jaxforge.experiment import build_env, load_config

    exp = load_config(run_dir)
    if exp.env.mode != "production":
        raise SystemExit(f"{run_dir} is a {exp.env.mode!r} run: the shift planner controls continuous production")
    seed = exp.eval_resolved().seed if seed is None else seed
    env, params = build_env(exp, scenario)
    keys = episode_keys(jax.random.fold_in(jax.random.PRNGKey(seed), 0), shifts)  # the evaluation's shifts
    cfg = MpcConfig(horizon=horizon, iterations=iterations)
    t0 = time.time()
    record = run_shifts(env, params, ctl.mpc(env, params, cfg), keys, batch=MPC_BATCH)
    wall = time.time() - t0
    tracks = getattr(env, "unwrapped", env).tracking
    return {"run": str(run_dir), "scenario": scenario, "seed": seed, "shifts": shifts, "mpc": dataclasses.asdict(cfg),
            "start": "the bar tracker's bound" if tracks else "the twin's state",
            "safety_filter": f"{exp.env.safety_filter} (zones {exp.env.safety_zones}, state {exp.env.safety_state})",
            "wall_seconds": wall, "metrics": shift_metrics(record, env.spec)}


def against(path: Path, seed: int, shifts: int, scenario: str) -> dict:
    """The rows of an eval.json of the same run on exactly these shifts (its seed, count and scenario)."""
    ev = json.loads(path.read_text())
    if ev.get("seed") != seed or ev.get("shifts") != shifts or scenario not in ev.get("scenarios", {}):
        raise SystemExit(f"--against {path}: seed {ev.get('seed')}, {ev.get('shifts')} shifts, scenarios "
                         f"{sorted(ev.get('scenarios', {}))}: not the MPC's {shifts} {scenario} shifts of seed {seed}")
    rows = ev["scenarios"][scenario]["controllers"]
    out = {name: rows[name] for name in ROWS if name in rows}
    for name in ("recipe", "pid"):  # say what they were tuned on (the evaluation's own setting)
        if name in out:
            out[name] = dict(out[name], tune_shifts=ev.get("settings", {}).get("tune_shifts"))
    return out


def write_section(results: dict, path: Path) -> None:
    m, r = results["machine"], results
    rows = dict(r.get("against", {}), mpc=r["metrics"])
    lines = [MARK, f"## The shift planner on held-out shifts (`python bench/mpc_shifts.py {r['run']} --shifts "
                   f"{r['shifts']}`, {m['cpu']}, {m['cores']} cores, {m['date']})", "",
             f"MPC over every bar in the heater (horizon {r['mpc']['horizon']} periods, {r['mpc']['iterations']} Adam "
             f"steps a period) from {r['start']}, behind the run's safety filter ({r['safety_filter']}), on "
             f"{r['shifts']} {r['scenario']} shifts of the evaluation's seed {r['seed']} ({r['wall_seconds']:.0f} s)"
             + ("; the other rows from the run's evaluation of the same shifts" if r.get("against") else "") + ".", "",
             "| controller | pieces | never in a stop, 1060-1080 C | in a stop, 1060-1080 C | 1010-1090 C | scrapped | "
             "shifts > 1100 C | hottest element (C) | kWh/t |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, x in rows.items():
        if x.get("tune_shifts") is not None:
            name = f"{name} (tuned on {x['tune_shifts']} training shift{'s' if x['tune_shifts'] != 1 else ''})"
        lines.append(f"| {name} | {x['pieces']} | {100 * x['fraction_desired_no_stop']:.2f} % | "
                     f"{100 * x['fraction_desired_stop']:.2f} % | {100 * x['fraction_required']:.3f} % | "
                     f"{x['pieces_scrapped']} | {x['shifts_overheated']} | {x['max_peak_temperature']:.1f} | "
                     f"{x['kwh_per_tonne']:.1f} |")
    lines += [MARK, ""]
    from throughput import replace_section

    replace_section(path, MARK, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path, help="a continuous-production run (train.py --mode production)")
    ap.add_argument("--shifts", type=int, default=1000, help="held-out shifts (default 1000)")
    ap.add_argument("--scenario", default="held-out", help="the shifts' scenario (default held-out)")
    ap.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's, as the evaluation)")
    ap.add_argument("--horizon", type=int, default=12, help="MPC horizon, control periods (default 12)")
    ap.add_argument("--iterations", type=int, default=5, help="MPC Adam steps per period (default 5)")
    ap.add_argument("--against", type=Path, default=None, help="eval.json of the run on the same shifts and seed")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("mpc_shifts.json"))
    ap.add_argument("--results", type=Path, default=Path(__file__).with_name("RESULTS.md"))
    args = ap.parse_args()
    if args.shifts < 1:
        raise SystemExit(f"--shifts must be >= 1, got {args.shifts}")
    from throughput import machine

    from jaxforge.experiment import load_config

    seed = load_config(args.run_dir).eval_resolved().seed if args.seed is None else args.seed
    rows = None if args.against is None else against(args.against, seed, args.shifts, args.scenario)  # before the run
    results = {"machine": machine(), **run(args.run_dir, args.shifts, args.scenario, seed, args.horizon,
                                           args.iterations)}
    if rows is not None:
        results["against"] = rows
    args.out.write_text(json.dumps(results, indent=2))
    write_section(results, args.results)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
