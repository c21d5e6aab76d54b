"""The radial (surface and core) model: n_radial = 1 is the lumped twin bit for bit, the ring solver against
Carslaw and Jaeger, energy, convergence in the ring count, the material functions and the line-file keys."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from jaxforge.physics.radial import (
    electrical_resistivity,
    induce_and_conduct,
    relative_permeability,
    ring_geometry,
    ring_power_fractions,
    skin_depth,
    thermal_conductivity_en1993,
)
from jaxforge.twin import MW, HeatingLine, LineConfig, line_config, line_params, load_line
from jaxforge.twin.description import LineFileError, default_line, line_to_toml

DATA = Path(__file__).parent / "data"
RECIPE = np.array([2.0, 4.2, 0.2, 0.2, 0.2]) * MW


# ----------------------------------------------------------------------- n_radial = 1 is today's twin
@pytest.mark.default_optimisation
def test_one_ring_reproduces_the_lumped_twin_of_ae08b8c_bit_for_bit():
    """The reference was written by tests/data/make_twin_reference_ae08b8c.py at the commit before the radial
    model; the same cases now, with the default n_radial = 1."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_ref", DATA / "make_twin_reference_ae08b8c.py")
    make_ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_ref)
    ref = np.load(DATA / "twin_reference_ae08b8c.npz")
    names = []
    for name, line, p, _, t0 in make_ref.cases():
        assert line.config.n_radial == 1
        names.append(name)
        final, history = jax.jit(line.simulate)(p, line.initial_state(p, temperature_c=t0),
                                                jnp.asarray(ref[f"{name}/schedule"]))
        np.testing.assert_array_equal(np.asarray(history.temperature), ref[f"{name}/temperature"])
        for field in ("enthalpy", "exit_temperature", "max_temperature", "peak_temperature", "peak_position"):
            np.testing.assert_array_equal(np.asarray(getattr(final, field)), ref[f"{name}/{field}"], err_msg=field)
        # The energy account is a sum over the line, and XLA's CPU code for a sum follows the machine's vector
        # instructions (on an AVX2-only EPYC the electrical energy came out 2e-7 off the reference, one ulp); the
        # state above is elementwise and bit for bit there too.
        for field in ("electrical", "absorbed", "convection", "radiation"):
            np.testing.assert_allclose(np.asarray(getattr(final.energy, field)), ref[f"{name}/energy_{field}"],
                                       rtol=1e-6, err_msg=field)
        # In 1-D the core and the mean are the segment temperature.
        np.testing.assert_array_equal(np.asarray(final.exit_core), np.asarray(final.exit_temperature))
        np.testing.assert_array_equal(np.asarray(final.exit_mean), np.asarray(final.exit_temperature))
    assert names == ["default_hold_two_bars", "default_logistic_curie", "four_zones"]


# --------------------------------------------------------------------- Carslaw and Jaeger, long cylinder
def cylinder_constant_flux(r, t, radius, flux, conductivity, diffusivity, terms=200):
    """Temperature rise (K) of a long solid cylinder, initially uniform, heated by a constant surface flux
    (W/m^2) with constant properties: Carslaw and Jaeger, Conduction of Heat in Solids (2nd ed., 1959), 7.8:
    ``q R / k (2 kappa t / R^2 + r^2 / (2 R^2) - 1/4 - 2 sum exp(-kappa a_n^2 t / R^2) J0(a_n r / R) /
    (a_n^2 J0(a_n)))`` over the positive roots ``a_n`` of ``J1``."""
    a = special.jn_zeros(1, terms)
    series = np.sum(np.exp(-diffusivity * a**2 * t / radius**2) * special.j0(np.multiply.outer(r / radius, a))
                    / (a**2 * special.j0(a)), axis=-1)
    return flux * radius / conductivity * (2 * diffusivity * t / radius**2 + r**2 / (2 * radius**2) - 0.25
                                           - 2 * series)


def test_analytical_series_starts_uniform_and_keeps_the_energy():
    r = np.linspace(0.0, 0.065, 14)
    rise0 = cylinder_constant_flux(r, 1e-3, 0.065, 1e5, 30.0, 6.4e-6, terms=2000)
    assert np.max(np.abs(rise0[:-1])) < 1e-6  # the series reproduces the uniform start inside
    # and at the surface the semi-infinite solid's early rise 2 q sqrt(kappa t / pi) / k (0.30 K).
    assert rise0[-1] == pytest.approx(2e5 * np.sqrt(6.4e-6 * 1e-3 / np.pi) / 30.0, rel=0.02)
    rr = np.linspace(0.0, 0.065, 4001)
    mean = np.trapezoid(cylinder_constant_flux(rr, 300.0, 0.065, 1e5, 30.0, 6.4e-6) * 2 * rr, rr) / 0.065**2
    assert mean == pytest.approx(2 * 1e5 * 6.4e-6 * 300.0 / (30.0 * 0.065), rel=1e-4)  # 2 q t / (rho c R)


@pytest.mark.parametrize("dt", [2.5])
def test_rings_agree_with_carslaw_and_jaeger_within_1K_at_16_rings_after_600s(dt):
    """The ring solver of the twin (``ring_geometry``, ``induce_and_conduct``) with constant properties, a 130 mm
    bar and 100 kW/m^2 on its surface (a negative loss from the surface ring, no induced power), stepped at the
    twin's sub-step (2.5 s): core and surface at 600 s."""
    n, radius, length, flux = 16, 0.065, 0.1, 1e5
    k, rho, c = 30.0, 7850.0, 600.0
    with jax.enable_x64(True):
        area_fraction, geometry = ring_geometry(n, jnp.asarray(radius), jnp.asarray(length))
        mass = rho * np.pi * radius**2 * length * np.asarray(area_fraction)
        capacity = jnp.asarray(mass * c)
        conductance = k * geometry
        surface_power = flux * 2 * np.pi * radius * length
        share, none, curie = jnp.full(n, 1.0 / n), jnp.asarray(0.0), jnp.asarray(770.0)
        temp = jnp.zeros(n)
        step = jax.jit(lambda t: t + induce_and_conduct(t, capacity, share, none, none, -surface_power, conductance,
                                                        curie, dt)[0] / (mass * c))
        for _ in range(int(round(600.0 / dt))):
            temp = step(temp)
        temp = np.asarray(temp)
    exact = cylinder_constant_flux(np.array([0.0, radius]), 600.0, radius, flux, k, k / (rho * c))
    assert abs(temp[0] - exact[0]) < 1.0 and abs(temp[-1] - exact[1]) < 1.0, (temp[[0, -1]], exact)
    assert exact[1] - exact[0] > 50.0  # a real gradient, not a uniform bar
    # Energy: the rings hold exactly what the surface received.
    assert float(np.sum(mass * c * temp)) == pytest.approx(flux * 2 * np.pi * radius * length * 600.0, rel=1e-12)


# ------------------------------------------------------------------------------ the twin with rings
def radial_run(n_radial, n_segments=4, n_substeps=2, x64=False, **overrides):
    line = HeatingLine(LineConfig(n_segments=n_segments, n_substeps=n_substeps, n_radial=n_radial))
    p = line.default_params(**overrides)
    final, history = jax.jit(line.simulate)(p, line.initial_state(p),
                                            jnp.broadcast_to(jnp.asarray(RECIPE, p.bar_length.dtype),
                                                             (line.steps_to_clear(p), 5)))
    return line, p, final, history


def test_energy_balance_closes_in_float64_with_rings():
    with jax.enable_x64(True):
        line = HeatingLine(LineConfig(n_bars=2, n_segments=6, n_radial=6))
        p = line.default_params(hold_start=300.0, curie_width=0.0)
        n = line.steps_to_clear(p) + int(p.hold_duration / p.control_period) + 4
        rng = np.random.default_rng(0)
        sched = np.tile(RECIPE, (n, 1)) * rng.uniform(0.3, 1.0, (n, 5))
        final, _ = jax.jit(line.simulate)(p, line.initial_state(p, temperature_c=35.0), jnp.asarray(sched))
        assert bool(final.hold_done) and bool(jnp.all(final.sheared))
        assert abs(float(line.energy_balance_residual(p, final))) < 1e-4
        e = final.energy
        assert 0.25 * float(e.electrical) < float(e.absorbed) < 0.9 * float(e.electrical)
        assert float(e.convection + e.radiation) > 0.01 * float(e.absorbed)


def test_exit_temperatures_converge_when_the_rings_double():
    _, _, a, _ = radial_run(16)
    _, _, b, _ = radial_run(32)
    for field in ("exit_temperature", "exit_core", "exit_mean"):
        ta, tb = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        assert np.all(np.isfinite(ta)) and np.max(np.abs(ta - tb)) < 1.0, field
    # The bar is not through-heated: its surface runs ahead of its core at the shear.
    assert float(np.min(a.exit_temperature - a.exit_core)) > 5.0


def test_surface_core_and_mean_records_and_the_hottest_ring():
    line, p, final, history = radial_run(8, n_segments=3)
    rings = np.asarray(line.ring_temperature(p, final))
    assert rings.shape == (1, 3, 8)
    # Records: the core lags, the mean lies near the surface (most of the mass is in the outer rings; the surface
    # cools in the last open gap, so it can end a little below the mean).
    s, c, m = (np.asarray(getattr(final, f)) for f in ("exit_temperature", "exit_core", "exit_mean"))
    assert np.all(c < m) and np.all(np.abs(m - s) < 0.2 * (s - c))
    assert history.temperature.shape == (line.steps_to_clear(p), 1, 3)
    # The peak is the hottest ring seen: at least the hottest surface recorded (records are at step ends).
    assert float(final.peak_temperature) >= float(np.max(history.temperature)) - 1e-3
    assert np.all(np.asarray(final.max_temperature) >= s - 1e-3)


def test_power_goes_to_the_skin_below_the_curie_point_and_deeper_above_it():
    radius = jnp.asarray(0.065)
    cold = skin_depth(electrical_resistivity(20.0), relative_permeability(20.0, 100.0, 770.0), 1000.0)
    hot = skin_depth(electrical_resistivity(1000.0), relative_permeability(1000.0, 100.0, 770.0), 1000.0)
    assert 0.5e-3 < float(cold) < 1.0e-3 and 15e-3 < float(hot) < 20e-3  # mm against cm (docs/physics.md)
    for depth in (cold, hot, jnp.asarray(0.2)):
        share = np.asarray(ring_power_fractions(depth, radius, 8))
        assert share.sum() == pytest.approx(1.0, abs=1e-6) and np.all(share >= 0)
        # Against a numerical integral of the plane-wave profile over the rings.
        faces = np.concatenate([[0.0], (np.arange(7) + 0.5) / 7, [1.0]]) * 0.065
        rr = np.linspace(0.0, 0.065, 200001)
        dens = np.exp(-2 * (0.065 - rr) / float(depth)) * rr
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(rr))])
        ref = np.diff(np.interp(faces, rr, cum))
        np.testing.assert_allclose(share, ref / ref.sum(), atol=2e-5)
    assert float(ring_power_fractions(cold, radius, 8)[-1]) > 0.999


def test_material_functions():
    np.testing.assert_allclose(np.asarray(thermal_conductivity_en1993(jnp.array([20.0, 500.0, 799.0, 900.0]))),
                               [54 - 0.666, 54 - 16.65, 54 - 3.33e-2 * 799, 27.3], rtol=1e-6)
    mu = np.asarray(relative_permeability(jnp.array([20.0, 500.0, 760.0, 770.0, 900.0]), 100.0, 770.0))
    assert mu[0] == pytest.approx(100.0, rel=3e-3) and mu[0] > mu[1] > mu[2] > 1.0 and mu[3] == mu[4] == 1.0
    rho = np.asarray(electrical_resistivity(jnp.array([20.0, 800.0, 1200.0])))
    np.testing.assert_allclose(rho, [0.169e-6, 1.094e-6, 1.219e-6], rtol=1e-6)
    # 503 sqrt(rho / (mu_r f)).
    assert float(skin_depth(1.2e-6, 1.0, 1000.0)) == pytest.approx(503.3 * np.sqrt(1.2e-9), rel=1e-4)


# ------------------------------------------------------------------------------------- the line file
def test_line_file_radial_keys_defaults_round_trip_and_errors(tmp_path):
    line = default_line()
    assert line.radial_rings == 1 and all(z.frequency == 1000.0 for z in line.zones)
    assert line.relative_permeability == 100.0 and line.spec.core_to_surface == 100.0
    text = line_to_toml(line)
    text = text.replace("radial_rings = 1", "radial_rings = 6").replace("core_to_surface_c = 100.0",
                                                                       "core_to_surface_c = 60.0")
    text = text.replace("frequency_hz = 1000.0", "frequency_hz = 500.0", 1)
    path = tmp_path / "radial.toml"
    path.write_text(text)
    radial = load_line(path)
    assert radial.radial_rings == 6 and radial.spec.core_to_surface == 60.0 and radial.zones[0].frequency == 500.0
    assert load_line_text(line_to_toml(radial), tmp_path) == dataclasses.replace(radial, source=str(tmp_path / "x.toml"))
    config = line_config(radial, n_segments=4)
    assert config.n_radial == 6
    p = line_params(radial, config)
    assert np.asarray(p.frequency).tolist() == [500.0, 1000.0, 1000.0, 1000.0, 1000.0]
    for old, new, words in [("radial_rings = 6", "radial_rings = 0", "heat_transfer.radial_rings"),
                            ("core_to_surface_c = 60.0", "core_to_surface_c = -5.0", "limits.core_to_surface_c"),
                            ("frequency_hz = 500.0", "frequency_hz = 0.0", "zones[0].frequency_hz"),
                            ("relative_permeability = 100.0", "relative_permeability = 0.5",
                             "heat_transfer.relative_permeability"),
                            ("axial_conductivity_w_per_m_k = 0.0", "axial_conductivity_w_per_m_k = 30.0",
                             "heat_transfer.radial_rings")]:
        assert old in text or old in line_to_toml(radial)
        path.write_text(line_to_toml(radial).replace(old, new))
        with pytest.raises(LineFileError, match=words.replace("[", r"\[").replace("]", r"\]")):
            load_line(path)
    with pytest.raises(ValueError, match="LineConfig.n_radial"):
        LineConfig(n_radial=65)
    with pytest.raises(ValueError, match="LineConfig.axial_conduction"):
        LineConfig(n_radial=4, axial_conduction=True)


def load_line_text(text, tmp_path):
    path = tmp_path / "x.toml"
    path.write_text(text)
    return load_line(path)


# ------------------------------------------------------------------------- env and evaluation judge both
def test_metrics_and_cost_judge_the_windows_on_through_heated_pieces():
    from jaxforge.evaluate.rollout import cost, metrics

    exit_t = np.array([[1070.0, 1065.0, 1085.0, np.nan]])
    core = np.array([[1050.0, 900.0, 1080.0, np.nan]])  # the second piece is 165 K colder inside: not heated through
    rec = dict(exit_temperature=exit_t, exit_core=core, peak_temperature=np.array([1080.0]),
               kwh_per_tonne=np.array([450.0]), episode_return=np.array([1.0]), truncated=np.array([False]),
               shield_steps=np.array([0]))
    m = metrics(rec)
    assert m["fraction_through_heated"] == pytest.approx(2 / 3) and m["max_core_to_surface"] == pytest.approx(165.0)
    assert m["fraction_desired"] == pytest.approx(1 / 3) and m["fraction_required"] == pytest.approx(2 / 3)
    one_d = metrics({k: v for k, v in rec.items() if k != "exit_core"})
    assert one_d["fraction_desired"] == pytest.approx(2 / 3) and "fraction_through_heated" not in one_d
    assert float(cost({k: jnp.asarray(v) for k, v in rec.items()})) > float(
        cost({k: jnp.asarray(v) for k, v in rec.items() if k != "exit_core"}))


def test_env_on_a_radial_line_observes_the_surface_and_reports_the_core(tmp_path):
    from jaxforge.evaluate import controllers as ctl
    from jaxforge.evaluate.rollout import episode_keys, metrics, run_episodes
    from jaxforge.experiment import Experiment, build_env

    path = tmp_path / "radial.toml"
    path.write_text(line_to_toml(default_line()).replace("radial_rings = 1", "radial_rings = 4")
                    .replace("core_to_surface_c = 100.0", "core_to_surface_c = 20.0"))
    env, params = build_env(Experiment().replace(line=dict(file=str(path), segments=4)))
    assert env.config.line.n_radial == 4 and env.config.model.n_radial == 4
    rec = run_episodes(env, params, ctl.recipe(env, params, 0.2 * MW), episode_keys(jax.random.PRNGKey(0), 2))
    assert rec["finished"].all() and rec["exit_core"].shape == rec["exit_temperature"].shape == (2, 4)
    gap = rec["exit_temperature"] - rec["exit_core"]
    assert np.all(gap > 5.0)  # the core lags the surface
    m = metrics(rec, env.spec)
    assert m["fraction_through_heated"] == pytest.approx(float(np.mean(np.abs(gap) <= 20.0)))
    assert m["max_core_to_surface"] == pytest.approx(float(np.max(np.abs(gap))), rel=1e-6)


def test_modules_without_a_radial_model_refuse_one_naming_the_field(tmp_path):
    from jaxforge.calibrate.fit import Calibrator, FitParameter, parse_fit
    from jaxforge.env import EnvConfig
    from jaxforge.estimate.enkf import Estimator, EstimatorConfig

    path = tmp_path / "radial.toml"
    path.write_text(line_to_toml(default_line()).replace("radial_rings = 1", "radial_rings = 4"))
    radial = load_line(path)
    # The calibration fits a radial twin (the test below), but not the conduction along the bar it lacks.
    Calibrator(radial, parse_fit("efficiency_below_curie", radial), n_segments=4)
    for build in (lambda: parse_fit("efficiency_above_curie[3],axial_conductivity", radial),
                  lambda: Calibrator(radial, (FitParameter("axial_conductivity", None, 0.0, 60.0),), n_segments=4)):
        with pytest.raises(ValueError, match=r"axial_conductivity: .*heat_transfer.radial_rings = 4"):
            build()
    # The estimator has rings now (the tests below): it and the env's estimated observation accept them.
    assert Estimator(EstimatorConfig(line=LineConfig(n_segments=4, n_radial=4))).n_rings == 4
    EnvConfig(line=line_config(radial, n_segments=4), plant=radial, observation="estimated")


def _radial_line(tmp_path, rings: int, core_to_surface: float | None = None):
    """jaxforge/data/lines/radial.toml with ``rings`` rings (its calibration is at 16), and another
    through-heating criterion (K) if given."""
    text = (Path(__file__).parents[1] / "jaxforge" / "data" / "lines" / "radial.toml").read_text()
    text = text.replace("radial_rings = 16", f"radial_rings = {rings}")
    if core_to_surface is not None:
        text = text.replace("core_to_surface_c = 100.0", f"core_to_surface_c = {core_to_surface}")
    path = tmp_path / f"radial-{rings}-{core_to_surface}.toml"
    path.write_text(text)
    return load_line(path)


def test_calibration_on_rings_recovers_the_plant_and_predicts_its_exits(tmp_path):
    """Logs of a radial plant (4 rings, 8 segments; zone 2's and zone 3's efficiency above the Curie point and the
    open-air emissivity off the base line; 3 K pyrometer noise, 1 % dropouts; no warm holds: this synthetic plant
    holds at production power, past the log's 1500 C at 8 segments): the fit on 4 bars from the base line finds
    the truth within 3 of its standard deviations and 2 %, and the fitted twin predicts the exits of 4 bars it
    never saw (entry profiles from their pyrometers only) within 1 K, where the base twin is 10 K off."""
    from jaxforge.calibrate import (CalibrationConfig, Calibrator, PlantRun, exit_errors, parse_fit, replays_from_logs,
                                    rms, write_log)
    from jaxforge.twin.description import with_param_values
    from jaxforge.twin.linelog import read_log

    base = _radial_line(tmp_path, 4)
    eff = [z.efficiency_above_curie for z in base.zones]
    truth = np.asarray([eff[1] * 0.95, eff[2] * 1.04, 0.72])
    plant = with_param_values(base, {"efficiency_above_curie": [eff[0], truth[0], truth[1], eff[3], eff[4]],
                                     "emissivity": truth[2]}, "plant")
    segments = 8
    write_log(plant, tmp_path / "log.csv", PlantRun(n_segments=segments, n_bars=8, hold_probability=0.0, seed=2))
    bars = replays_from_logs([read_log(tmp_path / "log.csv", base)], base.line_speed, base.control_period, segments)
    fit, held_out = bars.select(range(4)), bars.select(range(4, 8))  # one shape: one compile for both
    cal = Calibrator(base, parse_fit("efficiency_above_curie[2],efficiency_above_curie[3],emissivity", base),
                     CalibrationConfig(n_starts=1, iterations=5), n_segments=segments)  # converged by the 4th
    assert cal.twin.config.n_radial == 4
    result = cal.calibrate(fit)
    assert np.all(np.abs(result.base - truth) / truth > 0.03)  # it had somewhere to go
    assert np.all(np.abs(result.estimate - truth) < 3 * result.std)
    assert np.all(np.abs(result.estimate - truth) / truth < 0.02)
    assert 0.7 < result.s2 < 1.5  # the residuals are the pyrometers' 3 K
    fitted, unfitted = (rms(exit_errors(cal.predict(theta, held_out, iterations=5), held_out))
                        for theta in (result.estimate, cal.base_values))
    assert fitted < 1.0 < 5.0 < unfitted


def test_the_estimator_on_rings_infers_the_core_from_the_surface_readings(tmp_path):
    """A bar through the radial twin (4 rings, 8 segments) at the recipe, read by pyrometers with 3 K noise;
    the filter (16 members) starts 60 K too warm.  Corrected by the readings, its surface and its core (never
    measured: the correction reaches it through the members' conduction) end far closer to the truth than
    the same filter run open loop (no readings), which carries the wrong start through the line."""
    from jaxforge.estimate import Estimator, EstimatorConfig, Measurement, estimator_params

    radial = _radial_line(tmp_path, 4)
    cfg = line_config(radial, n_segments=8)
    twin, lp = HeatingLine(cfg), line_params(radial, cfg)
    recipe = jnp.asarray(radial.recipe_power, jnp.float32)
    est = Estimator(EstimatorConfig(line=cfg, n_members=16))
    params = estimator_params(lp, entry_temperature=80.0)  # the bar enters at 20 C

    @jax.jit
    def run(key):
        k_noise, k_est = jax.random.split(key)
        s = twin.initial_state(lp, temperature_c=20.0, head_position=2.0)
        e = est.init(params, k_est, s.tail[0])

        def body(c, k):
            s, e, blind = c
            s, rec = twin.step(lp, s, recipe)
            t = twin.temperature(lp, s)[0]
            true, present, _ = twin.pyrometer_view(lp, s.tail[0], t, s.sheared[0])
            m = Measurement(jnp.where(present, true + 3.0 * jax.random.normal(k, true.shape), true), present,
                            rec.zone_power, s.tail[0], s.mode)
            e = est.update(params, e, m)
            blind = est.update(params, blind, m._replace(present=jnp.zeros_like(present)))
            core = twin.core_temperature(lp, s)[0]
            errors = [est.temperature(params, x)[0] - t for x in (e, blind)]
            errors += [est.core_temperature(params, x)[0] - core for x in (e, blind)]
            return (s, e, blind), (jnp.stack(errors), ~s.sheared[0])

        (_, e, _), (err, on) = jax.lax.scan(body, (s, e, e), jax.random.split(k_noise, 130))
        return err, on, est.ring_temperature(params, e)[0]

    err, on, rings = (np.asarray(x) for x in run(jax.random.PRNGKey(0)))
    assert rings.shape == (8, 4)
    # From the head's passing zone 2 (period 40, tail 6.8 m) to the bar under the finishing zones.
    err, on = err[40:], on[40:]
    rms = np.sqrt(np.array([np.mean(e[on] ** 2) for e in np.moveaxis(err, 1, 0)]))
    surface, surface_blind, core, core_blind = rms
    assert surface < 0.6 * surface_blind and surface < 2.5
    assert core < 0.4 * core_blind and core < 3.0


def test_the_estimated_observation_on_a_radial_line_runs_an_episode(tmp_path):
    """The env with faulty pyrometers and a radial estimator in the loop: the observation is the estimated
    surface, finite; the estimate at the shear (surface and core) within a few K of the truth."""
    from jaxforge.env import EnvConfig, HeatingEnv, wrap
    from jaxforge.evaluate import controllers as ctl
    from jaxforge.evaluate.rollout import episode_keys, estimate_metrics, run_episodes

    radial = _radial_line(tmp_path, 4)
    env = wrap(HeatingEnv(EnvConfig(line=line_config(radial, n_segments=4), plant=radial, observation="estimated",
                                    sensors="faulty", estimator_members=16)))
    assert env.estimator.n_rings == 4
    params = env.default_params("train")
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    assert np.all(np.isfinite(np.asarray(obs)))
    rec = run_episodes(env, params, ctl.recipe(env, params, 0.2 * MW), episode_keys(jax.random.PRNGKey(0), 2))
    assert rec["finished"].all()
    m = estimate_metrics(rec)
    assert m["estimate_samples_exit"] == 8 and m["estimate_samples_exit_core"] == 8
    # Train-scenario physics drawn around the twin: the unmeasured core is off by more (4.8 K over these 8 pieces).
    assert m["estimate_rms_exit"] < 3.0 and m["estimate_rms_exit_core"] < 10.0


def test_the_radial_line_meets_the_windows_and_the_through_heating_criterion_at_the_recipe():
    """jaxforge/data/lines/radial.toml (docs/physics.md, "Calibration of the radial line"), at 10 segments."""
    radial = load_line(Path(__file__).parents[1] / "jaxforge" / "data" / "lines" / "radial.toml")
    line = HeatingLine(line_config(radial, n_segments=10))
    assert line.config.n_radial == 16
    p = line_params(radial, line.config)
    spec, n = radial.spec, line.steps_to_clear(p)

    def run(level):
        powers = jnp.asarray(radial.recipe_power, jnp.float32).at[2:].set(level)
        final, _ = line.simulate(p, line.initial_state(p), jnp.broadcast_to(powers, (n, 5)))
        return final.exit_temperature, final.exit_core, final.peak_temperature

    surface, core, peak = (np.asarray(x) for x in jax.jit(jax.vmap(run))(jnp.asarray([0.0, 0.2, 0.4]) * MW))
    assert np.all((surface[1] >= spec.desired_low) & (surface[1] <= spec.desired_high))
    assert np.all(np.abs(surface[1] - core[1]) <= spec.core_to_surface)
    # Room for the scenarios' spread: the hottest ring at the recipe, and at zones 3-5 off (the end of zone 2,
    # which no controller lowers), well below the limit (1079 C and 1029 C at 10 segments).
    assert peak[1] <= spec.max_temperature - 15.0 and peak[0] <= spec.max_temperature - 50.0
    assert surface[0].mean() <= 1030.0 and surface[2].mean() >= 1090.0  # zones 3-5 have authority


def test_the_warm_hold_search_on_rings_counts_only_pieces_heated_through(tmp_path):
    """The search's score on a radial line judges the core too: with a criterion no piece meets, no piece is in
    a window and every piece's exit error grows by its core's excess (the radial line at 4 rings)."""
    from jaxforge.search import GridSpec, run

    grid = GridSpec(base=(60.0,), delta=(4.0,), n_turns=(8,), hold_speed=(0.04,), hold_power=(0.1,),
                    zone2_hold_power=(0.5,), stop_heads=(22.0,))
    scores = {}
    for criterion in (100.0, 1.0):
        scores[criterion] = run(grid, n_segments=8, line=_radial_line(tmp_path, 4, criterion))[2]
    loose, tight = scores[100.0], scores[1.0]
    assert loose["exit_required"][0] > 0.9 and tight["exit_required"][0] == 0.0 and tight["exit_desired"][0] == 0.0
    # Same physics (the criterion is a judgement, not a parameter): the same hold, the same peak.
    np.testing.assert_allclose(tight["unevenness"], loose["unevenness"], rtol=1e-6)
    np.testing.assert_allclose(tight["peak_temperature"], loose["peak_temperature"], rtol=1e-6)
    assert tight["exit_error"][0] > loose["exit_error"][0] + 10.0  # the core lags the surface by tens of K


def test_the_safety_filter_on_rings_starts_from_the_bars_own_temperatures_whatever_the_specific_heat_it_is_told(
        tmp_path):
    """The filter predicts at the hottest corner of its uncertainty, the lowest specific heat among it; the rings'
    enthalpy is re-expressed under it, so the prediction starts where the bar is (read as it was, the same
    enthalpy under 10 % less specific heat is a bar about 100 K hotter, and the filter cut zones far below the
    limit).  A plant at the nominal physics told a specific heat of 0.9-1.1: an action that keeps the hottest ring
    70 K below the limit is left alone, full power is still held at the limit."""
    from test_safety import episodes

    from jaxforge.env import EnvConfig, HeatingEnv, Scenario, wrap
    from jaxforge.env.scenarios import Uncertainty

    plant = _radial_line(tmp_path, 4)
    env = wrap(HeatingEnv(EnvConfig(line=line_config(plant, n_segments=8), plant=plant, safety_filter="on")))
    params = env.default_params(Scenario.fixed(), safety_uncertainty=Uncertainty.ranges(cp_scale=(0.9, 1.1)))
    limit = env.spec.max_temperature - float(params.safety_margin)

    info = episodes(env, params, env.power_to_action(jnp.full((3,), 0.1 * MW), params), 1)
    assert info["peak_temperature"].max() < limit - 70.0 and not info["filter_active"].any()
    info = episodes(env, params, jnp.ones(env.num_actions), 1)
    assert info["filter_active"].any() and info["peak_temperature"].max() <= limit + 1e-3
    # The edge's filter (safe_setpoints) on the same bar given as the rings it is estimated as (every ring of
    # every segment) gives the env's filter's powers; one temperature per segment is refused there.
    from jaxforge.env.wrappers import safe_setpoints

    step = jax.jit(lambda s, a: env.step_env(jax.random.PRNGKey(1), s, a, params))
    _, state = env.reset(jax.random.PRNGKey(0), params)
    full = jnp.ones(env.num_actions)
    _, after, *_, info = step(state, full)
    while not np.any(info["filter_active"]):  # to the first period the filter reduces
        state = after
        _, after, *_, info = step(state, full)
    lp, ls = state.params, state.line
    flagged_env, power_env = info["filter_active"], env.controlled_power(info["zone_power"])
    edge = jax.jit(lambda rings, present, tail, time_s: safe_setpoints(
        env, params, env.controlled_power(params.line.zone_max_power), rings, present, tail, time_s, False, 0.0))
    rings = env.line.ring_temperature(lp, ls)[0]
    assert rings.shape == (8, 4)
    power_edge, flagged_edge = edge(rings, ~ls.sheared[0], ls.tail[0], ls.time)
    assert np.asarray(flagged_edge).any()
    np.testing.assert_array_equal(np.asarray(flagged_edge), np.asarray(flagged_env))
    np.testing.assert_allclose(np.asarray(power_edge), np.asarray(power_env), rtol=1e-3, atol=50.0)
    with pytest.raises(ValueError, match=r"shape \(8, 4\).*ring_temperature"):
        safe_setpoints(env, params, jnp.zeros(3), rings[:, -1], ~ls.sheared[0], ls.tail[0], ls.time, False, 0.0)


def test_the_edge_controller_on_a_radial_twin_filters_from_the_estimators_rings(tmp_path):
    """On a radial twin the edge's safety filter starts from every ring of the estimate (the LineObserver's
    ``rings``): a ring under the surface at the limit gets its zone cut where the same surface with the rings
    behind it does not; an estimate without rings, and the soft sensor (the surface alone), are refused."""
    from jaxforge.deploy.edge import EdgeController, LineObserver, PolicyModel
    from jaxforge.deploy.nodes import SetupError
    from jaxforge.env.wrappers import controlled_zone_bounds
    from conftest import untrained_run

    plant = _radial_line(tmp_path, 4)
    run_dir, _ = untrained_run(tmp_path, "radial", file=plant.source, segments=8)
    model = PolicyModel.load(run_dir)
    assert model.needs_rings and model.n_radial == 4
    n = plant.n_pyrometers
    lo, hi = controlled_zone_bounds(model.env, model.env_params.line)
    tail = float(hi[-1]) - 4.0  # the whole bar under the controlled zones
    m = {"Cycle": 3, "BarNumber": 0, "TailPosition": tail, "HeadPosition": tail + 4.0, "Mode": "normal",
         "ZonePower": list(plant.recipe_power), "PyrometerTemperature": [1060.0] * n,
         "PyrometerBarPresent": [True] * n, "BarTime": 500.0, "HoldTime": 0.0}
    observer = LineObserver(model)
    mean, std, on_line, status = observer.observe(m)
    assert observer.rings.shape == (8, 4) and np.all(np.isfinite(observer.rings))
    ok = status == 0
    with pytest.raises(SetupError, match="4 rings per segment"):  # no rings given
        model.setpoints(m, (mean, on_line, ok))
    on = np.ones(8, bool)
    surface = np.full(8, 1060.0, np.float32)
    behind = np.stack([surface - 60.0, surface - 40.0, surface - 20.0, surface], axis=-1)
    _, _, filtered = model.decide_measured(m, (surface, on, ok, behind))
    assert not filtered.any()
    under = behind.copy()
    under[:, 2] = 1099.0  # a ring under the surface past the filter's limit
    power, _, filtered = model.decide_measured(m, (surface, on, ok, under))
    assert filtered.any() and np.all(power[filtered] == 0.0)
    with pytest.raises(SetupError, match="soft sensor"):
        EdgeController(model, soft_sensor=True)
