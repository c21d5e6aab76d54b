"""Command-line flags generated from the experiment's dataclasses: one generator for every entry point.

Every field of every section is a flag: ``--<field>`` for the run, line, env and ppo sections
(``--num-envs``, ``--mode``, ``--line`` for the line file), ``--finetune-<field>`` and ``--eval-<field>``
for the fine-tuning and evaluation.  A field's documentation is its ``--help`` text; booleans get
``--x/--no-x``; a field's ``choices`` and ``nargs`` come from its metadata.  Defaults, then the preset,
then the flags given explicitly (which always win).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from jaxforge.experiment.config import SECTIONS, Experiment

PREFIX = {"finetune": "finetune_", "eval": "eval_"}


def flag_name(section: str, field: dataclasses.Field, prefixes: dict = PREFIX) -> str:
    """The option (without dashes, with underscores) of a section's field."""
    return field.metadata.get("flag", prefixes.get(section, "") + field.name)


def _kind(field):
    return {"int": int, "float": float, "str": str}.get(str(field.type), str)


def add_flags(parser: argparse.ArgumentParser, sections=SECTIONS, skip=(), prefixes: dict = PREFIX) -> dict:
    """Add a flag for every field of ``sections``; returns {dest: (section, field name)}.  ``prefixes``: the
    flag prefix of each section (a command of one section can drop it: ``{"eval": ""}``)."""
    dests = {}
    defaults = Experiment()
    for section in sections:
        group = parser.add_argument_group(section)
        for f in dataclasses.fields(type(getattr(defaults, section))):
            name = flag_name(section, f, prefixes)
            if name in skip:
                continue
            meta = {k: v for k, v in f.metadata.items() if k not in ("help", "flag")}
            help_text = f"{f.metadata.get('help', '')} (default: {getattr(getattr(defaults, section), f.name)})"
            flag = "--" + name.replace("_", "-")
            if str(f.type) in ("bool",) or f.type is bool:
                group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                                   help=help_text)
            else:
                kind = meta.pop("type", _kind(f))
                group.add_argument(flag, dest=name, type=kind, default=argparse.SUPPRESS, help=help_text, **meta)
            dests[name] = (section, f.name)
    return dests


def experiment_from_namespace(given: dict, dests: dict, base: Experiment | None = None,
                              base_has_preset: bool = False) -> Experiment:
    """The experiment: ``base`` (defaults), its preset (the one given, if any), then the given flags.
    ``base_has_preset``: ``base`` is a saved experiment whose values already hold its preset's (a config file),
    so the preset is applied only when one is given."""
    base = base or Experiment()
    per = {s: {} for s in SECTIONS}
    for dest, value in given.items():
        if dest in dests:
            section, field = dests[dest]
            per[section][field] = tuple(value) if isinstance(value, list) else value
    if "preset" in per["run"]:
        base = base.replace(run={"preset": per["run"]["preset"]})
    elif base_has_preset:
        return base.replace(**{s: v for s, v in per.items() if v})
    return base.with_preset().replace(**{s: v for s, v in per.items() if v})


def load_experiment_file(path) -> Experiment:
    """The experiment of a config file (``--config``): a run's config.json or a sweep's best_config.json
    (sections as config.json has them; an ``env_description`` is ignored).  ValueError naming ``--config``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config {path}: no such file (a run's config.json or a sweep's best_config.json)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"--config {path}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a JSON object of sections (run, line, env, ppo, ...)")
    data.pop("env_description", None)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ValueError(f"--config {path}: unknown section(s) {unknown}; a config file has the sections {SECTIONS} "
                         "(as a run's config.json)")
    data.setdefault("run", {})  # sections, not the flat table of an older config.json
    try:
        exp = Experiment.from_json(data)
    except (TypeError, ValueError) as err:
        raise ValueError(f"--config {path}: {err}") from None
    # A run directory's own state (resume, its name) is not part of a configuration to start from.
    return exp.replace(run={"resume": False})


def build_parser(prog: str = "train.py", description: str = "") -> tuple[argparse.ArgumentParser, dict]:
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                    help="start from this config file instead of the defaults: a run's config.json or a sweep's "
                         "best_config.json; the flags given replace its values")
    return ap, add_flags(ap)


def experiment_from_args(argv=None, prog: str = "train.py", description: str = "") -> Experiment:
    ap, dests = build_parser(prog, description)
    given = vars(ap.parse_args(argv))
    if "config" in given:
        base = load_experiment_file(given.pop("config"))
        return experiment_from_namespace(given, dests, base, base_has_preset=True)
    return experiment_from_namespace(given, dests)
