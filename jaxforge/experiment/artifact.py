"""``load_policy(run_dir)``: what inference needs of a trained run, and nothing more.

A :class:`PolicyArtifact` holds the actor-critic's parameters and the observation normaliser of one seed,
the policy function, the experiment and its environment.  Its templates come from ``jax.eval_shape``
(no Trainer, no environment reset): loading a policy costs reading the checkpoint and building the env.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxforge.agents.networks import ObsNormalizer
from jaxforge.agents.ppo import make_network, make_policy
from jaxforge.experiment.assemble import build_env
from jaxforge.experiment.config import Experiment
from jaxforge.experiment.rundir import load_config, read_checkpoint


@dataclasses.dataclass
class PolicyArtifact:
    """A trained policy ready for inference: ``act(obs, key=None)`` (deterministic without a key)."""

    name: str
    experiment: Experiment
    env: Any
    env_params: Any
    params: Any  # actor-critic parameters of one seed
    obs_norm: ObsNormalizer
    policy: Callable  # policy(params, obs_norm, obs, key=None)
    seed: int = 0

    def act(self, obs, key=None):
        return self.policy(self.params, self.obs_norm, obs, key)


def policy_templates(exp: Experiment, env) -> tuple[Any, ObsNormalizer]:
    """Shapes of the network parameters and the normaliser of ``exp`` (``jax.eval_shape``: nothing runs)."""
    network = make_network(exp.ppo, env.num_actions)
    obs_size = env.observation_size()
    params = jax.eval_shape(lambda: network.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_size))))
    return params, jax.eval_shape(lambda: ObsNormalizer.create(obs_size))


def _restore(template, saved, what: str, run_dir, against: str = "its config.json"):
    restored = serialization.from_state_dict(template, saved)
    want = jax.tree.map(lambda t: tuple(t.shape), template)
    got = jax.tree.map(lambda x: tuple(np.shape(x)), restored)
    if want != got:
        raise ValueError(f"{run_dir}: the checkpoint's {what} does not fit {against} ({got} vs {want})")
    return jax.tree.map(lambda x, t: jnp.asarray(x, t.dtype), restored, template)


def load_policy_state(run_dir: str | Path, params_template, norm_template, seed: int = 0,
                      against: str = "its config.json", payload: dict | None = None) -> tuple[Any, ObsNormalizer, dict]:
    """Seed ``seed``'s network parameters and observation normaliser from a run's checkpoint (the seeds are
    stacked there), restored into the one-seed templates, and the checkpoint's meta.  ValueError if a shape
    does not fit (``against``: what the templates come from, for the message).  ``payload``: the checkpoint
    already read (:func:`read_checkpoint`)."""
    payload = read_checkpoint(run_dir) if payload is None else payload
    state = payload["state"]
    one = lambda tree: jax.tree.map(lambda x: np.asarray(x)[seed], tree)  # noqa: E731  (seeds are stacked)
    params = _restore(params_template, one(state["params"]), "network parameters", run_dir, against)
    obs_norm = _restore(norm_template, one(state["obs_norm"]), "observation normaliser", run_dir, against)
    return params, obs_norm, payload.get("meta", {})


def load_policy(run_dir: str | Path, seed: int = 0, scenario: str | None = None) -> PolicyArtifact:
    """The policy of seed ``seed`` of a run directory written by train.py (ValueError naming what is wrong)."""
    run_dir = Path(run_dir)
    exp = load_config(run_dir)
    if not 0 <= seed < exp.num_runs:
        raise ValueError(f"seed must be in [0, {exp.num_runs - 1}] (the run's seeds"
                         + (", configuration x seed of its sweep: c * num_seeds + s" if exp.run.sweep else "")
                         + f"), got {seed}")
    payload = read_checkpoint(run_dir)
    env, env_params = build_env(exp, scenario)
    t_params, t_norm = policy_templates(exp, env)
    params, obs_norm, _ = load_policy_state(run_dir, t_params, t_norm, seed, payload=payload)
    policy = make_policy(make_network(exp.ppo, env.num_actions), exp.ppo.normalize_obs)
    return PolicyArtifact(run_dir.name, exp, env, env_params, params, obs_norm, policy, seed)


def load_runs(run_dir: str | Path, scenario: str | None = None) -> tuple[PolicyArtifact, Any, ObsNormalizer, int | None]:
    """Every run of a run directory: ``(artifact of run 0, params, obs_norm, configs)`` with the parameters and
    normalisers of all runs stacked on a leading axis (the seeds; with a sweep, configuration x seed, run
    ``c * num_seeds + s``) and ``configs`` the sweep's configuration count (None without a sweep).  The
    checkpoint is read once."""
    artifact = load_policy(run_dir, scenario=scenario)
    exp = artifact.experiment
    payload = read_checkpoint(run_dir)
    runs = [load_policy_state(run_dir, artifact.params, artifact.obs_norm, r, payload=payload)
            for r in range(exp.num_runs)]
    stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    configs = len(exp.sweep_configs()) if exp.run.sweep else None
    return artifact, stack([r[0] for r in runs]), stack([r[1] for r in runs]), configs

