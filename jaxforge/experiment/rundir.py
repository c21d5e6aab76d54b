"""The run directory: config.json, the atomic checkpoint, the CSV logs.

A checkpoint is written to a temporary file, flushed and renamed over the previous one: a crash
mid-write leaves the last good checkpoint.  CSV rows are appended and flushed chunk by chunk.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import jax
from flax import serialization

from jaxforge.experiment.config import Experiment

CHECKPOINT = "checkpoint.msgpack"
CONFIG = "config.json"


def save_config(run_dir: Path, exp: Experiment, env_description: dict | None = None) -> None:
    data = exp.to_json()
    if env_description is not None:
        data["env_description"] = env_description
    (Path(run_dir) / CONFIG).write_text(json.dumps(data, indent=2))


def load_config(run_dir: Path) -> Experiment:
    """The experiment of a run directory (ValueError naming the file if there is none)."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise ValueError(f"RUN_DIR {run_dir} must hold {CONFIG} and {CHECKPOINT} (written by train.py)")
    data = json.loads(path.read_text())
    data.pop("env_description", None)
    return Experiment.from_json(data)


def load_description(run_dir: Path) -> dict | None:
    """What the run's env looked like when it was trained (config.json's ``env_description``: line, zones,
    controlled zones, pyrometers, action and observation sizes), or None in a config.json without it."""
    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise ValueError(f"RUN_DIR {run_dir} must hold {CONFIG} and {CHECKPOINT} (written by train.py)")
    return json.loads(path.read_text()).get("env_description")


def save_checkpoint(run_dir: Path, state, exp: Experiment, meta: dict, finetune=None) -> Path:
    """Write the train state (and the fine-tuning state, once it runs) atomically."""
    path = Path(run_dir) / CHECKPOINT
    tmp = path.with_suffix(".tmp")
    payload = {"state": serialization.to_state_dict(jax.device_get(state)), "config": exp.to_json(), "meta": meta}
    if finetune is not None:
        payload["finetune"] = serialization.to_state_dict(jax.device_get(finetune))
    with open(tmp, "wb") as fh:
        fh.write(serialization.msgpack_serialize(payload))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def read_checkpoint(run_dir: Path) -> dict:
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise ValueError(f"RUN_DIR {run_dir} must hold {CONFIG} and {CHECKPOINT} (written by train.py)")
    return serialization.msgpack_restore(path.read_bytes())


def load_checkpoint(run_dir: Path, template):
    """The train state (restored into ``template``), the experiment and the meta of a run's checkpoint."""
    payload = read_checkpoint(run_dir)
    state = serialization.from_state_dict(template, payload["state"])
    return state, Experiment.from_json(payload["config"]), payload["meta"]


def load_finetune(run_dir: Path, template):
    """The fine-tuning state saved with the checkpoint, or None if the run has not been fine-tuned."""
    payload = read_checkpoint(run_dir)
    if "finetune" not in payload:
        return None
    return serialization.from_state_dict(template, payload["finetune"])


class CsvLog:
    """A CSV file of fixed columns: created with its header, or appended to (resume)."""

    def __init__(self, path: Path, fields, append: bool = False):
        self.path, self.fields = Path(path), tuple(fields)
        if not (append and self.path.is_file()):
            with open(self.path, "w", newline="") as fh:
                csv.writer(fh).writerow(self.fields)

    def append(self, rows) -> None:
        with open(self.path, "a", newline="") as fh:
            w = csv.writer(fh)
            for row in rows:
                w.writerow([row.get(k, "") for k in self.fields])
            fh.flush()
