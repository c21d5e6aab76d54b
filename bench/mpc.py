"""``python bench/mpc.py``: what one MPC control step costs on this machine, in one run.

* The jitted solve of one control period (:meth:`jaxforge.control.Planner.compiled`: the call the edge
  controller makes) on the default line, for every horizon and iteration count asked for, nominal and robust
  (``--members``): median and p95 over repeated calls on states along one held-out production bar, the warm
  start carried between calls as in deployment.  The issue's target: p95 <= 1 s per control step (5 s period)
  at the deployed settings (the ``deployed`` entry).
* Continuous production (``--production``, on by default): the shift planner
  (:class:`jaxforge.control.ShiftPlanner`, every bar in the heater) at the deployed settings, on states along a
  held-out shift of the default line (40 segments, 9 bar slots) under the recipe (stopped ones where the shift
  draws a stop within them: the JSON counts them).
* For comparison: the policy's inference (the actor-critic of the default size, 64x64, random weights: what
  a trained policy costs is the same), jitted, one observation.

Prints JSON, writes bench/mpc.json and regenerates bench/RESULTS.md (with bench/throughput.json).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from throughput import machine, write_results  # noqa: E402

from jaxforge.agents.ppo import PPOConfig, make_network, make_policy  # noqa: E402
from jaxforge.control import MpcConfig, Planner, ShiftPlanner  # noqa: E402
from jaxforge.env import EnvConfig, HeatingEnv, wrap  # noqa: E402

#: The settings the evaluation measured and the edge controller is meant to run (docs/evaluation.md).
DEPLOYED = dict(horizon=12, iterations=5)


def _states(env, params, n: int):
    """``n`` env states of one held-out bar under the recipe, every 5th period from the 20th (the bar
    in and under the controlled zones)."""
    k_reset = jax.random.split(jax.random.PRNGKey(0))[0]
    _, state = env.reset(k_reset, params)
    recipe = env.power_to_action(env.controlled_power(jnp.asarray(env.config.plant.recipe_power)), params)
    step = jax.jit(lambda s: env.step_env(k_reset, s, recipe, params)[1])
    out = []
    for t in range(20 + 5 * n):
        state = step(state)
        if t >= 20 and (t - 20) % 5 == 0:
            out.append(state)
    return out


def bench_solve(env, params, states, horizon: int, iterations: int, members: int, calls: int) -> dict:
    planner = Planner(env, params, MpcConfig(horizon=horizon, iterations=iterations, members=members))
    next_powers = planner.compiled()
    bars = [jax.tree.map(np.asarray, planner.bar_from_env(s)) for s in states]  # host values, as on the line
    warm = planner.initial_plan()
    t0 = time.perf_counter()
    jax.block_until_ready(next_powers(jax.tree.map(jnp.asarray, bars[0]), warm))
    compile_s = time.perf_counter() - t0
    times = []
    for k in range(calls + 3):
        bar = jax.tree.map(jnp.asarray, bars[k % len(bars)])
        t0 = time.perf_counter()
        powers, warm, _ = next_powers(bar, warm)
        jax.block_until_ready(powers)
        if k >= 3:
            times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"horizon": horizon, "iterations": iterations, "members": members, "calls": calls,
            "solve_ms_median": float(np.median(ms)), "solve_ms_p95": float(np.percentile(ms, 95)),
            "compile_s": compile_s}


def bench_production(calls: int, horizon: int, iterations: int) -> dict:
    """The shift planner's solve on the production line, on ``calls`` states of one held-out shift under the
    recipe (every 7th period), the warm start carried as in deployment."""
    from jaxforge.experiment import Experiment, build_env

    env, params = build_env(Experiment().replace(env=dict(mode="production")), "held-out")
    planner = ShiftPlanner(env, params, MpcConfig(horizon=horizon, iterations=iterations))
    k_reset = jax.random.PRNGKey(0)
    _, state = jax.jit(env.reset)(k_reset, params)
    recipe = env.power_to_action(env.controlled_power(jnp.asarray(env.config.plant.recipe_power)), params)
    step = jax.jit(lambda s: env.step_env(k_reset, s, recipe, params)[1])
    lines, stopped = [], 0
    for t in range(7 * calls):
        state = step(state)
        if t % 7 == 0:
            lines.append(jax.tree.map(np.asarray, planner.line_from_env(state)))  # host values, as on the line
            stopped += int(state.line.mode != 0)
    next_powers = planner.compiled()
    warm = planner.initial_plan()
    t0 = time.perf_counter()
    jax.block_until_ready(next_powers(jax.tree.map(jnp.asarray, lines[0]), warm))
    compile_s = time.perf_counter() - t0
    times = []
    for line in lines:
        line = jax.tree.map(jnp.asarray, line)
        t0 = time.perf_counter()
        powers, warm, _ = next_powers(line, warm)
        jax.block_until_ready(powers)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"horizon": horizon, "iterations": iterations, "members": 1, "calls": len(times), "stopped_calls": stopped,
            "bar_slots": planner.n_slots, "segments": env.config.line.n_segments,
            "solve_ms_median": float(np.median(ms)), "solve_ms_p95": float(np.percentile(ms, 95)),
            "compile_s": compile_s}


def bench_policy(env, calls: int) -> dict:
    cfg = PPOConfig()
    network = make_network(cfg, env.num_actions)
    net = network.init(jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size())))
    policy = jax.jit(make_policy(network, normalize_obs=False))
    obs = np.zeros((1, env.observation_size()), np.float32)
    jax.block_until_ready(policy(net, None, obs))
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(policy(net, None, obs))
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"hidden": list(cfg.hidden), "calls": calls, "inference_ms_median": float(np.median(ms)),
            "inference_ms_p95": float(np.percentile(ms, 95))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[12, 24, 36])
    ap.add_argument("--iterations", type=int, nargs="+", default=[3, 5, 10])
    ap.add_argument("--members", type=int, default=4, help="members of the robust variant's rows")
    ap.add_argument("--calls", type=int, default=40)
    ap.add_argument("--production", action=argparse.BooleanOptionalAction, default=True,
                    help="also the shift planner of continuous production at the deployed settings (default: on)")
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    env = wrap(HeatingEnv(EnvConfig()))
    params = env.default_params("held-out")
    states = _states(env, params, 20)
    solve = []
    for h in args.horizons:
        for k in args.iterations:
            for m in (1, args.members):
                r = bench_solve(env, params, states, h, k, m, args.calls)
                print(json.dumps(r), file=sys.stderr, flush=True)
                solve.append(r)
    deployed = [r for r in solve if r["horizon"] == DEPLOYED["horizon"] and r["iterations"] == DEPLOYED["iterations"]]
    out = {"machine": machine(), "control_period_s": float(params.line.control_period), "solve": solve,
           "deployed": {**DEPLOYED, "rows": deployed,
                        "meets_1_s_p95": bool(deployed) and all(r["solve_ms_p95"] <= 1000.0 for r in deployed)},
           "policy": bench_policy(env, 200)}
    if args.production:
        out["production"] = bench_production(args.calls, **DEPLOYED)
        print(json.dumps(out["production"]), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=2))
    if args.results:
        path = Path(args.results)
        path.with_name("mpc.json").write_text(json.dumps(out, indent=2))
        throughput = path.with_name("throughput.json")
        if throughput.is_file():
            write_results(json.loads(throughput.read_text()), path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
