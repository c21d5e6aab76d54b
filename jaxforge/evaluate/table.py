"""``python -m jaxforge.evaluate.table EVAL_JSON... [--readme README.md]``: the results table from
eval.json files, as markdown, written between the ``<!-- results:begin -->`` and ``<!-- results:end -->``
markers of the README (or printed).  The README's numbers are never typed by hand.

A trained policy has one row per kind (stochastic, deterministic, ...) over all the run's training seeds:
the mean over seeds with its 95 % bootstrap interval in brackets and the number of seeds
(:mod:`jaxforge.evaluate.seeds`), never one row per seed; the recipe, PID and optimum, which have no
training seed, one row each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from jaxforge.evaluate.seeds import seed_groups, seed_summary
from jaxforge.evaluate.suite import EvalConfig
from jaxforge.experiment import Experiment, load_config
from jaxforge.experiment.cli import flag_name

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
COLUMNS = (("fraction_desired", "1060-1080 C", lambda v: f"{100 * v:.2f} %"),
           ("fraction_required", "1010-1090 C", lambda v: f"{100 * v:.2f} %"),
           ("pieces_scrapped", "scrapped pieces", lambda v: f"{v:d}"),
           ("episodes_overheated", "episodes > 1100 C", lambda v: f"{v:d}"),
           ("mean_abs_error", "mean abs(T - 1070)", lambda v: f"{v:.2f} K"),
           ("worst_abs_error", "worst", lambda v: f"{v:.1f} K"),
           ("kwh_per_tonne", "kWh/t", lambda v: f"{v:.1f}"))


#: How a mean over seeds and its interval print (the counts become averages per seed).
SEED_FORMATS = {"fraction_desired": lambda v: f"{100 * v:.2f}", "fraction_required": lambda v: f"{100 * v:.2f}",
                "pieces_scrapped": lambda v: f"{v:.1f}", "episodes_overheated": lambda v: f"{v:.1f}",
                "mean_abs_error": lambda v: f"{v:.2f}", "worst_abs_error": lambda v: f"{v:.1f}",
                "kwh_per_tonne": lambda v: f"{v:.1f}"}
UNITS = {"fraction_desired": " %", "fraction_required": " %", "mean_abs_error": " K", "worst_abs_error": " K"}


def seed_cell(key: str, summary: dict) -> str:
    """``mean [low, high] unit``: the mean over seeds and its 95 % bootstrap interval (one seed: its value as the
    single-controller rows print it)."""
    f = SEED_FORMATS[key]
    if summary["n"] == 1:
        v = summary["mean"]
        fmt = next(fmt for k, _, fmt in COLUMNS if k == key)
        return fmt(int(round(v)) if key in ("pieces_scrapped", "episodes_overheated") else v)
    return f"{f(summary['mean'])} [{f(summary['ci_low'])}, {f(summary['ci_high'])}]" + UNITS.get(key, "")


def table(evals: list[tuple[str, dict]]) -> str:
    """Markdown table: one row per (run, scenario, controller), a trained policy's over all its seeds."""
    head = "| Run | Scenario | Controller | Seeds | Episodes | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + " --- |" * (5 + len(COLUMNS))]
    for label, ev in evals:
        for scenario, entry in ev["scenarios"].items():
            controllers = entry["controllers"]
            groups = seed_groups(controllers)
            summaries = entry.get("seeds") or seed_summary(controllers)  # an eval.json from before the summary
            in_group = {n: kind for kind, members in groups.items() for _, n in members}
            for name, m in controllers.items():
                if name in in_group:
                    kind = in_group[name]
                    if groups[kind][0][1] != name:
                        continue  # the kind's row is written once, where its first seed stands
                    sm = summaries[kind]
                    cells = [seed_cell(key, sm[key]) for key, _, _ in COLUMNS]
                    lines.append(f"| {label} | {scenario} | {kind} | {sm['num_seeds']} | {m['episodes']} | "
                                 + " | ".join(cells) + " |")
                    continue
                cells = [fmt(m[key]) for key, _, fmt in COLUMNS]
                lines.append(f"| {label} | {scenario} | {name} | - | {m['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def block(paths: list[Path]) -> str:
    evals = [(Path(p).parent.name, json.loads(Path(p).read_text())) for p in paths]
    cmds = "\n".join(_train_command(Path(p).parent) + f"\npython -m jaxforge.evaluate {Path(p).parent}"
                     + _eval_flags(ev, Path(p).parent) for p, (_, ev) in zip(paths, evals))
    files = " ".join(str(p) for p in paths)
    note = ("A policy's row covers all its training seeds (Seeds): with more than one, each figure is the mean over "
            "the seeds with the 95 % bootstrap interval of that mean in brackets, counts per seed "
            "(docs/evaluation.md).")
    return (f"{BEGIN}\n{table(evals)}\n\n{note}\n\nReproduce:\n\n```bash\n{cmds}\n"
            f"python -m jaxforge.evaluate.table {files} --readme README.md\n```\n{END}")


def _eval_flags(ev: dict, run_dir: Path | None = None) -> str:
    """The evaluation flags that differ from the defaults (:class:`EvalConfig`), from eval.json's settings; the
    scenarios where they differ from what the evaluation runs by default for the run in ``run_dir`` (its training
    scenario first)."""
    default = EvalConfig()
    settings = ev.get("settings", {})
    flags = ""
    scenarios = list(ev.get("scenarios", {}))
    if run_dir is not None and (run_dir / "config.json").is_file():
        default_scenarios = list(load_config(run_dir).eval_resolved().scenarios)
    else:
        default_scenarios = list(default.scenarios)
    if scenarios and scenarios != default_scenarios:
        flags += " --scenarios " + " ".join(scenarios)
    if ev.get("episodes", default.episodes) != default.episodes:
        flags += f" --episodes {ev['episodes']}"
    for key in ("optimum_episodes", "optimum_iterations"):
        if settings.get(key, getattr(default, key)) != getattr(default, key):
            flags += f" --{key.replace('_', '-')} {settings[key]}"
    mpc = settings.get("mpc", {})  # the MPC rows (EvalConfig.mpc, mpc_robust) and their settings
    for name, cfg in mpc.items():
        flags += f" --{name.replace('_', '-')}"
        episodes = settings.get("mpc_episodes", {}).get(name, ev.get("episodes"))
        if episodes != ev.get("episodes"):
            flags += f" --{name.replace('_', '-')}-episodes {episodes}"
    if mpc:
        cfg = next(iter(mpc.values()))
        for key in ("horizon", "iterations"):
            if cfg[key] != getattr(default, f"mpc_{key}"):
                flags += f" --mpc-{key} {cfg[key]}"
        if "mpc_robust" in mpc and mpc["mpc_robust"]["members"] != default.mpc_members:
            flags += f" --mpc-members {mpc['mpc_robust']['members']}"
    return flags


def _train_command(run_dir: Path) -> str:
    """The train.py command of a run, from its config.json (the flags that differ from the defaults)."""
    if not (run_dir / "config.json").is_file():
        return f"# {run_dir}: no config.json"
    exp, default = load_config(run_dir), Experiment()
    flags = [f"--name {run_dir.name}"]
    shown = {("env", "mode"), ("env", "hold_pattern"), ("env", "observation"), ("run", "preset"),
             ("ppo", "total_timesteps"), ("run", "seed"), ("run", "num_seeds"), ("line", "file"), ("env", "scenario")}
    for section, field in sorted(shown):
        value, base = getattr(getattr(exp, section), field), getattr(getattr(default, section), field)
        if value != base and not (field == "hold_pattern" and exp.env.mode != "warm-hold"):
            f = next(f for f in dataclasses.fields(type(getattr(exp, section))) if f.name == field)
            flags.append(f"--{flag_name(section, f).replace('_', '-')} {value}")
    steps = exp.finetune.steps
    if steps != -1 and steps != exp.replace(finetune={"steps": -1}).finetune_resolved().steps:
        flags.append(f"--finetune-steps {steps}")
    return f"python train.py --num-envs {exp.ppo.num_envs} " + " ".join(flags)


def write_readme(readme: Path, text: str) -> None:
    s = readme.read_text()
    if BEGIN not in s or END not in s:
        raise ValueError(f"{readme} has no {BEGIN} ... {END} block to replace")
    a, b = s.index(BEGIN), s.index(END) + len(END)
    readme.write_text(s[:a] + text + s[b:])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxforge.evaluate.table", description=__doc__.split("\n\n")[0])
    p.add_argument("eval_json", nargs="+", type=Path, help="eval.json files (run directory name = row label)")
    p.add_argument("--readme", type=Path, default=None, help="replace the results block of this file")
    args = p.parse_args(argv)
    try:
        text = block(args.eval_json)
        if args.readme:
            write_readme(args.readme, text)
        else:
            print(text)
    except (ValueError, OSError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
