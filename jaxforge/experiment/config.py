"""The configuration of an experiment: nested frozen dataclasses, each field documented, each section
validated before anything compiles.

``Experiment(run, line, env, ppo, finetune, eval)``: ``ppo`` is :class:`jaxforge.agents.PPOConfig`,
``finetune`` :class:`jaxforge.agents.finetune.FinetuneConfig` and ``eval``
:class:`jaxforge.evaluate.EvalConfig`, each declared once where it is used; ``run``, ``line`` and
``env`` are declared here.  :mod:`jaxforge.experiment.cli` makes every field a command-line flag; the
run directory holds the experiment as ``config.json`` (nested by section).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from jaxforge.agents.finetune import NORMAL_FINETUNE_STEPS, WARM_HOLD_FINETUNE_STEPS, FinetuneConfig
from jaxforge.agents.ppo import PPOConfig
from jaxforge.env import SCENARIOS
from jaxforge.env.heating import (MODES, OBSERVATIONS, SAFETY_FILTERS, SAFETY_STATES, SAFETY_ZONES, SENSORS, SHIELDS,
                                  WINDOW_MARGIN_K, check_tracked)
from jaxforge.evaluate.suite import EvalConfig
from jaxforge.experiment.sweep import grid as sweep_grid
from jaxforge.twin import LineFileError, resolve_line, resolve_test_plant

EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes come from seed + this: never the training stream
PRESETS = ("default", "paper")
SHARDS = ("envs", "runs")


def _f(default, help, **kw):
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where the run lives and how it is executed."""

    name: str = _f("", "run name: the run directory is RUNS_DIR/NAME (default: MODE-SEED)")
    runs_dir: str = _f("runs", "folder holding the run directories")
    seed: int = _f(0, "random seed (training); evaluation uses seeds held out from it")
    num_seeds: int = _f(1, "independent runs vmapped over seeds in the same jitted call")
    resume: bool = _f(False, "continue the run in RUNS_DIR/NAME from its checkpoint")
    init_from: str = _f("", "RUN_DIR of a trained run whose policy (network parameters and observation "
                            "normaliser of its seed 0, the one the deployed controller uses) starts every seed of "
                            "this new run, on this run's line file; the optimiser and the env steps start fresh. "
                            "The lines must have the same layout (zones, coils, pyrometers, controlled zones), "
                            "the runs the same observation and network; not with --resume (docs/training.md)",
                       metavar="RUN_DIR")
    sweep: tuple = _f((), "NAME=V1,V2,...: train every combination of these values (repeat the flag for a grid) x "
                          "--num-seeds seeds in one compiled program; NAME is a value, not a shape: lr, ent-coef, "
                          "clip-eps, gae-lambda, gamma, vf-coef, max-grad-norm, w-even, w-heat, w-move, w-exit "
                          "(docs/training.md)", action="append", metavar="NAME=V1,V2,...")
    devices: int = _f(0, "devices to shard over (0: all, every process's in a --distributed run; the sharded "
                         "axis must divide evenly)")
    shard: str = _f("envs", "what the devices split: 'envs' (each run's environments; the update's reductions "
                            "cross devices) or 'runs' (the seeds x sweep configurations: each device trains whole "
                            "runs, no traffic between devices during training)", choices=SHARDS)
    tensorboard: bool = _f(False, "also write TensorBoard event files to RUN_DIR/tensorboard/seed<N> "
                                  "(the CSV's scalars; needs the 'tensorboard' extra: tensorboardX)")
    distributed: bool = _f(False, "multi-host run: call jax.distributed.initialize() first (docs/training.md)")
    preset: str = _f("default", "'default' (tuned here) or 'paper' (Spinning Up PPO, clip 0.02, lr 1e-4)",
                     choices=PRESETS)

    def validate(self):
        for name in ("seed", "num_seeds", "devices"):
            v = getattr(self, name)
            low = 1 if name == "num_seeds" else 0
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if not isinstance(self.init_from, str):
            raise ValueError(f"init_from must be a run directory (a path), got {self.init_from!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.shard not in SHARDS:
            raise ValueError(f"shard must be one of {SHARDS}, got {self.shard!r}")
        if not isinstance(self.sweep, tuple) or not all(isinstance(e, str) for e in self.sweep):
            raise ValueError(f"sweep must be a list of NAME=V1,V2,... entries, got {self.sweep!r}")
        if self.tensorboard:
            import importlib.util

            if importlib.util.find_spec("tensorboardX") is None:
                raise ValueError("tensorboard: --tensorboard needs tensorboardX (pip install 'jaxforge[tensorboard]')")


@dataclasses.dataclass(frozen=True)
class LineSection:
    """The plant: its line description file, and the twin's resolution."""

    file: str = _f("default", "line description file (TOML; 'default': jaxforge/data/lines/default.toml)",
                   flag="line")
    segments: int = _f(40, "segments per bar")
    test_plant: str = _f("", "line file of the plant in the 'mismatch' scenario, a line that is not the controller's "
                             "twin ('mismatched': jaxforge/data/lines/mismatched.toml; '': that one for the default "
                             "line, none for another)")

    def validate(self):
        if not isinstance(self.segments, int) or isinstance(self.segments, bool) or self.segments < 1:
            raise ValueError(f"segments must be an integer >= 1, got {self.segments!r}")
        try:
            line = resolve_line(self.file)
        except LineFileError as err:
            raise ValueError(f"line: {err}") from None
        if not self.test_plant:
            return
        try:
            plant = resolve_test_plant(self.test_plant)
        except LineFileError as err:
            raise ValueError(f"test_plant: {err}") from None
        plant.check_layout(line, "test_plant")


@dataclasses.dataclass(frozen=True)
class EnvSection:
    """The task: mode, what the policy observes, the training scenario, shield, warm-hold movement, reward."""

    mode: str = _f("normal", "'normal' trains DRL_n; 'warm-hold' trains DRL_wh (hold and restart)", choices=MODES)
    observation: str = _f("full", "'full' (segment temperatures, paper), 'pyrometer' (measurable only), "
                                  "'estimated' (segment temperatures from the estimator on the pyrometers) or, in "
                                  "production, 'tracked' (every bar from the bar tracker on what the line measures)",
                          choices=OBSERVATIONS)
    sensors: str = _f("auto", "pyrometers: 'ideal' (true surface temperature), 'faulty' (noise, bias, dropouts of "
                              "the scenario), 'auto' (faulty when the policy reads pyrometers: 'pyrometer', "
                              "'estimated')", choices=("auto",) + SENSORS)
    scenario: str = _f("upstream-drift", "scenario distribution of the training episodes ('upstream-drift': the "
                                         "'train' ranges with zones 1-2 drifting by up to 6 per cent, so that bars "
                                         "reach the controlled zones as far off the profile as a line hands them; "
                                         "'train' before 2026-12-22)", choices=tuple(SCENARIOS))
    shield: str = _f("auto", "safety shield: 'auto' (bars > 10 m), 'on', 'off'", choices=SHIELDS)
    safety_filter: str = _f("on", "predictive safety filter: before each action the twin predicts the period at the "
                                  "hottest corner of the scenario's physics ranges and scales down a zone that "
                                  "would pass the limit minus --safety-margin (docs/training.md)",
                            choices=SAFETY_FILTERS)
    safety_zones: str = _f("all", "zones the safety filter may reduce: 'all' (the fixed zones too: the line's "
                                  "interlock; production filters all with 'controlled' too), 'controlled' (the "
                                  "policy's only) or 'fixed' (the interlock alone: the policy's zones unfiltered, as "
                                  "the edge runs a production policy)",
                           choices=SAFETY_ZONES)
    safety_state: str = _f("twin", "where the safety filter's prediction of the controlled zones starts: 'twin' (the "
                                   "twin's own temperatures, the truth in simulation) or 'tracked' (production: the "
                                   "bar tracker's bound from the pyrometers, powers and bar positions, what the edge "
                                   "controller has; docs/production.md)", choices=SAFETY_STATES)
    safety_margin: float = _f(3.0, "K below the maximum temperature the safety filter keeps every predicted element")
    window_margin: float = _f(WINDOW_MARGIN_K, "the safety filter (every mode, on the twin or the bar tracker): K above the "
                                   "required window's top that an element under a controlled zone may reach (a piece "
                                   "hotter there leaves the shear above the window; inf: the temperature limit alone)")
    safety_iterations: int = _f(1, "secant refinements of the safety filter's per-zone power scale (1 to 8)")
    hold_pattern: str = _f("searched", "warm-hold movement: 'searched' (the grid-search result shipped in "
                                       "jaxforge/data/warm_hold_pattern.json), 'paper' (the line file's pattern: the "
                                       "paper's 540 s), or a JSON file written by `python -m jaxforge.search`")
    w_even: float = _f(1.0, "weight of R_even (unevenness against the zone targets)")
    w_heat: float = _f(1.0, "weight of R_heat (-5 when any element exceeds the limit)")
    w_move: float = _f(1.0, "weight of R_move (head position scaled to [0, 3])")
    w_exit: float = _f(1.0, "weight of R_exit (error of the pieces cut in the step; not in the paper)")

    def validate(self):
        for name, allowed in (("mode", MODES), ("observation", OBSERVATIONS), ("scenario", tuple(SCENARIOS)),
                              ("shield", SHIELDS), ("sensors", ("auto",) + SENSORS),
                              ("safety_filter", SAFETY_FILTERS), ("safety_zones", SAFETY_ZONES),
                              ("safety_state", SAFETY_STATES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        check_tracked(self.mode, self.observation, self.safety_filter, self.safety_zones, self.safety_state)
        for name in ("w_even", "w_heat", "w_move", "w_exit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        m = self.safety_margin
        if not (isinstance(m, (int, float)) and not isinstance(m, bool) and 0 <= m <= 200):
            raise ValueError(f"safety_margin must be in [0, 200] K, got {m!r}")
        w = self.window_margin
        if not (isinstance(w, (int, float)) and not isinstance(w, bool) and (0 <= w <= 200 or w == math.inf)):
            raise ValueError(f"window_margin must be in [0, 200] K or inf (off), got {w!r}")
        k = self.safety_iterations
        if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 8:
            raise ValueError(f"safety_iterations must be an integer in [1, 8], got {k!r}")
        if self.hold_pattern not in ("searched", "paper", "") and not Path(self.hold_pattern).is_file():
            raise ValueError(f"hold_pattern must be 'searched', 'paper' or an existing JSON file, "
                             f"got {self.hold_pattern!r}")


#: The paper's setting (``--preset paper``): Spinning Up PPO as in the paper, no R_exit, every zone in R_even.
PAPER_PRESET = {
    "ppo": dict(clip_eps=0.02, lr=1e-4, gae_lambda=0.97, update_epochs=80, num_minibatches=1, num_steps=2,
                anneal_lr=False, normalize_obs=False, max_grad_norm=1e6, hidden=(64, 64), activation="tanh",
                log_std_init=-0.5, ent_coef=0.0),
    "env": dict(w_exit=0.0),
    "finetune": dict(steps=0),
}

SECTIONS = ("run", "line", "env", "ppo", "finetune", "eval")


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything a run is made of.  Saved as config.json (by section) in the run directory."""

    run: RunConfig = RunConfig()
    line: LineSection = LineSection()
    env: EnvSection = EnvSection()
    ppo: PPOConfig = PPOConfig()
    finetune: FinetuneConfig = FinetuneConfig()
    eval: EvalConfig = EvalConfig()

    # --------------------------------------------------------------------------------- derived
    @property
    def run_name(self) -> str:
        return self.run.name or f"{self.env.mode}-{self.run.seed}"

    @property
    def run_dir(self) -> Path:
        return Path(self.run.runs_dir) / self.run_name

    def sweep_configs(self) -> list[dict]:
        """The configurations of ``--sweep`` (``[{}]`` without one), checked (:mod:`jaxforge.experiment.sweep`)."""
        return sweep_grid(self)

    @property
    def num_runs(self) -> int:
        """Runs stacked in the compiled program: sweep configurations x seeds."""
        return len(self.sweep_configs()) * self.run.num_seeds

    def finetune_resolved(self) -> FinetuneConfig:
        """The fine-tuning settings with ``steps = -1`` resolved by the mode, a chunk no longer than the run."""
        steps = self.finetune.steps
        if steps == -1:
            # Production shifts are an hour of line time: a gradient through a whole one is not what it is for.
            steps = {"warm-hold": WARM_HOLD_FINETUNE_STEPS, "normal": NORMAL_FINETUNE_STEPS}.get(self.env.mode, 0)
        return dataclasses.replace(self.finetune, steps=steps,
                                   steps_per_chunk=max(1, min(self.finetune.steps_per_chunk, steps)))

    def eval_resolved(self) -> EvalConfig:
        """The evaluation settings with the seed resolved (-1: the run's seed + EVAL_SEED_OFFSET) and the
        training scenario first."""
        scenarios = tuple(dict.fromkeys((self.env.scenario,) + tuple(self.eval.scenarios)))
        seed = self.run.seed + EVAL_SEED_OFFSET if self.eval.seed == -1 else self.eval.seed
        return dataclasses.replace(self.eval, scenarios=scenarios, seed=seed)

    def validate(self) -> "Experiment":
        """All checks that need no compilation; ValueError names the field.  Returns self."""
        self.run.validate()
        self.line.validate()
        self.env.validate()
        self.ppo.validate()
        self.finetune.validate()
        self.eval.validate()
        for name in self.eval.scenarios:
            if name not in SCENARIOS:
                raise ValueError(f"eval_scenarios must be names from {sorted(SCENARIOS)}, got {name!r}")
        configs = self.sweep_configs()  # --sweep: names, values, each value's range
        if self.run.devices and self.run.shard == "envs" and self.ppo.num_envs % self.run.devices:
            raise ValueError(f"num_envs ({self.ppo.num_envs}) must be divisible by devices ({self.run.devices})")
        runs = len(configs) * self.run.num_seeds
        if self.run.devices and self.run.shard == "runs" and runs % self.run.devices:
            raise ValueError(f"shard 'runs': the {runs} runs (sweep configurations x num_seeds) must be divisible by "
                             f"devices ({self.run.devices})")
        return self

    def replace(self, **sections) -> "Experiment":
        """A copy with fields replaced per section: ``exp.replace(ppo=dict(num_envs=64))``."""
        new = {}
        for name, values in sections.items():
            if name not in SECTIONS:
                raise ValueError(f"unknown section {name!r}; sections: {SECTIONS}")
            new[name] = dataclasses.replace(getattr(self, name), **values)
        return dataclasses.replace(self, **new)

    def with_preset(self) -> "Experiment":
        """The preset's values (``run.preset``) applied (the CLI applies them before explicit flags)."""
        return self.replace(**PAPER_PRESET) if self.run.preset == "paper" else self

    # ------------------------------------------------------------------------------------ JSON
    def to_json(self) -> dict:
        def plain(v):
            return list(v) if isinstance(v, tuple) else v

        return {name: {k: plain(v) for k, v in dataclasses.asdict(getattr(self, name)).items()} for name in SECTIONS}

    @classmethod
    def from_json(cls, d: dict) -> "Experiment":
        """From :meth:`to_json` output; a flat config.json of an older run (one table of fields) is read
        too, each key going to the section that has it."""
        if "run" not in d:
            d = _sections_from_flat(d)
        out = {}
        for name in SECTIONS:
            klass = type(getattr(cls(), name))
            fields = {f.name: f for f in dataclasses.fields(klass)}
            unknown = set(d.get(name, {})) - set(fields)
            if unknown:
                raise ValueError(f"config.json [{name}] has unknown field(s) {sorted(unknown)}")
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in d.get(name, {}).items()}
            out[name] = klass(**values)
        return cls(**out)


#: Flat names of the older train.py config (and of the flags) that are not ``<section field>``.
_FLAT = {"segments": ("line", "segments"), "finetune_steps": ("finetune", "steps"),
         "finetune_episodes": ("finetune", "episodes"), "finetune_lr": ("finetune", "lr"),
         "eval_episodes": ("eval", "episodes"), "eval_scenarios": ("eval", "scenarios"),
         "eval_optimum_episodes": ("eval", "optimum_episodes")}


def _sections_from_flat(flat: dict) -> dict:
    owners = {}
    for name in SECTIONS:
        for f in dataclasses.fields(type(getattr(Experiment(), name))):
            owners.setdefault(f.name, (name, f.name))
    owners.update(_FLAT)
    out = {name: {} for name in SECTIONS}
    for key, value in flat.items():
        if key in owners:
            section, field = owners[key]
            out[section][field] = value
    out["finetune"].setdefault("steps", 0)  # a run saved before the fine-tuning existed had none
    return out
