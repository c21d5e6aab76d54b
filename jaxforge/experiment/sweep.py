"""Sweeps in one jit: hyperparameters that are values, not shapes, vmapped together with the seeds.

``--sweep lr=1e-4,3e-4,1e-3 --sweep ent-coef=0,0.01 --num-seeds 4`` trains the 3 x 2 configurations of the
grid (the Cartesian product of the ``--sweep`` flags, in their order) x 4 seeds = 24 runs as one stacked axis
of one compiled program: run ``r = config * num_seeds + seed``.  The swept values are traced scalars
(``hp``, a dict of arrays with the run axis, passed into the jitted chunk beside the train state); everything
else stays static.  Every configuration trains on the same seeds (the keys of ``--seed``/``--num-seeds``),
so configurations are compared on common random numbers, and configuration ``c``, seed ``s`` is the run
``train.py --<name> <value> ... --num-seeds S`` gives as its seed ``s``.

What can be swept (:data:`SWEEPABLE`): PPO's values (:data:`jaxforge.agents.ppo.SWEEPABLE`) and the env's
reward weights, which are leaves of the env parameters (the evaluation runs every configuration in
the experiment's own env, so its ``mean_return`` is in the experiment's weights; the safety margin, also a
leaf, is not swept for that reason: the evaluation would filter every configuration with one margin).  A field that sets a shape or the
program's structure (``num_envs``, ``hidden``, ``update_epochs``, ``mode``, ...) is refused before anything
compiles, naming the flag and the names allowed.

After the evaluation (every configuration x seed as a controller, ``drl_config<c>[_seed<s>]``, summarised
per configuration over its seeds by :mod:`jaxforge.evaluate.seeds`), :func:`write_report` writes
``sweep.json``, ``sweep.md`` (the table), ``sweep.png`` (desired-window fraction per configuration with its
95 % bootstrap interval) and ``best_config.json``: the best configuration as a config file for
``train.py --config``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxforge.agents.ppo import SWEEPABLE as PPO_SWEEPABLE
from jaxforge.twin.plot import _pyplot

#: Env fields that are leaves of the env parameters: experiment field -> field of ``EnvParams.reward``.
ENV_SWEEPABLE = {"w_even": "even", "w_heat": "heat", "w_move": "move", "w_exit": "exit"}
#: Every field that can be swept: (section, field).
SWEEPABLE = {**{k: ("ppo", k) for k in PPO_SWEEPABLE}, **{k: ("env", k) for k in ENV_SWEEPABLE}}
SECTIONS_WITH_FIELDS = ("run", "line", "env", "ppo", "finetune", "eval")


def flag(name: str) -> str:
    """A field's name as the flag spells it (``ent_coef`` -> ``ent-coef``)."""
    return name.replace("_", "-")


def allowed_names() -> str:
    return ", ".join(flag(k) for k in SWEEPABLE)


def _field_sections(exp) -> dict:
    """{field name: section} of every field of the experiment (to tell a static field from a typo)."""
    out = {}
    for section in SECTIONS_WITH_FIELDS:
        for f in dataclasses.fields(type(getattr(exp, section))):
            out.setdefault(f.name, section)
    return out


def parse_sweep(entries, exp) -> tuple:
    """``((field, (v1, v2, ...)), ...)`` from the ``--sweep NAME=V1,V2,...`` entries, every value checked
    against the section's own validation; ValueError naming the entry and the names allowed otherwise.
    Nothing is compiled."""
    out, seen = [], set()
    fields = _field_sections(exp)
    for entry in entries:
        if not isinstance(entry, str) or "=" not in entry:
            raise ValueError(f"--sweep {entry!r}: expected NAME=V1,V2,... (for example --sweep lr=1e-4,3e-4); "
                             f"names that can be swept: {allowed_names()}")
        raw_name, raw_values = entry.split("=", 1)
        name = raw_name.strip().lstrip("-").replace("-", "_")
        if name not in SWEEPABLE:
            if name in fields:
                raise ValueError(f"--sweep {raw_name.strip()}: {name} ({fields[name]} section) sets a shape or the "
                                 "structure of the compiled program, not a value it can take as an input; sweep it "
                                 f"with separate runs. Names that can be swept in one program: {allowed_names()}")
            raise ValueError(f"--sweep {raw_name.strip()}: unknown name; names that can be swept: {allowed_names()}")
        if name in seen:
            raise ValueError(f"--sweep {flag(name)} is given twice: give all its values in one --sweep "
                             f"{flag(name)}=V1,V2,...")
        seen.add(name)
        texts = [t.strip() for t in raw_values.split(",")]
        if not texts or any(t == "" for t in texts):
            raise ValueError(f"--sweep {entry}: expected a comma-separated list of numbers after '{raw_name}='")
        values = []
        section_name, field = SWEEPABLE[name]
        section = getattr(exp, section_name)
        for t in texts:
            try:
                v = float(t)
            except ValueError:
                raise ValueError(f"--sweep {flag(name)}={raw_values}: {t!r} is not a number") from None
            if not math.isfinite(v):
                raise ValueError(f"--sweep {flag(name)}={raw_values}: {t!r} is not finite")
            try:
                dataclasses.replace(section, **{field: v}).validate()
            except ValueError as err:
                raise ValueError(f"--sweep {flag(name)}={t}: {err}") from None
            if v in values:
                raise ValueError(f"--sweep {flag(name)}={raw_values}: {t} is given twice")
            values.append(v)
        out.append((name, tuple(values)))
    return tuple(out)


def grid(exp) -> list[dict]:
    """The configurations of ``exp.run.sweep``: ``[{field: value}, ...]`` (the Cartesian product, the first
    flag varying slowest); ``[{}]`` without a sweep."""
    axes = parse_sweep(exp.run.sweep, exp)
    if not axes:
        return [{}]
    names = [n for n, _ in axes]
    return [dict(zip(names, combo)) for combo in itertools.product(*[v for _, v in axes])]


def hyperparameters(configs: list[dict], num_seeds: int) -> dict:
    """``{field: float32 array (configs * seeds,)}``: the traced values of every run, run ``c * num_seeds + s``
    holding configuration ``c``."""
    names = list(configs[0]) if configs else []
    return {n: np.repeat(np.asarray([c[n] for c in configs], np.float32), num_seeds) for n in names}


def env_values(env_params, hp: dict):
    """The env parameters with the env's swept values of ``hp`` (the reward weights) put in.
    (make_train's ``env_values``: the agent layer does not know the heating env's parameters.)"""
    reward = {field: jnp.asarray(hp[name], getattr(env_params.reward, field).dtype)
              for name, field in ENV_SWEEPABLE.items() if name in hp}
    return env_params.replace(reward=env_params.reward.replace(**reward)) if reward else env_params


def apply(exp, config: dict):
    """``exp`` with a configuration's values as its own (static) settings."""
    per = {}
    for name, value in config.items():
        section, field = SWEEPABLE[name]
        per.setdefault(section, {})[field] = float(value)
    return exp.replace(**per) if per else exp


def label(config: dict) -> str:
    return " ".join(f"{flag(k)}={v:g}" for k, v in config.items())


# ------------------------------------------------------------------------------------------------ report
def controller_prefix(config_index: int | None) -> str:
    """The evaluation's controller name of a configuration's seed 0 (``drl`` without a sweep)."""
    return "drl" if config_index is None else f"drl_config{config_index}"


def summaries(configs: list[dict], eval_result: dict) -> list[dict]:
    """Per configuration: its values and, per scenario and policy (stochastic, deterministic), the summary over
    seeds of eval.json (:func:`jaxforge.evaluate.seeds.seed_summary`)."""
    out = []
    for c, config in enumerate(configs):
        row = {"config": c, "values": config, "label": label(config), "scenarios": {}}
        for scenario, entry in eval_result["scenarios"].items():
            seeds = entry["seeds"]
            row["scenarios"][scenario] = {
                policy: seeds[controller_prefix(c) + suffix] for policy, suffix in
                (("stochastic", ""), ("deterministic", "_deterministic")) if controller_prefix(c) + suffix in seeds}
        out.append(row)
    return out


def best(rows: list[dict], scenario: str, policy: str = "stochastic") -> int:
    """The configuration with the highest mean desired-window fraction over its seeds on ``scenario``; a tie goes
    to fewer overheated episodes, then to the earlier configuration."""
    def key(row):
        s = row["scenarios"][scenario][policy]
        return (s["fraction_desired"]["mean"], -s["episodes_overheated"]["mean"], -row["config"])

    return max(rows, key=key)["config"]


def _cell(s: dict, key: str, scale: float, digits: int) -> str:
    m = s[key]
    return (f"{scale * m['mean']:.{digits}f} [{scale * m['ci_low']:.{digits}f}, {scale * m['ci_high']:.{digits}f}] "
            f"(IQM {scale * m['iqm']:.{digits}f})")


def table(rows: list[dict], exp, episodes: int, best_index: int, primary: str) -> str:
    """The Markdown table of a sweep: one row per configuration, scenario and policy."""
    names = list(rows[0]["values"])
    head = ["config"] + [f"`{flag(n)}`" for n in names] + [
        "scenario", "policy", "seeds", "1060-1080 C: mean [95 % CI] (IQM), %", "1010-1090 C: mean, %",
        "episodes > 1100 C per seed: mean [95 % CI]", "each seed's 1060-1080 C, %"]
    lines = [f"# Sweep: {len(rows)} configuration(s) x {exp.run.num_seeds} seed(s), one compiled program", "",
             f"Each figure: {episodes} evaluation episodes per scenario and seed (evaluation seed held out from "
             f"training); mean over the seeds with a 95 % percentile bootstrap interval and the interquartile mean "
             f"(jaxforge/evaluate/seeds.py). Best (highest mean 1060-1080 C fraction of the stochastic policy on "
             f"`{primary}`): configuration {best_index}, written to best_config.json.", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        for scenario, per in row["scenarios"].items():
            for policy, s in per.items():
                mark = " **(best)**" if row["config"] == best_index and scenario == primary and policy == "stochastic" \
                    else ""
                cells = [f"{row['config']}{mark}"] + [f"{row['values'][n]:g}" for n in names] + [
                    scenario, policy, str(s["num_seeds"]), _cell(s, "fraction_desired", 100, 2),
                    f"{100 * s['fraction_required']['mean']:.2f}",
                    f"{s['episodes_overheated']['mean']:.1f} [{s['episodes_overheated']['ci_low']:.1f}, "
                    f"{s['episodes_overheated']['ci_high']:.1f}]",
                    ", ".join(f"{100 * v:.2f}" for v in s["fraction_desired"]["seeds"])]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], path: Path, episodes: int, num_seeds: int, policy: str = "stochastic"):
    """Desired-window fraction per configuration: the mean over seeds with its 95 % bootstrap interval per
    scenario, each seed as a dot.  None without matplotlib."""
    try:
        plt = _pyplot()
    except ImportError:  # matplotlib is the optional "plot" extra
        return None
    scenarios = list(rows[0]["scenarios"])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(rows) + 2), 4.2), layout="constrained")
    width = 0.8 / max(1, len(scenarios))
    for k, scenario in enumerate(scenarios):
        x = np.arange(len(rows)) + (k - (len(scenarios) - 1) / 2) * width
        s = [row["scenarios"][scenario][policy]["fraction_desired"] for row in rows]
        mean = np.array([100 * v["mean"] for v in s])
        err = np.array([[100 * (v["mean"] - v["ci_low"]) for v in s], [100 * (v["ci_high"] - v["mean"]) for v in s]])
        ax.errorbar(x, mean, yerr=err, fmt="o", capsize=4, label=f"{scenario}: mean, 95 % CI")
        for xi, v in zip(x, s):
            ax.scatter(np.full(len(v["seeds"]), xi + width / 4), 100 * np.asarray(v["seeds"]), s=8, color="grey",
                       alpha=0.6, zorder=0)
    ax.set_xticks(np.arange(len(rows)), [row["label"] or "defaults" for row in rows], rotation=30, ha="right",
                  fontsize=8)
    ax.set_ylabel(f"pieces in 1060-1080 C, % ({policy} policy)")
    ax.set_title(f"Sweep: {len(rows)} configurations x {num_seeds} seeds, {episodes} episodes per scenario and seed "
                 "(grey: each seed)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def best_experiment(exp, config: dict):
    """The best configuration as an experiment of its own: its values static, no sweep, a fresh run name."""
    return apply(exp, config).replace(run={"sweep": (), "name": "", "resume": False})


def write_report(run_dir: Path, exp, configs: list[dict], eval_result: dict, log=print) -> dict:
    """sweep.json, sweep.md, sweep.png and best_config.json in ``run_dir``; returns sweep.json's content."""
    run_dir = Path(run_dir)
    primary = eval_result["primary_scenario"]
    rows = summaries(configs, eval_result)
    b = best(rows, primary)
    episodes = eval_result["episodes"]
    (run_dir / "sweep.md").write_text(table(rows, exp, episodes, b, primary))
    written = figure(rows, run_dir / "sweep.png", episodes, exp.run.num_seeds)
    best_exp = best_experiment(exp, configs[b])
    (run_dir / "best_config.json").write_text(json.dumps(best_exp.to_json(), indent=2))
    result = {"configs": rows, "best": b, "best_values": configs[b], "primary_scenario": primary,
              "episodes": episodes, "num_seeds": exp.run.num_seeds, "figure": written.name if written else None}
    (run_dir / "sweep.json").write_text(json.dumps(result, indent=2))
    s = rows[b]["scenarios"][primary]["stochastic"]["fraction_desired"]
    log(f"sweep: best configuration {b} ({label(configs[b])}): {100 * s['mean']:.2f} % in 1060-1080 C on {primary} "
        f"[{100 * s['ci_low']:.2f}, {100 * s['ci_high']:.2f}] over {exp.run.num_seeds} seed(s); "
        f"{run_dir / 'sweep.md'}, train it with: python train.py --config {run_dir / 'best_config.json'}")
    return result
