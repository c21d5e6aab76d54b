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


def experiment_from_namespace(given: dict, dests: dict, base: Experiment | None = None) -> Experiment:
    """The experiment: ``base`` (defaults), its preset (the one given, if any), then the given flags."""
    base = base or Experiment()
    per = {s: {} for s in SECTIONS}
    for dest, value in given.items():
        if dest in dests:
            section, field = dests[dest]
            per[section][field] = tuple(value) if isinstance(value, list) else value
    if "preset" in per["run"]:
        base = base.replace(run={"preset": per["run"]["preset"]})
    return base.with_preset().replace(**{s: v for s, v in per.items() if v})


def build_parser(prog: str = "train.py", description: str = "") -> tuple[argparse.ArgumentParser, dict]:
    ap = argparse.ArgumentParser(prog=prog, description=description)
    return ap, add_flags(ap)


def experiment_from_args(argv=None, prog: str = "train.py", description: str = "") -> Experiment:
    ap, dests = build_parser(prog, description)
    return experiment_from_namespace(vars(ap.parse_args(argv)), dests)
