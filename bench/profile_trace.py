#!/usr/bin/env python
"""Where the time goes inside one compiled program: XLA's thunks (fusions, dots, sorts) ranked by time.

Runs the program once under ``jax.profiler.trace`` (a Perfetto trace), adds up the time of every thunk
over the run, and names each with what the optimised HLO says it computes (shape and the JAX operation
it came from).  What bench/RESULTS.md says about where the time goes was found this way.

    python bench/profile_trace.py env --num-envs 8192 [--top 25] [--json]
    python bench/profile_trace.py twin --num-envs 8192
    python bench/profile_trace.py train --num-envs 2048
    python bench/profile_trace.py env --num-envs 2048 --line radial8.toml [--safety-filter off]
    python bench/profile_trace.py env --num-envs 2048 --env mode=production --env observation=tracked

``env``: the full env step with auto-reset (what training runs); ``twin``: the twin's step alone;
``train``: one jitted PPO training chunk (rollout, GAE, epochs), default network and update settings.
``--line``: another line file (the radial model: a line with ``radial_rings``); ``--safety-filter``: the
experiment's filter setting replaced (env), to see what the filter's predictions cost; ``--env KEY=VALUE``: an
env setting of the experiment (the production env on the bar tracker: ``mode=production``,
``observation=tracked``, ``safety_state=tracked``).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxforge.experiment import Experiment, build_env
from jaxforge.training import Trainer

#: Trace events that are the runtime's own bookkeeping, not a thunk of the program.
_RUNTIME = ("ThunkExecutor", "$", "PjitFunction", "SlinkyThreadPool", "CommonPjRt", "PjRt", "end: ", "start: ")
#: Control-flow thunks: their time is the time of the thunks inside them, which are ranked themselves.
_CONTROL_FLOW = re.compile(r"^(while|conditional|call)(\.\d+)?$")


def _program(kind: str, num_envs: int, steps: int, line_file: str = "", safety_filter: str | None = None,
             env_settings: dict | None = None):
    """(compiled, args, env steps per call) of the program to profile."""
    if kind == "train":
        cfg = Experiment().replace(ppo=dict(num_envs=num_envs, updates_per_chunk=1,
                                            total_timesteps=num_envs * 16 * 10), eval=dict(episodes=0))
        trainer = Trainer(cfg)
        state = trainer.initial_state()
        return trainer.chunk_jit.lower(state, trainer.hp).compile(), (state, trainer.hp), num_envs * cfg.ppo.num_steps
    exp = Experiment().replace(line=dict(file=line_file)) if line_file else Experiment()
    exp = exp.replace(env=dict(env_settings or {})).validate()
    env, params = build_env(exp, safety_filter=safety_filter)
    _, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), num_envs), params)
    zone_power = jnp.asarray(env.config.plant.recipe_power, jnp.float32)
    action = jnp.zeros(env.action_space(params).shape, jnp.float32)

    def body(s, k):
        if kind == "twin":
            return s.replace(line=jax.vmap(lambda p, l: env.line.step(p, l, zone_power)[0])(s.params, s.line)), None
        return jax.vmap(env.step, (0, 0, None, None))(jax.random.split(k, num_envs), s, action, params)[1], None

    def run(s, key):
        return jax.lax.scan(body, s, jax.random.split(key, steps))[0]

    return jax.jit(run).lower(state, jax.random.PRNGKey(1)).compile(), (state, jax.random.PRNGKey(1)), num_envs * steps


def _describe(hlo: str, name: str) -> tuple[str, str]:
    """(result shape, JAX operation) of the HLO instruction ``name``, from the optimised module's text."""
    line = re.search(r"^\s*%" + re.escape(name) + r" = (\S+) .*$", hlo, re.M)
    if not line:
        return "", ""
    op = re.search(r'op_name="([^"]*)"', line.group(0))
    return line.group(1).split("{")[0], "/".join(op.group(1).split("/")[-2:]) if op else ""


def profile(kind: str, num_envs: int, steps: int = 20, top: int = 25, line_file: str = "",
            safety_filter: str | None = None, env_settings: dict | None = None) -> dict:
    compiled, args, env_steps = _program(kind, num_envs, steps, line_file, safety_filter, env_settings)
    jax.block_until_ready(compiled(*args))  # warm-up
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        trace_file = next(Path(tmp).rglob("*.json.gz"))
        trace = json.load(gzip.open(trace_file))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(_RUNTIME) and not _CONTROL_FLOW.match(e["name"]):
            total[e["name"]] += e.get("dur", 0.0)  # microseconds
            calls[e["name"]] += 1
    hlo = compiled.as_text()
    busy = sum(total.values())
    rows = []
    for name, us in total.most_common(top):
        shape, op = _describe(hlo, name)
        rows.append({"thunk": name, "calls": calls[name], "ms": us / 1e3, "share": us / busy,
                     "ns_per_env_step": 1e3 * us / env_steps, "shape": shape, "op": op})
    return {"kind": kind, "num_envs": num_envs, "env_steps": env_steps, "wall_seconds_unprofiled": wall,
            "ns_per_env_step_unprofiled": 1e9 * wall / env_steps, "thunk_ms_total": busy / 1e3,
            "thunks": len(total), "top": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("kind", choices=("env", "twin", "train"))
    ap.add_argument("--num-envs", type=int, default=8192)
    ap.add_argument("--steps", type=int, default=20, help="env steps per profiled call (env, twin)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--line", default="", help="line file (default: the default line)")
    ap.add_argument("--safety-filter", choices=("on", "off"), default=None, help="replace the experiment's filter")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="an env setting of the experiment (repeatable), e.g. mode=production")
    args = ap.parse_args(argv)
    if args.num_envs < 1 or args.steps < 1 or args.top < 1:
        raise SystemExit("--num-envs, --steps and --top must be >= 1")
    env_settings = {}
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--env takes KEY=VALUE (an env setting of the experiment), got {item!r}")
        env_settings[key.replace("-", "_")] = value
    out = profile(args.kind, args.num_envs, args.steps, args.top, args.line, args.safety_filter, env_settings)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['kind']}, {out['num_envs']} envs: {out['ns_per_env_step_unprofiled']:,.0f} ns per env step "
          f"without the profiler; {out['thunks']} distinct thunks, {out['thunk_ms_total']:,.1f} ms of thunk time")
    print(f"{'ms':>8} {'share':>6} {'ns/step':>8} {'calls':>6}  thunk / result / JAX op")
    for r in out["top"]:
        print(f"{r['ms']:8.1f} {100 * r['share']:5.1f}% {r['ns_per_env_step']:8.0f} {r['calls']:6d}  "
              f"{r['thunk']} / {r['shape']} / {r['op']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
