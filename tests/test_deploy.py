"""Deployment over OPC-UA on loopback: the twin PLC, bad writes, and the edge controller through a
server restart.  Needs the deploy extra (asyncua)."""

import asyncio
import csv
import json
import math

import numpy as np
import pytest

pytest.importorskip("asyncua")

from asyncua import Client, ua  # noqa: E402

from jaxforge.deploy.edge import EdgeController, PolicyModel, events_path  # noqa: E402
from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT, SETPOINTS  # noqa: E402
from jaxforge.deploy.plc import TwinPLC  # noqa: E402
from jaxforge.experiment import build_env  # noqa: E402
from jaxforge.twin.linelog import cycle_fields, pieces_path, read_log  # noqa: E402


def make_plc(cfg, endpoint, speedup=250.0):
    env, params = build_env(cfg, "nominal", safety_filter="off")
    return TwinPLC(env, params, endpoint=endpoint, speedup=speedup, seed=0)


async def line_nodes(client, *names):
    idx = await client.get_namespace_index(NAMESPACE_URI)
    obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
    return [await obj.get_child(f"{idx}:{n}") for n in names]


def codes(results):
    return [r.name for r in results]


def test_every_write_is_checked_item_by_item_and_the_valid_items_are_applied(tiny_run, free_endpoint):
    """One request with good and bad items: each bad one answered with its own code (type, range, array to a
    scalar, a Bad or Uncertain status, another attribute, a read-only node, an unknown node), the good ones
    applied, and what is applied is what the nodes show.  No one may add or delete nodes."""
    _, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=100.0)

    async def main():
        await plc.start_server()
        loop = asyncio.create_task(plc.run())
        try:
            async with Client(endpoint, timeout=2) as client:
                sp = await line_nodes(client, *SETPOINTS)
                lease = await line_nodes(client, "ControllerId", "ControllerHeartbeat")
                pyro, cycle = await line_nodes(client, "PyrometerTemperature", "Cycle")
                before = await client.read_values(sp)
                # Without the lease nothing is taken (the PLC has one writer), whatever the value.
                assert codes(await client.write_values(sp, [0.1e6] * 3, raise_on_partial_error=False)) == [
                    "BadLocked"] * 3
                assert await client.read_values(sp) == before and plc.alarm_intruder
                await client.write_values(lease, ["test", 1])
                bad = [ua.Variant(-1.0, ua.VariantType.Double), ua.Variant(1e9, ua.VariantType.Double),
                       ua.Variant(math.nan, ua.VariantType.Double)]
                assert codes(await client.write_values(sp, bad, raise_on_partial_error=False)) == [
                    "BadOutOfRange"] * 3
                for wrong in (ua.Variant("0.3", ua.VariantType.String), ua.Variant(3, ua.VariantType.Int64),
                              ua.Variant(0.3, ua.VariantType.Float), ua.Variant([0.1e6, 0.2e6], ua.VariantType.Double)):
                    res = await client.write_values(sp[:1], [wrong], raise_on_partial_error=False)
                    assert codes(res) == ["BadTypeMismatch"], wrong
                assert await client.read_values(sp) == before
                np.testing.assert_allclose(plc.setpoints, before)
                # One request: an array to a scalar, a value with a Bad and one with an Uncertain status, a good
                # value, another attribute, a read-only node, an unknown node, a good value.
                dv = lambda v, status=None: ua.DataValue(ua.Variant(v, ua.VariantType.Double),  # noqa: E731
                                                         StatusCode=None if status is None else ua.StatusCode(status))
                items = [(sp[0].nodeid, ua.AttributeIds.Value, dv([0.1e6, 0.1e6])),
                         (sp[0].nodeid, ua.AttributeIds.Value, dv(0.3e6, ua.StatusCodes.BadSensorFailure)),
                         (sp[1].nodeid, ua.AttributeIds.Value, dv(0.3e6, ua.StatusCodes.UncertainLastUsableValue)),
                         (sp[1].nodeid, ua.AttributeIds.Value, dv(0.25e6)),
                         (sp[2].nodeid, ua.AttributeIds.AccessLevel, ua.DataValue(ua.Variant(3, ua.VariantType.Byte))),
                         (pyro.nodeid, ua.AttributeIds.Value, dv([0.0] * 20)),
                         (ua.NodeId("NoSuchNode", 2), ua.AttributeIds.Value, dv(1.0)),
                         (sp[2].nodeid, ua.AttributeIds.Value, dv(0.4e6))]
                request = ua.WriteParameters()
                for node, attr, value in items:
                    request.NodesToWrite.append(ua.WriteValue(NodeId=node, AttributeId=attr, Value=value))
                res = await client.uaclient.write(request)
                assert codes(res) == ["BadTypeMismatch", "BadWriteNotSupported", "BadWriteNotSupported", "Good",
                                      "BadNotWritable", "BadNotWritable", "BadNodeIdUnknown", "Good"]
                await asyncio.sleep(0.05)
                np.testing.assert_allclose(plc.setpoints, [before[0], 0.25e6, 0.4e6])
                assert await client.read_values(sp) == [before[0], 0.25e6, 0.4e6]  # the nodes show what is applied
                assert await sp[2].read_attribute(ua.AttributeIds.AccessLevel) != 3
                # The server keeps going.
                c0 = await cycle.read_value()
                await asyncio.sleep(0.2)
                assert await cycle.read_value() > c0
                assert plc.rejected == 10  # 3 out of range, 4 of the wrong type, 3 in the request
                # The address space is not the clients': no AddNodes, no DeleteNodes, for any role.
                objects = client.nodes.objects
                with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                    await objects.add_variable(2, "Evil", 1.0)
                with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                    await client.delete_nodes([sp[0]])
                assert await client.read_values(sp) == [before[0], 0.25e6, 0.4e6]
        finally:
            loop.cancel()
            await plc.stop_server()

    asyncio.run(asyncio.wait_for(main(), 60))
    assert any("DeleteNodes" in text for _, text in plc.intrusions)


def test_controller_finishes_a_bar_in_the_window_through_a_server_restart(tiny_run, tmp_path, free_endpoint):
    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=50.0)  # 100 ms per 5 s cycle: about 18 s per bar (room for a loaded CPU)
    model = PolicyModel.load(run_dir)
    log = tmp_path / "cycles.csv"
    ctl = EdgeController(model, endpoint=endpoint, log_csv=log, stale_periods=3.0, request_timeout=1.0,
                         max_backoff=0.2)

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        control = asyncio.create_task(ctl.run(bars=1, timeout=90))
        try:
            while plc.cycle < 20:  # mid-episode: the bar is at the line entry
                await asyncio.sleep(0.01)
            await plc.stop_server()
            await asyncio.sleep(0.5)
            await plc.start_server()
            return await control
        finally:
            line.cancel()
            control.cancel()
            await plc.stop_server()

    summary = asyncio.run(asyncio.wait_for(main(), 120))
    assert summary["bars"] == 1 and summary["connections"] >= 2, summary
    assert summary["fraction_required"] == 1.0, (summary, ctl.pieces)
    assert any("lost" in text or "stale" in text for _, text in ctl.events)
    assert any("reconnected" in text for _, text in ctl.events)
    assert np.isfinite(summary["latency_ms_median"]) and summary["latency_ms_median"] < 500
    rows = list(csv.DictReader(open(log)))
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) > 50
    p = np.array([[float(r[f"setpoint_{z}_w"]) for z in (3, 4, 5)] for r in ok])
    assert np.all((p >= 0) & (p <= 0.4e6))
    # A cycle whose write failed keeps its measurements (a line-log row) and logs nothing written.
    for r in rows:
        if r["status"] != "ok":
            assert "nothing written" in r["status"] and r["setpoint_3_w"] == "", r
    # The periods without measurements are events: the disconnection wrote nothing, the stale data the recipe.
    events = list(csv.DictReader(open(events_path(log))))
    lost = [e for e in events if "lost" in e["event"]]
    assert lost and all("nothing written" in e["event"] for e in lost)
    assert all("200000.0 200000.0 200000.0 W" in e["event"] for e in events if e["event"].startswith("stale"))
    assert any("reconnected" in e["event"] for e in events)
    # Through the restart the log stays a valid line log: line time increasing, every finished bar's pieces.
    line_log = read_log(log, model.plant)
    assert len(line_log.time) == len(rows) and line_log.pieces.keys() == {0}
    assert line_log.pieces[0].shape == (cfg.line.segments,) and np.all(np.isfinite(line_log.pieces[0]))
    print(f"control-cycle latency: median {summary['latency_ms_median']:.1f} ms, "
          f"p95 {summary['latency_ms_p95']:.1f} ms over {summary['cycles']} cycles")


def test_the_controller_writes_a_line_log_that_read_log_accepts(tiny_run, tmp_path, free_endpoint):
    """A short run: the per-cycle file is the line's log (jaxforge.twin.linelog), the required columns from
    the measurements, the controller's own after them; one piece row per piece of every finished bar."""
    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=200.0)  # 25 ms per cycle, as the drift test's: two bars in about 9 s
    model = PolicyModel.load(run_dir)
    log = tmp_path / "line.csv"
    ctl = EdgeController(model, endpoint=endpoint, log_csv=log, request_timeout=1.0, max_backoff=0.2)

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            return await ctl.run(bars=2, timeout=120)
        finally:
            line.cancel()
            await plc.stop_server()

    summary = asyncio.run(asyncio.wait_for(main(), 150))
    assert summary["bars"] == 2, summary
    line_log = read_log(log, model.plant)
    header = next(csv.reader(open(log)))
    assert tuple(header[:len(cycle_fields(model.plant))]) == cycle_fields(model.plant)
    assert {"setpoint_3_w", "drift_2", "drift_alarm", "status"} <= set(header)
    assert sorted(line_log.pieces) == [0, 1]
    piece_rows = list(csv.DictReader(open(pieces_path(log))))
    assert len(piece_rows) == 2 * cfg.line.segments
    np.testing.assert_allclose(line_log.pieces[0], ctl.pieces[0], atol=1e-3)
    # time_s is the line's own time (SimTime): whole control periods apart; powers of every zone, fixed ones too.
    assert np.all(np.diff(line_log.time) > 0) and line_log.control_period == 5.0
    assert np.all(line_log.power[:, 1] > 1e6) and line_log.pyrometer.shape[1] == model.plant.n_pyrometers
    # `python -m jaxforge.deploy plot` draws the new files.
    pytest.importorskip("matplotlib")
    from jaxforge.deploy.cli import main

    assert main(["plot", str(log), "--out", str(tmp_path / "figures")]) == 0
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["deploy_cycles.png", "deploy_exit_per_piece.png"]


def test_a_restarted_controller_continues_the_record(tiny_run, tmp_path, free_endpoint):
    """Two controllers one after the other on the same record (SQLite): the second continues the first's,
    the bar the first left unfinished is recorded once, and the export is one valid line log of both."""
    from jaxforge.deploy.record import export

    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=200.0)
    model = PolicyModel.load(run_dir)
    record = tmp_path / "record.sqlite"
    counts = []

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            for _ in range(2):
                ctl = EdgeController(model, endpoint=endpoint, record=record, request_timeout=1.0, max_backoff=0.2)
                summary = await ctl.run(bars=1, timeout=90)
                json.dumps(summary, allow_nan=False)  # strict JSON
                counts.append(export(record, tmp_path / "line.csv"))
        finally:
            line.cancel()
            await plc.stop_server()

    asyncio.run(asyncio.wait_for(main(), 200))
    assert counts[1]["cycles"] > counts[0]["cycles"] > 0
    line_log = read_log(tmp_path / "line.csv", model.plant)  # one valid log: line time goes on
    assert sorted(line_log.pieces) == [0, 1] and len(line_log.time) == counts[1]["cycles"]
    assert counts[1]["pieces"] == 2 * cfg.line.segments


# --------------------------------------------------------------------------- a line without a soft sensor
def make_plant(cfg, endpoint, speedup=50.0, **faults):
    """The twin PLC as a real line: no soft-sensor nodes, the mismatched test plant, faulty pyrometers."""
    faults = dict(dict(noise=3.0, zone_bias=5.0, dropout=0.01), **faults)
    env, params = build_env(cfg, "nominal", observation="full", sensors="faulty", plant="mismatched", safety_filter="off",
                            pyrometer_faults=faults)
    return TwinPLC(env, params, endpoint=endpoint, speedup=speedup, seed=1)


def drive_one_bar(plc, ctl):
    """The plant served and running, the controller driving it until one bar has finished; its summary."""
    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            return await ctl.run(bars=1, timeout=150)
        finally:
            line.cancel()
            await plc.stop_server()

    return asyncio.run(asyncio.wait_for(main(), 180))


def test_the_plant_publishes_no_soft_sensor_by_default(tiny_run, free_endpoint):
    _, cfg = tiny_run
    plc = make_plant(cfg, free_endpoint())
    values = plc.values()
    assert "SegmentTemperature" not in values and "SegmentOnLine" not in values
    assert len(values["PyrometerTemperature"]) == 20 and len(values["ZonePower"]) == 5
    env, params = build_env(cfg, "nominal", safety_filter="off")
    assert "SegmentTemperature" in TwinPLC(env, params, endpoint=free_endpoint(), soft_sensor=True).values()


def test_a_read_during_a_publish_gets_one_periods_measurements(tiny_run, free_endpoint):
    """A client that reads the measurements without pause while the PLC publishes period after period,
    through bar changes: every answer is one period's values (those the PLC published with that ``Cycle``),
    never the new bar's number with the old bar's head position."""
    _, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=5000.0)  # 1 ms a period: the PLC publishes back to back
    published = {}
    values = plc.values

    def recorded():
        v = values()
        published[v["Cycle"]] = v
        return v

    plc.values = recorded
    names = ("Cycle", "SimTime", "BarNumber", "BarTime", "Mode", "HeadPosition", "TailPosition", "PiecesCut")

    async def main():
        await plc.start_server()
        try:
            async with Client(endpoint, timeout=5) as client:
                nodes = await line_nodes(client, *names)
                line = asyncio.create_task(plc.run(bars=2))
                reads = []
                while not line.done():
                    reads.append(dict(zip(names, await client.read_values(nodes))))
                await line
                return reads
        finally:
            await plc.stop_server()

    reads = asyncio.run(asyncio.wait_for(main(), 120))
    bars = {r["BarNumber"] for r in reads}
    assert len(reads) > 20 and {0, 1} <= bars, (len(reads), bars)
    for r in reads:
        assert {n: published[r["Cycle"]][n] for n in names} == r, (r, published[r["Cycle"]])


def test_controller_on_a_pyrometer_only_line_keeps_every_piece_in_the_required_window(tiny_run, tmp_path,
                                                                                     free_endpoint):
    """The full-observation policy runs on the estimator: the plant differs from the twin (efficiency,
    in-coil emissivity, diameter, conduction) and its pyrometers are noisy, biased and drop readings."""
    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plant(cfg, endpoint, speedup=100.0)
    model = PolicyModel.load(run_dir)
    log = tmp_path / "cycles.csv"
    ctl = EdgeController(model, endpoint=endpoint, log_csv=log, request_timeout=1.0, max_backoff=0.2)
    assert ctl.observer is not None

    summary = drive_one_bar(plc, ctl)
    assert summary["bars"] == 1 and summary["faults"] == 0, summary
    assert summary["fraction_required"] == 1.0, (summary, ctl.pieces)
    rows = list(csv.DictReader(open(log)))
    assert all(r["estimate_std_max_k"] != "" for r in rows if r["status"] == "ok")
    assert plc.setpoint_writes > 50 and plc.controller_status.startswith(("ok", "rejected"))


def test_the_mpc_drives_a_bar_of_the_test_plant_on_the_estimate(tiny_run, tmp_path, free_endpoint):
    """control --controller mpc: the receding-horizon controller on the run's twin and estimator (its policy
    unused), the plan carried between cycles, on the mismatched plant with faulty pyrometers."""
    from jaxforge.control import MpcConfig

    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plant(cfg, endpoint, speedup=100.0)  # 50 ms per cycle
    model = PolicyModel.mpc(run_dir, MpcConfig(horizon=6, iterations=3))
    ctl = EdgeController(model, endpoint=endpoint, log_csv=tmp_path / "cycles.csv", request_timeout=1.0,
                         max_backoff=0.2)
    assert ctl.observer is not None and model.name == "mpc(tiny)"

    summary = drive_one_bar(plc, ctl)
    assert summary["bars"] == 1 and summary["faults"] == 0, summary
    assert summary["fraction_required"] == 1.0 and summary["fraction_desired"] >= 0.9, (summary, ctl.pieces)
    print(f"mpc cycle latency: median {summary['latency_ms_median']:.1f} ms, p95 {summary['latency_ms_p95']:.1f} ms")
    assert plc.setpoint_writes > 50
    rows = list(csv.DictReader(open(tmp_path / "cycles.csv")))
    powers = np.array([[float(r[f"zone_power_{k}_w"]) for k in (3, 4, 5)] for r in rows])
    assert np.ptp(powers, axis=0).max() > 1e4  # it steers the controlled zones (a recipe would hold them constant)


def test_control_refuses_bad_mpc_settings_before_loading(tiny_run, capsys):
    from jaxforge.deploy.cli import main

    run_dir, _ = tiny_run
    for args, message in ((["--controller", "mpc", "--mpc-horizon", "0"], "MpcConfig.horizon must be an integer >= 1"),
                          (["--controller", "mpc", "--mpc-iterations", "-2"], "MpcConfig.iterations"),
                          (["--controller", "mpc", "--hold-run", str(run_dir)], "drives the warm hold"),
                          (["--mpc-horizon", "8"], "need --controller mpc")):
        assert main(["control", str(run_dir), "--insecure", *args]) == 2
        assert message in capsys.readouterr().err


def test_shadow_mode_writes_nothing(tiny_run, tmp_path, free_endpoint):
    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plant(cfg, endpoint, speedup=100.0)
    ctl = EdgeController(PolicyModel.load(run_dir), endpoint=endpoint, log_csv=tmp_path / "shadow.csv",
                         shadow=True)

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        control = asyncio.create_task(ctl.run())
        try:
            while len(ctl.latencies_ms) < 15:
                await asyncio.sleep(0.05)
        finally:
            ctl.stop()
            line.cancel()
            await asyncio.wait_for(control, 10)
            await plc.stop_server()

    asyncio.run(asyncio.wait_for(main(), 90))
    assert plc.setpoint_writes == 0 and plc.controller_status == ""
    rows = list(csv.DictReader(open(tmp_path / "shadow.csv")))
    shadow = [r for r in rows if r["status"] == "shadow"]
    assert len(shadow) >= 15
    for r in shadow:  # what it would write, beside what the line runs (the recipe: nobody writes)
        assert 0 <= float(r["setpoint_3_w"]) <= 0.4e6 and float(r["line_setpoint_3_w"]) == pytest.approx(0.2e6)
    assert plc.alarm_drift is False and plc.drift_text == ""  # the drift alarm is a write too


def test_soft_sensor_missing_is_a_setup_error_not_a_lost_connection(tiny_run, free_endpoint):
    from jaxforge.deploy.nodes import SetupError

    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plant(cfg, endpoint)
    ctl = EdgeController(PolicyModel.load(run_dir), endpoint=endpoint, soft_sensor=True)

    async def main():
        await plc.start_server()
        try:
            await ctl.run(bars=1, timeout=30)
        finally:
            await plc.stop_server()

    with pytest.raises(SetupError, match="SegmentTemperature"):
        asyncio.run(asyncio.wait_for(main(), 60))
    assert ctl.connections == 1


def test_a_control_cycle_compiles_nothing(tiny_run, count_compiles):
    from jaxforge.deploy.edge import LineObserver

    run_dir, _ = tiny_run
    model = PolicyModel.load(run_dir)
    observer = LineObserver(model)
    n = model.plant.n_pyrometers
    plant = model.plant

    def m(cycle, bar, tail, reading):
        return {"Cycle": cycle, "BarNumber": bar, "TailPosition": tail, "HeadPosition": tail + 4.0, "Mode": "normal",
                "ZonePower": list(plant.recipe_power), "PyrometerTemperature": reading,
                "PyrometerBarPresent": [True] * n, "BarTime": 5.0 * cycle, "HoldTime": 0.0}

    with count_compiles() as seen:
        # first sight mid-bar, a normal cycle, a missed cycle, a new bar; NaN, inf and a stuck value
        for cycle, bar, tail, reading in ((3, 0, 5.0, [900.0] * n), (4, 0, 5.2, [901.0] * n),
                                          (6, 0, 5.6, [float("nan")] + [902.0] * (n - 1)),
                                          (7, 1, -4.0, [float("inf")] + [20.0] * (n - 1))):
            mean, std, on_line, status = observer.observe(m(cycle, bar, tail, reading))
            powers, _ = model.setpoints(m(cycle, bar, tail, reading), (mean, on_line, status == 0))
            assert np.all(np.isfinite(mean)) and np.all(np.isfinite(powers))
    assert seen.compiled == [], seen.compiled


def test_serve_twin_refuses_bad_sensor_settings_naming_them(capsys):
    from jaxforge.deploy.cli import main

    assert main(["serve-twin", "--insecure", "--pyrometer-dropout", "1.5"]) == 2
    assert "PyrometerFaults.dropout must be in [0, 1]" in capsys.readouterr().err
    from pathlib import Path

    assert main(["serve-twin", "--insecure", "--plant", str(Path(__file__).parent / "data" / "lines" / "four_zones.toml")]) == 2
    assert "must have the layout of the line" in capsys.readouterr().err


def test_the_address_space_follows_the_opcua_conventions(tiny_run, free_endpoint):
    """Measurements and setpoints are AnalogItemType with EURange and UNECE EngineeringUnits, arrays have
    ArrayDimensions, values carry source and server timestamps, the server has the project's application URI
    and build info, and the alarms come as AlarmConditionType events an ordinary client subscribes to."""
    _, cfg = tiny_run
    endpoint = free_endpoint()
    plc = make_plc(cfg, endpoint, speedup=100.0)
    events = []

    class Handler:
        def event_notification(self, event):
            events.append((event.ConditionName, event.Message.Text, getattr(event, "ActiveState/Id", None)))

    async def main():
        await plc.start_server()
        loop = asyncio.create_task(plc.run())
        try:
            async with Client(endpoint, timeout=2) as client:
                line = (await line_nodes(client, "Cycle"))[0]
                obj = await line.get_parent()
                sub = await client.create_subscription(20, Handler())
                await sub.subscribe_events(obj, ua.ObjectIds.AlarmConditionType)
                pyro, sp, bar = await line_nodes(client, "PyrometerTemperature", SETPOINTS[0], "BarNumber")
                assert (await pyro.read_type_definition()) == ua.NodeId(ua.ObjectIds.AnalogItemType)
                assert (await bar.read_type_definition()) == ua.NodeId(ua.ObjectIds.BaseDataVariableType)
                assert await pyro.read_attribute(ua.AttributeIds.ArrayDimensions) is not None
                assert (await pyro.read_array_dimensions()) == [20] and await pyro.read_value_rank() == 1
                eu = await (await pyro.get_child("0:EngineeringUnits")).read_value()
                assert eu.UnitId == 4408652 and eu.DisplayName.Text == "°C"  # UNECE CEL
                rng = await (await sp.get_child("0:EURange")).read_value()
                assert (rng.Low, rng.High) == (0.0, 0.4e6)
                assert sp.nodeid.Identifier == f"{OBJECT}.{SETPOINTS[0]}"  # a stable string id
                dv = await pyro.read_data_value()
                assert dv.SourceTimestamp is not None and dv.ServerTimestamp is not None
                uri = await client.nodes.server.get_child(["0:ServerArray"])
                assert "urn:jaxforge:twin-plc" in await uri.read_value()
                name = await client.get_node(ua.ObjectIds.Server_ServerStatus_BuildInfo_ProductName).read_value()
                assert name == "jaxforge twin PLC"
                lease = await line_nodes(client, "ControllerId", "ControllerHeartbeat")
                await client.write_values(lease, ["test", 1])  # a heartbeat: the watchdog is off, ...
                await asyncio.sleep(0.05)
                while not plc.watchdog_tripped:  # ... and trips 3 periods later
                    await asyncio.sleep(0.02)
                await client.write_values(lease, ["", 2], raise_on_partial_error=False)  # release the lease
                await client.write_values([sp], [0.1e6], raise_on_partial_error=False)  # an intruder
                await asyncio.sleep(0.3)
        finally:
            loop.cancel()
            await plc.stop_server()

    asyncio.run(asyncio.wait_for(main(), 60))
    names = {(n, active) for n, _, active in events}
    assert {("Watchdog", False), ("Watchdog", True), ("Intruder", True)} <= names, events
    assert any("without the lease" in text for n, text, _ in events if n == "Intruder")
