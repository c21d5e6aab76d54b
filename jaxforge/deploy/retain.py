"""The twin PLC's retentive memory (``serve-twin --retain FILE``): what a line's PLC keeps through a restart,
in one SQLite database (standard library, WAL journal).

A real PLC keeps its counters and its production data in retentive memory; a controller that was away (a
restart, a lost connection) reads the last bars back from it.  Here:

* ``state``: the cycle counter, the line time and the bar in the heater, committed at the end of every
  control period; a restarted PLC continues the cycle count and the line time, so a controller's record
  continues across the restart (line time never goes back, no cycle number twice).
* ``bars``/``pieces``: every bar that left the line, with its pieces' exit temperatures (cutting order, as
  the controller's record has them), committed in the period it finished, before the period is published: a
  bar a client has seen finish is in the memory.  The bar that was in the heater when the PLC died never
  finished: a restarted PLC starts a new bar with the next number and records that one as ``lost``.
* ``writes``: the lease holder's accepted setpoint requests (the PLC's cycle when it arrived, the
  heartbeat, the controller), committed with the period's state: an audit trail of who drove the line.

One PLC per memory (:class:`jaxforge.deploy.sqlite.LockedDatabase`: an exclusive ``flock`` on ``<file>.lock``).
The memory belongs to one line (its summary is stored and checked on open) and one bar length in segments.
"""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

import numpy as np

from jaxforge.deploy.sqlite import LockedDatabase


class RetainError(RuntimeError):
    """The retentive memory cannot be used (another PLC has it, or it is another line's)."""


class RetainedMemory(LockedDatabase):
    """The PLC's retentive memory in SQLite (see the module's doc)."""

    def __init__(self, path, line_summary: str, n_pieces: int):
        self.n_pieces = int(n_pieces)
        super().__init__(path, lambda holder: RetainError(
            f"retentive memory {path} is held by another PLC (pid {holder})"))
        with self.db:
            self.db.execute("BEGIN IMMEDIATE")
            self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self.db.execute("CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value REAL)")
            self.db.execute("CREATE TABLE IF NOT EXISTS bars (bar INTEGER PRIMARY KEY, time_s REAL, outcome TEXT)")
            self.db.execute("CREATE TABLE IF NOT EXISTS pieces (bar INTEGER, piece INTEGER, exit_temperature_c REAL, "
                            "PRIMARY KEY (bar, piece))")
            self.db.execute("CREATE TABLE IF NOT EXISTS writes (cycle INTEGER, heartbeat INTEGER, controller TEXT)")
            found = dict(self.db.execute("SELECT key, value FROM meta").fetchall())
            if not found:
                self.db.execute("INSERT INTO meta VALUES ('line', ?), ('pieces', ?)", (line_summary, str(n_pieces)))
        if found and (found.get("line") != line_summary or int(found.get("pieces", -1)) != self.n_pieces):
            self.close()
            raise RetainError(f"retentive memory {self.path} is of another line ({found.get('line')}, "
                               f"{found.get('pieces')} pieces a bar), not {line_summary} with {n_pieces}: give the "
                               f"PLC a new --retain file")

    def restore(self):
        """``(cycle, time_s, bar)`` to start from (``None`` for a new memory).  The bar that was in the heater
        at the last commit is recorded as lost and the returned bar is the next one."""
        state = dict(self.db.execute("SELECT key, value FROM state").fetchall())
        if not state:
            return None
        cycle, time_s, bar = int(state["cycle"]), float(state["time_s"]), int(state["bar"])
        with self.db:
            self.db.execute("BEGIN")
            self.db.execute("INSERT OR IGNORE INTO bars VALUES (?, ?, 'lost: in the heater when the PLC stopped')",
                            (bar, time_s))
            self.db.execute("INSERT OR REPLACE INTO state VALUES ('bar', ?)", (bar + 1,))
        return cycle, time_s, bar + 1

    def recent(self, n: int) -> list:
        """The last ``n`` finished bars, oldest first: ``[(bar, exit temperatures in segment order), ...]``."""
        bars = [b for (b,) in self.db.execute("SELECT bar FROM bars WHERE outcome='finished' ORDER BY bar DESC "
                                              "LIMIT ?", (int(n),))]
        return [(b, self.exits(b)) for b in reversed(bars)]

    def exits(self, bar: int) -> np.ndarray:
        """A finished bar's exit temperatures in segment order (the twin's, tail first)."""
        rows = self.db.execute("SELECT exit_temperature_c FROM pieces WHERE bar=? ORDER BY piece", (int(bar),))
        return np.asarray([t for (t,) in rows], np.float64)[::-1]

    def commit(self, cycle: int, time_s: float, bar: int, finished=None, writes=()):
        """The period's state, with ``finished = (bar, exit temperatures in segment order)`` when a bar left the
        line in it and the lease holder's ``writes`` (``(cycle, heartbeat, controller)``), in one transaction."""
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("INSERT OR REPLACE INTO state VALUES (?, ?)",
                                (("cycle", int(cycle)), ("time_s", float(time_s)), ("bar", int(bar))))
            if finished is not None:
                b, exits = int(finished[0]), np.asarray(finished[1], np.float64)
                self.db.execute("INSERT OR REPLACE INTO bars VALUES (?, ?, 'finished')", (b, float(time_s)))
                self.db.executemany("INSERT OR REPLACE INTO pieces VALUES (?, ?, ?)",
                                    [(b, k, float(t) if math.isfinite(t) else None)
                                     for k, t in enumerate(exits[::-1])])
            self.db.executemany("INSERT INTO writes VALUES (?, ?, ?)", list(writes))


def read_memory(path) -> dict:
    """A retentive memory read without taking it (another PLC may be running on it): ``{"finished": {bar:
    exit temperatures in cutting order}, "lost": [bars], "writes": [(cycle, heartbeat, controller)], "state":
    {...}}`` (for a check of a controller's record against what the line did, bench/soak_deploy.py)."""
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True, timeout=5.0)
    try:
        db.execute("BEGIN")
        finished, lost = {}, []
        for b, outcome in db.execute("SELECT bar, outcome FROM bars ORDER BY bar"):
            if outcome == "finished":
                finished[int(b)] = [t for (t,) in db.execute(
                    "SELECT exit_temperature_c FROM pieces WHERE bar=? ORDER BY piece", (b,))]
            else:
                lost.append(int(b))
        writes = [(int(c), int(h), str(w)) for c, h, w in db.execute("SELECT cycle, heartbeat, controller FROM writes")]
        state = dict(db.execute("SELECT key, value FROM state").fetchall())
        db.execute("COMMIT")
    finally:
        db.close()
    return {"finished": finished, "lost": lost, "writes": writes, "state": state}
