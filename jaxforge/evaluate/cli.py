"""``python -m jaxforge.evaluate RUN_DIR [--episodes 1000] [--scenario NAME] [--seed S] [--json]``

Loads the run directory's config and checkpoint and compares its policy (stochastic and
deterministic) with the recipe, PID and the gradient optimum on the same episodes; writes eval.json
and the figures into the run directory (or ``--out``) and prints a table per scenario.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxforge.env import SCENARIOS


def build_parser():
    p = argparse.ArgumentParser(prog="python -m jaxforge.evaluate", description=__doc__.split("\n\n")[1])
    p.add_argument("run_dir", type=Path, help="run directory written by train.py (config.json, checkpoint)")
    p.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per scenario (default 1000)")
    p.add_argument("--scenario", action="append", choices=sorted(SCENARIOS),
                   help="scenario to evaluate on, repeatable (default: the run's training scenario and held-out)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the evaluation episodes (default: the run's seed + 1000003, never its training stream)")
    p.add_argument("--optimum-episodes", type=int, default=100,
                   help="first N episodes on which the gradient optimum is computed (0: skip; default 100)")
    p.add_argument("--optimum-iterations", type=int, default=160, help="Adam steps of the optimum (default 160)")
    p.add_argument("--tune-episodes", type=int, default=16,
                   help="training episodes for the recipe and PID searches (default 16)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--out", type=Path, default=None, help="folder for eval.json and figures (default: RUN_DIR)")
    p.add_argument("--json", action="store_true", help="print eval.json to stdout (progress goes to stderr)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from jaxforge import training
    from jaxforge.evaluate.suite import EvalConfig

    run_dir = args.run_dir
    try:
        if not (run_dir / "config.json").is_file() or not (run_dir / training.CHECKPOINT).is_file():
            raise ValueError(f"RUN_DIR {run_dir} must hold config.json and {training.CHECKPOINT} (written by train.py)")
        cfg = training.TrainConfig.from_json(json.loads((run_dir / "config.json").read_text()))
        scenarios = tuple(args.scenario) if args.scenario else tuple(dict.fromkeys((cfg.scenario, "held-out")))
        eval_cfg = EvalConfig(episodes=args.episodes, scenarios=scenarios,
                              seed=cfg.seed + training.EVAL_SEED_OFFSET if args.seed is None else args.seed,
                              tune_episodes=args.tune_episodes,
                              optimum_episodes=min(args.optimum_episodes, args.episodes),
                              optimum_iterations=args.optimum_iterations, figures=not args.no_figures)
        eval_cfg.validate()
        trainer = training.Trainer(cfg)
        state, _, _ = training.load_checkpoint(run_dir, trainer.initial_state())
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if args.json else print
    out_dir = args.out or run_dir
    result = training.evaluate_run(trainer, state, run_dir, eval_cfg, log=log, out_dir=out_dir)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"wrote {Path(out_dir) / 'eval.json'}")
    return 0
