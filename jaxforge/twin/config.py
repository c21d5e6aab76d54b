"""Static configuration and physical parameters of the heating line.

Two kinds of setting, kept apart on purpose:

* :class:`LineConfig` (static, hashable): everything that changes the shapes of the compiled graph:
  segment count, number of bars, zones and coils, sub-steps, warm-hold turns.  Changing it recompiles.
* :class:`LineParams` (a pytree of arrays): every physical value.  It can be vmapped over (domain
  randomisation, grid search, calibration) and changing it never recompiles.

All values are SI (m, s, W, kg) with temperatures in C, as in the paper.  The defaults are the
calibrated line documented in ``docs/physics.md``; every number there has its reason.
"""

from __future__ import annotations

import dataclasses
import math
import jax.numpy as jnp
import numpy as np
from flax import struct

MW = 1.0e6

#: The paper's warm-hold pattern (paper 4.1): strokes of 64, 60, 60, 64, 64, 60, 60, 64 s in a 540 s hold.
#: The strokes add up to 496 s; the paper does not say what fills the other 44 s, so the bar rests
#: there (after the 8th stroke it is back where the hold began).  See docs/physics.md.
PAPER_HOLD_TURNS = (64.0, 60.0, 60.0, 64.0, 64.0, 60.0, 60.0, 64.0)
PAPER_HOLD_DURATION = 540.0
#: Most rings per segment: the unrolled tridiagonal solve grows with the count, and 64 rings of 1 mm are
#: far finer than any penetration depth the model resolves.
MAX_RADIAL = 64


@dataclasses.dataclass(frozen=True)
class LineConfig:
    """Static configuration of the twin: counts, shapes and how its step is compiled."""

    n_segments: int = 40
    """Segments per bar (equal length, uniform temperature each)."""
    n_bars: int = 1
    """Bars on the line.  1 is the paper's episode; more gives continuous production, bars end to end."""
    n_zones: int = 5
    """Induction zones."""
    coils_per_zone: int = 4
    """Coils in each zone."""
    n_substeps: int = 2
    """Sub-steps per control period.  Must keep every segment moving at most its own length per sub-step."""
    n_hold_turns: int = len(PAPER_HOLD_TURNS)
    """Turns (back or forth strokes) in a warm-hold pattern."""
    materialise_enthalpy: bool = True
    """Compile hint, no change of any value: have XLA compute each sub-step's new enthalpy once and keep it
    in memory (``jaxforge.physics.materialise``) instead of repeating the heat balance in every fusion
    that reads it.  Worth it for env steps and training on the CPU; the warm-hold search, whose graph needs
    no energy account, turns it off (the measurements: bench/NOTES.md)."""
    axial_conduction: bool = False
    """Heat conduction along the bar between neighbouring segments (``LineParams.axial_conductivity``).  The
    paper's model has none; a test plant that is not the controller's twin turns it on (``line_config``
    does when the line file gives a conductivity > 0)."""
    hold_repeat: bool = False
    """The warm-hold stroke pattern starts again every ``LineParams.hold_cycle`` s for as long as the hold lasts
    (continuous production: a stop of any length).  Off: the strokes run once and the bar rests (the paper)."""
    n_radial: int = 1
    """Rings per segment (radial finite volume: core on the axis to the surface, docs/physics.md "Surface and
    core").  1 is the paper's lumped segment, one temperature each; more gives each segment a surface, a core
    and conduction between them (``line_config`` takes it from the line file's ``radial_rings``)."""

    def __post_init__(self):
        for name in ("n_segments", "n_bars", "n_zones", "coils_per_zone", "n_substeps", "n_hold_turns", "n_radial"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LineConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("materialise_enthalpy", "axial_conduction", "hold_repeat"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"LineConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if self.n_radial > MAX_RADIAL:
            raise ValueError(f"LineConfig.n_radial must be in [1, {MAX_RADIAL}], got {self.n_radial}")
        if self.n_radial > 1 and self.axial_conduction:
            raise ValueError("LineConfig.axial_conduction is only supported with LineConfig.n_radial = 1 (the radial "
                             f"model has no conduction along the bar), got n_radial = {self.n_radial}")

    @property
    def n_coils(self) -> int:
        return self.n_zones * self.coils_per_zone

    @property
    def coil_zone(self) -> np.ndarray:
        """Zone index (0-based) of every coil."""
        return np.repeat(np.arange(self.n_zones), self.coils_per_zone)


@struct.dataclass
class LineParams:
    """Physical parameters of bar, line and movement: a pytree of float arrays (vmappable)."""

    # --- bar ---------------------------------------------------------------------------------------
    bar_length: jnp.ndarray  # m
    diameter: jnp.ndarray  # m
    density: jnp.ndarray  # kg/m^3
    cp_scale: jnp.ndarray  # multiplies the EN 1993-1-2 specific-heat curve (1 = standard carbon steel)
    emissivity: jnp.ndarray  # open-air emissivity of the oxidised surface
    # --- line --------------------------------------------------------------------------------------
    line_length: jnp.ndarray  # m, from the entry (x = 0) to the shear
    coil_start: jnp.ndarray  # (n_coils,) m
    coil_end: jnp.ndarray  # (n_coils,) m
    pyrometer_position: jnp.ndarray  # (n_pyrometers,) m, where each pyrometer looks at the bar
    liner_emissivity: jnp.ndarray  # effective emissivity of the bar inside a refractory-lined coil
    ambient_temperature: jnp.ndarray  # C
    convection_coefficient: jnp.ndarray  # W/m^2/K^n (1.86)
    convection_exponent: jnp.ndarray  # n (1.33)
    efficiency_below_curie: jnp.ndarray  # k below the Curie point
    efficiency_above_curie: jnp.ndarray  # (n_zones,) k of each zone above the Curie point
    curie_temperature: jnp.ndarray  # C
    curie_width: jnp.ndarray  # C; 0 = sharp switch (integrated exactly), > 0 = logistic transition
    axial_conductivity: jnp.ndarray  # W/m/K along the bar (used only with LineConfig.axial_conduction)
    frequency: jnp.ndarray  # (n_zones,) Hz, each zone's converter frequency (used only with LineConfig.n_radial > 1)
    relative_permeability: jnp.ndarray  # cold relative permeability of the bar under the coils (n_radial > 1 only)
    zone_max_power: jnp.ndarray  # (n_zones,) W; requested powers are clipped to [0, this]
    # --- movement and time -------------------------------------------------------------------------
    line_speed: jnp.ndarray  # m/s, forward roller speed in normal production
    hold_speed: jnp.ndarray  # m/s, speed of the back-and-forth strokes in warm holding
    hold_turns: jnp.ndarray  # (n_hold_turns,) s, duration of each stroke; the first goes backwards
    hold_start: jnp.ndarray  # s, time at which warm holding starts by itself (inf: never)
    hold_duration: jnp.ndarray  # s, length of the warm hold (>= the strokes; the bar rests after them)
    hold_cycle: jnp.ndarray  # s, period of the stroke pattern when it repeats (LineConfig.hold_repeat): the line
    #                          file's warm_hold.duration_s
    bar_gap: jnp.ndarray  # m, gap between consecutive bars in continuous production
    control_period: jnp.ndarray  # s, duration of one `step`

    # Derived quantities (pure functions of the fields, usable under vmap).
    @property
    def cross_section(self):
        return math.pi * self.diameter**2 / 4.0

    @property
    def mass_per_metre(self):
        return self.density * self.cross_section

    @property
    def bar_mass(self):
        return self.mass_per_metre * self.bar_length



def substeps_for(speed: float, n_segments: int, bar_length: float = 4.0, control_period: float = 5.0,
                 line_speed: float = 0.04) -> int:
    """Sub-steps per control period so that no segment moves more than its length in one sub-step."""
    dx = bar_length / n_segments
    return max(2, int(math.ceil(max(speed, line_speed) * control_period / dx - 1e-9)))


def generic_layout(config: LineConfig) -> dict:
    """Evenly spaced coils for a zone and coil count that has no line file (tests of other shapes):
    ``LineParams`` fields that depend on the layout."""
    pitch = 27.0 / config.n_coils
    start = 1.0 + pitch * np.arange(config.n_coils)
    end = start + 0.85 * pitch
    start32, end32 = start.astype(np.float32), end.astype(np.float32)
    next_start = np.concatenate([start32[1:], np.asarray([DEFAULT_LINE_LENGTH], np.float32)])
    return dict(coil_start=start, coil_end=end, pyrometer_position=np.float32(0.5) * (end32 + next_start),
                zone_max_power=(0.4 * MW,) * config.n_zones, efficiency_above_curie=(0.28,) * config.n_zones,
                frequency=(DEFAULT_FREQUENCY,) * config.n_zones)


DEFAULT_LINE_LENGTH = 30.0
#: Converter frequency of a zone whose line file gives none, Hz (docs/line-file.md).
DEFAULT_FREQUENCY = 1000.0


def line_params(line, config: LineConfig, **overrides) -> LineParams:
    """The physical parameters of a line description (:class:`~jaxforge.twin.description.LineDescription`)
    for a static ``config``, with any field overridden by keyword.  Validated (:func:`validate_params`)
    on plain numpy values first: a bad configuration fails before JAX compiles anything."""
    if (config.n_zones, config.coils_per_zone) != (line.n_zones, line.coils_per_zone):
        raise ValueError(f"LineConfig has {config.n_zones} zones x {config.coils_per_zone} coils, the line "
                         f"{line.source} {line.n_zones} x {line.coils_per_zone}: build the config with "
                         f"line_config(line)")
    values = line.param_values()
    if config.n_hold_turns != len(values["hold_turns"]) and "hold_turns" not in overrides:
        values["hold_turns"] = (float(values["hold_duration"]) / config.n_hold_turns,) * config.n_hold_turns
    return _params(values, config, overrides)


def line_config(line, **static) -> LineConfig:
    """The static configuration of a line description's twin (zones and coils from the line; segments,
    bars, sub-steps and the like from ``static``)."""
    static.setdefault("n_hold_turns", len(line.hold_turns))
    static.setdefault("axial_conduction", line.axial_conductivity > 0)
    static.setdefault("n_radial", line.radial_rings)
    return LineConfig(n_zones=line.n_zones, coils_per_zone=line.coils_per_zone, **static)


def default_params(config: LineConfig = LineConfig(), **overrides) -> LineParams:
    """The calibrated default line (``jaxforge/data/lines/default.toml``, docs/physics.md), with any field
    overridden by keyword.  A config with another zone or coil count gets an evenly spaced generic layout.

    The result is validated (see :func:`validate_params`).
    """
    from jaxforge.twin.description import default_line

    line = default_line()
    if (config.n_zones, config.coils_per_zone) == (line.n_zones, line.coils_per_zone):
        return line_params(line, config, **overrides)
    values = line.param_values()
    values.update(generic_layout(config))
    if config.n_hold_turns != len(values["hold_turns"]):
        values["hold_turns"] = (float(values["hold_duration"]) / config.n_hold_turns,) * config.n_hold_turns
    return _params(values, config, overrides)


def _params(values: dict, config: LineConfig, overrides: dict) -> LineParams:
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"unknown LineParams field(s): {sorted(unknown)}; known: {sorted(values)}")
    values = dict(values, **overrides)
    validate_params(LineParams(**{k: np.asarray(v, dtype=np.float64) for k, v in values.items()}), config)
    return LineParams(**{k: jnp.asarray(v, dtype=jnp.result_type(float)) for k, v in values.items()})


def _values(params: LineParams, name: str) -> np.ndarray:
    return np.asarray(getattr(params, name), dtype=np.float64)


def validate_params(params: LineParams, config: LineConfig) -> None:
    """Raise ``ValueError`` naming the field and its allowed range if ``params`` is not a valid line.

    Works on concrete values (call it before jit); a batch of parameters (leading vmap axes) is
    checked element by element.  Never call it on tracers.
    """

    def fail(name, allowed, value):
        raise ValueError(f"LineParams.{name} must be {allowed}, got {value}")

    def check(name, predicate, allowed):
        v = _values(params, name)
        if not np.all(np.isfinite(v)):
            fail(name, f"finite and {allowed}", v)
        if not np.all(predicate(v)):
            fail(name, allowed, v)

    positive = lambda v: v > 0  # noqa: E731
    for name in ("bar_length", "diameter", "density", "cp_scale", "line_length", "control_period", "line_speed"):
        check(name, positive, "> 0")
    for name in ("hold_speed", "bar_gap", "convection_coefficient", "curie_width", "axial_conductivity"):
        check(name, lambda v: v >= 0, ">= 0")
    check("convection_exponent", lambda v: (v >= 1) & (v <= 2), "in [1, 2]")
    if _values(params, "frequency").shape[-1:] != (config.n_zones,):
        raise ValueError(f"LineParams.frequency must have {config.n_zones} entries (one per zone), "
                         f"got shape {_values(params, 'frequency').shape}")
    check("frequency", lambda v: (v >= 1) & (v <= 1e6), "in [1, 1e6] Hz")
    check("relative_permeability", lambda v: (v >= 1) & (v <= 10000), "in [1, 10000]")
    if _values(params, "efficiency_above_curie").shape[-1:] != (config.n_zones,):
        raise ValueError(f"LineParams.efficiency_above_curie must have {config.n_zones} entries (one per zone), "
                         f"got shape {_values(params, 'efficiency_above_curie').shape}")
    for name in ("emissivity", "liner_emissivity", "efficiency_below_curie", "efficiency_above_curie"):
        check(name, lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
    check("ambient_temperature", lambda v: (v >= -50) & (v <= 100), "in [-50, 100] C")
    check("curie_temperature", lambda v: (v >= 500) & (v <= 1000), "in [500, 1000] C")
    check("hold_turns", lambda v: v >= 0, ">= 0 s each")
    check("hold_duration", lambda v: v >= 0, ">= 0 s")
    if np.any(_values(params, "hold_turns").sum(-1) > _values(params, "hold_duration") * (1 + 1e-6)):
        fail("hold_turns", f"strokes adding up to <= hold_duration ({_values(params, 'hold_duration')} s)",
             _values(params, "hold_turns"))
    cycle = _values(params, "hold_cycle")
    if not np.all(np.isfinite(cycle)) or np.any(cycle <= 0) or \
            np.any(cycle < _values(params, "hold_turns").sum(-1) * (1 - 1e-6)):
        fail("hold_cycle", f"finite, > 0 s and >= the strokes' sum ({_values(params, 'hold_turns').sum(-1)} s)", cycle)
    hold_start = _values(params, "hold_start")
    if np.any(np.isnan(hold_start)) or np.any(hold_start < 0):
        fail("hold_start", ">= 0 s (inf for no warm hold)", hold_start)

    start, end = _values(params, "coil_start"), _values(params, "coil_end")
    if start.shape[-1] != config.n_coils or end.shape[-1] != config.n_coils:
        raise ValueError(
            f"LineParams.coil_start/coil_end must have {config.n_coils} entries "
            f"({config.n_zones} zones x {config.coils_per_zone} coils), got {start.shape[-1]}/{end.shape[-1]}"
        )
    check("coil_start", lambda v: v >= 0, ">= 0 m (coils inside the line)")
    check("coil_end", lambda v: v > start, "> coil_start (positive coil lengths)")
    if np.any(start[..., 1:] < end[..., :-1]):
        fail("coil_start", "sorted along the line with no overlap (coil_start[j+1] >= coil_end[j])", start)
    line_length = _values(params, "line_length")
    pyro = _values(params, "pyrometer_position")
    if pyro.shape[-1] < 1 or not np.all(np.isfinite(pyro)) or np.any(pyro < 0) or np.any(pyro > line_length[..., None]):
        fail("pyrometer_position", f"at least one position in [0, line_length = {line_length}] m", pyro)
    if np.any(end[..., -1] > line_length):
        fail("coil_end", f"<= line_length ({line_length} m): coils past the line end", end)
    bar_length = _values(params, "bar_length")
    if np.any(bar_length >= line_length):
        fail("bar_length", f"< line_length ({line_length} m)", bar_length)
    zone_max = _values(params, "zone_max_power")
    if zone_max.shape[-1] != config.n_zones:
        raise ValueError(f"LineParams.zone_max_power must have {config.n_zones} entries, got {zone_max.shape[-1]}")
    check("zone_max_power", lambda v: v >= 0, ">= 0 W")
    if _values(params, "hold_turns").shape[-1] != config.n_hold_turns:
        raise ValueError(
            f"LineParams.hold_turns must have {config.n_hold_turns} entries (LineConfig.n_hold_turns), "
            f"got {_values(params, 'hold_turns').shape[-1]}"
        )
    # Sub-stepping: a segment never moves more than its own length in one sub-step.
    dx = bar_length / config.n_segments
    speed = np.maximum(_values(params, "line_speed"), _values(params, "hold_speed"))
    travel = speed * _values(params, "control_period") / config.n_substeps
    if np.any(travel > dx * (1 + 1e-6)):
        raise ValueError(
            f"LineParams.control_period must be <= n_substeps * segment_length / speed "
            f"= {np.min(config.n_substeps * dx / speed):.4g} s (a segment would move {np.max(travel):.4g} m "
            f"per sub-step, more than its length {np.min(dx):.4g} m); raise LineConfig.n_substeps or shorten "
            f"the control period"
        )
