"""The controllers a trained policy is compared with, and how their settings are found.

* :func:`policy` - a trained PPO policy (stochastic as in the paper, or deterministic: the mean action).
* :func:`recipe` - what the line does today: constant powers of the controlled zones in production, the
  warm-hold recipe power during a hold.  :func:`search_recipe` finds the best constant on a grid.
* :func:`pid` - a PID loop per zone on the pyrometer after the zone, feed-forward from the recipe,
  output limits ``[0, P_max]`` and conditional-integration anti-windup.  :func:`tune_pid` grid-searches
  the gains on training episodes.
* :func:`schedule` - an open-loop power schedule per episode (the gradient optimum of
  :mod:`jaxforge.evaluate.optimum`).
* :func:`mpc` - receding-horizon control through the twin (:class:`jaxforge.control.Planner`), nominal or
  robust (an ensemble of parameter draws), on the twin's state or the estimator's.

All settings are in SI units (W, W/K, ...); every search scores with :func:`~.rollout.cost` on
episodes drawn from keys that the evaluation itself never uses.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.control import MpcConfig, Planner, ShiftPlanner
from jaxforge.devices import map_batches
from jaxforge.evaluate.rollout import Controller, cost, run_episodes_jax


# ------------------------------------------------------------------------------------------ policy
def policy(policy_fn, net_params, obs_norm, deterministic: bool, name: str | None = None) -> Controller:
    """A trained policy ``policy_fn(params, obs_norm, obs[None], key)`` as a controller.  The policies of one
    ``policy_fn`` are one family (every seed, stochastic and deterministic: :func:`~.rollout.run_controllers`
    runs them in one compiled call), so whether it samples is a value in its params, not a branch of the code."""

    def act(params, memory, obs, env_state, key):
        net, norm, det = params
        a = jnp.where(det, policy_fn(net, norm, obs[None]), policy_fn(net, norm, obs[None], key))
        return a[0], memory

    return Controller(name or ("drl_deterministic" if deterministic else "drl"), act,
                      (net_params, obs_norm, jnp.asarray(deterministic)), family=("policy", policy_fn))


# ------------------------------------------------------------------------------------------ recipe
def recipe(env, env_params, production_w, hold_w=0.0, name: str = "recipe") -> Controller:
    """Constant powers of the controlled zones (W): ``production_w`` in production, ``hold_w`` during a
    warm hold."""

    def act(params, memory, obs, env_state, key):
        power = jnp.where(env.is_holding(env_state), params["hold"], params["production"])
        return env.power_to_action(power, env_params), memory

    n = env.num_actions
    params = {"production": jnp.broadcast_to(jnp.asarray(production_w, jnp.float32), (n,)),
              "hold": jnp.broadcast_to(jnp.asarray(hold_w, jnp.float32), (n,))}
    return Controller(name, act, params)


def episode_scorer(env, env_params, controller: Controller):
    """``score(params, keys)``: :func:`~.rollout.cost` of ``controller`` with ``params`` on the episodes of ``keys``."""
    episodes = run_episodes_jax(env, env_params, controller)
    return lambda params, keys: cost(episodes(params, keys), env.spec)


def _grid_scorer(env, env_params, controller: Controller, keys, batch: int = 64, scorer=None):
    """``costs(grid) -> (n,) numpy``: the cost of every point of ``grid`` (a dict of params stacked on a first
    axis) on the episodes of ``keys``, ``batch`` points vmapped at a time in one compiled call.

    No remainder batch (:func:`jaxforge.devices.map_batches`), and the compiled call is kept: grids of the same
    size (the refinement rounds of :func:`search_recipe`) trace and compile once.
    ``scorer(env, env_params, controller) -> score(params, keys)``: how a point is scored (default
    :func:`episode_scorer`; :func:`jaxforge.evaluate.shifts.shift_scorer` for production shifts)."""
    run = (scorer or episode_scorer)(env, env_params, controller)
    compiled = jax.jit(lambda grid: map_batches(lambda p: run(p, keys), grid, batch))
    return lambda grid: np.asarray(compiled(grid))


def _grid_search(env, env_params, controller: Controller, grid: dict, keys, batch: int = 64, scorer=None):
    """Cost of every grid point (a dict of stacked params) on the episodes of ``keys`` (:func:`_grid_scorer`)."""
    return _grid_scorer(env, env_params, controller, keys, batch, scorer)(grid)


def search_recipe(env, env_params, keys, levels_w=None, hold_w=0.0, refinements: int = 2, scorer=None):
    """Best constant powers of the n controlled zones (W), scored by :func:`~.rollout.cost` on the episodes
    of ``keys``.

    First the grid ``levels_w`` ^ n (default 0 to P_max in 5 levels: 0.1 MW apart on the default line), then
    ``refinements`` times a 5^n grid around the best so far with a quarter of the previous spacing
    (0.025 MW, then 0.00625 MW).  Returns ``(best (n,) W, cost, constants evaluated)``.
    """
    n = env.num_actions
    p_max = float(np.max(np.asarray(env.controlled_power(env_params.line.zone_max_power))))
    levels = np.asarray(levels_w if levels_w is not None else np.linspace(0.0, p_max, 5), np.float64)
    base = recipe(env, env_params, 0.0, hold_w)
    score = _grid_scorer(env, env_params, base, keys, scorer=scorer)  # one compile for the grid and refinements

    def run(points):
        grid = {"production": jnp.asarray(points, jnp.float32),
                "hold": jnp.broadcast_to(jnp.asarray(hold_w, jnp.float32), (len(points), n))}
        return score(grid)

    points = np.array(list(itertools.product(levels, repeat=n)))
    costs = run(points)
    n_eval = len(points)
    best, best_cost = points[int(np.argmin(costs))], float(np.min(costs))
    step = float(np.min(np.diff(np.sort(levels)))) if len(levels) > 1 else 0.0
    offsets = np.array(list(itertools.product(range(-2, 3), repeat=n)), np.float64)
    for _ in range(refinements if step > 0 else 0):
        step /= 4.0
        fine = np.clip(best[None, :] + step * offsets, 0.0, p_max)
        fine_costs = run(fine)
        n_eval += len(fine)
        if float(np.min(fine_costs)) < best_cost:
            best, best_cost = fine[int(np.argmin(fine_costs))], float(np.min(fine_costs))
    return best, best_cost, n_eval


# --------------------------------------------------------------------------------------------- PID
def pid(env, env_params, kp, ki, kd, feedforward_w, hold_w=0.0, name: str = "pid") -> Controller:
    """A PID loop per controlled zone on the pyrometer after it (parallel form, in SI units).

    ``u = u_ff + kp e + ki integral(e) - kd d(T)/dt`` with ``e = T_set - T_pyrometer`` and ``T_set`` the
    env's target profile at the pyrometer (the nominal trajectory: 1070 C at the shear).  The derivative
    acts on the measurement (no kick when a new bar arrives).  Output limits ``[0, P_max]``; anti-windup by
    conditional integration (the integral is frozen while the output is saturated in the direction of
    the error).  While no bar is under a pyrometer the loop holds its integral and outputs
    ``u_ff + ki integral``; during a warm hold it outputs ``hold_w`` (the movement pattern's power) and
    holds its integral, as an operator would switch the loop to manual.
    """
    idx = jnp.asarray(env.config.plant.pyrometer_after_zone())  # the line file's pyrometer after each zone
    n = env.num_actions

    def init(params, env_state):
        z = jnp.zeros(n, jnp.float32)
        return {"integral": z, "last": z, "have_last": jnp.zeros(n, bool)}

    def act(params, memory, obs, env_state, key):
        lp = env_state.params
        dt = lp.control_period
        p_max = env.controlled_power(env_params.line.zone_max_power)
        reading, present = env.measured_pyrometers(env_state)  # faulty sensors where the env has them
        setpoint = env.target_at(env.line.pyrometer_positions(lp)[idx], lp, env_params)
        seen = present[idx] & jnp.isfinite(reading[idx])  # a dropout: hold the loop for the period
        y = jnp.where(seen, reading[idx], setpoint)
        holding = env.is_holding(env_state)
        active = seen & ~holding
        e = setpoint - y
        d = jnp.where(active & memory["have_last"], -(y - memory["last"]) / dt, 0.0)
        base = params["feedforward"] + params["kd"] * d
        u_try = base + params["kp"] * e + params["ki"] * memory["integral"]
        wind_up = ((u_try >= p_max) & (e > 0)) | ((u_try <= 0.0) & (e < 0))
        integral = jnp.where(active & ~wind_up, memory["integral"] + e * dt, memory["integral"])
        u_loop = base + params["kp"] * e + params["ki"] * integral
        u_idle = params["feedforward"] + params["ki"] * integral
        u = jnp.where(holding, params["hold"], jnp.where(active, u_loop, u_idle))
        u = jnp.clip(u, 0.0, p_max)
        memory = {"integral": integral, "last": jnp.where(active, y, memory["last"]),
                  "have_last": active}
        return env.power_to_action(u, env_params), memory

    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    params = {"kp": f(kp), "ki": f(ki), "kd": f(kd),
              "feedforward": jnp.broadcast_to(f(feedforward_w), (n,)),
              "hold": jnp.broadcast_to(f(hold_w), (n,))}
    return Controller(name, act, params, init=init)


#: Default gain grid of :func:`tune_pid` (W/K, W/(K s), W s/K).  The process gain of a zone is about
#: 2.5e-4 K/W at the pyrometer after it (0.2 MW more in one zone: about 50 K), so kp spans loop gains
#: of 0.25 to 4; ki and kd span integral and derivative actions from none to strong.
PID_GRID = {"kp": (0.0, 1e3, 2e3, 4e3, 8e3, 16e3), "ki": (0.0, 25.0, 50.0, 100.0, 200.0, 400.0),
            "kd": (0.0, 1e4, 4e4, 1e5)}


def tune_pid(env, env_params, keys, feedforward_w, hold_w=0.0, grid: dict | None = None, scorer=None):
    """Grid search of (kp, ki, kd) on the episodes of ``keys``; returns ``(gains dict, cost, n)``."""
    grid = grid or PID_GRID
    points = np.array(list(itertools.product(grid["kp"], grid["ki"], grid["kd"])), np.float64)
    base = pid(env, env_params, 0.0, 0.0, 0.0, feedforward_w, hold_w)
    n = len(points)
    stacked = {"kp": jnp.asarray(points[:, 0], jnp.float32), "ki": jnp.asarray(points[:, 1], jnp.float32),
               "kd": jnp.asarray(points[:, 2], jnp.float32),
               "feedforward": jnp.broadcast_to(base.params["feedforward"], (n,) + base.params["feedforward"].shape),
               "hold": jnp.broadcast_to(base.params["hold"], (n,) + base.params["hold"].shape)}
    costs = _grid_search(env, env_params, base, stacked, keys, scorer=scorer)
    i = int(np.argmin(costs))
    return {"kp": float(points[i, 0]), "ki": float(points[i, 1]), "kd": float(points[i, 2])}, float(costs[i]), n


# ---------------------------------------------------------------------------------------- schedule
def schedule(actions, name: str = "optimum") -> Controller:
    """Open-loop actions per episode: ``actions`` (episodes, steps, n_controlled) in [-1, 1]."""

    def act(params, memory, obs, env_state, key):
        return params[env_state.step], memory

    return Controller(name, act, jnp.asarray(actions, jnp.float32), per_episode=True)


# --------------------------------------------------------------------------------------------- MPC
def mpc(env, env_params, cfg: MpcConfig = MpcConfig(), estimated: bool | None = None,
        name: str | None = None, initial_plan=None) -> Controller:
    """Receding-horizon control (:class:`jaxforge.control.Planner`): each period the next ``cfg.horizon``
    periods optimised on the twin from the bar as it is now, the first applied, the rest (shifted) the next
    period's warm start (the controller's memory).  ``estimated``: start from the estimator's mean instead of
    the twin's state (default: when the env's observation is "estimated"); ``initial_plan`` (horizon, n)
    actions: the first period's warm start (default: the recipe), the controller's params.  On a production env
    (:class:`jaxforge.control.ShiftPlanner`) every bar in the heater: from the bar tracker's bound where the env
    tracks the bars (what the line measures; ``estimated`` default True there), else from the twin's state."""
    production = env.config.mode == "production"
    planner = (ShiftPlanner if production else Planner)(env, env_params, cfg)
    if production:  # what the line measures: the bar tracker's bound, where the env tracks the bars
        tracks = getattr(env, "unwrapped", env).tracking
        estimated = tracks if estimated is None else estimated
        if estimated and not tracks:
            raise ValueError("mpc estimated=True on a production env needs the bar tracker (observation or "
                             "safety_state 'tracked')")
    else:
        estimated = env.config.observation == "estimated" if estimated is None else estimated
        if estimated and env.config.observation != "estimated":
            raise ValueError("mpc estimated=True needs an env with observation 'estimated' (the estimator in the loop)")

    def init(params, env_state):
        return {"plan": params}

    def act(params, memory, obs, env_state, key):
        if production:
            start = planner.line_from_tracker(env_state) if estimated else planner.line_from_env(env_state)
        else:
            start = planner.bar_from_env(env_state, estimated)
        action, plan, _ = planner.act(start, memory["plan"])
        return action, {"plan": plan}

    plan = planner.initial_plan() if initial_plan is None else jnp.asarray(initial_plan, jnp.float32)
    if plan.shape != (cfg.horizon, env.num_actions):
        raise ValueError(f"mpc initial_plan must be ({cfg.horizon}, {env.num_actions}), got {plan.shape}")
    return Controller(name or ("mpc_robust" if cfg.members > 1 else "mpc"), act, plan, init=init)
