#!/usr/bin/env python
"""jaxforge against the usual stack, measured side by side in one run on the same machine.

    pip install -e ".[baseline]"            # gymnasium, stable-baselines3 (and torch 2.13.0 CPU, installed first)
    python bench/vs_baseline.py [--json]

* Equal work: the numpy environment (bench/numpy_env.py: the same physics, observation and reward in
  float64) and the twin run the same fixed random schedule from the same nominal bar; the exit
  temperatures and rewards must agree before anything is timed.
* Env only: jaxforge's jitted vmapped env at 8192 environments (a fresh episode drawn at every step, and
  drawn once per 16-step rollout as the trainer does), against the numpy environment stepped
  one environment at a time from Python (16 environments in a loop), and against the numpy environment
  vectorised over 2048 environments.
* End to end: jaxforge PPO at 2048 environments (default settings) against Stable-Baselines3 PPO on its
  defaults (MlpPolicy 64x64, n_steps 2048, batch 64, 10 epochs) in a DummyVecEnv of 8 numpy environments.

Prints JSON, writes bench/baseline.json and regenerates bench/RESULTS.md (with bench/throughput.json).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from numpy_env import NumpyHeatingLine, make_gym_env  # noqa: E402
from throughput import bench_e2e, bench_env, machine, write_results  # noqa: E402

from jaxforge.experiment import Experiment, build_env  # noqa: E402


def agreement(n_steps: int | None = None, batch: int = 4, seed: int = 3) -> dict:
    """Max |difference| of exit temperatures and rewards over a fixed random schedule (nominal bar)."""
    env, params = build_env(Experiment(), "nominal")
    n_steps = n_steps or int(params.max_steps) - 8
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_steps, batch, 3)).astype(np.float32)
    ref = NumpyHeatingLine(env, params, batch=batch)
    ref.reset_all(t0=20.0, head=0.0)
    _, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), batch), params)
    step = jax.jit(jax.vmap(env.step_env, (None, 0, 0, None)))
    r_np, r_jx = [], []
    exit_np = None
    for a in actions:
        _, r, term, _, exit_t = ref.step(a)
        exit_np = np.where(np.isfinite(exit_t), exit_t, np.nan if exit_np is None else exit_np)
        _, state, rj, *_ = step(None, state, jnp.asarray(a), params)
        r_np.append(r)
        r_jx.append(np.asarray(rj))
        if term.all():
            break
    exit_jx = np.asarray(state.line.exit_temperature[:, 0])
    ok = np.isfinite(exit_np) & np.isfinite(exit_jx)
    return {"steps": len(r_np), "pieces_compared": int(ok.sum()),
            "max_exit_difference_k": float(np.max(np.abs(exit_np[ok] - exit_jx[ok]))),
            "max_reward_difference": float(np.max(np.abs(np.asarray(r_np) - np.asarray(r_jx)))),
            "mean_exit_c": float(np.mean(exit_jx[ok]))}


def numpy_env_only(batch: int, steps: int, loop_envs: int = 1, repeats: int = 3) -> dict:
    env, params = build_env(Experiment())
    lines = [NumpyHeatingLine(env, params, batch=batch, seed=i) for i in range(loop_envs)]
    action = np.zeros((batch, 3))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            for line in lines:  # one environment (or one vectorised batch) at a time, from Python
                line.step(action)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"batch": batch, "python_loop_envs": loop_envs, "env_steps_per_second": batch * loop_envs * steps / med}


def sb3_end_to_end(total_timesteps: int, n_envs: int = 8) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    env, params = build_env(Experiment())
    vec = DummyVecEnv([lambda i=i: make_gym_env(env, params, seed=i) for i in range(n_envs)])
    model = PPO("MlpPolicy", vec, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=n_envs * model.n_steps)  # warm-up: one rollout and update
    t0 = time.perf_counter()
    model.learn(total_timesteps=total_timesteps, reset_num_timesteps=False)
    dt = time.perf_counter() - t0
    return {"n_envs": n_envs, "timesteps": total_timesteps, "seconds": dt, "env_steps_per_second": total_timesteps / dt,
            "torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sb3-timesteps", type=int, default=3 * 8 * 2048)
    ap.add_argument("--loop-steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    agree = agreement()
    if agree["max_exit_difference_k"] > 0.5 or agree["max_reward_difference"] > 0.05:
        print(json.dumps(agree), file=sys.stderr)
        raise SystemExit("the numpy environment and the twin disagree: the comparison would not be of equal work")
    jax_env = bench_env(8192, 100, args.repeats)
    loop = numpy_env_only(1, args.loop_steps, loop_envs=16, repeats=args.repeats)
    vectorised = numpy_env_only(2048, 20, repeats=args.repeats)
    jax_e2e = bench_e2e(2048, 1, args.repeats)
    sb3 = sb3_end_to_end(args.sb3_timesteps)
    result = {
        "machine": machine(),
        "agreement": agree,
        "env_only": {"jaxforge_8192": jax_env["env_steps_per_second"],
                     "jaxforge_8192_drawn_ahead": jax_env["env_steps_per_second_drawn_ahead"],
                     "numpy_one_env_at_a_time": loop["env_steps_per_second"],
                     "numpy_vectorised_2048": vectorised["env_steps_per_second"]},
        "end_to_end": {"jaxforge_ppo_2048": jax_e2e["env_steps_per_second"],
                       "sb3_ppo_defaults_8_envs": sb3["env_steps_per_second"], "sb3": sb3},
    }
    e, t = result["env_only"], result["end_to_end"]
    result["ratios"] = {
        "env_only_vs_python_loop": e["jaxforge_8192"] / e["numpy_one_env_at_a_time"],
        "env_only_drawn_ahead_vs_python_loop": e["jaxforge_8192_drawn_ahead"] / e["numpy_one_env_at_a_time"],
        "env_only_vs_numpy_vectorised": e["jaxforge_8192"] / e["numpy_vectorised_2048"],
        "end_to_end_vs_sb3": t["jaxforge_ppo_2048"] / t["sb3_ppo_defaults_8_envs"],
    }
    here = Path(__file__).parent
    (here / "baseline.json").write_text(json.dumps(result, indent=2))
    tp = here / "throughput.json"
    if tp.is_file():
        write_results(json.loads(tp.read_text()), here / "RESULTS.md")
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
