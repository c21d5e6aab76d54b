"""The edge controller's record (jaxforge.deploy.record): SQLite in WAL mode, one transaction per cycle,
continued after a restart, one process at a time, nothing lost but the cycle in flight on kill -9, exported as
the line log that jaxforge.twin.linelog.read_log accepts; a bar is recorded once, only when it finished."""

import csv
import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxforge.deploy.record import Record, RecordLocked, export
from jaxforge.twin import default_line
from jaxforge.twin.linelog import read_log

PLANT = default_line()
EXTRA = ("wall_time", "cycle", "model", "status")
ROOT = Path(__file__).parents[1]


def cycle(k, bar=0, pyro=900.0):
    return {"Cycle": k, "SimTime": 5.0 * k, "BarNumber": bar, "Mode": "normal", "HeadPosition": 0.1 * k - 2.0,
            "ZonePower": list(PLANT.recipe_power), "PyrometerTemperature": [pyro] * PLANT.n_pyrometers}


def test_rows_and_pieces_export_as_a_line_log_and_a_restart_continues_the_record(tmp_path):
    db = tmp_path / "record.sqlite"
    rec = Record(db, PLANT, EXTRA)
    assert rec.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    for k in range(1, 6):
        assert rec.row(cycle(k), cycle=k, status="ok")
    rec.event(5, "something happened")
    rec.close()
    rec = Record(db, PLANT, EXTRA)  # a restarted controller
    assert rec.last_time == 25.0 and rec.last_bar == 0
    assert not rec.row(cycle(5), cycle=5, status="ok")  # the same cycle again: not a second row
    exits = np.linspace(1060.0, 1080.0, 10)
    assert rec.pieces(0, exits) and not rec.pieces(0, exits)  # once
    assert rec.row(cycle(6, bar=1), cycle=6, status="ok")  # the pieces go in with this cycle's transaction
    assert not rec.pieces(7, exits)  # a bar without cycles in the record
    assert rec.counts() == {"cycles": 6, "pieces": 10, "events": 3}
    rec.close()
    counts = export(db, tmp_path / "line.csv")
    assert counts == {"cycles": 6, "pieces": 10, "events": 3}
    log = read_log(tmp_path / "line.csv", PLANT)
    assert len(log.time) == 6 and np.all(np.diff(log.time) == 5.0) and sorted(log.pieces) == [0]
    np.testing.assert_allclose(log.pieces[0], exits, atol=1e-3)
    events = [r["event"] for r in csv.DictReader(open(tmp_path / "line.events.csv"))]
    assert events[0] == "something happened" and "not after the last logged" in events[1]
    # A record of another line (other columns) is refused, naming the file.
    with pytest.raises(ValueError, match="record.sqlite: a record with other columns"):
        Record(db, PLANT, EXTRA + ("latency_ms",))


def test_two_writers_cannot_open_one_record(tmp_path):
    db = tmp_path / "record.sqlite"
    rec = Record(db, PLANT, EXTRA)
    with pytest.raises(RecordLocked, match="open in another process"):
        Record(db, PLANT, EXTRA)
    code = ("import sys; from jaxforge.deploy.record import Record, RecordLocked; from jaxforge.twin import default_line\n"
            "try:\n    Record(sys.argv[1], default_line(), ('wall_time', 'cycle', 'model', 'status'))\n"
            "except RecordLocked as err:\n    print(err); sys.exit(3)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(db)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3 and "pid" in proc.stdout, proc.stderr[-2000:]
    rec.close()
    Record(db, PLANT, EXTRA).close()  # free again


WRITER = """
import sys
from jaxforge.deploy.record import Record
from jaxforge.twin import default_line
plant = default_line()
rec = Record(sys.argv[1], plant, ('wall_time', 'cycle', 'model', 'status'))
k = int(rec.last_time // 5) if rec.last_time > 0 else 0
while True:
    k += 1
    bar = k // 40
    if k % 40 == 0:
        rec.pieces(bar - 1, [1070.0] * 10)
    rec.row({"Cycle": k, "SimTime": 5.0 * k, "BarNumber": bar, "Mode": "normal", "HeadPosition": 1.0,
             "ZonePower": list(plant.recipe_power), "PyrometerTemperature": [900.0] * plant.n_pyrometers},
            cycle=k, status="ok")
    print(k, flush=True)
"""


def test_kill_9_loses_at_most_the_cycle_in_flight(tmp_path):
    """A writer killed at three moments: every cycle it reported committed is there, once; no row is torn;
    the record goes on from the last cycle; every finished bar's pieces are in, once."""
    db = tmp_path / "record.sqlite"
    rng = np.random.default_rng(0)
    reported = 0
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        target = reported + int(rng.integers(30, 90))
        for line in proc.stdout:
            reported = int(line)
            if reported >= target:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
        con = sqlite3.connect(db)
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        ks = [int(c) for (c,) in con.execute('SELECT "cycle" FROM cycles ORDER BY time_s')]
        con.close()
        assert ks == list(range(1, len(ks) + 1)) and len(ks) >= reported, (len(ks), reported)
        reported = len(ks)
    counts = export(db, tmp_path / "line.csv")
    log = read_log(tmp_path / "line.csv", PLANT)
    assert len(log.time) == counts["cycles"] == reported
    assert sorted(log.pieces) == list(range(reported // 40)) and counts["pieces"] == 10 * (reported // 40)


# ------------------------------------------------------------------ the controller: bars, summary, record
@pytest.fixture(scope="module")
def model(tiny_run):
    """The untrained policy of tests/conftest.py (about the recipe): the test is of the plumbing."""
    pytest.importorskip("asyncua")
    from jaxforge.deploy.edge import PolicyModel

    return PolicyModel.load(tiny_run[0])


def test_a_bar_is_recorded_once_and_only_when_it_finished(model, tmp_path):
    from jaxforge.deploy.edge import EdgeController

    db = tmp_path / "record.sqlite"
    ctl = EdgeController(model, record=db)
    summary = ctl.summary()
    json.dumps(summary, allow_nan=False)  # strict JSON before any cycle: null, not NaN
    assert summary["latency_ms_median"] is None and summary["fraction_required"] is None
    exits = np.full(10, 1070.0)
    m = lambda k, bar, t: dict(cycle(k, bar), PieceExitTemperature=list(t))  # noqa: E731
    for k, bar, t in ((1, 0, [np.nan] * 10), (2, 0, [np.nan] * 10), (3, 1, exits), (4, 1, exits),
                      (5, 0, [np.nan] * 10),  # a restarted PLC: bar 0 again, no exit temperatures
                      (6, 1, [np.nan] * 10),  # its bar 0 "finished" with NaN
                      (7, 2, exits + 1)):
        ctl._record_pieces(m(k, bar, t))
        ctl.log.row(m(k, bar, t), cycle=k, status="ok")
    ctl.close()
    assert sorted(ctl.pieces) == [0, 1]
    con = sqlite3.connect(db)
    assert con.execute("SELECT bar, COUNT(*) FROM pieces GROUP BY bar").fetchall() == [(0, 10), (1, 10)]
    events = [e for (e,) in con.execute("SELECT event FROM events")]
    assert any("went back from 1 to 0" in e for e in events) and any("not all finite (10 of 10)" in e for e in events)
    # A restarted controller knows the last bar it recorded: the bar that finishes next is recorded, once.
    ctl = EdgeController(model, record=db)
    assert ctl._last_bar == 2
    ctl._record_pieces(m(8, 3, exits + 2))
    ctl._record_pieces(m(9, 3, exits + 2))
    ctl.close()
    assert con.execute("SELECT COUNT(*) FROM pieces WHERE bar = 2").fetchone()[0] == 10
    con.close()
