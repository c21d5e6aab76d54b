"""``python -m jaxforge.deploy control RUN_DIR``: the edge controller (paper 3.2).

It subscribes to the line's cycle counter over OPC-UA, reads what the line measures in one call when a
new cycle is published (pyrometers, zone powers, bar position, mode: :data:`~jaxforge.deploy.nodes.MEASUREMENTS`),
updates its estimate of the bar's segment temperatures (:mod:`jaxforge.estimate`: the controller's twin
driven by the measured powers and movement, corrected by the pyrometers), builds the policy's
observation from it (the same function the env uses), runs the trained policy deterministically (jitted
on the host), applies the safety shield (the env's :func:`jaxforge.env.hot_zones`, on the estimate and on
the pyrometers the estimator accepted), then the env's predictive safety filter
(:func:`jaxforge.env.wrappers.safe_setpoints`, on the estimate: the coming period predicted at the worst corner
of the run's physics ranges; ``control --safety-filter off`` to leave it out; the zones it reduced go to the
record's ``filtered`` column), clips to ``[0, P_max]`` and writes one setpoint per controlled
zone of the line file, with its status (``ControllerStatus``, ``PyrometerFlags``), in one call.

* Observations: a ``full`` or ``estimated`` policy runs on the estimate; ``soft_sensor=True`` reads the
  twin PLC's own ``SegmentTemperature`` instead (the paper's demonstration; a real line has no such
  node); a ``pyrometer`` policy reads the pyrometers.  A server without a node the controller needs is a
  setup error (:class:`SetupError`, raised at once, never retried as a network fault).
* Bad readings: a NaN, inf, implausible, stuck or far-off pyrometer is rejected by the estimator, flagged
  in the log and in ``PyrometerFlags``, and the controller goes on with the others.
* Models: DRL_n in normal production; DRL_wh (``--hold-run``) from the moment a warm hold starts until
  the bar that was held has left the line.  A continuous-production policy (on the pyrometers or the bar tracker)
  alone, on a ``serve-twin --mode production`` line: its observation has the line's state (``nodes.LINE_STATE``: s
  into the shift, stopped, s into the stop or since the restart), its safety filter starts from the bar tracker
  (:class:`HeaterTracker`: every bar in the heater, bounded from above between the pyrometers), the record has
  every bar that leaves (docs/production.md).
* Shadow mode (``shadow=True``, ``control --shadow``): everything is computed and logged beside the line's
  own setpoints, nothing is written, so a plant can watch the controller before it hands over.
* Faults: no new cycle for ``stale_periods`` control periods -> the recipe powers are written and the
  fault is logged; a lost connection (or a write that fails) -> a new ``Client`` is built and connected,
  with exponential backoff, until the server is back; it then resumes.  The PLC's own watchdog runs
  the recipe while nobody writes.  No value outside ``[0, P_max]`` (or NaN) is ever written.
* Drift: the estimator's innovations and zone gains go through the drift detector
  (:mod:`jaxforge.estimate.drift`: two-sided CUSUM tests per zone); a zone whose line drifted from the
  twin raises ``AlarmDrift`` and names the zone in ``DriftText`` (the PLC's ``AlarmText`` advises to
  recalibrate the twin), and the alarm is logged.
* Log: the line's log (:mod:`jaxforge.twin.linelog`, what ``python -m jaxforge.calibrate`` reads): one row
  per cycle with measurements (line time, bar, mode, head position, every zone's applied power, every
  pyrometer) followed by the controller's own columns (:func:`log_fields`: what it wrote, the estimate's
  spread, rejected pyrometers, latency, status, drift statistics); one row per finished bar's piece in
  ``<log>.pieces.csv``; faults, recoveries, drift alarms and cycles without measurements in
  ``<log>.events.csv``.  A restarted controller continues the files.  ``python -m jaxforge.deploy plot``
  draws them with the evaluation's figures.
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import json
import logging
import os
import socket
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.deploy.nodes import (CONTROLLER_STATUS, DEFAULT_ENDPOINT, HISTORY, LEASE, LINE_STATE, MEASUREMENTS,
                                   NAMESPACE_URI, OBJECT, SOFT_SENSOR, SetupError, setpoint_names)
from jaxforge.deploy.record import Record, refusal
from jaxforge.deploy.security import ClientSecurity
from jaxforge.env import hot_zones
from jaxforge.env.wrappers import controlled_zone_bounds, safe_setpoints, tracked_safe_power
from jaxforge.estimate import OUTLIER, STATUS_NAMES, USED, measurement
from jaxforge.estimate import drift as drift_detector
from jaxforge.estimate.tracking import tracked_measurement
from jaxforge.experiment import load_policy
from jaxforge.twin.linelog import TEMPERATURE_RANGE_C, LogWriter

log = logging.getLogger("jaxforge.deploy.edge")

MODE_CODES = {"normal": 0, "warm hold": 1, "stopped": 2}  # the twin's NORMAL, WARM_HOLD, STOPPED
MAX_BLIND_CYCLES = 12  # missed cycles the estimator predicts through without readings (1 min of line time)
DRIFT_ADVICE = "recalibrate the twin (python -m jaxforge.calibrate)"


def log_fields(plant, shadow: bool = False) -> tuple:
    """The controller's own columns of the per-cycle log, after the line log's
    (:func:`jaxforge.twin.linelog.cycle_fields`): what it wrote to each controlled zone (1-based numbers;
    empty: nothing written), in shadow mode the line's own setpoints beside it, the estimate's largest
    spread, the rejected pyrometers, the shielded zones, the zones the safety filter reduced, latency (read to
    write, the filter included), status, the lease's controller id and heartbeat sent with the write (the
    PLC's journal of writes names the same pair: a row and the write the line took join exactly; empty when
    nothing was sent, in shadow mode, or on a line without the lease), and the drift detector's
    statistic per zone (signed: negative, the zone heats less than the twin; +-1 is the alarm level) with
    the alarmed zones ("2:less")."""
    zones = [z + 1 for z in plant.controlled_zones]
    return (("wall_time", "cycle", "model") + tuple(f"setpoint_{k}_w" for k in zones)
            + (tuple(f"line_setpoint_{k}_w" for k in zones) if shadow else ())
            + ("estimate_std_max_k", "pyrometers_rejected", "shielded", "filtered", "latency_ms", "status",
               "controller_id", "heartbeat")
            + tuple(f"drift_{k + 1}" for k in range(plant.n_zones)) + ("drift_alarm",))


EVENT_FIELDS = ("wall_time", "cycle", "event")


def events_path(path) -> Path:
    """The events file beside a cycle log: ``run.csv`` -> ``run.events.csv``."""
    return Path(path).with_suffix(".events.csv")


class ControllerLog:
    """The controller's log: the line's log (:class:`~jaxforge.twin.linelog.LogWriter`, continued when the
    file exists), its pieces file, and ``<log>.events.csv`` (``wall_time, cycle, event``) for faults,
    recoveries, drift alarms and every cycle that cannot be a line-log row (no measurements, or
    measurements the line log refuses: non-finite position or powers, line time going back)."""

    def __init__(self, path, plant, extra_fields: tuple):
        self.plant = plant
        self.writer = LogWriter(path, plant, extra_fields)
        self.path, self.events_path = self.writer.path, events_path(path)
        if not (self.events_path.is_file() and self.events_path.stat().st_size > 0):
            with open(self.events_path, "w", newline="") as fh:
                csv.writer(fh).writerow(EVENT_FIELDS)
        # What a controller before this one logged (a restart continues its files): the last line time and
        # bar, the bars with rows (their pieces may be logged) and the bars whose pieces are in.
        self.last_time, self.last_bar, self.bars, self.pieces_logged = -np.inf, -1, set(), set()
        with open(self.path, newline="") as fh:
            for r in csv.DictReader(fh):
                try:
                    self.last_time, self.last_bar = float(r["time_s"]), int(float(r["bar"]))
                    self.bars.add(self.last_bar)
                except (TypeError, ValueError):
                    continue
        with open(self.writer.pieces_path, newline="") as fh:
            for r in csv.DictReader(fh):
                try:
                    self.pieces_logged.add(int(float(r["bar"])))
                except (TypeError, ValueError):
                    continue

    def event(self, cycle, text: str):
        with open(self.events_path, "a", newline="") as fh:
            csv.writer(fh).writerow([f"{time.time():.3f}", "" if cycle is None else cycle, text])

    def refusal(self, m: dict) -> str:
        """Why the measurements ``m`` cannot be a row of the line log ("" if they can)."""
        return refusal(self.plant, m, self.last_time, self.last_bar)

    def close(self):
        pass

    def row(self, m: dict, **extra) -> bool:
        """The cycle's row (False, with an event, when the measurements cannot be one)."""
        why = self.refusal(m)
        if why:
            self.event(m.get("Cycle"), f"cycle not in the line log: {why}; {extra.get('status', '')}")
            return False
        lo, hi = TEMPERATURE_RANGE_C
        # An implausible reading (the estimator calls it invalid) is no reading: empty, like a dropout.
        pyro = [t if np.isfinite(t) and lo <= t <= hi else np.nan
                for t in np.asarray(m["PyrometerTemperature"], np.float64)]
        self.writer.row(m["SimTime"], m["BarNumber"], m["Mode"], m["HeadPosition"], m["ZonePower"], pyro, **extra)
        self.last_time, self.last_bar = float(m["SimTime"]), int(m["BarNumber"])
        self.bars.add(self.last_bar)
        return True

    def pieces(self, bar: int, exits, from_history: bool = False) -> bool:
        """A finished bar's pieces (False: logged before, or the log has no cycle of the bar and they are not
        from the PLC's history of finished bars)."""
        if bar in self.pieces_logged:
            return False  # a controller before this one logged them
        if bar not in self.bars and not from_history:
            self.event(None, f"pieces of bar {bar} not logged: the log has no cycle of that bar")
            return False
        self.writer.pieces(bar, exits)
        self.pieces_logged.add(bar)
        return True

    def commit(self):
        """Nothing to do: every row and piece is written when it is given."""


def _args(temperature, present, tail, time_s, in_hold, hold_time, pyrometers, pyrometer_ok, rings):
    """The policy's inputs with the dtypes the compiled function was traced with (no recompile per cycle).
    ``rings``: (n_segments, n_radial) C, every ring of every segment (the estimator's; the segment temperature
    itself on a lumped twin, one ring)."""
    return (np.asarray(temperature, np.float32), np.asarray(present, bool), np.float32(tail), np.float32(time_s),
            np.bool_(in_hold), np.float32(hold_time), np.asarray(pyrometers, np.float32),
            np.asarray(pyrometer_ok, bool), np.asarray(rings, np.float32))


def _shield(env, lp, limit: float, segments: bool):
    """The env's shield on measurements: a controlled zone with an accepted pyrometer reading (or, given
    ``segments``, an estimated segment) above ``limit`` inside it gets no power.  Traceable (used inside jit)."""
    lo, hi = controlled_zone_bounds(env, lp)
    pyro_pos = env.line.pyrometer_positions(lp)

    def shield(power, temperature, present, tail, pyrometers, pyrometer_ok):
        hot = hot_zones(pyro_pos, pyrometers, pyrometer_ok, lo, hi, limit)
        if segments:
            points = env.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
            hot = hot | hot_zones(points, temperature, present, lo, hi, limit)
        return jnp.where(hot, 0.0, power), hot

    return shield


def _safety_filter(env, params, enabled: bool):
    """The env's predictive safety filter (:func:`jaxforge.env.wrappers.safe_setpoints`) on the powers about to
    be written, from the segment temperatures the controller has (the estimator's mean, or the soft sensor;
    on a radial twin every ring of them, ``rings``: the estimator's, since the surface is no bound on a hottest
    ring under it): ``(power, temperature, rings, present, tail, time_s, in_hold, hold_time) -> (safe power W,
    filtered zones)``.  Off (``enabled`` False, or a pyrometer policy, which has no segment temperatures to
    predict from): the powers as they are, no zone filtered.  Traceable (used inside jit)."""
    n = len(env.config.plant.controlled_zones)
    radial = env.line.config.n_radial > 1

    def check(power, temperature, rings, present, tail, time_s, in_hold, hold_time):
        if not enabled:
            return power, jnp.zeros(n, bool)
        return safe_setpoints(env, params, power, rings if radial else temperature, present, tail, time_s, in_hold,
                              hold_time)

    return check


@dataclasses.dataclass
class PolicyModel:
    """A trained policy with what it needs to turn measurements into setpoints."""

    name: str
    decide: callable  # _args(...) -> (powers W, shielded zones, zones the safety filter reduced)
    observation: str
    p_max: np.ndarray
    plant: object  # the line description the policy was trained for
    n_segments: int
    env: object = None  # the policy's env (its estimator and twin)
    env_params: object = None
    safety_filter: bool = False  # the predictive safety filter runs on every cycle's setpoints
    needs_rings: bool = False  # the filter or the planner starts from every ring (a radial twin): the estimator's
    production: bool = False  # a continuous-production policy: it observes the line's state (LINE_STATE nodes)
    needs_tracker: bool = False  # its filter or its observation reads the bar tracker (HeaterTracker)

    @staticmethod
    def load(run_dir: Path, shield_margin: float = 10.0, safety_filter: bool = True) -> "PolicyModel":
        """``safety_filter``: the env's predictive safety filter after the shield (not for a pyrometer
        policy: it predicts from segment temperatures)."""
        art = load_policy(run_dir)  # seed 0 of a multi-seed run drives the line
        env, params = art.env, art.env_params
        lp = params.line
        plant = env.config.plant
        production = env.config.mode == "production"
        if production and env.config.observation not in ("pyrometer", "tracked"):
            raise SetupError(f"{run_dir} is a continuous-production run on the {env.config.observation!r} observation "
                             f"(the twin's temperatures along the whole line, every bar), which nothing on a line "
                             f"measures: a production policy reads the pyrometers or the bar tracker (train it with "
                             f"--observation pyrometer or tracked)")
        limit = plant.spec.max_temperature - shield_margin
        segments = env.config.observation != "pyrometer" and not production  # production: on the pyrometers
        shield = _shield(env, lp, limit, segments=segments)
        if production:
            return PolicyModel._production(run_dir, art, shield, safety_filter)
        check = _safety_filter(env, params, safety_filter and segments)

        @jax.jit
        def decide(temperature, present, tail, time_s, in_hold, hold_time, pyrometers, pyrometer_ok, rings):
            obs = env.observation_from_measurements(params, lp, temperature, present, tail, time_s, in_hold,
                                                    hold_time)
            action = art.act(obs[None])[0]
            power, _ = env.action_to_power(action, params)
            power, shielded = shield(power, temperature, present, tail, pyrometers, pyrometer_ok)
            power, filtered = check(power, temperature, rings, present, tail, time_s, in_hold, hold_time)
            return power, shielded, filtered

        model = PolicyModel(run_dir.name, decide, env.config.observation,
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), plant,
                            env.config.line.n_segments, env, params, safety_filter and segments,
                            needs_rings=safety_filter and segments and env.line.config.n_radial > 1,
                            production=production)
        model.warm_up()
        return model

    @staticmethod
    def _production(run_dir: Path, art, shield, safety_filter: bool) -> "PolicyModel":
        """A continuous-production policy: its observation from the pyrometers and the line's state, the shield on
        the pyrometers, then (``safety_filter``) the env's filter on the controlled zones from the bar tracker's
        bound of every bar in the heater (:class:`HeaterTracker`: its state is the ``estimate`` of
        :meth:`decide_measured`), as the evaluation runs it with ``--safety-state tracked``."""
        env, params = art.env, art.env_params
        lp = params.line
        tp = env.tracker_params(params)
        observation = env.config.observation

        def policy_power(pyrometers, present, time_s, stopped, mode_time, pyrometer_ok, tracker_state):
            if observation == "tracked":
                obs = env.observation_from_tracker(params, tracker_state, time_s, stopped, mode_time)
            else:
                obs = env.observation_from_measurements(params, lp, pyrometers, present, 0.0, time_s, stopped,
                                                        mode_time)
            power, _ = env.action_to_power(art.act(obs[None])[0], params)
            return shield(power, pyrometers, present, 0.0, pyrometers, pyrometer_ok)

        @jax.jit
        def decide(pyrometers, present, time_s, stopped, mode_time, pyrometer_ok, tracker_state):
            power, shielded = policy_power(pyrometers, present, time_s, stopped, mode_time, pyrometer_ok,
                                           tracker_state)
            if not safety_filter:
                return power, shielded, jnp.zeros(power.shape, bool)
            power, filtered = tracked_safe_power(env, params, tp, tracker_state, power)
            return power, shielded, filtered

        model = PolicyModel(run_dir.name, decide, observation,
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), env.config.plant,
                            env.config.line.n_segments, env, params, safety_filter, production=True,
                            needs_tracker=safety_filter or observation == "tracked")
        model.warm_up()
        return model

    @staticmethod
    def mpc(run_dir: Path, config=None, shield_margin: float = 10.0, safety_filter: bool = True) -> "PolicyModel":
        """The receding-horizon controller (:class:`jaxforge.control.Planner`) in place of the run's policy: the
        same line, twin and estimator (the run's env), the plan carried from cycle to cycle as the next warm
        start and begun again from the recipe when a new bar enters; the same shield after it.  It drives the
        warm hold and the restart itself (it plans on the line's mode).  ``config``: a
        :class:`jaxforge.control.MpcConfig` (validated before anything compiles)."""
        from jaxforge.control import MpcConfig, Planner

        art = load_policy(run_dir)
        env, params = art.env, art.env_params
        if env.config.mode == "production":
            return PolicyModel._production_mpc(run_dir, art, config or MpcConfig(), shield_margin, safety_filter)
        if env.config.observation == "pyrometer":
            raise SetupError(f"--controller mpc plans on the segment temperatures; {run_dir} is a pyrometer-only run "
                             f"(train it with --observation full or estimated, whose env carries the estimator)")
        planner = Planner(env, params, config or MpcConfig())  # validates the settings
        next_powers = planner.compiled()
        lp = params.line
        shield = jax.jit(_shield(env, lp, env.config.plant.spec.max_temperature - shield_margin, segments=True))
        check = jax.jit(_safety_filter(env, params, safety_filter))
        carried = {"plan": planner.initial_plan(), "time": np.inf}

        radial = env.line.config.n_radial > 1

        def decide(temperature, present, tail, time_s, in_hold, hold_time, pyrometers, pyrometer_ok, rings):
            if float(time_s) < carried["time"]:  # a new bar (its time starts again): plan from the recipe
                carried["plan"] = planner.initial_plan()
            carried["time"] = float(time_s)
            bar = Planner.measured(rings if radial else temperature, present, tail, time_s, bool(in_hold), hold_time)
            power, carried["plan"], _ = next_powers(bar, carried["plan"])
            power, shielded = shield(power, temperature, present, tail, pyrometers, pyrometer_ok)
            power, filtered = check(power, temperature, rings, present, tail, time_s, in_hold, hold_time)
            return power, shielded, filtered

        model = PolicyModel(f"mpc({run_dir.name})", decide, "full",
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), env.config.plant,
                            env.config.line.n_segments, env, params, safety_filter, needs_rings=radial)
        model.warm_up()
        carried.update(plan=planner.initial_plan(), time=np.inf)  # the warm-up's call is not a bar
        return model

    @staticmethod
    def _production_mpc(run_dir: Path, art, config, shield_margin: float, safety_filter: bool) -> "PolicyModel":
        """The shift planner (:class:`jaxforge.control.ShiftPlanner`) on a continuous-production run's line: every
        bar in the heater from the bar tracker's bound (what the line measures), the line's mode as it reports it;
        the plan carried from cycle to cycle as the next warm start; the shield on the pyrometers and
        (``safety_filter``) the env's filter on the tracker after it, as for the run's policy."""
        from jaxforge.control import ShiftPlanner

        env, params = art.env, art.env_params
        lp = params.line
        planner = ShiftPlanner(env, params, config)  # validates the settings
        tp = env.tracker_params(params)
        shield = _shield(env, lp, env.config.plant.spec.max_temperature - shield_margin, segments=False)

        @jax.jit
        def plan_and_check(pyrometers, present, time_s, stopped, mode_time, pyrometer_ok, tracker_state, plan):
            line = planner.line_from_tracker_state(tracker_state, time_s, stopped, mode_time)
            action, plan, _ = planner.act(line, plan)
            power = planner.action_power(action)
            power, shielded = shield(power, pyrometers, present, 0.0, pyrometers, pyrometer_ok)
            if not safety_filter:
                return power, shielded, jnp.zeros(power.shape, bool), plan
            power, filtered = tracked_safe_power(env, params, tp, tracker_state, power)
            return power, shielded, filtered, plan

        carried = {"plan": planner.initial_plan()}

        def decide(pyrometers, present, time_s, stopped, mode_time, pyrometer_ok, tracker_state):
            power, shielded, filtered, carried["plan"] = plan_and_check(
                pyrometers, present, time_s, stopped, mode_time, pyrometer_ok, tracker_state, carried["plan"])
            return power, shielded, filtered

        model = PolicyModel(f"mpc({run_dir.name})", decide, "tracked",
                            np.asarray(env.controlled_power(lp.zone_max_power), np.float64), env.config.plant,
                            env.config.line.n_segments, env, params, safety_filter, production=True,
                            needs_tracker=True)
        model.warm_up()
        carried["plan"] = planner.initial_plan()  # the warm-up's call is not the line's
        return model

    def warm_up(self):
        """Compile now, with the argument types of a real cycle (a recompile there would trip the watchdog)."""
        n = self.plant.n_pyrometers if self.observation == "pyrometer" else self.n_segments
        n_pyro = self.plant.n_pyrometers
        if self.production:  # the tracker's start and update, and the decision on its state (or without one)
            z = np.zeros(n_pyro)
            m = dict(PyrometerTemperature=z, PyrometerBarPresent=z.astype(bool), Cycle=0, TailPosition=0.0,
                     BarNumber=0, ZonePower=np.zeros(self.plant.n_zones), Mode="normal", HoldTime=0.0, RunTime=0.0,
                     ShiftTime=0.0)
            if not self.needs_tracker:
                jax.block_until_ready(self.decide_measured(m))
                return
            tracker = HeaterTracker(self)
            tracker.observe(m)
            jax.block_until_ready(self.decide_measured(m, tracker.observe(dict(m, Cycle=1))))
            return
        jax.block_until_ready(self.decide(*_args(np.zeros(n), np.zeros(n, bool), 0.0, 0.0, False, 0.0,
                                                 np.zeros(n_pyro), np.zeros(n_pyro, bool),
                                                 np.zeros((n, self.n_radial)))))

    @property
    def n_radial(self) -> int:
        """Rings per segment of the policy's twin (1: lumped)."""
        return 1 if self.env is None else self.env.line.config.n_radial

    def setpoints(self, m: dict, estimate=None):
        """Powers (W) and shielded zones for the measurements ``m``; ``estimate``: (segment temperatures,
        on line, pyrometers accepted, ring temperatures (n_segments, n_radial)) from the :class:`LineObserver`,
        or None (soft sensor / pyrometers)."""
        power, shielded, _ = self.decide_measured(m, estimate)
        return power, shielded

    def line_state(self, m: dict):
        """``(time s, in hold, hold time s)`` of the policy's observation from the measurements ``m``: the bar's
        time, the warm hold and the time into it; for a continuous-production policy the line's state: s into
        the shift, stopped, and s into the stop or (running) since the restart."""
        if self.production:
            stopped = m["Mode"] != "normal"
            return m["ShiftTime"], stopped, m["HoldTime"] if stopped else m["RunTime"]
        return m["BarTime"], m["Mode"] == "warm hold", m["HoldTime"]

    def decide_measured(self, m: dict, estimate=None):
        """:meth:`setpoints` with the zones the safety filter reduced: ``(powers W, shielded, filtered)``.  A
        continuous-production policy with its filter takes its :class:`HeaterTracker`'s state as ``estimate``."""
        pyro = np.asarray(m["PyrometerTemperature"], np.float32)
        if self.production:
            if estimate is None and self.needs_tracker:
                raise SetupError(f"{self.name}: its safety filter (or its observation) reads the bar tracker: pass "
                                 f"its state (HeaterTracker.observe of this cycle's measurements)")
            present = np.asarray(m["PyrometerBarPresent"], bool) & np.isfinite(pyro)
            power, shielded, filtered = self.decide(pyro, present, *_line_state_args(*self.line_state(m)),
                                                    present, estimate)
            return np.asarray(power, np.float64), np.asarray(shielded), np.asarray(filtered)
        rings = None
        if estimate is not None:
            temperature, present, pyro_ok, *rest = estimate
            rings = rest[0] if rest else None
        elif self.observation == "pyrometer":
            temperature, present = pyro, np.asarray(m["PyrometerBarPresent"], bool) & np.isfinite(pyro)
            pyro_ok = present
        else:
            temperature, present = m["SegmentTemperature"], m["SegmentOnLine"]
            pyro_ok = np.asarray(m["PyrometerBarPresent"], bool) & np.isfinite(pyro)
        if rings is None and self.needs_rings:
            raise SetupError(f"{self.name}: its twin has {self.n_radial} rings per segment and its safety filter "
                             f"(or planner) starts from every ring: only the estimator has them (its estimate's "
                             f"ring temperatures; not the soft sensor)")
        if rings is None:  # one ring per segment (a lumped twin), or nothing reads the rings
            rings = np.broadcast_to(np.asarray(temperature, np.float32)[:, None], (len(temperature), self.n_radial))
        power, shielded, filtered = self.decide(*_args(temperature, present, m["TailPosition"], *self.line_state(m),
                                                       np.nan_to_num(pyro), pyro_ok, rings))
        return np.asarray(power, np.float64), np.asarray(shielded), np.asarray(filtered)


def _line_state_args(time_s, stopped, mode_time):
    return np.float32(time_s), np.bool_(stopped), np.float32(mode_time)


class HeaterTracker:
    """The bar tracker beside a continuous-production line (:mod:`jaxforge.estimate.tracking`): every bar in the
    heater where the line says, each piece's temperature bounded from above between the pyrometers; what the
    edge's safety filter starts from on a production policy.

    ``observe(m)`` takes a cycle's published values (pyrometers, zone powers, the front bar's number and tail, the
    line's mode and ``HoldTime``/``RunTime``) and returns the tracker's state.  It starts on the first cycle it sees
    (the bars in the heater on the recipe's trajectory plus a margin, then the readings; the filter takes those
    pieces to be at the limit until a reading has set them; every bar that enters later is a bound from the
    hottest stock on), and starts again after a missed cycle (what the line did in it is not known), a
    cycle counter that went back, or a front bar it does not have (the line renumbered its bars)."""

    def __init__(self, model: "PolicyModel"):
        env, params = model.env, model.env_params
        jits = model.__dict__.get("_tracker_jits")
        if jits is None:
            core, tp = env.unwrapped, env.tracker_params(params)
            jits = model.__dict__["_tracker_jits"] = (
                jax.jit(lambda m: core.start_tracker(params, m)), jax.jit(lambda st, m: core.tracker.update(tp, st, m)),
                jax.jit(lambda st: core.tracker.temperature(tp, st)))
        self._init, self._update, self._temperature = jits
        self.state, self._cycle, self._serials, self.restarts = None, None, set(), 0

    def observe(self, m: dict):
        stopped = m["Mode"] != "normal"
        meas = tracked_measurement(m["PyrometerTemperature"], m["PyrometerBarPresent"], m["ZonePower"],
                                   m["TailPosition"], m["BarNumber"], MODE_CODES.get(m["Mode"], MODE_CODES["warm hold"]),
                                   m["HoldTime"] if stopped else m["RunTime"])
        cycle, bar = int(m["Cycle"]), int(m["BarNumber"])
        if self.state is not None and cycle == self._cycle:
            return self.state  # this cycle's update is done
        if self.state is not None and cycle == self._cycle + 1 and bar in self._serials:
            self.state = self._update(self.state, meas)
        else:
            if self.state is not None:  # a missed cycle, line time going back, or a bar the tracker does not have
                self.restarts += 1
                log.warning("cycle %s: the bar tracker starts again (last cycle seen %s, front bar %s)", cycle,
                            self._cycle, bar)
            self.state = self._init(meas)
        self._cycle = cycle
        self._serials = set(np.asarray(self.state.serial).tolist())
        return self.state

    def temperature(self) -> np.ndarray:
        """(n_slots, n_segments) C, the tracker's bound of every piece (cut pieces included)."""
        return np.asarray(self._temperature(self.state))


def _observer_functions(env, params, cfg):
    """The jitted functions of a :class:`LineObserver` of ``env``/``params`` with drift settings ``cfg``."""
    estimator, est_params, lp = env.estimator, params.estimator, params.line

    def nominal(tail):  # the recipe's trajectory (the env's target profile) at the segments: a prior mid-bar
        centres = env.line.segment_centres(lp, jnp.asarray(tail)[None])[0]
        return jnp.where(centres > 0, env.target_at(centres, lp, params), est_params.entry_temperature)

    return (jax.jit(lambda p, st, m: drift_detector.update_with_innovation(estimator, p, st, m)),
            jax.jit(estimator.init), jax.jit(nominal), jax.jit(estimator.new_bar),
            jax.jit(lambda st: (*estimator.temperature(est_params, st), estimator.on_line(st),
                                estimator.ring_temperature(est_params, st)[0])),
            jax.jit(lambda thr, d, inn: drift_detector.cycle(cfg, thr, d, inn)),
            jax.jit(lambda thr, d, st: drift_detector.bar_end(cfg, thr, d, jnp.mean(st.gain, 0))),
            jax.jit(lambda thr, d: drift_detector.statistic(cfg, thr, d)))


class LineObserver:
    """The estimator beside the line: one ensemble filter followed across cycles and bars, and the drift
    detector on what it sees.

    ``observe(m)`` updates it with a cycle's measurements and returns the segment temperatures and their
    spread, the segments on the line and each pyrometer's status.  A new bar (``BarNumber`` advances)
    starts from the prior, keeping what the filter learnt about the line; cycles that were missed are
    predicted without readings.  The drift detector (:mod:`jaxforge.estimate.drift`) takes every update's
    innovations and, when a bar has finished, the filter's zone gains; ``drift`` holds its state.
    """

    def __init__(self, model: PolicyModel, seed: int = 0, drift_thresholds=None, drift_config=None):
        env, params = model.env, model.env_params
        self.estimator, self.params = env.estimator, params.estimator
        self._key = jax.random.PRNGKey(seed)
        self.state, self._bar, self._cycle = None, None, None
        n_pyro = model.plant.n_pyrometers
        self.n_zones = model.plant.n_zones
        self.status = np.full(n_pyro, 1, np.int32)
        self.rings = None  # after observe: (n_segments, n_radial) C, the ensemble mean of every ring
        # The drift detector: thresholds from a no-drift run (bench/drift.py), by default the shipped ones;
        # ``drift_config``: its static settings (jaxforge.estimate.drift.DriftConfig, default: the line's).
        self.drift_config = drift_config or drift_detector.DriftConfig.for_line(model.plant)
        self.drift_thresholds = (drift_thresholds if drift_thresholds is not None
                                 else drift_detector.default_thresholds(self.n_zones))
        self.drift = drift_detector.init(self.drift_config)
        # The jitted functions are the model's (kept on it): observers of one model (a restarted controller, a
        # standby one) trace and compile them once.
        jits = model.__dict__.setdefault("_observer_jits", {})
        if self.drift_config not in jits:
            jits[self.drift_config] = _observer_functions(env, params, self.drift_config)
        (self._update, self._init, self._nominal, self._new_bar, self._output, self._drift_cycle, self._drift_bar,
         self._drift_stat) = jits[self.drift_config]
        # Compile now, not in the first cycle.
        st = self._init(self.params, self._key, np.float32(0.0), self._nominal(np.float32(0.0)))
        dummy = measurement(np.zeros(n_pyro), np.zeros(n_pyro, bool), np.zeros(self.n_zones), np.float32(0.2), 0)
        st, inn = self._update(self.params, self._new_bar(self.params, st, np.float32(0.0)), dummy)
        d = self._drift_bar(self.drift_thresholds, self._drift_cycle(self.drift_thresholds, self.drift, inn), st)
        jax.block_until_ready((self._output(st), self._drift_stat(self.drift_thresholds, d)))

    def observe(self, m: dict):
        bar, cycle, tail = int(m["BarNumber"]), int(m["Cycle"]), np.float32(m["TailPosition"])
        mode = MODE_CODES.get(m["Mode"], 0)
        power = np.asarray(m["ZonePower"], np.float32)
        reading = np.asarray(m["PyrometerTemperature"], np.float32)
        present = np.asarray(m["PyrometerBarPresent"], bool)
        if self.state is None:  # the first cycle seen: a bar may be half-way through the line already
            self.state = self._init(self.params, self._key, tail, self._nominal(tail))
        elif bar != self._bar:
            # The finished bar's gains (every zone has seen it) go to the drift test, then the new bar.
            self.drift = self._drift_bar(self.drift_thresholds, self.drift, self.state)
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
                self.state, _ = self._update(self.params, self.state, blind)
            self.state, innovation = self._update(self.params, self.state,
                                                  measurement(reading, present, power, tail, mode))
            self.drift = self._drift_cycle(self.drift_thresholds, self.drift, innovation)
        self._bar, self._cycle = bar, cycle
        mean, std, on_line, rings = jax.device_get(self._output(self.state))
        self.status = np.asarray(self.state.status)
        self.rings = np.asarray(rings)  # (n_segments, n_radial) C, the mean of every ring (core first)
        return np.asarray(mean), np.asarray(std), np.asarray(on_line), self.status

    def rejected_text(self) -> str:
        """The pyrometers not used in the last update for a fault (1-based): "17:stuck 3:invalid"."""
        return " ".join(f"{j + 1}:{STATUS_NAMES[int(c)]}" for j, c in enumerate(self.status) if c > 1)

    def drift_statistic(self) -> np.ndarray:
        """(n_zones,) the detector's statistic per zone (signed; +-1: the alarm level)."""
        return np.asarray(jax.device_get(self._drift_stat(self.drift_thresholds, self.drift)))

    def drift_alarm(self) -> np.ndarray:
        return np.asarray(jax.device_get(self.drift.alarm))

    def drift_zones(self) -> str:
        """The alarmed zones (1-based) and direction: "2:less" (heats less than the twin), "4:more"."""
        alarm, direction = self.drift_alarm(), np.asarray(jax.device_get(self.drift.direction))
        return " ".join(f"{k + 1}:{'less' if direction[k] < 0 else 'more'}" for k in np.flatnonzero(alarm))

    def drift_text(self, zone_names=None) -> str:
        """What ``DriftText`` says: "zone 2 heats less than the twin (statistic 1.30)", or "" (no drift)."""
        alarm, direction = jax.device_get((self.drift.alarm, self.drift.direction))
        return drift_detector.alarm_text(alarm, direction, self.drift_statistic(), zone_names)


class _CycleHandler:
    """Subscription handler: puts every new cycle number on a queue."""

    def __init__(self, queue: asyncio.Queue):
        self.queue = queue

    def datachange_notification(self, node, val, data):
        self.queue.put_nowait(val)

    def status_change_notification(self, status):
        """The server ended the subscription (its lifetime ran out under load, a restart): the session is
        rebuilt, as for a lost connection (a ``None`` on the queue)."""
        self.queue.put_nowait(None)


class EdgeController:
    def __init__(self, normal: PolicyModel, hold: PolicyModel | None = None, endpoint: str = DEFAULT_ENDPOINT,
                 recipe_w=None, log_csv: Path | None = None, stale_periods: float = 3.0,
                 request_timeout: float = 2.0, max_backoff: float = 5.0, shadow: bool = False,
                 soft_sensor: bool = False, drift_thresholds=None, drift_config=None,
                 security: ClientSecurity | None = None, controller_id: str | None = None, record=None):
        self.models = {"normal": normal, "hold": hold}
        # Security (jaxforge.deploy.security.ClientSecurity): None connects without (an insecure demo server).
        self.security = security if security is not None else ClientSecurity(insecure=True)
        # The lease: the PLC takes setpoints from one controller, the one whose id holds ControllerId and
        # whose heartbeat (ControllerHeartbeat, +1 per write) feeds its watchdog.
        self.controller_id = controller_id or f"{socket.gethostname()}:{os.getpid()}"
        self._heartbeat, self._sent_heartbeat = 0, None
        self._status_names = []
        self.lease_refusals = 0
        self.shadow, self.soft_sensor = bool(shadow), bool(soft_sensor)
        # The estimator, unless every policy reads only pyrometers or the soft sensor is asked for; the drift
        # detector runs on it (``drift_thresholds``: jaxforge.estimate.drift.DriftThresholds, None: the
        # shipped ones; ``drift_config``: its DriftConfig, None: the line's).
        needs_segments = any(m is not None and m.observation != "pyrometer" and not m.production
                             for m in (normal, hold))  # a production policy reads the pyrometers or the tracker
        if self.soft_sensor and any(m is not None and m.needs_rings for m in (normal, hold)):
            raise SetupError("soft_sensor: the soft sensor gives one (surface) temperature per segment, and on this "
                             "radial twin the safety filter (or the planner) starts from every ring, which only the "
                             "estimator has: control without --soft-sensor (or with --safety-filter off)")
        self.observer = (LineObserver(normal, drift_thresholds=drift_thresholds, drift_config=drift_config)
                         if needs_segments and not self.soft_sensor else None)
        self.endpoint = endpoint
        self.plant = normal.plant
        self.production = normal.production
        # A production policy's filter (and a "tracked" one's observation) reads the bar tracker (every bar).
        self.tracker = HeaterTracker(normal) if normal.needs_tracker else None
        if hold is not None and (normal.production or hold.production):
            raise ValueError("--hold-run: a continuous-production policy drives production, the stops and the "
                             "restarts itself (one policy, the line's state in its observation)")
        if hold is not None and (hold.plant.controlled_zones, hold.plant.n_pyrometers) != (
                self.plant.controlled_zones, self.plant.n_pyrometers):
            raise ValueError(f"--hold-run was trained for another line ({hold.plant.summary()}) than the normal run "
                             f"({self.plant.summary()})")
        self.setpoint_names = setpoint_names(self.plant.controlled_zones)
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
        self.events = []  # (wall time, text) of faults, recoveries and drift alarms
        self.pieces = {}  # bar -> exit temperatures
        self._unrecordable = set()  # bars of the PLC's history with exit temperatures not all finite
        self._first_bar = None  # the record's first bar (with the PLC's history: older bars are not recorded)
        self.connections = 0
        self.rejected_readings = 0  # pyrometer readings the estimator rejected
        self.filter_interventions = 0  # cycles in which the safety filter reduced a zone
        self.drift_alarms = []  # (cycle, text) of every zone's first drift alarm
        self._drift_seen = np.zeros(self.plant.n_zones, bool)
        self._held_bar = None
        self._last_bar = None
        self._last_cycle = None  # the last cycle controlled, across sessions (a reconnect may see it again)
        self._stop = asyncio.Event()
        # The record: SQLite (``record``, jaxforge.deploy.record: one transaction per cycle, continued after a
        # restart, one process at a time) or the CSV line log (``log_csv``, ControllerLog).
        if record is not None and log_csv is not None:
            raise ValueError("give the controller a record (SQLite) or a CSV log, not both")
        self.record_path = Path(record) if record is not None else None
        self.log = (Record(self.record_path, self.plant, self.log_fields) if record is not None
                    else ControllerLog(self.log_csv, self.plant, self.log_fields) if self.log_csv else None)
        if isinstance(self.log, Record):  # which run is which, for the operator screen (deploy/hmi.py)
            self.log.set_meta("controller", json.dumps({"normal": normal.name, "hold": hold.name if hold else None,
                                                        "id": self.controller_id, "shadow": self.shadow}))
        if self.log is not None and self.log.last_bar >= 0:
            self._last_bar = self.log.last_bar  # a restart: a bar that finished meanwhile is still recorded

    # ---------------------------------------------------------------------------------- helpers
    def _event(self, text: str, cycle=None, fault: bool = True):
        """A fault or recovery (``events``, counted in the summary's ``faults``), or with ``fault=False``
        another event (a drift alarm); both in the events file."""
        if fault:
            self.events.append((time.time(), text))
        log.warning(text)
        if self.log:
            self.log.event(cycle, text)

    def _row(self, m, model, powers, shielded, latency_ms, status, std_max=None, rejected="", line_powers=None,
             filtered=None, heartbeat=None):
        """The cycle's row of the line log; ``powers`` None: nothing was written (or would be, in shadow mode);
        ``heartbeat`` the lease heartbeat sent with this cycle's write (None: nothing sent)."""
        if not self.log:
            return
        extra = {"wall_time": f"{time.time():.3f}", "cycle": m.get("Cycle", ""), "model": model,
                 "estimate_std_max_k": "" if std_max is None else f"{std_max:.2f}", "pyrometers_rejected": rejected,
                 "shielded": "" if shielded is None else int(np.sum(shielded)),
                 "filtered": "" if filtered is None else int(np.sum(filtered)), "latency_ms": f"{latency_ms:.2f}",
                 "status": status, "controller_id": "" if heartbeat is None else self.controller_id,
                 "heartbeat": "" if heartbeat is None else heartbeat}
        for name, p in zip(self.setpoint_names, powers if powers is not None else [None] * len(self.setpoint_names)):
            extra[f"setpoint_{name[len('ZonePowerSetpoint'):]}_w"] = "" if p is None else f"{p:.1f}"
        if self.shadow and line_powers is not None:
            for name, p in zip(self.setpoint_names, line_powers):
                extra[f"line_setpoint_{name[len('ZonePowerSetpoint'):]}_w"] = f"{float(p):.1f}"
        if self.observer is not None:
            stat = self.observer.drift_statistic()
            for k, v in enumerate(stat):
                extra[f"drift_{k + 1}"] = f"{v:.3f}"
            extra["drift_alarm"] = self.observer.drift_zones()
        self.log.row(m, **extra)

    def _check_drift(self, m):
        """A zone that newly drifts: an event naming it (and, once per zone, in ``drift_alarms``)."""
        if self.observer is None:
            return
        alarm = self.observer.drift_alarm()
        new = alarm & ~self._drift_seen
        if new.any():
            self._drift_seen |= alarm
            text = (f"drift: {self.observer.drift_text(list(self.plant.zone_names))}: {DRIFT_ADVICE}")
            self.drift_alarms.append((m.get("Cycle"), text))
            self._event(text, m.get("Cycle"), fault=False)

    def _record_pieces(self, m):
        """When the bar number advances, the finished bar's (the one before the current: ``BarNumber - 1``) exit
        temperatures are in PieceExitTemperature.  Recorded once, and only for a bar that really finished: a bar
        number going back (a restarted PLC) or exit temperatures that are not all finite (a PLC that has
        finished no bar since it started) record nothing but an event."""
        bar = int(m["BarNumber"])
        last, self._last_bar = self._last_bar, bar
        if last is None or bar == last:
            return
        t = np.asarray(m["PieceExitTemperature"], np.float64)
        if bar < last:
            self._event(f"bar number went back from {last} to {bar} (a restarted PLC?): no pieces recorded",
                        m.get("Cycle"))
            return
        if t.size == 0 or not np.all(np.isfinite(t)):
            self._event(f"bar {bar - 1} finished with exit temperatures that are not all finite "
                        f"({int(np.sum(~np.isfinite(t)))} of {t.size}): not recorded", m.get("Cycle"))
            return
        if bar - last > 1:
            self._event(f"bars {last} to {bar - 2} finished unseen: their pieces are not known", m.get("Cycle"))
        finished = bar - 1
        if finished in self.pieces:
            return
        if self.log is None or self.log.pieces(finished, t):
            self.pieces[finished] = t

    def _not_recorded(self, bar: int) -> bool:
        return bar not in self.pieces and bar not in self._unrecordable and (
            self.log is None or bar not in self.log.pieces_logged)

    async def _record_history(self, client, history_nodes, m):
        """Every bar in the PLC's ``RecentBars`` that is not in the record yet, with its pieces from
        ``RecentBarExitTemperature`` (both read in one request: one snapshot of the PLC, checked by their
        source timestamps), in one transaction: the bars that finished while this controller was away (a
        restart, a lost connection) too.  A bar the PLC no longer keeps is named in an event, never faked; bars
        that finished before the record began (before its first row's bar) are not its bars."""
        if self._first_bar is None:
            self._first_bar = min(self.log.bars) if self.log is not None and self.log.bars else int(m["BarNumber"])
        recent = [int(b) for b in m["RecentBars"]]
        missing = [b for b in recent if b >= self._first_bar and self._not_recorded(b)]
        if not missing:
            return
        bars_dv, temps_dv = await client.read_attributes(history_nodes)
        bars = [int(b) for b in bars_dv.Value.Value]
        if bars_dv.SourceTimestamp != temps_dv.SourceTimestamp or len(bars) != len(recent):
            return  # read between the two writes of a publish (through a server that copies them): next cycle
        table = np.asarray(temps_dv.Value.Value, np.float64).reshape(len(bars), -1)
        known = self.pieces.keys() | (self.log.pieces_logged if self.log is not None else set())
        newest = max(known) if known else None
        valid = [b for b in bars if b >= 0]
        if newest is not None and valid and all(b >= 0 for b in bars) and min(valid) > newest + 1:
            self._event(f"bars {newest + 1} to {min(valid) - 1} may have finished while this controller was away and "
                        f"are past the PLC's history of its last {len(bars)} bars: not recorded", m.get("Cycle"))
        for b, t in zip(bars, table):
            if b < self._first_bar or not self._not_recorded(b):
                continue
            if not np.all(np.isfinite(t)):
                self._event(f"bar {b} in the PLC's history with exit temperatures that are not all finite "
                            f"({int(np.sum(~np.isfinite(t)))} of {t.size}): not recorded", m.get("Cycle"))
                self._unrecordable.add(b)  # said once
                continue
            if self.log is None or self.log.pieces(b, t, from_history=True):
                self.pieces[b] = t
        if self.log is not None:
            self.log.commit()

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
        if self.production:
            needed += LINE_STATE
        nodes, missing = {}, []
        for n in needed + CONTROLLER_STATUS + LEASE + HISTORY:
            try:
                nodes[n] = await obj.get_child(f"{idx}:{n}")
            except ua.UaStatusCodeError:
                if n not in CONTROLLER_STATUS + LEASE + HISTORY:  # optional: a line may not offer these
                    missing.append(n)
        if missing:
            hint = (" (the soft sensor: start serve-twin with --soft-sensor, or control without --soft-sensor to "
                    "run on the estimator)" if set(missing) <= set(SOFT_SENSOR) else
                    " (the line's state in continuous production: a production policy needs serve-twin --mode "
                    "production)" if set(missing) <= set(LINE_STATE) else "")
            raise SetupError(f"{self.endpoint} has no node(s) {missing} under {OBJECT}{hint}")
        return nodes

    def _status_values(self, status_nodes: dict, rejected: str, flags) -> dict:
        """The controller's status beside the setpoints, by node name (those the line offers)."""
        values = {"ControllerStatus": f"rejected: {rejected}" if rejected else "ok"}
        if flags is not None:  # without the estimator there are no flags to report
            values["PyrometerFlags"] = [int(f) for f in flags]
        if self.observer is not None:  # the drift detector runs on the estimator
            values["AlarmDrift"] = bool(self.observer.drift_alarm().any())
            values["DriftText"] = self.observer.drift_text(list(self.plant.zone_names))
        return {n: values[n] for n in values if n in status_nodes}

    async def _write_setpoints(self, client, lease_nodes, write_nodes, powers, status=None) -> str:
        """The setpoints, after the lease (ControllerId) and a heartbeat, and the status (``{node: value}``)
        after them, in one request (one round trip: the PLC answers per item); "" if every lease and setpoint
        item was taken, else what was refused (the PLC applies none of a refused lease's setpoints).  A status
        node that refuses its item costs a logged warning, never the setpoints."""
        self._heartbeat += 1
        self._sent_heartbeat = self._heartbeat if lease_nodes else None  # what the row and the event name
        status = status or {}
        values = ([self.controller_id, self._heartbeat] if lease_nodes else []) + [float(p) for p in powers]
        results = await client.write_values(lease_nodes + write_nodes + list(status), values + list(status.values()),
                                            raise_on_partial_error=False)
        results, status_results = results[:len(values)], results[len(values):]
        refused_status = [(n, r.name) for n, r in zip(self._status_names, status_results) if not r.is_good()]
        if refused_status and not getattr(self, "_status_warned", False) and not any(
                not r.is_good() for r in results):
            self._event(f"status nodes refused the write ({', '.join(f'{n}: {c}' for n, c in refused_status)}); "
                        f"setpoints are written as usual")
            self._status_warned = True
        bad = [(n, r.name) for n, r in zip(LEASE[:len(lease_nodes)] + self.setpoint_names, results) if not r.is_good()]
        if not bad:
            if self.lease_refusals:
                self._event(f"lease taken as {self.controller_id!r}: writing again")
                self.lease_refusals = 0
            return ""
        if lease_nodes and not results[0].is_good():
            self.lease_refusals += 1
            if self.lease_refusals == 1:
                self._event(f"the line refused the lease to {self.controller_id!r} ({results[0].name}: another "
                            f"controller holds it): nothing written until it is free")
            return f"lease refused ({results[0].name}): nothing written"
        return "write refused (" + ", ".join(f"{n}: {c}" for n, c in bad) + ")"

    async def _session(self, bars: int | None):
        from asyncua import Client

        client = Client(self.endpoint, timeout=self.request_timeout)
        await self.security.apply(client, on_refused=lambda text: self._event(f"server refused: {text}"))
        await client.connect()
        self.connections += 1
        if self.connections > 1:
            self._event(f"reconnected to {self.endpoint} (connection {self.connections})")
        try:
            nodes = await self._nodes(client)
            read_names = (MEASUREMENTS + (SOFT_SENSOR if self.soft_sensor else ())
                          + (LINE_STATE if self.production else ()))
            if self.shadow:
                read_names += self.setpoint_names  # the line's own setpoints, logged beside ours
            history = [nodes[n] for n in HISTORY] if all(n in nodes for n in HISTORY) else None
            if history is not None:
                read_names += ("RecentBars",)  # 16 numbers a cycle; the temperatures only for a new bar
            status_nodes = {n: nodes[n] for n in CONTROLLER_STATUS if n in nodes}
            period = float(await nodes["ControlPeriod"].read_value()) / float(await nodes["Speedup"].read_value())
            queue: asyncio.Queue = asyncio.Queue()
            sub = await client.create_subscription(max(1.0, 200.0 * period), _CycleHandler(queue))
            await sub.subscribe_data_change(nodes["Cycle"])
            read_nodes = [nodes[n] for n in read_names]
            write_nodes = [nodes[n] for n in self.setpoint_names]
            lease_nodes = [nodes[n] for n in LEASE] if all(n in nodes for n in LEASE) else []
            stale = 0
            while not self._stop.is_set():
                try:
                    cycle = await asyncio.wait_for(queue.get(), timeout=self.stale_periods * period)
                    stale = 0
                except asyncio.TimeoutError:
                    stale += 1
                    if stale > 2:  # still nothing: the subscription may be dead with the connection alive
                        raise ConnectionError(f"no new cycle for {stale} x {self.stale_periods:g} control periods")
                    # No measurements: no line-log row, an event (what was written, or nothing).
                    if self.shadow:
                        self._event(f"stale data: no new cycle for {self.stale_periods:g} control periods "
                                    f"(shadow mode: nothing written)", self._last_cycle)
                        await client.read_values(read_nodes[:1])  # raises if the connection is gone
                        continue
                    refused = await self._write_setpoints(client, lease_nodes, write_nodes, self.recipe_w)
                    sent = ("" if self._sent_heartbeat is None
                            else f" (controller {self.controller_id!r}, heartbeat {self._sent_heartbeat})")
                    self._event(f"stale data: no new cycle for {self.stale_periods:g} control periods; "
                                + (f"recipe powers {refused}" if refused else "wrote the recipe powers "
                                   f"{' '.join(f'{p:.1f}' for p in self.recipe_w)} W") + sent, self._last_cycle)
                    continue
                while not queue.empty() and cycle is not None:  # only the newest cycle matters
                    cycle = queue.get_nowait()
                if cycle is None:
                    raise ConnectionError("the server ended the cycle subscription")
                if cycle == self._last_cycle:
                    continue  # controlled already (before a reconnect)
                t0 = time.perf_counter()
                m = dict(zip(read_names, await client.read_values(read_nodes)))
                if history is None:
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
                    estimate = (mean, on_line, (flags == USED) | (flags == OUTLIER), self.observer.rings)
                    std_max = float(np.max(np.where(on_line, std, 0.0)))
                    rejected = self.observer.rejected_text()
                    self.rejected_readings += int(np.sum(flags > 1))
                    if rejected:
                        log.warning("cycle %s: pyrometer readings rejected: %s", m["Cycle"], rejected)
                    self._check_drift(m)
                if self.tracker is not None:
                    estimate = self.tracker.observe(m)
                powers, shielded, filtered = self.models[which].decide_measured(m, estimate)
                if filtered.any():
                    self.filter_interventions += 1
                powers = self.safe(powers)
                if self.shadow:
                    line_powers = [m[n] for n in self.setpoint_names]
                    status = "shadow"
                else:
                    line_powers = None
                    names = self._status_values(status_nodes, rejected, flags)
                    self._status_names = list(names)
                    try:
                        refused = await self._write_setpoints(client, lease_nodes, write_nodes, powers,
                                                              {status_nodes[n]: v for n, v in names.items()})
                    except Exception as err:  # the measurements are the line's all the same: logged, then the fault
                        # "nothing written" as far as the controller knows; the heartbeat it sent is in the row,
                        # so a write the PLC took before the answer was lost still joins its journal entry.
                        self._row(m, self.models[which].name, None, shielded, 1e3 * (time.perf_counter() - t0),
                                  f"write failed ({type(err).__name__}): nothing written", std_max, rejected,
                                  filtered=filtered, heartbeat=self._sent_heartbeat)
                        self._last_cycle = m["Cycle"]
                        raise
                    status = refused or "ok"
                    if refused:
                        powers = None  # nothing (or not all) written: the row says so
                latency = 1e3 * (time.perf_counter() - t0)
                self.latencies_ms.append(latency)
                self._row(m, self.models[which].name, powers, shielded, latency, status, std_max, rejected,
                          line_powers, filtered, self._sent_heartbeat)
                self._last_cycle = m["Cycle"]
                if history is not None:  # after the row: the cycle's latency does not wait for it
                    await self._record_history(client, history, m)
        finally:
            try:
                await asyncio.wait_for(client.disconnect(), timeout=self.request_timeout)
            except Exception:  # noqa: BLE001 - the connection may already be gone
                pass

    async def run(self, bars: int | None = None, timeout: float | None = None):
        """Control until ``bars`` bars have finished (None: until :meth:`stop`), reconnecting on faults."""
        delay = 0.1
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while not self._stop.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"controller did not finish {bars} bar(s) within {timeout} s")
                try:
                    await self._session(bars)
                    delay = 0.1
                except (asyncio.CancelledError, SetupError):
                    raise
                except Exception as err:  # noqa: BLE001 - any fault of the connection: rebuild it
                    self._event(f"connection to {self.endpoint} lost or refused ({type(err).__name__}: {err}): "
                                f"disconnected, nothing written; new client in {delay:.1f} s", self._last_cycle)
                    await asyncio.sleep(delay)
                    delay = min(2.0 * delay, self.max_backoff)
        finally:
            self.close()  # the record's lock is released when the controller stops (it runs once)
        return self.summary()

    def stop(self):
        self._stop.set()

    def close(self):
        """Close the record (its lock goes with it)."""
        if self.log is not None:
            self.log.close()

    def summary(self) -> dict:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.array([np.nan])
        pieces = np.concatenate(list(self.pieces.values())) if self.pieces else np.array([])
        frac = self.plant.spec.fractions(pieces) if pieces.size else {"desired": float("nan"), "required": float("nan")}
        out = {"cycles": len(self.latencies_ms), "latency_ms_median": float(np.median(lat)),
                "latency_ms_p95": float(np.percentile(lat, 95)), "latency_ms_max": float(np.max(lat)),
                "connections": self.connections, "faults": len(self.events), "bars": len(self.pieces),
                "rejected_readings": self.rejected_readings, "shadow": self.shadow,
                "drift_alarms": [text for _, text in self.drift_alarms],
                "fraction_desired": frac["desired"], "fraction_required": frac["required"],
                "lease_refusals": self.lease_refusals, "filter_interventions": self.filter_interventions,
                "safety_filter": bool(any(m is not None and m.safety_filter for m in self.models.values()))}
        # Strict JSON: no NaN or inf (null: not measured, e.g. no cycle or no finished bar yet).
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in out.items()}
