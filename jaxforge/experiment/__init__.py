"""The experiment layer: one configuration for every application (nested, documented, validated, every
field a flag), the environment assembled from it, the run directory, and ``load_policy``.

Training, evaluation, deployment, the Gymnasium adapter and the benchmarks build on this layer; it builds
on the twin, env, agents and the evaluation library, never on an application.
"""

from jaxforge.experiment.artifact import PolicyArtifact, load_policy, load_runs
from jaxforge.experiment.assemble import build_env, describe, hold_pattern_file, hold_recipe_power
from jaxforge.experiment.cli import add_flags, experiment_from_args
from jaxforge.experiment.config import (EVAL_SEED_OFFSET, PAPER_PRESET, EnvSection, Experiment, LineSection,
                                        RunConfig)
from jaxforge.experiment.rundir import CHECKPOINT, load_checkpoint, load_config, save_checkpoint

__all__ = ["CHECKPOINT", "EVAL_SEED_OFFSET", "PAPER_PRESET", "EnvSection", "Experiment", "LineSection",
           "PolicyArtifact", "RunConfig", "add_flags", "build_env", "describe", "experiment_from_args",
           "hold_pattern_file", "hold_recipe_power", "load_checkpoint", "load_config", "load_policy", "load_runs",
           "save_checkpoint"]
