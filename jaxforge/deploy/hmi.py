"""``python -m jaxforge.deploy hmi``: the operator screen, a web page served from the edge box.

Two sources, both read only:

* the **PLC** over OPC-UA (:class:`PlcReader`), or the aggregating server in front of it (``python -m
  jaxforge.deploy aggregate``: the same address space; Bad values there mean it has lost the PLC, and the
  screen says "disconnected" while its session stays), as a client with the operator role: with the default
  security its own certificate folder (``--pki``, default ``pki/hmi``; the PLC must trust its certificate and
  it the PLC's), a user and a password as the controller takes them; ``--insecure`` for a local demo.  It
  polls the line's values every ``refresh`` s and, when a read fails or the PLC goes away, says
  "disconnected" and builds a new client with a growing back-off until the PLC answers again;
* the **controller's record** (:class:`RecordReader`, optional): the SQLite database of ``control --record``
  opened read-only per poll (WAL: a consistent snapshot while the controller writes), for what only the
  controller knows: which model is in charge, the shield's interventions, its events, the pieces of the last
  bars.

What is drawn comes from the line description file (``--line``): the zones and their coils at their positions,
the pyrometers, the limits; the PLC is checked against it on connection (pyrometers, zones, setpoint nodes).
The page (``static/hmi.html``, ``static/hmi.js``: plain HTML, SVG and JavaScript, no build step, nothing
fetched from outside) gets the layout once (``/api/layout``) and then a snapshot per refresh over server-sent
events (``/api/stream``; ``/api/state`` gives one).  The web server answers GET only: nothing on the page can
change the line.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sqlite3
import time
from pathlib import Path

import numpy as np

from jaxforge.deploy.nodes import (CONTROLLER_STATUS, DEFAULT_ENDPOINT, LEASE, NAMESPACE_URI, OBJECT, SOFT_SENSOR,
                                   SetupError, setpoint_names)
from jaxforge.deploy.security import HMI_URI, ClientSecurity

log = logging.getLogger("jaxforge.deploy.hmi")

STATIC = Path(__file__).parent / "static"
#: What the screen reads from the PLC every refresh (a line must offer these) ...
PLC_NODES = ("Cycle", "ControlPeriod", "Speedup", "SimTime", "BarNumber", "BarTime", "Mode", "HoldTime",
             "HeadPosition", "TailPosition", "PyrometerTemperature", "PyrometerBarPresent", "ZonePower",
             "PieceExitTemperature", "PiecesCut", "AlarmOverTemperature", "AlarmWatchdog", "AlarmText")
#: ... and these where it has them (the twin's soft sensor, the controller's status, the lease, the intruder
#: alarm, the PLC's recipe).
OPTIONAL_NODES = SOFT_SENSOR + CONTROLLER_STATUS + LEASE + ("AlarmIntruder", "IntruderCount")
DEFAULT_HTTP = "127.0.0.1:8480"


def clean(value):
    """JSON-ready (strict JSON for the browser's parser): numpy to Python, NaN and inf to None."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [clean(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def line_layout(plant) -> dict:
    """What the page draws, from the line description: every zone with its coils (m from the line entry), the
    pyrometers, the bar, the limits."""
    start, end = plant.coil_positions()
    zones, k = [], 0
    for i, z in enumerate(plant.zones):
        coils = [[float(start[k + c]), float(end[k + c])] for c in range(z.coils)]
        k += z.coils
        zones.append(dict(name=z.name, controlled=bool(z.controlled), max_power_w=float(z.max_power),
                          recipe_w=float(z.production_power), coils=coils,
                          setpoint=f"ZonePowerSetpoint{i + 1}" if z.controlled else None))
    spec = plant.spec
    return clean(dict(
        name=plant.name, source=str(plant.source), summary=plant.summary(), line_length_m=plant.line_length,
        exit_gap_m=plant.exit_gap, bar_length_m=plant.bar_length, ambient_c=plant.ambient_temperature,
        zones=zones, pyrometers=[float(x) for x in plant.pyrometer_positions()],
        pyrometer_zone=[int(z) for z in plant.pyrometer_zones()],
        limits=dict(target_c=spec.target, desired_c=[spec.desired_low, spec.desired_high],
                    required_c=[spec.required_low, spec.required_high], max_temperature_c=spec.max_temperature)))


class PlcReader:
    """The PLC's values, polled by an operator-role OPC-UA client that reconnects on its own.

    ``state``: "connecting", "connected", "disconnected" (a fault; retried with back-off from 0.2 s, doubling
    up to ``max_backoff``) or "setup error" (the server is not the line of ``plant``: retried every
    ``max_backoff`` s, the PLC may be reconfigured).  ``values``: the last values read (name -> value),
    ``updated``: their wall time; ``cycle_changed``: the wall time the cycle counter last moved."""

    def __init__(self, plant, endpoint: str = DEFAULT_ENDPOINT, security: ClientSecurity | None = None,
                 refresh: float = 0.5, timeout: float = 2.0, max_backoff: float = 5.0):
        self.plant, self.endpoint = plant, endpoint
        self.security = security if security is not None else ClientSecurity(insecure=True, uri=HMI_URI)
        self.refresh, self.timeout, self.max_backoff = float(refresh), float(timeout), float(max_backoff)
        self.setpoints = setpoint_names(plant.controlled_zones)
        self.state, self.error, self.connections = "connecting", "", 0
        self.values, self.updated, self.cycle_changed, self.disconnected_since = {}, None, None, time.time()

    async def _nodes(self, client) -> dict:
        from asyncua import ua

        try:
            idx = await client.get_namespace_index(NAMESPACE_URI)
            obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
        except (ValueError, ua.UaStatusCodeError) as err:
            raise SetupError(f"{self.endpoint} has no {OBJECT} object in {NAMESPACE_URI} ({err})") from None
        nodes, missing = {}, []
        for name in PLC_NODES + self.setpoints + OPTIONAL_NODES:
            try:
                nodes[name] = await obj.get_child(f"{idx}:{name}")
            except ua.UaStatusCodeError:
                if name not in OPTIONAL_NODES:
                    missing.append(name)
        if missing:
            raise SetupError(f"{self.endpoint} has no node(s) {missing} under {OBJECT}: not the line of "
                             f"{self.plant.source} (--line)")
        pyro, power = await client.read_values([nodes["PyrometerTemperature"], nodes["ZonePower"]])
        if pyro is None or power is None:  # an aggregating server whose PLC is away: Bad, no values
            raise ConnectionError(f"{self.endpoint} has no values of the line (Bad: an aggregating server that "
                                  f"has lost the PLC?)")
        if len(pyro) != self.plant.n_pyrometers or len(power) != self.plant.n_zones:
            raise SetupError(f"{self.endpoint} has {len(pyro)} pyrometers and {len(power)} zones, the line file "
                             f"{self.plant.source} (--line) {self.plant.n_pyrometers} and {self.plant.n_zones}")
        return nodes

    def _down(self, state: str, error: str) -> None:
        if self.state == "connected":
            self.disconnected_since = time.time()
            log.warning("PLC %s: %s (%s)", self.endpoint, state, error)
        self.state, self.error = state, error

    async def run(self, stop: asyncio.Event) -> None:
        """Poll until ``stop`` is set, reconnecting on any fault."""
        from asyncua import Client, ua

        delay = 0.2
        while not stop.is_set():
            client = Client(self.endpoint, timeout=self.timeout)
            try:
                await self.security.apply(client)
                await client.connect()
            except Exception as err:  # noqa: BLE001 - refused, down, unreachable: the same for the screen
                self._down("disconnected", f"{type(err).__name__}: {err}".strip(": "))
                await _wait(stop, delay)
                delay = min(2.0 * delay, self.max_backoff)
                continue
            try:
                nodes = await self._nodes(client)
                names, read = list(nodes), list(nodes.values())
                self.connections += 1
                self.state, self.error, delay = "connected", "", 0.2
                log.info("PLC %s: connected (connection %d)", self.endpoint, self.connections)
                while not stop.is_set():
                    results = await client.read_attributes(read, ua.AttributeIds.Value)
                    status = results[names.index("Cycle")].StatusCode
                    if status is not None and not status.is_good():
                        # An aggregating server (python -m jaxforge.deploy aggregate) that has lost the PLC: its
                        # values are Bad; the session to it stays, the screen says the PLC is not reached.
                        self._down("disconnected", f"{status.name}: {self.endpoint} does not reach the PLC")
                        await _wait(stop, self.refresh)
                        continue
                    values = dict(zip(names, [r.Value.Value if r.Value is not None else None for r in results]))
                    now = time.time()
                    if self.state != "connected":
                        log.info("PLC %s: values good again", self.endpoint)
                        self.state, self.error = "connected", ""
                    if values.get("Cycle") != self.values.get("Cycle"):
                        self.cycle_changed = now
                    self.values, self.updated = values, now
                    await _wait(stop, self.refresh)
            except SetupError as err:
                self._down("setup error", str(err))
                await _wait(stop, self.max_backoff)
            except Exception as err:  # noqa: BLE001 - a lost connection or a failed read: a new client
                self._down("disconnected", f"{type(err).__name__}: {err}".strip(": "))
                await _wait(stop, delay)
                delay = min(2.0 * delay, self.max_backoff)
            finally:
                try:
                    await asyncio.wait_for(client.disconnect(), timeout=self.timeout)
                except Exception:  # noqa: BLE001 - the connection may be gone already
                    pass

    def snapshot(self) -> dict:
        now = time.time()
        v = self.values if self.state == "connected" else {}
        period = None
        if v.get("ControlPeriod") and v.get("Speedup"):
            period = float(v["ControlPeriod"]) / float(v["Speedup"])
        # The PLC answers but its cycle does not move: the line (or its publishing) stopped.
        stale = bool(v) and self.cycle_changed is not None and period is not None and (
            now - self.cycle_changed > max(2.0, 5.0 * period))
        return dict(state=self.state, error=self.error, endpoint=self.endpoint, connections=self.connections,
                    age_s=None if self.updated is None else now - self.updated, stale=stale,
                    disconnected_for_s=None if self.state == "connected" else now - self.disconnected_since,
                    values=v, last_values=self.values if self.state != "connected" else {})


async def _wait(stop: asyncio.Event, seconds: float) -> None:
    try:
        await asyncio.wait_for(stop.wait(), timeout=seconds)
    except asyncio.TimeoutError:
        pass


class RecordReader:
    """The controller's record (:mod:`jaxforge.deploy.record`), read-only: the last cycle, the interventions of
    the last ``window`` cycles, the last events, the pieces of the last ``bars`` bars.  A record that does not
    exist yet (the controller has not started) is reported as such, not an error."""

    def __init__(self, path, bars: int = 3, window: int = 120, events: int = 12):
        self.path, self.bars, self.window, self.n_events = Path(path), int(bars), int(window), int(events)

    def check(self) -> None:
        """ValueError (naming ``--record``) if the file exists and is not a controller's record."""
        if self.path.exists():
            out = self.read()
            if out["state"] == "error":
                raise ValueError(f"--record {self.path}: {out['error']}")

    def read(self) -> dict:
        if not self.path.is_file():
            return dict(state="absent", path=str(self.path))
        try:
            db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=1.0)
        except sqlite3.Error as err:
            return dict(state="error", path=str(self.path), error=f"cannot open: {err}")
        try:
            db.execute("BEGIN")  # one snapshot for every query
            try:
                meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
            except sqlite3.DatabaseError as err:
                return dict(state="error", path=str(self.path), error=f"not a jaxforge record ({err})")
            if "fields" not in meta:
                return dict(state="error", path=str(self.path), error="not a jaxforge record (no 'fields' in meta)")
            fields = json.loads(meta["fields"])
            cur = db.execute("SELECT * FROM cycles ORDER BY time_s DESC LIMIT ?", (self.window,))
            cols = [d[0] for d in cur.description]
            rows = [dict(zip(cols, r)) for r in cur.fetchall()]
            events = [dict(wall_time=_float(w), cycle=c, event=e) for w, c, e in db.execute(
                "SELECT wall_time, cycle, event FROM events ORDER BY id DESC LIMIT ?", (self.n_events,))]
            bars = [b for (b,) in db.execute("SELECT DISTINCT bar FROM pieces ORDER BY bar DESC LIMIT ?",
                                             (self.bars,))][::-1]
            pieces = []
            for b in bars:
                t = [x for (x,) in db.execute("SELECT exit_temperature_c FROM pieces WHERE bar = ? ORDER BY piece",
                                              (b,))]
                pieces.append(dict(bar=int(b), exit_c=t))
            counts = {t: db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("cycles", "pieces",
                                                                                          "events")}
        except sqlite3.Error as err:
            return dict(state="error", path=str(self.path), error=str(err))
        finally:
            db.close()
        shielded = [(r.get("cycle"), r["time_s"], _int(r.get("shielded"))) for r in rows]
        filtered = [(r.get("cycle"), r["time_s"], _int(r.get("filtered"))) for r in rows] if "filtered" in fields \
            else []
        return dict(state="ok", path=str(self.path), counts=counts, last=rows[0] if rows else None,
                    controller=json.loads(meta["controller"]) if "controller" in meta else None,
                    interventions=dict(
                        window=len(rows), shield_cycles=sum(1 for *_, n in shielded if n),
                        shield_zone_cycles=sum(n for *_, n in shielded),
                        filter_cycles=sum(1 for *_, n in filtered if n),
                        recent=[dict(cycle=c, time_s=t, kind="shield", zones=n) for c, t, n in shielded if n][:8]
                        + [dict(cycle=c, time_s=t, kind="filter", zones=n) for c, t, n in filtered if n][:8]),
                    events=events, pieces=pieces)


def _float(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _int(x) -> int:
    try:
        return int(float(x))
    except (TypeError, ValueError):
        return 0


def in_charge(plc: dict, record: dict | None, now: float | None = None) -> dict:
    """Who drives the line, as far as the PLC and the record say: ``who`` one of "DRL_n", "DRL_wh", "MPC",
    "recipe fallback", "shadow", "standby", "controller", "none", "unknown", with ``detail`` in words."""
    now = time.time() if now is None else now
    v = plc.get("values") or {}
    if plc.get("state") != "connected":
        return dict(who="unknown", detail=f"PLC {plc.get('state')}")
    if v.get("AlarmWatchdog"):
        return dict(who="recipe fallback", detail="the PLC's watchdog: no controller heartbeat, the PLC runs the "
                                                  "recipe powers")
    holder = v.get("ControllerId") or ""
    period = float(v.get("ControlPeriod", 5.0)) / float(v.get("Speedup", 1.0) or 1.0)
    last = (record or {}).get("last")
    if last is not None:
        fresh = _float(last.get("wall_time")) is not None and now - float(last["wall_time"]) < max(5.0, 5 * period)
        events = (record or {}).get("events") or []
        newest = events[0] if events else None
        if newest and str(newest["event"]).startswith("stale data") and "wrote the recipe" in newest["event"] and (
                newest["wall_time"] or 0) >= float(last.get("wall_time") or 0) and now - newest["wall_time"] < max(
                10.0, 10 * period):
            return dict(who="recipe fallback", detail="the controller: no new cycle from the PLC (stale data), it "
                                                      "wrote the recipe powers")
        if fresh:
            status, model = str(last.get("status", "")), str(last.get("model", ""))
            if status == "shadow":
                return dict(who="shadow", detail=f"{model} in shadow mode (writes nothing); the line's setpoints "
                                                 f"are {'from ' + holder if holder else 'its own'}")
            if status.startswith("lease refused"):
                return dict(who="standby", detail=f"{model}: lease refused, {holder or 'nobody'} holds the line")
            roles = (record or {}).get("controller") or {}
            who = ("MPC" if model.startswith("mpc(") else "DRL_wh" if model and model == roles.get("hold")
                   else "DRL_n" if model and model == roles.get("normal") else "controller")
            return dict(who=who, detail=f"{model} ({holder or 'no lease'}): {status}")
    if holder:
        return dict(who="controller", detail=f"{holder} holds the line (no recent record to say which model)")
    return dict(who="none", detail="no controller holds the line: the PLC runs the last setpoints")


class Hmi:
    """The screen's data: the PLC reader, the record reader (``record`` None: none) and the line's layout."""

    def __init__(self, plant, plc: PlcReader, record: RecordReader | None = None):
        self.plant, self.plc, self.record = plant, plc, record
        self.layout = line_layout(plant)
        self._cache, self._cached_at = None, 0.0

    def snapshot(self) -> dict:
        """The state the page shows (strict-JSON ready), built at most once per half refresh whatever the
        number of browsers."""
        now = time.time()
        if self._cache is not None and now - self._cached_at < 0.5 * self.plc.refresh:
            return self._cache
        plc = self.plc.snapshot()
        record = self.record.read() if self.record is not None else None
        v = plc["values"]
        # The PLC's alarms, as its Boolean nodes say (AlarmText gives them in words); then the screen's own.
        active = [node for node in ("AlarmOverTemperature", "AlarmWatchdog", "AlarmDrift", "AlarmIntruder")
                  if v.get(node)]
        alarms = []
        if plc["state"] != "connected":
            alarms.append(dict(node="PLC", text=f"PLC {plc['state']}: {plc['error']}"))
        elif plc["stale"]:
            alarms.append(dict(node="PLC", text="PLC: the cycle counter does not move"))
        if record is not None and record["state"] == "error":
            alarms.append(dict(node="record", text=f"record: {record['error']}"))
        self._cache = clean(dict(time=now, plc=plc, record=record, in_charge=in_charge(plc, record, now),
                                 active_alarms=active, alarms=alarms, alarm_text=v.get("AlarmText", ""),
                                 drift_text=v.get("DriftText", "")))
        self._cached_at = now
        return self._cache


def parse_http(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of ``--http``; ValueError naming the flag."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise ValueError(f"--http must be HOST:PORT (e.g. {DEFAULT_HTTP}), got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--http PORT must be a number in 1..65535, got {port!r}") from None
    if not 1 <= number <= 65535:
        raise ValueError(f"--http PORT must be in 1..65535, got {number}")
    return host.strip("[]"), number


def make_app(hmi: Hmi, stop: asyncio.Event | None = None):
    """The aiohttp application: the page, its scripts, the layout, the state, the stream (which ends when
    ``stop`` is set: a server shutting down does not wait on its browsers).  GET only."""
    stop = stop or asyncio.Event()
    try:
        from aiohttp import web
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("the HMI needs aiohttp: pip install 'jaxforge[deploy]'") from err

    async def index(request):
        return web.FileResponse(STATIC / "hmi.html", headers={"Cache-Control": "no-store"})

    async def layout(request):
        return web.json_response(hmi.layout)

    async def state(request):
        return web.json_response(hmi.snapshot(), dumps=_dumps)

    async def stream(request):
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        try:
            while not stop.is_set():
                await resp.write(f"data: {_dumps(hmi.snapshot())}\n\n".encode())
                await _wait(stop, hmi.plc.refresh)
        except ConnectionResetError:  # the browser went away
            pass
        return resp

    async def no_icon(request):
        return web.Response(status=204)

    app = web.Application()
    app.router.add_get("/", index)
    app.router.add_get("/favicon.ico", no_icon)
    app.router.add_get("/api/layout", layout)
    app.router.add_get("/api/state", state)
    app.router.add_get("/api/stream", stream)
    app.router.add_static("/static/", STATIC)
    return app


def _dumps(obj) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


async def serve(hmi: Hmi, host: str, port: int, stop: asyncio.Event | None = None) -> None:
    """Serve the page on ``host:port`` and poll the PLC until ``stop`` (None: forever)."""
    from aiohttp import web

    stop = stop or asyncio.Event()
    runner = web.AppRunner(make_app(hmi, stop), access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    try:
        await site.start()
    except OSError as err:
        await runner.cleanup()
        raise ValueError(f"--http {host}:{port}: cannot listen there ({err.strerror or err})") from None
    log.info("HMI on http://%s:%d/ (PLC %s%s)", host, port, hmi.plc.endpoint,
             f", record {hmi.record.path}" if hmi.record else "")
    print(f"HMI on http://{host}:{port}/", flush=True)
    poll = asyncio.create_task(hmi.plc.run(stop))
    try:
        await stop.wait()
    finally:
        stop.set()
        await asyncio.gather(poll, return_exceptions=True)
        await runner.cleanup()
