"""``python bench/edge_filter.py``: what the predictive safety filter costs the edge controller per cycle.

The controller's decision (``PolicyModel.decide``: observation, policy, shield, then with ``--safety-filter on``
the env's ``safe_setpoints``, one jitted call) timed per control cycle, with the filter on and off, on the
cycles of whole bars of the default line (40 segments, an untrained policy: the latency is the plumbing's, not
the training's).  The inputs are the twin's own segment temperatures along a recipe bar (what the estimator
would give), and the same bar made hotter by ``--offsets`` K so that the filter has something to do; the
interventions (cycles with a zone reduced) are counted beside.  One process, no OPC-UA: the filter's cost alone
(bench/deploy_latency.py measures the whole cycle over OPC-UA).

Prints JSON, writes bench/edge_filter.json and its section of bench/RESULTS.md (``--results``).  About 2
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
    ap.add_argument("--out", default=str(Path(__file__).with_name("edge_filter.json")))
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args()
    if args.bars < 1:
        raise SystemExit(f"--bars must be >= 1, got {args.bars}")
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
    Path(args.out).write_text(json.dumps(results, indent=2))
    write_section(results, Path(args.results))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
