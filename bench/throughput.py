#!/usr/bin/env python
"""Environment-only throughput of the twin: env steps/s and segment updates/s against num_envs.

The full env step (twin sub-steps, reward, observation, auto-reset) under ``jit(vmap)`` with fixed
actions, medians over repeats after a warm-up, compile time apart.  Prints JSON and rewrites
bench/RESULTS.md with the machine it ran on.

    python bench/throughput.py [--json] [--envs 1 64 512 2048 8192 32768] [--e2e-envs 256 2048 8192]

Also: end-to-end PPO training env steps/s (rollout + GAE + epochs, the default network and update
settings) at ``--e2e-envs`` and with 8 seeds vmapped, and a profile of where an env step's time goes
(the twin's sub-steps, reward, observation, auto-reset), each part jitted and timed on its own.
The comparison with the usual stack is bench/vs_baseline.py.

    python bench/throughput.py --radial 8 [--envs 2048]

compares only the env step with 8 rings per segment (the radial model) against 1-D, writes bench/radial.json and
re-renders RESULTS.md from the JSON files already there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxforge.experiment import Experiment, build_env
from jaxforge.devices import batch_mesh, mesh_size
from jaxforge.training import Trainer, environment_mesh
from jaxforge.twin import HeatingLine


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def bench_env(num_envs: int, steps: int, repeats: int, rollout: int = 16, devices: int = 1, line_file: str = "") -> dict:
    """The env step with auto-reset, two ways: a fresh episode drawn at every step (gymnax's way), and
    the episodes drawn ahead once per ``rollout`` steps (what the trainer does, ``PPOConfig.reset_pool``).
    With several ``devices`` (0: all) the environments are sharded over them, as in training.  ``line_file``:
    another line than the default (the radial comparison)."""
    mesh = environment_mesh(devices, num_envs)
    env, params = build_env(Experiment().replace(line=dict(file=line_file)) if line_file else Experiment())
    n_seg, n_sub = env.config.line.n_segments, env.config.line.n_substeps
    v_reset = jax.vmap(env.reset, (0, None))

    def env_step(state, k, pool=None):
        ahead = () if pool is None else (pool,)
        _, state, r, *_ = jax.vmap(env.step, (0, 0, None, None) + (0,) * len(ahead))(
            jax.random.split(k, num_envs), state, jnp.zeros(env.num_actions), params, *ahead)
        return state, r

    def run(state, key):
        state, r = jax.lax.scan(env_step, state, jax.random.split(key, steps))
        return state, r.sum()

    def run_drawn_ahead(state, key):
        def rollout_body(state, k):
            k_pool, k_steps = jax.random.split(k)
            pool = v_reset(jax.random.split(k_pool, num_envs), params)
            return jax.lax.scan(lambda s, k: env_step(s, k, pool), state, jax.random.split(k_steps, rollout))

        state, r = jax.lax.scan(rollout_body, state, jax.random.split(key, max(1, steps // rollout)))
        return state, r.sum()

    _, state = v_reset(jax.random.split(jax.random.PRNGKey(0), num_envs), params)
    if mesh is not None:
        from jax.sharding import NamedSharding, PartitionSpec

        state = jax.device_put(state, NamedSharding(mesh, PartitionSpec("envs")))
    out = {}
    for name, fn, n_steps in (("", run, steps), ("_drawn_ahead", run_drawn_ahead, max(1, steps // rollout) * rollout)):
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(state, jax.random.PRNGKey(1)).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(state, jax.random.PRNGKey(1)))  # warm-up
        times = []
        for i in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + i)))
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        sps = num_envs * n_steps / med
        out.update({f"compile_seconds{name}": compile_s, f"median_seconds{name}": med,
                    f"env_steps_per_second{name}": sps, f"segment_updates_per_second{name}": sps * n_seg * n_sub})
    return {"num_envs": num_envs, "steps": steps, "rollout": rollout, **out, "segments": n_seg, "substeps": n_sub,
            "n_radial": env.config.line.n_radial, "devices": mesh_size(mesh)}


def replace_section(path: Path, mark: str, lines: list) -> None:
    """Put a benchmark's section (``lines``, opening and closing with its ``mark`` comment) into the results
    file ``path``, in place of the section of the same mark (at the end when it has none)."""
    text = path.read_text() if path.is_file() else "# Benchmark results\n"
    text = re.sub(rf"{re.escape(mark)}.*?{re.escape(mark)}\n*", "", text, flags=re.S)
    path.write_text(text.rstrip("\n") + "\n\n" + "\n".join(lines))


def machine() -> dict:
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
            "devices": f"{len(jax.devices())} x {jax.devices()[0].device_kind}"}


def _median_time(compiled, *args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_e2e(num_envs: int, num_seeds: int, repeats: int, updates: int = 4, devices: int = 1) -> dict:
    """Env steps/s of jitted PPO training chunks (default network and update settings), the environments
    sharded over ``devices`` (0: all) as ``train.py --devices`` does."""
    cfg = Experiment().replace(ppo=dict(num_envs=num_envs, updates_per_chunk=updates,
                                        total_timesteps=num_envs * 16 * updates * 10),
                               run=dict(num_seeds=num_seeds, devices=devices), eval=dict(episodes=0))
    trainer = Trainer(cfg)
    state = trainer.initial_state()
    t0 = time.perf_counter()
    program = trainer.chunk_jit.lower(state, trainer.hp).compile()
    compiled = lambda s: program(s, trainer.hp)  # noqa: E731
    compile_s = time.perf_counter() - t0
    med = _median_time(lambda s: compiled(s)[0].env_steps, state, repeats=repeats)
    steps = num_envs * cfg.ppo.num_steps * updates * num_seeds
    return {"num_envs": num_envs, "num_seeds": num_seeds, "updates_per_call": updates, "compile_seconds": compile_s,
            "median_seconds": med, "env_steps_per_second": steps / med, "devices": mesh_size(trainer.mesh)}


def profile_step(num_envs: int, steps: int, repeats: int) -> dict:
    """ns per env step of each part of the env step, each jitted on its own over ``num_envs`` envs."""
    env, params = build_env(Experiment())
    _, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), num_envs), params)
    zone_power = jnp.asarray(env.config.plant.recipe_power, jnp.float32)
    action = jnp.zeros(env.num_actions)
    pool = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(2), num_envs), params)

    def scanned(fn):
        def run(state, key, pool):
            return jax.lax.scan(lambda s, k: (fn(s, k, pool), None), state, jax.random.split(key, steps))[0]
        return run

    line3 = HeatingLine(dataclasses.replace(env.config.line, n_substeps=3))
    parts = {
        "twin step (sub-steps: movement, coil overlap, losses, Curie, shear)": lambda s, k, _: s.replace(
            line=jax.vmap(lambda p, l: env.line.step(p, l, zone_power)[0])(s.params, s.line)),
        "twin step with 3 sub-steps (the warm-hold search's; guards against a codegen cliff)": lambda s, k, _: s.replace(
            line=jax.vmap(lambda p, l: line3.step(p, l, zone_power)[0])(s.params, s.line)),
        "env step without reset (twin + shield + reward + observation)": lambda s, k, _: jax.vmap(
            env.step_env, (0, 0, None, None))(jax.random.split(k, num_envs), s, action, params)[1],
        "env step with auto-reset (a fresh episode drawn at every step, as gymnax does)": lambda s, k, _: jax.vmap(
            env.step, (0, 0, None, None))(jax.random.split(k, num_envs), s, action, params)[1],
        "env step with auto-reset from episodes drawn ahead (what training runs)": lambda s, k, pool: jax.vmap(
            env.step, (0, 0, None, None, 0))(jax.random.split(k, num_envs), s, action, params, pool)[1],
        "reset alone": lambda s, k, _: jax.vmap(env.reset, (0, None))(jax.random.split(k, num_envs), params)[1],
        "observation alone": lambda s, k, _: s.replace(extras=dict(
            s.extras, episode_return=jax.vmap(env.observation, (0, None))(s, params)[:, 0])),
        "reward alone": lambda s, k, _: s.replace(extras=dict(
            s.extras, episode_return=jax.vmap(env.reward, (0, 0, None))(s, s, params)[0])),
    }
    out = {}
    for name, fn in parts.items():
        compiled = jax.jit(scanned(fn)).lower(state, jax.random.PRNGKey(1), pool).compile()
        med = _median_time(compiled, state, jax.random.PRNGKey(1), pool, repeats=repeats)
        out[name] = 1e9 * med / (num_envs * steps)
    return {"num_envs": num_envs, "ns_per_env_step": out}


def _rows(runs: list, n_keys: int, cells) -> list:
    """Markdown rows: ``cells(r)`` then compile time and peak memory; a run that failed twice says so
    under its first ``n_keys`` arguments."""
    out = []
    for r in runs:
        if r.get("failed"):
            out.append("| " + " | ".join(str(a) for a in r["args"][:n_keys]) + " | failed or hung twice | | |")
        else:
            values = cells(r) + [f"{r['compile_seconds']:.1f}", f"{r['peak_rss_mb']:.0f}"]
            out.append("| " + " | ".join(str(v) for v in values) + " |")
    return out


def write_results(results: dict, path: Path) -> None:
    lines = ["# Benchmark results", "",
             f"Machine: {results['machine']['cpu']}, {results['machine']['cores']} cores, "
             f"jax {results['machine']['jax']}, {results['machine']['date']}"
             + (f", devices: {results['machine']['devices']}" if "devices" in results["machine"] else "") + ".", "",
             "Regenerated by `python bench/throughput.py`; medians of repeated runs after a warm-up, measured in one run.",
             "", "## Environment only (full env step: twin, reward, observation, auto-reset)", "",
             "| num_envs | env steps/s | segment updates/s | episodes drawn ahead: env steps/s | segment updates/s "
             "| compile (s) | peak memory (MB) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += _rows(results["env_only"], 1, lambda r: [
        r["num_envs"], f"{r['env_steps_per_second']:,.0f}", f"{r['segment_updates_per_second']:,.0f}",
        f"{r['env_steps_per_second_drawn_ahead']:,.0f}", f"{r['segment_updates_per_second_drawn_ahead']:,.0f}"])
    lines += ["", "A segment update is one segment through one sub-step (40 segments x 2 sub-steps per env step). "
              "The first pair of columns draws a fresh episode for every env at every step (gymnax's auto-reset); "
              "the second draws each env's next episode once per 16-step rollout, as the trainer does "
              "(`PPOConfig.reset_pool`).", ""]
    if results.get("end_to_end"):
        lines += ["## End to end (jitted PPO: rollout, GAE, 4 epochs x 4 minibatches, 64x64 MLPs)", "",
                  "| num_envs | seeds | env steps/s | compile (s) | peak memory (MB) |", "| --- | --- | --- | --- | --- |"]
        lines += _rows(results["end_to_end"], 2,
                       lambda r: [r["num_envs"], r["num_seeds"], f"{r['env_steps_per_second']:,.0f}"])
        lines.append("")
    if results.get("profile") and not results["profile"].get("failed"):
        prof = results["profile"]
        lines += [f"## Where an env step's time goes ({prof['num_envs']} envs, each part jitted alone)", "",
                  "| part | ns per env step |", "| --- | --- |"]
        for name, ns in prof["ns_per_env_step"].items():
            lines.append(f"| {name} | {ns:,.0f} |")
        lines.append("")
    lines += ["Each row ran in its own process (peak memory = that process's max RSS, JAX and XLA included).", ""]
    baseline = path.with_name("baseline.json")
    if baseline.is_file():
        b = json.loads(baseline.read_text())
        e, t, r, a = b["env_only"], b["end_to_end"], b["ratios"], b["agreement"]
        lines += ["## Against the usual stack (`python bench/vs_baseline.py`, one run, "
                  f"{b['machine']['cpu']}, {b['machine']['date']})", "",
                  "| | env steps/s | jaxforge / it |", "| --- | --- | --- |",
                  f"| jaxforge env, jit(vmap), 8192 envs | {e['jaxforge_8192']:,.0f} | |",
                  *([f"| jaxforge env, 8192 envs, episodes drawn ahead per 16-step rollout (as in training) | "
                     f"{e['jaxforge_8192_drawn_ahead']:,.0f} | |"] if "jaxforge_8192_drawn_ahead" in e else []),
                  f"| numpy env, one env at a time from Python (16 envs) | {e['numpy_one_env_at_a_time']:,.0f} | "
                  f"{r['env_only_vs_python_loop']:,.0f} x"
                  + (f" ({r['env_only_drawn_ahead_vs_python_loop']:,.0f} x drawn ahead)"
                     if "env_only_drawn_ahead_vs_python_loop" in r else "") + " |",
                  f"| numpy env vectorised over 2048 envs | {e['numpy_vectorised_2048']:,.0f} | "
                  f"{r['env_only_vs_numpy_vectorised']:,.1f} x |",
                  f"| jaxforge PPO end to end, 2048 envs | {t['jaxforge_ppo_2048']:,.0f} | |",
                  f"| Stable-Baselines3 PPO defaults, 8 numpy envs (torch {t['sb3']['torch']}) | "
                  f"{t['sb3_ppo_defaults_8_envs']:,.0f} | {r['end_to_end_vs_sb3']:,.0f} x |", "",
                  f"Equal work: on a fixed random schedule the numpy environment and the twin agree to "
                  f"{a['max_exit_difference_k']:.3f} K in exit temperature and {a['max_reward_difference']:.4f} in "
                  f"reward per step ({a['pieces_compared']} pieces, float64 against float32).", ""]
    estimator = path.with_name("estimator.json")
    if estimator.is_file():
        e = json.loads(estimator.read_text())
        lines += [f"## The estimator (`python bench/estimator.py`, one run, {e['machine']['cpu']}, "
                  f"{e['machine']['date']})", "",
                  "One update of the ensemble filter for one bar (predict over a control period, correct by its "
                  "readings), jitted on the host as the edge controller runs it:", "",
                  "| members | readings | update median (ms) | p95 (ms) |", "| --- | --- | --- | --- |"]
        lines += [f"| {u['n_members']} | {u['n_readings']} | {u['update_ms_median']:.2f} | {u['update_ms_p95']:.2f} |"
                  for u in e["update"]]
        lines += ["", "| env step, observation | envs | env steps/s |", "| --- | --- | --- |"]
        lines += [f"| {r['observation']} | {r['num_envs']} | {r['env_steps_per_second']:,.0f} |" for r in e["env"]]
        lines += ["", f"Training on the estimate (32 members, faulty pyrometers) runs the env at "
                  f"{e['env_estimated_vs_full']:.3f} x the speed of the full observation.", ""]
    mpc = path.with_name("mpc.json")
    if mpc.is_file():
        m = json.loads(mpc.read_text())
        d, pol = m["deployed"], m["policy"]
        lines += [f"## MPC (`python bench/mpc.py`, one run, {m['machine']['cpu']}, {m['machine']['date']})", "",
                  "One control step of the receding-horizon controller (the jitted solve the edge controller calls, "
                  "warm-started from the previous step's plan) on states along a held-out production bar; the "
                  f"control period is {m['control_period_s']:g} s:", "",
                  "| horizon (periods) | Adam steps | members | solve median (ms) | p95 (ms) | compile (s) |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r['horizon']} | {r['iterations']} | {r['members']} | {r['solve_ms_median']:.1f} | "
                  f"{r['solve_ms_p95']:.1f} | {r['compile_s']:.1f} |" for r in m["solve"]]
        lines += ["", f"Deployed settings (horizon {d['horizon']}, {d['iterations']} steps): p95 <= 1 s "
                  f"{'met' if d['meets_1_s_p95'] else 'NOT met'}. The policy's inference (64x64 actor-critic, one "
                  f"observation, jitted): median {pol['inference_ms_median']:.3f} ms, p95 "
                  f"{pol['inference_ms_p95']:.3f} ms.", ""]
        if "production" in m:
            q = m["production"]
            lines += [f"Continuous production (`ShiftPlanner`: every bar in the heater, {q['bar_slots']} slots of "
                      f"{q['segments']} segments), horizon {q['horizon']}, {q['iterations']} steps, {q['calls']} calls "
                      f"along a held-out shift under the recipe ({q['stopped_calls']} of them stopped): median "
                      f"{q['solve_ms_median']:.1f} ms, p95 {q['solve_ms_p95']:.1f} ms, compile {q['compile_s']:.1f} s.",
                      ""]
    radial = path.with_name("radial.json")
    if radial.is_file():
        rad = json.loads(radial.read_text())
        lines += [f"## The radial model (`python bench/throughput.py --radial {rad['n_radial']}`, one run, "
                  f"{rad['machine']['cpu']}, {rad['machine']['date']})", "",
                  f"The default line's env step with {rad['n_radial']} rings per segment (the line file with "
                  f"`radial_rings = {rad['n_radial']}`, docs/physics.md \"Surface and core\") against the 1-D twin, "
                  f"{rad['num_envs']} envs, both measured in this run:", "",
                  "| twin | env steps/s | episodes drawn ahead: env steps/s | compile (s) | peak memory (MB) |",
                  "| --- | --- | --- | --- | --- |"]
        lines += _rows([rad["lumped"], rad["radial"]], 1, lambda r: [
            "1-D" if r["n_radial"] == 1 else f"{r['n_radial']} rings", f"{r['env_steps_per_second']:,.0f}",
            f"{r['env_steps_per_second_drawn_ahead']:,.0f}"])
        met = "met" if min(rad["ratio"], rad["ratio_drawn_ahead"]) >= 0.25 else "not met"
        lines += ["", f"Radial / 1-D: {rad['ratio']:.3f} (fresh draw), {rad['ratio_drawn_ahead']:.3f} (drawn ahead); "
                  f"the target is at least 0.25 ({met}; bench/NOTES.md, \"The radial model\").", ""]
    # Sections other benchmarks write between their own markers (bench/deploy_latency.py) are kept as they are.
    if path.is_file():
        # (a mark may name its part after the file: "bench/edge_filter.py production")
        kept = re.findall(r"(<!-- (bench/[\w.]+(?: [\w-]+)?) -->\n.*?<!-- \2 -->)", path.read_text(), flags=re.S)
        lines += [block for block, _ in kept] + [""]
    safety = path.with_name("safety_filter.json")
    if safety.is_file():
        f = json.loads(safety.read_text())
        lines += [f"## The safety filter (`python bench/safety_filter.py`, one run, {f['machine']['cpu']}, "
                  f"{f['machine']['date']})", "",
                  "One call of `safe_zone_power` for one bar under the controlled zones at full power (the filter "
                  "intervenes), jitted on the host as the edge controller runs it:", "",
                  "| search iterations | predicted periods | zones reduced | call median (ms) | p95 (ms) |",
                  "| --- | --- | --- | --- | --- |"]
        lines += [f"| {c['iterations']} | {2 + c['iterations']} | {c['zones_flagged']} | {c['call_ms_median']:.2f} | "
                  f"{c['call_ms_p95']:.2f} |" for c in f["call"]]
        lines += ["", "| PPO training, filter | zones filtered | envs | env steps/s |", "| --- | --- | --- | --- |"]
        lines += [f"| {r['safety_filter']} | {r.get('safety_zones', 'controlled' if r['safety_filter'] == 'on' else '-')}"
                  f" | {r['num_envs']} | {r['env_steps_per_second']:,.0f} |" for r in f["training"]]
        lines += ["", f"The filter adds {100 * f['training_overhead']:.0f} % to the time of a run's first updates"
                  + (f" ({100 * f['training_overhead_all_zones']:.0f} % filtering every zone, `--safety-zones all`)"
                     if "training_overhead_all_zones" in f else "")
                  + f" (medians of {f.get('repeats', 3)} calls of {f['training'][0]['updates_per_call']} updates, "
                  f"{'the rows timed in turn, ' if 'repeats' in f else ''}one run{f.get('load_note', '')}): the "
                  "first periods of episodes that start together, mostly before a bar reaches zones 3-5. A whole run "
                  "costs more: `--whole-run` (its sections below).", ""]
    notes = Path(__file__).with_name("NOTES.md")
    if notes.is_file():
        lines += [notes.read_text()]
    path.write_text("\n".join(lines))


def _isolated(kind: str, args: list, timeout: float) -> dict:
    """Run one measurement in a fresh process: its own peak memory, and a run that fails or hangs (the
    vmapped seeds once deadlocked jaxlib's batched QR, bench/NOTES.md) cannot stall the whole benchmark:
    it is retried once."""
    cmd = [sys.executable, __file__, "--one", kind] + [str(a) for a in args]
    for attempt in (1, 2):
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            print(f"{kind} {args}: timed out after {timeout:.0f} s (attempt {attempt})", file=sys.stderr)
            continue
        if proc.returncode == 0:
            return json.loads(proc.stdout.strip().splitlines()[-1])
        print(proc.stderr[-2000:], file=sys.stderr)
    return {"kind": kind, "args": args, "failed": True}


def _one(kind: str, values: list) -> None:
    if kind == "env":
        out = bench_env(int(values[0]), int(values[1]), int(values[2]), devices=int(values[3]),
                        line_file=values[4] if len(values) > 4 else "")
    elif kind == "e2e":
        out = bench_e2e(int(values[0]), int(values[1]), int(values[2]), updates=int(values[3]),
                        devices=int(values[4]))
    else:
        out = profile_step(int(values[0]), int(values[1]), int(values[2]))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--one"]:
        _one(argv[1], argv[2:])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 64, 512, 2048, 8192, 32768])
    ap.add_argument("--e2e-envs", type=int, nargs="*", default=[256, 2048, 8192])
    ap.add_argument("--e2e-seeds", type=int, default=8, help="seeds of the vmapped multi-seed run (at 2048 envs)")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    ap.add_argument("--devices", type=int, default=0,
                    help="devices to shard the environments over (0: all visible); a num_envs they do not "
                         "divide runs on one device (each row's JSON says how many it used)")
    ap.add_argument("--radial", type=int, default=0, metavar="N",
                    help="only compare the env step with N rings per segment against the 1-D twin at --envs (one "
                         "value, default 2048): writes bench/radial.json and rewrites RESULTS.md from the other "
                         "JSON files")
    args = ap.parse_args(argv)
    if args.radial:
        return radial_main(args)
    try:  # a bad device count fails here, before any subprocess compiles
        d = mesh_size(batch_mesh(args.devices, "envs"))
    except ValueError as err:
        ap.error(str(err))
    on = lambda n: d if n % d == 0 else 1  # noqa: E731  (num_envs=1 and the like run on one device)
    env_only = [_isolated("env", [n, args.steps, args.repeats, on(n)], 900) for n in args.envs]
    e2e = [_isolated("e2e", [n, 1, args.repeats, 4, on(n)], 900) for n in args.e2e_envs]
    if args.e2e_seeds and args.e2e_envs:
        e2e.append(_isolated("e2e", [2048, args.e2e_seeds, args.repeats, 2, on(2048)], 900))
    results = {
        "end_to_end": e2e,
        "profile": None if args.no_profile else _isolated("profile", [8192, 20, args.repeats], 900),
        "machine": machine(),
        "env_only": env_only,
    }
    if args.results:
        Path(args.results).with_name("throughput.json").write_text(json.dumps(results, indent=2))
        write_results(results, Path(args.results))
    print(json.dumps(results, indent=None if args.json else 2))
    return 0


def radial_main(args) -> int:
    """``--radial N``: the default line's env step at N rings per segment against 1-D, in one run."""
    import tempfile

    from jaxforge.twin.description import default_line, line_to_toml

    if args.radial < 2:
        raise SystemExit(f"--radial must be >= 2 rings, got {args.radial}")
    envs = args.envs[0] if args.envs != [1, 64, 512, 2048, 8192, 32768] else 2048
    text = line_to_toml(default_line(), "the default line with rings (bench/throughput.py --radial)")
    text = text.replace("radial_rings = 1", f"radial_rings = {args.radial}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"radial{args.radial}.toml"
        path.write_text(text)
        lumped = _isolated("env", [envs, args.steps, args.repeats, 1], 900)
        radial = _isolated("env", [envs, args.steps, args.repeats, 1, str(path)], 900)
    out = {"n_radial": args.radial, "num_envs": envs, "machine": machine(), "lumped": lumped, "radial": radial}
    if not lumped.get("failed") and not radial.get("failed"):
        out["ratio"] = radial["env_steps_per_second"] / lumped["env_steps_per_second"]
        out["ratio_drawn_ahead"] = radial["env_steps_per_second_drawn_ahead"] / lumped["env_steps_per_second_drawn_ahead"]
    if args.results:
        Path(args.results).with_name("radial.json").write_text(json.dumps(out, indent=2))
        throughput = Path(args.results).with_name("throughput.json")
        if throughput.is_file() and "ratio" in out:
            write_results(json.loads(throughput.read_text()), Path(args.results))
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
