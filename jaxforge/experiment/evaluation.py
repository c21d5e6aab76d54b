"""The evaluation of a run: its policies as controllers, its environments per scenario, the suite.

Training calls :func:`evaluate_run` at the end of a run; ``python -m jaxforge.evaluate RUN_DIR`` calls it
on a loaded run.  Both write eval.json and the figures.
"""

from __future__ import annotations

from pathlib import Path

import jax

from jaxforge.evaluate.controllers import policy
from jaxforge.evaluate.suite import EvalConfig, evaluate
from jaxforge.experiment.assemble import build_env, hold_recipe_power
from jaxforge.experiment.config import Experiment


def policy_controllers(policy_fn, params, obs_norm, num_seeds: int) -> list:
    """The trained policy of every seed (leading seed axis), stochastic (as in the paper) and deterministic."""
    out = []
    for s in range(num_seeds):
        p = jax.tree.map(lambda x: x[s], params)
        n = jax.tree.map(lambda x: x[s], obs_norm)
        tag = "drl" if s == 0 else f"drl_seed{s}"
        out.append(policy(policy_fn, p, n, deterministic=False, name=tag))
        out.append(policy(policy_fn, p, n, deterministic=True, name=f"{tag}_deterministic"))
    return out


def evaluate_run(exp: Experiment, policy_fn, params, obs_norm, run_dir: Path, eval_cfg: EvalConfig | None = None,
                 log=print, out_dir=None) -> dict:
    """The full evaluation (:mod:`jaxforge.evaluate`) of trained parameters (leading seed axis)."""
    eval_cfg = eval_cfg or exp.eval_resolved()
    controllers = policy_controllers(policy_fn, params, obs_norm, exp.run.num_seeds)
    return evaluate(lambda scenario, observation=None: build_env(exp, scenario, observation), controllers, eval_cfg, out_dir=out_dir or run_dir,
                    hold_w=hold_recipe_power(exp), training_csv=Path(run_dir) / "progress.csv", log=log)
