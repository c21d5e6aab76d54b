"""An SQLite database that one process at a time holds: the controller's record (:mod:`jaxforge.deploy.record`)
and the PLC's retentive memory (:mod:`jaxforge.deploy.retain`).

WAL journal with ``synchronous=NORMAL`` (a committed transaction survives a killed process; a power cut may
lose the last commits, never corrupt the file), autocommit off (every write is an explicit transaction), and
an exclusive ``flock`` on ``<file>.lock`` that holds the owner's pid, released by the system when the process
dies whatever the way.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
from pathlib import Path


class LockedDatabase:
    """Open ``path`` for this process alone (``refused(holder_pid) -> Exception`` if another has it)."""

    def __init__(self, path, refused):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.path.with_name(self.path.name + ".lock"), "a+")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.seek(0)
            holder = self._lock.read().strip() or "?"
            self._lock.close()
            raise refused(holder) from None
        self._lock.seek(0)
        self._lock.truncate()
        self._lock.write(str(os.getpid()))
        self._lock.flush()
        self.db = sqlite3.connect(self.path, isolation_level=None, timeout=5.0)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")

    def _before_close(self) -> None:
        """What a subclass writes last (the record's staged pieces)."""

    def close(self):
        if getattr(self, "db", None) is not None:
            self._before_close()
            self.db.close()
            self.db = None
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def __del__(self):  # noqa: D105 - the lock goes with the object (and with the process, whatever happens)
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
