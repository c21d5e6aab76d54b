"""``python -m jaxforge.deploy control RUN_DIR``: the edge controller (paper 3.2).

It subscribes to the line's cycle counter over OPC-UA, reads what the line measures in one call when a
new cycle is published (pyrometers, zone powers, bar position, mode: :data:`~jaxforge.deploy.nodes.MEASUREMENTS`),
updates its estimate of the bar's segment temperatures (:mod:`jaxforge.estimate`: the controller's twin
driven by the measured powers and movement, corrected by the pyrometers), builds the policy's
observation from it (the same function the env uses), runs the trained policy deterministically (jitted
on the host), applies the safety shield (the env's :func:`jaxforge.env.hot_zones`, on the estimate and on
the pyrometers the estimator accepted), clips to ``[0, P_max]`` and writes one setpoint per controlled
zone of the line file, with its status (``ControllerStatus``, ``PyrometerFlags``), in one call.

* Observations: a ``full`` or ``estimated`` policy runs on the estimate; ``soft_sensor=True`` reads the
  twin PLC's own ``SegmentTemperature`` instead (the paper's demonstration; a real line has no such
  node); a ``pyrometer`` policy reads the pyrometers.  A server without a node the controller needs is a
  setup error (:class:`SetupError`, raised at once, never retried as a network fault).
* Bad readings: a NaN, inf, implausible, stuck or far-off pyrometer is rejected by the estimator, flagged
  in the log and in ``PyrometerFlags``, and the controller goes on with the others.
* Models: DRL_n in normal production; DRL_wh (``--hold-run``) from the moment a warm hold starts until
  the bar that was held has left the line.
* Shadow mode (``shadow=True``, ``control --shadow``): everything is computed and logged beside the line's
  own setpoints, nothing is written, so a plant can watch the controller before it hands over.
* Faults: no new cycle for ``stale_periods`` control periods -> the recipe powers are written and the
  fault is logged; a lost connection (or a write that fails) -> a new ``Client`` is built and connected,
  with exponential backoff, until the server is back; it then resumes.  The PLC's own watchdog runs
  the recipe while nobody writes.  No value outside ``[0, P_max]`` (or NaN) is ever written.
* Log: one CSV row per cycle (measurements, estimate spread, rejected pyrometers, what was written, or
  nothing, latency, status) and one row per finished bar's piece in ``<log>.pieces.csv``, which
  ``python -m jaxforge.deploy plot`` draws with the evaluation's figures.
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.deploy.nodes import (CONTROLLER_STATUS, DEFAULT_ENDPOINT, MEASUREMENTS, NAMESPACE_URI, OBJECT,
                                   SOFT_SENSOR, SetupError, setpoint_names)
from jaxforge.env import hot_zones
from jaxforge.env.wrappers import controlled_zone_bounds
from jaxforge.estimate import OUTLIER, STATUS_NAMES, USED, measurement
from jaxforge.experiment import load_policy

log = logging.getLogger("jaxforge.deploy.edge")

MODE_CODES = {"normal": 0, "warm hold": 1, "stopped": 2}  # the twin's NORMAL, WARM_HOLD, STOPPED
MAX_BLIND_CYCLES = 12  # missed cycles the estimator predicts through without readings (1 min of line time)


def log_fields(plant, shadow: bool = False) -> tuple:
    """Columns of the per-cycle log: a pyrometer after and a power of each controlled zone (1-based
    numbers), the estimate's largest spread and the rejected pyrometers; in shadow mode the line's own
    setpoints beside what the controller would write."""
    zones = [z + 1 for z in plant.controlled_zones]
    return (("wall_time", "cycle", "bar", "mode", "model", "head_position")
            + tuple(f"pyrometer_zone{k}" for k in zones) + tuple(f"power{k}_w" for k in zones)
            + (tuple(f"line_power{k}_w" for k in zones) if shadow else ())
            + ("estimate_std_max_k", "pyrometers_rejected", "shielded", "latency_ms", "status"))


def _args(temperature, present, tail, time_s, in_hold, hold_time, pyrometers, pyrometer_ok):
    """The policy's inputs with the dtypes the compiled function was traced with (no recompile per cycle)."""
    return (np.asarray(temperature, np.float32), np.asarray(present, bool), np.float32(tail), np.float32(time_s),
            np.bool_(in_hold), np.float32(hold_time), np.asarray(pyrometers, np.float32),
            np.asarray(pyrometer_ok, bool))


@dataclasses.dataclass
class PolicyModel:
    """A trained policy with what it needs to turn measurements into setpoints."""

    name: str
    decide: callable  # _args(...) -> (powers W, shielded)
    observation: str
    p_max: np.ndarray
    plant: object  # the line description the policy was trained for
    n_segments: int
    env: object = None  # the policy's env (its estimator and twin)
    env_params: object = None

    @staticmethod
    def load(run_dir: Path, shield_margin: float = 10.0) -> "PolicyModel":
        art = load_policy(run_dir)  # seed 0 of a multi-seed run drives the line
        env, params = art.env, art.env_params
        lp = params.line
        plant = env.config.plant
        limit = plant.spec.max_temperature - shield_margin
        lo, hi = controlled_zone_bounds(env, lp)
        pyro_pos = env.line.pyrometer_positions(lp)
        segments = env.config.observation != "pyrometer"

        @jax.jit
        def decide(temperature, present, tail, time_s, in_hold, hold_time, pyrometers, pyrometer_ok):
            obs = env.observation_from_measurements(params, lp, temperature, present, tail, time_s, in_hold,
                                                    hold_time)
            action = art.act(obs[None])[0]
            power, _ = env.action_to_power(action, params)
            # The env's shield, on the pyrometers the estimator accepted and (given segments) on those too.
            hot = hot_zones(pyro_pos, pyrometers, pyrometer_ok, lo, hi, limit)
            if segments:
                points = env.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
                hot = hot | hot_zones(points, temperature, present, lo, hi, limit)
            return jnp.where(hot, 0.0, power), hot

        model = PolicyModel(run_dir.name, decide, env.config.observation,
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), plant,
                            env.config.line.n_segments, env, params)
        model.warm_up()
        return model

    def warm_up(self):
        """Compile now, with the argument types of a real cycle (a recompile there would trip the watchdog)."""
        n = self.plant.n_pyrometers if self.observation == "pyrometer" else self.n_segments
        n_pyro = self.plant.n_pyrometers
        jax.block_until_ready(self.decide(*_args(np.zeros(n), np.zeros(n, bool), 0.0, 0.0, False, 0.0,
                                                 np.zeros(n_pyro), np.zeros(n_pyro, bool))))

    def setpoints(self, m: dict, estimate=None):
        """Powers (W) and shielded zones for the measurements ``m``; ``estimate``: (segment temperatures,
        on line, pyrometers accepted) from the :class:`LineObserver`, or None (soft sensor / pyrometers)."""
        pyro = np.asarray(m["PyrometerTemperature"], np.float32)
        if estimate is not None:
            temperature, present, pyro_ok = estimate
        elif self.observation == "pyrometer":
            temperature, present = pyro, np.asarray(m["PyrometerBarPresent"], bool) & np.isfinite(pyro)
            pyro_ok = present
        else:
            temperature, present = m["SegmentTemperature"], m["SegmentOnLine"]
            pyro_ok = np.asarray(m["PyrometerBarPresent"], bool) & np.isfinite(pyro)
        power, shielded = self.decide(*_args(temperature, present, m["TailPosition"], m["BarTime"],
                                             m["Mode"] == "warm hold", m["HoldTime"], np.nan_to_num(pyro),
                                             pyro_ok))
        return np.asarray(power, np.float64), np.asarray(shielded)


class LineObserver:
    """The estimator beside the line: one ensemble filter followed across cycles and bars.

    ``observe(m)`` updates it with a cycle's measurements and returns the segment temperatures and their
    spread, the segments on the line and each pyrometer's status.  A new bar (``BarNumber`` advances)
    starts from the prior, keeping what the filter learnt about the line; cycles that were missed are
    predicted without readings.
    """

    def __init__(self, model: PolicyModel, seed: int = 0):
        env, params = model.env, model.env_params
        self.estimator, self.params = env.estimator, params.estimator
        self._update = jax.jit(self.estimator.update)
        self._init = jax.jit(self.estimator.init)
        lp = params.line

        def nominal(tail):  # the recipe's trajectory (the env's target profile) at the segments: a prior mid-bar
            centres = env.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
            return jnp.where(centres > 0, env.target_at(centres, lp, params), self.params.entry_temperature)

        self._nominal = jax.jit(nominal)
        self._new_bar = jax.jit(self.estimator.new_bar)
        self._output = jax.jit(lambda st: (*self.estimator.temperature(self.params, st), self.estimator.on_line(st)))
        self._key = jax.random.PRNGKey(seed)
        self.state, self._bar, self._cycle = None, None, None
        n_pyro = model.plant.n_pyrometers
        self.n_zones = model.plant.n_zones
        self.status = np.full(n_pyro, 1, np.int32)
        # Compile now, not in the first cycle.
        st = self._init(self.params, self._key, np.float32(0.0), self._nominal(np.float32(0.0)))
        dummy = measurement(np.zeros(n_pyro), np.zeros(n_pyro, bool), np.zeros(self.n_zones), np.float32(0.2), 0)
        jax.block_until_ready(self._output(self._update(self.params, self._new_bar(self.params, st, np.float32(0.0)),
                                                        dummy)))

    def observe(self, m: dict):
        bar, cycle, tail = int(m["BarNumber"]), int(m["Cycle"]), np.float32(m["TailPosition"])
        mode = MODE_CODES.get(m["Mode"], 0)
        power = np.asarray(m["ZonePower"], np.float32)
        reading = np.asarray(m["PyrometerTemperature"], np.float32)
        present = np.asarray(m["PyrometerBarPresent"], bool)
        if self.state is None:  # the first cycle seen: a bar may be half-way through the line already
            self.state = self._init(self.params, self._key, tail, self._nominal(tail))
        elif bar != self._bar:
            self.state = self._new_bar(self.params, self.state, tail)
        else:
            missed = max(0, cycle - self._cycle - 1)
            last_tail = float(self.state.tail)
            if missed > MAX_BLIND_CYCLES:  # a long outage: start again from the recipe trajectory
                self.state = self._init(self.params, self._key, tail, self._nominal(tail))
                missed = 0
            for k in range(missed):  # no readings for the cycles not seen: predict only
                t_k = np.float32(last_tail + (tail - last_tail) * (k + 1) / (missed + 1))
                blind = measurement(reading, np.zeros_like(present), power, t_k, mode)
                self.state = self._update(self.params, self.state, blind)
            self.state = self._update(self.params, self.state, measurement(reading, present, power, tail, mode))
        self._bar, self._cycle = bar, cycle
        mean, std, on_line = jax.device_get(self._output(self.state))
        self.status = np.asarray(self.state.status)
        return np.asarray(mean), np.asarray(std), np.asarray(on_line), self.status

    def rejected_text(self) -> str:
        """The pyrometers not used in the last update for a fault (1-based): "17:stuck 3:invalid"."""
        return " ".join(f"{j + 1}:{STATUS_NAMES[int(c)]}" for j, c in enumerate(self.status) if c > 1)


class _CycleHandler:
    """Subscription handler: puts every new cycle number on a queue."""

    def __init__(self, queue: asyncio.Queue):
        self.queue = queue

    def datachange_notification(self, node, val, data):
        self.queue.put_nowait(val)


class EdgeController:
    def __init__(self, normal: PolicyModel, hold: PolicyModel | None = None, endpoint: str = DEFAULT_ENDPOINT,
                 recipe_w=None, log_csv: Path | None = None, stale_periods: float = 3.0,
                 request_timeout: float = 2.0, max_backoff: float = 5.0, shadow: bool = False,
                 soft_sensor: bool = False):
        self.models = {"normal": normal, "hold": hold}
        self.shadow, self.soft_sensor = bool(shadow), bool(soft_sensor)
        # The estimator, unless every policy reads only pyrometers or the soft sensor is asked for.
        needs_segments = any(m is not None and m.observation != "pyrometer" for m in (normal, hold))
        self.observer = LineObserver(normal) if needs_segments and not self.soft_sensor else None
        self.endpoint = endpoint
        self.plant = normal.plant
        if hold is not None and (hold.plant.controlled_zones, hold.plant.n_pyrometers) != (
                self.plant.controlled_zones, self.plant.n_pyrometers):
            raise ValueError(f"--hold-run was trained for another line ({hold.plant.summary()}) than the normal run "
                             f"({self.plant.summary()})")
        self.setpoint_names = setpoint_names(self.plant.controlled_zones)
        self.pyrometer_after_zone = self.plant.pyrometer_after_zone()
        self.log_fields = log_fields(self.plant, self.shadow)
        n = len(self.setpoint_names)
        self.p_max = normal.p_max if hold is None else np.minimum(normal.p_max, hold.p_max)
        if recipe_w is None:
            recipe_w = self.plant.recipe_power[list(self.plant.controlled_zones)]
        recipe_w = np.asarray(recipe_w, np.float64)
        if recipe_w.size not in (1, n):
            raise ValueError(f"recipe_w must have {n} entries (one per controlled zone), got {recipe_w.size}")
        self.recipe_w = np.clip(np.broadcast_to(recipe_w, (n,)), 0.0, self.p_max)
        self.stale_periods, self.request_timeout, self.max_backoff = stale_periods, request_timeout, max_backoff
        self.log_csv = Path(log_csv) if log_csv else None
        self.latencies_ms = []
        self.events = []  # (wall time, text) of faults and recoveries
        self.pieces = {}  # bar -> exit temperatures
        self.connections = 0
        self.rejected_readings = 0  # pyrometer readings the estimator rejected
        self._held_bar = None
        self._last_bar = None
        self._stop = asyncio.Event()
        if self.log_csv:
            self.log_csv.parent.mkdir(parents=True, exist_ok=True)
            with open(self.log_csv, "w", newline="") as fh:
                csv.writer(fh).writerow(self.log_fields)

    # ---------------------------------------------------------------------------------- helpers
    def _event(self, text: str):
        self.events.append((time.time(), text))
        log.warning(text)

    def _row(self, m, model, powers, shielded, latency_ms, status, std_max=None, rejected="", line_powers=None):
        """One log row; ``powers`` None: nothing was written (or would be, in shadow mode)."""
        if not self.log_csv:
            return
        pyro = m.get("PyrometerTemperature") if m else None
        n = len(self.setpoint_names)
        row = [f"{time.time():.3f}", m.get("Cycle", "") if m else "", m.get("BarNumber", "") if m else "",
               m.get("Mode", "") if m else "", model, f"{m['HeadPosition']:.3f}" if m else ""]
        row += [f"{pyro[i]:.2f}" if pyro else "" for i in self.pyrometer_after_zone]
        row += [f"{p:.1f}" for p in powers] if powers is not None else [""] * n
        if self.shadow:
            row += [f"{p:.1f}" for p in line_powers] if line_powers is not None else [""] * n
        row += ["" if std_max is None else f"{std_max:.2f}", rejected,
                "" if shielded is None else int(np.sum(shielded)), f"{latency_ms:.2f}", status]
        with open(self.log_csv, "a", newline="") as fh:
            csv.writer(fh).writerow(row)

    def _record_pieces(self, m):
        """When the bar number advances, the finished bar's exit temperatures are in PieceExitTemperature."""
        bar = int(m["BarNumber"])
        if self._last_bar is not None and bar != self._last_bar:
            t = np.asarray(m["PieceExitTemperature"], np.float64)
            self.pieces[self._last_bar] = t
            if self.log_csv:
                with open(self.log_csv.with_suffix(".pieces.csv"), "a", newline="") as fh:
                    w = csv.writer(fh)
                    for k, v in enumerate(t):
                        w.writerow([self._last_bar, k, f"{v:.3f}"])
        self._last_bar = bar

    def choose(self, m) -> str:
        if self.models["hold"] is None:
            return "normal"
        bar = int(m["BarNumber"])
        if m["Mode"] == "warm hold":
            self._held_bar = bar
        return "hold" if self._held_bar == bar else "normal"

    def safe(self, powers) -> np.ndarray:
        """What may be written: finite, within [0, P_max] (NaN -> recipe)."""
        p = np.where(np.isfinite(powers), powers, self.recipe_w)
        return np.clip(p, 0.0, self.p_max)

    # ------------------------------------------------------------------------------------ loop
    async def _nodes(self, client) -> dict:
        """The line's nodes this controller uses; :class:`SetupError` naming any that are missing."""
        from asyncua import ua

        idx = await client.get_namespace_index(NAMESPACE_URI)
        obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
        needed = MEASUREMENTS + self.setpoint_names + ("ControlPeriod", "Speedup")
        if self.soft_sensor:
            needed += SOFT_SENSOR
        nodes, missing = {}, []
        for n in needed + CONTROLLER_STATUS:
            try:
                nodes[n] = await obj.get_child(f"{idx}:{n}")
            except ua.UaStatusCodeError:
                if n not in CONTROLLER_STATUS:  # optional: a line may not offer the status nodes
                    missing.append(n)
        if missing:
            hint = (" (the soft sensor: start serve-twin with --soft-sensor, or control without --soft-sensor to "
                    "run on the estimator)" if set(missing) <= set(SOFT_SENSOR) else "")
            raise SetupError(f"{self.endpoint} has no node(s) {missing} under {OBJECT}{hint}")
        return nodes

    async def _write_status(self, client, status_nodes: dict, rejected: str, flags):
        """The controller's status beside the setpoints, by node name, in a call of its own: a status node
        that refuses the write costs a logged warning, never the setpoints."""
        values = {"ControllerStatus": f"rejected: {rejected}" if rejected else "ok"}
        if flags is not None:  # without the estimator there are no flags to report
            values["PyrometerFlags"] = [int(f) for f in flags]
        names = [n for n in values if n in status_nodes]
        try:
            await client.write_values([status_nodes[n] for n in names], [values[n] for n in names])
        except (ConnectionError, OSError, asyncio.TimeoutError):
            raise
        except Exception as err:  # noqa: BLE001 - a refused status write is not a lost connection
            if not getattr(self, "_status_warned", False):
                self._event(f"status nodes {names} refused the write ({type(err).__name__}: {err}); setpoints "
                            f"are written as usual")
                self._status_warned = True

    async def _session(self, bars: int | None):
        from asyncua import Client

        client = Client(self.endpoint, timeout=self.request_timeout)
        await client.connect()
        self.connections += 1
        if self.connections > 1:
            self._event(f"reconnected to {self.endpoint} (connection {self.connections})")
        try:
            nodes = await self._nodes(client)
            read_names = MEASUREMENTS + (SOFT_SENSOR if self.soft_sensor else ())
            if self.shadow:
                read_names += self.setpoint_names  # the line's own setpoints, logged beside ours
            status_nodes = {n: nodes[n] for n in CONTROLLER_STATUS if n in nodes}
            period = float(await nodes["ControlPeriod"].read_value()) / float(await nodes["Speedup"].read_value())
            queue: asyncio.Queue = asyncio.Queue()
            sub = await client.create_subscription(max(1.0, 200.0 * period), _CycleHandler(queue))
            await sub.subscribe_data_change(nodes["Cycle"])
            read_nodes = [nodes[n] for n in read_names]
            write_nodes = [nodes[n] for n in self.setpoint_names]
            last_cycle = None
            while not self._stop.is_set():
                try:
                    cycle = await asyncio.wait_for(queue.get(), timeout=self.stale_periods * period)
                except asyncio.TimeoutError:
                    if self.shadow:
                        self._event(f"stale data: no new cycle for {self.stale_periods:g} control periods "
                                    f"(shadow mode: nothing written)")
                        self._row({}, "none", None, None, 0.0, "stale: shadow, nothing written")
                        await client.read_values(read_nodes[:1])  # raises if the connection is gone
                        continue
                    self._event(f"stale data: no new cycle for {self.stale_periods:g} control periods; "
                                f"writing the recipe powers")
                    await client.write_values(write_nodes, [float(p) for p in self.recipe_w])  # raises if gone
                    self._row({}, "recipe", self.recipe_w, None, 0.0, "stale: recipe")
                    continue
                while not queue.empty():  # only the newest cycle matters
                    cycle = queue.get_nowait()
                if cycle == last_cycle:
                    continue
                t0 = time.perf_counter()
                m = dict(zip(read_names, await client.read_values(read_nodes)))
                self._record_pieces(m)
                if bars is not None and len(self.pieces) >= bars:
                    self._stop.set()
                    break
                which = self.choose(m)
                estimate, std_max, rejected, flags = None, None, "", None
                if self.observer is not None:
                    mean, std, on_line, flags = self.observer.observe(m)
                    # The shield also trusts a reading the gate called an outlier (a hot bar is hot), not an
                    # invalid or stuck one.
                    estimate = (mean, on_line, (flags == USED) | (flags == OUTLIER))
                    std_max = float(np.max(np.where(on_line, std, 0.0)))
                    rejected = self.observer.rejected_text()
                    self.rejected_readings += int(np.sum(flags > 1))
                    if rejected:
                        log.warning("cycle %s: pyrometer readings rejected: %s", m["Cycle"], rejected)
                powers, shielded = self.models[which].setpoints(m, estimate)
                powers = self.safe(powers)
                if self.shadow:
                    line_powers = [m[n] for n in self.setpoint_names]
                    status = "shadow"
                else:
                    line_powers = None
                    await client.write_values(write_nodes, [float(p) for p in powers])
                    status = "ok"
                    if status_nodes:
                        await self._write_status(client, status_nodes, rejected, flags)
                latency = 1e3 * (time.perf_counter() - t0)
                self.latencies_ms.append(latency)
                self._row(m, self.models[which].name, powers, shielded, latency, status, std_max, rejected,
                          line_powers)
                last_cycle = m["Cycle"]
        finally:
            try:
                await asyncio.wait_for(client.disconnect(), timeout=self.request_timeout)
            except Exception:  # noqa: BLE001 - the connection may already be gone
                pass

    async def run(self, bars: int | None = None, timeout: float | None = None):
        """Control until ``bars`` bars have finished (None: until :meth:`stop`), reconnecting on faults."""
        delay = 0.1
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"controller did not finish {bars} bar(s) within {timeout} s")
            try:
                await self._session(bars)
                delay = 0.1
            except (asyncio.CancelledError, SetupError):
                raise
            except Exception as err:  # noqa: BLE001 - any fault of the connection: rebuild it
                self._event(f"connection to {self.endpoint} lost or refused ({type(err).__name__}: {err}); "
                            f"new client in {delay:.1f} s")
                self._row({}, "none", None, None, 0.0, f"disconnected ({type(err).__name__}): nothing written")
                await asyncio.sleep(delay)
                delay = min(2.0 * delay, self.max_backoff)
        return self.summary()

    def stop(self):
        self._stop.set()

    def summary(self) -> dict:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.array([np.nan])
        pieces = np.concatenate(list(self.pieces.values())) if self.pieces else np.array([])
        frac = self.plant.spec.fractions(pieces) if pieces.size else {"desired": float("nan"), "required": float("nan")}
        return {"cycles": len(self.latencies_ms), "latency_ms_median": float(np.median(lat)),
                "latency_ms_p95": float(np.percentile(lat, 95)), "latency_ms_max": float(np.max(lat)),
                "connections": self.connections, "faults": len(self.events), "bars": len(self.pieces),
                "rejected_readings": self.rejected_readings, "shadow": self.shadow,
                "fraction_desired": frac["desired"], "fraction_required": frac["required"]}
