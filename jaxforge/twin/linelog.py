"""The line's log: what a line records every control period and for every piece, in two CSV files.

The edge controller writes it (``control --log FILE``); a plant historian's export converts into it
(docs/line-log.md); ``python -m jaxforge.calibrate`` reads it to fit the twin to the line.

``FILE`` (one row per control period, in line order)::

    time_s, bar, mode, head_position_m, zone_power_<k>_w (k = 1..zones), pyrometer_<j>_c (j = 1..pyrometers)

* ``time_s``: line time at the end of the period, s, strictly increasing; consecutive rows are whole control
  periods apart (a gap of several periods is cycles the logger missed);
* ``bar``: the bar in the heater (an integer, never decreasing);
* ``mode``: ``normal``, ``warm hold`` or ``stopped`` (or the codes 0, 1, 2);
* ``head_position_m``: where the bar's head is, m from the line entry, at ``time_s``;
* ``zone_power_<k>_w``: the power zone k applied over the period that ends at ``time_s``, W (every zone, the
  fixed ones too);
* ``pyrometer_<j>_c``: what pyrometer j read at ``time_s``, C; empty or ``nan`` for no reading.

Any other column (the controller's own: its model, the estimate's spread, latency, status) is kept in the
file and ignored here.

``FILE.pieces.csv`` (one row per piece past the shear): ``bar, piece, exit_temperature_c``; pieces are
numbered in the order they are cut, 0 the head end of the bar.  A bar is one from the first to the last bar
of the cycle log (a bar in between may have no cycles: it passed while the controller was restarting).  (Inside jaxforge a bar's arrays run from
its tail to its head, as the twin's segments do: :attr:`LineLog.pieces` and :meth:`LogWriter.pieces` use
that order and convert.)

A log that is not a valid log of the line is refused with :class:`LogFileError` naming the file, the row
(the line number in the file, the header is row 1) and the column, and saying what is allowed.  This module
is plain data: it imports nothing from JAX.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

MODES = {"normal": 0, "warm hold": 1, "stopped": 2}
TEMPERATURE_RANGE_C = (-50.0, 1500.0)
PIECE_FIELDS = ("bar", "piece", "exit_temperature_c")
#: Relative tolerance on a time step being a whole number of control periods.
PERIOD_TOLERANCE = 0.02


class LogFileError(ValueError):
    """A log that is not a valid log of the line (the message names the file, row and column)."""


def cycle_fields(line) -> tuple:
    """The required columns of the per-period log of a line description."""
    return (("time_s", "bar", "mode", "head_position_m")
            + tuple(f"zone_power_{k + 1}_w" for k in range(line.n_zones))
            + tuple(f"pyrometer_{j + 1}_c" for j in range(line.n_pyrometers)))


#: K above the ambient temperature: a reading this hot is of a bar.
HOT_READING_K = 100.0
#: Hot readings behind the logged bar's tail in one row that make it a row of several bars: one could be a stuck
#: pyrometer still showing the bar that passed it (the faulty-sensor model sticks for about 6 periods).
OTHER_BAR_READINGS = 3


def one_bar_at_a_time(log: "LineLog", line) -> None:
    """:class:`LogFileError` unless every row has one bar in the heater: ``OTHER_BAR_READINGS`` hot readings
    (``HOT_READING_K`` above ambient) in one row at pyrometers behind the logged bar's tail (by more than half a
    metre and a period's travel) are of other bars, so the log is one of continuous production (bars end to end),
    which a one-bar replay (the calibration's) would read as nonsense."""
    pos = np.asarray(line.pyrometer_positions(), np.float64)
    tail = log.head - line.bar_length
    behind = 0.5 + line.line_speed * log.control_period
    hot = np.isfinite(log.pyrometer) & (log.pyrometer > line.ambient_temperature + HOT_READING_K)
    other = hot & (pos[None, :] < tail[:, None] - behind)
    rows = np.flatnonzero(other.sum(axis=1) >= OTHER_BAR_READINGS)
    if rows.size:
        i = rows[0]
        js = np.flatnonzero(other[i])
        row = int(log.file_rows[i]) if log.file_rows is not None else None
        _fail(log.source, row, f"pyrometer_{js[0] + 1}_c",
              f"{len(js)} pyrometers (from {pos[js[0]]:.2f} m, {log.pyrometer[i, js[0]]:.0f} C) read a bar behind bar "
              f"{int(log.bar[i])}'s tail ({tail[i]:.2f} m): other bars are in the heater, a log of continuous "
              f"production; the calibration replays one bar at a time (a log of single bars: docs/line-log.md)")


def pieces_path(path) -> Path:
    """The pieces file beside a cycle log: ``run.csv`` -> ``run.pieces.csv``."""
    path = Path(path)
    return path.with_suffix(".pieces.csv")


@dataclasses.dataclass(frozen=True)
class LineLog:
    """A validated log: arrays over its rows (SI units, C), and the exit temperatures of each bar's pieces."""

    source: str
    time: np.ndarray  # (rows,) s
    bar: np.ndarray  # (rows,) int
    mode: np.ndarray  # (rows,) int: 0 normal, 1 warm hold, 2 stopped
    head: np.ndarray  # (rows,) m
    power: np.ndarray  # (rows, zones) W, over the period ending at the row
    pyrometer: np.ndarray  # (rows, pyrometers) C, NaN: no reading
    pieces: dict  # bar -> (pieces,) C, exit temperature of each piece in segment order, tail first (NaN: not logged)
    control_period: float  # s
    file_rows: np.ndarray | None = None  # (rows,) each row's line number in the file (the header is row 1)

    @property
    def bars(self) -> list:
        """The bars with rows in the log, in order."""
        return [int(b) for b in np.unique(self.bar)]

    @property
    def n_pieces(self) -> int | None:
        """Pieces per bar (None when the log has no piece rows)."""
        return len(next(iter(self.pieces.values()))) if self.pieces else None

    def rows_of(self, bar: int) -> np.ndarray:
        return np.flatnonzero(self.bar == bar)

    def periods(self, rows) -> np.ndarray:
        """Whole control periods from each of ``rows`` to the row before it (1 = no cycle missed)."""
        rows = np.asarray(rows)
        dt = np.diff(self.time[rows], prepend=self.time[rows[0]] - self.control_period)
        return np.maximum(1, np.rint(dt / self.control_period)).astype(int)


def _fail(source, row, column, message):
    where = f"{source}" + (f", row {row}" if row is not None else "") + (f", column {column!r}" if column else "")
    raise LogFileError(f"{where}: {message}")


def _factor_hint(value, low, high) -> str:
    for factor, unit in ((1e-3, "1000 too large"), (1e3, "1000 too small")):
        if low <= value * factor <= high and value != 0:
            return f" (off by a factor of 1000? {value:g} looks {unit})"
    return ""


def _number(source, row, column, text, allow_missing=False):
    text = text.strip()
    if text == "" or text.lower() == "nan":
        if allow_missing:
            return math.nan
        _fail(source, row, column, f"must be a finite number, got {text!r}")
    try:
        value = float(text)
    except ValueError:
        _fail(source, row, column, f"must be a number, got {text!r}")
    if not math.isfinite(value):
        if allow_missing and math.isnan(value):
            return math.nan
        _fail(source, row, column, f"must be a finite number, got {text!r}")
    return value


def _read_csv(path: Path, required: tuple):
    if not path.is_file():
        raise LogFileError(f"log file {path} does not exist")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or not any(c.strip() for c in rows[0]):
        raise LogFileError(f"{path}: empty file (row 1 must be the header: {', '.join(required)})")
    header = [c.strip() for c in rows[0]]
    duplicated = sorted({c for c in header if header.count(c) > 1})
    if duplicated:
        _fail(path, 1, None, f"duplicated column(s) {duplicated}")
    missing = [c for c in required if c not in header]
    if missing:
        _fail(path, 1, None, f"missing column(s) {missing}; a log of this line has {', '.join(required)}")
    index = {c: header.index(c) for c in required}
    body = []
    for n, cells in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in cells):
            continue  # a blank line
        if len(cells) != len(header):
            _fail(path, n, None, f"has {len(cells)} cells, the header {len(header)}")
        body.append((n, cells))
    return index, body


def read_log(path, line, pieces=None) -> LineLog:
    """Read and validate a cycle log and its pieces file (default: :func:`pieces_path`; it may be absent)
    against a line description."""
    path = Path(path)
    fields = cycle_fields(line)
    index, body = _read_csv(path, fields)
    if not body:
        _fail(path, None, None, "has a header but no rows")
    n_z, n_p = line.n_zones, line.n_pyrometers
    max_power = line.zone_max_power
    period = float(line.control_period)
    head_lo, head_hi = -line.bar_length, line.line_length + line.bar_length
    t_lo, t_hi = TEMPERATURE_RANGE_C
    time_s, bars, modes, head = (np.empty(len(body)) for _ in range(4))
    power, pyro = np.empty((len(body), n_z)), np.empty((len(body), n_p))
    for i, (row, cells) in enumerate(body):
        get = lambda c: cells[index[c]]  # noqa: E731
        time_s[i] = _number(path, row, "time_s", get("time_s"))
        b = _number(path, row, "bar", get("bar"))
        if b < 0 or b != int(b):
            _fail(path, row, "bar", f"must be an integer >= 0, got {get('bar')!r}")
        bars[i] = b
        mode = get("mode").strip()
        if mode in MODES:
            modes[i] = MODES[mode]
        elif mode in ("0", "1", "2"):
            modes[i] = int(mode)
        else:
            _fail(path, row, "mode", f"must be one of {sorted(MODES)} (or 0, 1, 2), got {mode!r}")
        head[i] = _number(path, row, "head_position_m", get("head_position_m"))
        if not head_lo <= head[i] <= head_hi:
            _fail(path, row, "head_position_m", f"must be in [{head_lo:g}, {head_hi:g}] m (the line is "
                  f"{line.line_length:g} m), got {head[i]:g}{_factor_hint(head[i], head_lo, head_hi)}")
        for k in range(n_z):
            col = f"zone_power_{k + 1}_w"
            p = _number(path, row, col, get(col))
            if not 0.0 <= p <= max_power[k] * 1.001:
                _fail(path, row, col, f"must be in [0, {max_power[k]:g}] W ({line.zones[k].name}'s maximum), "
                      f"got {p:g}{_factor_hint(p, 0.0, max_power[k])}")
            power[i, k] = p
        for j in range(n_p):
            col = f"pyrometer_{j + 1}_c"
            t = _number(path, row, col, get(col), allow_missing=True)
            if math.isfinite(t) and not t_lo <= t <= t_hi:
                _fail(path, row, col, f"must be in [{t_lo:g}, {t_hi:g}] C, or empty for no reading, got "
                      f"{t:g}{_factor_hint(t, t_lo, t_hi)}")
            pyro[i, j] = t
    rows = [r for r, _ in body]
    for i in range(1, len(body)):
        dt = time_s[i] - time_s[i - 1]
        if dt <= 0:
            _fail(path, rows[i], "time_s", f"must increase from row to row, got {time_s[i]:g} after "
                  f"{time_s[i - 1]:g} (row {rows[i - 1]})")
        periods = dt / period
        if abs(periods - round(periods)) > PERIOD_TOLERANCE * max(1.0, round(periods)) or round(periods) < 1:
            _fail(path, rows[i], "time_s", f"must be a whole number of control periods ({period:g} s, the line "
                  f"file's) after the row before, got a step of {dt:g} s{_factor_hint(dt, period, 100 * period)}")
        if bars[i] < bars[i - 1]:
            _fail(path, rows[i], "bar", f"must not decrease, got {int(bars[i])} after {int(bars[i - 1])}")
        if bars[i] == bars[i - 1]:
            reach = max(line.line_speed, line.hold_speed) * dt * 1.5 + 1e-6
            if abs(head[i] - head[i - 1]) > reach:
                _fail(path, rows[i], "head_position_m", f"moved {head[i] - head[i - 1]:+g} m in {dt:g} s, more "
                      f"than the line can ({reach:.3g} m at {max(line.line_speed, line.hold_speed):g} m/s)"
                      f"{_factor_hint(head[i] - head[i - 1], -reach, reach)}")
    # Pyrometers that read in the wrong unit all the time (K, mK) show up as a whole column out of range
    # above; powers logged in kW fit inside [0, P_max] and show up here: a column never above P_max / 1000.
    for k in range(n_z):
        col = power[:, k]
        if np.max(col) > 0 and np.max(col) <= max_power[k] / 1000.0 and line.recipe_power[k] > max_power[k] / 1000:
            _fail(path, None, f"zone_power_{k + 1}_w", f"never exceeds {np.max(col):g} W, a thousandth of "
                  f"{line.zones[k].name}'s maximum {max_power[k]:g} W: the column looks like kW or MW (powers are "
                  f"in W)")
    log = LineLog(source=str(path), time=time_s, bar=bars.astype(np.int64), mode=modes.astype(np.int64), head=head,
                  power=power, pyrometer=pyro, pieces={}, control_period=period, file_rows=np.asarray(rows))
    ppath = Path(pieces) if pieces is not None else pieces_path(path)
    if pieces is None and not ppath.is_file():
        return log
    return dataclasses.replace(log, pieces=_read_pieces(ppath, set(log.bars)))


def _read_pieces(path: Path, bars: set) -> dict:
    index, body = _read_csv(path, PIECE_FIELDS)
    t_lo, t_hi = TEMPERATURE_RANGE_C
    out: dict = {}
    for row, cells in body:
        b = _number(path, row, "bar", cells[index["bar"]])
        # A bar between two logged ones passed while no cycle was logged (a controller restart); its pieces
        # are known from the PLC's history of finished bars.
        if b != int(b) or not min(bars) <= int(b) <= max(bars):
            _fail(path, row, "bar", f"must be a bar of the cycle log ({min(bars)}..{max(bars)}), got "
                  f"{cells[index['bar']]!r}")
        p = _number(path, row, "piece", cells[index["piece"]])
        if p < 0 or p != int(p):
            _fail(path, row, "piece", f"must be an integer >= 0, got {cells[index['piece']]!r}")
        t = _number(path, row, "exit_temperature_c", cells[index["exit_temperature_c"]])
        if not t_lo <= t <= t_hi:
            _fail(path, row, "exit_temperature_c", f"must be in [{t_lo:g}, {t_hi:g}] C, got {t:g}"
                  f"{_factor_hint(t, t_lo, t_hi)}")
        pieces = out.setdefault(int(b), {})
        if int(p) in pieces:
            _fail(path, row, "piece", f"piece {int(p)} of bar {int(b)} is logged twice")
        pieces[int(p)] = t
    if not out:
        return {}
    n = max(max(p) for p in out.values()) + 1
    result = {}
    for b, pieces in sorted(out.items()):
        exits = np.full(n, np.nan)
        exits[n - 1 - np.asarray(list(pieces))] = list(pieces.values())  # cutting order -> segment order
        result[b] = exits
    return result


class LogWriter:
    """Appends rows to a line log (and its pieces file), with the controller's own columns after the line's.

    An existing file with the same header is continued, never emptied (a restarted controller keeps the
    rows it logged before); one with another header is refused, so two different logs never share a file.
    """

    def __init__(self, path, line, extra_fields: tuple = ()):
        self.path, self.line = Path(path), line
        self.fields = cycle_fields(line) + tuple(f for f in extra_fields if f not in cycle_fields(line))
        self.pieces_path = pieces_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for p, header in ((self.path, self.fields), (self.pieces_path, PIECE_FIELDS)):
            if p.is_file() and p.stat().st_size > 0:
                with open(p, newline="") as fh:
                    found = tuple(c.strip() for c in next(csv.reader(fh), []))
                if found != tuple(header):
                    raise LogFileError(f"{p}: an existing log with other columns ({len(found)}: "
                                       f"{', '.join(found[:6])}, ...); give a new log file")
            else:
                with open(p, "w", newline="") as fh:
                    csv.writer(fh).writerow(header)

    def row(self, time_s, bar, mode, head_position, zone_power, pyrometers, **extra):
        """One control period: ``zone_power`` (W, every zone, over the period), ``pyrometers`` (C, NaN: none)."""
        mode = mode if isinstance(mode, str) else {v: k for k, v in MODES.items()}[int(mode)]
        cells = [f"{float(time_s):.3f}", int(bar), mode, f"{float(head_position):.4f}"]
        cells += [f"{float(p):.1f}" for p in zone_power]
        cells += ["" if not math.isfinite(float(t)) else f"{float(t):.2f}" for t in pyrometers]
        cells += [extra.get(f, "") for f in self.fields[len(cells):]]
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow(cells)

    def pieces(self, bar, exit_temperatures):
        """The exit temperature of each piece of a finished bar, in segment order (tail first, as the twin's
        ``exit_temperature``); written in cutting order, head first.  Non-finite ones are not written."""
        exits = np.asarray(exit_temperatures, np.float64)[::-1]
        with open(self.pieces_path, "a", newline="") as fh:
            w = csv.writer(fh)
            for k, t in enumerate(exits):
                if math.isfinite(t):
                    w.writerow([int(bar), k, f"{t:.3f}"])
