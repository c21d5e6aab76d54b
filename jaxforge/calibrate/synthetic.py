"""Logs of a simulated plant, in the line's log format: calibration tests and benchmarks with a known answer.

:func:`simulate_bars` runs a plant (a line description, not necessarily the controller's twin) for a
number of bars one after another, all bars in one ``vmap``: stock from the stock yard (entry temperature,
head-to-tail gradient, a ripple), the fixed zones at their production powers, the controlled zones stepping
between random levels around the recipe (a controller at work excites the line; a constant recipe would
leave the zones' efficiencies indistinguishable from each other), now and then a warm hold, and
pyrometers with noise, dropouts and biases (:mod:`jaxforge.twin.pyrometers`).  :func:`write_log` writes
what a line's logger would: one row per control period and one per piece.  A radial plant (``radial_rings > 1``)
takes the stock through-soaked (every ring of a segment at its entry temperature) and its pyrometers and exits
read the surface.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.batching import batched_with
from jaxforge.twin import HeatingLine, line_config, line_params
from jaxforge.twin import pyrometers as pyr
from jaxforge.twin.linelog import LogWriter


@dataclasses.dataclass(frozen=True)
class PlantRun:
    """How the simulated plant is run (all ranges uniform)."""

    n_bars: int = 20
    n_segments: int = 40
    bar_temperature: tuple = (10.0, 40.0)  # C, stock entering the line
    profile_gradient: tuple = (-20.0, 20.0)  # K head to tail
    profile_ripple: tuple = (0.0, 8.0)  # K
    head_position: tuple = (0.0, 4.0)  # m at the bar's first row
    power_levels: tuple = (0.5, 1.5)  # x the recipe of each controlled zone, a new level every `power_hold_s`
    power_hold_s: float = 60.0
    hold_probability: float = 0.3  # a warm hold (the line file's pattern) in this fraction of the bars
    hold_head_position: tuple = (16.0, 26.0)  # m, where it starts
    noise: float = 3.0  # K, pyrometer noise
    dropout: float = 0.01
    bias: float = 0.0  # K, one pyrometer per zone off by +- this
    efficiency_scale: object = None  # (n_zones,) x the plant's efficiency above Curie (drift), or None
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.n_bars, int) or self.n_bars < 1:
            raise ValueError(f"PlantRun.n_bars must be an integer >= 1, got {self.n_bars!r}")
        for name in ("bar_temperature", "profile_gradient", "profile_ripple", "head_position", "power_levels",
                     "hold_head_position"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"PlantRun.{name} must be a (low, high) pair with low <= high, got {(lo, hi)}")
        if not 0 <= self.hold_probability <= 1:
            raise ValueError(f"PlantRun.hold_probability must be in [0, 1], got {self.hold_probability}")


#: Bars simulated per compiled batch: a run's bars are padded to a multiple of this, so that runs of a few
#: bars (and the other :class:`PlantRun` settings, arguments of the compiled call) share one compile.
BAR_BATCH = 8

_SIMULATORS = {}  # (id(plant), n_segments, power_hold periods) -> (plant, the jitted simulator)


def _simulator(plant, n_segments: int, hold_every: int):
    """The jitted ``sim(keys, values, faults) -> per-bar arrays`` of ``plant`` (kept: one trace and compile per
    line and size, whatever the run's ranges, noise and number of bars)."""
    key = (id(plant), n_segments, hold_every)
    if key in _SIMULATORS and _SIMULATORS[key][0] is plant:
        return _SIMULATORS[key][1]
    config = line_config(plant, n_segments=n_segments)
    line = HeatingLine(config)
    base = line_params(plant, config)
    n_steps = line.steps_to_clear(base) + int(np.ceil(float(base.hold_duration) / float(base.control_period))) + 2
    ctrl = np.asarray(plant.controlled_zones)
    recipe = jnp.asarray(plant.recipe_power, jnp.float32)
    zmax = jnp.asarray(plant.zone_max_power, jnp.float32)
    n_pyro, n = plant.n_pyrometers, n_segments

    def bar(key, v, faults):
        ks = jax.random.split(key, 8)
        u = (jnp.arange(n) + 0.5) / n
        draw = lambda k, r: jax.random.uniform(k, (), minval=r[0], maxval=r[1])  # noqa: E731
        periods, phase = jax.random.uniform(ks[0], (2,), minval=jnp.array([0.5, 0.0]), maxval=jnp.array([2.0, 6.283]))
        profile = (draw(ks[1], v["bar_temperature"]) + draw(ks[2], v["profile_gradient"]) * (u - 0.5)
                   + draw(ks[3], v["profile_ripple"]) * jnp.sin(2 * jnp.pi * periods * u + phase))
        head0 = draw(ks[4], v["head_position"])
        hold = jax.random.bernoulli(ks[5], v["hold_probability"])
        hold_at = draw(ks[6], v["hold_head_position"])
        lp = base.replace(hold_start=jnp.where(hold, (hold_at - head0) / base.line_speed, jnp.inf),
                          efficiency_above_curie=base.efficiency_above_curie * v["efficiency_scale"])
        state = line.initial_state(lp, temperature_c=profile[None], head_position=head0)
        k_bias, k_pyro, k_levels, k_read = jax.random.split(ks[7], 4)
        faults = faults.replace(bias=pyr.one_biased_per_zone(k_bias, plant.pyrometer_zones(), v["bias"]))
        ps = pyr.initial_state(k_pyro, faults, n_pyro, n, lp.ambient_temperature)
        levels = jax.random.uniform(k_levels, (n_steps // hold_every + 1, len(ctrl)), minval=v["power_levels"][0],
                                    maxval=v["power_levels"][1])

        def read(key, state, ps):
            true, present, seg = line.pyrometer_view(lp, state.tail[0], line.temperature(lp, state)[0],
                                                     state.sheared[0])
            return pyr.read(key, faults, ps, true, present, seg, lp.ambient_temperature)

        def period(carry, x):
            state, ps = carry
            t, key = x
            power = recipe.at[ctrl].set(jnp.clip(recipe[ctrl] * levels[t // hold_every], 0.0, zmax[ctrl]))
            state, rec = line.step(lp, state, power)
            reading, ps = read(key, state, ps)
            return (state, ps), (state.time, state.mode, state.tail[0] + lp.bar_length, rec.zone_power, reading,
                                 jnp.all(state.sheared), state.exit_temperature[0])

        reading0, ps = read(jax.random.fold_in(k_read, 10**6), state, ps)
        keys = jax.random.split(k_read, n_steps)
        _, (time, mode, head, power, reading, done, exits) = jax.lax.scan(
            period, batched_with((state, ps), keys, lp), (jnp.arange(n_steps), keys))
        # Rows: the initial state, then after every period until the one in which the bar leaves.
        steps = jnp.argmax(done)  # index of that period
        cat = lambda a, b: jnp.concatenate([a[None], b])  # noqa: E731
        return dict(time=cat(jnp.zeros(()), time), mode=cat(jnp.zeros((), jnp.int32), mode),
                    head=cat(head0, head), power=cat(recipe, power), reading=cat(reading0, reading),
                    steps=steps + 1, exit=exits[steps], last_power=power[steps], done=jnp.any(done))

    sim = jax.jit(jax.vmap(bar, in_axes=(0, None, None)))
    _SIMULATORS[key] = (plant, sim)
    return sim


def simulate_bars(plant, run: PlantRun = PlantRun()) -> dict:
    """Numpy arrays per bar (leading axis: bar): ``time`` (within the bar), ``mode``, ``head``, ``power``
    (W over the period ending at each row), ``reading`` (C, NaN: none), ``steps`` (rows of each bar before
    the period in which it leaves), ``exit`` (C, segment order), ``last_power`` (W, that last period's)."""
    period = float(line_params(plant, line_config(plant, n_segments=run.n_segments)).control_period)
    hold_every = max(1, int(round(run.power_hold_s / period)))
    sim = _simulator(plant, run.n_segments, hold_every)
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    values = {name: f(getattr(run, name)) for name in ("bar_temperature", "profile_gradient", "profile_ripple",
                                                       "head_position", "power_levels", "hold_probability",
                                                       "hold_head_position", "bias")}
    values["efficiency_scale"] = f(np.ones(plant.n_zones) if run.efficiency_scale is None else run.efficiency_scale)
    faults = pyr.make_faults(plant.n_pyrometers, noise=run.noise, dropout=run.dropout)
    keys = jax.random.split(jax.random.PRNGKey(run.seed), run.n_bars)
    padded = -(-run.n_bars // BAR_BATCH) * BAR_BATCH  # the last key repeated, its copies dropped
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], padded - run.n_bars, 0)])
    out = jax.tree.map(lambda a: a[:run.n_bars], jax.device_get(sim(keys, values, faults)))
    if not np.all(out["done"]):
        raise RuntimeError("a simulated bar did not leave the line in the simulated time (raise the steps)")
    return out


def write_log(plant, path, run: PlantRun = PlantRun(), first_bar: int = 0, start_time: float = 0.0) -> Path:
    """Simulate ``run`` on ``plant`` and write its log (``path`` and ``path.pieces.csv``) as a line's logger would:
    the period in which a bar leaves is not a row of it; its powers are those of the next bar's first row."""
    sim = simulate_bars(plant, run)
    writer = LogWriter(path, plant)
    t0 = start_time
    for b in range(run.n_bars):
        rows = int(sim["steps"][b])
        for r in range(rows):
            power = sim["power"][b, r] if (r > 0 or b == 0) else sim["last_power"][b - 1]
            writer.row(t0 + float(sim["time"][b, r]), first_bar + b, int(sim["mode"][b, r]), float(sim["head"][b, r]),
                       power, sim["reading"][b, r])
        writer.pieces(first_bar + b, sim["exit"][b])
        t0 += float(sim["time"][b, rows])  # the leaving period ends where the next bar's first row is
    return Path(path)
