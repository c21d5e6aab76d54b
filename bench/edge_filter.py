"""``python bench/edge_filter.py``: what the predictive safety filter costs the edge controller per cycle.

The controller's decision (``PolicyModel.decide``: observation, policy, shield, then with ``--safety-filter on``
the env's ``safe_setpoints``, one jitted call) timed per control cycle, with the filter on and off, on the
cycles of whole bars of the default line (40 segments, an untrained policy: the latency is the plumbing's, not
the training's).  The inputs are the twin's own segment temperatures along a recipe bar (what the estimator
would give), and the same bar made hotter by ``--offsets`` K so that the filter has something to do; the
interventions (cycles with a zone reduced) are counted beside.  One process, no OPC-UA: the filter's cost alone
(bench/deploy_latency.py measures the whole cycle over OPC-UA).

Continuous production (``--production``, on by default): the edge's cycle on a production policy as
``EdgeController`` runs it, on the published values of a twin PLC producing with stops (the default line, 40
segments, an untrained pyrometer policy): the bar tracker's update (``HeaterTracker.observe``) and the decision
with the filter on the tracker (``tracked_safe_power``), against the decision without a filter; and the filter
alone with every controlled zone asked for its maximum (the search runs in every cycle: the worst case).

Prints JSON, writes bench/edge_filter.json and its sections of bench/RESULTS.md (``--results``).  About 3
minutes on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
MARK = "<!-- bench/edge_filter.py -->"
MARK_PRODUCTION = "<!-- bench/edge_filter.py production -->"


def bar_inputs(model, bars: int, seed: int = 0):
    """The decision's inputs for every cycle of ``bars`` recipe bars of the model's own twin (nominal)."""
    import jax

    from jaxforge.deploy.edge import _args

    env, params = model.env, model.env_params
    reset, step = jax.jit(env.reset), jax.jit(env.step_env)
    key = jax.random.PRNGKey(seed)
    recipe = np.zeros(env.num_actions, np.float32)  # action 0: the calibrated recipe powers of the nominal line

    @jax.jit
    def measure(state):
        ls, lp = state.line, state.params
        readings, present = env.measured_pyrometers(state)
        return env.line.temperature(lp, ls)[0], ~ls.sheared[0], ls.tail[0], ls.time, readings, present

    cycles = []
    for _ in range(bars):
        key, k = jax.random.split(key)
        state = reset(k, params)[1]
        while True:
            t, on, tail, time_s, pyro, present = jax.device_get(measure(state))
            cycles.append((t, on, tail, time_s, pyro, present))
            key, k = jax.random.split(key)
            _, state, _, term, trunc, _ = step(k, state, recipe, params)
            if bool(term) or bool(trunc):
                break
    return [lambda offset, c=c: _args(c[0] + np.where(c[1], offset, 0.0), c[1], c[2], c[3], False, 0.0,
                                      c[4] + np.where(c[5], offset, 0.0), c[5],
                                      (c[0] + np.where(c[1], offset, 0.0))[:, None]) for c in cycles]


def time_decisions(model, inputs, offset: float) -> dict:
    import jax

    jax.block_until_ready(model.decide(*inputs[0](offset)))  # compiled at load; one call to be sure
    lat, filtered, shielded = [], 0, 0
    for make in inputs:
        args = make(offset)
        t0 = time.perf_counter()
        power, shield, flagged = jax.block_until_ready(model.decide(*args))
        lat.append(1e3 * (time.perf_counter() - t0))
        filtered += int(np.any(np.asarray(flagged)))
        shielded += int(np.any(np.asarray(shield)))
    lat = np.asarray(lat)
    return {"cycles": int(lat.size), "median_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)),
            "max_ms": float(lat.max()), "filtered_cycles": filtered, "shielded_cycles": shielded}


def _stats(lat) -> dict:
    lat = np.asarray(lat)
    return {"cycles": int(lat.size), "median_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)),
            "max_ms": float(lat.max())}


def time_production(cycles: int) -> dict:
    """The production edge's cycle, part by part, over ``cycles`` cycles of a twin PLC's line (stops included)."""
    import jax
    import jax.numpy as jnp

    from deploy_latency import tiny_run

    from jaxforge.deploy.edge import HeaterTracker, PolicyModel
    from jaxforge.deploy.plc import TwinPLC
    from jaxforge.env.wrappers import tracked_safe_power
    from jaxforge.experiment import build_env, load_config

    with tempfile.TemporaryDirectory() as d:  # an untrained pyrometer policy of continuous production
        run_dir = tiny_run(Path(d), "bench-production", mode="production", observation="pyrometer")
        cfg = load_config(run_dir)
        on = PolicyModel.load(run_dir, safety_filter=True)
        off = PolicyModel.load(run_dir, safety_filter=False)
    env, params = build_env(cfg, "nominal", safety_filter="off")
    plc = TwinPLC(env, params, speedup=1.0, seed=0)
    tracker = HeaterTracker(on)
    core, tp = on.env.unwrapped, on.env.tracker_params(on.env_params)
    full = jnp.asarray(core.controlled_power(on.env_params.line.zone_max_power), jnp.float32)
    worst = jax.jit(lambda st: tracked_safe_power(on.env, on.env_params, tp, st, full))
    tracker.observe(plc.values())
    jax.block_until_ready(worst(tracker.state))
    lat = {k: [] for k in ("tracker", "decide_on", "decide_off", "cycle_on", "filter_at_maximum")}
    filtered = stopped = 0
    for _ in range(cycles):
        plc.step()
        m = plc.values()
        t0 = time.perf_counter()
        state = jax.block_until_ready(tracker.observe(m))
        t1 = time.perf_counter()
        power, _, flagged = on.decide_measured(m, state)
        t2 = time.perf_counter()
        off.decide_measured(m)
        t3 = time.perf_counter()
        jax.block_until_ready(worst(state))
        t4 = time.perf_counter()
        lat["tracker"].append(1e3 * (t1 - t0))
        lat["decide_on"].append(1e3 * (t2 - t1))
        lat["cycle_on"].append(1e3 * (t2 - t0))
        lat["decide_off"].append(1e3 * (t3 - t2))
        lat["filter_at_maximum"].append(1e3 * (t4 - t3))
        filtered += int(np.any(flagged))
        stopped += int(m["Mode"] != "normal")
        plc.setpoints = np.asarray(power, np.float64)  # the line applies what the edge sends
        plc._last_write = time.monotonic()  # and the edge's heartbeat with it (no OPC-UA here): no watchdog recipe
    rows = {k: _stats(v) for k, v in lat.items()}
    return {"rows": rows, "filtered_cycles": filtered, "stopped_cycles": stopped,
            "period_s": float(params.line.control_period), "restarts": tracker.restarts,
            "filter_cost_p95_ms": rows["decide_on"]["p95_ms"] - rows["decide_off"]["p95_ms"],
            "filter_cost_median_ms": rows["decide_on"]["median_ms"] - rows["decide_off"]["median_ms"],
            "with_tracker_cost_p95_ms": rows["cycle_on"]["p95_ms"] - rows["decide_off"]["p95_ms"],
            "with_tracker_cost_median_ms": rows["cycle_on"]["median_ms"] - rows["decide_off"]["median_ms"]}


def write_production_section(results: dict, path: Path) -> None:
    m, p = results["machine"], results["production"]
    names = {"decide_off": "decision without the filter (observation, policy, shield)",
             "tracker": "the bar tracker's update", "decide_on": "decision with the filter on the tracker",
             "cycle_on": "tracker + decision with the filter (the edge's cycle)",
             "filter_at_maximum": "the filter alone, every controlled zone asked for its maximum"}
    lines = [MARK_PRODUCTION, f"## The safety filter in the edge controller, continuous production (`python "
             f"bench/edge_filter.py`, {m['cpu']}, {m['cores']} cores, {m['date']})", "",
             f"{p['rows']['tracker']['cycles']} cycles of a twin PLC producing on the default line (40 segments, 9 bar "
             f"slots, stops nobody announces: {p['stopped_cycles']} cycles stopped), an untrained pyrometer policy; "
             f"the filter acted in {p['filtered_cycles']} cycles. One process, no OPC-UA (bench/deploy_production.py "
             f"times the whole cycle over OPC-UA).", "",
             "| part | median (ms) | p95 (ms) | max (ms) |", "| --- | --- | --- | --- |"]
    for k, label in names.items():
        r = p["rows"][k]
        lines.append(f"| {label} | {r['median_ms']:.2f} | {r['p95_ms']:.2f} | {r['max_ms']:.2f} |")
    lines += ["", f"The filter's cost per cycle (the decision with the filter on the tracker's state, minus the "
              f"decision without; the single-bar rows above likewise leave the estimator out): median "
              f"{p['filter_cost_median_ms']:.2f} ms, p95 {p['filter_cost_p95_ms']:.2f} ms. With the bar tracker it "
              f"starts from (a pyrometer policy needs it only for the filter): median "
              f"{p['with_tracker_cost_median_ms']:.2f} ms, p95 {p['with_tracker_cost_p95_ms']:.2f} ms, "
              f"{100 * p['with_tracker_cost_p95_ms'] / (1e3 * p['period_s']):.2f} % of the {p['period_s']:g} s "
              f"control period.", MARK_PRODUCTION, ""]
    from throughput import replace_section

    replace_section(path, MARK_PRODUCTION, lines)


def write_section(results: dict, path: Path) -> None:
    m = results["machine"]
    lines = [MARK, f"## The safety filter in the edge controller (`python bench/edge_filter.py`, {m['cpu']}, "
             f"{m['cores']} cores, {m['date']})", "",
             "`PolicyModel.decide` (observation, policy, shield, and with the filter `safe_setpoints`: one jitted "
             "call) per control cycle, on the cycles of recipe bars of the default line (40 segments), the bar "
             "made hotter by an offset so that the filter acts. The period at speed-up 20 is 250 ms.", "",
             "| filter | offset (K) | cycles | median (ms) | p95 (ms) | max (ms) | cycles filtered | cycles shielded |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results["rows"]:
        lines.append(f"| {r['filter']} | {r['offset_k']:g} | {r['cycles']} | {r['median_ms']:.2f} | "
                     f"{r['p95_ms']:.2f} | {r['max_ms']:.2f} | {r['filtered_cycles']} | {r['shielded_cycles']} |")
    lines += ["", f"Filter's cost (p95, on minus off, offset 0): {results['filter_cost_p95_ms']:.2f} ms, "
              f"{100 * results['filter_cost_p95_ms'] / 250:.1f} % of the 250 ms period at speed-up 20.", MARK, ""]
    from throughput import replace_section

    replace_section(path, MARK, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bars", type=int, default=1, help="recipe bars whose cycles are timed (default 1)")
    ap.add_argument("--offsets", type=float, nargs="+", default=[0.0, 30.0],
                    help="K added to the bar's temperatures and readings (default 0 30)")
    ap.add_argument("--production-cycles", type=int, default=400,
                    help="cycles of continuous production timed (default 400: 33 min of line time; 0: none)")
    ap.add_argument("--out", default=str(Path(__file__).with_name("edge_filter.json")))
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args()
    if args.bars < 1:
        raise SystemExit(f"--bars must be >= 1, got {args.bars}")
    if args.production_cycles < 0:
        raise SystemExit(f"--production-cycles must be >= 0, got {args.production_cycles}")
    from deploy_latency import tiny_run
    from throughput import machine

    from jaxforge.deploy.edge import PolicyModel

    with tempfile.TemporaryDirectory() as d:
        run_dir = tiny_run(Path(d) / "runs")
        models = {"on": PolicyModel.load(run_dir, safety_filter=True),
                  "off": PolicyModel.load(run_dir, safety_filter=False)}
    inputs = bar_inputs(models["on"], args.bars)
    rows = []
    for offset in args.offsets:
        for name in ("off", "on"):
            rows.append({"filter": name, "offset_k": offset, **time_decisions(models[name], inputs, offset)})
            print(json.dumps(rows[-1]), flush=True)
    base = {r["filter"]: r for r in rows if r["offset_k"] == args.offsets[0]}
    results = {"machine": machine(), "bars": args.bars, "rows": rows,
               "filter_cost_p95_ms": base["on"]["p95_ms"] - base["off"]["p95_ms"]}
    if args.production_cycles:
        results["production"] = time_production(args.production_cycles)
        print(json.dumps(results["production"]), flush=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    write_section(results, Path(args.results))
    if args.production_cycles:
        write_production_section(results, Path(args.results))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
