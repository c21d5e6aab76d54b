"""Tracing: the jitted twin step is traced and compiled once, whatever the physical parameters' values."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.twin import MW, HeatingLine, LineConfig

#: Parameter sets of the same structure (every leaf a float32 array of a fixed shape), different values.
VARIANTS = (
    {},
    {"diameter": 0.12, "emissivity": 0.7},
    {"curie_width": 15.0, "cp_scale": 1.05, "convection_coefficient": 2.5},
    {"line_speed": 0.05, "ambient_temperature": 30.0, "efficiency_below_curie": 0.85},
)


def test_the_jitted_twin_step_traces_once_across_parameter_values(count_compiles):
    line = HeatingLine(LineConfig(n_segments=8))
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(params, state, zone_powers):
        return line.step(params, state, zone_powers)

    powers = jnp.asarray([2.0, 4.2, 0.2, 0.2, 0.2], jnp.float32) * MW
    # Bars half-way through the coils and hot, so every parameter above acts on the step.
    inputs = []
    for overrides in VARIANTS:
        params = line.default_params(**overrides)
        inputs.append((params, line.initial_state(params, temperature_c=600.0, head_position=12.0)))
    chex.assert_trees_all_equal_shapes_and_dtypes(*(p for p, _ in inputs))

    with count_compiles() as first:
        outs = [step(*inputs[0], powers)]
    with count_compiles() as rest:
        outs += [step(params, state, powers) for params, state in inputs[1:]]
    assert first.compiled == ["jit(step)"] and rest.traced == [] and rest.compiled == []

    # The values did reach the computation (none was baked in as a constant): four different steps.
    h = [np.asarray(state.enthalpy) for state, _ in outs]
    for i in range(len(h)):
        for j in range(i):
            assert not np.allclose(h[i], h[j]), (VARIANTS[i], VARIANTS[j])
    chex.assert_trees_all_equal_shapes_and_dtypes(*(state for state, _ in outs))

    # The trace counter has teeth: a new argument dtype retraces, and the second trace fails.
    with pytest.raises(AssertionError, match="traced > 1 times"):
        step(*inputs[0], powers.astype(jnp.bfloat16))
