"""The training loop behind ``train.py``: PPO, then (warm-hold runs) gradient fine-tuning through the twin.

``python train.py --num-envs 2048`` trains DRL_n on defaults; ``--mode warm-hold`` trains DRL_wh.
Every field of the experiment (:mod:`jaxforge.experiment`) is a flag.  Both phases run inside jit, chunk
by chunk, through one driver (:func:`run_phase`): between chunks the host checks that everything is
finite, appends the CSV (and TensorBoard), reports progress and writes an atomic checkpoint.  A
non-finite loss stops the run and keeps the last good checkpoint; Ctrl-C saves one; ``--resume``
continues from it.  ``--init-from RUN_DIR`` starts a new run from another run's trained policy
(:func:`check_init_from`, :meth:`Trainer.initial_state`).

``--sweep NAME=V1,V2,...`` stacks sweep configurations x seeds as the runs of one compiled program
(:mod:`jaxforge.experiment.sweep`: the swept values are traced inputs of the chunk); ``--distributed``
spreads the runs (``--shard runs``) or the environments (``--shard envs``) over the devices of several
processes (:mod:`jaxforge.agents.distributed`): every process computes, process 0 writes the run directory.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.agents.distributed import initialize as initialize_distributed
from jaxforge.agents.finetune import make_finetune
from jaxforge.agents.ppo import initial_params, make_train, normalizer
from jaxforge.devices import batch_mesh, mesh_size
from jaxforge.env.heating import READS_FULL
from jaxforge.experiment import Experiment, build_env, describe, experiment_from_args
from jaxforge.experiment import sweep as sweeps
from jaxforge.experiment.artifact import load_policy_state, policy_templates
from jaxforge.experiment.evaluation import evaluate_run
from jaxforge.experiment.rundir import (CHECKPOINT, CONFIG, CsvLog, load_checkpoint, load_config, load_description,
                                        load_finetune, save_checkpoint, save_config)
from jaxforge.twin import resolve_line

FINETUNE_CSV = "finetune.csv"
#: Columns of progress.csv: the episode figures of the env (``<name>_100``) come after these.
PPO_FIELDS = ("seed", "update", "env_steps", "episodes")
SWEEP_FIELD = "config"  # progress.csv's and finetune.csv's column of the sweep configuration (with --sweep only)
PPO_TAIL = ("reward_mean", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "grad_norm",
            "log_std", "shield_rate", "filter_rate", "steps_per_second", "wall_seconds")
FINETUNE_FIELDS = ("seed", "step", "loss", "desired", "overheated", "grad_norm", "lr", "wall_seconds")


def to_host(tree):
    """``tree`` as numpy on this host.  In a multi-process run an array sharded over other processes' devices
    is gathered (a collective: every process calls this at the same point)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def is_writer() -> bool:
    """Whether this process writes the run directory and prints progress (process 0 of a multi-process run)."""
    return jax.process_index() == 0


class Trainer:
    """The compiled functions of one experiment, vmapped over its runs (sweep configurations x seeds: run
    ``c * num_seeds + s``), sharded over ``run.devices`` devices by environments or by runs (``run.shard``)."""

    def __init__(self, exp: Experiment):
        exp.validate()
        self.exp = exp
        # The run whose policy starts this one (--init-from), checked before anything is built; a resumed run
        # goes on from its own checkpoint and never reads it again.
        self.init_from = check_init_from(exp) if exp.run.init_from and not exp.run.resume else None
        self.init_meta = None
        self.env, self.env_params = build_env(exp)
        self.ppo = exp.ppo
        # The sweep's configurations ([{}] without one) and the traced values of every run (run axis first).
        self.configs = exp.sweep_configs()
        self.sweeping = bool(exp.run.sweep)
        self.num_runs = len(self.configs) * exp.run.num_seeds
        init, chunk, policy, self.network = make_train(self.ppo, self.env, self.env_params,
                                                       env_values=sweeps.env_values)
        self.policy = policy
        self.mesh = run_mesh(exp.run.devices, exp.run.shard, exp.ppo.num_envs, self.num_runs)
        hp = sweeps.hyperparameters(self.configs, exp.run.num_seeds) if self.sweeping else {}
        self.hp = self.replicate(hp)  # placed as the parameters are: a run's values beside its state
        obs_size = self.env.observation_size()
        params_one = jax.jit(lambda k: initial_params(self.network, obs_size, k))
        init_fn = jax.jit(jax.vmap(init))

        def params_fn(keys):
            # Seed by seed, then stacked: the orthogonal initialisation is a QR decomposition, and jaxlib's
            # batched QR kernel (vmapped over seeds) deadlocks intermittently on the CPU (bench/NOTES.md).
            # Every configuration of a sweep starts from its seed's parameters: computed once per seed.
            per_seed = [params_one(k) for k in keys[:exp.run.num_seeds]]
            return jax.tree.map(lambda *leaves: jnp.stack(leaves), *(per_seed * len(self.configs)))

        self.init = lambda keys: init_fn(keys, params_fn(keys), hp)
        # init_with(keys, stacked params): a fresh state around given parameters
        self.init_with = lambda keys, params: init_fn(keys, params, hp)
        compiled = jax.jit(jax.vmap(chunk))
        # chunk(state): one chunk of every run, the sweep's traced values (self.hp, run axis first) beside the state;
        # chunk_jit(state, hp) the jitted function itself (to lower and compile ahead, bench/).
        self.chunk_jit = compiled
        self.chunk = lambda state: compiled(state, self.hp)
        self.finetune_cfg = exp.finetune_resolved()
        ft_init, ft_chunk = make_finetune(self.finetune_cfg, self.env, self.env_params, self.network,
                                          normalizer(self.ppo.normalize_obs))
        self.finetune_init = jax.jit(jax.vmap(ft_init))
        self.finetune_chunk = jax.jit(jax.vmap(ft_chunk))
        self.metric_names = tuple(f"{k}_100" for k in self.env.metric_names)

    @property
    def csv_fields(self) -> tuple:
        head = PPO_FIELDS[:1] + ((SWEEP_FIELD,) if self.sweeping else ()) + PPO_FIELDS[1:]
        return head + self.metric_names + PPO_TAIL

    def run_ids(self, run: int) -> dict:
        """The CSV's identification of run ``run``: its seed, and its sweep configuration with a sweep."""
        seeds = self.exp.run.num_seeds
        return {"seed": run % seeds, SWEEP_FIELD: run // seeds} if self.sweeping else {"seed": run}

    def initial_finetune(self, state):
        """A fresh fine-tuning state that starts from the PPO policy of every run."""
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(self.seed_keys())
        return self.place_runs(self.finetune_init(to_host(state.params), keys))

    def seed_keys(self):
        """The key of every run: configuration ``c`` of a sweep trains on the seeds' keys (common random numbers
        across configurations: run ``c * num_seeds + s`` is seed ``s`` of ``--num-seeds``)."""
        keys = jax.random.split(jax.random.PRNGKey(self.exp.run.seed), self.exp.run.num_seeds)
        return jnp.tile(keys, (len(self.configs), 1)) if self.sweeping else keys

    def place_runs(self, tree):
        """``tree`` (run axis first) with its runs split over the mesh (``--shard runs``); unchanged otherwise.
        In a multi-process run every process holds the whole tree (:func:`_global`)."""
        if self.mesh is None or self.exp.run.shard != "runs":
            return tree
        from jax.sharding import NamedSharding, PartitionSpec

        return _global(tree, lambda x: NamedSharding(self.mesh, PartitionSpec("runs")))

    def place(self, state):
        """``--shard envs``: the environment axis of the in-flight environments over the mesh, the rest
        replicated (each device steps its share of every run's environments; XLA inserts the reductions of
        the update).  ``--shard runs``: every leaf's run axis over the mesh (each device trains whole runs)."""
        if self.mesh is None:
            return state
        if self.exp.run.shard == "runs":
            return self.place_runs(state)
        from jax.sharding import NamedSharding, PartitionSpec

        by_env = NamedSharding(self.mesh, PartitionSpec(None, "envs"))  # (runs, envs, ...)
        state = self.replicate(state)
        return state.replace(env_state=_global(state.env_state, lambda x: by_env),
                             obs=_global(state.obs, lambda x: by_env))

    def initial_state(self):
        """The state before the first update.  With ``--init-from``: every seed starts from the source run's
        policy (:meth:`source_policy`), network parameters and observation normaliser; the optimiser state
        (a new learning-rate schedule), the counters and the episode statistics are fresh, and each seed keeps
        its own environments and rollout keys."""
        keys = self.seed_keys()
        if self.init_from is None:
            return self.place(self.init(keys))
        params, obs_norm, self.init_meta = self.source_policy()
        n = self.num_runs
        stack = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)  # noqa: E731
        return self.place(self.init_with(keys, stack(params)).replace(obs_norm=stack(obs_norm)))

    def source_policy(self):
        """The ``--init-from`` run's policy as deployed: seed 0's network parameters and observation
        normaliser (what :func:`jaxforge.experiment.load_policy` gives the controller), and its checkpoint's
        meta."""
        t_params, t_norm = policy_templates(self.exp, self.env)
        return load_policy_state(self.init_from, t_params, t_norm, seed=0,
                                 against="this run's network and observation (init_from, --init-from)")

    def replicate(self, tree):
        """``tree`` placed as the state's parameters are (unchanged with one device): replicated over the mesh
        with ``--shard envs``, split by runs with ``--shard runs``."""
        if self.mesh is None:
            return tree
        if self.exp.run.shard == "runs":
            return self.place_runs(tree)
        from jax.sharding import NamedSharding, PartitionSpec

        return _global(tree, lambda x: NamedSharding(self.mesh, PartitionSpec()))


def _global(tree, sharding_of):
    """Every leaf of ``tree`` as an array with ``sharding_of(leaf)``.  In a multi-process run each process holds
    the whole tree (built from the same seeds, or read from the checkpoint) and keeps its devices' shards."""
    if jax.process_count() == 1:
        return jax.tree.map(lambda x: jax.device_put(x, sharding_of(x)), tree)

    def put(x):
        host = np.asarray(to_host(x) if isinstance(x, jax.Array) and not x.is_fully_addressable else x)
        return jax.make_array_from_callback(host.shape, sharding_of(x), lambda idx: host[idx])

    return jax.tree.map(put, tree)


def run_mesh(devices: int, shard: str, num_envs: int, num_runs: int):
    """A 1-D mesh over the first ``devices`` devices (0: all), named by what it splits: "envs" (each run's
    environments) or "runs" (sweep configurations x seeds); None for one device.

    In a multi-process run (``--distributed``) ``jax.devices()`` spans every process's devices, and every
    process builds the same initial state from the same seed, so the global mesh sees consistent shards."""
    mesh = batch_mesh(devices, shard)
    n = mesh_size(mesh)
    if shard == "envs" and num_envs % n:
        raise ValueError(f"num_envs ({num_envs}) must be divisible by the {n} devices")
    if shard == "runs" and num_runs % n:
        raise ValueError(f"shard 'runs': the {num_runs} runs (sweep configurations x num_seeds) must be divisible by "
                         f"the {n} devices")
    return mesh


def environment_mesh(devices: int, num_envs: int):
    """The mesh of ``--shard envs`` (:func:`run_mesh`)."""
    return run_mesh(devices, "envs", num_envs, 1)


def tensorboard_writers(run_dir: Path, trainer: "Trainer") -> list:
    """One tensorboardX SummaryWriter per run (the optional 'tensorboard' extra): ``seed<N>``, with a sweep
    ``config<C>_seed<N>``."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError as err:
        raise ValueError("--tensorboard needs tensorboardX: pip install 'jaxforge[tensorboard]'") from err
    names = []
    for r in range(trainer.num_runs):
        ids = trainer.run_ids(r)
        names.append((f"config{ids[SWEEP_FIELD]}_" if SWEEP_FIELD in ids else "") + f"seed{ids['seed']}")
    return [SummaryWriter(str(run_dir / "tensorboard" / n)) for n in names]


# ------------------------------------------------------------------------------------------ driver
class Phase:
    """One chunked phase of training: how to run a chunk and how to read its metrics."""

    name: str  # "train" (PPO) or "finetune": the TensorBoard prefix and the messages
    csv: CsvLog

    def done(self, state) -> int: ...
    def total(self) -> int: ...
    def chunk(self, state): ...
    def rows(self, m, seconds: float, wall: float) -> list[dict]: ...
    def progress(self, state, m, seconds: float, wall: float) -> str: ...
    def checkpoint(self, state) -> None: ...


def run_phase(phase: Phase, state, writers, out):
    """Chunk after chunk until the phase is done: check that every value is finite (else stop and keep the
    last good checkpoint), append the CSV and TensorBoard, print progress, checkpoint.  Returns
    ``(state, stop message or None)``; Ctrl-C raises :class:`Interrupted` carrying the last good state."""
    start = time.time()
    while phase.done(state) < phase.total():
        t0 = time.time()
        try:
            new, m = phase.chunk(state)
            m = to_host(m)
        except KeyboardInterrupt:
            raise Interrupted(state) from None
        if not np.all(m["finite"]):
            bad = int(np.argmin(np.all(m["finite"], axis=0)))
            return state, (f"non-finite loss or parameters in {phase.name} chunk step {phase.done(state) + bad + 1}: "
                           "run stopped, the last good checkpoint is kept")
        state = new
        rows = phase.rows(m, time.time() - t0, time.time() - start)
        if phase.csv is not None:  # process 0 of a multi-process run writes; every process computes
            phase.csv.append(rows)
        for row in rows:
            for k, v in row.items():
                if writers and k not in ("seed", "update", "env_steps", "step") and isinstance(v, float):
                    writers[int(row["run"])].add_scalar(f"{phase.name}/{k}", v, int(row.get("env_steps", row.get("step"))))
        for w in writers:
            w.flush()
        if is_writer():
            print(phase.progress(state, m, time.time() - t0, time.time() - start), end="", file=out, flush=True)
        phase.checkpoint(state)
    return state, None


class Interrupted(Exception):
    """Ctrl-C inside a phase, carrying the last good state of that phase."""

    def __init__(self, state):
        super().__init__("interrupted")
        self.state = state


def _bar(frac: float, width: int = 28) -> str:
    n = int(width * min(1.0, frac))
    return "#" * n + "." * (width - n)


class PPOPhase(Phase):
    name = "train"

    def __init__(self, trainer: Trainer, run_dir: Path, append: bool):
        self.t, self.run_dir = trainer, run_dir
        self.csv = CsvLog(run_dir / "progress.csv", trainer.csv_fields, append=append) if is_writer() else None

    def done(self, state):
        return int(to_host(state.update)[0])

    def total(self):
        return self.t.ppo.num_updates

    def chunk(self, state):
        return self.t.chunk(state)

    def rows(self, m, seconds, wall):
        ppo, runs = self.t.ppo, self.t.num_runs
        sps = ppo.updates_per_chunk * ppo.batch_size * runs / seconds
        out = []
        for s in range(runs):
            for u in range(ppo.updates_per_chunk):
                row = {k: float(np.asarray(m[k])[s, u]) for k in self.t.csv_fields if k in m}
                steps = int(m["env_steps"][s, u])
                row.update(update=steps // ppo.batch_size, env_steps=steps, episodes=int(m["episodes"][s, u]),
                           steps_per_second=sps, wall_seconds=wall, run=s, **self.t.run_ids(s))
                out.append(row)
        self.sps = sps
        return out

    def progress(self, state, m, seconds, wall):
        ppo = self.t.ppo
        total = ppo.num_updates * ppo.batch_size
        done = int(m["env_steps"][0, -1])
        # sps counts the steps of every run (seeds x configurations); done and total are one run's.
        eta = (total - done) * self.t.num_runs / self.sps if self.sps > 0 else float("nan")
        with np.errstate(all="ignore"):  # NaN until the first episode has ended
            last = {k: float(np.mean(np.asarray(m[k])[:, -1])) for k in self.t.metric_names if k in m}
        figures = "  ".join(f"{k[:-4]} {v:7.1f}" if k == "return_100" else f"{k[:-4]} {100 * v:5.1f}%"
                            for k, v in last.items() if k in ("return_100", "desired_100", "required_100"))
        return (f"\r[{_bar(done / max(total, 1))}] {done / 1e6:6.2f}M/{total / 1e6:.1f}M steps  "
                f"{self.sps / 1e3:6.1f}k steps/s  {figures}  {wall:5.0f}s  ETA {eta:5.0f}s")

    def checkpoint(self, state):
        state = to_host(state)
        if is_writer():
            save_checkpoint(self.run_dir, state, self.t.exp, {"env_steps": int(state.env_steps[0])})


class FinetunePhase(Phase):
    name = "finetune"

    def __init__(self, trainer: Trainer, run_dir: Path, train_state, append: bool):
        self.t, self.run_dir, self.train_state = trainer, run_dir, train_state
        fields = FINETUNE_FIELDS[:1] + ((SWEEP_FIELD,) if trainer.sweeping else ()) + FINETUNE_FIELDS[1:]
        self.csv = CsvLog(run_dir / FINETUNE_CSV, fields, append=append) if is_writer() else None
        self.obs_norm = trainer.place_runs(to_host(train_state.obs_norm))

    def done(self, state):
        return int(to_host(state.step)[0])

    def total(self):
        return self.t.finetune_cfg.steps

    def chunk(self, state):
        return self.t.finetune_chunk(state, self.obs_norm)

    def rows(self, m, seconds, wall):
        out = []
        for s in range(self.t.num_runs):
            for u in np.flatnonzero(m["active"][s]):
                row = {k: float(m[k][s, u]) for k in FINETUNE_FIELDS[2:-1]}
                out.append(dict(row, step=int(m["step"][s, u]), wall_seconds=wall, run=s, **self.t.run_ids(s)))
        return out

    def progress(self, state, m, seconds, wall):
        last = int(np.flatnonzero(m["active"][0])[-1])
        done, total = int(m["step"][0, last]), self.total()
        return (f"\rfine-tuning through the twin [{_bar(done / total)}] {done}/{total} steps  "
                f"loss {np.mean(m['loss'][:, last]):7.3f}  desired {100 * np.mean(m['desired'][:, last]):5.1f}% "
                f"(batch of {self.t.finetune_cfg.episodes})  {wall:5.0f}s")

    def with_policy(self, ft_state):
        """The PPO train state carrying the fine-tuned policy."""
        return self.train_state.replace(params=self.t.replicate(ft_state.params))

    def checkpoint(self, state):
        ts, state = to_host((self.with_policy(state), state))
        if is_writer():
            save_checkpoint(self.run_dir, ts, self.t.exp, {"env_steps": int(ts.env_steps[0]),
                                                           "finetune_steps": int(state.step[0])}, finetune=state)


# ------------------------------------------------------------------------------------ --init-from
#: The network a policy carried over by ``--init-from`` must keep (besides the observation): (field, flag) of ppo.
NETWORK_FIELDS = (("hidden", "--hidden"), ("activation", "--activation"), ("normalize_obs", "--normalize-obs"))
INIT_FROM_ALLOWED = ("Allowed: another line file of the same layout (zones, coils per zone, pyrometers, controlled "
                     "zones: a calibrated or refitted twin of the same line), another mode, scenario, reward, PPO "
                     "settings, seeds; the observation (--observation, and --segments for a segment observation; "
                     "a 'full' source may start an 'estimated' or 'tracked' run, the same observation read from "
                     "an estimate) and the network (--hidden, --activation, --normalize-obs) must be the source "
                     "run's")


def _layout(desc: dict, line_file) -> dict:
    """The line layout a policy depends on, from a run's env description (and the coils per zone from its line
    file, when it can still be read): zones, pyrometers, controlled zones (1-based)."""
    zones = list(desc["zones"])
    out = {"zones": len(zones), "pyrometers": desc.get("n_pyrometers"),
           "controlled zones": tuple(zones.index(z) + 1 for z in desc["controlled_zones"])}
    try:
        out["coils per zone"] = resolve_line(line_file).coils_per_zone
    except (ValueError, OSError):  # LineFileError is a ValueError: a line file that moved or changed
        pass
    return out


def check_init_from(exp: Experiment) -> Path:
    """The run directory of ``exp.run.init_from``, checked before anything is compiled (from its config.json):
    it holds a trained run, and its policy fits ``exp`` (line layout, observation kind and size, action size,
    network).  ValueError naming init_from (--init-from) and what differs otherwise."""
    src = Path(exp.run.init_from)
    what = f"init_from (--init-from {src})"
    if not src.is_dir():
        raise ValueError(f"{what}: no such run directory")
    if not ((src / CHECKPOINT).is_file() and (src / CONFIG).is_file()):
        raise ValueError(f"{what}: {src} holds no trained run ({CONFIG} and {CHECKPOINT}, written by train.py)")
    try:
        source = load_config(src)
        src_desc = load_description(src) or describe(source)
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from None
    desc = describe(exp)
    diffs = []
    a, b = _layout(src_desc, source.line.file), _layout(desc, exp.line.file)
    layout = [f"{k} {a[k]} vs {b[k]}" for k in a if k in b and None not in (a[k], b[k]) and a[k] != b[k]]
    if layout:
        diffs.append(f"line layout ({src_desc.get('line_file')} vs {desc['line_file']}): " + ", ".join(layout))
    if src_desc["observation"] != desc["observation"] and not (src_desc["observation"] == "full"
                                                               and desc["observation"] in READS_FULL):
        diffs.append(f"observation {src_desc['observation']!r} vs {desc['observation']!r} (--observation)")
    if src_desc["num_actions"] != desc["num_actions"]:
        diffs.append(f"action size {src_desc['num_actions']} vs {desc['num_actions']} (one per controlled zone)")
    if src_desc["observation_size"] != desc["observation_size"]:
        seg = src_desc.get("n_segments"), desc["n_segments"]
        hint = f" (--segments {seg[0]} vs {seg[1]})" if seg[0] != seg[1] and desc["observation"] != "pyrometer" else ""
        diffs.append(f"observation size {src_desc['observation_size']} vs {desc['observation_size']}{hint}")
    for field, flag in NETWORK_FIELDS:
        mine, theirs = getattr(exp.ppo, field), getattr(source.ppo, field)
        if mine != theirs:
            diffs.append(f"{field} {theirs!r} vs {mine!r} ({flag})")
    if diffs:
        raise ValueError(f"{what}: the source run's policy does not fit this run (source vs this run): "
                         + "; ".join(diffs) + f". {INIT_FROM_ALLOWED}")
    return src


# -------------------------------------------------------------------------------------------- main
def _resumed(exp: Experiment, run_dir: Path) -> Experiment:
    """The saved run's experiment, going on for as long as the new one asks (PPO and fine-tuning steps)."""
    if not (run_dir / CHECKPOINT).is_file():
        raise ValueError(f"--resume: no checkpoint in {run_dir}")
    saved = load_config(run_dir)
    steps = max(saved.finetune_resolved().steps, exp.finetune_resolved().steps)
    return saved.replace(ppo={"total_timesteps": max(saved.ppo.total_timesteps, exp.ppo.total_timesteps)},
                         run={"resume": True}, finetune={"steps": steps})


def train(exp: Experiment, out=sys.stderr) -> Path:
    exp.validate()
    run_dir = exp.run_dir
    if exp.run.init_from and exp.run.resume:
        raise ValueError(f"init_from (--init-from {exp.run.init_from}) and --resume exclude each other: --resume "
                         "goes on from the run's own checkpoint, --init-from starts a new run (--name) from another "
                         "run's policy")
    if exp.run.resume:
        exp = _resumed(exp, run_dir)
    elif (run_dir / CHECKPOINT).exists():
        raise ValueError(f"{run_dir} already holds a run: pass --resume to continue it or --name for a new one")
    # The fine-tuning count as resolved by the mode now, saved in config.json: a later change of the default leaves
    # what the run is (and what --resume does with it) alone.
    exp = exp.replace(finetune={"steps": exp.finetune_resolved().steps})
    trainer = Trainer(exp)
    writer = is_writer()
    if not writer:  # another process of a multi-process run: it computes, process 0 writes and prints
        out = open(os.devnull, "w")
    run_dir.mkdir(parents=True, exist_ok=True)

    state = trainer.initial_state()
    ft_state = None
    if exp.run.resume:
        state, _, _ = load_checkpoint(run_dir, to_host(state))
        state = trainer.place(state)
        ft_state = load_finetune(run_dir, to_host(trainer.initial_finetune(state)))
        if ft_state is not None:
            ft_state = trainer.place_runs(ft_state)
        if ft_state is not None and int(state.update[0]) < trainer.ppo.num_updates:
            raise ValueError(f"--resume: {run_dir} has been fine-tuned through the twin; PPO cannot go on after that "
                             f"(--total-timesteps {exp.ppo.total_timesteps:,} > the {int(state.env_steps[0]):,} done): "
                             "start a new run")
        print(f"resumed {run_dir} at {int(to_host(state.env_steps)[0]):,} env steps"
              + (f", {int(to_host(ft_state.step)[0])} fine-tuning steps" if ft_state is not None else ""), file=out)
    elif trainer.init_from is not None:
        meta = trainer.init_meta or {}
        done = f"{meta['env_steps']:,} env steps" if "env_steps" in meta else "its checkpoint"
        if meta.get("finetune_steps"):
            done += f" and {meta['finetune_steps']} fine-tuning steps"
        print(f"every seed starts from the policy of {trainer.init_from} (its seed 0, after {done}); "
              f"optimiser and env steps fresh, on {describe(exp)['line_file']}", file=out)
    if trainer.sweeping:
        print(f"sweep: {len(trainer.configs)} configurations x {exp.run.num_seeds} seed(s) = {trainer.num_runs} runs "
              f"in one compiled program: " + "; ".join(f"{c}: {sweeps.label(v)}" for c, v in enumerate(trainer.configs)),
              file=out)
    if jax.process_count() > 1:
        print(f"{jax.process_count()} processes, {len(jax.devices())} devices, sharded by {exp.run.shard}"
              f" ({len(jax.local_devices())} on this process)", file=out)
    if writer:
        save_config(run_dir, exp, describe(exp))

    writers = tensorboard_writers(run_dir, trainer) if exp.run.tensorboard and writer else []
    start = time.time()
    stopped = None
    try:
        ppo_phase = PPOPhase(trainer, run_dir, append=exp.run.resume)
        state, stopped = run_phase(ppo_phase, state, writers, out)
        if stopped is None and trainer.finetune_cfg.steps:
            print("", file=out)
            fresh = ft_state is None
            if fresh:
                ft_state = trainer.initial_finetune(state)
            ft_phase = FinetunePhase(trainer, run_dir, state, append=not fresh)
            try:
                ft_state, stopped = run_phase(ft_phase, ft_state, writers, out)
            except Interrupted as err:
                ft_state = err.state
                raise Interrupted(ft_phase.with_policy(ft_state)) from None
            state = ft_phase.with_policy(ft_state)
    except Interrupted as err:
        state = err.state
        for wr in writers:
            wr.close()
        # Ctrl-C reaches every process of a multi-process run (srun forwards it); each one gathers, process 0 saves.
        state, ft_state = to_host((state, ft_state))
        meta = {"env_steps": int(state.env_steps[0]), "interrupted": True}
        if ft_state is not None:
            meta["finetune_steps"] = int(ft_state.step[0])
        if writer:
            save_checkpoint(run_dir, state, exp, meta, finetune=ft_state)
        print(f"\ninterrupted: checkpoint saved in {run_dir} at {int(state.env_steps[0]):,} steps "
              f"(continue with --resume --name {exp.run_name})", file=out)
        return run_dir
    print("", file=out)
    for wr in writers:
        wr.close()
    # The final state on this host (gathered from every process's devices in a multi-process run).
    state, ft_state = to_host((state, ft_state))
    if not writer:
        return run_dir
    try:
        plot_curves(run_dir, trainer)
    except ImportError:  # matplotlib is the optional "plot" extra
        pass
    if stopped:
        print(f"{stopped} ({run_dir})", file=out)
        raise FloatingPointError(stopped)
    runs = f"{exp.run.num_seeds} seed(s)" + (f" x {len(trainer.configs)} configurations" if trainer.sweeping else "")
    print(f"trained {int(state.env_steps[0]):,} env steps x {runs}"
          + (f" and {int(ft_state.step[0])} fine-tuning steps" if ft_state is not None else "")
          + f" in {time.time() - start:.0f} s", file=out)
    if exp.eval.episodes:
        log = lambda msg: print(msg, file=out, flush=True)  # noqa: E731
        result = evaluate_run(exp, trainer.policy, state.params, state.obs_norm, run_dir, log=log,
                              configs=len(trainer.configs) if trainer.sweeping else None)
        if trainer.sweeping:
            sweeps.write_report(run_dir, exp, trainer.configs, result, log=log)
    return run_dir


def plot_curves(run_dir: Path, trainer: Trainer) -> None:
    """training_curve.png (and finetune_curve.png); with a sweep one of each per configuration
    (``training_curve_config<C>.png``, its seeds as the lines)."""
    import csv

    from jaxforge.evaluate.figures import plot_finetune_curve, plot_training_curve

    for name, plot in (("progress.csv", plot_training_curve), (FINETUNE_CSV, plot_finetune_curve)):
        path = run_dir / name
        stem = "training_curve" if name == "progress.csv" else "finetune_curve"
        if not path.is_file():
            continue
        if not trainer.sweeping:
            plot(path, run_dir / f"{stem}.png")
            continue
        with open(path) as fh:
            rows = list(csv.DictReader(fh))
        for c in range(len(trainer.configs)):
            part = run_dir / f".{stem}_config{c}.csv"
            with open(part, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["seed"])
                w.writeheader()
                w.writerows(r for r in rows if int(r[SWEEP_FIELD]) == c)
            plot(part, run_dir / f"{stem}_config{c}.png")
            part.unlink()


def main(argv=None) -> int:
    try:
        exp = experiment_from_args(argv, description="Train a PPO controller of the controlled zones on the twin.")
        exp.validate()
        if exp.run.distributed:
            initialize_distributed()  # train.py --distributed has done it before importing this module
        train(exp)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError:
        return 3
    return 0
