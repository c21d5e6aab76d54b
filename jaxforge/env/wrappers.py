"""What is not the heating MDP, as thin wrappers with the same ``reset``/``step`` signature (gymnax and
Brax style): each is read, tested and reused on its own.

* :class:`DomainRandomization` - this episode's line physics drawn from ``params.scenario`` (diameter,
  specific heat, coil efficiency, emissivity, ambient, converter drift): domain randomisation through the
  params pytree.
* :class:`Shield` - the safety shield (paper 3.5): a controlled zone with an element within
  ``params.shield_margin`` of the limit gets no power.  One implementation (:func:`hot_zones`), used by
  training, the evaluation and the edge controller.
* :class:`TimeLimit` - truncation at ``params.max_steps`` (a truncation, not a termination: the trainer
  bootstraps it).
* :class:`EpisodeMetrics` - the episode's return and length, and at its end the env's per-episode
  figures (``env.episode_metrics``), in ``info["episode"]``: a trainer logs them without knowing their
  names (gymnax's LogWrapper).
* :class:`AutoReset` - a fresh episode where one ended, ``info["final_obs"]`` the observation before the
  reset; ``step(..., reset_to=(obs, state))`` starts a fresh episode drawn ahead (the reset pool, declared
  by ``supports_reset_to``).  ``step_env`` is the wrapped env's step without the reset.

:func:`wrap` assembles the standard stack; attribute access falls through to the wrapped env, so
``env.line``, ``env.observation_size()`` and the like work on any wrapper.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxforge.env import scenarios as scn


class Wrapper:
    """Passes everything through to the wrapped env; subclasses override ``reset`` and ``step``."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        return self.env.step(key, state, action, params)

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)


# ------------------------------------------------------------------------------ domain randomisation
def randomise_line(lp, draw: dict):
    """The line ``lp`` with the physics of one scenario draw (``scenarios.sample``)."""
    return lp.replace(
        diameter=lp.diameter * draw["diameter_scale"],
        cp_scale=lp.cp_scale * draw["cp_scale"],
        efficiency_above_curie=lp.efficiency_above_curie * draw["efficiency_scale"],
        emissivity=draw["emissivity"],
        ambient_temperature=draw["ambient_temperature"],
    )


class DomainRandomization(Wrapper):
    """Each episode's line physics drawn from ``params.scenario`` (the same draw the core takes its
    initial bar from), and the converter drift of the fixed zones the line file marks ``power_drift``."""

    def reset(self, key, params):
        k_draw, _ = jax.random.split(key)
        draw = scn.sample(k_draw, params.scenario)
        obs, state = self.env.reset(key, params.replace(line=randomise_line(params.line, draw)))
        drift = jnp.asarray(self.config.plant.power_drift)
        scale = jnp.where(drift, draw["upstream_power_scale"], 1.0).astype(state.upstream_scale.dtype)
        return obs, state.replace(upstream_scale=scale)


# ----------------------------------------------------------------------------------------- shield
def hot_zones(position, temperature, valid, zone_lo, zone_hi, limit):
    """(n_zones,) True for each zone ``[zone_lo, zone_hi]`` (m) holding a valid measurement point at or
    above ``limit`` (C).  Points: segment centres in the twin, pyrometer positions on the line."""
    hot = (temperature >= limit) & valid
    inside = (position[None, :] >= zone_lo[:, None]) & (position[None, :] <= zone_hi[:, None])
    return jnp.any(inside & hot[None, :], axis=1)


def controlled_zone_bounds(env, lp):
    """Start of the first coil and end of the last coil of each controlled zone (m)."""
    cpz = env.config.line.coils_per_zone
    lo = env.controlled_power(lp.coil_start[::cpz])
    hi = env.controlled_power(lp.coil_end[cpz - 1::cpz])
    return lo, hi


class Shield(Wrapper):
    """Cuts a controlled zone's power while an element inside the zone is within ``params.shield_margin``
    of the maximum temperature (``EnvConfig.shield``: "auto" is on for bars longer than 10 m).  Reports
    ``info["shield_active"]`` per controlled zone; ``info["power_fault"]`` still judges the action asked for."""

    def active(self, lp):
        mode = self.config.shield
        if mode == "on":
            return jnp.asarray(True)
        if mode == "off":
            return jnp.asarray(False)
        return lp.bar_length > 10.0

    def zones_to_cut(self, state, params):
        """(n_controlled,) True where the shield cuts the zone in the coming control period."""
        lp, ls = state.params, state.line
        lo, hi = controlled_zone_bounds(self, lp)
        centres = self.line.segment_centres(lp, ls.tail)[0]
        hot = hot_zones(centres, self.line.temperature(lp, ls)[0], ~ls.sheared[0], lo, hi,
                        self.spec.max_temperature - params.shield_margin)
        return self.active(lp) & hot

    def step(self, key, state, action, params):
        if self.config.shield == "off":
            obs, state, reward, term, trunc, info = self.env.step(key, state, action, params)
            return obs, state, reward, term, trunc, dict(info, shield_active=jnp.zeros(self.num_actions, bool))
        cut = self.zones_to_cut(state, params)
        safe = jnp.where(cut, -1.0, jnp.asarray(action, jnp.float32))  # -1 is exactly 0 W
        obs, state, reward, term, trunc, info = self.env.step(key, state, safe, params)
        return obs, state, reward, term, trunc, dict(info, shield_active=cut, power_fault=self.action_fault(action))


# ------------------------------------------------------------------------------------- time limit
class TimeLimit(Wrapper):
    """Truncates an episode after ``params.max_steps`` control periods; ``info["done"]`` is its end."""

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        truncated = truncated | ((state.step >= params.max_steps) & ~terminated)
        return obs, state, reward, terminated, truncated, dict(info, done=terminated | truncated)


# -------------------------------------------------------------------------------- episode metrics
class EpisodeMetrics(Wrapper):
    """The running episode return and length in ``info["episode_return"]`` / ``info["episode_length"]``,
    and ``info["episode"]``: ``return``, ``length`` and every entry of ``env.episode_metrics(info)``, meant
    to be read where ``info["done"]``.  ``metric_names`` lists the keys of ``info["episode"]``."""

    KEY = "episode_return"

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        return obs, state.replace(extras=dict(state.extras, **{self.KEY: jnp.asarray(0.0, jnp.float32)}))

    @property
    def metric_names(self) -> tuple:
        return ("return", "length") + tuple(self._domain_names())

    def _domain_names(self):
        names = getattr(self.env, "episode_metric_names", None)
        return names if names is not None else ("desired", "required", "overheated")

    def step(self, key, state, action, params):
        ret = state.extras[self.KEY]
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        ret = ret + reward
        state = state.replace(extras=dict(state.extras, **{self.KEY: ret}))
        episode = {"return": ret, "length": state.step.astype(jnp.float32)}
        episode.update(self.env.episode_metrics(info))
        return obs, state, reward, terminated, truncated, dict(info, episode_return=ret, episode_length=state.step,
                                                               episode=episode)


# ------------------------------------------------------------------------------------- auto-reset
class AutoReset(Wrapper):
    """A fresh episode where one ended (``info["done"]``, from TimeLimit), in the same step;
    ``info["final_obs"]`` holds the observation before the reset, to bootstrap a truncation from.

    ``step(..., reset_to=(obs, state))``: the fresh episode to start where this one ends, drawn ahead
    by the trainer once per rollout (a reset for every env at every step is about a fifth of the step's
    work).  By default one is drawn from ``key`` at every step, as gymnax does.
    """

    supports_reset_to = True

    def step_env(self, key, state, action, params):
        """The wrapped env's step, without the reset."""
        return self.env.step(key, state, action, params)

    def step(self, key, state, action, params, reset_to=None):
        obs_final, stepped, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        done = info["done"]
        obs_reset, state_reset = self.env.reset(key, params) if reset_to is None else reset_to
        state_next = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_reset, stepped)
        obs = jnp.where(done, obs_reset, obs_final)
        return obs, state_next, reward, terminated, truncated, dict(info, final_obs=obs_final)


def wrap(core, randomise: bool = True, auto_reset: bool = True):
    """The standard stack around an MDP core: domain randomisation, shield, time limit, episode metrics,
    and (``auto_reset``) the automatic reset.  Training uses it whole; an evaluation may call
    ``step_env`` for episodes without the reset."""
    env = DomainRandomization(core) if randomise else core
    env = EpisodeMetrics(TimeLimit(Shield(env)))
    return AutoReset(env) if auto_reset else env
