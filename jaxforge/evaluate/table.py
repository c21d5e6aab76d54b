"""``python -m jaxforge.evaluate.table EVAL_JSON... [--readme README.md]``: the results table from
eval.json files, as markdown, written between the ``<!-- results:begin -->`` and ``<!-- results:end -->``
markers of the README (or printed).  The README's numbers are never typed by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxforge.agents.finetune import WARM_HOLD_FINETUNE_STEPS

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
COLUMNS = (("fraction_desired", "1060-1080 C", lambda v: f"{100 * v:.2f} %"),
           ("fraction_required", "1010-1090 C", lambda v: f"{100 * v:.2f} %"),
           ("pieces_scrapped", "scrapped pieces", lambda v: f"{v:d}"),
           ("episodes_overheated", "episodes > 1100 C", lambda v: f"{v:d}"),
           ("mean_abs_error", "mean abs(T - 1070)", lambda v: f"{v:.2f} K"),
           ("worst_abs_error", "worst", lambda v: f"{v:.1f} K"),
           ("kwh_per_tonne", "kWh/t", lambda v: f"{v:.1f}"))


def table(evals: list[tuple[str, dict]]) -> str:
    """Markdown table: one row per (run, scenario, controller)."""
    head = "| Run | Scenario | Controller | Episodes | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + " --- |" * (4 + len(COLUMNS))]
    for label, ev in evals:
        for scenario, entry in ev["scenarios"].items():
            for name, m in entry["controllers"].items():
                cells = [fmt(m[key]) for key, _, fmt in COLUMNS]
                lines.append(f"| {label} | {scenario} | {name} | {m['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def block(paths: list[Path]) -> str:
    evals = [(Path(p).parent.name, json.loads(Path(p).read_text())) for p in paths]
    cmds = "\n".join(_train_command(Path(p).parent) + f"\npython -m jaxforge.evaluate {Path(p).parent}"
                     + _eval_flags(ev) for p, (_, ev) in zip(paths, evals))
    files = " ".join(str(p) for p in paths)
    return (f"{BEGIN}\n{table(evals)}\n\nReproduce:\n\n```bash\n{cmds}\n"
            f"python -m jaxforge.evaluate.table {files} --readme README.md\n```\n{END}")


def _eval_flags(ev: dict) -> str:
    """The evaluation flags that differ from the CLI's defaults, from eval.json's settings."""
    settings = ev.get("settings", {})
    flags = ""
    if ev.get("episodes", 1000) != 1000:
        flags += f" --episodes {ev['episodes']}"
    if settings.get("optimum_episodes", 100) != 100:
        flags += f" --optimum-episodes {settings['optimum_episodes']}"
    if settings.get("optimum_iterations", 160) != 160:
        flags += f" --optimum-iterations {settings['optimum_iterations']}"
    return flags


def _train_command(run_dir: Path) -> str:
    """The train.py command of a run, from its config.json (the flags that differ from the defaults)."""
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        return f"# {run_dir}: no config.json"
    cfg = json.loads(cfg_path.read_text())
    flags = [f"--name {run_dir.name}"]
    for key in ("mode", "hold_pattern", "observation", "preset", "total_timesteps", "seed"):
        defaults = {"mode": "normal", "hold_pattern": "searched", "observation": "full", "preset": "default",
                    "total_timesteps": 25_000_000, "seed": 0}
        if key in cfg and cfg[key] != defaults[key] and not (key == "hold_pattern" and cfg.get("mode") != "warm-hold"):
            flags.append(f"--{key.replace('_', '-')} {cfg[key]}")
    steps = cfg.get("finetune_steps", 0)  # a config without the key predates the fine-tuning: none ran
    by_mode = WARM_HOLD_FINETUNE_STEPS if cfg.get("mode") == "warm-hold" and cfg.get("preset") != "paper" else 0
    if steps not in (-1, by_mode):
        flags.append(f"--finetune-steps {steps}")
    return f"python train.py --num-envs {cfg.get('num_envs', 2048)} " + " ".join(flags)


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
