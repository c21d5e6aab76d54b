"""PPO (clipped objective, GAE) compiled together with the vmapped environment.

``make_train(config, env, env_params)`` returns pure functions ``init(key[, params]) -> TrainState`` and
``train_chunk(state) -> (state, metrics)``; a chunk is ``config.updates_per_chunk`` PPO updates (rollout
over ``num_envs`` environments, GAE, epochs of minibatch updates) inside one ``lax.scan``.  Both can be
vmapped over seeds.  The host only sees the state between chunks (progress, checkpoints).

Time-limit truncations are not endings: the value of the observation before the auto-reset
(``info["final_obs"]``) is bootstrapped into GAE.

The agent layer knows environments only through the gymnax-shaped interface and the wrappers'
conventions: ``info["done"]``, ``info["final_obs"]``, ``info["episode"]`` (a dict of per-episode figures,
read where an episode ended; its keys are ``env.metric_names``), optionally ``info["shield_active"]``, and
``env.supports_reset_to`` for the reset pool.  It knows no heating-specific key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxforge.agents.networks import ActorCritic, ObsNormalizer, all_finite, gaussian_entropy, gaussian_log_prob

HISTORY = 100  # episodes in the running statistics ("mean of the last 100 episode returns")

#: PPO settings that are values, not shapes: ``train_chunk(state, hp)`` takes any of them as a traced scalar
#: (``hp[name]``, vmappable over runs: a sweep in one compiled program); a setting not in ``hp`` is the
#: config's Python number, compiled in as before.
SWEEPABLE = ("lr", "ent_coef", "clip_eps", "gae_lambda", "gamma", "vf_coef", "max_grad_norm")


def _f(default, help, **kw):
    """A config field with its documentation (the CLI's help text) in the metadata."""
    return dataclasses.field(default=default, metadata=dict(help=help, **kw))


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO's settings: one declaration, documented per field (train.py's flags are generated from it)."""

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
    normalize_advantages: bool = _f(True, "normalise the advantages per minibatch")
    reset_pool: bool = _f(True, "draw each env's next episode once per rollout instead of at every step "
                                "(about a fifth of the env step saved; needs env.supports_reset_to)")
    """An environment whose episodes are shorter than ``num_steps`` would start two episodes of one rollout
    from the same draw; the heating line's episodes last 150 steps and more."""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_chunks(self) -> int:
        """Chunks of updates covering ``total_timesteps`` (rounded up to whole chunks)."""
        return max(1, -(-self.total_timesteps // (self.batch_size * self.updates_per_chunk)))

    @property
    def num_updates(self) -> int:
        return self.num_chunks * self.updates_per_chunk

    def validate(self) -> None:
        """ValueError naming the field before anything compiles."""
        for name in ("num_envs", "num_steps", "total_timesteps", "updates_per_chunk", "update_epochs",
                     "num_minibatches"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_envs * num_steps ({self.num_envs} * {self.num_steps} = {self.batch_size}) must be divisible "
                f"by num_minibatches ({self.num_minibatches})"
            )
        for name, lo, hi in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0), ("clip_eps", 1e-6, 1.0)):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
        for name in ("ent_coef", "vf_coef", "max_grad_norm"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ValueError(f"lr must be in (0, 1), got {self.lr}")
        if not self.hidden or any((not isinstance(h, int)) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty list of layer widths >= 1, got {self.hidden}")
        if self.activation not in ("tanh", "relu", "elu"):
            raise ValueError(f"activation must be one of tanh, relu, elu, got {self.activation!r}")


class Transition(struct.PyTreeNode):
    obs: jnp.ndarray
    action: jnp.ndarray
    log_prob: jnp.ndarray
    value: jnp.ndarray
    reward: jnp.ndarray
    terminated: jnp.ndarray
    truncated: jnp.ndarray
    final_value: jnp.ndarray


class EpisodeStats(struct.PyTreeNode):
    """The last HISTORY finished episodes (stamp < 0: empty slot): one (HISTORY,) array per figure of
    ``info["episode"]``."""

    stamp: jnp.ndarray
    values: dict

    @staticmethod
    def empty(names=("return",)) -> "EpisodeStats":
        return EpisodeStats(jnp.full(HISTORY, -1, jnp.int32), {k: jnp.zeros(HISTORY) for k in names})


class TrainState(struct.PyTreeNode):
    params: dict
    opt_state: optax.OptState
    obs_norm: ObsNormalizer
    env_state: object
    obs: jnp.ndarray
    rng: jnp.ndarray
    update: jnp.ndarray  # PPO updates done
    env_steps: jnp.ndarray  # environment steps done
    episodes: jnp.ndarray  # episodes finished
    stats: EpisodeStats


def compute_gae(transitions: Transition, last_value, gamma: float, lam: float):
    """GAE over a (time, env) batch.  A terminated step has no successor; a truncated step's successor
    is the observation before the reset, whose value ``final_value`` is bootstrapped."""
    next_values = jnp.concatenate([transitions.value[1:], last_value[None]], axis=0)
    next_value = jnp.where(transitions.terminated, 0.0,
                           jnp.where(transitions.truncated, transitions.final_value, next_values))
    delta = transitions.reward + gamma * next_value - transitions.value
    boundary = transitions.terminated | transitions.truncated

    def body(adv_next, x):
        d, end = x
        adv = d + gamma * lam * jnp.where(end, 0.0, adv_next)
        return adv, adv

    _, advantages = jax.lax.scan(body, jnp.zeros_like(last_value), (delta, boundary), reverse=True)
    return advantages, advantages + transitions.value


def _merge_stats(stats: EpisodeStats, episodes, done, episode: dict) -> tuple[EpisodeStats, jnp.ndarray]:
    """Write the episodes that ended in this rollout into the ring of the last HISTORY episodes.

    Episode number ``episodes + order`` goes to slot ``(episodes + order) % HISTORY``; of the episodes
    that ended now only the last HISTORY are written, so no slot is written twice: one scatter, no sort
    over all stamps (bench/NOTES.md has the timings).
    """
    done = done.reshape(-1)
    order = jnp.cumsum(done) - 1
    n_done = jnp.sum(done)
    stamp = (episodes + order).astype(jnp.int32)
    slot = jnp.where(done & (order >= n_done - HISTORY), stamp % HISTORY, HISTORY)  # HISTORY: dropped
    values = {k: v.at[slot].set(episode[k].reshape(-1).astype(jnp.float32), mode="drop")
              for k, v in stats.values.items()}
    return EpisodeStats(stats.stamp.at[slot].set(stamp, mode="drop"), values), episodes + n_done


def summarize_stats(stats: EpisodeStats) -> dict:
    """``<name>_100``: the mean of every episode figure over those of the last HISTORY episodes that have it (NaN
    before the first; a figure an episode does not have is NaN there, e.g. the in-stop fraction of a shift with
    no piece in a stop)."""
    valid = stats.stamp >= 0

    def mean(v):
        has = valid & jnp.isfinite(v)
        return jnp.where(jnp.any(has), jnp.sum(jnp.where(has, v, 0.0)) / jnp.maximum(jnp.sum(has), 1), jnp.nan)

    return {f"{k}_100": mean(v) for k, v in stats.values.items()}


def minibatch_order(key, n: int):
    """A random order of ``0 .. n-1`` for splitting a batch into minibatches: one sort of ``n`` 32-bit words.

    Each word holds random high bits and the index in its low ``ceil(log2 n)`` bits, so a plain sort of
    one array orders the indices by random keys.  Indices with equal keys keep their index order, which
    does not matter for a minibatch (a mean over its transitions); each index still falls into a uniformly
    random minibatch.  At 32768 transitions 17 random bits are left; above 2**24 transitions (fewer than
    8 random bits) this falls back to ``argsort`` of full random keys.  One sort of one array, where
    ``jax.random.permutation`` sorts twice and ``argsort`` sorts key-index pairs (timings: bench/NOTES.md).
    """
    bits = max(1, (n - 1).bit_length())
    if bits > 24:
        return jnp.argsort(jax.random.bits(key, (n,), jnp.uint32)).astype(jnp.int32)
    index_mask = jnp.uint32((1 << bits) - 1)
    words = (jax.random.bits(key, (n,), jnp.uint32) & ~index_mask) | jnp.arange(n, dtype=jnp.uint32)
    return (jnp.sort(words) & index_mask).astype(jnp.int32)


def normalizer(normalize_obs: bool):
    """``norm(obs_norm, obs)``: the running normalisation, or the identity when it is off."""
    def norm(obs_norm, obs):
        return obs_norm.normalize(obs) if normalize_obs else obs

    return norm


def initial_params(network, obs_size: int, key):
    """The network parameters that ``init(key)`` starts from (the first of its three sub-keys).

    With several seeds on the CPU, compute them seed by seed (not vmapped) and pass them to
    ``init(key, params)``: the orthogonal initialisation is a QR decomposition, and jaxlib's batched QR
    kernel (what ``vmap`` over seeds makes of it) deadlocks intermittently on the CPU (jaxlib 0.10.2; with
    8 seeds most starts hung, bench/NOTES.md)."""
    return network.init(jax.random.split(key, 3)[0], jnp.zeros((1, obs_size)))


def make_network(config: PPOConfig, num_actions: int) -> ActorCritic:
    """The actor-critic of a PPO config for an env with ``num_actions`` actions."""
    return ActorCritic(num_actions, tuple(config.hidden), config.activation, config.log_std_init)


def make_policy(network, normalize_obs: bool):
    """``policy(params, obs_norm, obs, key=None)``: actions for raw observations; the mean (deterministic)
    when ``key`` is None, a Gaussian sample otherwise."""
    norm = normalizer(normalize_obs)

    def policy(params, obs_norm, obs, key=None):
        mean, log_std, _ = network.apply(params, norm(obs_norm, obs))
        if key is None:
            return mean
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

    return policy


def make_train(config: PPOConfig, env, env_params, env_values=None):
    """Pure ``init(key, params=None, hp=None)`` and ``train_chunk(state, hp=None)`` for one seed (vmap them
    for several).

    ``hp``: a dict of traced hyperparameters, vmappable with the state (a sweep): names of
    :data:`SWEEPABLE` replace the config's values; any other name is the env's, and
    ``env_values(env_params, hp) -> env_params`` (given by the caller, who knows the env's parameters) puts
    it into the env parameters the rollout uses.  ``hp=None`` or ``{}``: the config's values, the program
    compiled as without sweeps."""
    config.validate()
    if config.reset_pool and not getattr(env, "supports_reset_to", False):
        raise ValueError("PPOConfig.reset_pool needs an env that declares supports_reset_to (its step takes "
                         "reset_to=(obs, state): jaxforge.env.AutoReset does); set reset_pool=False for this env")
    metric_names = tuple(getattr(env, "metric_names", ("return",)))
    network = make_network(config, env.num_actions)
    n_opt_steps = config.num_updates * config.update_epochs * config.num_minibatches

    def make_optimizer(lr, max_grad_norm):
        # The learning rate and the clip norm may be traced (a sweep): the schedule is jnp arithmetic on them,
        # and the optimizer state (Adam's moments, the schedule's count) does not depend on their values.
        schedule = optax.linear_schedule(lr, 0.0, n_opt_steps) if config.anneal_lr else lr
        return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(schedule, eps=1e-5))

    optimizer = make_optimizer(config.lr, config.max_grad_norm)
    obs_size = env.observation_size()
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None, 0) if config.reset_pool else (0, 0, 0, None))

    norm = normalizer(config.normalize_obs)

    def values(hp):
        """``hv(name)`` (the traced hyperparameter, else the config's) and the env parameters of ``hp``."""
        hp = dict(hp or {})
        env_keys = sorted(set(hp) - set(SWEEPABLE))
        if env_keys and env_values is None:
            raise ValueError(f"hyperparameters {env_keys} are not PPO's ({SWEEPABLE}) and make_train was given "
                             "no env_values to put them into the env parameters")
        params = env_values(env_params, hp) if env_keys else env_params
        return (lambda name: hp[name] if name in hp else getattr(config, name)), params

    def init(key, params=None, hp=None) -> TrainState:
        _, k_env, k_run = jax.random.split(key, 3)
        if params is None:
            params = initial_params(network, obs_size, key)
        _, run_params = values(hp)
        obs, env_state = v_reset(jax.random.split(k_env, config.num_envs), run_params)
        obs_norm = ObsNormalizer.create(obs_size).update(obs) if config.normalize_obs else ObsNormalizer.create(obs_size)
        zero = jnp.asarray(0, jnp.int32)
        return TrainState(params, optimizer.init(params), obs_norm, env_state, obs, k_run, zero, zero, zero,
                          EpisodeStats.empty(metric_names))

    policy = make_policy(network, config.normalize_obs)

    def _update(state: TrainState, hp):
        hv, env_params = values(hp)
        optimizer = make_optimizer(hv("lr"), hv("max_grad_norm"))
        # ------------------------------------------------------------------ rollout
        rng, k_pool = jax.random.split(state.rng)
        # Each environment's next episode, drawn once for the rollout (see PPOConfig.reset_pool).
        pool = (v_reset(jax.random.split(k_pool, config.num_envs), env_params),) if config.reset_pool else ()

        def _env_step(carry, _):
            env_state, obs, rng = carry
            rng, k_act, k_env = jax.random.split(rng, 3)
            obs_n = norm(state.obs_norm, obs)
            mean, log_std, value = network.apply(state.params, obs_n)
            action = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
            log_prob = gaussian_log_prob(action, mean, log_std)
            next_obs, env_state, reward, term, trunc, info = v_step(
                jax.random.split(k_env, config.num_envs), env_state, action, env_params, *pool)
            final_value = network.apply(state.params, norm(state.obs_norm, info["final_obs"]))[2]
            t = Transition(obs_n, action, log_prob, value, reward, term, trunc, final_value)
            keep = {"done": info["done"], "episode": {k: info["episode"][k] for k in metric_names},
                    "shield_active": info.get("shield_active", jnp.zeros_like(info["done"])),
                    "filter_active": info.get("filter_active", jnp.zeros_like(info["done"]))}
            return (env_state, next_obs, rng), (t, keep, obs)

        (env_state, last_obs, rng), (traj, infos, raw_obs) = jax.lax.scan(
            _env_step, (state.env_state, state.obs, rng), None, config.num_steps)
        last_value = network.apply(state.params, norm(state.obs_norm, last_obs))[2]
        advantages, targets = compute_gae(traj, last_value, hv("gamma"), hv("gae_lambda"))

        # ------------------------------------------------------------------ PPO epochs
        clip_eps = hv("clip_eps")

        def _loss(params, batch):
            t, adv, target = batch
            mean, log_std, value = network.apply(params, t.obs)
            log_prob = gaussian_log_prob(t.action, mean, log_std)
            ratio = jnp.exp(log_prob - t.log_prob)
            if config.normalize_advantages:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv))
            v_loss = 0.5 * jnp.mean((value - target) ** 2)
            entropy = jnp.mean(gaussian_entropy(log_std))
            total = pg + hv("vf_coef") * v_loss - hv("ent_coef") * entropy
            aux = {"policy_loss": pg, "value_loss": v_loss, "entropy": entropy,
                   "approx_kl": jnp.mean((ratio - 1) - jnp.log(ratio)),
                   "clip_fraction": jnp.mean(jnp.abs(ratio - 1) > clip_eps)}
            return total, aux

        def _epoch(carry, _):
            params, opt_state, rng = carry
            rng, k_perm = jax.random.split(rng)
            flat = jax.tree.map(lambda x: x.reshape((config.batch_size,) + x.shape[2:]), (traj, advantages, targets))
            perm = minibatch_order(k_perm, config.batch_size)
            mini = jax.tree.map(
                lambda x: x[perm].reshape((config.num_minibatches, config.minibatch_size) + x.shape[1:]), flat)

            def _minibatch(carry, batch):
                params, opt_state = carry
                (loss, aux), grads = jax.value_and_grad(_loss, has_aux=True)(params, batch)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                aux = dict(aux, loss=loss, grad_norm=optax.tree.norm(grads))
                return (optax.apply_updates(params, updates), opt_state), aux

            (params, opt_state), aux = jax.lax.scan(_minibatch, (params, opt_state), mini)
            return (params, opt_state, rng), aux

        (params, opt_state, rng), aux = jax.lax.scan(
            _epoch, (state.params, state.opt_state, rng), None, config.update_epochs)
        aux = jax.tree.map(jnp.mean, aux)
        finite = all_finite(params) & jnp.isfinite(aux["loss"])

        obs_norm = state.obs_norm.update(raw_obs) if config.normalize_obs else state.obs_norm
        stats, episodes = _merge_stats(state.stats, state.episodes, infos["done"], infos["episode"])
        env_steps = state.env_steps + config.batch_size
        new_state = TrainState(params, opt_state, obs_norm, env_state, last_obs, rng, state.update + 1,
                               env_steps, episodes, stats)
        metrics = dict(aux, finite=finite, env_steps=env_steps, episodes=episodes,
                       reward_mean=jnp.mean(traj.reward), shield_rate=jnp.mean(infos["shield_active"]),
                       filter_rate=jnp.mean(infos["filter_active"]),
                       log_std=jnp.mean(params["params"]["log_std"]), **summarize_stats(stats))
        return new_state, metrics

    def train_chunk(state: TrainState, hp=None):
        return jax.lax.scan(lambda st, _: _update(st, hp), state, None, config.updates_per_chunk)

    return init, train_chunk, policy, network
