"""``python -m jaxforge.deploy serve-twin``: the twin as the line's PLC behind an OPC-UA server.

The twin advances one control period per cycle, in (accelerated) real time, with the controlled zones'
powers last written to their ``ZonePowerSetpoint<k>`` nodes (one per controlled zone of the line file), and
publishes what the line's PLC would (see
:mod:`jaxforge.deploy.nodes`).  Bars follow each other: when one has left the line the next one starts,
drawn from the scenario.  With a production env (``serve-twin --mode production``) bars run end to end and the
line stops and restarts by itself (``stops``: drawn without end from the line file's ``[production]``), the
line's interlock on the fixed zones in the PLC; the front bar is "the bar" and every bar that leaves goes into
the history (docs/production.md, "Deployed").

By default it publishes what a real line measures (pyrometers, powers, position, mode); its own segment
temperatures (``SegmentTemperature``, ``SegmentOnLine``) only with ``soft_sensor=True``, for the paper's
demonstration.  The plant it plays may differ from the controller's twin (``serve-twin --plant``, faulty
pyrometers: the env it is given says so).

Writes to a setpoint are checked before they reach the address space: a value that is not a Double is
rejected with ``BadTypeMismatch``, one that is NaN, infinite or outside ``[0, P_max]`` with
``BadOutOfRange``; the setpoint keeps its value and the server goes on.  A PLC-side watchdog runs the
recipe powers when no setpoint has been written for ``watchdog`` seconds (``AlarmWatchdog``).

The PLC publishes its last ``HISTORY_BARS`` finished bars (``RecentBars``, ``RecentBarExitTemperature``), so
that a controller that was away records every bar; with a retentive memory (``serve-twin --retain FILE``,
:mod:`jaxforge.deploy.retain`) those, the cycle count and the line time survive a restart of the PLC.

The twin keeps running while the OPC-UA server is stopped (:meth:`TwinPLC.stop_server`), as a line
keeps running while its server restarts; :meth:`TwinPLC.start_server` brings the server back with
the current values.

A test plant may drift (``serve-twin --drift ZONE:FRACTION:ONSET_S:RAMP_S``, :class:`EfficiencyDrift`): a
zone's efficiency above the Curie point changes as line time passes, in the current bar's physics and
every new bar's, without a recompile (the physics are an argument of the jitted step).  The controller's
drift alarm (``AlarmDrift``, ``DriftText``, written by the controller) is folded into ``AlarmText``.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import datetime
import logging
import math
import time

import jax
import numpy as np

from jaxforge.deploy.nodes import (DEFAULT_ENDPOINT, HISTORY, LINE_STATE, MEASUREMENTS, MODE_NAMES, NAMESPACE_URI,
                                   OBJECT, SOFT_SENSOR, setpoint_names)
from jaxforge.deploy.security import ROLES, SERVER_URI, ServerSecurity, guard_none_channel, secure_server
from jaxforge.estimate import STATUS_NAMES
from jaxforge.twin import NORMAL, WARM_HOLD
from jaxforge.twin.linelog import TEMPERATURE_RANGE_C

log = logging.getLogger("jaxforge.deploy.plc")

#: Finished bars the PLC publishes for a controller that was away (RecentBars).
HISTORY_BARS = 16
# What a controller reads in one request: published in one step each period (TwinPLC._publish).
_SNAPSHOT = frozenset(MEASUREMENTS) | frozenset(LINE_STATE) | frozenset(SOFT_SENSOR) | frozenset(HISTORY)
DRIFT_ADVICE = "recalibrate the twin (python -m jaxforge.calibrate)"
DRIFT_FORMAT = "ZONE:FRACTION:ONSET_S:RAMP_S (e.g. 2:-0.10:600:3600)"


@dataclasses.dataclass(frozen=True)
class EfficiencyDrift:
    """A zone whose efficiency above the Curie point drifts: from ``onset_s`` s of line time on, it changes
    linearly over ``ramp_s`` s (0: a step) by ``fraction`` of its value (-0.10: falls by 10 %), then stays.
    ``zone`` is 1-based, as the line file's zones and the setpoint nodes are numbered."""

    zone: int
    fraction: float
    onset_s: float
    ramp_s: float

    def validate(self, n_zones: int) -> "EfficiencyDrift":
        """ValueError naming the field and its allowed range."""
        if not isinstance(self.zone, (int, np.integer)) or not 1 <= self.zone <= n_zones:
            raise ValueError(f"--drift ZONE must be a zone of the line, 1..{n_zones}, got {self.zone!r}")
        if not (math.isfinite(self.fraction) and -0.5 < self.fraction < 0.5):
            raise ValueError(f"--drift FRACTION must be in (-0.5, 0.5) (-0.10: the efficiency falls by 10 %), got "
                             f"{self.fraction!r}")
        for name, v in (("ONSET_S", self.onset_s), ("RAMP_S", self.ramp_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"--drift {name} must be a time >= 0 s of line time, got {v!r}")
        return self

    @staticmethod
    def parse(text: str, n_zones: int) -> "EfficiencyDrift":
        """``ZONE:FRACTION:ONSET_S:RAMP_S`` (``serve-twin --drift``), validated against a line of ``n_zones``."""
        parts = str(text).split(":")
        if len(parts) != 4:
            raise ValueError(f"--drift must be {DRIFT_FORMAT}, got {text!r}")
        try:
            zone = int(parts[0])
        except ValueError:
            raise ValueError(f"--drift ZONE must be a zone number 1..{n_zones}, got {parts[0]!r}") from None
        values = []
        for name, part in zip(("FRACTION", "ONSET_S", "RAMP_S"), parts[1:]):
            try:
                values.append(float(part))
            except ValueError:
                raise ValueError(f"--drift {name} must be a number ({DRIFT_FORMAT}), got {part!r}") from None
        return EfficiencyDrift(zone, *values).validate(n_zones)

    def progress(self, time_s) -> float:
        """0 before the onset, 1 after the ramp, linear in between (host side, numpy)."""
        if self.ramp_s > 0:
            return float(np.clip((float(time_s) - self.onset_s) / self.ramp_s, 0.0, 1.0))
        return float(float(time_s) >= self.onset_s)

    def scale(self, time_s, n_zones: int) -> np.ndarray:
        """(n_zones,) factor on each zone's efficiency above the Curie point at line time ``time_s``."""
        return 1.0 + self.fraction * self.progress(time_s) * (np.arange(n_zones) == self.zone - 1)


def _same(a, b) -> bool:
    """Equal values, NaN equal to NaN (lists of floats with NaN compare unequal in Python)."""
    if isinstance(a, list) and isinstance(b, list) and a and isinstance(a[0], float):
        return len(a) == len(b) and bool(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True))
    return a == b


def _now():
    return datetime.datetime.now(datetime.timezone.utc)


def _scalar(value, kind):
    """None if ``value`` is one ``kind`` (float: a Double; int: an Int64 not a bool), else "BadTypeMismatch"."""
    ok = type(value) is kind
    return None if ok else "BadTypeMismatch"


#: The alarms raised as AlarmConditionType events: condition name -> (Boolean node, severity 1-1000).
ALARMS = {"OverTemperature": ("AlarmOverTemperature", 900), "Intruder": ("AlarmIntruder", 800),
          "Watchdog": ("AlarmWatchdog", 700), "Drift": ("AlarmDrift", 500)}
UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"
UNITS = {"CEL": ("°C", "degree Celsius"), "MTR": ("m", "metre"), "WTT": ("W", "watt"), "SEC": ("s", "second")}


def engineering_units(code: str):
    """OPC-UA EUInformation of a UNECE (CEFACT) unit code; UnitId is the code's characters, 8 bits each."""
    _, ua = _ua()
    unit_id = 0
    for c in code:
        unit_id = (unit_id << 8) | ord(c)
    symbol, name = UNITS[code]
    return ua.EUInformation(NamespaceUri=UNECE_URI, UnitId=unit_id, DisplayName=ua.LocalizedText(symbol),
                            Description=ua.LocalizedText(name))


async def add_variable(server, obj, idx, name, value, vtype, writable: bool, eu=None):
    """A variable under ``obj`` with a stable string id (``HeatingLine.<name>``), its ArrayDimensions, access
    level (read, and write if ``writable``), and with ``eu`` = (EURange, EngineeringUnits) the AnalogItemType
    with those properties.  The twin PLC's nodes and the aggregating server's copies of them."""
    _, ua = _ua()
    array = isinstance(value, list)
    item = ua.AddNodesItem(RequestedNewNodeId=ua.NodeId(f"{OBJECT}.{name}", idx),
                           BrowseName=ua.QualifiedName(name, idx), NodeClass=ua.NodeClass.Variable,
                           ParentNodeId=obj.nodeid, ReferenceTypeId=ua.NodeId(ua.ObjectIds.HasComponent),
                           TypeDefinition=ua.NodeId(ua.ObjectIds.AnalogItemType if eu is not None
                                                    else ua.ObjectIds.BaseDataVariableType))
    access = ua.AccessLevel.CurrentRead.mask | (ua.AccessLevel.CurrentWrite.mask if writable else 0)
    item.NodeAttributes = ua.VariableAttributes(
        DisplayName=ua.LocalizedText(name), Description=ua.LocalizedText(name),
        Value=ua.Variant(value, vtype, Dimensions=[len(value)] if array else None),
        DataType=ua.NodeId(vtype.value), ValueRank=1 if array else ua.ValueRank.Scalar,
        ArrayDimensions=[len(value)] if array else None, AccessLevel=access, UserAccessLevel=access,
        WriteMask=0, UserWriteMask=0, Historizing=False)
    result = (await server.iserver.isession.add_nodes([item]))[0]
    result.StatusCode.check()
    node = server.get_node(result.AddedNodeId)
    if eu is not None:
        await node.add_property(0, "EURange", ua.Variant(eu[0]))
        await node.add_property(0, "EngineeringUnits", ua.Variant(eu[1]))
    return node


async def line_server(endpoint: str, title: str, uri: str, security, on_refused, cert_name: str | None = None):
    """A secured asyncua ``Server`` for the line's address space, not started: endpoint, name ``title``,
    application URI ``uri`` and the project's build info, :func:`~jaxforge.deploy.security.secure_server`
    (certificate made as ``cert_name``, default ``title``), the line's namespace and its ``HeatingLine`` object.
    Returns ``(server, namespace index, HeatingLine node)``: the twin PLC's and the aggregating server's."""
    Server, ua = _ua()
    server = Server()
    await server.init()
    server.set_endpoint(endpoint)
    server.set_server_name(title)
    server.product_uri = "urn:jaxforge"
    await server.set_application_uri(uri)
    # The ServerArray's first entry is this server's URI (OPC-UA Part 5); asyncua 2.0 leaves its own default there.
    await server.get_node(ua.ObjectIds.Server_ServerArray).write_value([uri], ua.VariantType.String)
    await server.set_build_info("urn:jaxforge", "jaxforge", title, _version(), _version(),
                                datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc))
    await secure_server(server, security, on_refused, name=cert_name or title, uri=uri)
    idx = await server.register_namespace(NAMESPACE_URI)
    obj = await server.nodes.objects.add_object(ua.NodeId(OBJECT, idx), ua.QualifiedName(OBJECT, idx))
    return server, idx, obj


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("jaxforge")
    except Exception:  # noqa: BLE001 - not installed as a package
        return "0"


def _ua():
    try:
        from asyncua import Server, ua
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("deployment needs asyncua: pip install 'jaxforge[deploy]'") from err
    return Server, ua


class TwinPLC:
    """The twin behind an OPC-UA server.  ``await start_server()``, then ``await run(...)``."""

    def __init__(self, env, env_params, endpoint: str = DEFAULT_ENDPOINT, speedup: float = 1.0, seed: int = 0,
                 recipe_w=None, watchdog_periods: float = 3.0, soft_sensor: bool = False,
                 drift: EfficiencyDrift | None = None, security: ServerSecurity | None = None,
                 retain=None, history_bars: int = HISTORY_BARS, stops: bool | None = None):
        self.production = getattr(env.config, "mode", "normal") == "production"
        if stops is not None and not self.production:
            raise ValueError("stops: only continuous production has stops nobody announces (an env of mode "
                             "'production': serve-twin --mode production); a single bar's warm hold is the scenario's")
        self.stops = True if stops is None else bool(stops)
        if self.production:
            if soft_sensor:
                raise ValueError("soft_sensor: the soft sensor publishes one bar's segments, and in continuous "
                                 "production several bars are in the heater (a production policy reads the "
                                 "pyrometers)")
            if retain is not None:
                raise ValueError("retain: the retentive memory keeps the one bar in the heater and continuous "
                                 "production has several; serve-twin --retain is for the single-bar modes")
            # A line runs on past one shift: no time limit (the shifts' stops go on: continue_stops).
            env_params = env_params.replace(max_steps=np.asarray(2 ** 31 - 1, np.int32))
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup}")
        if watchdog_periods <= 0:
            raise ValueError(f"watchdog_periods must be > 0, got {watchdog_periods}")
        if getattr(env.config, "safety_filter", "off") != "off":
            raise ValueError("TwinPLC plays the line, which applies the setpoints it is sent: build its env with "
                             "build_env(..., safety_filter='off') (the safety filter belongs to the controller)")
        if self.production:
            # The line's own interlock on its fixed zones (docs/production.md): the env's filter on those alone, the
            # controlled zones' setpoints applied as written (EnvConfig.safety_zones "fixed").
            from jaxforge.env import core_env, wrap

            env = wrap(core_env(dataclasses.replace(env.config, safety_filter="on", safety_zones="fixed")))
        self.env, self.params = env, env_params
        self.soft_sensor = bool(soft_sensor)
        self.endpoint, self.speedup = endpoint, float(speedup)
        plant = env.config.plant
        self.spec = plant.spec
        self.setpoint_names = setpoint_names(plant.controlled_zones)
        n = len(self.setpoint_names)
        self.p_max = np.asarray(env.controlled_power(env_params.line.zone_max_power), np.float64)
        if recipe_w is None:
            recipe_w = plant.recipe_power[list(plant.controlled_zones)]
        recipe_w = np.asarray(recipe_w, np.float64)
        if recipe_w.size not in (1, n):
            raise ValueError(f"recipe_w must have {n} entries (one per controlled zone), got {recipe_w.size}")
        self.recipe_w = np.broadcast_to(recipe_w, (n,)).copy()
        if np.any(self.recipe_w < 0) or np.any(self.recipe_w > self.p_max):
            raise ValueError(f"recipe_w must be within [0, {self.p_max.tolist()}] W, got {self.recipe_w.tolist()}")
        self.period = float(env_params.line.control_period)
        self.watchdog_s = watchdog_periods * self.period / self.speedup
        self.setpoints = self.recipe_w.copy()
        self._last_write = time.monotonic()
        self._step = jax.jit(self._production_step if self.production else env.step_env)
        self._reset = jax.jit(env.reset)
        self._measure = jax.jit(self._measurements)
        self._key = jax.random.PRNGKey(seed)
        self.cycle, self.bar, self.sim_time = 0, 0, 0.0
        self.finished = []  # exit temperatures (C) of every bar finished since this PLC started
        # The last bars that left the line, (bar, exit temperatures), published as RecentBars and
        # RecentBarExitTemperature so that a controller that was away records them; with ``retain`` (a file:
        # jaxforge.deploy.retain) they, the counters and the line time survive a restart of the PLC.
        if not (isinstance(history_bars, int) and 1 <= history_bars <= 1000):
            raise ValueError(f"history_bars must be an integer in [1, 1000], got {history_bars!r}")
        self.history = collections.deque(maxlen=history_bars)
        self.memory, self._pending_writes = None, []
        if retain is not None:
            from jaxforge.deploy.retain import RetainedMemory

            self.memory = RetainedMemory(retain, plant.summary(), env.config.line.n_segments)
            restored = self.memory.restore()
            if restored is not None:
                self.cycle, self.sim_time, self.bar = restored
                log.info("retentive memory %s: cycle %d, line time %.1f s, bar %d next (the bar in the heater at "
                         "the stop is lost)", retain, self.cycle, self.sim_time, self.bar)
            self.history.extend(self.memory.recent(history_bars))
        self._recent = self.recent_values()  # published every period, changed only when a bar finishes
        self.rejected = 0  # writes refused for their value (type, range, status code)
        # Security (jaxforge.deploy.security): None is an insecure demo endpoint (logged as such).
        self.security = security if security is not None else ServerSecurity(insecure=True)
        self.intrusions = []  # (wall time, text) of every refused write, request, login or certificate
        self.intrusion_count = 0
        self.alarm_intruder = False
        self.lease = None  # the controller that holds the line: user (its session), name, id, heartbeat, time
        self.setpoint_writes = 0  # accepted writes to the setpoints (a shadow controller makes none)
        self.controller_status, self.pyrometer_flags = "", [0] * plant.n_pyrometers
        self.alarm_drift, self.drift_text = False, ""  # written by the controller
        self.drift = None if drift is None else drift.validate(plant.n_zones)
        self._state = self._new_bar()
        # Compile the step and the measurements now, not in the run: a compile in the loop stalls the line's cycles
        # (a controller sees stale data).  The measurements of a stepped state too, whose leaves' types differ
        # from a new bar's (a second program).
        stepped = self._step(self._key, self._state, np.zeros(n, np.float32), self.params)[1]
        jax.block_until_ready((self._measure(stepped), self._measure(self._state)))
        self.server = None
        self.nodes = {}
        self._last_exit = np.full(env.config.line.n_segments, np.nan)

    # ------------------------------------------------------------------------------------- twin
    def _new_bar(self):
        """A new bar (single-bar modes) or, in continuous production, the line's first shift: the heater full of
        bars (those with pieces that left before the PLC started are not its bars: no history of them)."""
        self._key, k = jax.random.split(self._key)
        state = self._reset(k, self.params)[1]
        if self.production:
            if not self.stops:
                state = self.env.unwrapped.without_stops(state)
            self._entered = {}  # bar -> line time its head entered (BarTime)
            sheared = np.asarray(state.line.sheared)
            serial = np.asarray(state.production.bar_number)
            self._partial = {int(b) for b in serial[sheared.any(axis=1)]}
            self._slot_done = sheared.all(axis=1)
            self.bar = int(np.min(serial[~self._slot_done]))  # the front bar's serial number
        self._bar_efficiency = np.asarray(state.params.efficiency_above_curie)  # this bar's, before any drift
        return state

    def _production_step(self, key, state, action, params):
        """One period of continuous production (the interlock is the env's, above), then the stops after one
        under way drawn afresh (:meth:`~jaxforge.env.production.ProductionEnv.continue_stops`)."""
        obs, state, reward, term, trunc, info = self.env.step_env(key, state, action, params)
        if self.stops:
            state = self.env.unwrapped.continue_stops(jax.random.fold_in(key, 0x5709), state)
        return obs, state, reward, term, trunc, info

    def drift_scale(self) -> np.ndarray:
        """(n_zones,) the drift's factor on each zone's efficiency above the Curie point now (1: none)."""
        n = self.env.config.plant.n_zones
        return np.ones(n) if self.drift is None else np.asarray(self.drift.scale(self.sim_time, n), np.float64)

    @property
    def watchdog_tripped(self) -> bool:
        """No heartbeat of the lease holder for ``watchdog`` s (other clients' writes do not count)."""
        return time.monotonic() - self._last_write > self.watchdog_s

    def step(self):
        """One control period with the current setpoints (or the recipe, if the watchdog tripped)."""
        powers = self.recipe_w if self.watchdog_tripped else self.setpoints
        action = np.asarray(2.0 * powers / self.p_max - 1.0, np.float32)
        if self.drift is not None:  # the drift at the period's start, on this bar's own efficiencies
            base = self._bar_efficiency
            eff = np.asarray(base * self.drift.scale(self.sim_time, base.shape[-1]), base.dtype)
            self._state = self._state.replace(params=self._state.params.replace(efficiency_above_curie=eff))
        self._key, k = jax.random.split(self._key)  # the faulty pyrometers' noise
        _, state, _, term, trunc, info = self._step(k, self._state, action, self.params)
        self.cycle += 1
        self.sim_time += self.period
        self._state = state
        self._info = jax.device_get(info)
        finished = None
        if self.production:
            finished = self._finished_bars(state)
        elif bool(term) or bool(trunc):
            self._last_exit = np.asarray(state.line.exit_temperature, np.float64)[0]  # host side: no JAX op
            self.finished.append(self._last_exit)
            finished = (self.bar, self._last_exit)
            self.history.append(finished)
            self._recent = self.recent_values()
            self.bar += 1
            self._state = self._new_bar()
        if self.memory is not None:  # before the period is published: what a client sees is retained
            self.memory.commit(self.cycle, self.sim_time, self.bar, finished, self._pending_writes)
        self._pending_writes = []

    def _finished_bars(self, state):
        """Continuous production: the bars whose last piece was cut this period, into the history (their
        published numbers, in the order they left); the front bar (the next to be cut) is ``bar``.  Returns the
        last one finished, or None."""
        sheared = np.asarray(state.line.sheared)
        serial = np.asarray(state.production.bar_number)
        done = sheared.all(axis=1)
        finished = None
        for slot in sorted(np.flatnonzero(done & ~self._slot_done), key=lambda i: serial[i]):
            if int(serial[slot]) in self._partial:
                continue  # pieces of it left before this PLC started
            self._last_exit = np.asarray(state.line.exit_temperature, np.float64)[slot]  # on the host: no JAX op
            finished = (int(serial[slot]), self._last_exit)
            self.finished.append(self._last_exit)
            self.history.append(finished)
        if finished is not None:
            self._recent = self.recent_values()
        self._slot_done = done
        self.bar = int(np.min(serial[~done]))
        return finished

    def recent_values(self) -> dict:
        """``RecentBars`` (Int64[history_bars], oldest first, -1 where empty) and ``RecentBarExitTemperature``
        (Double[history_bars * n_segments]: bar i's pieces at ``i * n_segments ...``, in the order of
        ``PieceExitTemperature``; NaN where empty)."""
        n_hist, n_seg = self.history.maxlen, self.env.config.line.n_segments
        bars = np.full(n_hist, -1, np.int64)
        exits = np.full((n_hist, n_seg), np.nan)
        for i, (b, t) in enumerate(self.history):
            bars[i], exits[i] = b, t
        return {"RecentBars": bars.tolist(), "RecentBarExitTemperature": exits.ravel().tolist()}

    def close(self):
        """Close the retentive memory (its lock goes with it)."""
        if self.memory is not None:
            self.memory.close()

    def _measurements(self, state):
        lp, ls = state.params, state.line
        readings, present = self.env.measured_pyrometers(state)  # through the plant's own (faulty) sensors
        if self.production:  # several bars: the front one (the next to be cut) is "the bar"
            serial = state.production.bar_number
            front = self.env.unwrapped.front_slot(ls, serial)
            return dict(readings=readings, present=present,
                        max_temperature=jax.numpy.max(jax.numpy.where(ls.sheared, -jax.numpy.inf, ls.max_temperature)),
                        sheared=ls.sheared[front], tail=ls.tail[front], head=ls.tail[front] + lp.bar_length,
                        heads=ls.tail + lp.bar_length, serial=serial, time=ls.time, mode=ls.mode,
                        mode_time=ls.mode_time)
        return dict(readings=readings, present=present, temperature=self.env.line.temperature(lp, ls)[0],
                    max_temperature=jax.numpy.max(ls.max_temperature[0]), sheared=ls.sheared[0], tail=ls.tail[0],
                    head=ls.tail[0] + lp.bar_length, time=ls.time, mode=ls.mode, mode_time=ls.mode_time)

    def _bar_time(self, m) -> float:
        """Continuous production: s since the front bar's head entered the line (from its head position at the
        line speed when first seen in: a new bar is seen within a period of entering)."""
        entered = self._entered
        for serial, head in zip(np.asarray(m["serial"]), np.asarray(m["heads"], np.float64)):
            bar = int(serial)
            if head >= 0.0 and bar not in entered:
                entered[bar] = self.sim_time - head / float(self.params.line.line_speed)
        for bar in [b for b in entered if b < self.bar]:
            del entered[bar]  # left the line
        return float(self.sim_time - entered.get(self.bar, self.sim_time))

    def values(self) -> dict:
        """The published values (name -> python value)."""
        m = jax.device_get(self._measure(self._state))
        readings, present = m["readings"], m["present"]
        temps = None if self.production else np.asarray(m["temperature"], np.float64)
        mode = int(m["mode"])
        over = bool(m["max_temperature"] > self.spec.max_temperature)
        alarms = [a for a, on in (("over-temperature", over), ("watchdog: recipe powers", self.watchdog_tripped),
                                  (f"drift: {self.drift_text or 'the line is off its twin'}: {DRIFT_ADVICE}",
                                   self.alarm_drift),
                                  (f"intruder: {self.intrusion_count} refused ("
                                   f"{self.intrusions[-1][1] if self.intrusions else ''})", self.alarm_intruder)) if on]
        zone_power = getattr(self, "_info", {}).get("zone_power", np.zeros(self.env.config.plant.n_zones))
        soft = {"SegmentTemperature": temps.tolist(),
                "SegmentOnLine": [not bool(x) for x in np.asarray(m["sheared"])]} if self.soft_sensor else {}
        if self.production:  # the line's state, not one bar's: stopped or running, and for how long
            stopped = mode != NORMAL
            line_state = {"BarTime": self._bar_time(m), "HoldTime": float(m["mode_time"]) if stopped else 0.0,
                          "ShiftTime": float(self.sim_time % self.env.config.plant.shift_duration),
                          "RunTime": 0.0 if stopped else float(m["mode_time"])}
        else:
            line_state = {"BarTime": float(m["time"]),
                          "HoldTime": float(m["mode_time"]) if mode == WARM_HOLD else 0.0}
        return {
            "Cycle": self.cycle, "ControlPeriod": self.period, "Speedup": self.speedup, "SimTime": self.sim_time,
            "BarNumber": self.bar, "Mode": MODE_NAMES.get(mode, str(mode)), **line_state,
            "HeadPosition": float(m["head"]), "TailPosition": float(m["tail"]),
            "PyrometerTemperature": np.asarray(readings, np.float64).tolist(),
            "PyrometerBarPresent": [bool(x) for x in np.asarray(present)],
            **soft,
            "ZonePower": np.asarray(zone_power, np.float64).tolist(),
            "PieceExitTemperature": self._last_exit.tolist(), "PiecesCut": int(np.sum(m["sheared"])),
            **self._recent,
            "AlarmOverTemperature": over, "AlarmWatchdog": self.watchdog_tripped, "AlarmText": ", ".join(alarms),
            **{name: float(v) for name, v in zip(self.setpoint_names, self.setpoints)},
            "ControllerStatus": self.controller_status, "PyrometerFlags": list(self.pyrometer_flags),
            "AlarmDrift": bool(self.alarm_drift), "DriftText": self.drift_text,
            "ControllerId": self.lease["id"] if self.lease_alive else "",
            "ControllerHeartbeat": int(max(self.lease["heartbeat"], 0)) if self.lease_alive else 0,
            "AlarmIntruder": bool(self.alarm_intruder), "IntruderCount": self.intrusion_count,
            **{f"RecipePower{z + 1}": float(v) for z, v in zip(self.env.config.plant.controlled_zones, self.recipe_w)},
        }

    # ----------------------------------------------------------------------------------- server
    def _writable_nodes(self) -> dict:
        """name -> (kind, check): what a client may write.  ``kind`` says which roles may (security.ROLES) and
        whether the lease is needed; ``check(value)`` returns None or the name of the bad status code."""
        n_pyro = self.env.config.plant.n_pyrometers

        def power(i):
            return lambda v: (_scalar(v, float) or (None if math.isfinite(v) and 0.0 <= v <= self.p_max[i]
                                                    else "BadOutOfRange"))

        def text(v):
            return _scalar(v, str) or (None if len(v) <= 1000 else "BadOutOfRange")

        def flags(v):
            if not isinstance(v, list) or len(v) != n_pyro or not all(type(x) is int for x in v):
                return "BadTypeMismatch"
            return None if all(0 <= x < len(STATUS_NAMES) for x in v) else "BadOutOfRange"

        def heartbeat(v):
            return _scalar(v, int) or (None if self.lease is not None and v > self.lease["heartbeat"]
                                       else "BadOutOfRange")

        out = {name: ("setpoint", power(i)) for i, name in enumerate(self.setpoint_names)}
        out.update({f"RecipePower{z + 1}": ("parameter", power(i))
                    for i, z in enumerate(self.env.config.plant.controlled_zones)})
        out.update(ControllerStatus=("status", text), PyrometerFlags=("status", flags),
                   AlarmDrift=("status", lambda v: _scalar(v, bool)), DriftText=("status", text),
                   ControllerId=("lease", lambda v: _scalar(v, str) or (None if len(v) <= 200 else "BadOutOfRange")),
                   ControllerHeartbeat=("lease", heartbeat), AlarmIntruder=("alarm", lambda v: _scalar(v, bool)))
        return out

    def intrusion(self, text: str) -> None:
        """A refused write, request, login or certificate: counted, latched in ``AlarmIntruder`` until an
        engineer resets it, the last one in ``AlarmText``."""
        self.intrusions.append((time.time(), text))
        self.intrusion_count += 1
        if len(self.intrusions) > 2000:  # a standby controller is refused every cycle: keep the last 1000
            del self.intrusions[:1000]
        self.alarm_intruder = True
        log.warning("intruder alarm: %s", text)

    @property
    def lease_alive(self) -> bool:
        return self.lease is not None and time.monotonic() - self.lease["time"] <= self.watchdog_s

    def _take_lease(self, user, controller_id: str):
        """None if ``user``'s session may hold the lease as ``controller_id`` ("" releases it), else the code."""
        name, role = getattr(user, "name", None), getattr(user, "line_role", None)
        if controller_id == "":
            if self.lease is None or not self.lease_alive or self.lease["user"] is user or role == "engineer":
                self.lease = None
                return None
            return "BadLocked"
        if self.lease_alive and self.lease["user"] is not user and not (
                self.lease["name"] == name and self.lease["id"] == controller_id):
            return "BadLocked"
        if self.lease_alive and self.lease["user"] is user and self.lease["id"] != controller_id:
            return "BadLocked"  # one session, one controller
        if not (self.lease_alive and self.lease["name"] == name and self.lease["id"] == controller_id):
            self.lease = dict(user=user, name=name, id=controller_id, heartbeat=-(2 ** 63), time=time.monotonic())
            log.info("lease to %r (user %r)", controller_id, name)
        else:
            self.lease["user"] = user  # the same controller on a new session (a reconnect)
        return None

    def _apply(self, name: str, value) -> None:
        if name in self.setpoint_names:
            self.setpoints[self.setpoint_names.index(name)] = float(value)
            self.setpoint_writes += 1
        elif name.startswith("RecipePower"):
            i = [f"RecipePower{z + 1}" for z in self.env.config.plant.controlled_zones].index(name)
            self.recipe_w[i] = float(value)
        elif name == "ControllerStatus":
            self.controller_status = value
        elif name == "PyrometerFlags":
            self.pyrometer_flags = list(value)
        elif name == "AlarmDrift":
            self.alarm_drift = value
        elif name == "DriftText":
            self.drift_text = value
        elif name == "ControllerHeartbeat":
            self.lease["heartbeat"], self.lease["time"] = value, time.monotonic()
            self._pending_writes.append((self.cycle, int(value), str(self.lease["id"])))
            self._last_write = self.lease["time"]
        elif name == "AlarmIntruder":
            self.alarm_intruder = value

    async def _write(self, params, user):
        """Every write item checked the same way, in order, each answered with its own status code; an accepted
        item is applied to the line and to its node together, the others change nothing."""
        _, ua = _ua()
        role = getattr(user, "line_role", "operator")
        allowed = ROLES.get(role, frozenset())
        results = []
        for wv in params.NodesToWrite:
            name, code = self._node_names.get(wv.NodeId), None
            spec = self._writable.get(name)
            value = wv.Value.Value.Value if wv.Value is not None and wv.Value.Value is not None else None
            if wv.NodeId not in self.server.iserver.aspace:
                code = "BadNodeIdUnknown"
            elif spec is None or wv.AttributeId != ua.AttributeIds.Value:
                code = "BadNotWritable"
            elif spec[0] not in allowed:
                code = "BadUserAccessDenied"
                self.intrusion(f"{role} {getattr(user, 'name', None)!r} wrote {name}: refused (not its role)")
            elif wv.IndexRange:
                code = "BadWriteNotSupported"  # no partial writes
            elif wv.Value.StatusCode is not None and not wv.Value.StatusCode.is_good():
                code = "BadWriteNotSupported"  # a Bad or Uncertain value is no setpoint
            elif spec[0] in ("setpoint", "status") or name == "ControllerHeartbeat":
                if not (self.lease_alive and self.lease["user"] is user):
                    code = "BadLocked"
                    holder = self.lease["id"] if self.lease_alive else "nobody"
                    self.intrusion(f"{getattr(user, 'name', None)!r} wrote {name} without the lease (held by "
                                   f"{holder!r}): refused")
            if code is None:
                variant, array = wv.Value.Value, isinstance(self._shapes[name], list)
                if (variant is None or variant.VariantType != self._types[name] or isinstance(value, list) != array
                        or (not array and variant.Dimensions)):
                    code = "BadTypeMismatch"
                else:
                    code = spec[1](value)
            if code is None and name == "ControllerId":
                code = self._take_lease(user, value)
                if code is not None:
                    self.intrusion(f"{getattr(user, 'name', None)!r} asked for the lease as {value!r}, held by "
                                   f"{self.lease['id']!r}: refused")
            if code is None:
                self._apply(name, value)
                dv = ua.DataValue(ua.Variant(value, self._types[name]), SourceTimestamp=wv.Value.SourceTimestamp,
                                  ServerTimestamp=_now())
                if name in ("ControllerId", "ControllerHeartbeat"):
                    dv = self._lease_values()[name]
                await self.server.write_attribute_value(wv.NodeId, dv)
                results.append(ua.StatusCode(ua.StatusCodes.Good))
                continue
            if code in ("BadTypeMismatch", "BadOutOfRange", "BadWriteNotSupported") and spec is not None:
                self.rejected += 1
                log.warning("rejected write to %s: %r (%s)", name, value, code)
            results.append(ua.StatusCode(getattr(ua.StatusCodes, code)))
        return results

    def _lease_values(self) -> dict:
        _, ua = _ua()
        alive = self.lease_alive
        return {"ControllerId": ua.DataValue(ua.Variant(self.lease["id"] if alive else "", ua.VariantType.String),
                                             ServerTimestamp=_now(), SourceTimestamp=_now()),
                "ControllerHeartbeat": ua.DataValue(ua.Variant(int(self.lease["heartbeat"]) if alive and
                                                               self.lease["heartbeat"] > -(2 ** 63) else 0,
                                                               ua.VariantType.Int64),
                                                    ServerTimestamp=_now(), SourceTimestamp=_now())}

    def analog_ranges(self) -> dict:
        """name -> (UNECE unit code, low, high) of the nodes published as AnalogItemType: measurements and
        setpoints with their engineering units and ranges."""
        plant = self.env.config.plant
        lo, hi = TEMPERATURE_RANGE_C
        out = {n: ("CEL", lo, hi) for n in ("PyrometerTemperature", "SegmentTemperature", "PieceExitTemperature",
                                            "RecentBarExitTemperature")}
        out.update({n: ("MTR", -plant.bar_length, plant.line_length + plant.bar_length)
                    for n in ("HeadPosition", "TailPosition")})
        out["ZonePower"] = ("WTT", 0.0, float(np.max(plant.zone_max_power)))
        for i, z in enumerate(plant.controlled_zones):
            out[self.setpoint_names[i]] = out[f"RecipePower{z + 1}"] = ("WTT", 0.0, float(self.p_max[i]))
        out.update({n: ("SEC", 0.0, 1e9) for n in ("SimTime", "BarTime", "HoldTime", "ControlPeriod", "ShiftTime",
                                                    "RunTime")})
        return out

    async def _add_variable(self, server, obj, idx, name, value, vtype, analog):
        """A line variable (:func:`add_variable`), writable if a client may write it, for a measurement or
        setpoint the AnalogItemType with EURange and EngineeringUnits (UNECE code)."""
        _, ua = _ua()
        eu = None
        if analog:
            code, lo, hi = analog
            eu = (ua.Range(Low=lo, High=hi), engineering_units(code))
        return await add_variable(server, obj, idx, name, value, vtype, name in self._writable, eu)

    async def start_server(self):
        _, ua = _ua()
        server, idx, obj = await line_server(self.endpoint, "jaxforge twin PLC", SERVER_URI, self.security,
                                             self.intrusion)
        self._types, self.nodes = {}, {}
        self._writable = self._writable_nodes()
        self._shapes = self.values()
        ranges = self.analog_ranges()
        for name, value in self._shapes.items():
            vtype = self._variant_type(value, ua)
            self._types[name] = vtype
            self.nodes[name] = await self._add_variable(server, obj, idx, name, value, vtype, ranges.get(name))
        self._node_names = {node.nodeid: name for name, node in self.nodes.items()}
        # The alarms as OPC-UA AlarmCondition events from HeatingLine, on every change (an ordinary client
        # subscribes to HeatingLine's events); the Boolean nodes stay for a client that reads.
        self._alarm_events = await server.get_event_generator(ua.ObjectIds.AlarmConditionType, obj)
        self._alarm_source = obj.nodeid
        self._alarm_seen = {}
        self.server = server
        from asyncua.crypto.permission_rules import UserRole

        original = server.iserver.attribute_service.write

        async def write(params, user=None, **kw):
            # The server's own session (Admin: asyncua's internal writes) as asyncua does it; every client's
            # session (our user manager gives no Admin) through the line's checks.
            if getattr(user, "role", None) == UserRole.Admin and not hasattr(user, "line_role"):
                return await original(params, user=user)
            return await self._write(params, user)

        server.iserver.attribute_service.write = write
        await server.start()
        if not self.security.insecure:
            guard_none_channel(server, self.intrusion)
        log.info("twin PLC serving on %s (speedup %g, %s)", self.endpoint, self.speedup,
                 "INSECURE" if self.security.insecure else "Basic256Sha256/Aes256Sha256RsaPss SignAndEncrypt")

    @staticmethod
    def _variant_type(value, ua):
        v = value[0] if isinstance(value, list) else value
        if isinstance(v, bool):
            return ua.VariantType.Boolean
        if isinstance(v, int):
            return ua.VariantType.Int64
        if isinstance(v, str):
            return ua.VariantType.String
        return ua.VariantType.Double

    async def stop_server(self):
        if self.server is not None:
            server, self.server = self.server, None
            await server.stop()
            log.info("twin PLC server stopped (the line runs on)")

    async def _raise_alarm_events(self, values: dict):
        """An AlarmConditionType event for each alarm that changed since the last publish."""
        _, ua = _ua()
        ev = self._alarm_events.event
        for name, (node, severity) in ALARMS.items():
            active = bool(values[node])
            if self._alarm_seen.get(name, False) == active:
                continue
            self._alarm_seen[name] = active
            text = {"Intruder": f"intruder: {self.intrusion_count} refused"
                                f" ({self.intrusions[-1][1] if self.intrusions else ''})",
                    "Drift": f"drift: {self.drift_text or 'the line is off its twin'}: {DRIFT_ADVICE}",
                    "Watchdog": "watchdog: no heartbeat of the lease holder, the PLC runs the recipe powers",
                    "OverTemperature": "over-temperature: an element of the bar is above the limit"}[name]
            ev.ConditionName = name
            ev.SourceName, ev.SourceNode = OBJECT, self._alarm_source
            ev.Severity = severity if active else 1
            ev.Retain = active
            setattr(ev, "ActiveState", ua.LocalizedText("Active" if active else "Inactive"))
            setattr(ev, "ActiveState/Id", active)
            setattr(ev, "EnabledState", ua.LocalizedText("Enabled"))
            setattr(ev, "EnabledState/Id", True)
            setattr(ev, "AckedState/Id", not active)
            await self._alarm_events.trigger(message=text if active else f"{name}: cleared")

    async def publish(self):
        """The period's values to the server's nodes (:meth:`_publish`); a server stopped while they were being
        written (``stop_server`` from another task) ends the publish quietly: the line runs on, and the next
        server gets everything at its first publish."""
        server = self.server
        try:
            await self._publish()
        except Exception:
            if self.server is server:
                raise
            log.info("the server stopped during a publish: the rest of this period's values not written")

    async def _publish(self):
        """The period's values: only those that changed (with 50 subscribed clients every write costs a
        notification each).  First everything a controller does not read, yielding to the server's clients
        between writes so that a controller's request is not held behind the whole publish; then the
        measurements a controller reads in one request (``nodes.MEASUREMENTS``, the soft sensor, the history)
        without yielding, ``Cycle`` last.  So a read answers with one period's measurements, never half of
        this period's and half of the last (a slow controller, woken by the last ``Cycle``, may read while
        this period is being published: a bar number of the new bar with the old bar's head position would
        be a log that jumps 30 m in one period), and a client woken by ``Cycle`` reads the period's values."""
        server = self.server
        if server is None:
            return
        _, ua = _ua()
        now = _now()
        values = self.values()
        await self._raise_alarm_events(values)
        last = getattr(self, "_published", {})
        if last.get("_server") is not server:
            last = {"_server": server}  # a new server: everything once
        rest = [n for n in values if n not in _SNAPSHOT]
        measured = [n for n in values if n in _SNAPSHOT and n != "Cycle"] + ["Cycle"]
        for k, name in enumerate(rest + measured):
            value = values[name]
            if name in self._writable and name not in ("ControllerId", "ControllerHeartbeat", "AlarmIntruder"):
                continue  # written by clients; the server side never overwrites them
            if name in last and _same(last[name], value) and name not in ("SimTime", "Cycle"):
                continue
            last[name] = value
            if name in ("ControllerId", "ControllerHeartbeat"):
                dv = self._lease_values()[name]
            else:
                dv = ua.DataValue(ua.Variant(value, self._types[name]), SourceTimestamp=now, ServerTimestamp=now)
            await server.write_attribute_value(self.nodes[name].nodeid, dv)
            if k < len(rest) and k % 4 == 3:
                await asyncio.sleep(0)
                if self.server is not server:
                    return  # stopped (or replaced) while we yielded: the next period publishes to the new one
        self._published = last

    async def run(self, cycles: int | None = None, bars: int | None = None):
        """Advance in real time / speedup until ``cycles`` cycles or ``bars`` finished bars (None: forever)."""
        period = self.period / self.speedup
        deadline = time.monotonic()
        start_cycle, start_bar = self.cycle, self.bar
        while (cycles is None or self.cycle - start_cycle < cycles) and (bars is None or self.bar - start_bar < bars):
            self.step()
            await self.publish()
            deadline += period
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
