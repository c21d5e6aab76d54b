"""The training application behind ``train.py``: configuration, run directory, chunks, checkpoints.

``python train.py --num-envs 2048`` trains DRL_n on defaults; ``--mode warm-hold`` trains DRL_wh.
Every :class:`TrainConfig` field is a command-line flag (``--num-envs``, ``--lr``, ...), documented by its
``help``.  The whole training runs inside jit, chunk by chunk; between chunks the host reports
progress, appends the CSV and writes an atomic checkpoint.  A non-finite loss stops the run and keeps
the last good checkpoint; Ctrl-C saves one; ``--resume`` continues from it.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxforge.agents.finetune import WARM_HOLD_FINETUNE_STEPS, FinetuneConfig, make_finetune
from jaxforge.agents.ppo import PPOConfig, initial_params, make_train, normalizer
from jaxforge.devices import batch_mesh, mesh_size
from jaxforge.env import SCENARIOS, EnvConfig, HeatingEnv, wrap
from jaxforge.env.heating import MODES, OBSERVATIONS, SHIELDS
from jaxforge.search import DEFAULT_PATTERN_FILE, substeps_for
from jaxforge.twin import LineConfig

CHECKPOINT = "checkpoint.msgpack"
FINETUNE_CSV = "finetune.csv"
SEARCHED_PATTERN = str(DEFAULT_PATTERN_FILE)


def _f(default, help, **kw):
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass
class TrainConfig:
    """Everything a training run is made of.  Saved as config.json in the run directory."""

    # --- run -----------------------------------------------------------------------------------
    name: str = _f("", "run name: the run directory is RUNS_DIR/NAME (default: MODE-SEED)")
    runs_dir: str = _f("runs", "folder holding the run directories")
    seed: int = _f(0, "random seed (training); evaluation uses seeds held out from it")
    num_seeds: int = _f(1, "independent runs vmapped over seeds in the same jitted call")
    resume: bool = _f(False, "continue the run in RUNS_DIR/NAME from its checkpoint")
    devices: int = _f(0, "local devices to shard the environments over (0: all; num_envs must divide evenly)")
    tensorboard: bool = _f(False, "also write TensorBoard event files to RUN_DIR/tensorboard/seed<N> "
                                  "(the CSV's scalars; needs the 'tensorboard' extra: tensorboardX)")
    distributed: bool = _f(False, "multi-host run: call jax.distributed.initialize() first (docs/training.md)")
    preset: str = _f("default", "'default' (tuned here) or 'paper' (Spinning Up PPO, clip 0.02, lr 1e-4)",
                     choices=("default", "paper"))
    # --- environment ---------------------------------------------------------------------------
    mode: str = _f("normal", "'normal' trains DRL_n; 'warm-hold' trains DRL_wh (hold and restart)", choices=MODES)
    observation: str = _f("full", "'full' (segment temperatures, paper) or 'pyrometer' (measurable only)",
                          choices=OBSERVATIONS)
    scenario: str = _f("train", "scenario distribution of the training episodes", choices=tuple(SCENARIOS))
    shield: str = _f("auto", "safety shield: 'auto' (bars > 10 m), 'on', 'off'", choices=SHIELDS)
    segments: int = _f(40, "segments per 4 m bar")
    hold_pattern: str = _f("searched", "warm-hold movement: 'searched' (the grid-search result shipped in "
                                       "jaxforge/data/warm_hold_pattern.json), 'paper' (the paper's 540 s pattern), "
                                       "or a JSON file written by `python -m jaxforge.search`")
    w_even: float = _f(1.0, "weight of R_even (unevenness against the zone targets)")
    w_heat: float = _f(1.0, "weight of R_heat (-5 when any element exceeds 1100 C)")
    w_move: float = _f(1.0, "weight of R_move (head position scaled to [0, 3])")
    w_exit: float = _f(1.0, "weight of R_exit (error of the pieces cut in the step; not in the paper)")
    # --- PPO -----------------------------------------------------------------------------------
    num_envs: int = _f(2048, "environments stepped side by side (vmapped)")
    num_steps: int = _f(16, "steps per environment in each rollout")
    total_timesteps: int = _f(25_000_000, "environment steps of the whole run")
    updates_per_chunk: int = _f(10, "PPO updates per jitted chunk (progress and checkpoints between chunks)")
    update_epochs: int = _f(4, "passes over each rollout")
    num_minibatches: int = _f(4, "minibatches per pass (num_envs * num_steps must be divisible by it)")
    gamma: float = _f(0.99, "discount factor")
    gae_lambda: float = _f(0.95, "GAE lambda")
    clip_eps: float = _f(0.2, "PPO clip ratio")
    ent_coef: float = _f(0.0, "entropy bonus coefficient")
    vf_coef: float = _f(0.5, "value loss coefficient")
    max_grad_norm: float = _f(0.5, "global gradient-norm clip")
    lr: float = _f(3e-4, "Adam learning rate (annealed linearly to 0 unless --no-anneal-lr)")
    anneal_lr: bool = _f(True, "anneal the learning rate linearly to 0")
    hidden: tuple = _f((64, 64), "hidden layer widths of actor and critic", nargs="+", type=int)
    activation: str = _f("tanh", "activation of the hidden layers", choices=("tanh", "relu", "elu"))
    log_std_init: float = _f(-1.0, "initial log standard deviation of the Gaussian policy")
    normalize_obs: bool = _f(True, "running observation normalisation (statistics saved in the checkpoint)")
    reset_pool: bool = _f(True, "draw each env's next episode once per rollout instead of at every step "
                                "(about a fifth of the env step saved)")
    # --- gradient fine-tuning through the twin (after PPO) -------------------------------------
    finetune_steps: int = _f(-1, "gradient steps that fine-tune the policy through the differentiable twin after "
                                 f"PPO (docs/training.md); -1: {WARM_HOLD_FINETUNE_STEPS} in warm-hold mode, "
                                 "0 (none) in normal mode")
    finetune_episodes: int = _f(64, "episodes per fine-tuning step")
    finetune_lr: float = _f(1e-4, "Adam learning rate of the fine-tuning (cosine-decayed to a tenth)")
    # --- evaluation ----------------------------------------------------------------------------
    eval_episodes: int = _f(1000, "evaluation episodes at the end, per scenario and controller (0: none)")
    eval_scenarios: tuple = _f(("train", "held-out"), "scenarios evaluated at the end (held-out seeds)",
                               nargs="+", choices=tuple(SCENARIOS))
    eval_optimum_episodes: int = _f(32, "first N evaluation episodes on which the gradient optimum is computed "
                                        "(0: skip it; `python -m jaxforge.evaluate` does 100)")

    # ------------------------------------------------------------------------------------------
    PAPER_PRESET = dict(clip_eps=0.02, lr=1e-4, gae_lambda=0.97, update_epochs=80, num_minibatches=1,
                        num_steps=2, anneal_lr=False, normalize_obs=False, max_grad_norm=1e6, w_exit=0.0,
                        hidden=(64, 64), activation="tanh", log_std_init=-0.5, ent_coef=0.0, finetune_steps=0)

    def ppo(self) -> PPOConfig:
        names = {f.name for f in dataclasses.fields(PPOConfig)}
        return PPOConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    def finetune(self) -> FinetuneConfig:
        """The fine-tuning settings, ``finetune_steps = -1`` resolved by the mode."""
        steps = self.finetune_steps
        if steps == -1:
            steps = WARM_HOLD_FINETUNE_STEPS if self.mode == "warm-hold" else 0
        return FinetuneConfig(steps=steps, episodes=self.finetune_episodes, lr=self.finetune_lr,
                              steps_per_chunk=max(1, min(10, steps)))

    def env_config(self) -> EnvConfig:
        return EnvConfig(line=LineConfig(n_segments=self.segments), mode=self.mode,
                         observation=self.observation, shield=self.shield)

    @property
    def run_name(self) -> str:
        return self.name or f"{self.mode}-{self.seed}"

    def validate(self) -> None:
        """All checks that need no compilation; ValueError names the field."""
        self.ppo().validate()
        if not isinstance(self.finetune_steps, int) or self.finetune_steps < -1:
            raise ValueError(f"finetune_steps must be an integer >= 0, or -1 (by mode), got {self.finetune_steps!r}")
        self.finetune().validate()
        if self.tensorboard:
            import importlib.util

            if importlib.util.find_spec("tensorboardX") is None:
                raise ValueError("tensorboard: --tensorboard needs tensorboardX (pip install 'jaxforge[tensorboard]')")
        if self.devices < 0:
            raise ValueError(f"devices must be >= 0 (0: all local devices), got {self.devices}")
        if self.devices and self.num_envs % self.devices:
            raise ValueError(f"num_envs ({self.num_envs}) must be divisible by devices ({self.devices})")
        for name in ("num_seeds", "segments"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}")
        if self.eval_optimum_episodes < 0:
            raise ValueError(f"eval_optimum_episodes must be >= 0, got {self.eval_optimum_episodes}")
        for name in ("w_even", "w_heat", "w_move", "w_exit"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.hold_pattern not in ("searched", "paper", "") and not Path(self.hold_pattern).is_file():
            raise ValueError(f"hold_pattern must be 'searched', 'paper' or an existing JSON file, "
                             f"got {self.hold_pattern!r}")
        self.env_config()

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"], d["eval_scenarios"] = list(self.hidden), list(self.eval_scenarios)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        d["hidden"], d["eval_scenarios"] = tuple(d["hidden"]), tuple(d["eval_scenarios"])
        d.setdefault("finetune_steps", 0)  # a run saved before the fine-tuning existed had none
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="train.py", description="Train a PPO controller of zones 3-5 on the twin.",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        meta = dict(f.metadata)
        help_text = meta.pop("help")
        if f.type in ("bool", bool):
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                            help=f"{help_text} (default: {f.default})")
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            kind = meta.pop("type", kind)
            ap.add_argument(flag, type=kind, default=argparse.SUPPRESS, help=f"{help_text} (default: {f.default})",
                            **meta)
    return ap


def config_from_args(argv=None) -> TrainConfig:
    """Defaults, then the preset, then the flags given explicitly (which always win)."""
    given = vars(build_parser().parse_args(argv))
    for key in ("hidden", "eval_scenarios"):
        if key in given:
            given[key] = tuple(given[key])
    cfg = TrainConfig()
    if given.get("preset", cfg.preset) == "paper":
        cfg = dataclasses.replace(cfg, **TrainConfig.PAPER_PRESET)
    return dataclasses.replace(cfg, **given)


# ------------------------------------------------------------------------------------------- env
def load_hold_pattern(path: str) -> tuple[dict, dict]:
    """Line and env overrides from a pattern file written by ``python -m jaxforge.search``."""
    data = json.loads(Path(path).read_text())
    pattern = data.get("best") or data
    line = {"hold_turns": [float(x) for x in pattern["hold_turns"]]}
    for key in ("hold_speed", "hold_duration"):
        if key in pattern:
            line[key] = float(pattern[key])
    env = {}
    if "zone2_hold_power_mw" in pattern:
        env["hold_power"] = (0.0, float(pattern["zone2_hold_power_mw"]) * 1e6)
    return line, env


def hold_pattern_file(cfg: TrainConfig) -> str | None:
    """The pattern file of a warm-hold run (None: the paper's pattern, or normal mode)."""
    if cfg.mode != "warm-hold":
        return None  # normal production never holds
    return {"paper": None, "": None, "searched": SEARCHED_PATTERN}.get(cfg.hold_pattern, cfg.hold_pattern)


def make_env(cfg: TrainConfig, scenario: str | None = None):
    """The environment and its parameters for a config (validated, nothing compiled)."""
    env_cfg = cfg.env_config()
    pattern_file = hold_pattern_file(cfg)
    line_overrides, overrides = load_hold_pattern(pattern_file) if pattern_file else ({}, {})
    if line_overrides:
        # A faster warm-hold stroke than the roller speed needs more sub-steps (validated by the twin).
        substeps = max(env_cfg.line.n_substeps, substeps_for(line_overrides.get("hold_speed", 0.0), cfg.segments))
        env_cfg = dataclasses.replace(env_cfg, line=dataclasses.replace(
            env_cfg.line, n_hold_turns=len(line_overrides["hold_turns"]), n_substeps=substeps))
    env = wrap(HeatingEnv(env_cfg))
    line_params = env.line.default_params(**line_overrides)
    overrides.update(even=cfg.w_even, heat=cfg.w_heat, move=cfg.w_move, exit=cfg.w_exit)
    if cfg.preset == "paper":
        overrides["zone_weights"] = (1.0, 1.0, 1.0, 1.0, 1.0)
    params = env.default_params(scenario or cfg.scenario, line=line_params, **overrides)
    return env, params


# ------------------------------------------------------------------------------------ checkpoints
def save_checkpoint(run_dir: Path, state, cfg: TrainConfig, meta: dict, finetune=None) -> Path:
    """Write the train state (and the fine-tuning state, once it runs) atomically: a crash mid-write
    leaves the previous checkpoint intact."""
    path = run_dir / CHECKPOINT
    tmp = path.with_suffix(".tmp")
    payload = {"state": serialization.to_state_dict(jax.device_get(state)), "config": cfg.to_json(), "meta": meta}
    if finetune is not None:
        payload["finetune"] = serialization.to_state_dict(jax.device_get(finetune))
    with open(tmp, "wb") as fh:
        fh.write(serialization.msgpack_serialize(payload))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(run_dir: Path, template):
    payload = serialization.msgpack_restore((Path(run_dir) / CHECKPOINT).read_bytes())
    state = serialization.from_state_dict(template, payload["state"])
    return state, TrainConfig.from_json(payload["config"]), payload["meta"]


def load_finetune(run_dir: Path, template):
    """The fine-tuning state saved with the checkpoint, or None if the run has not been fine-tuned."""
    payload = serialization.msgpack_restore((Path(run_dir) / CHECKPOINT).read_bytes())
    if "finetune" not in payload:
        return None
    return serialization.from_state_dict(template, payload["finetune"])


class Trainer:
    """Holds the compiled functions of one configuration (vmapped over seeds, the environments
    sharded over ``cfg.devices`` local devices)."""

    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        self.env, self.env_params = make_env(cfg)
        self.ppo = cfg.ppo()
        init, chunk, policy, self.network = make_train(self.ppo, self.env, self.env_params)
        self.policy = policy
        self.mesh = environment_mesh(cfg.devices, cfg.num_envs)
        obs_size = self.env.observation_size()
        params_one = jax.jit(lambda k: initial_params(self.network, obs_size, k))
        init_fn = jax.jit(jax.vmap(init))

        def params_fn(keys):
            # Seed by seed, then stacked: the orthogonal initialisation is a QR decomposition, and jaxlib's
            # batched QR kernel (vmapped over seeds) deadlocks intermittently on the CPU (gdb: two threads
            # in jax::QrFactorization -> ParallelBatchMap waiting, every pool thread idle).  Once per run.
            return jax.tree.map(lambda *leaves: jnp.stack(leaves), *[params_one(k) for k in keys])

        self.init = lambda keys: init_fn(keys, params_fn(keys))
        self.chunk = jax.jit(jax.vmap(chunk))
        self.finetune_cfg = cfg.finetune()
        ft_init, ft_chunk = make_finetune(self.finetune_cfg, self.env, self.env_params, self.network,
                                          normalizer(self.ppo.normalize_obs))
        self.finetune_init = jax.jit(jax.vmap(ft_init))
        self.finetune_chunk = jax.jit(jax.vmap(ft_chunk))

    def initial_finetune(self, state):
        """A fresh fine-tuning state that starts from the PPO policy of every seed."""
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(self.seed_keys())
        return self.finetune_init(jax.device_get(state.params), keys)

    def seed_keys(self):
        return jax.random.split(jax.random.PRNGKey(self.cfg.seed), self.cfg.num_seeds)

    def place(self, state):
        """Shard the environment axis of the in-flight environments over the mesh, replicate the rest.
        The jitted chunk then runs SPMD: each device steps its share of the environments."""
        if self.mesh is None:
            return state
        from jax.sharding import NamedSharding, PartitionSpec

        by_env = NamedSharding(self.mesh, PartitionSpec(None, "envs"))  # (seeds, envs, ...)
        state = self.replicate(state)
        return state.replace(env_state=jax.device_put(state.env_state, by_env), obs=jax.device_put(state.obs, by_env))

    def initial_state(self):
        return self.place(self.init(self.seed_keys()))

    def replicate(self, tree):
        """``tree`` replicated over the mesh (unchanged with one device): parameters, statistics."""
        if self.mesh is None:
            return tree
        from jax.sharding import NamedSharding, PartitionSpec

        return jax.device_put(tree, jax.tree.map(lambda _: NamedSharding(self.mesh, PartitionSpec()), tree))


def environment_mesh(devices: int, num_envs: int):
    """A 1-D mesh ("envs") over the first ``devices`` devices (0: all); None for one device.

    In a multi-host run (``--distributed``) ``jax.devices()`` spans every host, and every process builds
    the same initial state from the same seed, so the global mesh sees consistent shards."""
    mesh = batch_mesh(devices, "envs")
    if num_envs % mesh_size(mesh):
        raise ValueError(f"num_envs ({num_envs}) must be divisible by the {mesh_size(mesh)} devices")
    return mesh


# ------------------------------------------------------------------------------------- reporting
CSV_FIELDS = ("seed", "update", "env_steps", "episodes", "return_100", "desired_100", "required_100",
              "overheated_100", "reward_mean", "policy_loss", "value_loss", "entropy", "approx_kl",
              "clip_fraction", "grad_norm", "log_std", "shield_rate", "steps_per_second", "wall_seconds")


def _progress(done_steps, total, sps, row, elapsed):
    width = 28
    frac = min(1.0, done_steps / max(total, 1))
    bar = "#" * int(width * frac) + "." * (width - int(width * frac))
    eta = (total - done_steps) / sps if sps > 0 else float("nan")
    ret = row["return_100"]
    return (f"\r[{bar}] {done_steps / 1e6:6.2f}M/{total / 1e6:.1f}M steps  {sps / 1e3:6.1f}k steps/s  "
            f"R100 {ret:7.1f}  desired {100 * row['desired_100']:5.1f}%  required {100 * row['required_100']:5.1f}%  "
            f"{elapsed:5.0f}s  ETA {eta:5.0f}s")


def tensorboard_writers(run_dir: Path, cfg: TrainConfig) -> list:
    """One tensorboardX SummaryWriter per seed (the optional 'tensorboard' extra)."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError as err:
        raise ValueError("--tensorboard needs tensorboardX: pip install 'jaxforge[tensorboard]'") from err
    return [SummaryWriter(str(run_dir / "tensorboard" / f"seed{s}")) for s in range(cfg.num_seeds)]


# -------------------------------------------------------------------------------------- evaluation
EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes come from seed + this: never the training stream


def hold_recipe_power(cfg: TrainConfig) -> float:
    """Zone 3-5 power (W) of the warm-hold recipe: the pattern file's ``hold_power_mw`` (the searched
    pattern: 0.15 MW), 0.1 MW for the paper's pattern (the level the search scores it at), 0 in normal mode."""
    if cfg.mode != "warm-hold":
        return 0.0
    pattern_file = hold_pattern_file(cfg)
    if pattern_file is None:
        return 0.1e6
    data = json.loads(Path(pattern_file).read_text())
    return float((data.get("best") or data).get("hold_power_mw", 0.1)) * 1e6


def policy_controllers(trainer: Trainer, state) -> list:
    """The trained policy of every seed, stochastic (as in the paper) and deterministic (mean action)."""
    from jaxforge.evaluate.controllers import policy

    out = []
    for s in range(trainer.cfg.num_seeds):
        params = jax.tree.map(lambda x: x[s], state.params)
        obs_norm = jax.tree.map(lambda x: x[s], state.obs_norm)
        tag = "drl" if s == 0 else f"drl_seed{s}"
        out.append(policy(trainer.policy, params, obs_norm, deterministic=False, name=tag))
        out.append(policy(trainer.policy, params, obs_norm, deterministic=True, name=f"{tag}_deterministic"))
    return out


def evaluate_run(trainer: Trainer, state, run_dir: Path, eval_cfg=None, log=print, out_dir=None) -> dict:
    """The full evaluation (:mod:`jaxforge.evaluate`) of a trained state; writes eval.json and figures
    to ``out_dir`` (default: the run directory)."""
    from jaxforge.evaluate.suite import EvalConfig, evaluate

    cfg = trainer.cfg
    if eval_cfg is None:
        scenarios = tuple(dict.fromkeys((cfg.scenario,) + tuple(cfg.eval_scenarios)))
        eval_cfg = EvalConfig(episodes=cfg.eval_episodes, scenarios=scenarios, seed=cfg.seed + EVAL_SEED_OFFSET,
                              optimum_episodes=min(cfg.eval_optimum_episodes, cfg.eval_episodes))
    return evaluate(lambda scenario: make_env(cfg, scenario), policy_controllers(trainer, state), eval_cfg,
                    out_dir=out_dir or run_dir, hold_w=hold_recipe_power(cfg), training_csv=Path(run_dir) / "progress.csv",
                    log=log)


# -------------------------------------------------------------------------------------------- main
def train(cfg: TrainConfig, out=sys.stderr) -> Path:
    cfg.validate()
    run_dir = Path(cfg.runs_dir) / cfg.run_name
    if cfg.resume:
        if not (run_dir / CHECKPOINT).is_file():
            raise ValueError(f"--resume: no checkpoint in {run_dir}")
        saved = TrainConfig.from_json(json.loads((run_dir / "config.json").read_text()))
        # The saved run defines everything but how long it goes on (PPO steps, fine-tuning steps).
        cfg = dataclasses.replace(saved, total_timesteps=max(saved.total_timesteps, cfg.total_timesteps), resume=True,
                                  finetune_steps=max(saved.finetune().steps, cfg.finetune().steps))
    elif (run_dir / CHECKPOINT).exists():
        raise ValueError(f"{run_dir} already holds a run: pass --resume to continue it or --name for a new one")
    trainer = Trainer(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    csv_path = run_dir / "progress.csv"
    ft_csv = run_dir / FINETUNE_CSV

    state = trainer.initial_state()
    ft_state = None
    if cfg.resume:
        state, _, meta = load_checkpoint(run_dir, state)
        state = trainer.place(state)
        ft_state = load_finetune(run_dir, trainer.initial_finetune(state))
        if ft_state is not None and int(state.update[0]) < trainer.ppo.num_updates:
            raise ValueError(f"--resume: {run_dir} has been fine-tuned through the twin; PPO cannot go on after that "
                             f"(--total-timesteps {cfg.total_timesteps:,} > the {int(state.env_steps[0]):,} done): "
                             "start a new run")
        print(f"resumed {run_dir} at {int(state.env_steps[0]):,} env steps"
              + (f", {int(ft_state.step[0])} fine-tuning steps" if ft_state is not None else ""), file=out)
    else:
        with open(csv_path, "w", newline="") as fh:
            csv.writer(fh).writerow(CSV_FIELDS)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_json(), indent=2))

    writers = tensorboard_writers(run_dir, cfg) if cfg.tensorboard else []
    ppo = trainer.ppo
    total = ppo.num_updates * ppo.batch_size
    start = time.time()
    wall_before = 0.0
    stopped = None
    try:
        while int(state.update[0]) < ppo.num_updates:
            t0 = time.time()
            new_state, m = trainer.chunk(state)
            m = jax.device_get(m)
            dt = time.time() - t0
            if not np.all(m["finite"]):
                bad = int(np.argmin(np.all(m["finite"], axis=0)))
                stopped = (f"non-finite loss or parameters at update {int(state.update[0]) + bad + 1}: "
                           f"run stopped, the last good checkpoint in {run_dir} is kept")
                break
            state = new_state
            steps_chunk = ppo.updates_per_chunk * ppo.batch_size * cfg.num_seeds
            sps = steps_chunk / dt
            with open(csv_path, "a", newline="") as fh:
                w = csv.writer(fh)
                for s in range(cfg.num_seeds):
                    for u in range(ppo.updates_per_chunk):
                        row = {k: float(np.asarray(m[k])[s, u]) for k in CSV_FIELDS if k in m}
                        w.writerow([s, int(m["env_steps"][s, u]) // ppo.batch_size, int(m["env_steps"][s, u]),
                                    int(m["episodes"][s, u])] + [row.get(k, "") for k in CSV_FIELDS[4:-2]]
                                   + [sps, wall_before + time.time() - start])
                        if writers:
                            step = int(m["env_steps"][s, u])
                            for k, v in dict(row, steps_per_second=sps).items():
                                if k not in ("seed", "update", "env_steps"):
                                    writers[s].add_scalar(f"train/{k}", v, step)
            for wr in writers:
                wr.flush()
            last = {k: float(np.nanmean(np.asarray(m[k])[:, -1])) for k in ("return_100", "desired_100",
                                                                              "required_100")}
            print(_progress(int(state.env_steps[0]), total, sps, last, time.time() - start), end="", file=out,
                  flush=True)
            save_checkpoint(run_dir, state, cfg, {"env_steps": int(state.env_steps[0])})
        if stopped is None and trainer.finetune_cfg.steps:
            print("", file=out)
            state, ft_state, stopped = _finetune(trainer, state, ft_state, run_dir, writers, out)
    except (KeyboardInterrupt, _Interrupted) as err:
        if isinstance(err, _Interrupted):
            state, ft_state = err.state, err.ft_state
        for wr in writers:
            wr.close()
        meta = {"env_steps": int(state.env_steps[0]), "interrupted": True}
        if ft_state is not None:
            meta["finetune_steps"] = int(ft_state.step[0])
        save_checkpoint(run_dir, state, cfg, meta, finetune=ft_state)
        print(f"\ninterrupted: checkpoint saved in {run_dir} at {int(state.env_steps[0]):,} steps "
              f"(continue with --resume --name {cfg.run_name})", file=out)
        return run_dir
    print("", file=out)
    for wr in writers:
        wr.close()
    try:
        from jaxforge.evaluate.figures import plot_finetune_curve, plot_training_curve

        plot_training_curve(csv_path, run_dir / "training_curve.png")
        if ft_csv.is_file():
            plot_finetune_curve(ft_csv, run_dir / "finetune_curve.png")
    except ImportError:  # matplotlib is the optional "plot" extra
        pass
    if stopped:
        print(stopped, file=out)
        raise FloatingPointError(stopped)
    print(f"trained {int(state.env_steps[0]):,} env steps x {cfg.num_seeds} seed(s)"
          + (f" and {int(ft_state.step[0])} fine-tuning steps" if ft_state is not None else "")
          + f" in {time.time() - start:.0f} s", file=out)
    if cfg.eval_episodes:
        evaluate_run(trainer, state, run_dir, log=lambda msg: print(msg, file=out, flush=True))
    return run_dir


class _Interrupted(Exception):
    """Ctrl-C during the fine-tuning, carrying the states to save."""

    def __init__(self, state, ft_state):
        super().__init__("interrupted")
        self.state, self.ft_state = state, ft_state


FINETUNE_FIELDS = ("seed", "step", "loss", "desired", "overheated", "grad_norm", "lr", "wall_seconds")


def _finetune(trainer: Trainer, state, ft_state, run_dir: Path, writers, out):
    """The gradient fine-tuning phase, chunk by chunk (progress, CSV and checkpoint between chunks).
    Returns the train state with the fine-tuned policy, the fine-tuning state and a stop message (or None)."""
    cfg, ft = trainer.cfg, trainer.finetune_cfg
    ft_csv = run_dir / FINETUNE_CSV
    if ft_state is None:
        ft_state = trainer.initial_finetune(state)
        with open(ft_csv, "w", newline="") as fh:
            csv.writer(fh).writerow(FINETUNE_FIELDS)
    total = ft.steps
    start = time.time()
    try:
        while int(ft_state.step[0]) < total:
            new, m = trainer.finetune_chunk(ft_state, jax.device_get(state.obs_norm))
            m = jax.device_get(m)
            if not np.all(m["finite"]):
                bad = int(np.argmin(np.all(m["finite"], axis=0)))
                return state, ft_state, (f"non-finite loss or parameters at fine-tuning step "
                                         f"{int(ft_state.step[0]) + bad + 1}: run stopped, the last good checkpoint "
                                         f"in {run_dir} is kept")
            ft_state = new
            state = state.replace(params=trainer.replicate(ft_state.params))
            with open(ft_csv, "a", newline="") as fh:
                w = csv.writer(fh)
                for s in range(cfg.num_seeds):
                    for u in np.flatnonzero(m["active"][s]):
                        row = [s, int(m["step"][s, u])] + [float(m[k][s, u]) for k in FINETUNE_FIELDS[2:-1]]
                        w.writerow(row + [time.time() - start])
                        for k, v in zip(FINETUNE_FIELDS[2:-1], row[2:]) if writers else ():
                            writers[s].add_scalar(f"finetune/{k}", v, row[1])
            done = int(ft_state.step[0])
            last = int(np.flatnonzero(m["active"][0])[-1])
            bar = "#" * int(28 * done / total) + "." * (28 - int(28 * done / total))
            print(f"\rfine-tuning through the twin [{bar}] {done}/{total} steps  loss {np.mean(m['loss'][:, last]):7.3f}  "
                  f"desired {100 * np.mean(m['desired'][:, last]):5.1f}% (batch of {ft.episodes})  "
                  f"{time.time() - start:5.0f}s", end="", file=out, flush=True)
            save_checkpoint(run_dir, state, cfg, {"env_steps": int(state.env_steps[0]), "finetune_steps": done},
                            finetune=ft_state)
    except KeyboardInterrupt:
        raise _Interrupted(state, ft_state) from None  # the last good states, for the caller to save
    return state, ft_state, None


def main(argv=None) -> int:
    try:
        cfg = config_from_args(argv)
        cfg.validate()
        if cfg.distributed:
            jax.distributed.initialize()  # coordinator, process count and id from the cluster environment
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        train(cfg)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError:
        return 3
    return 0
