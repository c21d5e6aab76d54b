"""``python bench/estimator.py``: what the estimator costs, on this machine, in one run.

* One estimator update (predict every member over a control period, correct by the period's readings) for
  one bar, jitted on the host as the edge controller runs it: median and p95 over repeated calls, for
  ensembles of 16, 32 (the default) and 64 members.  The issue's target: <= 10 ms on a 2-core CPU.
* The env step with the ``estimated`` observation (faulty pyrometers and the estimator in the loop) against
  the ``full`` one at the same number of envs: what training on the estimate costs.

Prints JSON, writes bench/estimator.json and regenerates bench/RESULTS.md (with bench/throughput.json).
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
from jaxforge.estimate import Estimator, EstimatorConfig, estimator_params, measurement  # noqa: E402
from jaxforge.twin import HeatingLine, default_line, line_config, line_params  # noqa: E402


def bench_update(n_members: int, calls: int) -> dict:
    line = default_line()
    cfg = line_config(line)
    twin = HeatingLine(cfg)
    lp = line_params(line, cfg)
    est = Estimator(EstimatorConfig(line=cfg, n_members=n_members))
    params = estimator_params(lp)
    # A bar under zones 3-4 (a pyrometer every 0.55 m): readings from the twin itself plus noise.
    s = twin.initial_state(lp, temperature_c=20.0, head_position=0.0)
    recipe = jnp.asarray(line.recipe_power, jnp.float32)
    for _ in range(120):
        s, rec = twin.step(lp, s, recipe)
    temps = twin.temperature(lp, s)[0]
    true, present, _ = twin.pyrometer_view(lp, s.tail[0], temps, s.sheared[0])
    update = jax.jit(est.update)
    state = est.init(params, jax.random.PRNGKey(0), s.tail[0] - 0.2)
    rng = np.random.default_rng(0)
    times = []
    for k in range(calls + 20):
        m = measurement(np.asarray(true) + rng.normal(0, 3, true.shape), present, rec.zone_power,
                        np.float32(s.tail[0]) + 0.0, 0)
        t0 = time.perf_counter()
        out = update(params, state, m)
        jax.block_until_ready(out.bar.enthalpy)
        if k >= 20:  # after the compile and a warm-up
            times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"n_members": n_members, "calls": calls, "update_ms_median": float(np.median(ms)),
            "update_ms_p95": float(np.percentile(ms, 95)), "n_readings": int(np.sum(present))}


def bench_env(observation: str, num_envs: int, steps: int, repeats: int) -> dict:
    sensors = "faulty" if observation != "full" else "ideal"
    env = wrap(HeatingEnv(EnvConfig(observation=observation, sensors=sensors)))
    params = env.default_params("train")
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), num_envs), params)
    action = jnp.zeros((num_envs, env.num_actions))

    @jax.jit
    def run(state, key):
        def body(s, k):
            _, s, r, *_ = jax.vmap(env.step, in_axes=(0, 0, None, None))(jax.random.split(k, num_envs), s, action[0],
                                                                        params)
            return s, r
        return jax.lax.scan(body, state, jax.random.split(key, steps))

    t0 = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.PRNGKey(2 + r)))
        rates.append(num_envs * steps / (time.perf_counter() - t0))
    return {"observation": observation, "num_envs": num_envs, "steps": steps,
            "env_steps_per_second": float(np.median(rates)), "compile_s": compile_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--members", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--env-envs", type=int, default=256)
    ap.add_argument("--env-steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    args = ap.parse_args(argv)
    out = {"machine": machine(), "update": [bench_update(m, args.calls) for m in args.members],
           "env": [bench_env(o, args.env_envs, args.env_steps, args.repeats) for o in ("full", "estimated")]}
    full, est = (r["env_steps_per_second"] for r in out["env"])
    out["env_estimated_vs_full"] = est / full
    print(json.dumps(out, indent=2))
    if args.results:
        path = Path(args.results)
        path.with_name("estimator.json").write_text(json.dumps(out, indent=2))
        throughput = path.with_name("throughput.json")
        if throughput.is_file():
            write_results(json.loads(throughput.read_text()), path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
