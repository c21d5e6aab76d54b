"""Drift detection (jaxforge.estimate.drift): the estimator's innovations unchanged, the CUSUM tests, thresholds
from a no-drift record, the plant's drift (serve-twin --drift) and the edge controller's AlarmDrift."""

import asyncio
import csv
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_leaves_close

from jaxforge.estimate import Estimator, EstimatorConfig, Measurement, estimator_params
from jaxforge.estimate import drift as D
from jaxforge.twin import HeatingLine, default_line, line_config, line_params

LINE = default_line()
CFG = line_config(LINE, n_segments=20)
TWIN = HeatingLine(CFG)
LP = line_params(LINE, CFG)
RECIPE = jnp.asarray(LINE.recipe_power, jnp.float32)
DRIFT = D.DriftConfig.for_line(LINE)


def plant_measurements(n_steps, efficiency_scale=1.0, noise=3.0, seed=0):
    """The twin as the plant (zone 2's efficiency above Curie times ``efficiency_scale``) under the recipe,
    its readings with white noise: what the line reports after every period."""
    lp = LP.replace(efficiency_above_curie=LP.efficiency_above_curie.at[1].multiply(efficiency_scale))
    s = TWIN.initial_state(lp, temperature_c=20.0, head_position=0.0)

    def body(s, k):
        s, rec = TWIN.step(lp, s, RECIPE)
        true, present, _ = TWIN.pyrometer_view(lp, s.tail[0], TWIN.temperature(lp, s)[0], s.sheared[0])
        reading = true + noise * jax.random.normal(k, true.shape)
        return s, Measurement(reading, present, rec.zone_power, s.tail[0], s.mode)

    return jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(seed), n_steps))[1]


# ----------------------------------------------------------------------------------------- the estimator
def test_the_estimator_gives_the_same_state_with_the_innovations():
    """update_with_innovation is estimator.update plus the innovations: each jitted on its own, as the edge
    controller runs them, their states are equal period after period (bit for bit at XLA's default
    optimisation level; in the suite, whose compiler flags let XLA fuse the two programs differently, to the
    float32 rounding 70 ensemble updates gather: up to 3e-5 of a leaf's largest value)."""
    est = Estimator(EstimatorConfig(line=CFG, n_members=8))
    params = estimator_params(LP)
    meas = plant_measurements(70)
    at = lambda i: jax.tree.map(lambda x: x[i], meas)  # noqa: E731
    update = jax.jit(est.update)
    with_innovation = jax.jit(lambda p, st, m: D.update_with_innovation(est, p, st, m))
    a = b = jax.jit(est.init)(params, jax.random.PRNGKey(3), meas.tail[0] - LP.line_speed * LP.control_period)
    innovations = []
    for i in range(70):
        before = b
        a = update(params, a, at(i))
        b, inn = with_innovation(params, b, at(i))
        innovations.append(inn)
    assert_leaves_close(a, b, 1e-4)  # NaN (no reading yet) equals NaN
    # The innovations: used only where a bar was read, and small on the line the twin is (3 K noise).
    used = np.stack([np.asarray(inn.used) for inn in innovations])
    assert used.any() and not used[~np.asarray(meas.present)].any()
    e = np.concatenate([np.asarray(inn.value / inn.std)[np.asarray(inn.used)] for inn in innovations])
    assert np.all(np.isfinite(e)) and abs(np.mean(e)) < 0.5 and np.std(e) < 2.0
    # The last period by hand: each member's reading (its segment under the pyrometer, plus its bias) on the
    # state predicted from the period before, their mean minus the reading, their spread with the noise.
    m = at(69)
    predicted = jax.jit(est.predict)(params, before, m)
    seg, _ = est.line.segment_at(LP, predicted.tail, LP.pyrometer_position)
    y = np.asarray(D.temperature(predicted.bar.enthalpy[:, 0, :][:, np.asarray(seg)], LP.cp_scale)) + np.asarray(
        predicted.bias)
    read = np.asarray(m.present)
    assert read.any()
    np.testing.assert_allclose(np.asarray(inn.value)[read], (y.mean(0) - np.asarray(m.pyrometer))[read], atol=2e-3)
    np.testing.assert_allclose(np.asarray(inn.std), np.sqrt(y.var(0, ddof=1) + 3.0**2), rtol=1e-4)


# ------------------------------------------------------------------------------------------- the tests
def zone_stream(shift, n, zones=(1,), seed=0):
    """Innovations of the pyrometers of ``zones`` (0-based) for ``n`` periods: standard normal plus ``shift``."""
    rng = np.random.default_rng(seed)
    member = np.asarray(DRIFT.pyrometer_zone)
    used = np.isin(member, zones)
    for _ in range(n):
        v = rng.normal(size=member.size) + shift
        yield D.Innovation(jnp.asarray(v, jnp.float32), jnp.ones(member.size, jnp.float32), jnp.asarray(used))


def test_innovation_cusum_alarms_on_a_shift_and_not_on_noise():
    thr = D.drift_thresholds(LINE.n_zones, innovation_h=12.0)
    cycle = jax.jit(lambda d, inn: D.cycle(DRIFT, thr, d, inn))
    d = D.init(DRIFT)
    for inn in zone_stream(0.0, 300):
        d = cycle(d, inn)
    assert not np.asarray(d.alarm).any()
    # Readings 1 K below a prediction of 1 K spread, four pyrometers: z = 2 per period, flagged within 10.
    for n, inn in enumerate(zone_stream(1.0, 50, seed=1), start=1):
        d = cycle(d, inn)
        if np.asarray(d.alarm).any():
            break
    assert n <= 10 and np.flatnonzero(np.asarray(d.alarm)).tolist() == [1]
    assert int(d.direction[1]) == D.COLDER and float(D.statistic(DRIFT, thr, d)[1]) <= -1.0
    assert D.alarm_text(d.alarm, d.direction, D.statistic(DRIFT, thr, d)).startswith("zone 2 heats less than the twin")
    # Latched: the line drifted; the alarm stays until a recalibration resets the detector.
    for inn in zone_stream(0.0, 20, seed=2):
        d = cycle(d, inn)
    assert bool(d.alarm[1]) and not np.asarray(D.reset(DRIFT, d).alarm).any()


def test_gain_cusum_alarms_on_a_change_within_bars_and_not_on_scatter():
    rng = np.random.default_rng(0)
    thr = D.drift_thresholds(LINE.n_zones, gain_std=0.02, gain_k=1.25, gain_h=6.0)
    bar_end = jax.jit(lambda d, g: D.bar_end(DRIFT, thr, d, g))
    d = D.init(DRIFT)
    level = 1.0 + 0.05 * rng.normal(size=LINE.n_zones)  # where this run's filter settled: not a drift
    for b in range(200):
        d = bar_end(d, level + 0.02 * rng.normal(size=LINE.n_zones))
        if b < DRIFT.reference_skip + DRIFT.reference_bars:  # not armed before the reference has its bars
            assert float(jnp.max(d.gain_colder + d.gain_hotter)) == 0.0
    assert not np.asarray(d.alarm).any() and int(d.reference_bars) == 200 - DRIFT.reference_skip
    for n in range(1, 10):  # zone 4's gain 8 % up (4 standard deviations)
        d = bar_end(d, level + 0.02 * rng.normal(size=LINE.n_zones) + 0.08 * (np.arange(LINE.n_zones) == 3))
        if np.asarray(d.alarm).any():
            break
    assert n <= 3 and np.flatnonzero(np.asarray(d.alarm)).tolist() == [3] and int(d.direction[3]) == D.HOTTER


def test_signals_choose_what_may_alarm():
    cfg = D.DriftConfig.for_line(LINE, signals="gain")
    thr = D.drift_thresholds(LINE.n_zones, innovation_h=2.0)
    d = D.init(cfg)
    for inn in zone_stream(3.0, 10):
        d = D.cycle(cfg, thr, d, inn)
    assert float(d.innovation_colder[1]) > 2.0 and not np.asarray(d.alarm).any()
    with pytest.raises(ValueError, match="DriftConfig.signals must be one of"):
        D.DriftConfig.for_line(LINE, signals="pyrometer")


def test_thresholds_from_a_no_drift_record():
    rng = np.random.default_rng(1)
    runs, periods, bars, zones = 3, 3000, 60, LINE.n_zones
    z = 0.3 + 1.5 * rng.normal(size=(runs, periods, zones))
    count = (rng.uniform(size=z.shape) < 0.4).astype(float) * 4  # a zone is read in 40 % of the periods
    z = np.where(count > 0, z, 0.0)
    # Bar-end gains: a level per run (where its filter settled) and independent scatter, except zone 5's,
    # which wanders like a random walk (a gain the readings do not pin down).
    gain = 1.0 + 0.03 * rng.normal(size=(runs, 1, zones)) + 0.02 * rng.normal(size=(runs, bars, zones))
    gain[..., 4] = 1.0 + np.cumsum(0.02 * rng.normal(size=(runs, bars)), axis=1)
    cfg = D.DriftConfig(tuple(range(zones)), zones)  # one pyrometer per zone: z is that pyrometer's innovation
    thr, info = D.thresholds_from_record(z, count, gain, cfg, innovation_k=0.5, gain_shift=0.05, margin=1.5)
    read = np.where(count > 0, z, np.nan)  # the periods a zone was read in, only
    np.testing.assert_allclose(np.asarray(thr.innovation_mean), np.nanmean(read, axis=(0, 1)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(thr.innovation_std), np.nanstd(read, axis=(0, 1)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(thr.innovation_std), 1.5, rtol=0.05)
    # The gain test's spread is of the gain about its run's reference: the run levels do not count.
    np.testing.assert_allclose(np.asarray(thr.gain_std)[:4], 0.02, rtol=0.15)
    np.testing.assert_allclose(np.asarray(thr.gain_k), 0.05 / (2 * np.asarray(thr.gain_std)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(thr.innovation_h),
                               np.maximum(10.0, 1.5 * np.asarray(info["innovation_max_cusum"])), rtol=1e-3)
    assert info["gain_tested_zones"] == [1, 2, 3, 4] and float(thr.gain_h[4]) == D.NEVER
    # The record itself never alarms under its own thresholds (the jitted detector, run over it).
    cycle = jax.jit(lambda d, v, u: D.cycle(cfg, thr, d, D.Innovation(v, jnp.ones_like(v), u)))
    bar_end = jax.jit(lambda d, g: D.bar_end(cfg, thr, d, g))
    for r in range(runs):
        d = D.init(cfg)
        for i in range(periods):
            d = cycle(d, jnp.asarray(z[r, i], jnp.float32), jnp.asarray(count[r, i] > 0))
        for b in range(bars):
            d = bar_end(d, gain[r, b])
        assert not np.asarray(d.alarm).any()
    # Round trip through JSON and its validation.
    again = D.thresholds_from_dict(zones, D.thresholds_to_dict(thr))
    np.testing.assert_allclose(np.asarray(again.gain_h), np.asarray(thr.gain_h), rtol=1e-5)
    with pytest.raises(ValueError, match="needs zone_innovation and innovation_count of shape"):
        D.thresholds_from_record(z[0], count[0], gain)
    with pytest.raises(ValueError, match=r"DriftThresholds.gain_std must be one value or 5 values"):
        D.drift_thresholds(zones, gain_std=-1.0)
    with pytest.raises(ValueError, match="unknown DriftThresholds field"):
        D.thresholds_from_dict(zones, {"gain_sd": 0.1})
    assert D.default_thresholds(zones).gain_h.shape == (zones,) and D.default_thresholds(4).gain_h.shape == (4,)


# -------------------------------------------------------------------------------- the plant in the loop
@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import drift as bench_drift

    return bench_drift


def test_in_the_loop_a_step_is_flagged_within_bars_and_a_stationary_line_is_not(bench):
    """The bench's scan (plant env, estimator and detector over consecutive bars) at small sizes: thresholds
    from two no-drift runs of the calibrated twin, then other seeds: no alarm without drift; zone 2's
    efficiency 10 % down from inside bar 9 flagged (zone 2, colder) within 3 bars."""
    env, params = bench.make_env("calibrated", segments=10, members=8)
    n_bars, zone = 14, 1
    sim, cfg = bench.simulator(env, params, n_bars, zone, record_innovations=True)
    placeholder = D.drift_thresholds(LINE.n_zones)

    def runs(seeds, thr, **drift):  # one seed a call: one compile (a batch of 3 compiles 50 % longer)
        outs = [bench.run_case(sim, [s], thr, **{k: v[i:i + 1] if k == "onset" else v for k, v in drift.items()})
                for i, s in enumerate(seeds)]
        return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}

    # A short record (3 x 14 bars) tells a wandering gain from a pinned one less surely than the bench's
    # 5 x 200: a stricter autocorrelation rule and a wider margin.
    thr, info = bench.thresholds_of(runs([0, 1, 2], placeholder), cfg, margin=2.0, max_autocorrelation=0.2)
    assert 2 in info["gain_tested_zones"], info
    quiet = runs([10, 11, 12], thr)
    assert not np.asarray(quiet["alarm"]).any(), bench.false_alarms(quiet, thr, "both", cfg)
    onset = np.array([9.3, 9.5, 9.7]) * float(np.mean(np.diff(quiet["t_end"], axis=1)))  # the gain test is armed
    out = runs([10, 11, 12], thr, fraction=-0.10, onset=onset)
    res = bench.detection(out, thr, onset, zone, "both", cfg)
    assert res["missed"] == 0 and max(res["bars_to_detection"]) <= 3 and res["alarm_before_onset"] == 0, res
    assert np.all(out["direction"][:, -1, zone] == D.COLDER)
    # The scan's jitted detector and the bench's numpy one agree.
    scan_first = np.where(out["alarm"].any(axis=1), np.argmax(out["alarm"], axis=1), -1)
    np.testing.assert_array_equal(scan_first, bench.first_alarm_bar(out, thr, "both", cfg))


# -------------------------------------------------------------------------------- serve-twin --drift
def test_drift_flag_is_validated_naming_the_field(capsys):
    from jaxforge.deploy.cli import main
    from jaxforge.deploy.plc import EfficiencyDrift

    d = EfficiencyDrift.parse("2:-0.10:600:3600", 5)
    assert (d.zone, d.fraction, d.onset_s, d.ramp_s) == (2, -0.10, 600.0, 3600.0)
    np.testing.assert_allclose(np.asarray(d.scale(600 + 1800, 5)), [1, 0.95, 1, 1, 1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(EfficiencyDrift.parse("3:0.2:10:0", 5).scale(9.9, 5)), 1.0)
    np.testing.assert_allclose(np.asarray(EfficiencyDrift.parse("3:0.2:10:0", 5).scale(10, 5))[2], 1.2, rtol=1e-6)
    for text, message in (("6:-0.1:0:0", "ZONE must be a zone of the line, 1..5"),
                          ("0:-0.1:0:0", "ZONE must be a zone of the line, 1..5"),
                          ("x:-0.1:0:0", "ZONE must be a zone number 1..5"),
                          ("2:-0.5:0:0", r"FRACTION must be in \(-0.5, 0.5\)"),
                          ("2:0.7:0:0", r"FRACTION must be in \(-0.5, 0.5\)"),
                          ("2:nan:0:0", r"FRACTION must be in \(-0.5, 0.5\)"),
                          ("2:-0.1:-5:0", "ONSET_S must be a time >= 0"),
                          ("2:-0.1:0:-1", "RAMP_S must be a time >= 0"),
                          ("2:-0.1:0", "must be ZONE:FRACTION:ONSET_S:RAMP_S"),
                          ("2:-0.1:soon:0", "ONSET_S must be a number")):
        with pytest.raises(ValueError, match=message):
            EfficiencyDrift.parse(text, 5)
    assert main(["serve-twin", "--drift", "7:-0.1:600:3600"]) == 2
    assert "--drift ZONE must be a zone of the line, 1..5, got 7" in capsys.readouterr().err


# -------------------------------------------------------------------------------------- over OPC-UA
def test_the_edge_controller_raises_alarm_drift_over_opcua(tiny_run, tmp_path, count_compiles,
                                                           free_endpoint):
    """serve-twin with zone 2's efficiency 25 % down from 880 s of line time on, over 20 s (early in the second
    bar): the PLC drifts its plant's physics without a recompile; the controller's detector flags zone 2 at
    that bar's end, writes AlarmDrift and DriftText, the PLC's AlarmText names the zone and the advice; the
    events file has the drift row and the cycle log the drift columns."""
    pytest.importorskip("asyncua")
    from jaxforge.deploy.edge import EdgeController, PolicyModel, events_path
    from jaxforge.deploy.plc import EfficiencyDrift, TwinPLC
    from jaxforge.experiment import build_env

    run_dir, cfg = tiny_run
    endpoint = free_endpoint()
    env, params = build_env(cfg, "nominal", observation="full", sensors="faulty", pyrometer_faults=dict(noise=3.0), safety_filter="off")
    plc = TwinPLC(env, params, endpoint=endpoint, speedup=200.0, seed=0, drift=EfficiencyDrift(2, -0.25, 880.0, 20.0))
    log = tmp_path / "drift.csv"
    # A short test: the gain test armed after one bar of reference (the shipped settings: 2 skipped + 5) and, as
    # the calibrated thresholds have it, for zone 2 only (the other zones' gains are not pinned down); the
    # innovation test off (within a bar of the step the filter's gain has followed it).
    model = PolicyModel.load(run_dir)
    config = D.DriftConfig.for_line(model.plant, reference_skip=0, reference_bars=1)
    thresholds = D.drift_thresholds(LINE.n_zones, innovation_h=D.NEVER, gain_std=0.02, gain_k=1.25,
                                    gain_h=[D.NEVER, 5.0, D.NEVER, D.NEVER, D.NEVER])
    ctl = EdgeController(model, endpoint=endpoint, log_csv=log, request_timeout=1.0, max_backoff=0.2,
                         drift_thresholds=thresholds, drift_config=config)

    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        control = asyncio.create_task(ctl.run())
        try:
            while not plc.alarm_drift and plc.bar < 4:
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            return plc.values()["AlarmText"]
        finally:
            ctl.stop()
            await asyncio.wait_for(control, 10)
            line.cancel()
            await plc.stop_server()

    plc.values()  # compiles what the PLC publishes (start_server would, the first time)
    with count_compiles() as compiled:
        alarm_text = asyncio.run(asyncio.wait_for(main(), 120))
    assert compiled.compiled == [], compiled.compiled  # the drifting physics are an argument of the step
    base = np.asarray(plc._bar_efficiency)
    np.testing.assert_allclose(np.asarray(plc._state.params.efficiency_above_curie) / base, [1, 0.75, 1, 1, 1],
                               rtol=1e-6)
    assert plc.alarm_drift and plc.bar == 2, (plc.bar, ctl.drift_alarms)
    assert plc.drift_text.startswith("zone 2 heats less than the twin"), plc.drift_text
    assert "drift: zone 2 heats less than the twin" in alarm_text
    assert "recalibrate the twin (python -m jaxforge.calibrate)" in alarm_text
    events = [e["event"] for e in csv.DictReader(open(events_path(log)))]
    assert any(e.startswith("drift: zone 2") for e in events), events
    rows = list(csv.DictReader(open(log)))
    assert rows[-1]["drift_alarm"] == "2:less" and float(rows[-1]["drift_2"]) <= -1.0
    assert rows[0]["drift_alarm"] == ""
