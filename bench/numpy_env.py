"""The twin's normal-production MDP written again in plain numpy, for the baseline comparison.

``NumpyHeatingLine(batch)`` holds ``batch`` environments as (batch, segments) arrays and steps them
with numpy; ``batch=1`` is one environment, stepped from Python the way the paper's simulator was
(and the way Gymnasium and Stable-Baselines3 step one environment).  ``HeatingGymEnv`` wraps one of
them as a ``gymnasium.Env``.

Same physics, observation and reward as ``jaxforge.env.HeatingEnv`` in normal mode (overlap power,
free convection, radiation with the liner inside coils, the exact Curie crossing, the shear with its
in-step interpolation, R_even / R_heat / R_move / R_exit), from the same ``LineParams`` and target
profile, in float64.  Auto-reset draws the training scenario's ranges for the bar temperature and
position (the other ranges are kept at their nominal value).  ``bench/vs_baseline.py`` checks that
it agrees with the twin on a fixed schedule before it times anything.
"""

from __future__ import annotations

import math

import numpy as np

from jaxforge.physics.material import enthalpy_numpy, temperature_numpy
from jaxforge.twin.spec import SPEC

SIGMA = 5.670374419e-8


class NumpyHeatingLine:
    def __init__(self, env, env_params, batch: int = 1, seed: int = 0):
        self.batch = batch
        p = env_params.line
        g = lambda v: np.asarray(v, np.float64)  # noqa: E731
        self.n = env.config.line.n_segments
        self.n_sub = env.config.line.n_substeps
        self.L, self.D = float(g(p.bar_length)), float(g(p.diameter))
        self.dx = self.L / self.n
        self.area = math.pi * self.D * self.dx
        self.mass = float(g(p.density)) * math.pi * self.D ** 2 / 4 * self.dx
        self.a, self.b = g(p.coil_start), g(p.coil_end)
        self.coil_len = self.b - self.a
        self.zone = np.repeat(np.arange(5), env.config.line.coils_per_zone)
        zone_len = np.array([self.coil_len[self.zone == z].sum() for z in range(5)])
        self.share = self.coil_len / zone_len[self.zone]
        self.k_above = g(p.efficiency_above_curie)[self.zone]
        self.k_below = float(g(p.efficiency_below_curie))
        self.eps, self.eps_liner = float(g(p.emissivity)), float(g(p.liner_emissivity))
        self.h_conv, self.n_conv = float(g(p.convection_coefficient)), float(g(p.convection_exponent))
        self.ta = float(g(p.ambient_temperature))
        self.hc = float(enthalpy_numpy(float(g(p.curie_temperature))))
        self.line_end, self.v = float(g(p.line_length)), float(g(p.line_speed))
        self.period = float(g(p.control_period))
        self.p_max = g(p.zone_max_power)
        self.upstream = g(env_params.production_power)
        self.profile = g(env_params.target_profile)
        self.grid = np.linspace(0.0, self.line_end, self.profile.size)
        self.max_steps = int(env_params.max_steps)
        w = env_params.reward
        self.w = {k: float(g(getattr(w, k))) for k in ("even", "heat", "move", "exit", "heat_penalty", "move_scale")}
        self.zone_w = g(w.zone_weights)
        self.region = self.a[::env.config.line.coils_per_zone]
        sc = env_params.scenario
        self.t_range = g(sc.bar_temperature)
        self.head_range = g(sc.head_position)
        self.rng = np.random.default_rng(seed)
        self.obs_size = self.n + 5
        self.reset_all()

    # ------------------------------------------------------------------------------------ state
    def _fresh(self, k: int):
        t0 = self.rng.uniform(*self.t_range, size=k)
        head = self.rng.uniform(*self.head_range, size=k)
        return (enthalpy_numpy(np.repeat(t0[:, None], self.n, 1)), head - self.L)

    def reset_all(self, t0=None, head=None):
        self.h, self.tail = self._fresh(self.batch)
        if t0 is not None:
            self.h = enthalpy_numpy(np.full((self.batch, self.n), t0, np.float64))
        if head is not None:
            self.tail = np.full(self.batch, head - self.L)
        self.time = np.zeros(self.batch)
        self.steps = np.zeros(self.batch, np.int64)
        self.gone = np.zeros((self.batch, self.n), bool)
        self.exit_t = np.full((self.batch, self.n), np.nan)
        self.t_max = temperature_numpy(self.h)
        return self.observation()

    def observation(self):
        centres = self.tail[:, None] + (np.arange(self.n) + 0.5) * self.dx
        dev = temperature_numpy(self.h) - np.interp(centres, self.grid, self.profile)
        temps = np.where(self.gone, 0.0, np.clip(dev / 20.0, -5.0, 5.0))
        horizon = self.max_steps * self.period
        extra = np.stack([(self.tail + self.L) / self.line_end, self.tail / self.line_end, self.time / horizon,
                          np.zeros(self.batch), np.zeros(self.batch)], 1)
        return np.concatenate([temps, extra], 1).astype(np.float32)

    # ------------------------------------------------------------------------------------- step
    def _substep(self, coil_power, dt):
        mid = self.tail + 0.5 * self.v * dt
        x0 = mid[:, None] + np.arange(self.n) * self.dx
        x1 = x0 + self.dx
        overlap = np.maximum(0.0, np.minimum(x1[..., None], self.b) - np.maximum(x0[..., None], self.a))
        frac = overlap / self.coil_len  # (B, n, coils)
        power = np.einsum("bnc,bc->bn", frac, coil_power)
        power_above = np.einsum("bnc,bc->bn", frac, coil_power * self.k_above)
        inside = overlap.sum(-1) / self.dx
        active = ~self.gone
        power, power_above = np.where(active, power, 0.0), np.where(active, power_above, 0.0)
        t = temperature_numpy(self.h)
        eps = self.eps * (1 - inside) + self.eps_liner * inside
        d = t - self.ta
        loss = self.area * self.h_conv * np.sign(d) * np.abs(d) ** self.n_conv + self.area * SIGMA * eps * (
            (t + 273.15) ** 4 - (self.ta + 273.15) ** 4)
        r_low, r_high = (self.k_below * power - loss) / self.mass, (power_above - loss) / self.mass
        below = self.h < self.hc
        rate = np.where(below, r_low, r_high)
        other = np.where(below, r_high, r_low)
        free = self.h + rate * dt
        crosses = np.where(below, free > self.hc, free < self.hc)
        t_cross = np.clip((self.hc - self.h) / np.where(rate == 0, 1.0, rate), 0.0, dt)
        held = np.where(below, other <= 0, other >= 0)
        crossed = np.where(held, self.hc, self.hc + other * (dt - t_cross))
        h_new = np.where(active, np.where(crosses, crossed, free), self.h)
        t_new = temperature_numpy(h_new)
        c0 = self.tail[:, None] + (np.arange(self.n) + 0.5) * self.dx
        c1 = c0 + self.v * dt
        cut = active & (c1 >= self.line_end)
        f = np.clip((self.line_end - c0) / (c1 - c0), 0.0, 1.0)
        t_seen = np.where(cut, t + f * (t_new - t), t_new)
        self.exit_t = np.where(cut, t_seen, self.exit_t)
        self.t_max = np.where(active, np.maximum(self.t_max, t_seen), self.t_max)
        self.gone = self.gone | cut
        self.h = h_new
        self.tail = self.tail + self.v * dt
        self.time = self.time + dt

    def step(self, action):
        """``action`` (batch, 3) in [-1, 1] -> (obs, reward, terminated, truncated, exit temperatures)."""
        a = np.clip(np.nan_to_num(np.asarray(action, np.float64), nan=-1.0), -1.0, 1.0).reshape(self.batch, 3)
        zp = np.concatenate([np.broadcast_to(self.upstream, (self.batch, 2)), 0.5 * (a + 1.0) * self.p_max[2:]], 1)
        coil_power = zp[:, self.zone] * self.share
        gone_before = self.gone.copy()
        for _ in range(self.n_sub):
            self._substep(coil_power, self.period / self.n_sub)
        self.steps += 1
        reward = self._reward(gone_before)
        terminated = self.gone.all(1)
        truncated = (self.steps >= self.max_steps) & ~terminated
        exit_t = self.exit_t.copy()
        done = terminated | truncated
        if done.any():
            k = int(done.sum())
            h, tail = self._fresh(k)
            self.h[done], self.tail[done] = h, tail
            self.time[done], self.steps[done] = 0.0, 0
            self.gone[done], self.exit_t[done] = False, np.nan
            self.t_max[done] = temperature_numpy(h)
        return self.observation(), reward, terminated, truncated, exit_t

    def _reward(self, gone_before):
        t = temperature_numpy(self.h)
        centres = self.tail[:, None] + (np.arange(self.n) + 0.5) * self.dx
        zone = np.clip(np.searchsorted(self.region, centres, side="right") - 1, 0, 4)
        weight = np.where(~self.gone & (centres >= 0.0), self.zone_w[zone], 0.0)
        err = np.abs(t - np.interp(centres, self.grid, self.profile))
        wsum = weight.sum(1)
        mean_err = (weight * err).sum(1) / np.maximum(wsum, 1e-6)
        r_even = np.where(wsum > 0, np.clip(-np.log10(np.maximum(mean_err, 1e-6)), -2.0, 1.0), 0.0)
        cut = self.gone & ~gone_before
        n_cut = cut.sum(1)
        exit_err = np.where(cut, np.abs(np.nan_to_num(self.exit_t) - SPEC.target), 0.0).sum(1) / np.maximum(n_cut, 1)
        r_exit = np.where(n_cut > 0, np.clip(-np.log10(np.maximum(exit_err, 1e-6)), -2.0, 1.0), 0.0)
        over = np.where(~gone_before, self.t_max, -np.inf).max(1) > SPEC.max_temperature
        r_heat = np.where(over, -self.w["heat_penalty"], 0.0)
        r_move = self.w["move_scale"] * np.clip((self.tail + self.L) / self.line_end, 0.0, 1.0)
        return self.w["even"] * r_even + self.w["heat"] * r_heat + self.w["move"] * r_move + self.w["exit"] * r_exit


def make_gym_env(env, env_params, seed: int = 0):
    """One numpy environment as a ``gymnasium.Env`` (needs the baseline extra)."""
    import gymnasium as gym

    class HeatingGymEnv(gym.Env):
        metadata = {"render_modes": []}

        def __init__(self):
            self.line = NumpyHeatingLine(env, env_params, batch=1, seed=seed)
            self.observation_space = gym.spaces.Box(-5.0, 5.0, (self.line.obs_size,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if seed is not None:
                self.line.rng = np.random.default_rng(seed)
            return self.line.reset_all()[0], {}

        def step(self, action):
            obs, r, term, trunc, _ = self.line.step(np.asarray(action)[None])
            return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), {}

    return HeatingGymEnv()
