"""Physics layer: material properties and heat terms as pure functions of arrays (no line, no time), and
the scheduling hint :func:`materialise`."""

from jaxforge.physics.material import (
    KELVIN,
    STEFAN_BOLTZMANN,
    enthalpy,
    enthalpy_numpy,
    specific_heat_en1993,
    temperature,
    temperature_numpy,
)
from jaxforge.physics.barrier import materialise
from jaxforge.physics.heat import (
    above_curie_weight,
    advance_across_curie,
    coil_amounts_per_segment,
    convective_loss,
    radiative_loss,
)

__all__ = [
    "KELVIN",
    "STEFAN_BOLTZMANN",
    "above_curie_weight",
    "advance_across_curie",
    "coil_amounts_per_segment",
    "convective_loss",
    "enthalpy",
    "enthalpy_numpy",
    "materialise",
    "radiative_loss",
    "specific_heat_en1993",
    "temperature",
    "temperature_numpy",
]
