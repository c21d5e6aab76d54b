"""``python bench/soak_deploy.py``: kill -9 the controller and the twin PLC at random moments and check that
the record loses nothing (docs/deployment.md, "The record").  Not part of the test suite: it runs for minutes
and stops by itself.

A PLC life: ``serve-twin`` (the line: killing it kills the line, whose time starts again, so every PLC life
has its own record) and ``control --record`` on it; once the (re)started controller records cycles, 0-8 s
later (random) it is killed with SIGKILL and started again on the same record, and with probability ``--plc-kill`` the PLC is killed instead,
which ends the life.  Until ``--bars`` bars are in the records.  Then, per record:

* ``PRAGMA integrity_check`` ok; no cycle number twice, line time strictly increasing;
* no fake bar: every recorded bar has all its pieces, finite, and the record has a row of the next bar (a
  bar's pieces are committed with the first row of the next one, in one transaction);
* every real bar recorded once: every bar with rows whose next bar has rows too has its pieces;
* the export is a line log ``read_log`` accepts.

Prints JSON (bars, kills, rows, failures) and exits 1 on any failure; stops after ``--bars`` recorded bars or
``--minutes``.  A restarted controller loads and compiles its policy (15-20 s on the loaded 2-core CPU): at
speed-up 100 (8.5 s a bar) the bars that pass meanwhile are not seen, and are named in the events
("bars 6 to 7 finished unseen"), not faked.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"the PLC did not listen on {port} within {timeout} s")


def recorded_bars(record: Path) -> int:
    if not record.is_file():
        return 0
    try:
        con = sqlite3.connect(f"file:{record}?mode=ro", uri=True, timeout=5)
        n = con.execute("SELECT COUNT(DISTINCT bar) FROM pieces").fetchone()[0]
        con.close()
        return n
    except sqlite3.Error:
        return 0


def rows(record: Path) -> int:
    if not record.is_file():
        return 0
    try:
        con = sqlite3.connect(f"file:{record}?mode=ro", uri=True, timeout=5)
        n = con.execute("SELECT COUNT(*) FROM cycles").fetchone()[0]
        con.close()
        return n
    except sqlite3.Error:
        return 0


def wait_rows(record: Path, more_than: int, proc, timeout: float = 90.0) -> None:
    """Until the (re)started controller has recorded a new cycle: a kill then falls in its operation, not in
    its start-up (loading and compiling the policy takes seconds)."""
    deadline = time.monotonic() + timeout
    while rows(record) <= more_than and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)


def check(record: Path, plant, n_pieces: int, tmp: Path) -> tuple[dict, list]:
    from jaxforge.deploy.record import export
    from jaxforge.twin.linelog import read_log

    failures = []
    con = sqlite3.connect(record)
    if con.execute("PRAGMA integrity_check").fetchone()[0] != "ok":
        failures.append(f"{record.name}: integrity check failed")
    rows = con.execute('SELECT time_s, "bar", "cycle" FROM cycles ORDER BY time_s').fetchall()
    cycles = [int(c) for _, _, c in rows]
    if len(set(cycles)) != len(cycles):
        failures.append(f"{record.name}: a cycle recorded twice")
    if cycles != sorted(cycles):
        failures.append(f"{record.name}: cycles out of line-time order")
    bars_with_rows = {int(b) for _, b, _ in rows}
    pieces = {}
    for b, k, t in con.execute("SELECT bar, piece, exit_temperature_c FROM pieces"):
        pieces.setdefault(int(b), []).append(t)
    con.close()
    for b, ts in pieces.items():
        if len(ts) != n_pieces or not np.all(np.isfinite(ts)):
            failures.append(f"{record.name}: bar {b} has {len(ts)} pieces (not all finite or not {n_pieces})")
        if b + 1 not in bars_with_rows:
            failures.append(f"{record.name}: bar {b} recorded without a row of bar {b + 1} (a fake bar)")
    for b in bars_with_rows:
        if b + 1 in bars_with_rows and b not in pieces:
            failures.append(f"{record.name}: bar {b} finished (rows of bar {b + 1}) but has no pieces")
    counts = export(record, tmp / f"{record.stem}.csv")
    log = read_log(tmp / f"{record.stem}.csv", plant)
    if len(log.time) != len(rows) or sorted(log.pieces) != sorted(pieces):
        failures.append(f"{record.name}: the export differs from the record")
    return {"record": record.name, "rows": len(rows), "bars": len(pieces), "events": counts["events"]}, failures


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bars", type=int, default=30, help="bars recorded in all, over the PLC lives")
    ap.add_argument("--speedup", type=float, default=150.0)
    ap.add_argument("--plc-kill", type=float, default=0.15, help="probability that a kill is the PLC's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=10.0, help="stop (and check) after this long, bars or not")
    args = ap.parse_args()
    import logging

    logging.basicConfig(level=logging.ERROR)
    from deploy_latency import tiny_run

    from jaxforge.twin import default_line

    rng = np.random.default_rng(args.seed)
    plant = default_line()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    kills = {"controller": 0, "plc": 0}
    results, failures = [], []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run_dir = tiny_run(tmp / "runs")  # the default line: 40 pieces a bar
        life = 0
        def finished() -> bool:
            return (sum(recorded_bars(tmp / f"record-{k}.sqlite") for k in range(life + 1)) >= args.bars
                    or time.monotonic() - t_start > 60 * args.minutes)

        while not finished():
            port = free_port()
            endpoint = f"opc.tcp://127.0.0.1:{port}/jaxforge/"
            record = tmp / f"record-{life}.sqlite"
            plc = subprocess.Popen([sys.executable, "-m", "jaxforge.deploy", "serve-twin", "--insecure", "--endpoint",
                                    endpoint, "--speedup", str(args.speedup), "--seed", str(life)], cwd=tmp, env=env,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wait_port(port)
            control = [sys.executable, "-m", "jaxforge.deploy", "control", str(run_dir), "--insecure", "--endpoint",
                       endpoint, "--record", str(record), "--controller-id", "soak"]
            ctl = subprocess.Popen(control, cwd=tmp, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            while True:
                wait_rows(record, rows(record), ctl)
                time.sleep(float(rng.uniform(0.0, 8.0)))
                done = finished()
                if done or rng.random() < args.plc_kill:
                    plc.send_signal(signal.SIGKILL)
                    plc.wait()
                    kills["plc"] += not done
                    time.sleep(float(rng.uniform(0.0, 2.0)))  # the controller sees the line gone, then dies too
                    ctl.send_signal(signal.SIGKILL)
                    ctl.wait()
                    break
                ctl.send_signal(signal.SIGKILL)
                ctl.wait()
                kills["controller"] += 1
                time.sleep(float(rng.uniform(0.0, 1.0)))
                ctl = subprocess.Popen(control, cwd=tmp, env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
            life += 1
        for k in range(life):
            record = tmp / f"record-{k}.sqlite"
            if record.is_file():
                r, f = check(record, plant, plant_pieces(run_dir), tmp)
                results.append(r)
                failures += f
    out = {"bars": sum(r["bars"] for r in results), "rows": sum(r["rows"] for r in results), "kills": kills,
           "plc_lives": life, "speedup": args.speedup, "wall_s": round(time.monotonic() - t_start, 1),
           "records": results, "failures": failures}
    print(json.dumps(out, indent=2))
    sys.exit(1 if failures else 0)


def plant_pieces(run_dir: Path) -> int:
    """Pieces per bar of the PLC's line (serve-twin's default line and segments)."""
    from jaxforge.experiment import Experiment

    return Experiment().line.segments


if __name__ == "__main__":
    main()
