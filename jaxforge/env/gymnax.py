"""The forging-line env as a gymnax ``Environment`` (the ``gymnax`` extra), so gymnax wrappers
(``LogWrapper``, ...) and PureJaxRL-style loops run on it unchanged::

    from jaxforge.env import HeatingEnv, wrap
    from jaxforge.env.gymnax import GymnaxHeatingEnv
    from gymnax.wrappers.purerl import LogWrapper

    env = LogWrapper(GymnaxHeatingEnv(wrap(HeatingEnv(), auto_reset=False)))
    params = env.default_params
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

gymnax's own ``step`` does the automatic reset; ``step_env`` here is the wrapped env's step without a
reset (pass the core alone for no domain randomisation and no shield), the time limit is
``is_truncated``.  ``default_params`` is the training scenario's ``EnvParams``.
"""

from __future__ import annotations

try:
    from gymnax.environments import environment, spaces
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("the gymnax adapter needs gymnax: pip install 'jaxforge[gymnax]'") from err

import jax.numpy as jnp

class GymnaxHeatingEnv(environment.Environment):
    def __init__(self, env, scenario: str = "train", **param_overrides):
        self.env = env
        self._params = env.default_params(scenario, **param_overrides)

    @property
    def default_params(self):
        return self._params

    @property
    def name(self) -> str:
        return f"jaxforge-HeatingLine-{self.env.config.mode}"

    @property
    def num_actions(self) -> int:
        return self.env.num_actions

    def observation_size(self) -> int:
        return self.env.observation_size()

    def reset_env(self, key, params):
        return self.env.reset(key, params)

    def step_env(self, key, state, action, params):
        step = getattr(self.env, "step_env", self.env.step)  # never the automatic reset: gymnax does it
        obs, state, reward, terminated, _, info = step(key, state, action, params)
        return obs, state, reward, terminated, info

    def is_truncated(self, state, params):
        return (state.step >= params.max_steps) & ~self.env.line.bar_done(state.line)

    def is_terminated(self, state, params):
        return self.env.line.bar_done(state.line)

    def get_obs(self, state, params=None, key=None):
        return self.env.observation(state, params if params is not None else self._params)

    def action_space(self, params=None):
        b = self.env.action_space(params)
        return spaces.Box(jnp.asarray(b.low), jnp.asarray(b.high), b.shape, jnp.float32)

    def observation_space(self, params=None):
        b = self.env.observation_space(params)
        return spaces.Box(jnp.asarray(b.low), jnp.asarray(b.high), b.shape, jnp.float32)
