"""Physics layer: material properties and heat terms as pure functions of arrays (no line, no time)."""

from jaxforge.physics.material import (
    KELVIN,
    STEFAN_BOLTZMANN,
    enthalpy,
    enthalpy_numpy,
    specific_heat_en1993,
    temperature,
    temperature_numpy,
)
from jaxforge.physics.heat import (
    above_curie_weight,
    advance_across_curie,
    coil_knots,
    convective_loss,
    cumulative_along_line,
    per_segment,
    radiative_loss,
    segment_coil_overlap,
)

__all__ = [
    "KELVIN",
    "STEFAN_BOLTZMANN",
    "above_curie_weight",
    "advance_across_curie",
    "coil_knots",
    "convective_loss",
    "cumulative_along_line",
    "enthalpy",
    "enthalpy_numpy",
    "per_segment",
    "radiative_loss",
    "segment_coil_overlap",
    "specific_heat_en1993",
    "temperature",
    "temperature_numpy",
]
