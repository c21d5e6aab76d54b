"""``python bench/deploy_production.py RUN_DIR``: a continuous-production policy deployed on the twin PLC, hours of
line time with stops nobody announces, and what came out (docs/production.md, "Deployed").

The twin PLC (``serve-twin --mode production``: bars end to end, stops drawn without end from the line file's
``[production]``, the line's interlock on the fixed zones) and the edge controller (``control RUN_DIR``: the
policy on the pyrometers or on the bar tracker, the shield, the safety filter on the bar tracker; one process, OPC-UA on loopback, no security: a measurement of the
control, not of the channel) for ``--hours`` of line time at ``--speedup``.  The figures are the PLC's own running
counts over every piece it cut after the controller took the line (the env's bookkeeping: desired and required
windows, pieces in the heater during a stop), the hottest element, the stops, and the controller's latency; the
controller's record is checked to hold every bar that left the line while it ran, each piece as the PLC cut it.
The edge's safety filter runs on its bar tracker (``--safety-filter off`` to leave it out).  ``--controller mpc``:
the shift planner (``control RUN_DIR --controller mpc``: receding horizon over every bar on the edge's bar tracker)
in place of the run's policy, on the same line; its own section of RESULTS.md.  Its solve takes tens of ms a cycle
(bench/mpc.py): run it at a speed-up that leaves the period longer than that (``--speedup 50``: 100 ms).

``--compare-filter``: issue 20's cost of the safety filter at the edge, the same deployment twice (the filter off,
then on; the bar tracker runs in both, as the tracked policy observes it): the cycle's latency of each and the
difference, the filter's own cost per control step as the deployed controller pays it; its own section of
RESULTS.md and JSON (bench/deploy_production_filter.json).

Prints JSON, writes bench/deploy_production.json and its section of bench/RESULTS.md.  About 2 minutes of wall time
per 10 hours of line time at speed-up 500 (the edge's cycle takes ~10 ms of the 10 ms period there: it keeps up
only if the machine is otherwise idle; speed-up 200 is safe).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

MARK = "<!-- bench/deploy_production.py -->"
MARK_MPC = "<!-- bench/deploy_production.py mpc -->"
MARK_FILTER = "<!-- bench/deploy_production.py filter -->"
COUNTS = ("pieces", "pieces_desired", "pieces_required", "pieces_stop", "pieces_stop_desired", "pieces_stop_required",
          "stops_started")


def free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"opc.tcp://127.0.0.1:{s.getsockname()[1]}/jaxforge/"


def run(run_dir: Path, hours: float, speedup: float, scenario: str, seed: int, record: Path,
        safety_filter: bool = True, controller: str = "policy") -> dict:
    from jaxforge.deploy.edge import EdgeController, PolicyModel
    from jaxforge.deploy.plc import TwinPLC
    from jaxforge.experiment import build_env, load_config

    exp = load_config(run_dir)
    if exp.env.mode != "production":
        raise SystemExit(f"{run_dir} is a {exp.env.mode!r} run: this benchmark deploys a production policy")
    env, params = build_env(exp, scenario, observation="full", safety_filter="off")
    endpoint = free_endpoint()
    plc = TwinPLC(env, params, endpoint=endpoint, speedup=speedup, seed=seed)
    if controller == "mpc":  # the shift planner on the edge's bar tracker (control --controller mpc)
        from jaxforge.control import MpcConfig

        model = PolicyModel.mpc(run_dir, MpcConfig(), safety_filter=safety_filter)
    else:
        model = PolicyModel.load(run_dir, safety_filter=safety_filter)  # on: the filter on the edge's bar tracker
    ctl = EdgeController(model, endpoint=endpoint, record=record, request_timeout=2.0, max_backoff=0.5)
    cycles = int(round(hours * 3600.0 / float(params.line.control_period)))
    start = {}

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        control = asyncio.create_task(ctl.run())
        try:
            while len(ctl.latencies_ms) < 2:  # the controller writes every cycle: the line is its from here
                await asyncio.sleep(0.01)
            start.update({k: float(plc._info[k]) for k in COUNTS}, cycle=plc.cycle, bar=plc.bar)
            while plc.cycle - start["cycle"] < cycles and not control.done():
                await asyncio.sleep(0.1)
        finally:
            line.cancel()
            ctl.stop()
            await asyncio.wait_for(control, 30)
            await plc.stop_server()

    t0 = time.monotonic()
    asyncio.run(main())
    wall = time.monotonic() - t0
    info, spec = plc._info, env.spec
    d = {k: float(info[k]) - start[k] for k in COUNTS}
    db = sqlite3.connect(record)
    recorded = {}
    for bar, piece, t in db.execute("SELECT bar, piece, exit_temperature_c FROM pieces"):
        recorded.setdefault(bar, {})[piece] = t
    # Every bar the PLC finished (it finishes them in bar order, numbers consecutive), from the controller's first.
    last = plc.history[-1][0]
    finished = dict(zip(range(last - len(plc.finished) + 1, last + 1), plc.finished))
    checked = [b for b in finished if b >= start["bar"]]
    missing = [b for b in checked if b not in recorded]
    wrong = [b for b in checked if b in recorded and not np.allclose(
        [recorded[b][k] for k in range(len(finished[b]))], finished[b][::-1], atol=0.05)]
    all_pieces = [t for b in sorted(recorded) for t in recorded[b].values()]
    no_stop = d["pieces"] - d["pieces_stop"]
    lat = np.asarray(ctl.latencies_ms)
    return {
        "run": str(run_dir), "controller_kind": controller, "scenario": scenario, "seed": seed, "hours": hours,
        "speedup": speedup, "safety_filter": "on (the bar tracker)" if safety_filter else "off",
        "cycles": plc.cycle - start["cycle"], "wall_seconds": wall, "stops": int(d["stops_started"]),
        "pieces": int(d["pieces"]), "pieces_stop": int(d["pieces_stop"]),
        "fraction_desired": d["pieces_desired"] / max(d["pieces"], 1),
        "fraction_desired_no_stop": (d["pieces_desired"] - d["pieces_stop_desired"]) / max(no_stop, 1),
        "fraction_desired_stop": d["pieces_stop_desired"] / max(d["pieces_stop"], 1),
        "fraction_required": d["pieces_required"] / max(d["pieces"], 1),
        "outside_required": int(d["pieces"] - d["pieces_required"]),
        "peak_element_c": float(info["peak_temperature"]), "above_limit": bool(info["peak_temperature"] >
                                                                               spec.max_temperature),
        "recorded_bars": len(recorded), "recorded_pieces": len(all_pieces),
        "bars_checked": len(checked), "bars_missing": missing, "bars_wrong": wrong,
        "controller": {"cycles": int(lat.size), "latency_ms_median": float(np.median(lat)),
                       "latency_ms_p95": float(np.percentile(lat, 95)), "faults": len(ctl.events),
                       "filter_cycles": ctl.filter_interventions,
                       "tracker_restarts": ctl.tracker.restarts if ctl.tracker is not None else None},
    }


def write_section(results: dict, path: Path) -> None:
    m, r = results["machine"], results
    mpc = r.get("controller_kind") == "mpc"
    mark = MARK_MPC if mpc else MARK
    title = ("The shift planner (MPC) deployed" if mpc else "A production policy deployed") + (
        f" (`python bench/deploy_production.py {r['run']}" + (" --controller mpc" if mpc else "")
        + f" --hours {r['hours']:g} --speedup {r['speedup']:g} --scenario {r['scenario']}`")
    lines = [mark, f"## {title}, {m['cpu']}, {m['cores']} cores, {m['date']})", "",
             f"The twin PLC in continuous production ({r['scenario']} scenario, seed {r['seed']}) and the edge "
             f"controller over OPC-UA on loopback, {r['hours']:g} h of line time at speed-up {r['speedup']:g} "
             f"({r['wall_seconds']:.0f} s wall); figures from the PLC's counts of every piece cut after the "
             f"controller took the line.  The edge's safety filter: {r['safety_filter']}"
             + (f", it reduced a zone in {r['controller']['filter_cycles']} of {r['controller']['cycles']} cycles"
                if r["safety_filter"] != "off" else "") + ".", "",
             "| pieces | in a stop | stops | never in a stop, 1060-1080 C | in a stop, 1060-1080 C | 1010-1090 C | "
             "outside 1010-1090 C | hottest element (C) | bars recorded | missing | latency median / p95 (ms) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
             f"| {r['pieces']} | {r['pieces_stop']} | {r['stops']} | {100 * r['fraction_desired_no_stop']:.2f} % | "
             f"{100 * r['fraction_desired_stop']:.2f} % | {100 * r['fraction_required']:.2f} % | "
             f"{r['outside_required']} | {r['peak_element_c']:.1f} | {r['recorded_bars']} | "
             f"{len(r['bars_missing'])} of {r['bars_checked']} | "
             f"{r['controller']['latency_ms_median']:.1f} / {r['controller']['latency_ms_p95']:.1f} |", mark, ""]
    from throughput import replace_section

    replace_section(path, mark, lines)


def write_filter_section(off: dict, on: dict, path: Path) -> dict:
    """The filter's cost at the edge from two deployments of the same run, the filter off and on (``run``'s
    results): the section of RESULTS.md, and the comparison as a dict."""
    m = on["machine"]
    lat = {name: (r["controller"]["latency_ms_median"], r["controller"]["latency_ms_p95"])
           for name, r in (("off", off), ("on", on))}
    added = (lat["on"][0] - lat["off"][0], lat["on"][1] - lat["off"][1])
    out = {"run": on["run"], "machine": m, "latency_ms": lat, "added_ms_median": added[0], "added_ms_p95": added[1],
           "target_ms": 1.0, "met": bool(added[1] <= 1.0)}
    rows = [f"| {name} | {r['controller']['cycles']} | {r['controller']['filter_cycles']} | "
            f"{lat[name][0]:.2f} | {lat[name][1]:.2f} | {r['peak_element_c']:.1f} | {r['outside_required']} |"
            for name, r in (("off", off), ("on", on))]
    lines = [MARK_FILTER, f"## The safety filter's cost at the edge, deployed (`python bench/deploy_production.py "
             f"{on['run']} --compare-filter --hours {on['hours']:g} --speedup {on['speedup']:g} --scenario "
             f"{on['scenario']}`, {m['cpu']}, {m['cores']} cores, {m['date']})", "",
             "The same deployment twice, one after the other (the twin PLC and the edge over OPC-UA on loopback, the "
             "run's policy and its bar tracker in both; the tracker runs either way, the tracked policy observes "
             "it): the edge's cycle from reading the line to writing the setpoints, without and with the filter.", "",
             "| filter | cycles | cycles filtered | latency median (ms) | latency p95 (ms) | hottest element (C) | "
             "outside 1010-1090 C |", "| --- | --- | --- | --- | --- | --- | --- |", *rows, "",
             f"The filter adds {added[0]:.2f} ms at the median and {added[1]:.2f} ms at the 95th percentile per control "
             f"step (issue 20: at most 1 ms; {'met' if out['met'] else 'not met'}).", MARK_FILTER, ""]
    from throughput import replace_section

    replace_section(path, MARK_FILTER, lines)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path, help="a production run on the pyrometers (train.py --mode production "
                                               "--observation pyrometer)")
    ap.add_argument("--hours", type=float, default=10.0, help="hours of line time (default 10)")
    ap.add_argument("--speedup", type=float, default=200.0, help="line seconds per wall second (default 200)")
    ap.add_argument("--scenario", default="held-out", help="what the PLC's bars are drawn from (default held-out)")
    ap.add_argument("--seed", type=int, default=1000003, help="the PLC's draws (default: the evaluation's seed)")
    ap.add_argument("--safety-filter", choices=("on", "off"), default="on",
                    help="the edge's safety filter on its bar tracker (default on; off: the policy and the shield alone)")
    ap.add_argument("--controller", choices=("policy", "mpc"), default="policy",
                    help="the run's policy, or the shift planner (MPC) on its line (control --controller mpc)")
    ap.add_argument("--compare-filter", action="store_true",
                    help="the deployment twice, the filter off and on: its cost per control step at the edge "
                         "(bench/deploy_production_filter.json, its own section of RESULTS.md)")
    ap.add_argument("--record", type=Path, default=None, help="the controller's record (default: a temporary file; "
                                                              "with --compare-filter one per deployment, "
                                                              "NAME-filter-off / -on)")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("deploy_production.json"))
    ap.add_argument("--results", type=Path, default=Path(__file__).with_name("RESULTS.md"))
    args = ap.parse_args()
    if not (0 < args.hours <= 1000):
        raise SystemExit(f"--hours must be in (0, 1000], got {args.hours}")
    if not (0 < args.speedup <= 2000):
        raise SystemExit(f"--speedup must be in (0, 2000], got {args.speedup}")
    from throughput import machine

    def deployed(filter_on: bool) -> dict:
        with tempfile.TemporaryDirectory() as d:
            record = args.record or Path(d) / "record.sqlite"
            if args.compare_filter and args.record:  # each deployment its own record: the check reads it whole
                record = record.with_name(f"{record.stem}-filter-{'on' if filter_on else 'off'}{record.suffix}")
            return {"machine": machine(), **run(args.run_dir, args.hours, args.speedup, args.scenario, args.seed,
                                                record, filter_on, args.controller)}

    if args.compare_filter:
        off, on = deployed(False), deployed(True)
        comparison = write_filter_section(off, on, args.results)
        path = args.out.with_name("deploy_production_filter.json")
        path.write_text(json.dumps({"comparison": comparison, "off": off, "on": on}, indent=2))
        print(json.dumps(comparison, indent=2))
        return 1 if any(r["bars_missing"] or r["bars_wrong"] for r in (off, on)) else 0
    results = deployed(args.safety_filter == "on")
    args.out.write_text(json.dumps(results, indent=2))
    write_section(results, args.results)
    print(json.dumps(results, indent=2))
    return 1 if results["bars_missing"] or results["bars_wrong"] else 0


if __name__ == "__main__":
    sys.exit(main())
