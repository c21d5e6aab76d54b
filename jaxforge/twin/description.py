"""The line description file: what the plant is, in one TOML file.

A user describes their line (zones and coils, which zones are controlled and what the others run at,
pyrometers, bar, line length and speed, warm hold, temperature windows and limit) in a TOML file;
``load_line(path)`` reads and validates it into a :class:`LineDescription`, and everything that is
layout (controlled zones, action size, pyrometer positions, the recipe, the limits) is derived from it.
The calibrated default ships as ``jaxforge/data/lines/default.toml`` (:data:`DEFAULT_LINE_FILE`) and is
the one source of its numbers.

Units are in the key names (``_m``, ``_s``, ``_c``, ``_mw``); inside the code everything is SI (W).
A bad file raises :class:`LineFileError` naming the file, the key and what is allowed, before anything
compiles; unknown keys are errors.

This module is plain data: it imports nothing from JAX.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from jaxforge.twin.spec import ProcessSpec

MW = 1.0e6
DEFAULT_LINE_FILE = Path(__file__).resolve().parent.parent / "data" / "lines" / "default.toml"
#: A test plant that is not the controller's twin (efficiency, in-coil emissivity, diameter, conduction).
MISMATCHED_LINE_FILE = DEFAULT_LINE_FILE.with_name("mismatched.toml")
#: The warm-hold pattern found by ``python -m jaxforge.search`` on the default line (``--hold-pattern searched``).
SEARCHED_PATTERN_FILE = Path(__file__).resolve().parent.parent / "data" / "warm_hold_pattern.json"
PYROMETER_PLACEMENTS = ("after_each_coil",)


class LineFileError(ValueError):
    """A line description that is not a valid line (the message names the file and the key)."""


@dataclasses.dataclass(frozen=True)
class Zone:
    """One induction zone: its coils, power limit, coupling, and whether the controller drives it."""

    name: str
    coils: int
    coil_length: float  # m, each coil of the zone
    coil_gap: float  # m, between the zone's coils
    gap_after: float  # m, to the next zone
    max_power: float  # W
    efficiency_above_curie: float
    controlled: bool
    production_power: float  # W: fixed zones in production; controlled zones: the recipe
    hold_power: float  # W: fixed zones during a warm hold; controlled zones: the recipe's hold power
    power_drift: bool = False  # the scenario's converter drift applies to this zone
    frequency: float = 1000.0  # Hz, the zone's converter frequency (sets the penetration depth, radial model only)


@dataclasses.dataclass(frozen=True)
class LineDescription:
    """A validated line description (hashable: it can be part of a static configuration)."""

    name: str
    description: str
    zones: tuple  # of Zone
    line_length: float  # m
    exit_gap: float  # m, last coil end to the shear
    line_speed: float  # m/s
    control_period: float  # s
    ambient_temperature: float  # C
    bar_length: float  # m
    diameter: float  # m
    density: float  # kg/m^3
    cp_scale: float
    emissivity: float
    bar_gap: float  # m
    liner_emissivity: float
    convection_coefficient: float
    convection_exponent: float
    efficiency_below_curie: float
    curie_temperature: float  # C
    curie_width: float  # C
    axial_conductivity: float  # W/m/K, conduction along the bar (0: none, the paper's model)
    relative_permeability: float  # cold relative permeability under the coils (radial model only)
    radial_rings: int  # rings per segment of the line's twin (1: the paper's lumped segments)
    pyrometer_positions_m: tuple | None  # None: one after each coil
    hold_speed: float  # m/s
    hold_turns: tuple  # s, each stroke
    hold_duration: float  # s
    spec: ProcessSpec
    source: str = "<built-in>"
    shift_duration: float = 3600.0  # s of line time in a production episode (a shift)
    stop_duration: tuple = (30.0, 1800.0)  # s, range of an unannounced stop's length (log-uniform)
    stop_interval: float = 1200.0  # s, mean production time between stops (exponential: a stop can come any time)

    # ------------------------------------------------------------------------------ derived layout
    @property
    def n_zones(self) -> int:
        return len(self.zones)

    @property
    def coils_per_zone(self) -> int:
        return self.zones[0].coils

    @property
    def n_coils(self) -> int:
        return self.n_zones * self.coils_per_zone

    @property
    def controlled_zones(self) -> tuple:
        """Indices (0-based) of the zones the controller drives, in line order."""
        return tuple(i for i, z in enumerate(self.zones) if z.controlled)

    @property
    def fixed_zones(self) -> tuple:
        """Indices of the zones that run at fixed powers."""
        return tuple(i for i, z in enumerate(self.zones) if not z.controlled)

    @property
    def zone_names(self) -> tuple:
        return tuple(z.name for z in self.zones)

    @property
    def zone_max_power(self) -> np.ndarray:
        return np.asarray([z.max_power for z in self.zones], np.float64)

    @property
    def recipe_power(self) -> np.ndarray:
        """(n_zones,) W: the recipe in production (fixed powers, and the controlled zones' recipe)."""
        return np.asarray([z.production_power for z in self.zones], np.float64)

    @property
    def hold_power(self) -> np.ndarray:
        """(n_zones,) W during a warm hold (the controlled zones' entries are the recipe's hold power)."""
        return np.asarray([z.hold_power for z in self.zones], np.float64)

    @property
    def power_drift(self) -> np.ndarray:
        """(n_fixed,) bool: which fixed zones the scenario's converter drift applies to."""
        return np.asarray([self.zones[i].power_drift for i in self.fixed_zones], bool)

    def coil_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Start and end (m) of every coil: the zones laid out end to end, the last ``exit_gap`` before
        the shear."""
        starts, ends = [], []
        x = 0.0
        for k, z in enumerate(self.zones):
            for c in range(z.coils):
                starts.append(x)
                ends.append(x + z.coil_length)
                x += z.coil_length + (z.coil_gap if c < z.coils - 1 else 0.0)
            if k < self.n_zones - 1:
                x += z.gap_after
        start, end = np.asarray(starts), np.asarray(ends)
        entry = self.line_length - self.exit_gap - end[-1]
        return start + entry, end + entry

    def pyrometer_positions(self) -> np.ndarray:
        """(n_pyrometers,) m, in float32 as the twin holds them."""
        if self.pyrometer_positions_m is not None:
            return np.asarray(self.pyrometer_positions_m, np.float32)
        start, end = (x.astype(np.float32) for x in self.coil_positions())
        next_start = np.concatenate([start[1:], np.asarray([self.line_length], np.float32)])
        return np.float32(0.5) * (end + next_start)

    @property
    def n_pyrometers(self) -> int:
        return len(self.pyrometer_positions_m) if self.pyrometer_positions_m is not None else self.n_coils

    @property
    def layout(self) -> tuple:
        """What a policy and its controller depend on: zones, coils per zone, pyrometers, controlled zones."""
        return (self.n_zones, self.coils_per_zone, self.n_pyrometers, self.controlled_zones)

    def check_layout(self, line: "LineDescription", what: str = "plant") -> None:
        """ValueError unless this line has the layout of ``line`` (a test plant under it, a line to drive)."""
        if self.layout != line.layout:
            raise ValueError(f"{what} {self.source} must have the layout of the line {line.source} (zones, coils, "
                             f"pyrometers, controlled zones): {self.summary()} vs {line.summary()}")

    def zone_regions(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_zones,) start of each zone's first coil and end of its last coil, m."""
        start, end = self.coil_positions()
        cpz = self.coils_per_zone
        return start[::cpz], end[cpz - 1::cpz]

    def pyrometer_zones(self) -> np.ndarray:
        """(n_pyrometers,) the zone (0-based) each pyrometer belongs to: the last zone whose first coil starts
        at or before it (the pyrometers after a zone's coils are the zone's)."""
        start, _ = self.zone_regions()
        pos = self.pyrometer_positions().astype(np.float64)
        return np.clip(np.searchsorted(start, pos, side="right") - 1, 0, self.n_zones - 1)

    def pyrometer_after_zone(self) -> tuple:
        """Index of the first pyrometer at or after the end of each controlled zone's last coil (what a
        zone's loop controller reads)."""
        pos = self.pyrometer_positions().astype(np.float64)
        _, zone_end = self.zone_regions()
        out = []
        for z in self.controlled_zones:
            after = np.flatnonzero(pos >= zone_end[z] - 1e-6)
            if after.size == 0:
                raise LineFileError(f"{self.source}: no pyrometer after {self.zones[z].name!r} (controlled zones "
                                    f"need one at or after their last coil, before the shear): add one to "
                                    f"[pyrometers] positions_m")
            out.append(int(after[0]))
        return tuple(out)

    def param_values(self) -> dict:
        """The twin's physical parameters (``LineParams`` field -> value, SI) of this line."""
        start, end = self.coil_positions()
        return dict(
            bar_length=self.bar_length, diameter=self.diameter, density=self.density, cp_scale=self.cp_scale,
            emissivity=self.emissivity, line_length=self.line_length, coil_start=start, coil_end=end,
            pyrometer_position=self.pyrometer_positions(),
            liner_emissivity=self.liner_emissivity, ambient_temperature=self.ambient_temperature,
            convection_coefficient=self.convection_coefficient, convection_exponent=self.convection_exponent,
            efficiency_below_curie=self.efficiency_below_curie,
            efficiency_above_curie=tuple(z.efficiency_above_curie for z in self.zones),
            curie_temperature=self.curie_temperature, curie_width=self.curie_width,
            axial_conductivity=self.axial_conductivity, frequency=tuple(z.frequency for z in self.zones),
            relative_permeability=self.relative_permeability, zone_max_power=tuple(self.zone_max_power), line_speed=self.line_speed, hold_speed=self.hold_speed,
            hold_turns=self.hold_turns, hold_start=math.inf, hold_duration=self.hold_duration, hold_cycle=self.hold_duration,
            bar_gap=self.bar_gap, control_period=self.control_period,
        )

    def summary(self) -> str:
        ctrl = ", ".join(self.zones[i].name for i in self.controlled_zones)
        return (f"line {self.name!r} ({self.source}): {self.n_zones} zones x {self.coils_per_zone} coils, "
                f"{self.n_pyrometers} pyrometers, controlled: {ctrl}")


# ----------------------------------------------------------------------------------------- reading
# Each table: key -> (kind, allowed-range description, predicate); kinds: float, int, bool, str, floats.
def _positive(v):
    return v > 0


def _nonneg(v):
    return v >= 0


def _unit(v):
    return 0 <= v <= 1


_SCHEMA = {
    "": {"name": ("str", "a string", None), "description": ("str", "a string", None)},
    "line": {
        "length_m": ("float", "> 0", _positive), "exit_gap_m": ("float", ">= 0", _nonneg),
        "speed_m_per_s": ("float", "> 0", _positive), "control_period_s": ("float", "> 0", _positive),
        "ambient_temperature_c": ("float", "in [-50, 100]", lambda v: -50 <= v <= 100),
    },
    "bar": {
        "length_m": ("float", "> 0", _positive), "diameter_m": ("float", "in (0, 1]", lambda v: 0 < v <= 1),
        "density_kg_per_m3": ("float", "in [1000, 20000]", lambda v: 1000 <= v <= 20000),
        "cp_scale": ("float", "in (0, 10]", lambda v: 0 < v <= 10), "emissivity": ("float", "in [0, 1]", _unit),
        "gap_m": ("float", ">= 0", _nonneg),
    },
    "heat_transfer": {
        "liner_emissivity": ("float", "in [0, 1]", _unit), "convection_coefficient": ("float", ">= 0", _nonneg),
        "convection_exponent": ("float", "in [1, 2]", lambda v: 1 <= v <= 2),
        "efficiency_below_curie": ("float", "in [0, 1]", _unit),
        "curie_temperature_c": ("float", "in [500, 1000]", lambda v: 500 <= v <= 1000),
        "curie_width_c": ("float", ">= 0", _nonneg),
        "axial_conductivity_w_per_m_k": ("float", "in [0, 100]", lambda v: 0 <= v <= 100),
        "relative_permeability": ("float", "in [1, 10000]", lambda v: 1 <= v <= 10000),
        "radial_rings": ("int", "an integer in [1, 64]", lambda v: 1 <= v <= 64),
    },
    "zones": {
        "name": ("str", "a string", None), "coils": ("int", "an integer >= 1", lambda v: v >= 1),
        "coil_length_m": ("float", "> 0", _positive), "coil_gap_m": ("float", ">= 0", _nonneg),
        "gap_after_m": ("float", ">= 0", _nonneg), "max_power_mw": ("float", "in (0, 100]", lambda v: 0 < v <= 100),
        "efficiency_above_curie": ("float", "in [0, 1]", _unit), "controlled": ("bool", "true or false", None),
        "production_power_mw": ("float", ">= 0", _nonneg), "hold_power_mw": ("float", ">= 0", _nonneg),
        "power_drift": ("bool", "true or false", None),
        "frequency_hz": ("float", "in [1, 1e6]", lambda v: 1 <= v <= 1e6),
    },
    "pyrometers": {"placement": ("str", f"one of {PYROMETER_PLACEMENTS}", lambda v: v in PYROMETER_PLACEMENTS),
                   "positions_m": ("floats", "a list of positions >= 0 m", lambda v: v >= 0)},
    "warm_hold": {"speed_m_per_s": ("float", ">= 0", _nonneg), "strokes_s": ("floats", "a list of durations >= 0 s",
                                                                            _nonneg),
                  "duration_s": ("float", ">= 0", _nonneg)},
    "production": {"shift_s": ("float", "in [60, 86400] s", lambda v: 60 <= v <= 86400),
                   "stop_duration_s": ("pair", "[low, high] s with 5 <= low <= high <= 86400", None),
                   "mean_time_between_stops_s": ("float", "in [60, 1e6] s", lambda v: 60 <= v <= 1e6)},
    "limits": {"target_c": ("float", "a temperature in C", None), "desired_c": ("pair", "[low, high] in C", None),
               "required_c": ("pair", "[low, high] in C", None), "max_temperature_c": ("float", "in C", None),
               "core_to_surface_c": ("float", "in (0, 500] K", lambda v: 0 < v <= 500)},
}
_REQUIRED = {
    "line": ("length_m", "exit_gap_m", "speed_m_per_s", "control_period_s", "ambient_temperature_c"),
    "bar": ("length_m", "diameter_m", "density_kg_per_m3", "emissivity", "gap_m"),
    "heat_transfer": ("liner_emissivity", "convection_coefficient", "convection_exponent", "efficiency_below_curie",
                      "curie_temperature_c"),
    "zones": ("coils", "coil_length_m", "max_power_mw", "efficiency_above_curie", "controlled",
              "production_power_mw"),
    "warm_hold": ("speed_m_per_s", "strokes_s", "duration_s"),
    "limits": ("target_c", "desired_c", "required_c", "max_temperature_c"),
}
#: Defaults of the radial model's keys (docs/line-file.md, docs/physics.md "Surface and core").
DEFAULT_FREQUENCY_HZ = 1000.0
DEFAULT_RELATIVE_PERMEABILITY = 100.0
DEFAULT_CORE_TO_SURFACE_C = 100.0
_DEFAULTS = {"bar": {"cp_scale": 1.0},
             "heat_transfer": {"curie_width_c": 0.0, "axial_conductivity_w_per_m_k": 0.0,
                               "relative_permeability": DEFAULT_RELATIVE_PERMEABILITY, "radial_rings": 1},
             "zones": {"coil_gap_m": 0.0, "gap_after_m": 0.0, "hold_power_mw": 0.0, "power_drift": False,
                       "frequency_hz": DEFAULT_FREQUENCY_HZ},
             "limits": {"core_to_surface_c": DEFAULT_CORE_TO_SURFACE_C},
             "pyrometers": {"placement": "after_each_coil"},
             "production": {"shift_s": 3600.0, "stop_duration_s": [30.0, 1800.0], "mean_time_between_stops_s": 1200.0}}


def _check_value(source, where, key, value, kind, allowed, predicate):
    name = f"{where}.{key}" if where else key

    def fail():
        raise LineFileError(f"{source}: {name} must be {allowed}, got {value!r}")

    if kind == "str":
        if not isinstance(value, str):
            fail()
    elif kind == "bool":
        if not isinstance(value, bool):
            fail()
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail()
        value = float(value)
    elif kind in ("floats", "pair"):
        if not isinstance(value, list) or not value or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
            fail()
        value = [float(v) for v in value]
        if kind == "pair" and (len(value) != 2 or value[0] > value[1]):
            fail()
        if predicate is not None and not all(predicate(v) for v in value):
            fail()
        return value
    if predicate is not None and not predicate(value):
        fail()
    return value


def _table(source, data, where, index=None):
    label = where if index is None else f"{where}[{index}]"
    if not isinstance(data, dict):
        raise LineFileError(f"{source}: [{label}] must be a table, got {data!r}")
    schema = _SCHEMA[where]
    unknown = sorted(set(data) - set(schema))
    if unknown:
        raise LineFileError(f"{source}: unknown key(s) {unknown} in [{label}]; allowed: {sorted(schema)}")
    missing = [k for k in _REQUIRED.get(where, ()) if k not in data]
    if missing:
        raise LineFileError(f"{source}: [{label}] is missing {missing}")
    out = dict(_DEFAULTS.get(where, {}))
    for key, value in data.items():
        out[key] = _check_value(source, label, key, value, *schema[key])
    return out


def line_from_dict(data: dict, source: str = "<dict>") -> LineDescription:
    """A validated :class:`LineDescription` from the parsed TOML (a dict); :class:`LineFileError` names
    the file and key of the first problem."""
    top_unknown = sorted(set(data) - set(_SCHEMA[""]) - (set(_SCHEMA) - {""}))
    if top_unknown:
        raise LineFileError(f"{source}: unknown key(s) or table(s) {top_unknown}; allowed: "
                            f"{sorted(set(_SCHEMA[''])) + sorted(k for k in _SCHEMA if k)}")
    for required in ("line", "bar", "heat_transfer", "zones", "warm_hold", "limits"):
        if required not in data:
            raise LineFileError(f"{source}: the [{required}] table is missing")
    top = {k: _check_value(source, "", k, data[k], *_SCHEMA[""][k]) for k in _SCHEMA[""] if k in data}
    line = _table(source, data["line"], "line")
    bar = _table(source, data["bar"], "bar")
    heat = _table(source, data["heat_transfer"], "heat_transfer")
    hold = _table(source, data["warm_hold"], "warm_hold")
    limits = _table(source, data["limits"], "limits")
    pyro = _table(source, data.get("pyrometers", {}), "pyrometers")
    production = _table(source, data.get("production", {}), "production")
    if not isinstance(data["zones"], list) or not data["zones"]:
        raise LineFileError(f"{source}: [[zones]] must be a list of at least one zone table")
    zones = []
    for i, z in enumerate(data["zones"]):
        t = _table(source, z, "zones", i)
        zones.append(Zone(
            name=t.get("name", f"zone {i + 1}"), coils=t["coils"], coil_length=t["coil_length_m"],
            coil_gap=t["coil_gap_m"], gap_after=t["gap_after_m"], max_power=t["max_power_mw"] * MW,
            efficiency_above_curie=t["efficiency_above_curie"], controlled=t["controlled"],
            production_power=t["production_power_mw"] * MW, hold_power=t["hold_power_mw"] * MW,
            power_drift=t["power_drift"], frequency=t["frequency_hz"]))

    # --- relations between keys --------------------------------------------------------------------
    def fail(key, allowed, value):
        raise LineFileError(f"{source}: {key} must be {allowed}, got {value!r}")

    for i, z in enumerate(zones):
        if z.coils != zones[0].coils:
            fail(f"zones[{i}].coils", f"equal to zones[0].coils = {zones[0].coils} (the twin has one coil count "
                 "per zone)", z.coils)
        if z.production_power > z.max_power or z.hold_power > z.max_power:
            fail(f"zones[{i}].production_power_mw/hold_power_mw", f"<= max_power_mw = {z.max_power / MW:g}",
                 [z.production_power / MW, z.hold_power / MW])
        if z.controlled and z.power_drift:
            fail(f"zones[{i}].power_drift", "false for a controlled zone (drift applies to fixed zones)", True)
    if heat["radial_rings"] > 1 and heat["axial_conductivity_w_per_m_k"] > 0:
        fail("heat_transfer.radial_rings", "1 when axial_conductivity_w_per_m_k > 0 (the radial model has no "
             "conduction along the bar)", heat["radial_rings"])
    if not any(z.controlled for z in zones):
        fail("zones[*].controlled", "true for at least one zone (the controller needs a zone to drive)", False)
    names = [z.name for z in zones]
    if len(set(names)) != len(names):
        fail("zones[*].name", "unique", names)
    if bar["length_m"] >= line["length_m"]:
        fail("bar.length_m", f"< line.length_m = {line['length_m']}", bar["length_m"])
    if sum(hold["strokes_s"]) > hold["duration_s"] * (1 + 1e-6):
        fail("warm_hold.strokes_s", f"strokes adding up to <= warm_hold.duration_s = {hold['duration_s']}",
             hold["strokes_s"])
    stop_lo, stop_hi = production["stop_duration_s"]
    # The line reports its mode once a control period: a stop shorter than one could begin and end between two
    # reports, and the edge (its bar tracker, its filter's prediction) would never know the bars had stopped.
    period = line["control_period_s"]
    if not (max(5.0, period) <= stop_lo <= stop_hi <= 86400):
        fail("production.stop_duration_s", f"[low, high] s with max(5, line.control_period_s = {period:g}) <= low "
             f"<= high <= 86400", [stop_lo, stop_hi])
    lo_d, hi_d = limits["desired_c"]
    lo_r, hi_r = limits["required_c"]
    if not (lo_r <= lo_d <= limits["target_c"] <= hi_d <= hi_r <= limits["max_temperature_c"]):
        fail("limits", "required_c[0] <= desired_c[0] <= target_c <= desired_c[1] <= required_c[1] <= "
             "max_temperature_c", limits)
    positions = None
    if "positions_m" in pyro:
        positions = tuple(pyro["positions_m"])
        if any(b < a for a, b in zip(positions, positions[1:])) or positions[-1] > line["length_m"]:
            fail("pyrometers.positions_m", f"sorted along the line and <= line.length_m = {line['length_m']}",
                 list(positions))
    desc = LineDescription(
        name=top.get("name", Path(source).stem), description=top.get("description", ""), zones=tuple(zones),
        line_length=line["length_m"], exit_gap=line["exit_gap_m"], line_speed=line["speed_m_per_s"],
        control_period=line["control_period_s"], ambient_temperature=line["ambient_temperature_c"],
        bar_length=bar["length_m"], diameter=bar["diameter_m"], density=bar["density_kg_per_m3"],
        cp_scale=bar["cp_scale"], emissivity=bar["emissivity"], bar_gap=bar["gap_m"],
        liner_emissivity=heat["liner_emissivity"], convection_coefficient=heat["convection_coefficient"],
        convection_exponent=heat["convection_exponent"], efficiency_below_curie=heat["efficiency_below_curie"],
        curie_temperature=heat["curie_temperature_c"], curie_width=heat["curie_width_c"],
        axial_conductivity=heat["axial_conductivity_w_per_m_k"],
        relative_permeability=heat["relative_permeability"], radial_rings=heat["radial_rings"],
        pyrometer_positions_m=positions, hold_speed=hold["speed_m_per_s"], hold_turns=tuple(hold["strokes_s"]),
        hold_duration=hold["duration_s"],
        spec=ProcessSpec(desired_low=lo_d, desired_high=hi_d, required_low=lo_r, required_high=hi_r,
                         max_temperature=limits["max_temperature_c"], target=limits["target_c"],
                         core_to_surface=limits["core_to_surface_c"]),
        source=str(source), shift_duration=production["shift_s"], stop_duration=(stop_lo, stop_hi),
        stop_interval=production["mean_time_between_stops_s"])
    start, _ = desc.coil_positions()
    if start[0] < 0:
        fail("line.length_m", f">= the coils' total length plus exit_gap_m ({line['length_m'] - start[0]:.4g} m): the "
             "first coil would start before the entry", line["length_m"])
    return desc


def load_line(path: str | Path | None = None) -> LineDescription:
    """Read and validate a line description file (None: the shipped default)."""
    path = Path(path) if path is not None else DEFAULT_LINE_FILE
    if not path.is_file():
        raise LineFileError(f"line file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise LineFileError(f"{path}: not valid TOML: {err}") from None
    return line_from_dict(data, str(path))


#: ``LineParams`` fields a line file holds as one number, and the description attribute each comes from.
_SCALAR_FIELDS = ("diameter", "density", "cp_scale", "emissivity", "liner_emissivity", "convection_coefficient",
                  "convection_exponent", "efficiency_below_curie", "curie_temperature", "curie_width",
                  "axial_conductivity", "relative_permeability")


def with_param_values(line: LineDescription, values: dict, source: str | None = None) -> LineDescription:
    """The line with some physical parameters replaced: ``values`` maps a ``LineParams`` field of
    :data:`_SCALAR_FIELDS` to a number, or ``efficiency_above_curie`` to one number per zone.  Validated
    like a line file (the result is re-read from its TOML)."""
    changes, zones = {}, list(line.zones)
    for name, value in values.items():
        if name == "efficiency_above_curie":
            value = np.broadcast_to(np.asarray(value, np.float64), (line.n_zones,))
            zones = [dataclasses.replace(z, efficiency_above_curie=float(v)) for z, v in zip(zones, value)]
        elif name in _SCALAR_FIELDS:
            changes[name] = float(value)
        else:
            raise LineFileError(f"{line.source}: {name!r} is not a parameter a line file holds; allowed: "
                                f"efficiency_above_curie, {', '.join(_SCALAR_FIELDS)}")
    new = dataclasses.replace(line, zones=tuple(zones), **changes)
    return line_from_dict(tomllib.loads(line_to_toml(new)), source or line.source)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def line_to_toml(line: LineDescription, comment: str = "") -> str:
    """The line description as a line file (``load_line`` reads it back to an equal description);
    ``comment``: lines put at the top as TOML comments (what produced the file)."""
    spec = line.spec
    tables = {
        "line": {"length_m": line.line_length, "exit_gap_m": line.exit_gap, "speed_m_per_s": line.line_speed,
                 "control_period_s": line.control_period, "ambient_temperature_c": line.ambient_temperature},
        "bar": {"length_m": line.bar_length, "diameter_m": line.diameter, "density_kg_per_m3": line.density,
                "cp_scale": line.cp_scale, "emissivity": line.emissivity, "gap_m": line.bar_gap},
        "heat_transfer": {"liner_emissivity": line.liner_emissivity,
                          "convection_coefficient": line.convection_coefficient,
                          "convection_exponent": line.convection_exponent,
                          "efficiency_below_curie": line.efficiency_below_curie,
                          "curie_temperature_c": line.curie_temperature, "curie_width_c": line.curie_width,
                          "axial_conductivity_w_per_m_k": line.axial_conductivity,
                          "relative_permeability": line.relative_permeability,
                          "radial_rings": line.radial_rings},
    }
    out = [f"# {c}" if c else "#" for c in comment.splitlines()]
    out += [f"name = {_toml_value(line.name)}", f"description = {_toml_value(line.description)}", ""]
    for name, table in tables.items():
        out.append(f"[{name}]")
        out += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        out.append("")
    for z in line.zones:
        out.append("[[zones]]")
        out += [f"{k} = {_toml_value(v)}" for k, v in (
            ("name", z.name), ("coils", z.coils), ("coil_length_m", z.coil_length), ("coil_gap_m", z.coil_gap),
            ("gap_after_m", z.gap_after), ("max_power_mw", z.max_power / MW),
            ("efficiency_above_curie", z.efficiency_above_curie), ("controlled", z.controlled),
            ("production_power_mw", z.production_power / MW), ("hold_power_mw", z.hold_power / MW),
            ("power_drift", z.power_drift), ("frequency_hz", z.frequency))]
        out.append("")
    out.append("[pyrometers]")
    out.append(f"positions_m = {_toml_value(list(line.pyrometer_positions_m))}" if line.pyrometer_positions_m
               is not None else 'placement = "after_each_coil"')
    out += ["", "[warm_hold]", f"speed_m_per_s = {_toml_value(line.hold_speed)}",
            f"strokes_s = {_toml_value(list(line.hold_turns))}", f"duration_s = {_toml_value(line.hold_duration)}",
            "", "[production]", f"shift_s = {_toml_value(line.shift_duration)}",
            f"stop_duration_s = {_toml_value(list(line.stop_duration))}",
            f"mean_time_between_stops_s = {_toml_value(line.stop_interval)}",
            "", "[limits]", f"target_c = {_toml_value(spec.target)}",
            f"desired_c = {_toml_value([spec.desired_low, spec.desired_high])}",
            f"required_c = {_toml_value([spec.required_low, spec.required_high])}",
            f"max_temperature_c = {_toml_value(spec.max_temperature)}",
            f"core_to_surface_c = {_toml_value(spec.core_to_surface)}", ""]
    return "\n".join(out)


_CACHE: dict = {}


def default_line() -> LineDescription:
    """The shipped default line, read once."""
    if "default" not in _CACHE:
        _CACHE["default"] = load_line(DEFAULT_LINE_FILE)
    return _CACHE["default"]


def resolve_test_plant(line: Any) -> LineDescription:
    """The test plant of the "mismatch" scenario: "mismatched" (``MISMATCHED_LINE_FILE``), "default", a
    path or a description."""
    if line == "mismatched":
        return load_line(MISMATCHED_LINE_FILE)
    return resolve_line(line)


def resolve_line(line: Any) -> LineDescription:
    """A :class:`LineDescription` from a description, a path, or None (the default)."""
    if line is None or line == "" or line == "default":
        return default_line()
    if isinstance(line, LineDescription):
        return line
    return load_line(line)
