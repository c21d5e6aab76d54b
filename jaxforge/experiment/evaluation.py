"""The evaluation of a run: its policies as controllers, its environments per scenario, the suite.

Training calls :func:`evaluate_run` at the end of a run; ``python -m jaxforge.evaluate RUN_DIR`` calls it
on a loaded run.  Both write eval.json and the figures.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax

from jaxforge.evaluate.controllers import policy
from jaxforge.evaluate.suite import EvalConfig, evaluate
from jaxforge.experiment.assemble import build_env, hold_recipe_power
from jaxforge.experiment.config import Experiment


def policy_controllers(policy_fn, params, obs_norm, num_seeds: int, configs: int | None = None) -> list:
    """The trained policy of every seed (leading seed axis), stochastic (as in the paper) and deterministic.
    ``configs``: a sweep's configurations (the leading axis is configuration x seed, run ``c * num_seeds + s``):
    the controllers are ``drl_config<c>`` and ``drl_config<c>_seed<s>``, grouped per configuration by
    :func:`jaxforge.evaluate.seeds.seed_summary`."""
    out = []
    for c in range(configs or 1):
        prefix = "drl" if configs is None else f"drl_config{c}"
        for s in range(num_seeds):
            r = c * num_seeds + s
            p = jax.tree.map(lambda x: x[r], params)
            n = jax.tree.map(lambda x: x[r], obs_norm)
            tag = prefix if s == 0 else f"{prefix}_seed{s}"
            out.append(policy(policy_fn, p, n, deterministic=False, name=tag))
            out.append(policy(policy_fn, p, n, deterministic=True, name=f"{tag}_deterministic"))
    return out


def evaluate_run(exp: Experiment, policy_fn, params, obs_norm, run_dir: Path, eval_cfg: EvalConfig | None = None,
                 log=print, out_dir=None, configs: int | None = None) -> dict:
    """The full evaluation (:mod:`jaxforge.evaluate`) of trained parameters (leading seed axis; with a sweep's
    ``configs``, configuration x seed).  With a sweep the suite's per-controller figures are left out (one panel
    per configuration x seed); the sweep writes its own (:func:`jaxforge.experiment.sweep.write_report`)."""
    eval_cfg = eval_cfg or exp.eval_resolved()
    if configs is not None:
        eval_cfg = dataclasses.replace(eval_cfg, figures=False)
    controllers = policy_controllers(policy_fn, params, obs_norm, exp.run.num_seeds, configs)
    return evaluate(lambda scenario, observation=None: build_env(exp, scenario, observation), controllers, eval_cfg, out_dir=out_dir or run_dir,
                    hold_w=hold_recipe_power(exp), training_csv=Path(run_dir) / "progress.csv", log=log)
