"""The gradient optimum: per episode, the open-loop schedule of the controlled zones found by gradient descent
through the differentiable twin.

It knows the episode (the randomised bar, material and line of that episode are drawn from the same
key as every other controller's), so it bounds what a controller can reach on it, up to the local
optimum that gradient descent finds.  ``jax.grad`` runs through the ``lax.scan`` of whole episodes of
:meth:`~jaxforge.env.HeatingEnv.step_env`; Adam steps are projected back onto the power bounds
(actions in [-1, 1], i.e. [0, P_max]); the best schedule seen per episode is kept.  160 steps are the
default because fewer are not enough after a warm hold: on 32 warm-hold episodes 40 steps reached 87.6 %
of pieces in 1060-1080 C, 160 steps 100 % (normal production: 100 % after 40).

Loss per episode: the env's process objective (:func:`~jaxforge.env.episode_objective`),
``mean(((T_exit - 1070) / 5 K)^2)`` over its pieces plus ``overheat_weight * sum(relu(T_max - 1097 C)^2)``
over every element's running maximum, so the schedule keeps a margin below the limit that the discrete
shear and the sub-step sampling cannot eat.  The gradient fine-tuning of a policy minimises the same.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxforge.batching import batched_with
from jaxforge.devices import map_batches
from jaxforge.env import OBJECTIVE_TERMS, episode_objective


@dataclasses.dataclass(frozen=True)
class OptimumConfig:
    iterations: int = 160
    learning_rate: float = 0.05  # in action units (0.01 MW), cosine-decayed to a fifth over the iterations
    overheat_weight: float = 10.0  # of the objective's overheat term (margin: 3 K below the limit, set by the env)
    batch_size: int = 250  # episodes per compiled batch (memory of the backward pass)

    def validate(self):
        if self.iterations < 0:
            raise ValueError(f"optimum iterations must be >= 0, got {self.iterations}")
        if not 0 < self.learning_rate <= 1:
            raise ValueError(f"optimum learning_rate must be in (0, 1], got {self.learning_rate}")
        if self.batch_size < 1:
            raise ValueError(f"optimum batch_size must be >= 1, got {self.batch_size}")


def episode_loss(env, env_params, cfg: OptimumConfig):
    """``loss(actions (steps, n_controlled), key) -> scalar`` for the episode drawn from ``key``: the env's process
    objective (:func:`~jaxforge.env.episode_objective`) summed over the episode's steps."""

    def loss(actions, key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset, env_params)

        def body(carry, xs):
            s, sums = carry
            a, k = xs  # k: the faulty pyrometers' noise, where the env has them
            _, s, _, _, _, info = env.step_env(k, s, a, env_params)
            return (s, tuple(t + info[k_] for t, k_ in zip(sums, OBJECTIVE_TERMS))), None

        zero = jnp.asarray(0.0, jnp.float32)
        keys = jax.random.split(k_run, actions.shape[0])
        carry = batched_with((state, (zero, zero, zero)), key, actions)  # the body traced once under vmap
        (_, sums), _ = jax.lax.scan(body, carry, (actions, keys))
        return episode_objective(*sums, overheat_weight=cfg.overheat_weight)

    return loss


def optimise(env, env_params, keys, initial_actions, cfg: OptimumConfig = OptimumConfig()):
    """Optimised schedules (episodes, steps, n_controlled) in [-1, 1] for the episodes of ``keys``.

    ``initial_actions`` is (steps, n) (the same start for all, e.g. the recipe) or (episodes, steps, n).
    Returns ``(actions, {"initial_loss", "final_loss"})`` with per-episode losses.
    """
    cfg.validate()
    n = keys.shape[0]
    n_steps = int(env_params.max_steps)
    init = jnp.asarray(initial_actions, jnp.float32)
    if init.ndim == 2:
        init = jnp.broadcast_to(init, (n,) + init.shape)
    na = env.num_actions
    if init.shape != (n, n_steps, na):
        raise ValueError(f"initial_actions must be ({n_steps}, {na}) or ({n}, {n_steps}, {na}), got {init.shape}")
    loss = episode_loss(env, env_params, cfg)
    value_and_grad = jax.value_and_grad(loss)
    opt = optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, max(cfg.iterations, 1), alpha=0.2))

    def one(a0, key):
        def body(carry, _):
            a, opt_state, best_a, best_l = carry
            l, g = value_and_grad(a, key)
            better = l < best_l
            best_a = jnp.where(better, a, best_a)
            best_l = jnp.where(better, l, best_l)
            upd, opt_state = opt.update(g, opt_state, a)
            a = jnp.clip(optax.apply_updates(a, upd), -1.0, 1.0)  # projection onto the power bounds
            return (a, opt_state, best_a, best_l), l

        carry = batched_with((a0, opt.init(a0), a0, jnp.asarray(jnp.inf)), a0, key)
        (a, _, best_a, best_l), hist = jax.lax.scan(body, carry, None, length=cfg.iterations)
        final_l = loss(a, key)
        best_a = jnp.where(final_l < best_l, a, best_a)
        best_l = jnp.minimum(final_l, best_l)
        return best_a, loss(a0, key), best_l

    batched = jax.jit(lambda a, k: map_batches(lambda x: one(*x), (a, k), cfg.batch_size))
    actions, l0, l1 = batched(init, keys)
    return np.asarray(actions), {"initial_loss": np.asarray(l0), "final_loss": np.asarray(l1)}
