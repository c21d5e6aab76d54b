"""``python -m jaxforge.deploy control RUN_DIR``: the edge controller (paper 3.2).

It subscribes to the line's cycle counter over OPC-UA, reads the measurements in one call when a new
cycle is published, builds the policy's observation from them (the same function the env uses),
runs the trained policy deterministically (jitted on the host), applies the safety shield (the env's
:func:`jaxforge.env.hot_zones`, on the segment temperatures a full-observation policy reads, else on the
pyrometers inside each controlled zone's coils), clips to ``[0, P_max]`` and writes one setpoint per
controlled zone of the line file in one call.

* Models: DRL_n in normal production; DRL_wh (``--hold-run``) from the moment a warm hold starts until
  the bar that was held has left the line.
* Faults: no new cycle for ``stale_periods`` control periods -> the recipe powers are written and the
  fault is logged; a lost connection (or a write that fails) -> a new ``Client`` is built and connected,
  with exponential backoff, until the server is back; it then resumes.  The PLC's own watchdog runs
  the recipe while nobody writes.  No value outside ``[0, P_max]`` (or NaN) is ever written.
* Log: one CSV row per cycle (measurements, action, latency, status) and one row per finished bar's
  piece in ``<log>.pieces.csv``, which ``python -m jaxforge.deploy plot`` draws with the evaluation's figures.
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

from jaxforge.deploy.nodes import DEFAULT_ENDPOINT, MEASUREMENTS, NAMESPACE_URI, OBJECT, setpoint_names
from jaxforge.env import hot_zones
from jaxforge.env.wrappers import controlled_zone_bounds
from jaxforge.experiment import load_policy

log = logging.getLogger("jaxforge.deploy.edge")


def log_fields(plant) -> tuple:
    """Columns of the per-cycle log: a pyrometer after and a power of each controlled zone (1-based numbers)."""
    zones = [z + 1 for z in plant.controlled_zones]
    return (("wall_time", "cycle", "bar", "mode", "model", "head_position")
            + tuple(f"pyrometer_zone{k}" for k in zones) + tuple(f"power{k}_w" for k in zones)
            + ("shielded", "latency_ms", "status"))


@dataclasses.dataclass
class PolicyModel:
    """A trained policy with what it needs to turn measurements into setpoints."""

    name: str
    decide: callable  # (temperature, present, tail, time, in_hold, hold_time, pyrometers) -> (powers W, shielded)
    observation: str
    p_max: np.ndarray
    plant: object  # the line description the policy was trained for
    n_segments: int

    @staticmethod
    def load(run_dir: Path, shield_margin: float = 10.0) -> "PolicyModel":
        art = load_policy(run_dir)  # seed 0 of a multi-seed run drives the line
        env, params = art.env, art.env_params
        lp = params.line
        plant = env.config.plant
        limit = plant.spec.max_temperature - shield_margin
        lo, hi = controlled_zone_bounds(env, lp)
        pyro_pos = env.line.pyrometer_positions(lp)
        full = env.config.observation == "full"

        @jax.jit
        def decide(temperature, present, tail, time_s, in_hold, hold_time, pyrometers):
            obs = env.observation_from_measurements(params, lp, temperature, present, tail, time_s, in_hold,
                                                    hold_time)
            action = art.act(obs[None])[0]
            power, _ = env.action_to_power(action, params)
            # The env's shield: on the segments a full-observation policy is given, else on the pyrometers.
            if full:
                points = env.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
                hot = hot_zones(points, temperature, present, lo, hi, limit)
            else:
                hot = hot_zones(pyro_pos, pyrometers, jnp.isfinite(pyrometers), lo, hi, limit)
            return jnp.where(hot, 0.0, power), hot

        model = PolicyModel(run_dir.name, decide, env.config.observation,
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), plant,
                            env.config.line.n_segments)
        model.warm_up()
        return model

    def warm_up(self):
        n = self.plant.n_pyrometers if self.observation == "pyrometer" else self.n_segments
        jax.block_until_ready(self.decide(np.zeros(n, np.float32), np.zeros(n, bool), 0.0, 0.0, False, 0.0,
                                          np.zeros(self.plant.n_pyrometers, np.float32)))

    def setpoints(self, m: dict):
        if self.observation == "pyrometer":
            temperature, present = m["PyrometerTemperature"], m["PyrometerBarPresent"]
        else:
            temperature, present = m["SegmentTemperature"], m["SegmentOnLine"]
        power, shielded = self.decide(np.asarray(temperature, np.float32), np.asarray(present, bool),
                                      np.float32(m["TailPosition"]), np.float32(m["BarTime"]),
                                      m["Mode"] == "warm hold", np.float32(m["HoldTime"]),
                                      np.asarray(m["PyrometerTemperature"], np.float32))
        return np.asarray(power, np.float64), np.asarray(shielded)


class _CycleHandler:
    """Subscription handler: puts every new cycle number on a queue."""

    def __init__(self, queue: asyncio.Queue):
        self.queue = queue

    def datachange_notification(self, node, val, data):
        self.queue.put_nowait(val)


class EdgeController:
    def __init__(self, normal: PolicyModel, hold: PolicyModel | None = None, endpoint: str = DEFAULT_ENDPOINT,
                 recipe_w=None, log_csv: Path | None = None, stale_periods: float = 3.0,
                 request_timeout: float = 2.0, max_backoff: float = 5.0):
        self.models = {"normal": normal, "hold": hold}
        self.endpoint = endpoint
        self.plant = normal.plant
        if hold is not None and (hold.plant.controlled_zones, hold.plant.n_pyrometers) != (
                self.plant.controlled_zones, self.plant.n_pyrometers):
            raise ValueError(f"--hold-run was trained for another line ({hold.plant.summary()}) than the normal run "
                             f"({self.plant.summary()})")
        self.setpoint_names = setpoint_names(self.plant.controlled_zones)
        self.pyrometer_after_zone = self.plant.pyrometer_after_zone()
        self.log_fields = log_fields(self.plant)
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

    def _row(self, m, model, powers, shielded, latency_ms, status):
        if not self.log_csv:
            return
        pyro = m.get("PyrometerTemperature") if m else None
        row = [f"{time.time():.3f}", m.get("Cycle", "") if m else "", m.get("BarNumber", "") if m else "",
               m.get("Mode", "") if m else "", model, f"{m['HeadPosition']:.3f}" if m else ""]
        row += [f"{pyro[i]:.2f}" if pyro else "" for i in self.pyrometer_after_zone]
        row += [f"{p:.1f}" for p in powers] + [int(np.sum(shielded)), f"{latency_ms:.2f}", status]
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
    async def _session(self, bars: int | None):
        from asyncua import Client

        client = Client(self.endpoint, timeout=self.request_timeout)
        await client.connect()
        self.connections += 1
        if self.connections > 1:
            self._event(f"reconnected to {self.endpoint} (connection {self.connections})")
        try:
            idx = await client.get_namespace_index(NAMESPACE_URI)
            obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
            nodes = {n: await obj.get_child(f"{idx}:{n}") for n in MEASUREMENTS + self.setpoint_names
                     + ("ControlPeriod", "Speedup")}
            period = float(await nodes["ControlPeriod"].read_value()) / float(await nodes["Speedup"].read_value())
            queue: asyncio.Queue = asyncio.Queue()
            sub = await client.create_subscription(max(1.0, 200.0 * period), _CycleHandler(queue))
            await sub.subscribe_data_change(nodes["Cycle"])
            read_nodes = [nodes[n] for n in MEASUREMENTS]
            write_nodes = [nodes[n] for n in self.setpoint_names]
            last_cycle = None
            while not self._stop.is_set():
                try:
                    cycle = await asyncio.wait_for(queue.get(), timeout=self.stale_periods * period)
                except asyncio.TimeoutError:
                    self._event(f"stale data: no new cycle for {self.stale_periods:g} control periods; "
                                f"writing the recipe powers")
                    await client.write_values(write_nodes, [float(p) for p in self.recipe_w])  # raises if gone
                    self._row({}, "recipe", self.recipe_w, np.zeros(len(self.recipe_w)), 0.0, "stale: recipe")
                    continue
                while not queue.empty():  # only the newest cycle matters
                    cycle = queue.get_nowait()
                if cycle == last_cycle:
                    continue
                t0 = time.perf_counter()
                m = dict(zip(MEASUREMENTS, await client.read_values(read_nodes)))
                self._record_pieces(m)
                if bars is not None and len(self.pieces) >= bars:
                    self._stop.set()
                    break
                which = self.choose(m)
                powers, shielded = self.models[which].setpoints(m)
                powers = self.safe(powers)
                await client.write_values(write_nodes, [float(p) for p in powers])
                latency = 1e3 * (time.perf_counter() - t0)
                self.latencies_ms.append(latency)
                self._row(m, self.models[which].name, powers, shielded, latency, "ok")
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
            except asyncio.CancelledError:
                raise
            except Exception as err:  # noqa: BLE001 - any fault of the connection: rebuild it
                self._event(f"connection to {self.endpoint} lost or refused ({type(err).__name__}: {err}); "
                            f"new client in {delay:.1f} s")
                self._row({}, "none", self.recipe_w, np.zeros(len(self.recipe_w)), 0.0,
                          f"disconnected: {type(err).__name__}")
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
                "fraction_desired": frac["desired"], "fraction_required": frac["required"]}
