"""The line's logged history replayed through the twin: what the twin says the pyrometers and the shear
should have seen, bar by bar, for given physical parameters.

A :class:`LineLog` is turned once, on the host, into :class:`Replays`: for every bar a fixed-length
sequence of control periods (the measured zone powers, the head's displacement, the mode), the pyrometer
readings to compare with at each period, and the logged exit temperature of each piece; bars are padded
to one length (padding periods move nothing, heat nothing and compare nothing).  :func:`replay` then runs
``HeatingLine.step_measured`` over every bar (``vmap`` over bars, ``lax.scan`` over periods): pure, so the
fit differentiates it and vmaps it over starting points.

Conventions (docs/line-log.md): a row's powers are those applied over the period that ended at the row;
cycles the logger missed are replayed as whole periods with the row's powers and the movement shared out;
the period in which a bar leaves (its last pieces pass the shear) is the one before the next bar's first
row, replayed at line speed with that row's powers; the last bar of a log is compared only on the pieces
that had passed the shear by its last row.  Each bar starts at its first row's head position with an entry
temperature profile fitted per bar (:mod:`jaxforge.calibrate.fit`): ``ambient + sum_k c_k phi_k(u)`` (u: 0 at
the tail, 1 at the head) with phi_0 = 1 (the offset), phi_1 = u - 1/2 (the head-to-tail gradient) and
phi_k = cos(k pi u) for k >= 2 (what a real bar's profile has besides: a ripple, a cold end).

On a radial twin (``LineConfig.n_radial > 1``) the entry profile is every ring of its segment (stock from the yard
is through-soaked), and what a pyrometer and the shear see is the surface ring.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxforge.batching import batched_with
from jaxforge.twin import NORMAL, HeatingLine, LineParams

#: Readings nearer than this many segment lengths to either end of the bar are not compared (the twin's
#: bar ends are sharp, a real bar's are not, and a reading at the very end may be of the gap).
END_MARGIN_SEGMENTS = 1.0


@struct.dataclass
class Replays:
    """Every bar of one or more logs, padded to one length (leading axis: bar)."""

    head: jnp.ndarray  # (bars,) m, head position at the first row
    power: jnp.ndarray  # (bars, periods, zones) W
    displacement: jnp.ndarray  # (bars, periods) m
    mode: jnp.ndarray  # (bars, periods) int32
    reading: jnp.ndarray  # (bars, periods + 1, pyrometers) C at the first row, then after each period (0 where none)
    has_reading: jnp.ndarray  # (bars, periods + 1, pyrometers) bool
    time: jnp.ndarray  # (bars, periods + 1) s, line time of each comparison
    exit: jnp.ndarray  # (bars, pieces) C, logged exit temperature (0 where none)
    has_exit: jnp.ndarray  # (bars, pieces) bool
    bar: np.ndarray = struct.field(pytree_node=False)  # (bars,) bar numbers, for reports
    source: tuple = struct.field(pytree_node=False)  # (bars,) the log each bar comes from

    @property
    def n_bars(self) -> int:
        return int(self.head.shape[0])

    def select(self, index) -> "Replays":
        index = np.asarray(index)
        return jax.tree.map(lambda x: x[index], self).replace(bar=self.bar[index],
                                                             source=tuple(self.source[i] for i in index))


def replays_from_logs(logs, line_speed: float, control_period: float, n_pieces: int,
                      from_time_s: float | None = None) -> Replays:
    """The :class:`Replays` of every bar of ``logs`` (:class:`~jaxforge.twin.linelog.LineLog`), on the host.

    ``from_time_s``: only the bars whose first logged row is at or after this log time (s), e.g. the bars
    after a drift alarm, so that a recalibration sees the line as it is now."""
    bars = []
    for log in logs:
        if log.n_pieces is not None and log.n_pieces != n_pieces:
            raise ValueError(f"{log.source}: {log.n_pieces} pieces per bar, the twin {n_pieces} (segments)")
        order = log.bars
        for k, b in enumerate(order):
            rows = log.rows_of(b)
            if from_time_s is not None and log.time[rows[0]] < from_time_s:
                continue
            nxt = log.rows_of(order[k + 1])[0] if k + 1 < len(order) else None
            bars.append(_bar(log, b, rows, nxt, line_speed, n_pieces))
    if not bars:
        raise ValueError("no bars in the logs" + ("" if from_time_s is None else
                                                  f" that entered at or after {from_time_s:g} s (--from-time)"))
    n = max(len(b["power"]) for b in bars)
    n_z = bars[0]["power"].shape[1]

    def pad(x, length, fill=0.0):
        out = np.full((length,) + x.shape[1:], fill, x.dtype)
        out[:len(x)] = x
        return out

    stack = lambda key, length, fill=0.0: np.stack([pad(b[key], length, fill) for b in bars])  # noqa: E731
    return Replays(
        head=jnp.asarray(np.asarray([b["head"] for b in bars], np.float32)),
        power=jnp.asarray(stack("power", n).astype(np.float32).reshape(len(bars), n, n_z)),
        displacement=jnp.asarray(stack("displacement", n).astype(np.float32)),
        mode=jnp.asarray(stack("mode", n, NORMAL).astype(np.int32)),
        reading=jnp.asarray(np.nan_to_num(stack("reading", n + 1)).astype(np.float32)),
        has_reading=jnp.asarray(stack("has_reading", n + 1, False).astype(bool)),
        time=jnp.asarray(stack("time", n + 1, np.nan).astype(np.float32)),
        exit=jnp.asarray(np.nan_to_num(np.stack([b["exit"] for b in bars])).astype(np.float32)),
        has_exit=jnp.asarray(np.stack([np.isfinite(b["exit"]) for b in bars])),
        bar=np.asarray([b["bar"] for b in bars]), source=tuple(b["source"] for b in bars))


def _bar(log, bar, rows, next_row, line_speed, n_pieces) -> dict:
    periods = log.periods(rows)
    power, disp, mode, reading, has, time = [], [], [], [log.pyrometer[rows[0]]], [], [log.time[rows[0]]]
    has.append(np.isfinite(log.pyrometer[rows[0]]))
    n_p = log.pyrometer.shape[1]
    for prev, row, k in zip(rows[:-1], rows[1:], periods[1:]):
        step = (log.head[row] - log.head[prev]) / k
        for j in range(k):  # missed cycles: whole periods with the row's powers, readings only at the row
            power.append(log.power[row])
            disp.append(step)
            mode.append(log.mode[row])
            last = j == k - 1
            reading.append(log.pyrometer[row] if last else np.full(n_p, np.nan))
            has.append(np.isfinite(log.pyrometer[row]) if last else np.zeros(n_p, bool))
            time.append(log.time[prev] + (j + 1) * log.control_period)
    if next_row is not None:  # the period in which the bar leaves the line
        k = int(max(1, round((log.time[next_row] - log.time[rows[-1]]) / log.control_period)))
        for j in range(k):
            power.append(log.power[next_row])
            disp.append(line_speed * log.control_period)
            mode.append(NORMAL)
            reading.append(np.full(n_p, np.nan))
            has.append(np.zeros(n_p, bool))
            time.append(log.time[rows[-1]] + (j + 1) * log.control_period)
    exits = log.pieces.get(bar, np.full(n_pieces, np.nan)) if log.pieces else np.full(n_pieces, np.nan)
    return dict(head=float(log.head[rows[0]]), power=np.asarray(power, np.float64).reshape(-1, log.power.shape[1]),
                displacement=np.asarray(disp, np.float64), mode=np.asarray(mode, np.int64),
                reading=np.asarray(reading, np.float64), has_reading=np.asarray(has, bool),
                time=np.asarray(time, np.float64), exit=np.asarray(exits, np.float64), bar=bar, source=log.source)


class Prediction(struct.PyTreeNode):
    """What the twin says the line saw, shapes as :class:`Replays`."""

    pyrometer: jnp.ndarray  # (bars, periods + 1, pyrometers) C
    compare: jnp.ndarray  # (bars, periods + 1, pyrometers) bool: a logged reading of a bar well under it
    position: jnp.ndarray  # (bars, periods + 1, pyrometers) m along the bar of the segment it saw
    exit: jnp.ndarray  # (bars, pieces) C
    sheared: jnp.ndarray  # (bars, pieces) bool: the piece passed the shear in the replay


def entry_basis(n_segments: int, n_modes: int):
    """(n_modes, n_segments): the entry profile's shapes at the segment centres (u = 0 at the tail)."""
    u = (np.arange(n_segments) + 0.5) / n_segments
    rows = [np.ones_like(u), u - 0.5] + [np.cos(k * np.pi * u) for k in range(2, n_modes)]
    return jnp.asarray(np.stack(rows[:n_modes]), jnp.float32)


def entry_profile(params: LineParams, n_segments: int, entry):
    """(n_segments,) C: the bar as it enters, ``ambient + entry @ entry_basis`` (``entry``: (n_modes,) K; with
    two modes ``ambient + offset + gradient * (u - 1/2)``, as the env's stock profile)."""
    entry = jnp.asarray(entry)
    return params.ambient_temperature + entry @ entry_basis(n_segments, entry.shape[-1])


def replay_bar(line: HeatingLine, params: LineParams, bar: Replays, entry) -> Prediction:
    """One bar (a :class:`Replays` without the leading axis) through the twin with measured movement, from
    the entry profile ``entry`` ((n_modes,) K, :func:`entry_profile`; on rings uniform over each segment's rings).
    The pyrometers and the exits are the surface (``HeatingLine.temperature``, ``exit_temperature``)."""
    n = line.config.n_segments
    start = line.initial_state(params, entry_profile(params, n, entry)[None], head_position=bar.head)
    margin = END_MARGIN_SEGMENTS * line.segment_length(params)
    pos = params.pyrometer_position

    def view(state):
        t = line.temperature(params, state)[0]
        seen, present, i = line.pyrometer_view(params, state.tail[0], t, state.sheared[0])
        along = pos - state.tail[0]
        inner = (along > margin) & (along < params.bar_length - margin)
        return seen, present & inner, along

    def period(state, x):
        power, disp, mode = x
        state, _ = line.step_measured(params, state, power, disp, mode)
        return state, view(state)

    start = batched_with(start, params, bar, entry)  # vmapped over bars: the body traced once
    final, (seen, compare, along) = jax.lax.scan(period, start, (bar.power, bar.displacement, bar.mode))
    seen0, compare0, along0 = view(start)
    cat = lambda a, b: jnp.concatenate([a[None], b])  # noqa: E731
    return Prediction(pyrometer=cat(seen0, seen), compare=cat(compare0, compare) & bar.has_reading,
                      position=cat(along0, along), exit=final.exit_temperature[0], sheared=final.sheared[0])


def replay(line: HeatingLine, params: LineParams, bars: Replays, entry) -> Prediction:
    """Every bar (``entry``: (bars, n_modes) K, their entry profiles)."""
    return jax.vmap(lambda b, e: replay_bar(line, params, b, e))(bars, entry)
