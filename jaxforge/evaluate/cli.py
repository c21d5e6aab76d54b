"""``python -m jaxforge.evaluate RUN_DIR [--episodes 1000] [--scenarios NAME ...] [--seed S] [--json]``

Loads the run directory's policy (:func:`jaxforge.experiment.load_policy`) and compares it (stochastic and
deterministic) with the recipe, PID and the gradient optimum on the same episodes; writes eval.json and
the figures into the run directory (or ``--out``) and prints a table per scenario.  The flags are the
fields of :class:`jaxforge.evaluate.EvalConfig`; unset ones take the run's own evaluation settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path



def build_parser():
    from jaxforge.experiment.cli import add_flags

    p = argparse.ArgumentParser(prog="python -m jaxforge.evaluate", description=__doc__.split("\n\n")[1])
    p.add_argument("run_dir", type=Path, help="run directory written by train.py (config.json, checkpoint)")
    # The evaluation's own flags without train.py's prefix: --episodes rather than --eval-episodes.
    dests = add_flags(p, sections=("eval",), prefixes={"eval": ""})
    p.add_argument("--safety-zones", choices=("controlled", "all", "fixed"), default=None,
                   help="evaluate with the safety filter on these zones instead of the run's (e.g. 'fixed': the "
                        "line's interlock alone, the policy's zones unfiltered, as the edge runs a production policy)")
    p.add_argument("--safety-state", choices=("twin", "tracked"), default=None,
                   help="where the filter's prediction of the controlled zones starts instead of the run's: 'tracked' "
                        "(a production run: the bar tracker's bound from what the line measures, the edge "
                        "controller's filter; the line's interlock on the fixed zones on the twin's state)")
    p.add_argument("--out", type=Path, default=None, help="folder for eval.json and figures (default: RUN_DIR)")
    p.add_argument("--json", action="store_true", help="print eval.json to stdout (progress goes to stderr)")
    return p, dests


def main(argv=None) -> int:
    from jaxforge.experiment import load_policy, load_runs
    from jaxforge.experiment.evaluation import evaluate_run

    parser, dests = build_parser()
    args = vars(parser.parse_args(argv))
    run_dir, out, as_json = args.pop("run_dir"), args.pop("out"), args.pop("json")
    safety_zones, safety_state = args.pop("safety_zones"), args.pop("safety_state")
    try:
        artifact = load_policy(run_dir)
        exp = artifact.experiment
        given = {dests[k][1]: (tuple(v) if isinstance(v, list) else v) for k, v in args.items() if k in dests}
        scenarios = given.pop("scenarios", None)
        exp = exp.replace(eval=given)
        if safety_zones is not None:
            exp = exp.replace(env={"safety_zones": safety_zones})
        if safety_state is not None:
            exp = exp.replace(env={"safety_state": safety_state})
        if scenarios is not None:
            exp = exp.replace(eval={"scenarios": scenarios})
        exp.validate()
        eval_cfg = exp.eval_resolved()
        if scenarios is not None:  # exactly the scenarios asked for
            eval_cfg = dataclasses.replace(eval_cfg, scenarios=scenarios)
        if eval_cfg.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {eval_cfg.episodes}")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if as_json else print
    # Every run (drl, drl_seed1, ...; a sweep's drl_config<c>, drl_config<c>_seed<s>), on the same episodes.
    _, params, obs_norm, configs = load_runs(run_dir)
    result = evaluate_run(exp, artifact.policy, params, obs_norm, run_dir, eval_cfg, log=log, out_dir=out or run_dir,
                          configs=configs)
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print(f"wrote {Path(out or run_dir) / 'eval.json'}")
    return 0
