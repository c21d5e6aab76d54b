"""``python -m jaxforge.search``: warm-hold movement patterns grid-searched in one jitted call.

The paper fixed its warm-hold movement (540 s; strokes of 64 s in turns 1, 4, 5, 8 and 60 s in turns
2, 3, 6, 7) by a grid search at constant power before training DRL_wh.  Here every pattern of the grid
is simulated from the same starting states in one ``jax.jit`` of a ``lax.map`` over batches of
patterns (vmapped inside a batch), so the whole grid is one compiled call.

For each pattern and each stop position (the head position when production stops; the states come
from the twin's normal-mode run at the recipe) the twin runs the warm hold at the pattern's powers and
movement, then restarts production at the recipe until the bar has left.  Scored:

* ``unevenness``: mean |T - T_target| over the bar at the end of the hold (T_target: the env's target
  profile at each segment's position), and ``spread``: max - min of T - T_target;
* ``exit_error``: mean |T_exit - target| of the pieces after the restart at the recipe, and the fraction
  of pieces in the desired window;
* ``hold_mean_temperature``: the mean bar temperature during the hold (the paper wants it low);
* constraints: no element above the limit (hold and restart), the bar stays inside the line, the strokes
  fit in the hold.  ``score = unevenness + exit_error`` (K, averaged over the stop positions), lower is better.

On a radial line (``[heat_transfer] radial_rings > 1``) the temperatures are the surface (what the target
profile and the pyrometers speak of), the limit applies to the hottest ring, and a piece counts in a window
only if its core is within ``core_to_surface_c`` of its surface, the excess adding to its exit error (as in
the env's reward).

The line is the line file's (``--line``): the recipe, the windows, the fixed zones' hold powers; the grid's
``hold_power`` is the power of every controlled zone during the hold and ``zone2_hold_power`` that of the
last fixed zone (zone 2 on the default line; the others keep their line-file hold power).

Application layer: uses the twin and the env's target profile.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.devices import batch_mesh, map_batches, mesh_size
from jaxforge.env import EnvConfig, HeatingEnv
from jaxforge.twin import (MW, PAPER_HOLD_DURATION, PAPER_HOLD_TURNS, SEARCHED_PATTERN_FILE, HeatingLine,
                           LineFileError, constant_schedule, line_config, line_params, resolve_line, substeps_for)

#: Where the best pattern is written by default, and read by ``train.py --mode warm-hold``.
DEFAULT_PATTERN_FILE = SEARCHED_PATTERN_FILE
MAX_TURNS = 12
MAX_STOP = 4 * 3600.0  # s, the longest stop the search scores (a shift)

AXES = ("base", "delta", "n_turns", "hold_speed", "hold_power", "zone2_hold_power")


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """The axes of the grid (every combination is one pattern)."""

    base: tuple = tuple(float(x) for x in range(40, 84, 4))
    """s, duration of the short strokes"""
    delta: tuple = (-8.0, -4.0, 0.0, 4.0, 8.0, 12.0)
    """s, added to the long strokes (turns 1, 4, 5, 8, ...: the paper's long-short-short-long shape)"""
    n_turns: tuple = (4, 6, 8)
    """strokes in the hold"""
    hold_speed: tuple = (0.02, 0.03, 0.04, 0.05)
    """m/s, speed of the strokes"""
    hold_power: tuple = (0.0, 0.05, 0.1, 0.15, 0.2)
    """MW, constant power of each controlled zone during the hold"""
    zone2_hold_power: tuple = (0.3, 0.5, 0.7)
    """MW, power of the last fixed zone during the hold (zone 2 on the default line; zone 1 at its hold power, 0)"""
    stop_heads: tuple = (18.0, 22.0, 26.0)
    """m, head positions at which production stops; scores are averaged over them"""
    hold_duration: float = PAPER_HOLD_DURATION
    """s, length of the warm hold; with ``stop_durations``, the period of the stroke pattern, which repeats"""
    stop_durations: tuple = ()
    """s, lengths of the stop to score each pattern over (empty: one hold of ``hold_duration``, the paper's
    setting).  A stop of any length runs the pattern again every ``hold_duration`` s and ends when the
    operator restarts, wherever the strokes have the bar; scores are averaged over stops x stop positions and a
    pattern is feasible only if it is for every one"""

    @property
    def size(self) -> int:
        return int(np.prod([len(getattr(self, a)) for a in AXES]))

    def validate(self) -> None:
        for a in AXES + ("stop_heads",):
            v = getattr(self, a)
            if len(v) == 0 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"grid axis {a} must hold at least one finite value, got {v}")
        if any(n < 1 or n > MAX_TURNS or int(n) != n for n in self.n_turns):
            raise ValueError(f"grid axis n_turns must be integers in [1, {MAX_TURNS}], got {self.n_turns}")
        for a in ("base", "hold_speed", "hold_power", "zone2_hold_power"):
            if any(x < 0 for x in getattr(self, a)):
                raise ValueError(f"grid axis {a} must be >= 0, got {getattr(self, a)}")
        if not self.hold_duration > 0:
            raise ValueError(f"hold_duration must be > 0 s, got {self.hold_duration}")
        if not all(math.isfinite(d) and 0 < d <= MAX_STOP for d in self.stop_durations):
            raise ValueError(f"grid axis stop_durations must be stop lengths in (0, {MAX_STOP:g}] s, "
                             f"got {self.stop_durations}")

    def validate_for(self, plant) -> None:
        """The grid's powers and stop positions against a line description (ValueError naming the axis)."""
        self.validate()
        ctrl_max = min(plant.zones[z].max_power for z in plant.controlled_zones) / MW
        if any(p > ctrl_max for p in self.hold_power):
            raise ValueError(f"grid axis hold_power must be within [0, {ctrl_max:g}] MW (the controlled zones' "
                             f"max_power_mw), got {self.hold_power}")
        if plant.fixed_zones:
            fixed_max = plant.zones[plant.fixed_zones[-1]].max_power / MW
            if any(p > fixed_max for p in self.zone2_hold_power):
                raise ValueError(f"grid axis zone2_hold_power must be within [0, {fixed_max:g}] MW (max_power_mw of "
                                 f"{plant.zones[plant.fixed_zones[-1]].name}), got {self.zone2_hold_power}")
        if any(not 0.0 < h < plant.line_length for h in self.stop_heads):
            raise ValueError(f"grid axis stop_heads must be inside the line (0, {plant.line_length:g}) m, "
                             f"got {self.stop_heads}")


def parse_grid(spec: str, base: GridSpec = GridSpec(), line=None) -> GridSpec:
    """``"base=40:80:4;n_turns=4,8;hold_power=0.1"``: per axis a comma list or ``lo:hi:step`` (inclusive),
    validated against the line (a line description, a file, or None: the default line)."""
    values = {}
    fields = {f.name for f in dataclasses.fields(GridSpec)}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        if "=" not in part:
            raise ValueError(f"--grid: expected AXIS=VALUES, got {part!r}")
        key, text = (s.strip() for s in part.split("=", 1))
        if key not in fields:
            raise ValueError(f"--grid: unknown axis {key!r}; axes: {sorted(fields)}")
        try:
            if ":" in text:
                lo, hi, step = (float(x) for x in text.split(":"))
                if step <= 0:
                    raise ValueError
                vals = tuple(float(x) for x in np.arange(lo, hi + step / 2, step))
            else:
                vals = tuple(float(x) for x in text.split(","))
        except ValueError:
            raise ValueError(f"--grid: axis {key} needs numbers as a,b,c or lo:hi:step, got {text!r}") from None
        if key == "n_turns":
            vals = tuple(int(v) for v in vals)
        values[key] = vals[0] if key == "hold_duration" else vals
    grid = dataclasses.replace(base, **values)
    grid.validate_for(resolve_line(line))
    return grid


def stroke_durations(base, delta, n_turns, max_turns=MAX_TURNS):
    """Durations (s) of the strokes: long (base + delta) in turns 1, 4, 5, 8, ..., short (base) between."""
    i = np.arange(max_turns)
    long = (i % 4 == 0) | (i % 4 == 3)
    d = np.where(long, base + delta, base)
    return np.where(i < n_turns, np.maximum(d, 0.0), 0.0)


class WarmHoldSearch:
    """Scores warm-hold patterns on the twin from fixed production-stop states."""

    def __init__(self, grid: GridSpec, n_segments: int = 40, batch_size: int = 1024, devices: int = 0,
                 line=None):
        plant = resolve_line(line)
        grid.validate_for(plant)
        self.grid, self.plant, self.spec = grid, plant, plant.spec
        self.batch_size = batch_size
        # The patterns are split over the devices (0: all visible): each scores its share, lax.map inside.
        self.mesh = batch_mesh(devices, "patterns")
        # No materialised enthalpy: this graph keeps no energy account, and there the hint makes the search
        # slower (bench/NOTES.md).
        substeps = substeps_for(max(grid.hold_speed), n_segments, plant.bar_length, plant.control_period,
                                plant.line_speed)
        # Stops of several lengths: the pattern repeats every hold_duration s (a static switch of the twin).
        self.durations = tuple(float(d) for d in grid.stop_durations)
        self.line = HeatingLine(line_config(plant, n_segments=n_segments, n_hold_turns=MAX_TURNS, n_substeps=substeps,
                                            materialise_enthalpy=False, hold_repeat=bool(self.durations)))
        # The restart is production at line speed: the sub-steps it needs (two, as in the env), not the hold's.
        restart_substeps = substeps_for(0.0, n_segments, plant.bar_length, plant.control_period, plant.line_speed)
        self.restart_line = HeatingLine(dataclasses.replace(self.line.config, n_substeps=restart_substeps))
        params = line_params(plant, self.line.config, hold_turns=np.zeros(MAX_TURNS), hold_duration=grid.hold_duration)
        self.params = params.replace(hold_cycle=jnp.asarray(grid.hold_duration, jnp.float32))
        env = HeatingEnv(EnvConfig(line=line_config(plant, n_segments=n_segments, n_hold_turns=MAX_TURNS), plant=plant))
        self.profile = jnp.asarray(env.nominal_profile(params))
        self.recipe = jnp.asarray(plant.recipe_power, jnp.float32)
        self.hold_base = jnp.asarray(plant.hold_power, jnp.float32)
        self.stops = self._stop_states(params)
        period = float(params.control_period)
        self.n_hold = int(math.ceil(max(self.durations or (grid.hold_duration,)) / period))
        # Periods of each stop at the hold powers (the restart at the recipe from the next period on).
        self.hold_periods = jnp.asarray([int(math.ceil(d / period)) for d in self.durations], jnp.int32)
        head_min = min(grid.stop_heads)
        # A stop that ends mid-stroke leaves the bar up to one stroke behind where the hold began.
        behind = (max(grid.hold_speed) * (max(grid.base) + max(max(grid.delta), 0.0)) if self.durations else 0.0)
        self.n_restart = int(math.ceil((float(params.line_length) - head_min + float(params.bar_length) + behind)
                                       / (float(params.line_speed) * period))) + 2

    def _stop_states(self, params):
        """States of the bar at each stop position, from a normal-mode run at the recipe."""
        period, speed = float(params.control_period), float(params.line_speed)
        states = []
        for head in self.grid.stop_heads:
            n = int(round(head / (speed * period)))
            s, _ = jax.jit(self.line.simulate)(params, self.line.initial_state(params),
                                               constant_schedule(self.recipe, n))
            states.append(s)
        return jax.tree.map(lambda *x: jnp.stack(x), *states)

    # ---------------------------------------------------------------------------------- patterns
    def patterns(self) -> dict:
        """Every grid point as flat arrays (one entry per pattern)."""
        g = self.grid
        combos = np.array(list(itertools.product(*(getattr(g, a) for a in AXES))), dtype=np.float64)
        out = {a: combos[:, i] for i, a in enumerate(AXES)}
        out["hold_turns"] = np.stack([stroke_durations(b, d, n) for b, d, n in
                                      zip(out["base"], out["delta"], out["n_turns"])])
        return out

    def paper_pattern(self, hold_power=0.1, zone2_hold_power=0.5) -> dict:
        turns = np.zeros(MAX_TURNS)
        turns[: len(PAPER_HOLD_TURNS)] = PAPER_HOLD_TURNS
        return {"base": np.array([60.0]), "delta": np.array([4.0]), "n_turns": np.array([8.0]),
                "hold_speed": np.array([0.04]), "hold_power": np.array([hold_power]),
                "zone2_hold_power": np.array([zone2_hold_power]), "hold_turns": turns[None]}

    # ---------------------------------------------------------------------------------- scoring
    def score_one(self, hold_turns, hold_speed, hold_power, zone2_hold_power):
        """Scores of one pattern, averaged over the stop positions (pure; vmappable)."""
        lp = self.params
        line_length = lp.line_length
        grid = jnp.linspace(0.0, line_length, self.profile.shape[0])
        plant, spec, n_zones = self.plant, self.spec, self.plant.n_zones
        hold_zone = self.hold_base.at[np.asarray(plant.controlled_zones)].set(hold_power * MW)
        if plant.fixed_zones:
            hold_zone = hold_zone.at[plant.fixed_zones[-1]].set(zone2_hold_power * MW)
        hold_schedule = jnp.broadcast_to(hold_zone, (self.n_hold, n_zones))
        restart_schedule = jnp.broadcast_to(self.recipe, (self.n_restart, n_zones))

        def figures(t_end, c_end, exit_t, hold_mean, in_line, final):
            """The pattern's figures from one stop: the bar at the hold's end, the pieces after the restart."""
            dev = t_end - jnp.interp(c_end, grid, self.profile)
            error, through = jnp.abs(exit_t - spec.target), True
            if self.line.config.n_radial > 1:
                # Rings: a piece counts in a window only heated through, and its core's excess over the
                # criterion adds to its exit error (as the env's reward and objective judge it).
                gap = jnp.abs(exit_t - final.exit_core[0])
                error, through = error + jax.nn.relu(gap - spec.core_to_surface), gap <= spec.core_to_surface
            return dict(
                unevenness=jnp.mean(jnp.abs(dev)),
                spread=jnp.max(dev) - jnp.min(dev),
                exit_error=jnp.mean(error),
                exit_desired=jnp.mean(through & (exit_t >= spec.desired_low) & (exit_t <= spec.desired_high)),
                exit_required=jnp.mean(through & (exit_t >= spec.required_low) & (exit_t <= spec.required_high)),
                exit_min=jnp.min(exit_t),
                exit_max=jnp.max(exit_t),
                hold_mean_temperature=hold_mean,
                peak_temperature=final.peak_temperature,
                in_line=in_line,
                cleared=jnp.all(final.sheared),
            )

        def from_stop(start):
            p = lp.replace(hold_turns=hold_turns, hold_speed=hold_speed, hold_start=start.time)
            held, hist = self.line.simulate(p, start, hold_schedule)
            final, _ = self.restart_line.simulate(p, held, restart_schedule)
            temps, tail = hist.temperature[:, 0], hist.tail[:, 0]
            centres = self.line.segment_centres(p, hist.tail)[:, 0]
            in_line_hold = jnp.all((tail >= 0.0) & (tail + p.bar_length <= line_length))
            return figures(temps[-1], centres[-1], final.exit_temperature[0], jnp.mean(temps), in_line_hold, final)

        def from_stop_for(start, duration, n_held):
            """A stop of ``duration`` s from ``start``: the hold powers for ``n_held`` periods, then the recipe;
            the line restarts by itself at the stop's end (its movement manager), wherever the strokes are."""
            p = lp.replace(hold_turns=hold_turns, hold_speed=hold_speed, hold_start=start.time, hold_duration=duration)
            held_now = jnp.arange(self.n_hold) < n_held
            schedule = jnp.where(held_now[:, None], hold_zone[None], self.recipe[None])
            held, hist = self.line.simulate(p, start, schedule)
            final, _ = self.restart_line.simulate(p, held, restart_schedule)
            temps, tail = hist.temperature[:, 0], hist.tail[:, 0]
            centres = self.line.segment_centres(p, hist.tail)[:, 0]
            inside = (tail >= 0.0) & (tail + p.bar_length <= line_length)
            w = held_now[:, None] / jnp.maximum(n_held, 1)  # the mean over the stop's periods only
            return figures(temps[n_held - 1], centres[n_held - 1], final.exit_temperature[0],
                           jnp.sum(w * temps) / temps.shape[1], jnp.all(inside | ~held_now), final)

        if self.durations:
            durations = jnp.asarray(self.durations, jnp.float32)
            # (stop lengths, stop positions): every stop length from every stop position.
            per_duration = jax.vmap(lambda d, n: jax.vmap(lambda s: from_stop_for(s, d, n))(self.stops))
            r = per_duration(durations, self.hold_periods)
            by_duration = jnp.mean(r["exit_error"], axis=1)
            r = jax.tree.map(lambda v: v.reshape((-1,) + v.shape[2:]), r)
        else:
            r = jax.vmap(from_stop)(self.stops)
        fits = jnp.sum(hold_turns) <= self.grid.hold_duration + 1e-6
        feasible = (jnp.all(r["peak_temperature"] <= spec.max_temperature) & jnp.all(r["in_line"])
                    & jnp.all(r["cleared"]) & fits)
        out = {k: jnp.mean(v.astype(jnp.float32)) for k, v in r.items()
               if k not in ("peak_temperature", "in_line", "cleared", "exit_min", "exit_max")}
        out.update(peak_temperature=jnp.max(r["peak_temperature"]), exit_min=jnp.min(r["exit_min"]),
                   exit_max=jnp.max(r["exit_max"]), overheats=jnp.any(r["peak_temperature"] > spec.max_temperature),
                   leaves_line=~jnp.all(r["in_line"]), strokes_fit=fits, feasible=feasible)
        out["score"] = out["unevenness"] + out["exit_error"]
        if self.durations:
            out["exit_error_by_stop"] = by_duration  # K, per stop length (averaged over the stop positions)
        return out

    def compile(self, patterns: dict):
        """The compiled scorer of a grid of this size: all patterns in one call (lax.map over batches,
        vmap inside a batch; with several devices, ``shard_map`` over them first).  Returns
        ``(compiled, inputs)``."""
        xs = (jnp.asarray(patterns["hold_turns"], jnp.float32), jnp.asarray(patterns["hold_speed"], jnp.float32),
              jnp.asarray(patterns["hold_power"], jnp.float32), jnp.asarray(patterns["zone2_hold_power"], jnp.float32))
        n, d = xs[0].shape[0], mesh_size(self.mesh)
        share = -(-n // d)  # patterns per device; the last pattern is repeated to fill the last share

        def score_share(xs):
            return map_batches(lambda x: self.score_one(*x), xs, self.batch_size)

        if self.mesh is None:
            fn = jax.jit(score_share)
        else:
            from jax.sharding import PartitionSpec

            # check_vma off: the twin's scans start from carries built of replicated constants (the stop
            # states) that the patterns then make per-device; every share is independent, nothing is summed.
            sharded = jax.shard_map(score_share, mesh=self.mesh, in_specs=PartitionSpec("patterns"),
                                    out_specs=PartitionSpec("patterns"), check_vma=False)

            def fn(xs):
                padded = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], d * share - n, 0)]), xs)
                return jax.tree.map(lambda a: a[:n], sharded(padded))

            fn = jax.jit(fn)
        return fn.lower(xs).compile(), xs

    def score_all(self, patterns: dict):
        compiled, xs = self.compile(patterns)
        return jax.tree.map(np.asarray, compiled(xs))


def _row(patterns, scores, i) -> dict:
    n = int(patterns["n_turns"][i])
    return {
        "hold_turns": [round(float(x), 3) for x in patterns["hold_turns"][i][:n]],
        "n_turns": n,
        "base": float(patterns["base"][i]),
        "delta": float(patterns["delta"][i]),
        "hold_speed": float(patterns["hold_speed"][i]),
        "hold_power_mw": float(patterns["hold_power"][i]),
        "zone2_hold_power_mw": float(patterns["zone2_hold_power"][i]),
        **{k: (bool(v[i]) if v.dtype == bool else float(v[i])) for k, v in scores.items() if v.ndim == 1},
        **{k: [float(x) for x in v[i]] for k, v in scores.items() if v.ndim > 1},
    }


def run(grid: GridSpec, top: int = 5, n_segments: int = 40, devices: int = 0, line=None):
    """Score the whole grid and the paper's pattern; returns ``(result, patterns, scores)``."""
    search = WarmHoldSearch(grid, n_segments=n_segments, devices=devices, line=line)
    patterns = search.patterns()
    n = patterns["base"].shape[0]
    # The paper's pattern scored in the same call, as one more row (a call of its own would compile again).
    keys = ("hold_turns", "hold_speed", "hold_power", "zone2_hold_power")
    paper_pattern = search.paper_pattern()
    both = {k: np.concatenate([np.asarray(patterns[k]), np.asarray(paper_pattern[k])]) for k in keys}
    t0 = time.time()
    compiled, xs = search.compile(both)
    t1 = time.time()
    scored = jax.tree.map(np.asarray, jax.block_until_ready(compiled(xs)))
    seconds = time.time() - t1
    scores = {k: v[:n] for k, v in scored.items()}
    paper = {k: v[n:] for k, v in scored.items()}
    feasible = np.flatnonzero(scores["feasible"])
    order = feasible[np.argsort(scores["score"][feasible], kind="stable")]
    result = {
        "grid_size": int(n),
        "seconds": seconds,
        "compile_seconds": t1 - t0,
        "patterns_per_second": (n + 1) / seconds,  # the grid and the paper's pattern
        "feasible": int(feasible.size),
        "best": _row(patterns, scores, order[0]) if order.size else None,
        "top": [_row(patterns, scores, i) for i in order[:top]],
        "paper": _row(paper_pattern, paper, 0),
        "stop_heads": list(grid.stop_heads),
        "hold_duration": grid.hold_duration,
        "stop_durations": list(grid.stop_durations),
        "devices": mesh_size(search.mesh),
    }
    if not order.size:
        result["infeasible_reasons"] = {
            "overheats": int(np.sum(scores["overheats"])),
            "leaves the line": int(np.sum(scores["leaves_line"])),
            "strokes longer than the hold": int(np.sum(~scores["strokes_fit"])),
        }
    return result, patterns, scores


def write_pattern(result: dict, path: Path) -> Path:
    best = result["best"]
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"hold_turns": best["hold_turns"], "hold_speed": best["hold_speed"],
            "hold_duration": result["hold_duration"], "hold_power_mw": best["hold_power_mw"],
            "zone2_hold_power_mw": best["zone2_hold_power_mw"], "score": best["score"],
            "source": "python -m jaxforge.search", "grid_size": result["grid_size"]}
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def plot_landscape(result_scores, patterns, x_axis: str, y_axis: str, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ys = np.unique(patterns[x_axis]), np.unique(patterns[y_axis])
    z = np.full((ys.size, xs.size), np.nan)
    score = np.where(result_scores["feasible"], result_scores["score"], np.nan)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            m = (patterns[x_axis] == x) & (patterns[y_axis] == y)
            if np.any(np.isfinite(score[m])):
                z[i, j] = np.nanmin(score[m])
    fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    im = ax.pcolormesh(xs, ys, z, shading="nearest", cmap="viridis_r")
    fig.colorbar(im, ax=ax, label="best score over the other axes (K, lower is better; blank: infeasible)")
    ax.set_xlabel(x_axis)
    ax.set_ylabel(y_axis)
    ax.set_title("Warm-hold pattern search")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxforge.search", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="", help="axes to override, e.g. 'base=40:80:4;n_turns=4,8;hold_power=0.1' "
                                               f"(axes: {', '.join(AXES)}, stop_heads, hold_duration, stop_durations)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plot", metavar="FILE", help="draw the objective landscape over two axes (PNG)")
    ap.add_argument("--plot-axes", nargs=2, default=("base", "hold_power"), choices=AXES, help="axes of --plot")
    ap.add_argument("--out", default=str(DEFAULT_PATTERN_FILE), help="where to write the best pattern (JSON)")
    ap.add_argument("--top", type=int, default=5, help="best patterns to list")
    ap.add_argument("--segments", type=int, default=40, help="segments per bar")
    ap.add_argument("--devices", type=int, default=0, help="devices to split the patterns over (0: all visible)")
    ap.add_argument("--line", default=None, metavar="FILE",
                    help="line description file (TOML; default: jaxforge/data/lines/default.toml)")
    args = ap.parse_args(argv)
    try:
        grid = parse_grid(args.grid, line=args.line)
        batch_mesh(args.devices, "patterns")  # a bad device count fails before anything is compiled
    except (ValueError, LineFileError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    result, patterns, scores = run(grid, top=args.top, n_segments=args.segments, devices=args.devices,
                                   line=args.line)
    seconds, found = result["seconds"], result["best"] is not None
    if found and args.out:
        result["written"] = str(write_pattern(result, Path(args.out)))
    if args.plot:
        plot_landscape(scores, patterns, *args.plot_axes, args.plot)
    if args.json:
        print(json.dumps(result))
    else:
        stops = f" x {len(grid.stop_durations)} stop lengths" if grid.stop_durations else ""
        print(f"grid: {result['grid_size']} patterns x {len(grid.stop_heads)} stop positions{stops} in {seconds:.2f} s "
              f"({result['patterns_per_second']:.0f} patterns/s in one jitted call on {result['devices']} device(s); "
              f"compile {result['compile_seconds']:.1f} s); "
              f"{result['feasible']} feasible")
        head = f"{'strokes (s)':42s} {'v m/s':>6s} {'P3-5':>5s} {'P2':>4s} {'score':>6s} {'uneven':>6s} " \
               f"{'spread':>6s} {'exit err':>8s} {'desired':>7s} {'hold T':>7s} {'peak':>6s}"
        print(head)
        rows = [("paper", result["paper"])] + [(f"#{k + 1}", r) for k, r in enumerate(result["top"])]
        for label, r in rows:
            strokes = ",".join(f"{x:g}" for x in r["hold_turns"])
            flag = "" if r["feasible"] else "  (infeasible)"
            print(f"{label:>5s} {strokes:36s} {r['hold_speed']:6.3f} {r['hold_power_mw']:5.2f} "
                  f"{r['zone2_hold_power_mw']:4.1f} {r['score']:6.2f} {r['unevenness']:6.2f} {r['spread']:6.1f} "
                  f"{r['exit_error']:8.2f} {100 * r['exit_desired']:6.1f}% {r['hold_mean_temperature']:7.1f} "
                  f"{r['peak_temperature']:6.1f}{flag}")
        if not found:
            print("no feasible pattern in this grid: " + ", ".join(f"{n} {why}" for why, n in
                                                                   result["infeasible_reasons"].items()))
        elif args.out:
            print(f"best pattern written to {result['written']} "
                  f"(train with: python train.py --mode warm-hold --hold-pattern {result['written']})")
    return 0 if found else 1


if __name__ == "__main__":
    sys.exit(main())
