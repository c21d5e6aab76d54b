"""``python bench/safety_filter.py``: what the predictive safety filter costs, on this machine, in one run.

* One filter call for one bar (``jaxforge.env.wrappers.safe_zone_power``: the request, 0 W in the flagged
  zones and ``iterations`` secant steps, each one twin period at the hottest corner of the uncertainty),
  jitted on the host as the edge controller runs it, on a bar under the controlled zones at full power (the
  filter intervenes): median and p95 over repeated calls.  The issue's target: <= 1 ms per control step.
* Jitted PPO training chunks (default settings, 2048 envs) with the filter off and on: the training
  overhead.  The issue's target: <= 10 %.
* ``--whole-run``: the same variants trained to the end side by side (the default 25.2 M PPO steps, one
  seed each), a chunk of each in turn, so every state of the policy a run goes through is timed, not only the
  first updates of an untrained one; the overhead is the ratio of the sums of the chunks' times.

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


def compiled_chunk(exp: Experiment):
    """``(trainer, initial state, compiled PPO chunk, compile seconds)`` of the experiment ``exp``."""
    trainer = Trainer(exp)
    state = trainer.initial_state()
    t0 = time.perf_counter()
    program = trainer.chunk_jit.lower(state, trainer.hp).compile()
    return trainer, state, program, time.perf_counter() - t0


def training_program(safety_filter: str, num_envs: int, updates: int, safety_zones: str = "controlled"):
    """A compiled PPO training chunk (default settings) with the filter as given, its initial state, and the
    row's fixed fields."""
    exp = Experiment().replace(ppo=dict(num_envs=num_envs, updates_per_chunk=updates,
                                        total_timesteps=num_envs * 16 * updates * 10),
                               env=dict(safety_filter=safety_filter, safety_zones=safety_zones), eval=dict(episodes=0))
    trainer, state, program, compile_s = compiled_chunk(exp)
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


def parse_variant(text: str) -> tuple:
    """``FILTER[:ZONES[:WINDOW_MARGIN]]`` (``on:all:inf``) -> (filter, zones, window margin K)."""
    parts = text.split(":")
    if not 1 <= len(parts) <= 3 or parts[0] not in ("off", "on"):
        raise ValueError(f"--variants: {text!r} is not FILTER[:ZONES[:WINDOW_MARGIN]] (FILTER on or off)")
    zones = parts[1] if len(parts) > 1 else "controlled"
    margin = float(parts[2]) if len(parts) > 2 else Experiment().env.window_margin
    return parts[0], zones, margin


def bench_whole_training(variants, num_envs: int, total_timesteps: int, init_from: str = "") -> list:
    """Each variant (:func:`parse_variant`) trained from the same seed to ``total_timesteps``, one chunk of each in
    turn (the host's load moves over minutes; interleaved, every variant sees the same hours): the sum of each
    variant's chunk times (compilation left out) and its filter rate over the run.  ``init_from``: every variant
    starts from that run's trained policy (a trained policy's rollouts, what the later part of a run costs)."""
    runs = []
    for safety_filter, zones, margin in variants:
        exp = Experiment().replace(ppo=dict(num_envs=num_envs, total_timesteps=total_timesteps),
                                   env=dict(safety_filter=safety_filter, safety_zones=zones, window_margin=margin),
                                   eval=dict(episodes=0), finetune=dict(steps=0), run=dict(init_from=init_from))
        trainer, state, program, compile_s = compiled_chunk(exp)
        runs.append(dict(trainer=trainer, program=program, state=state, seconds=[], filter_rate=[],
                         compile_seconds=compile_s, safety_filter=safety_filter,
                         safety_zones=zones if safety_filter == "on" else "-", window_margin=margin))
    chunks = runs[0]["trainer"].ppo.num_chunks
    for _ in range(chunks):
        for r in runs:
            t0 = time.perf_counter()
            r["state"], metrics = jax.block_until_ready(r["program"](r["state"], r["trainer"].hp))
            r["seconds"].append(time.perf_counter() - t0)
            r["filter_rate"].append(float(np.mean(metrics["filter_rate"])))
            r["desired_100"] = float(np.asarray(metrics["desired_100"])[..., -1].mean())
    rows = []
    for r in runs:
        ppo = r["trainer"].ppo
        steps = ppo.num_chunks * ppo.updates_per_chunk * ppo.batch_size
        total = float(np.sum(r["seconds"]))
        rows.append({"safety_filter": r["safety_filter"], "safety_zones": r["safety_zones"],
                     "window_margin": r["window_margin"], "num_envs": num_envs, "init_from": init_from,
                     "env_steps": steps, "chunks": chunks, "compile_seconds": r["compile_seconds"],
                     "seconds": total, "env_steps_per_second": steps / total,
                     "chunk_seconds_median": float(np.median(r["seconds"])),
                     "filter_rate": float(np.mean(r["filter_rate"])), "desired_100_end": r["desired_100"]})
    return rows


MARK_RUN = "<!-- bench/safety_filter.py whole-run -->"
MARK_FROM = "<!-- bench/safety_filter.py from-run -->"


def write_run_section(out: dict, path: Path) -> None:
    """``--whole-run``'s section of RESULTS.md (one for runs from scratch, one for runs from a trained policy)."""
    from throughput import replace_section

    m, rows, start = out["machine"], out["training_run"], out["init_from"]
    mark = MARK_FROM if start else MARK_RUN
    table = [f"| {r['safety_filter']} | {r['safety_zones']} | {r['window_margin']:g} | {r['env_steps']:,} | "
             f"{r['seconds']:.0f} | {r['env_steps_per_second']:,.0f} | {100 * r['overhead']:+.1f} % | "
             f"{100 * r['filter_rate']:.3f} % | {100 * r['desired_100_end']:.2f} % |" for r in rows]
    flags = (f" --total-timesteps {out['total_timesteps']}" + (f" --init-from {start}" if start else "")
             + " --variants " + " ".join(f"{r['safety_filter']}:{r['safety_zones']}:{r['window_margin']:g}"
                                         if r["safety_filter"] == "on" else "off" for r in rows))
    what = (f"every variant starting from the trained policy of {start} (seed 0; a trained policy's rollouts: the later "
            "part of a run)" if start else "the default DRL_n PPO run from scratch")
    default = [r for r in rows if r["safety_filter"] == "on" and r["safety_zones"] == "all"
               and r["window_margin"] == Experiment().env.window_margin]
    verdict = (f" The default (every zone, window margin {default[0]['window_margin']:g} K): "
               f"{100 * default[0]['overhead']:+.1f} % against issue 20's at most 10 % "
               f"({'met' if default[0]['overhead'] <= 0.10 else 'not met'})." if default else "")
    lines = [mark, f"## The safety filter's training cost over whole runs (`python bench/safety_filter.py --whole-run"
             f"{flags}`, {m['cpu']}, {m['cores']} cores, {m['date']})", "",
             f"PPO at {rows[0]['num_envs']} envs, one seed, no fine-tuning, {what}: the variants trained side by side, "
             "one chunk of each in turn; the seconds are the sums of the chunks' times, compilation left out, the "
             "overhead against the first row.", "",
             "| filter | zones | window margin (K) | env steps | seconds | env steps/s | overhead | zone-steps filtered | "
             "desired (last 100 episodes) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |", *table, "",
             "Interleaved on a shared host: the ratios hold, the absolute rates are the hour's." + verdict, mark, ""]
    replace_section(path, mark, lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--iterations", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--envs", type=int, default=2048)
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    ap.add_argument("--whole-run", action="store_true",
                    help="train each variant to --total-timesteps side by side instead (bench/safety_filter_run.json)")
    ap.add_argument("--total-timesteps", type=int, default=Experiment().ppo.total_timesteps)
    ap.add_argument("--variants", nargs="+", default=["off", "on:controlled", "on:all"],
                    help="--whole-run: FILTER[:ZONES[:WINDOW_MARGIN]] each, the first the baseline "
                         "(default: off, on:controlled, on:all)")
    ap.add_argument("--init-from", default="", help="--whole-run: every variant starts from this run's policy")
    args = ap.parse_args(argv)
    if args.whole_run:
        variants = [parse_variant(v) for v in args.variants]
        rows = bench_whole_training(variants, args.envs, args.total_timesteps, args.init_from)
        off = rows[0]["seconds"]
        for r in rows:
            r["overhead"] = r["seconds"] / off - 1.0
        out = {"machine": machine(), "training_run": rows, "total_timesteps": args.total_timesteps,
               "init_from": args.init_from}
        print(json.dumps(out, indent=2))
        if args.results:
            name = "safety_filter_run_from.json" if args.init_from else "safety_filter_run.json"
            Path(args.results).with_name(name).write_text(json.dumps(out, indent=2))
            write_run_section(out, Path(args.results))
        return 0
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
