"""Gymnasium environments over the jitted JAX environment (the ``gym`` extra: gymnasium).

    import gymnasium as gym
    import jaxforge.gym  # registers the ids

    env = gym.make("jaxforge/HeatingLine-v0", observation="pyrometer")
    vec = gym.make_vec("jaxforge/HeatingLine-v0", num_envs=512)      # one jitted vmapped call per step
    hold = gym.make("jaxforge/HeatingLineWarmHold-v0")

Keyword arguments (all optional): ``line`` (a line description file, default the shipped line),
``observation`` ("full" | "pyrometer"), ``shield`` ("auto" | "on" | "off"), ``scenario`` ("train" |
"held-out" | "nominal"), ``segments`` (40), ``hold_pattern`` ("searched" | "paper" | a JSON file) and, for
``make``, ``render_mode="rgb_array"``.

* :class:`HeatingLineEnv`: one environment; ``step`` is the env's jitted ``step_env`` (no automatic
  reset: Gymnasium's caller resets).  ``reset(seed=s)`` makes the episode sequence reproducible.
* :class:`HeatingLineVectorEnv`: ``num_envs`` environments stepped together by one jitted, vmapped
  ``env.step``; the reset of an ended sub-environment happens in the same step (Gymnasium's
  ``AutoresetMode.SAME_STEP``) and ``infos["final_obs"]`` holds its last observation.

Observations and actions are numpy ``float32`` arrays inside the declared Box bounds.
"""

from __future__ import annotations

try:
    import gymnasium as gym
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("jaxforge.gym needs gymnasium: pip install 'jaxforge[gym]'") from err
import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.experiment import Experiment, build_env
from jaxforge.twin import default_line

ENV_ID = "jaxforge/HeatingLine-v0"
WARM_HOLD_ID = "jaxforge/HeatingLineWarmHold-v0"


def _build(mode, observation, shield, scenario, segments, hold_pattern, line="default"):
    exp = Experiment().replace(line=dict(file=str(line), segments=segments),
                               env=dict(mode=mode, observation=observation, shield=shield, scenario=scenario,
                                        hold_pattern=hold_pattern))
    return build_env(exp.validate())


def _spaces(env, params):
    o, a = env.observation_space(params), env.action_space(params)
    obs_space = gym.spaces.Box(np.asarray(o.low, np.float32), np.asarray(o.high, np.float32), dtype=np.float32)
    act_space = gym.spaces.Box(np.asarray(a.low, np.float32), np.asarray(a.high, np.float32), dtype=np.float32)
    return obs_space, act_space


def _info(info) -> dict:
    """What the step reports: zone powers (W), faults, shield, and the pieces cut so far
    (``piece_cut`` mask, ``exit_temperature`` in C where cut and 0 elsewhere: no NaN in an info dict)."""
    exit_t = np.asarray(info["exit_temperature"])
    cut = np.isfinite(exit_t)
    out = {k: np.asarray(info[k]) for k in ("zone_power", "power_fault", "shield_active", "pieces", "pieces_desired",
                                            "pieces_required")}
    out.update(piece_cut=cut, exit_temperature=np.where(cut, exit_t, 0.0))
    return out


def _colour(t):
    """Temperature (C) to RGB in [0, 1]: black at 20 C through red, orange and yellow to white at 1100 C."""
    stops = np.array([20.0, 500.0, 800.0, 1000.0, default_line().spec.max_temperature])
    rgb = np.array([[0.05, 0.05, 0.1], [0.6, 0.0, 0.0], [0.95, 0.35, 0.0], [1.0, 0.85, 0.1], [1.0, 1.0, 0.9]])
    t = np.clip(np.asarray(t, np.float64), stops[0], stops[-1])
    return np.stack([np.interp(t, stops, rgb[:, c]) for c in range(3)], -1)


def render_line(env, state, width: int = 600, height: int = 80) -> np.ndarray:
    """The bar's temperature along the line as an (height, width, 3) uint8 image, coils in grey."""
    lp, ls = state.params, state.line
    length = float(lp.line_length)
    img = np.ones((height, width, 3))
    px = lambda x: int(np.clip(round(x / length * (width - 1)), 0, width - 1))  # noqa: E731
    for a, b in zip(np.asarray(lp.coil_start), np.asarray(lp.coil_end)):
        img[8:22, px(a):px(b) + 1] = 0.6
    temps = np.asarray(env.line.temperature(lp, ls)[0])
    centres = np.asarray(env.line.segment_centres(lp, ls.tail)[0])
    dx = float(lp.bar_length) / env.config.line.n_segments
    for t, c, gone in zip(temps, centres, np.asarray(ls.sheared[0])):
        if gone or c + dx / 2 < 0 or c - dx / 2 > length:
            continue
        img[30:62, px(c - dx / 2):px(c + dx / 2) + 1] = _colour(t)
    img[70:72, :] = 0.2  # the roller table; the shear is its right end
    return (255 * img).astype(np.uint8)


class HeatingLineEnv(gym.Env):
    """One forging-line environment (Gymnasium API) over the jitted JAX twin."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, mode: str = "normal", observation: str = "full", shield: str = "auto",
                 scenario: str = "train", segments: int = 40, hold_pattern: str = "searched",
                 render_mode: str | None = None, line: str = "default"):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.jax_env, self.params = _build(mode, observation, shield, scenario, segments, hold_pattern, line)
        self.observation_space, self.action_space = _spaces(self.jax_env, self.params)
        self.render_mode = render_mode
        self._reset = jax.jit(self.jax_env.reset)
        self._step = jax.jit(self.jax_env.step_env)
        self._key = None
        self._state = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)) if seed is None else seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._reset(k, self.params)
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        obs, self._state, reward, term, trunc, info = self._step(None, self._state, jnp.asarray(action, jnp.float32),
                                                                 self.params)
        info = _info(info)
        return np.asarray(obs, np.float32), float(reward), bool(term), bool(trunc), info

    def render(self):
        if self.render_mode == "rgb_array" and self._state is not None:
            return render_line(self.jax_env, jax.device_get(self._state))
        return None


class HeatingLineVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` environments in one jitted, vmapped step (same-step automatic reset)."""

    metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, mode: str = "normal", observation: str = "full", shield: str = "auto",
                 scenario: str = "train", segments: int = 40, hold_pattern: str = "searched", line: str = "default",
                 **_ignored):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.jax_env, self.params = _build(mode, observation, shield, scenario, segments, hold_pattern, line)
        self.single_observation_space, self.single_action_space = _spaces(self.jax_env, self.params)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._reset = jax.jit(jax.vmap(self.jax_env.reset, (0, None)))
        self._step = jax.jit(jax.vmap(self.jax_env.step, (0, 0, 0, None)))
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._key = jax.random.PRNGKey(seed if isinstance(seed, int) else int(seed[0]))
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._reset(jax.random.split(k, self.num_envs), self.params)
        return np.asarray(obs, np.float32), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._key, k = jax.random.split(self._key)
        obs, self._state, reward, term, trunc, info = self._step(
            jax.random.split(k, self.num_envs), self._state, jnp.asarray(actions, jnp.float32), self.params)
        done = np.asarray(info["done"])
        infos = {"final_obs": np.asarray(info["final_obs"], np.float32), "_final_obs": done,
                 "episode_return": np.asarray(info["episode_return"]), "_episode_return": done,
                 **_info(info)}
        return (np.asarray(obs, np.float32), np.asarray(reward, np.float64), np.asarray(term), np.asarray(trunc),
                infos)


def register() -> None:
    """Register the two ids (done on import; harmless to repeat)."""
    for env_id, kwargs in ((ENV_ID, {}), (WARM_HOLD_ID, {"mode": "warm-hold"})):
        if env_id in gym.registry:
            continue
        gym.register(env_id, entry_point="jaxforge.gym:HeatingLineEnv",
                     vector_entry_point="jaxforge.gym:HeatingLineVectorEnv", kwargs=kwargs)


register()
