"""The edge controller's record: cycles, pieces and events in one SQLite database (standard library), so that
nothing is lost on a crash (docs/deployment.md, "The record").

* WAL journal, ``synchronous=NORMAL``: a committed transaction survives a killed process (kill -9); a power
  cut may lose the last commits, never corrupt the file.  Each control cycle is one transaction (its row and,
  when a bar has just finished, that bar's pieces; from a PLC that publishes its last bars, ``RecentBars``,
  the new bars' pieces in one transaction after the row), so a kill loses at most the cycle in flight, and
  a restarted controller records the bars that finished meanwhile from the PLC's history.
* A restarted controller continues the record: it reads the last line time and bar back and skips what is
  there already (``time_s`` is unique, a bar's pieces are written once: ``(bar, piece)`` is the key).
* One writer: an exclusive lock (``flock``) on ``<record>.lock``, held while the record is open and released
  by the system when the process dies; a second process is refused with the holder's pid.
* ``python -m jaxforge.deploy export RECORD --out FILE.csv`` writes the line log (jaxforge.twin.linelog:
  ``FILE.csv``, ``FILE.pieces.csv``) and ``FILE.events.csv``, what ``python -m jaxforge.calibrate`` reads.

Tables: ``cycles`` (the line log's columns, then the controller's, as text cells exactly as the CSV has
them; ``time_s`` a number and unique), ``pieces (bar, piece, exit_temperature_c)`` in cutting order,
``events (id, wall_time, cycle, event)``, ``meta (key, value)`` (the columns, the line, and ``controller``: the
runs that drive it, as JSON, for the operator screen).
"""

from __future__ import annotations

import csv
import json
import math
import sqlite3
import time
from pathlib import Path

import numpy as np

from jaxforge.deploy.sqlite import LockedDatabase
from jaxforge.twin.linelog import MODES, PIECE_FIELDS, TEMPERATURE_RANGE_C, LogFileError, cycle_fields

EVENT_FIELDS = ("wall_time", "cycle", "event")


class RecordLocked(RuntimeError):
    """Another process has the record open."""


def refusal(plant, m: dict, last_time: float, last_bar: int) -> str:
    """Why the measurements ``m`` cannot be a row of the line log after ``last_time``/``last_bar`` ("" if
    they can): incomplete, line time not after the last row, bar going back, unknown mode, position or
    powers out of range."""
    try:
        t, bar, head = float(m["SimTime"]), int(m["BarNumber"]), float(m["HeadPosition"])
        power = np.asarray(m["ZonePower"], np.float64)
    except (KeyError, TypeError, ValueError) as err:
        return f"measurements incomplete ({type(err).__name__}: {err})"
    if not np.isfinite(t) or t <= last_time:
        return (f"line time {t:g} s not after the last logged {last_time:g} s (a restarted PLC: give control a new "
                f"record)")
    if bar < max(last_bar, 0):
        return f"bar {bar} after bar {last_bar} (a restarted PLC: give control a new record)"
    if m.get("Mode") not in MODES:
        return f"mode {m.get('Mode')!r} is none of {sorted(MODES)}"
    if not (np.isfinite(head) and -plant.bar_length <= head <= plant.line_length + plant.bar_length):
        return (f"head position {head:g} m outside [{-plant.bar_length:g}, "
                f"{plant.line_length + plant.bar_length:g}] m")
    if power.shape != (plant.n_zones,) or not np.all(np.isfinite(power)) or np.any(power < 0) or np.any(
            power > plant.zone_max_power * 1.001):
        return f"zone powers {power.tolist()} W not {plant.n_zones} values in [0, P_max]"
    return ""


def line_cells(m: dict) -> list:
    """The line log's cells of a cycle, formatted as ``jaxforge.twin.linelog.LogWriter`` writes them; an
    implausible pyrometer reading (outside [-50, 1500] C, which the estimator rejects) is no reading."""
    lo, hi = TEMPERATURE_RANGE_C
    cells = [f"{float(m['SimTime']):.3f}", int(m["BarNumber"]), m["Mode"], f"{float(m['HeadPosition']):.4f}"]
    cells += [f"{float(p):.1f}" for p in m["ZonePower"]]
    cells += [f"{t:.2f}" if math.isfinite(t) and lo <= t <= hi else ""
              for t in np.asarray(m["PyrometerTemperature"], np.float64)]
    return cells


class Record(LockedDatabase):
    """The controller's record in SQLite (see the module's doc); the interface of the CSV log
    (:class:`jaxforge.deploy.edge.ControllerLog`): ``row``, ``pieces``, ``event``, ``commit``, ``last_time``,
    ``last_bar``."""

    def __init__(self, path, plant, extra_fields: tuple):
        self.plant = plant
        self.fields = cycle_fields(plant) + tuple(f for f in extra_fields if f not in cycle_fields(plant))
        self._staged = []  # a finished bar's piece rows, committed with the cycle's row
        super().__init__(path, lambda holder: RecordLocked(
            f"record {path} is open in another process (pid {holder}): one controller writes one record"))
        cols = ", ".join(f'"{f}"' for f in self.fields[1:])
        with self.db:
            self.db.execute("BEGIN IMMEDIATE")
            self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self.db.execute(f'CREATE TABLE IF NOT EXISTS cycles (time_s REAL NOT NULL UNIQUE, {cols})')
            self.db.execute("CREATE TABLE IF NOT EXISTS pieces (bar INTEGER, piece INTEGER, exit_temperature_c REAL, "
                            "PRIMARY KEY (bar, piece))")
            self.db.execute("CREATE TABLE IF NOT EXISTS events (id INTEGER PRIMARY KEY AUTOINCREMENT, wall_time TEXT, "
                            "cycle TEXT, event TEXT)")
            found = self.db.execute("SELECT value FROM meta WHERE key='fields'").fetchone()
            if found is None:
                self.db.execute("INSERT INTO meta VALUES ('fields', ?), ('line', ?)",
                                (json.dumps(self.fields), plant.summary()))
        if found is not None and tuple(json.loads(found[0])) != self.fields:
            self.close()
            raise LogFileError(f"{self.path}: a record with other columns ({', '.join(json.loads(found[0])[:6])}, "
                               f"...); give a new record")
        last = self.db.execute('SELECT time_s, "bar" FROM cycles ORDER BY time_s DESC LIMIT 1').fetchone()
        self.last_time, self.last_bar = (float(last[0]), int(last[1])) if last else (-np.inf, -1)
        self.bars = {int(b) for (b,) in self.db.execute('SELECT DISTINCT "bar" FROM cycles')}
        self.pieces_logged = {int(b) for (b,) in self.db.execute("SELECT DISTINCT bar FROM pieces")}

    def set_meta(self, key: str, value: str) -> None:
        """A ``meta`` entry other than the columns (``controller``: which run is DRL_n, which DRL_wh, for the
        operator screen), committed at once."""
        if key == "fields":
            raise ValueError("meta 'fields' is the record's columns, set when it is made")
        with self.db:
            self.db.execute("BEGIN")
            self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, str(value)))

    def _before_close(self):
        self.commit()

    def commit(self) -> None:
        """The staged pieces in one transaction of their own."""
        if self._staged:
            with self.db:
                self.db.execute("BEGIN")
                self.db.executemany("INSERT OR IGNORE INTO pieces VALUES (?, ?, ?)", self._staged)
            self._staged = []

    def event(self, cycle, text: str):
        """An event, committed at once (with a finished bar's pieces staged before it)."""
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("INSERT OR IGNORE INTO pieces VALUES (?, ?, ?)", self._staged)
            self.db.execute("INSERT INTO events (wall_time, cycle, event) VALUES (?, ?, ?)",
                            (f"{time.time():.3f}", "" if cycle is None else str(cycle), text))
        self._staged = []

    def refusal(self, m: dict) -> str:
        return refusal(self.plant, m, self.last_time, self.last_bar)

    def row(self, m: dict, **extra) -> bool:
        """The cycle's row, in one transaction with the pieces staged in this cycle (False, with an event,
        when the measurements cannot be a line-log row)."""
        why = self.refusal(m)
        if why:
            self.event(m.get("Cycle"), f"cycle not in the line log: {why}; {extra.get('status', '')}")
            return False
        cells = line_cells(m)
        cells += [extra.get(f, "") for f in self.fields[len(cells):]]
        cells[0] = float(cells[0])
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("INSERT OR IGNORE INTO pieces VALUES (?, ?, ?)", self._staged)
            self.db.execute(f"INSERT INTO cycles VALUES ({', '.join('?' * len(cells))})", cells)
        self._staged = []
        self.last_time, self.last_bar = float(m["SimTime"]), int(m["BarNumber"])
        self.bars.add(self.last_bar)
        return True

    def pieces(self, bar: int, exits, from_history: bool = False) -> bool:
        """Stage a finished bar's pieces (segment order, tail first, as the twin's) for the cycle's transaction
        (or :meth:`commit`); False (an event) if the record has them already, or has no cycle of the bar and
        they are not from the PLC's history of finished bars (``RecentBars``: a bar that finished while no
        controller was recording is a real bar all the same)."""
        if bar in self.pieces_logged:
            return False  # a controller before this one recorded them
        if bar not in self.bars and not from_history:
            self.event(None, f"pieces of bar {bar} not recorded: the record has no cycle of that bar")
            return False
        self._staged += [(int(bar), k, float(t)) for k, t in enumerate(np.asarray(exits, np.float64)[::-1])
                         if math.isfinite(t)]
        self.pieces_logged.add(bar)
        return True

    def counts(self) -> dict:
        return {t: self.db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("cycles", "pieces", "events")}


def export(record_path, out_csv) -> dict:
    """The record as the line log (``out_csv``, ``<out>.pieces.csv``: what ``jaxforge.twin.linelog.read_log``
    and the calibration read) and ``<out>.events.csv``.  Reads a record another process may be writing (WAL:
    a consistent snapshot).  Returns the row counts."""
    record_path, out_csv = Path(record_path), Path(out_csv)
    if not record_path.is_file():
        raise FileNotFoundError(f"record {record_path} does not exist")
    db = sqlite3.connect(f"file:{record_path}?mode=ro", uri=True)
    try:
        found = db.execute("SELECT value FROM meta WHERE key='fields'").fetchone()
        if found is None:
            raise ValueError(f"{record_path} is not a jaxforge record (no meta table entry 'fields')")
        fields = json.loads(found[0])
        out_csv.parent.mkdir(parents=True, exist_ok=True)
        db.execute("BEGIN")  # one snapshot for the three files
        n = {}
        with open(out_csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(fields)
            rows = db.execute(f"SELECT {', '.join(f'{chr(34)}{f}{chr(34)}' for f in fields)} FROM cycles "
                              f"ORDER BY time_s").fetchall()
            for r in rows:
                w.writerow([f"{r[0]:.3f}", *("" if c is None else c for c in r[1:])])
            n["cycles"] = len(rows)
        with open(out_csv.with_suffix(".pieces.csv"), "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(PIECE_FIELDS)
            rows = db.execute("SELECT bar, piece, exit_temperature_c FROM pieces ORDER BY bar, piece").fetchall()
            w.writerows((b, k, f"{t:.3f}") for b, k, t in rows)
            n["pieces"] = len(rows)
        with open(out_csv.with_suffix(".events.csv"), "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(EVENT_FIELDS)
            rows = db.execute("SELECT wall_time, cycle, event FROM events ORDER BY id").fetchall()
            w.writerows(rows)
            n["events"] = len(rows)
        db.execute("COMMIT")
    finally:
        db.close()
    return n
