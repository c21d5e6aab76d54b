"""Actor-critic networks, the Gaussian policy's log-probability and entropy, the running observation
normaliser, and a finiteness check of a parameter tree.

The policy is a Gaussian with a state-independent log standard deviation (paper: Spinning Up PPO);
actor and critic are separate MLPs.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


class ActorCritic(nn.Module):
    action_dim: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    log_std_init: float = -0.5

    @nn.compact
    def __call__(self, obs):
        act = {"tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu}[self.activation]

        def mlp(x, out, scale, name):
            for i, width in enumerate(self.hidden):
                x = act(nn.Dense(width, kernel_init=nn.initializers.orthogonal(np.sqrt(2)), name=f"{name}_{i}")(x))
            return nn.Dense(out, kernel_init=nn.initializers.orthogonal(scale), name=f"{name}_out")(x)

        mean = mlp(obs, self.action_dim, 0.01, "actor")
        value = mlp(obs, 1, 1.0, "critic")[..., 0]
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,))
        return mean, jnp.broadcast_to(log_std, mean.shape), value


def gaussian_log_prob(x, mean, log_std):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + jnp.log(2 * jnp.pi)), axis=-1)


@struct.dataclass
class ObsNormalizer:
    """Running mean and variance of observations (parallel Welford); lives in the train state."""

    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray

    @staticmethod
    def create(size: int) -> "ObsNormalizer":
        return ObsNormalizer(jnp.zeros(size), jnp.ones(size), jnp.asarray(1e-4))

    def update(self, batch) -> "ObsNormalizer":
        batch = batch.reshape(-1, batch.shape[-1])
        b_mean, b_var, b_count = jnp.mean(batch, 0), jnp.var(batch, 0), batch.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_count
        mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        return ObsNormalizer(mean, m2 / total, total)

    def normalize(self, obs, clip: float = 10.0):
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + 1e-8), -clip, clip)


def all_finite(tree) -> jnp.ndarray:
    """True when every leaf of ``tree`` is finite (a jnp bool, usable inside jit)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))
