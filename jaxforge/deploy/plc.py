"""``python -m jaxforge.deploy serve-twin``: the twin as the line's PLC behind an OPC-UA server.

The twin advances one control period per cycle, in (accelerated) real time, with the controlled zones'
powers last written to their ``ZonePowerSetpoint<k>`` nodes (one per controlled zone of the line file), and
publishes what the line's PLC would (see
:mod:`jaxforge.deploy.nodes`).  Bars follow each other: when one has left the line the next one starts,
drawn from the scenario.

By default it publishes what a real line measures (pyrometers, powers, position, mode); its own segment
temperatures (``SegmentTemperature``, ``SegmentOnLine``) only with ``soft_sensor=True``, for the paper's
demonstration.  The plant it plays may differ from the controller's twin (``serve-twin --plant``, faulty
pyrometers: the env it is given says so).

Writes to a setpoint are checked before they reach the address space: a value that is not a Double is
rejected with ``BadTypeMismatch``, one that is NaN, infinite or outside ``[0, P_max]`` with
``BadOutOfRange``; the setpoint keeps its value and the server goes on.  A PLC-side watchdog runs the
recipe powers when no setpoint has been written for ``watchdog`` seconds (``AlarmWatchdog``).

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
import dataclasses
import logging
import math
import time

import jax
import numpy as np

from jaxforge.deploy.nodes import CONTROLLER_STATUS, DEFAULT_ENDPOINT, MODE_NAMES, NAMESPACE_URI, OBJECT, setpoint_names
from jaxforge.twin import WARM_HOLD

log = logging.getLogger("jaxforge.deploy.plc")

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
                 drift: EfficiencyDrift | None = None):
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup}")
        if watchdog_periods <= 0:
            raise ValueError(f"watchdog_periods must be > 0, got {watchdog_periods}")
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
        self._step = jax.jit(env.step_env)
        self._reset = jax.jit(env.reset)
        self._measure = jax.jit(self._measurements)
        self._key = jax.random.PRNGKey(seed)
        self.cycle, self.bar, self.sim_time = 0, 0, 0.0
        self.finished = []  # exit temperatures (C) of every finished bar
        self.rejected = 0
        self.setpoint_writes = 0  # accepted writes to the setpoints (a shadow controller makes none)
        self.controller_status, self.pyrometer_flags = "", [0] * plant.n_pyrometers
        self.alarm_drift, self.drift_text = False, ""  # written by the controller
        self.drift = None if drift is None else drift.validate(plant.n_zones)
        self._state = self._new_bar()
        # Compile the step now, not in the first cycle.
        jax.block_until_ready(self._step(self._key, self._state, np.zeros(n, np.float32), self.params)[1])
        self.server = None
        self.nodes = {}
        self._last_exit = np.full(env.config.line.n_segments, np.nan)

    # ------------------------------------------------------------------------------------- twin
    def _new_bar(self):
        self._key, k = jax.random.split(self._key)
        state = self._reset(k, self.params)[1]
        self._bar_efficiency = np.asarray(state.params.efficiency_above_curie)  # this bar's, before any drift
        return state

    def drift_scale(self) -> np.ndarray:
        """(n_zones,) the drift's factor on each zone's efficiency above the Curie point now (1: none)."""
        n = self.env.config.plant.n_zones
        return np.ones(n) if self.drift is None else np.asarray(self.drift.scale(self.sim_time, n), np.float64)

    @property
    def watchdog_tripped(self) -> bool:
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
        if bool(term) or bool(trunc):
            self._last_exit = np.asarray(state.line.exit_temperature, np.float64)[0]  # host side: no JAX op
            self.finished.append(self._last_exit)
            self.bar += 1
            self._state = self._new_bar()

    def _measurements(self, state):
        lp, ls = state.params, state.line
        readings, present = self.env.measured_pyrometers(state)  # through the plant's own (faulty) sensors
        return dict(readings=readings, present=present, temperature=self.env.line.temperature(lp, ls)[0],
                    max_temperature=jax.numpy.max(ls.max_temperature[0]), sheared=ls.sheared[0], tail=ls.tail[0],
                    head=ls.tail[0] + lp.bar_length, time=ls.time, mode=ls.mode, mode_time=ls.mode_time)

    def values(self) -> dict:
        """The published values (name -> python value)."""
        m = jax.device_get(self._measure(self._state))
        readings, present, temps = m["readings"], m["present"], np.asarray(m["temperature"], np.float64)
        mode = int(m["mode"])
        over = bool(m["max_temperature"] > self.spec.max_temperature)
        alarms = [a for a, on in (("over-temperature", over), ("watchdog: recipe powers", self.watchdog_tripped),
                                  (f"drift: {self.drift_text or 'the line is off its twin'}: {DRIFT_ADVICE}",
                                   self.alarm_drift)) if on]
        zone_power = getattr(self, "_info", {}).get("zone_power", np.zeros(self.env.config.plant.n_zones))
        soft = {"SegmentTemperature": temps.tolist(),
                "SegmentOnLine": [not bool(x) for x in np.asarray(m["sheared"])]} if self.soft_sensor else {}
        return {
            "Cycle": self.cycle, "ControlPeriod": self.period, "Speedup": self.speedup, "SimTime": self.sim_time,
            "BarNumber": self.bar, "BarTime": float(m["time"]), "Mode": MODE_NAMES.get(mode, str(mode)),
            "HoldTime": float(m["mode_time"]) if mode == WARM_HOLD else 0.0,
            "HeadPosition": float(m["head"]), "TailPosition": float(m["tail"]),
            "PyrometerTemperature": np.asarray(readings, np.float64).tolist(),
            "PyrometerBarPresent": [bool(x) for x in np.asarray(present)],
            **soft,
            "ZonePower": np.asarray(zone_power, np.float64).tolist(),
            "PieceExitTemperature": self._last_exit.tolist(), "PiecesCut": int(np.sum(m["sheared"])),
            "AlarmOverTemperature": over, "AlarmWatchdog": self.watchdog_tripped, "AlarmText": ", ".join(alarms),
            **{name: float(v) for name, v in zip(self.setpoint_names, self.setpoints)},
            "ControllerStatus": self.controller_status, "PyrometerFlags": list(self.pyrometer_flags),
            "AlarmDrift": bool(self.alarm_drift), "DriftText": self.drift_text,
        }

    # ----------------------------------------------------------------------------------- server
    def _check_setpoint(self, i: int, datavalue):
        """None if the written DataValue is acceptable for setpoint ``i``, else the bad StatusCode."""
        _, ua = _ua()
        variant = datavalue.Value
        if variant is None or variant.VariantType != ua.VariantType.Double or variant.Value is None:
            return ua.StatusCode(ua.StatusCodes.BadTypeMismatch)
        v = float(variant.Value)
        if not (math.isfinite(v) and 0.0 <= v <= self.p_max[i]):
            return ua.StatusCode(ua.StatusCodes.BadOutOfRange)
        return None

    async def start_server(self):
        Server, ua = _ua()
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("jaxforge twin PLC")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(NAMESPACE_URI)
        obj = await server.nodes.objects.add_object(idx, OBJECT)
        self._types = {}
        self.nodes = {}
        for name, value in self.values().items():
            vtype = self._variant_type(value, ua)
            self._types[name] = vtype
            self.nodes[name] = await obj.add_variable(idx, name, ua.Variant(value, vtype))
        self._setpoint_ids = {}
        for i, name in enumerate(self.setpoint_names):
            await self.nodes[name].set_writable()
            self._setpoint_ids[self.nodes[name].nodeid] = i
        self._status_ids = {}
        for name in CONTROLLER_STATUS:
            await self.nodes[name].set_writable()
            self._status_ids[self.nodes[name].nodeid] = name
        service = server.iserver.attribute_service
        original = service.write

        async def checked_write(params, user=None, **kw):
            if user is not None:
                kw["user"] = user
            results = [None] * len(params.NodesToWrite)
            forward = []
            for k, wv in enumerate(params.NodesToWrite):
                i = self._setpoint_ids.get(wv.NodeId)
                if i is not None and wv.AttributeId == ua.AttributeIds.Value:
                    bad = self._check_setpoint(i, wv.Value)
                    if bad is not None:
                        self.rejected += 1
                        log.warning("rejected write to %s: %s (%s)", self.setpoint_names[i], wv.Value.Value, bad.name)
                        results[k] = bad
                        continue
                forward.append(k)
            if forward:
                sub = ua.WriteParameters()
                sub.NodesToWrite = [params.NodesToWrite[k] for k in forward]
                for k, status in zip(forward, await original(sub, **kw)):
                    results[k] = status
                    i = self._setpoint_ids.get(params.NodesToWrite[k].NodeId)
                    if i is not None and status.is_good():
                        self.setpoints[i] = float(params.NodesToWrite[k].Value.Value.Value)
                        self._last_write = time.monotonic()
                        self.setpoint_writes += 1
                    name = self._status_ids.get(params.NodesToWrite[k].NodeId)
                    if name is not None and status.is_good():
                        value = params.NodesToWrite[k].Value.Value.Value
                        if name == "ControllerStatus":
                            self.controller_status = str(value)
                        elif name == "PyrometerFlags":
                            self.pyrometer_flags = [int(v) for v in value]
                        elif name == "AlarmDrift":
                            self.alarm_drift = bool(value)
                        elif name == "DriftText":
                            self.drift_text = str(value)
            return results

        service.write = checked_write
        await server.start()
        self.server = server
        log.info("twin PLC serving on %s (speedup %g)", self.endpoint, self.speedup)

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
            await self.server.stop()
            self.server = None
            log.info("twin PLC server stopped (the line runs on)")

    async def publish(self):
        if self.server is None:
            return
        _, ua = _ua()
        for name, value in self.values().items():
            if name in self.setpoint_names or name in CONTROLLER_STATUS:
                continue  # written by clients; the server side never overwrites them
            await self.server.write_attribute_value(self.nodes[name].nodeid,
                                                    ua.DataValue(ua.Variant(value, self._types[name])))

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
