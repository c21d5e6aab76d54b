"""Gradient fine-tuning of a trained policy through the differentiable twin.

PPO learns from sampled returns; the twin is differentiable, so the policy's effect on the pieces'
exit temperatures can also be followed exactly, by ``jax.grad`` through the ``lax.scan`` of whole
episodes (backpropagation through time over the closed loop: observation -> policy -> zone powers ->
twin -> next observation).  Fine-tuning a PPO policy this way is what closes DRL_wh's gap to the
gradient optimum (docs/training.md).

Per step: a batch of fresh episodes from the training distribution, each run from reset to its end
(``max_steps``) under the stochastic policy (the noise enters as a fixed sample, ``mean + std * eps``,
so the mean learns to be good under the exploration it is evaluated with); the loss is the env's
process objective (:func:`jaxforge.env.episode_objective`: mean squared exit error in units of 5 K plus
a penalty on any element above 1097 C), averaged over the batch.  Only the actor's weights move (Adam,
cosine-decayed learning rate, global-norm clipping); the observation normaliser, the log-std and the
critic stay as PPO left them.  ``jax.checkpoint`` on the step keeps the backward pass's memory to one
episode state per step.

``make_finetune(config, env, env_params, network, normalize)`` returns pure ``init(params, key)`` and
``chunk(state, obs_norm) -> (state, metrics)`` (``config.steps_per_chunk`` gradient steps in one
``lax.scan``; steps past ``config.steps`` leave the state unchanged, ``metrics["active"]`` False); both
can be vmapped over seeds, like PPO's.

The agent layer knows environments only through the gymnax-shaped interface (``reset``, ``step_env``
and the objective terms in ``info``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxforge.agents.networks import all_finite
from jaxforge.batching import batched_with
from jaxforge.env import OBJECTIVE_TERMS, episode_objective

#: Fine-tuning steps that train.py runs by default after PPO in warm-hold mode (DRL_wh).
WARM_HOLD_FINETUNE_STEPS = 800
#: ... and in normal mode (DRL_n): enough to take the last hot pieces off PPO's held-out tail on five seeds
#: (docs/training.md, "Bars that enter hot"), about a quarter of the PPO run's time.
NORMAL_FINETUNE_STEPS = 100


def _f(default, help, **kw):
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Gradient fine-tuning settings: one declaration, documented per field (train.py's ``--finetune-*``)."""

    steps: int = _f(-1, "gradient steps that fine-tune the policy through the differentiable twin after PPO "
                        f"(docs/training.md); -1: {WARM_HOLD_FINETUNE_STEPS} in warm-hold mode, {NORMAL_FINETUNE_STEPS} in "
                        "normal mode, 0 (none) in production mode (resolved by the experiment before make_finetune)")
    episodes: int = _f(64, "episodes per fine-tuning step")
    lr: float = _f(1e-4, "Adam learning rate of the fine-tuning (cosine-decayed to a tenth)")
    max_grad_norm: float = _f(1.0, "global gradient-norm clip of the fine-tuning")
    overheat_weight: float = _f(10.0, "weight of the overheating term of the process objective")
    steps_per_chunk: int = _f(10, "fine-tuning steps per jitted chunk (progress and checkpoints between chunks)")

    def validate(self) -> None:
        """ValueError naming the field (the names are train.py's flags)."""
        for name in ("steps", "episodes", "steps_per_chunk"):
            v = getattr(self, name)
            low = -1 if name == "steps" else 1
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                allowed = "an integer >= 0, or -1 (by mode)" if name == "steps" else "an integer >= 1"
                raise ValueError(f"finetune_{name} must be {allowed}, got {v!r}")
        if not 0 < self.lr < 1:
            raise ValueError(f"finetune_lr must be in (0, 1), got {self.lr}")
        if not self.max_grad_norm > 0:
            raise ValueError(f"finetune_max_grad_norm must be > 0, got {self.max_grad_norm}")
        if not self.overheat_weight >= 0:
            raise ValueError(f"finetune_overheat_weight must be >= 0, got {self.overheat_weight}")


class FinetuneState(struct.PyTreeNode):
    params: dict  # the whole actor-critic; only the actor's leaves change
    opt_state: optax.OptState
    rng: jnp.ndarray
    step: jnp.ndarray  # gradient steps done


def actor_labels(params):
    """'actor' for the actor's weights, 'frozen' for the critic and the log-std."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "actor" if jax.tree_util.keystr(path).startswith("['params']['actor") else "frozen", params)


def make_finetune(config: FinetuneConfig, env, env_params, network, normalize):
    """Pure ``init`` and ``chunk`` for one seed; ``normalize(obs_norm, obs)`` is the trainer's observation
    normalisation and ``network`` its :class:`~jaxforge.agents.networks.ActorCritic`."""
    config.validate()
    if config.steps < 0:
        raise ValueError("FinetuneConfig.steps = -1 (by mode) must be resolved to a count before make_finetune")
    n_steps = int(env_params.max_steps)
    schedule = optax.cosine_decay_schedule(config.lr, max(config.steps, 1), alpha=0.1)
    optimizer = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.multi_transform({"actor": optax.adam(schedule), "frozen": optax.set_to_zero()}, actor_labels),
    )

    def episode(params, obs_norm, key):
        k_reset, k_noise = jax.random.split(key)
        obs, state = env.reset(k_reset, env_params)
        std = jax.lax.stop_gradient(jnp.exp(params["params"]["log_std"]))

        def body(carry, k):
            obs, state, sums, _ = carry
            mean, _, _ = network.apply(params, normalize(obs_norm, obs[None]))
            action = mean[0] + std * jax.random.normal(k, std.shape)
            obs, state, _, _, _, info = env.step_env(jax.random.fold_in(k, 1), state, action, env_params)
            sums = tuple(s + info[t] for s, t in zip(sums, OBJECTIVE_TERMS))
            # The episode figures so far (EpisodeMetrics wrapper): the last step's are the episode's.
            counts = (info["episode"]["desired"], info["episode"]["overheated"])
            return (obs, state, sums, counts), None

        zero = jnp.zeros((), jnp.float32)
        # Batched from the start under vmap: the body is traced once (jaxforge.batching).
        carry = batched_with((obs, state, (zero, zero, zero), (zero, zero)), key, params, obs_norm)
        (_, _, sums, (desired, overheated)), _ = jax.lax.scan(
            jax.checkpoint(body), carry, jax.random.split(k_noise, n_steps))
        loss = episode_objective(*sums, overheat_weight=config.overheat_weight)
        return loss, (desired, overheated)

    def batch_loss(params, obs_norm, keys):
        loss, (desired, overheated) = jax.vmap(episode, in_axes=(None, None, 0))(params, obs_norm, keys)
        return jnp.mean(loss), (desired, overheated)

    def init(params, key) -> FinetuneState:
        return FinetuneState(params, optimizer.init(params), key, jnp.asarray(0, jnp.int32))

    def _step(carry, _):
        state, obs_norm = carry
        rng, k = jax.random.split(state.rng)
        (loss, (desired, overheated)), grads = jax.value_and_grad(batch_loss, has_aux=True)(
            state.params, obs_norm, jax.random.split(k, config.episodes))
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & all_finite(params)
        # A chunk that would run past config.steps leaves the state as it is for its last steps.
        active = state.step < config.steps
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)  # noqa: E731
        new_state = FinetuneState(keep(params, state.params), keep(opt_state, state.opt_state), rng,
                                  state.step + active.astype(jnp.int32))
        metrics = {"loss": loss, "desired": jnp.mean(desired), "overheated": jnp.mean(overheated),
                   "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step), "finite": finite | ~active,
                   "step": state.step + 1, "active": active}
        return (new_state, obs_norm), metrics

    def chunk(state: FinetuneState, obs_norm):
        (state, _), metrics = jax.lax.scan(_step, (state, obs_norm), None, config.steps_per_chunk)
        return state, metrics

    return init, chunk
