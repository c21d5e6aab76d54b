"""The twin PLC's retentive memory (jaxforge.deploy.retain) and its last bars (RecentBars): a restarted PLC
continues the cycle count and the line time, the bar in the heater at the stop is lost and said so, and a
controller that was away (restarted, or through a PLC restart) records every bar that finished, once, with
the PLC's own exit temperatures.  Needs the deploy extra (asyncua)."""

import asyncio
import re
import sqlite3

import numpy as np
import pytest

pytest.importorskip("asyncua")

from jaxforge.deploy.edge import EdgeController, PolicyModel  # noqa: E402
from jaxforge.deploy.plc import TwinPLC  # noqa: E402
from jaxforge.deploy.record import export  # noqa: E402
from jaxforge.deploy.retain import RetainError, read_memory  # noqa: E402
from jaxforge.experiment import build_env  # noqa: E402
from jaxforge.twin.linelog import read_log  # noqa: E402


def make_plc(cfg, endpoint, retain, speedup=200.0, seed=0, history_bars=16):
    env, params = build_env(cfg, "nominal", safety_filter="off")
    return TwinPLC(env, params, endpoint=endpoint, speedup=speedup, seed=seed, retain=retain,
                   history_bars=history_bars)


def test_the_memory_continues_the_line_through_a_restart(tiny_run, tmp_path, free_endpoint):
    _, cfg = tiny_run
    memory = tmp_path / "plc.sqlite"
    plc = make_plc(cfg, free_endpoint(), memory, history_bars=2)
    while plc.bar < 3:
        plc.step()
    for _ in range(4):
        plc.step()
    cycle, time_s, history = plc.cycle, plc.sim_time, [(b, t.copy()) for b, t in plc.history]
    assert [b for b, _ in history] == [1, 2]  # the last two of bars 0, 1, 2
    values = plc.recent_values()
    assert values["RecentBars"] == [1, 2] and len(values["RecentBarExitTemperature"]) == 2 * cfg.line.segments
    np.testing.assert_array_equal(np.reshape(values["RecentBarExitTemperature"], (2, -1))[1], history[1][1])
    with pytest.raises(RetainError, match="held by another PLC"):
        make_plc(cfg, free_endpoint(), memory)
    plc.close()

    again = make_plc(cfg, free_endpoint(), memory, history_bars=2)
    assert (again.cycle, again.sim_time, again.bar) == (cycle, time_s, 4)  # bar 3 was in the heater: lost
    assert [b for b, _ in again.history] == [1, 2]
    np.testing.assert_array_equal(again.history[1][1], history[1][1])  # float64 through SQLite, exactly
    again.step()
    assert (again.cycle, again.sim_time) == (cycle + 1, time_s + again.period)
    again.close()
    m = read_memory(memory)
    assert sorted(m["finished"]) == [0, 1, 2] and m["lost"] == [3]
    assert all(len(t) == cfg.line.segments for t in m["finished"].values())
    assert m["state"]["cycle"] == cycle + 1

    other = cfg.replace(line=dict(segments=20))
    with pytest.raises(RetainError, match=r"plc.sqlite is of another line .* 10 pieces a bar.* with 20"):
        make_plc(other, free_endpoint(), memory)
    with pytest.raises(ValueError, match=r"history_bars must be an integer in \[1, 1000\]"):
        make_plc(cfg, free_endpoint(), tmp_path / "other.sqlite", history_bars=0)


def test_every_bar_that_finished_is_recorded_once_through_controller_and_plc_restarts(tiny_run, tmp_path,
                                                                                      free_endpoint):
    """Controller A records bar 0 and stops; bar 1 finishes with no controller; controller B takes bar 1 from
    the PLC's history, then the PLC dies (the bar in its heater is lost) and a new PLC on the same memory
    continues the line; B reconnects and records the next bar on the same record.  The record's bars are
    the memory's finished bars with the PLC's exit temperatures, no cycle twice, line time increasing, every
    setpoint write the PLC took has its row, and the export is a line log read_log accepts."""
    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    memory, record = tmp_path / "plc.sqlite", tmp_path / "record.sqlite"
    model = PolicyModel.load(run_dir)

    async def wait_for(predicate, timeout):
        deadline = asyncio.get_running_loop().time() + timeout
        while not predicate():
            assert asyncio.get_running_loop().time() < deadline, "timed out"
            await asyncio.sleep(0.05)

    async def main():
        plc = make_plc(cfg, endpoint, memory)
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        a = EdgeController(model, endpoint=endpoint, record=record, request_timeout=1.0, max_backoff=0.2,
                           controller_id="A")
        await a.run(bars=1, timeout=60)
        assert sorted(a.pieces) == [0]
        await wait_for(lambda: plc.bar >= 2, 30)  # bar 1 finishes with nobody recording
        b = EdgeController(model, endpoint=endpoint, record=record, request_timeout=1.0, max_backoff=0.2,
                           stale_periods=2.0, controller_id="B")
        task = asyncio.create_task(b.run(bars=2, timeout=120))
        await wait_for(lambda: 1 in b.pieces, 30)
        line.cancel()  # the PLC dies with bar 2 in its heater
        await plc.stop_server()
        plc.close()
        lost = plc.bar
        plc = make_plc(cfg, endpoint, memory)
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            await task
        finally:
            line.cancel()
            await plc.stop_server()
            plc.close()
        return b, lost

    b, lost = asyncio.run(asyncio.wait_for(main(), 240))
    m = read_memory(memory)
    assert lost in m["lost"] and lost not in m["finished"]
    con = sqlite3.connect(record)
    pieces = {}
    for bar, piece, t in con.execute("SELECT bar, piece, exit_temperature_c FROM pieces ORDER BY bar, piece"):
        pieces.setdefault(bar, []).append(t)
    assert pieces == m["finished"] and sorted(pieces) == [0, 1, lost + 1]
    rows = con.execute('SELECT time_s, "cycle", status FROM cycles ORDER BY time_s').fetchall()
    cycles = [int(c) for _, c, _ in rows]
    assert len(set(cycles)) == len(cycles) and cycles == sorted(cycles)
    assert any(int(bar) == lost for (bar,) in con.execute('SELECT DISTINCT "bar" FROM cycles'))
    assert {w for _, _, w in m["writes"]} == {"A", "B"}  # the journal has both controllers' writes
    # Every write the PLC took joins its row (the controller id and heartbeat sent with it), or, written on
    # stale data, the event that says so; however late the write reached the PLC under load.
    sent = {(w, int(h)) for w, h in con.execute("SELECT controller_id, heartbeat FROM cycles WHERE heartbeat != ''")}
    for (event,) in con.execute("SELECT event FROM events WHERE event LIKE 'stale data%'"):
        found = re.search(r"controller '(\w+)', heartbeat (\d+)\)", event)
        sent.add((found.group(1), int(found.group(2))))
    assert sent and all(w in ("A", "B") for w, _ in sent)
    taken = {(w, h) for _, h, w in m["writes"]}
    assert taken <= sent, sorted(taken - sent)
    ok = {(w, int(h)) for w, h in con.execute("SELECT controller_id, heartbeat FROM cycles WHERE status = 'ok'")}
    assert len(ok - taken) <= 2, sorted(ok - taken)  # sent, answered, and then lost with the PLC's last period
    con.close()
    export(record, tmp_path / "line.csv")
    log = read_log(tmp_path / "line.csv", model.plant)
    assert sorted(log.pieces) == sorted(pieces)
