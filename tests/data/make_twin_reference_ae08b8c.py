"""Writes tests/data/twin_reference_ae08b8c.npz: rollouts of the lumped (1-D) twin as it was at commit ae08b8c,
before the radial model, which tests/test_radial.py checks ``n_radial = 1`` against bit for bit.

Run from a checkout of that commit: ``PYTHONPATH=. python tests/data/make_twin_reference_ae08b8c.py OUT.npz``.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.twin import MW, HeatingLine, LineConfig, line_config, line_params, load_line


def cases():
    """(name, line, params, schedule, initial temperature): the default line with a warm hold and two bars, a
    logistic Curie transition, and the four-zone test line."""
    rng = np.random.default_rng(7)
    recipe = np.array([2.0, 4.2, 0.2, 0.2, 0.2]) * MW
    line = HeatingLine(LineConfig(n_segments=8, n_bars=2))
    p = line.default_params(hold_start=200.0)
    n = line.steps_to_clear(p) + int(p.hold_duration / p.control_period)
    yield "default_hold_two_bars", line, p, np.tile(recipe, (n, 1)) * rng.uniform(0.3, 1.1, (n, 5)), 35.0
    line = HeatingLine(LineConfig(n_segments=12, n_substeps=3))
    p = line.default_params(curie_width=15.0)
    n = line.steps_to_clear(p)
    yield "default_logistic_curie", line, p, np.tile(recipe, (n, 1)) * rng.uniform(0.5, 1.0, (n, 5)), 20.0
    four = load_line("tests/data/lines/four_zones.toml")
    line = HeatingLine(line_config(four, n_segments=6))
    p = line_params(four, line.config)
    n = line.steps_to_clear(p)
    yield "four_zones", line, p, np.tile(four.recipe_power, (n, 1)) * rng.uniform(0.5, 1.0, (n, 4)), 20.0


def main(out):
    arrays = {}
    for name, line, p, schedule, t0 in cases():
        final, history = jax.jit(line.simulate)(p, line.initial_state(p, temperature_c=t0),
                                                jnp.asarray(schedule, jnp.float32))
        arrays[f"{name}/schedule"] = np.asarray(schedule, np.float32)
        arrays[f"{name}/temperature"] = np.asarray(history.temperature)
        for field in ("enthalpy", "exit_temperature", "max_temperature", "peak_temperature", "peak_position"):
            arrays[f"{name}/{field}"] = np.asarray(getattr(final, field))
        for field in ("electrical", "absorbed", "convection", "radiation"):
            arrays[f"{name}/energy_{field}"] = np.asarray(getattr(final.energy, field))
    np.savez_compressed(out, **arrays)


if __name__ == "__main__":
    main(sys.argv[1])
