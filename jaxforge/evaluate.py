"""Evaluation of controllers on whole episodes, vmapped in one call.

``run_episodes(env, env_params, controller, key, n)`` runs ``n`` episodes side by side (one per
environment, stopping each at its first end) and returns every piece's exit temperature and the
episode figures; ``metrics`` turns them into the numbers a process engineer asks for.

A controller is ``controller(obs, key) -> action`` in the env's action range (a trained policy, a
recipe, a PI loop).  Application layer: may use env and agents, never the other way round.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.twin.spec import SPEC


def run_episodes(env, env_params, controller, key, n_episodes: int):
    """First episode of ``n_episodes`` environments; returns a dict of numpy arrays."""
    k_reset, k_run = jax.random.split(key)
    n_steps = int(env_params.max_steps)

    def one(k_reset_i, k_run_i):
        obs, state = env.reset(k_reset_i, env_params)

        def body(carry, k):
            obs, state, done_before, record = carry
            k_act, k_env = jax.random.split(k)
            action = controller(obs, k_act)
            obs, state, reward, term, trunc, info = env.step(k_env, state, action, env_params)
            first = (term | trunc) & ~done_before
            new = dict(exit_temperature=info["exit_temperature"], episode_return=info["episode_return"],
                       peak_temperature=info["peak_temperature"], truncated=trunc,
                       kwh_per_tonne=info["energy_kwh_per_tonne"], length=info["episode_length"])
            record = dict(record, **{k: jnp.where(first, v, record[k]) for k, v in new.items()})
            live = ~done_before
            record["shield_steps"] = record["shield_steps"] + live * jnp.sum(info["shield_active"])
            record["power_faults"] = record["power_faults"] + live * jnp.sum(info["power_fault"])
            return (obs, state, done_before | term | trunc, record), None

        n_seg = env.config.line.n_segments
        record = dict(exit_temperature=jnp.full(n_seg, jnp.nan), episode_return=jnp.asarray(0.0),
                      peak_temperature=jnp.asarray(0.0), truncated=jnp.asarray(False),
                      kwh_per_tonne=jnp.asarray(0.0), length=jnp.asarray(0, jnp.int32),
                      shield_steps=jnp.asarray(0, jnp.int32), power_faults=jnp.asarray(0, jnp.int32))
        carry = (obs, state, jnp.asarray(False), record)
        (_, _, done, record), _ = jax.lax.scan(body, carry, jax.random.split(k_run_i, n_steps))
        record["finished"] = done
        return record

    out = jax.jit(jax.vmap(one))(jax.random.split(k_reset, n_episodes), jax.random.split(k_run, n_episodes))
    return jax.tree.map(np.asarray, out)


def metrics(record: dict) -> dict:
    """Process figures from :func:`run_episodes` output (temperatures in C)."""
    exit_t = np.asarray(record["exit_temperature"], np.float64)
    pieces = exit_t[np.isfinite(exit_t)]
    err = np.abs(pieces - SPEC.target)
    frac = SPEC.fractions(pieces)
    n_missing = int(np.sum(~np.isfinite(exit_t)))
    return {
        "episodes": int(exit_t.shape[0]),
        "pieces": int(pieces.size),
        "pieces_not_sheared": n_missing,
        "fraction_desired": frac["desired"],
        "fraction_required": frac["required"],
        "pieces_scrapped": int(np.sum((pieces < SPEC.required_low) | (pieces > SPEC.required_high))),
        "episodes_overheated": int(np.sum(record["peak_temperature"] > SPEC.max_temperature)),
        "max_peak_temperature": float(np.max(record["peak_temperature"])),
        "mean_abs_error": float(err.mean()) if err.size else float("nan"),
        "worst_abs_error": float(err.max()) if err.size else float("nan"),
        "kwh_per_tonne": float(np.mean(record["kwh_per_tonne"])),
        "mean_return": float(np.mean(record["episode_return"])),
        "episodes_truncated": int(np.sum(record["truncated"])),
        "shield_steps": int(np.sum(record["shield_steps"])),
    }


def recipe_controller(env, env_params, power_w=0.2e6):
    """Constant zone 3-5 powers (W) expressed as actions."""
    p_max = np.asarray(env_params.line.zone_max_power[2:])
    action = jnp.asarray(2.0 * np.broadcast_to(power_w, (3,)) / p_max - 1.0, jnp.float32)
    return lambda obs, key: action
