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
    above_curie_weight,
    per_segment,
    segment_coil_overlap,
    radiative_loss,
)

__all__ = [
    "KELVIN",
    "above_curie_weight",
    "STEFAN_BOLTZMANN",
    "advance_across_curie",
    "coil_knots",
    "convective_loss",
    "cumulative_along_line",
    "above_curie_weight",
    "enthalpy",
    "enthalpy_numpy",
    "per_segment",
    "segment_coil_overlap",
    "radiative_loss",
    "specific_heat_en1993",
    "temperature",
    "temperature_numpy",
]
