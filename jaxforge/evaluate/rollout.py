"""Whole episodes of any controller, vmapped over episodes in one compiled call, and their metrics.

A :class:`Controller` is a pair of pure functions over a parameter pytree and a memory pytree:

* ``init(params, env_state) -> memory`` at the start of an episode;
* ``act(params, memory, obs, env_state, key) -> (action, memory)`` every control period.

The controller sees the env state as well as the observation because classical controllers read the
plant's measurements (pyrometers, the warm-hold flag) directly, as they would on the line; a trained
policy uses the observation only.  ``params`` is shared by all episodes, or, with ``per_episode=True``,
has a leading episode axis (an open-loop schedule optimised for each episode).

Every controller runs on the same episodes: the episode ``i`` of a call is drawn from ``keys[i]``, so
two calls with the same keys start from identical randomised conditions.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.batching import batched_with
from jaxforge.devices import map_batches
from jaxforge.twin.spec import SPEC

@dataclasses.dataclass(frozen=True)
class Controller:
    name: str
    act: Callable
    params: Any = None
    init: Callable = lambda params, env_state: ()  # noqa: E731  (stateless by default)
    per_episode: bool = False
    """``params`` has a leading episode axis"""
    family: Any = None
    """Controllers of one family (equal, hashable keys) have the same ``act`` and ``init`` and differ only in
    ``params`` (the same tree of the same shapes): :func:`run_controllers` runs them in one compiled call."""


def episode_keys(key, n_episodes: int):
    """The keys that define ``n_episodes`` episodes (reset draw, controller noise)."""
    return jax.random.split(key, n_episodes)


def _episode(env, env_params, controller: Controller, trajectory: bool):
    n_steps = int(env_params.max_steps)
    n_seg = env.config.line.n_segments
    estimated = env.config.observation == "estimated"
    radial = env.config.line.n_radial > 1  # the twin has a core: the records judge it too
    # The estimator's errors it records: at the shear, upstream, and the core at the shear where both the
    # twin and the estimator have rings.
    estimate_names = ("exit", "upstream") + (("exit_core",) if estimated and radial and env.estimator.n_rings > 1
                                             else ())

    def one(ctrl_params, key):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, env_params)
        memory = controller.init(ctrl_params, state)

        def body(carry, k):
            obs, state, memory, done_before, record = carry
            action, memory = controller.act(ctrl_params, memory, obs, state, k)
            obs_next, stepped, reward, term, trunc, info = env.step_env(k, state, action, env_params)
            live = ~done_before
            first = (term | trunc) & live
            new = dict(exit_temperature=info["exit_temperature"], episode_return=info["episode_return"],
                       peak_temperature=info["peak_temperature"], truncated=trunc,
                       kwh_per_tonne=info["energy_kwh_per_tonne"], length=info["episode_length"])
            if radial:
                new["exit_core"] = info["exit_core"]
            record = dict(record, **{k_: jnp.where(first, v, record[k_]) for k_, v in new.items()})
            record["shield_steps"] = record["shield_steps"] + live * jnp.sum(info["shield_active"])
            record["power_faults"] = record["power_faults"] + live * jnp.sum(info["power_fault"])
            if "filter_active" in info:  # the safety filter: zone-periods it reduced, and the energy it took off
                record["filter_steps"] = record["filter_steps"] + live * jnp.sum(info["filter_active"])
                record["filter_kwh"] = record["filter_kwh"] + live * jnp.sum(info["filter_power_cut"]) * \
                    state.params.control_period / 3.6e6
            if estimated:  # the estimator's error against the truth (K^2 summed, and counted)
                for name in estimate_names:
                    e = info[f"estimate_error_{name}"]
                    ok = jnp.isfinite(e) & live
                    record[f"estimate_sq_{name}"] += jnp.sum(jnp.where(ok, e, 0.0) ** 2)
                    record[f"estimate_n_{name}"] += jnp.sum(ok)
                record["pyrometers_rejected"] += live * info["pyrometers_rejected"]
            # Freeze everything once the episode is over (the twin would go on with an empty line).
            state = jax.tree.map(lambda a, b: jnp.where(live, a, b), stepped, state)
            out = None
            if trajectory:
                ls = state.line
                out = dict(temperature=env.line.temperature(state.params, ls)[0],
                           position=env.line.segment_centres(state.params, ls.tail)[0],
                           sheared=ls.sheared[0], time=ls.time, mode=ls.mode, zone_power=info["zone_power"],
                           live=live)
            return (obs_next, state, memory, done_before | term | trunc, record), out

        record = dict(exit_temperature=jnp.full(n_seg, jnp.nan), episode_return=jnp.asarray(0.0),
                      peak_temperature=jnp.asarray(0.0), truncated=jnp.asarray(False),
                      kwh_per_tonne=jnp.asarray(0.0), length=jnp.asarray(0, jnp.int32),
                      shield_steps=jnp.asarray(0, jnp.int32), power_faults=jnp.asarray(0, jnp.int32),
                      filter_steps=jnp.asarray(0, jnp.int32), filter_kwh=jnp.asarray(0.0))
        if radial:
            record["exit_core"] = jnp.full(n_seg, jnp.nan)
        if estimated:
            record.update(estimate_sq_exit=jnp.asarray(0.0), estimate_n_exit=jnp.asarray(0, jnp.int32),
                          estimate_sq_upstream=jnp.asarray(0.0), estimate_n_upstream=jnp.asarray(0, jnp.int32),
                          pyrometers_rejected=jnp.asarray(0, jnp.int32))
            if "exit_core" in estimate_names:
                record.update(estimate_sq_exit_core=jnp.asarray(0.0), estimate_n_exit_core=jnp.asarray(0, jnp.int32))
        # Batched from the start under vmap: the scan's body (the env step) is then traced once (jaxforge.batching).
        carry = batched_with((obs, state, memory, jnp.asarray(False), record), key, ctrl_params)
        (_, _, _, done, record), traj = jax.lax.scan(body, carry, jax.random.split(k_run, n_steps))
        record["finished"] = done
        return (record, traj) if trajectory else record

    return one


def run_episodes(env, env_params, controller: Controller, keys, trajectory: bool = False, batch: int | None = None):
    """Run one episode per key (vmapped, one compiled call); returns a dict of numpy arrays.

    ``batch``: episodes vmapped at a time (``lax.map`` over batches, still one compiled call), for a
    controller whose memory per episode is large (the MPC's backward passes).

    With ``trajectory=True`` also returns per-step arrays (segment temperatures and positions, time,
    mode, zone powers) with axes (episode, step, ...), for plots of one or a few episodes.
    """
    return run_per_key(_episode(env, env_params, controller, trajectory), controller, keys, batch)


def run_controllers(env, env_params, controllers: list, keys) -> dict:
    """Every controller on the episodes of ``keys``: ``{name: record}`` as :func:`run_episodes` gives it, in the
    order given.  The controllers of one family (:attr:`Controller.family`) run in one compiled call, their params
    stacked (every seed of a policy, stochastic and deterministic: one program instead of one each)."""
    return run_families(lambda c: _episode(env, env_params, c, False), controllers, keys)


def run_families(build, controllers: list, keys) -> dict:
    """``build(controller)`` gives ``one(ctrl_params, key)``; run it for every controller and key, one compiled
    call per family (members vmapped over their stacked params) and one per controller without a family."""
    groups: dict = {}
    for c in controllers:
        groups.setdefault(("single", id(c)) if c.family is None or c.per_episode else ("family", c.family),
                          []).append(c)
    out = {}
    for members in groups.values():
        if len(members) == 1:
            out[members[0].name] = run_per_key(build(members[0]), members[0], keys)
            continue
        for m in members[1:]:
            if _layout(m.params) != _layout(members[0].params):
                raise ValueError(f"controller {m.name!r}: its params differ in structure or shape from those of "
                                 f"{members[0].name!r} of the same family {members[0].family!r}")
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *[m.params for m in members])
        one = build(members[0])
        rec = jax.tree.map(np.asarray, jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))(stacked, keys))
        for i, m in enumerate(members):
            out[m.name] = jax.tree.map(lambda x: x[i], rec)
    return {c.name: out[c.name] for c in controllers}


def _layout(params):
    """What must match to stack params: the tree, and each leaf's shape and dtype."""
    return jax.tree.structure(params), [(jnp.shape(x), jnp.result_type(x)) for x in jax.tree.leaves(params)]


def run_per_key(one, controller: Controller, keys, batch: int | None = None):
    """``one(ctrl_params, key)`` for every key in one compiled call (vmapped; over batches of ``batch`` keys where
    given, :func:`jaxforge.devices.map_batches`), the controller's params shared or, with ``per_episode``, one per
    key; numpy out."""
    in_axes = (0 if controller.per_episode else None, 0)
    if batch is None or batch >= keys.shape[0]:
        out = jax.jit(jax.vmap(one, in_axes=in_axes))(controller.params, keys)
    else:
        per = controller.per_episode
        f = lambda p, k: map_batches(lambda x: one(x[0] if per else p, x[1]), (p if per else None, k),  # noqa: E731
                                     batch)
        out = jax.jit(f)(controller.params, keys)
    return jax.tree.map(np.asarray, out)


def format_table(rows: dict, title: str, columns) -> str:
    """A text table, a row per controller: ``columns`` are ``(key, header, scale, format)``; an integer format
    (``d``) shows the value rounded down."""
    width = max([20] + [len(n) + 1 for n in rows])  # the names as long as they come, columns aligned
    head = f"{'controller':{width}s}" + "".join(f"{h:>12s}" for _, h, _, _ in columns)
    lines = [title, head, "-" * len(head)]
    for name, m in rows.items():
        cells = []
        for key, _, scale, fmt in columns:
            v = m[key] * scale
            cells.append(f"{fmt.format(int(v) if 'd' in fmt else v):>12s}")
        lines.append(f"{name:{width}s}" + "".join(cells))
    return "\n".join(lines)


def run_episodes_jax(env, env_params, controller: Controller):
    """The unjitted vmapped episode function ``f(ctrl_params, keys) -> record`` (to vmap over a grid)."""
    one = _episode(env, env_params, controller, False)
    return jax.vmap(one, in_axes=(0 if controller.per_episode else None, 0))


def cost(record, spec=SPEC) -> jnp.ndarray:
    """One number to minimise when tuning a controller on training episodes (jnp, vmappable).

    ``(1 - desired) + 2 (1 - required) + 10 overheated + mean |T_exit - 1070| / 100``: the fraction of
    pieces in the desired window first, scrap (outside the required window) counted twice, an overheated
    episode ten times, and the mean error only to break ties.  ``spec``: the line's windows (``env.spec``).
    """
    t = record["exit_temperature"]
    ok = jnp.isfinite(t)
    t0 = jnp.where(ok, t, 0.0)
    n = jnp.maximum(jnp.sum(ok), 1)
    good = ok
    if "exit_core" in record:  # a radial twin: only pieces heated through count as in a window
        good = ok & (jnp.abs(t0 - jnp.where(ok, record["exit_core"], 0.0)) <= spec.core_to_surface)
    desired = jnp.sum(good & (t0 >= spec.desired_low) & (t0 <= spec.desired_high)) / n
    required = jnp.sum(good & (t0 >= spec.required_low) & (t0 <= spec.required_high)) / n
    overheated = jnp.mean(record["peak_temperature"] > spec.max_temperature)
    err = jnp.sum(jnp.where(ok, jnp.abs(t0 - spec.target), 0.0)) / n
    return (1.0 - desired) + 2.0 * (1.0 - required) + 10.0 * overheated + err / 100.0


def metrics(record: dict, spec=SPEC) -> dict:
    """Process figures from :func:`run_episodes` output (temperatures in C) against the windows ``spec``."""
    exit_t = np.asarray(record["exit_temperature"], np.float64)
    pieces = exit_t[np.isfinite(exit_t)]
    err = np.abs(pieces - spec.target)
    frac = spec.fractions(pieces)
    n_missing = int(np.sum(~np.isfinite(exit_t)))
    radial = {}
    if "exit_core" in record:  # a radial twin: the windows count only pieces heated through
        core = np.asarray(record["exit_core"], np.float64)[np.isfinite(exit_t)]
        through = np.abs(pieces - core) <= spec.core_to_surface
        if pieces.size:
            frac = {"desired": float(np.mean(through & (pieces >= spec.desired_low) & (pieces <= spec.desired_high))),
                    "required": float(np.mean(through & (pieces >= spec.required_low)
                                              & (pieces <= spec.required_high)))}
        radial = {"fraction_through_heated": float(np.mean(through)) if pieces.size else float("nan"),
                  "max_core_to_surface": float(np.max(np.abs(pieces - core))) if pieces.size else float("nan")}
    return {
        "episodes": int(exit_t.shape[0]),
        "pieces": int(pieces.size),
        "pieces_not_sheared": n_missing,
        "fraction_desired": frac["desired"],
        "fraction_required": frac["required"],
        **radial,
        "pieces_scrapped": int(np.sum((pieces < spec.required_low) | (pieces > spec.required_high))),
        "episodes_overheated": int(np.sum(np.asarray(record["peak_temperature"]) > spec.max_temperature)),
        "max_peak_temperature": float(np.max(record["peak_temperature"])),
        "mean_abs_error": float(err.mean()) if err.size else float("nan"),
        "worst_abs_error": float(err.max()) if err.size else float("nan"),
        "kwh_per_tonne": float(np.mean(record["kwh_per_tonne"])),
        "mean_return": float(np.mean(record["episode_return"])),
        "episodes_truncated": int(np.sum(record["truncated"])),
        "shield_steps": int(np.sum(record["shield_steps"])),
        **filter_metrics(record),
        **estimate_metrics(record),
    }


def filter_metrics(record: dict) -> dict:
    """How often and by how much the safety filter intervened: the episodes it touched, the zone-periods it
    reduced (in all, and per episode) and the energy it took off the requests (kWh per episode)."""
    if "filter_steps" not in record:
        return {}
    steps = np.asarray(record["filter_steps"])
    return {"filter_episodes": int(np.sum(steps > 0)), "filter_steps": int(np.sum(steps)),
            "filter_steps_per_episode": float(np.mean(steps)),
            "filter_kwh_per_episode": float(np.mean(record["filter_kwh"]))}


def estimate_metrics(record: dict) -> dict:
    """RMS error of the estimated temperatures (K) at the shear (per piece) and at the end of the fixed
    zones (per period), of the core at the shear with rings (``estimate_rms_exit_core``), and the pyrometer
    readings the estimator rejected; empty without an estimator."""
    if "estimate_sq_exit" not in record:
        return {}
    out = {}
    for name in ("exit", "upstream", "exit_core"):
        if f"estimate_sq_{name}" not in record:
            continue
        n = int(np.sum(record[f"estimate_n_{name}"]))
        out[f"estimate_rms_{name}"] = float(np.sqrt(np.sum(record[f"estimate_sq_{name}"]) / max(n, 1)))
        out[f"estimate_samples_{name}"] = n
    out["pyrometers_rejected"] = int(np.sum(record["pyrometers_rejected"]))
    return out
