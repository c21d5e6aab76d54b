"""The aggregating server (``python -m jaxforge.deploy aggregate``, docs/deployment.md "The aggregating server"):
on loopback, in one process with a twin PLC: a reader of the aggregator gets the PLC's values (same value,
status and source timestamp), their changes, the address space's conventions and the PLC's alarm events;
every write is refused whatever the reader's role and the PLC's setpoints stay; while the PLC's server is down
the copies are Bad (BadNoCommunication) and the aggregator and the HMI's reader say so, and both recover when
it is back.  Needs the deploy extra (asyncua)."""

import asyncio
import time

import numpy as np
import pytest

pytest.importorskip("asyncua")

from asyncua import Client, ua  # noqa: E402

from jaxforge.deploy.aggregate import AGGREGATOR_NAMESPACE, Aggregator  # noqa: E402
from jaxforge.deploy.cli import main  # noqa: E402
from jaxforge.deploy.hmi import PlcReader  # noqa: E402
from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT, SETPOINTS  # noqa: E402
from jaxforge.deploy.plc import TwinPLC  # noqa: E402
from jaxforge.deploy.security import (AGGREGATOR_URI, CLIENT_URI, SERVER_URI, ClientSecurity,  # noqa: E402
                                      PasswordFile, Pki, ServerSecurity)
from jaxforge.experiment import Experiment, build_env  # noqa: E402

PASSWORDS = {"agg": "agg-secret-1", "reader": "reader-secret-1", "ctl": "ctl-secret-1"}
COMPARED = ("Cycle", "SimTime", "BarNumber", "PyrometerTemperature", "ZonePower", SETPOINTS[0])


@pytest.fixture(scope="module")
def line():
    cfg = Experiment().replace(line=dict(segments=10), env=dict(scenario="nominal"))
    return build_env(cfg, "nominal", safety_filter="off")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """The PLC, the aggregator and a reader, each trusting its peers: the PLC the aggregator, the aggregator
    the PLC and the reader, the reader the aggregator (not the PLC: it never talks to it).  The PLC's users
    (the aggregator, an operator) and the aggregator's (an operator and a controller-role reader)."""
    root = tmp_path_factory.mktemp("pki")
    apps = {"plc": (Pki(root / "plc"), SERVER_URI), "agg": (Pki(root / "agg"), AGGREGATOR_URI),
            "reader": (Pki(root / "reader"), CLIENT_URI)}
    for name, (p, uri) in apps.items():
        p.ensure(f"test {name}", uri)
    apps = {k: p for k, (p, _) in apps.items()}
    apps["plc"].trust(apps["agg"].cert, "agg")
    apps["agg"].trust(apps["plc"].cert, "plc")
    apps["agg"].trust(apps["reader"].cert, "reader")
    apps["reader"].trust(apps["agg"].cert, "agg")
    plc_users, agg_users = PasswordFile(root / "plc-users.txt"), PasswordFile(root / "agg-users.txt")
    plc_users.add("agg", "operator", PASSWORDS["agg"])
    agg_users.add("reader", "operator", PASSWORDS["reader"])
    agg_users.add("ctl", "controller", PASSWORDS["ctl"])
    return apps, plc_users, agg_users


async def line_nodes(client, *names):
    idx = await client.get_namespace_index(NAMESPACE_URI)
    obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
    return [await obj.get_child(f"{idx}:{n}") for n in names]


async def state_node(client):
    idx = await client.get_namespace_index(AGGREGATOR_NAMESPACE)
    return await client.nodes.objects.get_child([f"{idx}:Aggregator", f"{idx}:UpstreamState"])


def plc_values(plc, names):
    """The PLC's own values and source timestamps, read from its address space without yielding."""
    out = {}
    for name in names:
        dv = plc.server.iserver.aspace.read_attribute_value(plc.nodes[name].nodeid, ua.AttributeIds.Value)
        out[name] = (dv.Value.Value, dv.SourceTimestamp)
    return out


async def wait_for(predicate, timeout, what):
    """Until ``predicate()`` (a bool, or an awaitable of one) is true; AssertionError naming ``what`` after
    ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        ok = predicate()
        if asyncio.iscoroutine(ok):
            ok = await ok
        if ok:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"not within {timeout} s: {what}")


def run(body, timeout=60):
    return asyncio.run(asyncio.wait_for(body(), timeout))


def test_a_secured_reader_of_the_aggregator_gets_the_plcs_values_and_cannot_write(line, pki, free_endpoint):
    """Secured both sides (the aggregator an operator on the PLC, the readers on the aggregator): the values,
    their statuses and source timestamps are the PLC's, they change with the PLC's cycles, the address space has
    the PLC's conventions, an alarm of the PLC reaches the reader as an event; every write is refused (an
    operator and a controller-role reader, setpoints and read-only nodes) and nothing reaches the PLC."""
    env, params = line
    apps, plc_users, agg_users = pki
    plc = TwinPLC(env, params, endpoint=free_endpoint(), speedup=20.0, seed=0,
                  security=ServerSecurity(pki=apps["plc"], users=plc_users))
    agg = Aggregator(plc.endpoint, free_endpoint(),
                     ClientSecurity(pki=apps["agg"], user="agg", password=PASSWORDS["agg"], uri=AGGREGATOR_URI),
                     ServerSecurity(pki=apps["agg"], users=agg_users, anonymous_role="operator"), interval=0.05)
    before = np.array(plc.setpoints, copy=True)
    events, cycles = [], []

    class Handler:
        def event_notification(self, event):
            events.append((event.ConditionName, event.Message.Text, getattr(event, "ActiveState/Id", None)))

        def datachange_notification(self, node, val, data):
            cycles.append(val)

    def reader(user="reader"):
        return ClientSecurity(pki=apps["reader"], user=user, password=PASSWORDS[user], uri=CLIENT_URI)

    async def body():
        await plc.start_server()
        line_task = asyncio.create_task(plc.run())
        stop = asyncio.Event()
        agg_task = asyncio.create_task(agg.run(stop))
        try:
            await asyncio.wait_for(agg.started.wait(), 30)
            client = Client(agg.endpoint, timeout=4)
            await reader().apply(client)
            async with client:
                nodes = await line_nodes(client, *COMPARED)
                cycle, pyro, sp = nodes[0], nodes[3], nodes[5]
                sub = await client.create_subscription(20, Handler())
                await sub.subscribe_data_change([cycle])
                await sub.subscribe_events(await cycle.get_parent(), ua.ObjectIds.AlarmConditionType)
                # The same values, statuses and source timestamps as the PLC's, at a moment the PLC is between
                # two periods (its snapshot the same before and after the reader's read).
                for _ in range(60):
                    first = plc_values(plc, COMPARED)
                    got = await client.read_attributes(nodes, ua.AttributeIds.Value)
                    if first == plc_values(plc, COMPARED) and got[0].Value.Value == first["Cycle"][0]:
                        break
                    await asyncio.sleep(0.03)
                else:
                    raise AssertionError("the aggregator never showed the PLC's current period")
                for name, dv in zip(COMPARED, got):
                    assert dv.StatusCode.is_good(), name
                    assert dv.Value.Value == first[name][0], name
                    assert dv.SourceTimestamp == first[name][1], name
                    assert dv.ServerTimestamp is not None
                assert len(got[3].Value.Value) == env.config.plant.n_pyrometers
                # The address space's conventions, copied.
                assert (await pyro.read_type_definition()) == ua.NodeId(ua.ObjectIds.AnalogItemType)
                assert (await pyro.read_array_dimensions()) == [env.config.plant.n_pyrometers]
                eu = await (await pyro.get_child("0:EngineeringUnits")).read_value()
                assert eu.UnitId == 4408652 and eu.DisplayName.Text == "°C"
                rng = await (await sp.get_child("0:EURange")).read_value()
                assert (rng.Low, rng.High) == (0.0, float(plc.p_max[0]))
                assert sp.nodeid.Identifier == f"{OBJECT}.{SETPOINTS[0]}"
                assert not (await sp.read_attribute(ua.AttributeIds.AccessLevel)).Value.Value & \
                    ua.AccessLevel.CurrentWrite.mask
                assert "connected" == await (await state_node(client)).read_value()
                # Changes: the cycle counter moves through the reader's subscription.
                await wait_for(lambda: (len(set(cycles)) >= 4), 10, f"4 cycles seen, got {cycles}")
                assert all(b >= a for a, b in zip(cycles, cycles[1:])), cycles
                # An alarm of the PLC, raised there, arrives here as an event with the PLC's text.
                plc.intrusion("test: an intruder at the PLC")
                await wait_for(lambda: (any(n == "Intruder" and a for n, _, a in events)), 10,
                               f"the Intruder event, got {events}")
                assert any("test: an intruder at the PLC" in text for n, text, _ in events if n == "Intruder")
                intrusions = plc.intrusion_count
                # Every write refused: setpoints and the lease (writable on the PLC) BadUserAccessDenied,
                # measurements BadNotWritable; nothing reaches the PLC.
                lease = await line_nodes(client, "ControllerId")
                codes = await client.write_values([sp, lease[0], cycle], [0.05e6, "rogue", 7],
                                                  raise_on_partial_error=False)
                assert [c.name for c in codes] == ["BadUserAccessDenied", "BadUserAccessDenied", "BadNotWritable"]
            ctl = Client(agg.endpoint, timeout=4)
            await reader("ctl").apply(ctl)
            async with ctl:  # a controller-role user on the aggregator: read only here too
                nodes = await line_nodes(ctl, *SETPOINTS)
                codes = await ctl.write_values(nodes, [0.05e6] * len(nodes), raise_on_partial_error=False)
                assert {c.name for c in codes} == {"BadUserAccessDenied"}
                refused = await (await ctl.nodes.objects.get_child(
                    [f"{await ctl.get_namespace_index(AGGREGATOR_NAMESPACE)}:Aggregator",
                     f"{await ctl.get_namespace_index(AGGREGATOR_NAMESPACE)}:RefusedCount"])).read_value()
            await asyncio.sleep(3 * plc.period / plc.speedup)  # a few PLC periods: the setpoints stay
            np.testing.assert_array_equal(plc.setpoints, before)
            assert plc.setpoint_writes == 0
            assert plc.intrusion_count == intrusions  # the aggregator forwarded nothing
            assert agg.refused == 3 + len(SETPOINTS) and refused >= 3
            assert agg.connections == 1 and agg.state == "connected"
        finally:
            stop.set()
            await agg_task
            line_task.cancel()
            await plc.stop_server()

    run(body)


def test_the_aggregator_says_bad_while_the_plc_is_down_and_recovers(line, free_endpoint):
    """Insecure demo: the PLC's server stopped (the line runs on) and started again.  Meanwhile the reader's
    session on the aggregator stays; its values are BadNoCommunication (the subscription is told, the state
    node says "disconnected: ..."), the HMI's reader pointed at the aggregator says disconnected without
    reconnecting; after the restart the values are good again and newer, on the same sessions."""
    env, params = line
    plc = TwinPLC(env, params, endpoint=free_endpoint(), speedup=50.0, seed=0)
    agg = Aggregator(plc.endpoint, free_endpoint(), interval=0.05, timeout=1.0, max_backoff=0.5)
    hmi = PlcReader(env.config.plant, agg.endpoint, refresh=0.1, timeout=2.0)
    statuses = []

    class Handler:
        def datachange_notification(self, node, val, data):
            statuses.append(data.monitored_item.Value.StatusCode.name)

    async def body():
        await plc.start_server()
        line_task = asyncio.create_task(plc.run())
        stop = asyncio.Event()
        agg_task = asyncio.create_task(agg.run(stop))
        hmi_task = None
        try:
            await asyncio.wait_for(agg.started.wait(), 30)
            hmi_task = asyncio.create_task(hmi.run(stop))
            async with Client(agg.endpoint, timeout=4) as client:
                cycle, = await line_nodes(client, "Cycle")
                state = await state_node(client)
                sub = await client.create_subscription(20, Handler())
                await sub.subscribe_data_change([cycle])
                await wait_for(lambda: (hmi.state == "connected"), 10, f"the HMI connected: {hmi.error}")
                before = await cycle.read_value()

                await plc.stop_server()
                await wait_for(cycle_bad(cycle), 10, "Bad while down")
                assert (await state.read_value()).startswith("disconnected: ")
                assert agg.state == "disconnected"
                await wait_for(lambda: (hmi.state == "disconnected"), 5, "the HMI says disconnected")
                assert "BadNoCommunication" in hmi.error and hmi.connections == 1, (hmi.error, hmi.connections)
                await wait_for(lambda: ("BadNoCommunication" in statuses), 5, f"notified: {statuses}")
                await asyncio.sleep(1.0)  # down for a while: still Bad (the aggregator keeps retrying)
                assert not (await cycle.read_data_value(raise_on_bad_status=False)).StatusCode.is_good()

                await plc.start_server()
                await wait_for(cycle_good(cycle), 15, "good again after the PLC's restart")
                assert await cycle.read_value() > before
                # Reconnected: once, or more where a session opened under load was dropped (3 seen, with three test
                # processes on two cores); then it stays: no reconnecting in a loop.
                assert await state.read_value() == "connected" and agg.connections >= 2
                settled = agg.connections
                await asyncio.sleep(1.0)
                assert agg.connections == settled and agg.state == "connected", (agg.connections, settled)
                await wait_for(lambda: (hmi.state == "connected"), 5, f"the HMI back: {hmi.error}")
                assert hmi.connections == 1  # its session to the aggregator was never lost
                # The subscription's notification of the good value may arrive after the read above saw it.
                await wait_for(lambda: statuses[-1] == "Good", 5, f"notified good again: {statuses[-5:]}")
        finally:
            stop.set()
            await asyncio.gather(agg_task, *([hmi_task] if hmi_task else []))
            line_task.cancel()
            await plc.stop_server()

    run(body)


def cycle_bad(node):
    async def check():
        dv = await node.read_data_value(raise_on_bad_status=False)
        return dv.StatusCode.name == "BadNoCommunication" and dv.Value.Value is None
    return check


def cycle_good(node):
    async def check():
        return (await node.read_data_value(raise_on_bad_status=False)).StatusCode.is_good()
    return check


def test_aggregate_cli_refuses_bad_arguments_before_connecting(tmp_path, capsys, free_endpoint, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("JAXFORGE_OPCUA_PASSWORD", raising=False)
    assert main(["aggregate"]) == 2
    assert "no password for user 'aggregator'" in capsys.readouterr().err
    (tmp_path / "pw").write_text("agg-secret-1")
    assert main(["aggregate", "--password-file", str(tmp_path / "pw"), "--users", str(tmp_path / "none.txt")]) == 2
    assert "no users in" in capsys.readouterr().err
    assert main(["aggregate", "--insecure", "--upstream", "http://plc:4840/"]) == 2
    assert "--upstream must be an OPC-UA endpoint" in capsys.readouterr().err
    ep = free_endpoint()
    assert main(["aggregate", "--insecure", "--upstream", ep, "--endpoint", ep]) == 2
    assert "needs its own" in capsys.readouterr().err
    assert main(["aggregate", "--insecure", "--interval", "0"]) == 2
    assert "--interval must be in" in capsys.readouterr().err
    assert not (tmp_path / "pki").exists()  # nothing made for a refused start
