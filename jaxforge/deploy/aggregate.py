"""``python -m jaxforge.deploy aggregate``: an aggregating OPC-UA server in front of the line's PLC.

What plants do: the readers (operator screens, historians, dashboards) do not each hold a session on the PLC;
one aggregating server does, and serves them.  The PLC then answers one reader, however many there are; the
readers' sessions, subscriptions, reads and handshakes are this server's work, on its own process (its own box
on a plant), not the PLC's.

* **Upstream**: one session on the PLC (:class:`Aggregator`), as the operator screen's reader does it
  (:class:`jaxforge.deploy.security.ClientSecurity`): secured by default with its own certificate
  (``pki/aggregator``, application URI ``urn:jaxforge:aggregator``; the PLC must trust it and it the PLC) and a
  user with the operator role (read only); ``--insecure`` for a demo.  It browses the PLC's ``HeatingLine``
  once per connection and subscribes to every variable of it (one subscription, one monitored item per
  variable, publishing interval ``interval``) and to its AlarmConditionType events.  A lost connection (no
  answer within ``timeout`` to the watch read every ``timeout`` s, or a failed request) is retried with a new
  client after 0.2 s, doubling up to ``max_backoff``, as the HMI's reader does.
* **Downstream**: its own endpoint with the PLC's address space copied: the same namespace
  (``urn:jaxforge:forging-line``), node ids (``HeatingLine.<name>``), browse names, data types, array
  dimensions, AnalogItemType with the same EURange and EngineeringUnits; each value with the PLC's status and
  source timestamp (the server timestamp is this server's); every alarm event of the PLC raised again from
  this server's ``HeatingLine`` with the PLC's time, condition name, severity, message and states.  Secured
  as the PLC is (:func:`jaxforge.deploy.security.secure_server`: Basic256Sha256 and Aes256Sha256RsaPss
  SignAndEncrypt, user names from a password file, pinned certificates, the ruleset, the channel without
  security closed); ``--insecure``: SecurityPolicy None, anonymous readers.
* **Read only for everyone**: every write is refused, whatever the role: a variable the PLC lets some role
  write (a setpoint, the lease) with ``BadUserAccessDenied`` (a writer must go to the PLC itself), any other
  with ``BadNotWritable``; nothing is forwarded.  Each refusal is counted (``Aggregator.RefusedCount``), as
  are refused logins, certificates and requests, and logged.
* **While the PLC is away** every copied value is Bad, ``BadNoCommunication`` (OPC-UA's code for a data
  source that is configured but not reached; the value is null, as OPC-UA wants for a Bad status), and
  ``Aggregator.UpstreamState`` (namespace ``urn:jaxforge:aggregator``) says "disconnected: <why>"; the
  readers' sessions stay.  When the PLC is back its values come back with their own timestamps.  The endpoint
  opens once the PLC has been browsed the first time (the address space is the PLC's); if a reconnected PLC
  has another address space (another line, ``--soft-sensor``), the endpoint is rebuilt with it.
"""

from __future__ import annotations

import asyncio
import datetime
import logging
import time

from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT, SetupError
from jaxforge.deploy.plc import _ua, add_variable, line_server
from jaxforge.deploy.security import AGGREGATOR_URI, ClientSecurity, ServerSecurity, guard_none_channel

log = logging.getLogger("jaxforge.deploy.aggregate")

#: The aggregator's own nodes (its state), in a namespace of their own beside the line's.
AGGREGATOR_NAMESPACE = "urn:jaxforge:aggregator"
STATE_NODES = ("UpstreamEndpoint", "UpstreamState", "UpstreamConnections", "RefusedCount")
DOWN_STATUS = "BadNoCommunication"


def _now():
    return datetime.datetime.now(datetime.timezone.utc)


class Aggregator:
    """One upstream session on the PLC at ``upstream``, the PLC's ``HeatingLine`` served read-only on
    ``endpoint``.  ``state``: "connecting", "connected", "disconnected"; ``error``: why not connected."""

    def __init__(self, upstream: str, endpoint: str, upstream_security: ClientSecurity | None = None,
                 security: ServerSecurity | None = None, interval: float = 0.1, timeout: float = 2.0,
                 max_backoff: float = 5.0):
        if upstream.rstrip("/") == endpoint.rstrip("/"):
            raise ValueError(f"--endpoint {endpoint} is the PLC's (--upstream): the aggregator needs its own")
        self.upstream, self.endpoint = upstream, endpoint
        self.upstream_security = upstream_security if upstream_security is not None else ClientSecurity(
            insecure=True, uri=AGGREGATOR_URI)
        self.security = security if security is not None else ServerSecurity(insecure=True,
                                                                             anonymous_role="operator")
        self.interval, self.timeout, self.max_backoff = float(interval), float(timeout), float(max_backoff)
        self.state, self.error, self.connections = "connecting", "", 0
        self.refused, self.refusals = 0, []  # refused writes, logins, certificates, requests
        self.forwarded = self.events_forwarded = 0
        self.server, self.layout = None, None
        self.started = asyncio.Event()  # the endpoint is open
        self._tasks, self._remote, self.nodes, self.generation = set(), {}, {}, 0

    # ------------------------------------------------------------------------------------- upstream
    async def _browse(self, client) -> dict:
        """The PLC's line variables: name -> dict(remote node, vtype, value, writable, eu (EURange,
        EngineeringUnits) or None)."""
        _, ua = _ua()
        try:
            idx = await client.get_namespace_index(NAMESPACE_URI)
            obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
        except (ValueError, ua.UaStatusCodeError) as err:
            raise SetupError(f"{self.upstream} has no {OBJECT} object in {NAMESPACE_URI} ({err})") from None
        nodes = await obj.get_children(nodeclassmask=ua.NodeClass.Variable)
        if not nodes:
            raise SetupError(f"{self.upstream}: {OBJECT} has no variables")
        self._upstream_object = obj
        names = [r.Value.Value.Name for r in await client.read_attributes(nodes, ua.AttributeIds.BrowseName)]
        types = [r.Value.Value for r in await client.read_attributes(nodes, ua.AttributeIds.DataType)]
        access = [r.Value.Value for r in await client.read_attributes(nodes, ua.AttributeIds.AccessLevel)]
        values = await client.read_attributes(nodes, ua.AttributeIds.Value)
        out, props = {}, []
        for node, name, dtype, level, dv in zip(nodes, names, types, access, values):
            if dv.Value is None or dv.Value.Value is None:
                raise ConnectionError(f"the PLC's {name} has no value ({dv.StatusCode})")
            analog = (await node.read_type_definition()) == ua.NodeId(ua.ObjectIds.AnalogItemType)
            out[name] = dict(node=node, vtype=ua.VariantType(dtype.Identifier), value=dv.Value.Value,
                             writable=bool(level & ua.AccessLevel.CurrentWrite.mask), eu=None)
            if analog:
                props.append((name, await node.get_child("0:EURange"), await node.get_child("0:EngineeringUnits")))
        if props:
            got = await client.read_values([p for _, *pair in props for p in pair])
            for k, (name, *_) in enumerate(props):
                out[name]["eu"] = (got[2 * k], got[2 * k + 1])
        return out

    @staticmethod
    def _signature(layout: dict):
        """What the copied address space is made of (a PLC that differs in it needs a rebuilt endpoint)."""
        return tuple((name, v["vtype"], isinstance(v["value"], list) and len(v["value"]), v["writable"],
                      None if v["eu"] is None else (v["eu"][0].Low, v["eu"][0].High, v["eu"][1].UnitId))
                     for name, v in layout.items())

    def _down(self, error: str) -> None:
        if self.state == "connected":
            log.warning("PLC %s: disconnected (%s); the copies are %s", self.upstream, error, DOWN_STATUS)
        self.state, self.error = "disconnected", error

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Hold the upstream session and serve until ``stop`` (None: forever), reconnecting on any fault."""
        from asyncua import Client

        _, ua = _ua()
        stop = stop or asyncio.Event()
        delay = 0.2
        try:
            while not stop.is_set():
                client = Client(self.upstream, timeout=self.timeout)
                try:
                    await self.upstream_security.apply(client)
                    await client.connect()
                except Exception as err:  # noqa: BLE001 - refused, down, unreachable: the same here
                    await self._mark_down(f"{type(err).__name__}: {err}".strip(": "))
                    await _wait(stop, delay)
                    delay = min(2.0 * delay, self.max_backoff)
                    continue
                try:
                    layout = await self._browse(client)
                    if self.server is None or self._signature(layout) != self._signature(self.layout):
                        await self._build(layout)
                    self._remote = {v["node"].nodeid: name for name, v in layout.items()}
                    self.generation += 1  # notifications of an earlier session are dropped from now on
                    self.connections += 1
                    self.state, self.error, delay = "connected", "", 0.2
                    await self._write_state()  # before the values: a good value means a connected PLC
                    seen = self.forwarded
                    sub = await client.create_subscription(self.interval * 1e3, _Handler(self, self.generation))
                    await sub.subscribe_data_change([v["node"] for v in layout.values()])
                    await sub.subscribe_events(self._upstream_object, ua.ObjectIds.AlarmConditionType)
                    if not self.started.is_set():  # open once the subscription's first values are in
                        t_end = time.monotonic() + self.timeout
                        while self.forwarded - seen < len(layout) and time.monotonic() < t_end:
                            await asyncio.sleep(0.02)
                        await self._open()
                    log.info("PLC %s: connected (connection %d), %d variables served on %s", self.upstream,
                             self.connections, len(layout), self.endpoint)
                    watch = client.get_node(ua.ObjectIds.Server_ServerStatus_State)
                    while not stop.is_set():  # the watch read: a PLC that stopped answering is down
                        await asyncio.wait_for(watch.read_value(), self.timeout)
                        await _wait(stop, self.timeout)
                except Exception as err:  # noqa: BLE001 - a lost connection, a failed request, a server that is
                    # not the line's PLC (SetupError: it may be reconfigured): a new client, with back-off
                    await self._mark_down(f"{type(err).__name__}: {err}".strip(": "))
                    await _wait(stop, delay)
                    delay = min(2.0 * delay, self.max_backoff)
                finally:
                    try:
                        await asyncio.wait_for(client.disconnect(), timeout=self.timeout)
                    except Exception:  # noqa: BLE001 - the connection may be gone already
                        pass
        finally:
            if self.server is not None:
                server, self.server = self.server, None
                if self.started.is_set():
                    self.started.clear()
                    await server.stop()

    async def _mark_down(self, error: str) -> None:
        """Every copy Bad (null value, ``BadNoCommunication``) and the state node says why."""
        was = self.state
        self.generation += 1
        self._down(error)
        if self.server is None or was == "disconnected":
            if self.server is not None:
                await self._write_state()
            return
        _, ua = _ua()
        now = _now()
        bad = ua.StatusCode(getattr(ua.StatusCodes, DOWN_STATUS))
        for node in self.nodes.values():
            await self.server.write_attribute_value(node.nodeid, ua.DataValue(StatusCode=bad, ServerTimestamp=now))
        await self._write_state()

    async def forward(self, remote_nodeid, dv, generation: int) -> None:
        """A value of the PLC (a data change): onto its copy, with the PLC's status and source timestamp.
        Dropped if it comes from an earlier session (``generation``): a late value must not undo the Bad."""
        name = self._remote.get(remote_nodeid)
        if name is None or self.server is None or generation != self.generation:
            return
        _, ua = _ua()
        await self.server.write_attribute_value(self.nodes[name].nodeid, ua.DataValue(
            dv.Value, StatusCode=dv.StatusCode, SourceTimestamp=dv.SourceTimestamp, ServerTimestamp=_now()))
        self.forwarded += 1

    async def forward_event(self, event, generation: int) -> None:
        """An alarm event of the PLC raised again from this server's ``HeatingLine``, with its time."""
        if self.server is None or generation != self.generation:
            return
        ev = self._alarm_events.event
        for field in ("ConditionName", "Severity", "Retain", "ActiveState", "ActiveState/Id", "EnabledState",
                      "EnabledState/Id", "AckedState/Id", "SourceName"):
            if hasattr(event, field):
                setattr(ev, field, getattr(event, field))
        ev.SourceNode = self._alarm_source
        message = getattr(event, "Message", None)
        await self._alarm_events.trigger(time_attr=getattr(event, "Time", None) or _now(),
                                         message=getattr(message, "Text", None) or str(message or ""))
        self.events_forwarded += 1

    # ------------------------------------------------------------------------------------- downstream
    def refusal(self, text: str) -> None:
        """A refused write, login, certificate or request of a reader: counted and logged."""
        self.refused += 1
        self.refusals.append((time.time(), text))
        del self.refusals[:-1000]
        log.warning("refused: %s", text)
        try:  # the count on the state node, soon (called from asyncua's synchronous checks)
            task = asyncio.get_running_loop().create_task(self._write_state())
        except RuntimeError:
            return
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _build(self, layout: dict) -> None:
        """(Re)build the endpoint with the PLC's address space ``layout`` (opened by :meth:`_open`)."""
        _, ua = _ua()
        if self.server is not None:
            log.warning("the PLC's address space changed: the endpoint %s is rebuilt", self.endpoint)
            server, self.server = self.server, None
            if self.started.is_set():
                self.started.clear()
                await server.stop()
        server, idx, obj = await line_server(self.endpoint, "jaxforge aggregating server", AGGREGATOR_URI,
                                             self.security, self.refusal, cert_name="jaxforge aggregator")
        # Read only here whatever the PLC allows: the access level says so to a browsing client.
        self.nodes = {name: await add_variable(server, obj, idx, name, v["value"], v["vtype"], False, v["eu"])
                      for name, v in layout.items()}
        self._local = {node.nodeid: name for name, node in self.nodes.items()}
        self._writable_upstream = {name for name, v in layout.items() if v["writable"]}
        own = await server.register_namespace(AGGREGATOR_NAMESPACE)
        agg = await server.nodes.objects.add_object(ua.NodeId("Aggregator", own), ua.QualifiedName("Aggregator", own))
        self.state_nodes = {}
        for name, value, vtype in (("UpstreamEndpoint", self.upstream, ua.VariantType.String),
                                   ("UpstreamState", self.state, ua.VariantType.String),
                                   ("UpstreamConnections", self.connections, ua.VariantType.Int64),
                                   ("RefusedCount", self.refused, ua.VariantType.Int64)):
            self.state_nodes[name] = await agg.add_variable(ua.NodeId(f"Aggregator.{name}", own),
                                                            ua.QualifiedName(name, own), ua.Variant(value, vtype))
        self._alarm_events = await server.get_event_generator(ua.ObjectIds.AlarmConditionType, obj)
        self._alarm_source = obj.nodeid
        from asyncua.crypto.permission_rules import UserRole

        original = server.iserver.attribute_service.write

        async def write(params, user=None, **kw):
            # The server's own session (Admin, asyncua's internal writes) as asyncua does it; every reader's
            # session refused, item by item.
            if getattr(user, "role", None) == UserRole.Admin and not hasattr(user, "line_role"):
                return await original(params, user=user)
            return self._refuse_writes(params, user)

        server.iserver.attribute_service.write = write
        self.server, self.layout = server, layout

    async def _open(self) -> None:
        await self.server.start()
        if not self.security.insecure:
            guard_none_channel(self.server, self.refusal)
        self.started.set()
        log.info("aggregating %s on %s (%s)", self.upstream, self.endpoint,
                 "INSECURE" if self.security.insecure else "Basic256Sha256/Aes256Sha256RsaPss SignAndEncrypt")
        print(f"aggregating {self.upstream} on {self.endpoint}", flush=True)

    def _refuse_writes(self, params, user) -> list:
        _, ua = _ua()
        who = f"{getattr(user, 'line_role', '?')} {getattr(user, 'name', None)!r}"
        results = []
        for wv in params.NodesToWrite:
            name = self._local.get(wv.NodeId)
            if wv.NodeId not in self.server.iserver.aspace:
                code = "BadNodeIdUnknown"
            elif name in self._writable_upstream and wv.AttributeId == ua.AttributeIds.Value:
                code = "BadUserAccessDenied"  # writable on the PLC, by a writer's own session there
            else:
                code = "BadNotWritable"
            if code != "BadNodeIdUnknown":
                self.refusal(f"{who} wrote {name or wv.NodeId.to_string()} on the aggregator: refused ({code})")
            results.append(ua.StatusCode(getattr(ua.StatusCodes, code)))
        return results

    async def _write_state(self) -> None:
        if self.server is None:
            return
        _, ua = _ua()
        state = self.state if self.state == "connected" else f"{self.state}: {self.error}"
        now = _now()
        for name, value, vtype in (("UpstreamState", state, ua.VariantType.String),
                                   ("UpstreamConnections", self.connections, ua.VariantType.Int64),
                                   ("RefusedCount", self.refused, ua.VariantType.Int64)):
            await self.server.write_attribute_value(self.state_nodes[name].nodeid, ua.DataValue(
                ua.Variant(value, vtype), SourceTimestamp=now, ServerTimestamp=now))


class _Handler:
    """The upstream subscription's handler: data changes and events onto the aggregator's copies."""

    def __init__(self, aggregator: Aggregator, generation: int):
        self.aggregator, self.generation = aggregator, generation

    async def datachange_notification(self, node, val, data):
        await self.aggregator.forward(node.nodeid, data.monitored_item.Value, self.generation)

    async def event_notification(self, event):
        await self.aggregator.forward_event(event, self.generation)

    def status_change_notification(self, status):
        log.warning("PLC subscription status: %s", status)


async def _wait(stop: asyncio.Event, seconds: float) -> None:
    try:
        await asyncio.wait_for(stop.wait(), timeout=seconds)
    except asyncio.TimeoutError:
        pass
