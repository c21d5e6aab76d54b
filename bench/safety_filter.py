"""``python bench/safety_filter.py``: what the predictive safety filter costs, on this machine, in one run.

* One filter call for one bar (``jaxforge.env.wrappers.safe_zone_power``: the request, 0 W in the flagged
  zones and ``iterations`` secant steps, each one twin period at the hottest corner of the uncertainty),
  jitted on the host as the edge controller runs it, on a bar under the controlled zones at full power (the
  filter intervenes): median and p95 over repeated calls.  The issue's target: <= 1 ms per control step.
* Jitted PPO training chunks (default settings, 2048 envs) with the filter off and on: the training
  overhead.  The issue's target: <= 10 %.

Prints JSON, writes bench/safety_filter.json and regenerates bench/RESULTS.md (with bench/throughput.json).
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

from jaxforge.env import EnvConfig, HeatingEnv, wrap  # noqa: E402
from jaxforge.env.wrappers import controlled_zone_bounds, safe_zone_power, worst_case_line  # noqa: E402
from jaxforge.experiment import Experiment  # noqa: E402
from jaxforge.training import Trainer  # noqa: E402


def bench_call(iterations: int, calls: int) -> dict:
    """One filter call for one bar, as the edge controller makes it (host, jit, numpy in and out)."""
    env = wrap(HeatingEnv(EnvConfig(safety_filter="on", safety_iterations=iterations)))
    params = env.default_params("held-out")
    _, state = env.reset(jax.random.PRNGKey(0), params)
    # Drive the bar into the controlled zones at full power with the filter on, up to the first period it
    # reduces a zone: a hot bar it must act on.
    step = jax.jit(lambda s: env.step_env(jax.random.PRNGKey(1), s, jnp.ones(env.num_actions), params))
    for _ in range(int(params.max_steps)):
        *_, info = step(state)
        if np.any(info["filter_active"]):
            break
        state = step(state)[1]
    lp, ls = state.params, state.line
    lp_worst = worst_case_line(lp, params.line, params.safety_uncertainty)
    lo, hi = controlled_zone_bounds(env, params.line)
    limit = env.spec.max_temperature - float(params.safety_margin)
    zone_power = np.asarray(env.zone_powers(state, params, jnp.asarray(env.controlled_power(params.line.zone_max_power))))
    temperature = np.asarray(env.line.temperature(lp, ls))
    fn = jax.jit(lambda t, p: safe_zone_power(env.line, lp_worst, ls, t, p, env.config.controlled, lo, hi, limit,
                                              iterations))
    jax.block_until_ready(fn(temperature, zone_power))
    ms, flagged = [], None
    for _ in range(calls):
        t0 = time.perf_counter()
        out = fn(temperature, zone_power)
        _, scale, flagged = (np.asarray(x) for x in out)  # the host needs the powers: a transfer included
        ms.append(1e3 * (time.perf_counter() - t0))
    return {"iterations": iterations, "calls": calls, "call_ms_median": float(np.median(ms)),
            "call_ms_p95": float(np.percentile(ms, 95)), "zones_flagged": int(np.sum(flagged)),
            "scale": [float(s) for s in scale]}


def training_program(safety_filter: str, num_envs: int, updates: int, safety_zones: str = "controlled"):
    """A compiled PPO training chunk (default settings) with the filter as given, its initial state, and the
    row's fixed fields."""
    exp = Experiment().replace(ppo=dict(num_envs=num_envs, updates_per_chunk=updates,
                                        total_timesteps=num_envs * 16 * updates * 10),
                               env=dict(safety_filter=safety_filter, safety_zones=safety_zones), eval=dict(episodes=0))
    trainer = Trainer(exp)
    state = trainer.initial_state()
    t0 = time.perf_counter()
    program = trainer.chunk_jit.lower(state, trainer.hp).compile()
    compile_s = time.perf_counter() - t0
    run = lambda: program(state, trainer.hp)  # noqa: E731
    _, metrics = jax.block_until_ready(run())  # warm-up; the chunk's filter rate
    row = {"safety_filter": safety_filter, "safety_zones": safety_zones if safety_filter == "on" else "-",
           "num_envs": num_envs, "updates_per_call": updates, "compile_seconds": compile_s,
           "filter_rate": float(np.mean(metrics["filter_rate"])),
           "env_steps": num_envs * exp.ppo.num_steps * updates}
    return run, row


def bench_training(variants, num_envs: int, updates: int, repeats: int) -> list:
    """Each variant's chunk timed in turn, ``repeats`` rounds (interleaved: a shared machine's load changes
    between rows otherwise, and the overhead is a ratio of rows); the median of each."""
    programs = [training_program(f, num_envs, updates, z) for f, z in variants]
    times = [[] for _ in programs]
    for _ in range(repeats):
        for (run, _), t in zip(programs, times):
            t0 = time.perf_counter()
            jax.block_until_ready(run())
            t.append(time.perf_counter() - t0)
    rows = []
    for (_, row), t in zip(programs, times):
        med = float(np.median(t))
        rows.append(dict(row, median_seconds=med, env_steps_per_second=row["env_steps"] / med))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--iterations", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--envs", type=int, default=2048)
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    out = {"machine": machine(), "repeats": args.repeats, "call": [bench_call(k, args.calls) for k in args.iterations],
           "training": bench_training((("off", "controlled"), ("on", "controlled"), ("on", "all")),
                                      args.envs, args.updates, args.repeats)}
    off, on, on_all = (r["median_seconds"] for r in out["training"])
    out["training_overhead"] = on / off - 1.0
    out["training_overhead_all_zones"] = on_all / off - 1.0  # --safety-zones all: the fixed zones too
    print(json.dumps(out, indent=2))
    if args.results:
        path = Path(args.results)
        path.with_name("safety_filter.json").write_text(json.dumps(out, indent=2))
        throughput = path.with_name("throughput.json")
        if throughput.is_file():
            write_results(json.loads(throughput.read_text()), path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
