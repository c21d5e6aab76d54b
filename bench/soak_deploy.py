"""``python bench/soak_deploy.py``: kill -9 the controller and the twin PLC at random moments over 100 bars and
check that the controller's record loses nothing (docs/deployment.md, "The record").  Not part of the test
suite: it runs for about 20 minutes at speed-up 100 and stops by itself.

One line, one record: ``serve-twin --retain MEMORY`` (the PLC's retentive memory, jaxforge.deploy.retain: a
killed PLC restarted on it continues the cycle count and the line time; the bar in its heater is lost) and
``control --record RECORD`` on it.  Once the (re)started controller records cycles, 0-8 s later (random)
either the controller is killed with SIGKILL and started again on the same record, or (probability
``--plc-kill``) the PLC is killed with SIGKILL and started again on the same memory while the controller
reconnects.  Until the PLC's memory has ``--bars`` finished bars.  Then the PLC is killed a last time and
started slowly (no bar can finish) for the controller to catch up, and both are killed.

The checks, against what the line did (the PLC's memory: its finished bars with their exit temperatures,
the bars lost in its heater, every setpoint request of the lease holder with the PLC's cycle):

* ``PRAGMA integrity_check`` ok; no cycle number twice, line time strictly increasing;
* no row lost after it was committed: every cycle seen by a reader of the record during the soak is in it at
  the end (a restarted controller never truncates);
* no lost cycle row: every setpoint request the PLC took (cycle w) has a row of cycle w, w-1 or w-2 with
  status ok, except at most one per controller kill (the cycle in flight) and the stale-data writes (events);
* no fake bar: every bar in the record is a finished bar of the memory, with its exit temperatures;
* every real bar logged once: every finished bar of the memory from the record's first bar on (the bars
  before it finished while the first controller was starting) is in the record (its pieces keyed by bar and
  piece: once);
* the export is a line log ``read_log`` accepts, with the same bars.

Prints JSON (bars, kills, rows, failures), writes bench/soak_deploy.json and its section of bench/RESULTS.md,
and exits 1 on any failure; stops after ``--bars`` finished bars or ``--minutes``.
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


def wait_port(port: int, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"the PLC did not listen on {port} within {timeout} s")


def query(db: Path, sql: str, default):
    """A read of a database another process writes (WAL: a consistent snapshot); ``default`` if there is
    none yet."""
    if not db.is_file():
        return default
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return con.execute(sql).fetchall()
        finally:
            con.close()
    except sqlite3.Error:
        return default


def finished_bars(memory: Path) -> int:
    return query(memory, "SELECT COUNT(*) FROM bars WHERE outcome='finished'", [(0,)])[0][0]


def recorded_cycles(record: Path) -> set:
    return {int(c) for (c,) in query(record, 'SELECT "cycle" FROM cycles', [])}


def first_bar(record: Path) -> int:
    """The first bar with a row in the record: the bars that finished before it are not the record's."""
    return int(query(record, 'SELECT MIN("bar") FROM cycles', [(0,)])[0][0])


def check(record: Path, memory: Path, plant, tmp: Path, kills: dict, seen_cycles: set) -> tuple[dict, list]:
    from jaxforge.deploy.record import export
    from jaxforge.deploy.retain import read_memory
    from jaxforge.twin.linelog import read_log

    failures = []
    line = read_memory(memory)
    con = sqlite3.connect(record)
    if con.execute("PRAGMA integrity_check").fetchone()[0] != "ok":
        failures.append("record: integrity check failed")
    rows = con.execute('SELECT time_s, "cycle", status FROM cycles ORDER BY time_s').fetchall()
    cycles = [int(c) for _, c, _ in rows]
    if len(set(cycles)) != len(cycles):
        failures.append(f"record: {len(cycles) - len(set(cycles))} cycles recorded twice")
    if cycles != sorted(cycles):
        failures.append("record: cycles out of line-time order")
    gone = seen_cycles - set(cycles)
    if gone:
        failures.append(f"record: {len(gone)} cycles seen during the soak are gone (e.g. {sorted(gone)[:5]})")
    pieces = {}
    for b, k, t in con.execute("SELECT bar, piece, exit_temperature_c FROM pieces ORDER BY bar, piece"):
        pieces.setdefault(int(b), []).append(t)
    stale = con.execute("SELECT COUNT(*) FROM events WHERE event LIKE 'stale data%'").fetchone()[0]
    history = con.execute("SELECT COUNT(*) FROM events WHERE event LIKE '%past the PLC''s history%'").fetchone()[0]
    con.close()
    written = {c for _, c, status in rows if status == "ok"}
    misses = [w for w, _, _ in line["writes"] if not {w, w - 1, w - 2} & written]
    if len(misses) > kills["controller"] + stale:
        failures.append(f"{len(misses)} setpoint requests the PLC took have no row (allowed: {kills['controller']} "
                        f"controller kills + {stale} stale-data writes), e.g. cycles {misses[:8]}")
    fake = sorted(set(pieces) - set(line["finished"]))
    if fake:
        failures.append(f"bars {fake} recorded but not finished in the line (fake bars)")
    first = first_bar(record)
    before = sorted(b for b in line["finished"] if b < first)  # finished before the record's first row
    unlogged = sorted(set(line["finished"]) - set(pieces) - set(before))
    if unlogged:
        failures.append(f"bars {unlogged} finished in the line but not recorded")
    wrong = [b for b in set(pieces) & set(line["finished"]) if pieces[b] != line["finished"][b]]
    if wrong:
        failures.append(f"bars {sorted(wrong)[:8]} recorded with exit temperatures other than the line's")
    counts = export(record, tmp / "record.csv")
    log = read_log(tmp / "record.csv", plant)
    if len(log.time) != len(rows) or sorted(log.pieces) != sorted(pieces):
        failures.append("the export differs from the record")
    return {"rows": len(rows), "bars_recorded": len(pieces), "bars_finished": len(line["finished"]),
            "bars_before_the_record": len(before), "bars_lost_in_plc_kills": len(line["lost"]), "setpoint_requests": len(line["writes"]),
            "requests_without_row": len(misses), "stale_data_writes": stale, "history_gaps": history,
            "events": counts["events"]}, failures


MARK = "<!-- bench/soak_deploy.py -->"


def write_section(out: dict, path: Path) -> None:
    m = out["machine"]
    lines = [MARK, f"## Kill -9 soak of the PLC and the controller (`python bench/soak_deploy.py`, {m['cpu']}, "
             f"{m['cores']} cores, {m['date']})", "",
             f"{out['bars_finished']} finished bars (the soak's target {out['bars']}) at speed-up "
             f"{out['speedup']:g} (8.5 s a bar), {out['wall_s'] / 60:.1f} min: "
             f"the controller killed {out['kills']['controller']} times, the PLC {out['kills']['plc']} times "
             f"({out['plc_lives']} PLC lives on one retentive memory, the last one slow for the catch-up), all with "
             "SIGKILL at random moments; one record throughout. Checked against the PLC's memory (docs/deployment.md, "
             "\"The record\").", "",
             "| cycle rows | bars finished | recorded | before the record | lost in PLC kills | setpoint requests | "
             "without a row | stale-data writes | failures |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
             f"| {out['rows']} | {out['bars_finished']} | {out['bars_recorded']} | {out['bars_before_the_record']} | "
             f"{out['bars_lost_in_plc_kills']} | {out['setpoint_requests']} | {out['requests_without_row']} | "
             f"{out['stale_data_writes']} | {len(out['failures'])} |", ""]
    lines += [f"- {f}" for f in out["failures"]] + ([""] if out["failures"] else []) + [MARK, ""]
    from throughput import replace_section

    replace_section(path, MARK, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bars", type=int, default=100, help="finished bars of the line before the soak stops")
    ap.add_argument("--speedup", type=float, default=100.0)
    ap.add_argument("--plc-kill", type=float, default=0.2, help="probability that a kill is the PLC's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=40.0, help="stop (and check) after this long, bars or not")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("soak_deploy.json"))
    ap.add_argument("--results", type=Path, default=Path(__file__).with_name("RESULTS.md"))
    args = ap.parse_args()
    import logging

    logging.basicConfig(level=logging.ERROR)
    from deploy_latency import tiny_run
    from throughput import machine

    from jaxforge.twin import default_line

    rng = np.random.default_rng(args.seed)
    plant = default_line()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    kills = {"controller": 0, "plc": 0}
    seen = set()
    t_start = time.monotonic()
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run_dir = tiny_run(tmp / "runs")  # the default line: 40 pieces a bar
        memory, record = tmp / "plc.sqlite", tmp / "record.sqlite"
        port = free_port()
        endpoint = f"opc.tcp://127.0.0.1:{port}/jaxforge/"
        lives = 0

        def start_plc(speedup):
            nonlocal lives
            lives += 1
            p = subprocess.Popen([sys.executable, "-m", "jaxforge.deploy", "serve-twin", "--insecure", "--endpoint",
                                  endpoint, "--speedup", str(speedup), "--seed", str(lives), "--retain", str(memory)],
                                 cwd=tmp, env=env, **quiet)
            wait_port(port)
            return p

        def start_controller():
            return subprocess.Popen([sys.executable, "-m", "jaxforge.deploy", "control", str(run_dir), "--insecure",
                                     "--endpoint", endpoint, "--record", str(record), "--controller-id", "soak"],
                                    cwd=tmp, env=env, **quiet)

        def wait_new_row(proc, timeout=120.0):
            """Until the (re)started controller records a new cycle: a kill then falls in its operation, not in
            its start-up (loading and compiling the policy takes seconds)."""
            n0, deadline = len(recorded_cycles(record)), time.monotonic() + timeout
            while time.monotonic() < deadline and proc.poll() is None:
                now = recorded_cycles(record)
                seen.update(now)
                if len(now) > n0:
                    return
                time.sleep(0.3)

        def kill(proc):
            proc.send_signal(signal.SIGKILL)
            proc.wait()

        plc, ctl = start_plc(args.speedup), start_controller()
        while finished_bars(memory) < args.bars and time.monotonic() - t_start < 60 * args.minutes:
            wait_new_row(ctl)
            time.sleep(float(rng.uniform(0.0, 8.0)))
            seen.update(recorded_cycles(record))
            if rng.random() < args.plc_kill:
                kill(plc)
                kills["plc"] += 1
                time.sleep(float(rng.uniform(0.0, 2.0)))  # the controller sees the line gone
                plc = start_plc(args.speedup)
            else:
                kill(ctl)
                kills["controller"] += 1
                time.sleep(float(rng.uniform(0.0, 1.0)))
                ctl = start_controller()
        # The end: the line stops (a last PLC kill), comes back slow enough that no bar finishes, and the
        # controller catches up on the bars that finished while it was away; then both are killed.
        kill(plc)
        plc = start_plc(1.0)
        first = first_bar(record)  # the bars before the record's first row are not its bars
        target = query(memory, f"SELECT COUNT(*) FROM bars WHERE outcome='finished' AND bar >= {first}",
                       [(0,)])[0][0]
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if query(record, "SELECT COUNT(DISTINCT bar) FROM pieces", [(0,)])[0][0] >= target:
                break
            time.sleep(0.5)
        seen.update(recorded_cycles(record))
        kill(ctl)
        kill(plc)
        result, failures = check(record, memory, plant, tmp, kills, seen)
    out = {"machine": machine(), "bars": args.bars, "speedup": args.speedup, "kills": kills, "plc_lives": lives,
           "wall_s": round(time.monotonic() - t_start, 1), **result, "failures": failures}
    text = json.dumps(out, indent=2)
    print(text)
    args.out.write_text(text + "\n")
    write_section(out, args.results)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
