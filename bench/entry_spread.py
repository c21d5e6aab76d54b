"""``python bench/entry_spread.py``: how far from the target profile the bars reach the first controlled zone.

What the fixed zones hand the controller: for every episode of each scenario, the bar driven at the recipe (the
controlled zones at their recipe powers: what happens before the first controlled zone does not depend on them),
the mean over the bar's segments of ``T - T_target(x)`` (K) as each passes the last segment length before the first
controlled zone's first coil.  A policy meets, in training, only the spread its scenario gives; a bar entering
beyond it is a state it never saw (docs/training.md, "Bars that enter hot").

Prints JSON (per scenario: percentiles, and how many episodes enter more than ``--beyond`` K hot) and writes
bench/entry_spread.json.  About a minute per 10,000 episodes per scenario on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PERCENTILES = (0, 0.1, 1, 50, 99, 99.9, 100)


def entry_excess(scenario: str, episodes: int, seed: int, segments: int) -> np.ndarray:
    """(episodes,) K: each bar's mean excess over the target profile at the first controlled zone."""
    import jax
    import jax.numpy as jnp

    from jaxforge.env.wrappers import controlled_zone_bounds
    from jaxforge.evaluate.rollout import episode_keys
    from jaxforge.experiment import Experiment
    from jaxforge.experiment.assemble import build_env

    exp = Experiment().replace(line=dict(segments=segments), env=dict(safety_filter="off"))
    env, params = build_env(exp, scenario)
    lo, _ = controlled_zone_bounds(env, params.line)
    first = lo[0]
    recipe = env.power_to_action(env.controlled_power(jnp.asarray(env.config.plant.recipe_power, jnp.float32)),
                                 params)

    def one(key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def body(carry, k):
            state, total, count = carry
            _, state, *_ = env.step_env(k, state, recipe, params)
            lp, ls = state.params, state.line
            x = env.line.segment_centres(lp, ls.tail)[0]
            gate = (x >= first - env.line.segment_length(lp)) & (x < first) & ~ls.sheared[0]
            dev = env.line.temperature(lp, ls)[0] - env.target_at(x, lp, params)
            return (state, total + jnp.sum(jnp.where(gate, dev, 0.0)), count + jnp.sum(gate)), None

        (_, total, count), _ = jax.lax.scan(body, (state, 0.0, 0), jax.random.split(k_run, int(params.max_steps)))
        return total / jnp.maximum(count, 1)

    keys = episode_keys(jax.random.PRNGKey(seed), episodes)
    return np.asarray(jax.jit(jax.vmap(one))(keys))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["train", "upstream-drift", "held-out"])
    ap.add_argument("--episodes", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=1000003, help="episode keys' seed (the evaluation's by default)")
    ap.add_argument("--segments", type=int, default=40)
    ap.add_argument("--beyond", type=float, default=41.0, help="K: count the episodes entering hotter than this")
    ap.add_argument("--out", default=str(ROOT / "bench" / "entry_spread.json"))
    args = ap.parse_args(argv)
    result = {"episodes": args.episodes, "seed": args.seed, "segments": args.segments, "beyond_k": args.beyond,
              "scenarios": {}}
    for name in args.scenarios:
        e = entry_excess(name, args.episodes, args.seed, args.segments)
        result["scenarios"][name] = {
            "percentiles_k": {str(p): round(float(v), 2) for p, v in zip(PERCENTILES, np.percentile(e, PERCENTILES))},
            "hotter_than_beyond": int(np.sum(e > args.beyond)),
        }
    print(json.dumps(result, indent=1))
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
