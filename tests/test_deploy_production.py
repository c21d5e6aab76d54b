"""Continuous production deployed: ``serve-twin --mode production`` (bars end to end, stops nobody announces) and
the edge controller on a production policy over OPC-UA on loopback.  Needs the deploy extra (asyncua)."""

import asyncio
import sqlite3
import time

import jax
import numpy as np
import pytest

pytest.importorskip("asyncua")

from conftest import line_with_stops, untrained_run  # noqa: E402

from jaxforge.deploy.edge import EdgeController, HeaterTracker, PolicyModel  # noqa: E402
from jaxforge.deploy.nodes import SetupError  # noqa: E402
from jaxforge.deploy.plc import TwinPLC  # noqa: E402
from jaxforge.experiment import build_env  # noqa: E402

SEGMENTS = 8


@pytest.fixture(scope="module")
def production_run(tmp_path_factory):
    """An untrained production policy on the pyrometers, on a line whose shifts are 10 minutes with a stop every
    200 s on average (30-90 s long): many stops, and more than one shift draws, in a short test."""
    root = tmp_path_factory.mktemp("production")
    line = line_with_stops(root, 600.0, (30.0, 90.0), 200.0)
    return untrained_run(root, "production", env=dict(mode="production", observation="pyrometer"),
                         file=line, segments=SEGMENTS)


@pytest.fixture(scope="module")
def tracked_run(production_run, tmp_path_factory):
    """The same line, an untrained policy on the bar tracker's observation."""
    _, cfg = production_run
    return untrained_run(tmp_path_factory.mktemp("tracked"), "tracked",
                         env=dict(mode="production", observation="tracked"), file=cfg.line.file, segments=SEGMENTS)


def _plc(cfg, endpoint="opc.tcp://127.0.0.1:4840/unused/", speedup=200.0, **kw):
    env, params = build_env(cfg, "nominal", safety_filter="off")
    return TwinPLC(env, params, endpoint=endpoint, speedup=speedup, seed=0, **kw)


def test_the_production_plc_runs_on_past_a_shift_and_the_edge_sees_what_the_env_would(production_run):
    """Over several shifts of line time the stops never run out (more than one shift draws), every bar that left is in
    the history once with all its pieces, and the observation the edge builds from the published values is the
    env's own on the PLC's state through the first shift (stops and restarts included)."""
    run_dir, cfg = production_run
    plc = _plc(cfg)
    model = PolicyModel.load(run_dir)
    assert model.production and model.safety_filter  # the filter on the bar tracker
    tracker = HeaterTracker(model)
    env, params = model.env, model.env_params
    zone3 = float(params.line.coil_start[2 * env.config.line.coils_per_zone])
    lp = params.line
    observe = jax.jit(lambda st: env.observation(st, params))
    from_values = jax.jit(lambda t, p, *ls: env.observation_from_measurements(params, lp, t, p, 0.0, *ls))
    shift = int(round(env.config.plant.shift_duration / float(lp.control_period)))
    compared, in_stop, after_restart, stops, last_mode = 0, 0, 0, 0, "normal"
    n_stops = env.unwrapped.n_stops  # what one shift draws (3x its expected stops): the PLC's line goes past it
    for cycle in range(10 * shift):
        if stops > n_stops:
            break
        plc.step()
        m = plc.values()
        stops += last_mode == "normal" and m["Mode"] != "normal"
        last_mode = m["Mode"]
        # The edge's tracker from the published values: every bar where the PLC has it, and no piece within reach
        # of the controlled zones hotter than the tracker says.
        st = tracker.observe(m)
        ls, serial = plc._state.line, np.asarray(plc._state.production.bar_number)
        mine_serial, mine_tail = np.asarray(st.serial), np.asarray(st.line.tail)
        bound, truth = tracker.temperature(), np.asarray(env.line.temperature(plc._state.params, ls))
        centres = np.asarray(env.line.segment_centres(plc._state.params, ls.tail))
        for j, b in enumerate(serial):
            if np.all(ls.sheared[j]):
                continue  # gone: its slot takes the next bar in the next period
            i = np.flatnonzero(mine_serial == b)
            assert i.size == 1, (cycle, b, mine_serial)
            assert abs(mine_tail[i[0]] - float(ls.tail[j])) < 1e-3
            reach = ~np.asarray(ls.sheared[j]) & (centres[j] >= zone3 - 1.0)
            assert np.all(truth[j][reach] <= bound[i[0]][reach] + 0.05), (cycle, b)
        power, _, _ = model.decide_measured(m, st)
        assert np.all(np.isfinite(power)) and np.all(power <= model.p_max)
        if plc.cycle < shift:  # the env's episode is one shift (its time feature saturates after it)
            mine = from_values(np.asarray(m["PyrometerTemperature"], np.float32),
                               np.asarray(m["PyrometerBarPresent"]), *model.line_state(m))
            # to 2 mK (1e-4 of 20 K): the readings went through another compiled program (float32 at ~1000 C)
            np.testing.assert_allclose(np.asarray(mine), np.asarray(observe(plc._state)), atol=1e-4,
                                       err_msg=f"cycle {plc.cycle}")
            compared += 1
            in_stop += m["Mode"] != "normal"
            after_restart += m["Mode"] == "normal" and 0 < m["RunTime"] < 600
    assert compared == shift - 1 and in_stop > 10 and after_restart > 10
    assert stops > n_stops, (stops, n_stops)
    bars = [b for b, _ in plc.history]
    assert bars == list(range(bars[0], bars[0] + len(bars))) and len(plc.finished) >= 3
    assert all(np.all(np.isfinite(t)) and t.shape == (SEGMENTS,) for t in plc.finished)
    assert plc.bar == bars[-1] + 1  # the front bar is the next to be cut


def test_the_edge_tracks_the_bars_as_the_env_does(tracked_run):
    """The edge's bar tracker, from the values the PLC publishes, is the env's own (the one a "tracked" policy was
    trained and evaluated on) through a shift with stops and restarts, and so is the policy's observation."""
    run_dir, cfg = tracked_run
    # A run trained behind the filter on the tracker deploys on a line that runs none (the filter is the edge's).
    assert _plc(cfg.replace(env={"safety_state": "tracked"}).validate()).env.config.safety_state == "twin"
    plc = _plc(cfg)
    model = PolicyModel.load(run_dir)
    assert model.needs_tracker and model.observation == "tracked"
    env, params = model.env, model.env_params
    tracker = HeaterTracker(model)
    observe = jax.jit(lambda st: env.observation(st, params))
    from_tracker = jax.jit(lambda tr, *ls: env.observation_from_tracker(params, tr, *ls))
    shift = int(round(env.config.plant.shift_duration / float(params.line.control_period)))
    stopped = 0
    first = tracker.observe(plc.values())  # the line as the shift starts
    # The env's shift starts with the edge already running (every piece bounded from the shift's own start); an
    # edge started now holds the heater's pieces at no bound until a reading sets them.  From the same start the
    # updates must be the same.
    shift_start = plc._state.extras["tracker"]
    in_heater = ~np.asarray(first.line.sheared) & (np.asarray(
        env.unwrapped.line.segment_centres(params.line, first.line.tail)) >= 0.0)
    assert np.all(np.asarray(shift_start.bounded)[in_heater]) and not np.all(np.asarray(first.bounded)[in_heater])
    plc._state = plc._state.replace(extras=dict(plc._state.extras, tracker=first))
    for _ in range(shift - 1):
        plc.step()
        m = plc.values()
        mine, theirs = tracker.observe(m), plc._state.extras["tracker"]
        assert np.array_equal(np.asarray(mine.serial), np.asarray(theirs.serial))
        np.testing.assert_allclose(np.asarray(mine.line.tail), np.asarray(theirs.line.tail), atol=1e-5)
        assert np.array_equal(np.asarray(mine.line.sheared), np.asarray(theirs.line.sheared))
        np.testing.assert_allclose(np.asarray(mine.line.enthalpy), np.asarray(theirs.line.enthalpy), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(from_tracker(mine, *model.line_state(m))),
                                   np.asarray(observe(plc._state)), atol=1e-4)
        stopped += m["Mode"] != "normal"
    assert stopped > 10 and tracker.restarts == 0


def test_the_production_plc_and_the_edge_refuse_what_they_cannot_do(production_run, tiny_run):
    run_dir, cfg = production_run
    # The production policy's filter starts from the bar tracker: without its state it is refused, not skipped.
    model = PolicyModel.load(run_dir)
    m = _plc(cfg).values()
    with pytest.raises(SetupError, match="bar tracker"):
        model.decide_measured(m)
    with pytest.raises(ValueError, match="soft_sensor"):
        _plc(cfg, soft_sensor=True)
    with pytest.raises(ValueError, match="retain"):
        _plc(cfg, retain="/tmp/never.sqlite")
    with pytest.raises(ValueError, match="stops: only continuous production"):
        _plc(tiny_run[1], stops=False)


def test_the_edge_controls_a_production_line_with_stops_and_records_every_bar(production_run, tmp_path,
                                                                                free_endpoint, count_compiles):
    """The edge controller with the production policy on ``serve-twin --mode production``: the line stops and
    restarts under it, and the record has every bar that left the line while it ran, each piece as the PLC cut
    it."""
    run_dir, cfg = production_run
    endpoint = free_endpoint()
    plc = _plc(cfg, endpoint, speedup=200.0)
    model = PolicyModel.load(run_dir)
    record = tmp_path / "record.sqlite"
    ctl = EdgeController(model, endpoint=endpoint, record=record, request_timeout=1.0, max_backoff=0.2)
    assert ctl.observer is None and ctl.tracker is not None  # the pyrometers and the bar tracker

    async def main():
        await plc.start_server()
        loop = asyncio.create_task(plc.run())
        try:
            return await asyncio.wait_for(ctl.run(bars=6), 120)
        finally:
            loop.cancel()
            await plc.stop_server()

    with count_compiles() as seen:
        summary = asyncio.run(main())
    # Nothing compiles once both run: a compile blocks the event loop the PLC and the edge share for longer than
    # the 3 periods (75 ms) the edge waits for a cycle (a JAX index in the PLC's bar accounting did, once per run).
    assert seen.compiled == [], seen.compiled
    assert summary["bars"] >= 6 and summary["faults"] == 0, summary
    assert plc.setpoint_writes > 50
    db = sqlite3.connect(record)
    modes = {m for (m,) in db.execute("SELECT DISTINCT mode FROM cycles")}
    assert modes == {"normal", "warm hold"}, modes
    first = min(b for (b,) in db.execute("SELECT bar FROM cycles"))
    recorded = {}
    for bar, piece, t in db.execute("SELECT bar, piece, exit_temperature_c FROM pieces"):
        recorded.setdefault(bar, {})[piece] = t
    plc_bars = {b: t for b, t in plc.history if b >= first}
    assert set(recorded) <= set(plc_bars) and len(recorded) >= 6
    newest = max(recorded)
    assert set(recorded) == {b for b in plc_bars if b <= newest}  # every bar that left, none skipped
    for bar, pieces in recorded.items():
        np.testing.assert_allclose([pieces[k] for k in range(SEGMENTS)], plc_bars[bar][::-1], atol=0.05)


def test_a_production_policy_needs_the_production_line(production_run, free_endpoint):
    run_dir, cfg = production_run
    endpoint = free_endpoint()
    env, params = build_env(cfg.replace(env={"mode": "normal", "observation": "full"}).validate(), "nominal",
                            safety_filter="off")
    plc = TwinPLC(env, params, endpoint=endpoint, speedup=200.0)
    ctl = EdgeController(PolicyModel.load(run_dir, safety_filter=False), endpoint=endpoint, request_timeout=1.0)

    async def main():
        await plc.start_server()
        loop = asyncio.create_task(plc.run())
        try:
            await asyncio.wait_for(ctl.run(bars=1), 60)
        finally:
            loop.cancel()
            await plc.stop_server()

    with pytest.raises(SetupError, match="serve-twin --mode production"):
        asyncio.run(main())


def test_the_edge_runs_the_shift_planner_on_the_bar_tracker(production_run):
    """``control --controller mpc`` on a production run: the shift planner from the edge's bar tracker (every bar in
    the heater, from what the line publishes), the shield and the filter after it.  Driving the twin PLC through
    stops it keeps the pieces closer to 1070 C than the recipe on the same line draws (the PLC's recipe alone, no
    filter: some of its pieces leave above 1090 C after a stop), every one in 1010-1090 C."""
    from jaxforge.control import MpcConfig

    run_dir, cfg = production_run
    model = PolicyModel.mpc(run_dir, MpcConfig(horizon=8, iterations=3))
    assert model.production and model.needs_tracker and model.safety_filter
    p_max = model.p_max
    errors = {}
    for name in ("recipe", "mpc"):
        plc = _plc(cfg)
        tracker = HeaterTracker(model)
        stopped, powers = 0, []
        for _ in range(200):
            plc.step()
            m = plc.values()
            if name == "mpc":
                power, _, _ = model.decide_measured(m, tracker.observe(m))
                assert np.all((power >= 0) & (power <= p_max + 1e-6))
                plc.setpoints = np.asarray(power, np.float64)
                plc._last_write = time.monotonic()  # the edge's heartbeat (no OPC-UA here): no watchdog recipe
                powers.append(power)
            stopped += m["Mode"] != "normal"
        exits = np.concatenate([np.asarray(t) for _, t in plc.history])
        errors[name] = np.mean(np.abs(exits - 1070.0))
        assert len(exits) >= 4 * SEGMENTS
    assert np.all((exits >= 1010.0) & (exits <= 1090.0)), exits
    assert stopped > 10 and tracker.restarts == 0
    assert np.ptp(np.asarray(powers), axis=0).max() > 1e4  # the plan follows the line, not a constant
    assert errors["mpc"] < 0.7 * errors["recipe"], errors
