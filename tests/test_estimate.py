"""The estimator (jaxforge.estimate) and the faulty pyrometers it reads (jaxforge.twin.pyrometers)."""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.estimate import (INVALID, NO_BAR, OUTLIER, STUCK, USED, Estimator, EstimatorConfig, Measurement,
                               estimator_params, measurement)
from jaxforge.twin import NORMAL, STOPPED, HeatingLine, default_line, line_config, line_params
from jaxforge.twin import pyrometers as pyr

LINE = default_line()
CFG = line_config(LINE, n_segments=20)
TWIN = HeatingLine(CFG)
LP = line_params(LINE, CFG)
RECIPE = jnp.asarray(LINE.recipe_power, jnp.float32)
N_PYRO = LINE.n_pyrometers

# A filter that knows everything: no prior spread, no model error, no drift.  Its members stay identical.
EXACT = dict(bias_std=0.0, gain_std=0.0, loss_std=0.0, entry_std=0.0, gradient_std=0.0, segment_std=0.0,
             process_relative=0.0, process_std=0.0, gain_walk=0.0, bias_walk=0.0)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))  # one compiled call (op by op, the setup compiles each op)
def plant_run(n_steps, head=2.0, temperature=20.0):
    """The twin under the recipe from a bar at ``head``; the measurements it reports after every period."""
    s = TWIN.initial_state(LP, temperature_c=temperature, head_position=head)

    def body(s, _):
        s, rec = TWIN.step(LP, s, RECIPE)
        t = TWIN.temperature(LP, s)[0]
        true, present, _ = TWIN.pyrometer_view(LP, s.tail[0], t, s.sheared[0])
        return s, (Measurement(true, present, rec.zone_power, s.tail[0], s.mode), t)

    s0 = s
    _, (meas, temps) = jax.lax.scan(body, s, None, length=n_steps)
    return s0, meas, temps


def run_filter(est, params, state, meas):
    def body(e, m):
        e = est.update(params, e, m)
        return e, est.temperature(params, e)
    return jax.lax.scan(body, state, meas)


def test_step_measured_equals_the_movement_manager():
    @jax.jit  # both steps in one compiled call (op by op, every op of the twin would be compiled on its own)
    def both():
        s = TWIN.initial_state(LP, temperature_c=20.0, head_position=3.0)
        return (TWIN.step(LP, s, RECIPE)[0],
                TWIN.step_measured(LP, s, RECIPE, LP.line_speed * LP.control_period, NORMAL)[0])

    a, b = both()
    np.testing.assert_allclose(np.asarray(a.tail), np.asarray(b.tail), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.enthalpy), np.asarray(b.enthalpy), rtol=1e-6)


def test_on_the_nominal_plant_without_noise_the_estimate_is_the_twin():
    est = Estimator(EstimatorConfig(line=CFG, n_members=8))
    params = estimator_params(LP, entry_temperature=20.0, **EXACT)
    s0, meas, temps = plant_run(60)
    final, (mean, std) = jax.jit(lambda key, tail, m: run_filter(est, params, est.init(params, key, tail), m))(
        jax.random.PRNGKey(0), s0.tail[0], meas)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(temps), atol=2e-3)  # float32 rounding (C)
    assert float(jnp.max(std)) < 1e-3
    assert np.all(np.asarray(final.status)[np.asarray(meas.present[-1])] == USED)


def test_with_noise_the_error_shrinks_as_readings_arrive_as_the_kalman_filter_says():
    """A bar standing still without power under the pyrometers: each reading of a segment is one noisy
    look at a (slowly cooling) constant, so the segment's variance after n readings is
    1 / (1 / s0^2 + n / r^2), and the error of the mean shrinks with it."""
    sigma0, r = 12.0, 3.0
    params = estimator_params(LP, noise=r, entry_temperature=800.0, entry_std=0.0, gradient_std=0.0,
                              segment_std=sigma0, bias_std=0.0, gain_std=0.0, loss_std=0.0, process_relative=0.0,
                              process_std=0.0, gain_walk=0.0, bias_walk=0.0, gate=1e6)
    est = Estimator(EstimatorConfig(line=CFG, n_members=256, localization_m=0.01))
    tail = 24.0  # under zones 3-5, a pyrometer every 0.55 m
    n_updates = 8
    zero = jnp.zeros(LINE.n_zones)

    def trial(key):
        k_true, k_est, k_noise = jax.random.split(key, 3)
        truth = TWIN.initial_state(LP, temperature_c=800.0 + sigma0 * jax.random.normal(k_true, (1, 20)),
                                   head_position=tail + float(LP.bar_length))
        e = est.init(params, k_est, truth.tail[0])

        def body(c, k):
            truth, e = c
            truth, _ = TWIN.step_measured(LP, truth, zero, 0.0, STOPPED)
            t = TWIN.temperature(LP, truth)[0]
            true, present, seg = TWIN.pyrometer_view(LP, truth.tail[0], t, truth.sheared[0])
            reading = true + r * jax.random.normal(k, true.shape)
            e = est.update(params, e, Measurement(reading, present, zero, truth.tail[0], STOPPED))
            mean, std = est.temperature(params, e)
            return (truth, e), (mean[seg] - true, std[seg], present)

        _, out = jax.lax.scan(body, (truth, e), jax.random.split(k_noise, n_updates))
        return out

    err, std, present = jax.jit(jax.vmap(trial))(jax.random.split(jax.random.PRNGKey(2), 64))
    err, std, present = map(np.asarray, (err, std, present))
    mask = present[0, 0]  # the pyrometers with a segment under them (the same in every trial)
    assert mask.sum() >= 5
    n = np.arange(1, n_updates + 1)
    expected = 1.0 / np.sqrt(1.0 / sigma0**2 + n / r**2)
    spread = std[:, :, mask].mean(axis=(0, 2))
    np.testing.assert_allclose(spread, expected, rtol=0.15)
    rms = np.sqrt((err[:, :, mask] ** 2).mean(axis=(0, 2)))
    np.testing.assert_allclose(rms, expected, rtol=0.35)
    assert rms[-1] < 0.5 * rms[0]


@pytest.fixture(scope="module")
def running_filter():
    """A filter part-way through a bar on the nominal plant with noisy pyrometers, and its next measurement."""
    est = Estimator(EstimatorConfig(line=CFG, n_members=16))
    params = estimator_params(LP, entry_temperature=20.0)
    s0, meas, temps = plant_run(121)  # the bar ends under zones 3-4 (a pyrometer every 0.55 m)
    noise = 3.0 * jax.random.normal(jax.random.PRNGKey(3), meas.pyrometer.shape)
    meas = meas._replace(pyrometer=jnp.where(meas.present, meas.pyrometer + noise, meas.pyrometer))
    update = jax.jit(lambda e, m: est.update(params, e, m))
    e = jax.jit(est.init)(params, jax.random.PRNGKey(4), s0.tail[0])
    for k in range(120):
        e = update(e, jax.tree.map(lambda x: x[k], meas))
    nxt = jax.tree.map(lambda x: x[120], meas)
    return est, params, update, e, nxt, temps[120]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 5000.0, -300.0, "far"])
def test_a_bad_reading_is_flagged_and_does_not_pull_the_estimate(running_filter, bad):
    est, params, update, e, m, truth = running_filter
    j = int(np.flatnonzero(np.asarray(m.present))[2])
    reading = np.asarray(m.pyrometer).copy()
    reading[j] = reading[j] + 150.0 if bad == "far" else bad
    faulty = update(e, m._replace(pyrometer=jnp.asarray(reading, jnp.float32)))
    without = update(e, m._replace(present=m.present.at[j].set(False)))
    mean_f, std_f = est.temperature(params, faulty)
    mean_w, _ = est.temperature(params, without)
    assert np.all(np.isfinite(np.asarray(mean_f))) and np.all(np.isfinite(np.asarray(std_f)))
    assert int(faulty.status[j]) == (OUTLIER if bad == "far" else INVALID)  # 5000 and -300 C: implausible
    assert int(faulty.rejected[j]) == int(e.rejected[j]) + 1
    np.testing.assert_allclose(np.asarray(mean_f), np.asarray(mean_w), atol=1e-3)
    # the other readings were used as usual
    others = np.asarray(m.present).copy()
    others[j] = False
    assert np.all(np.asarray(faulty.status)[others] == USED)


def test_a_stuck_pyrometer_is_flagged_while_the_bar_moves(running_filter):
    est, params, update, e, m, _ = running_filter
    j = int(np.flatnonzero(np.asarray(m.present))[1])
    frozen = float(m.pyrometer[j])
    statuses = []
    for k in range(5):
        reading = m.pyrometer.at[j].set(frozen)
        m_k = m._replace(pyrometer=reading, tail=m.tail + 0.2 * k)
        e = update(e, m_k)
        statuses.append(int(e.status[j]))
        assert np.all(np.isfinite(np.asarray(est.temperature(params, e)[0])))
    # the first readings are plausible; from the 4th identical one on (stuck_periods) it is flagged
    assert statuses[-1] == STUCK and statuses[-2] == STUCK
    assert int(e.status[0]) in (NO_BAR, USED)


def test_the_vmapped_estimator_equals_a_loop():
    est = Estimator(EstimatorConfig(line=CFG, n_members=8))
    params = estimator_params(LP, entry_temperature=20.0)
    s0, meas, _ = plant_run(12)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    noisy = [meas._replace(pyrometer=meas.pyrometer + jax.random.normal(k, meas.pyrometer.shape)) for k in keys]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *noisy)

    def one(key, m):
        e = est.init(params, key, s0.tail[0])
        return run_filter(est, params, e, m)[1][0]

    together = jax.jit(jax.vmap(one))(keys, batched)
    single = jax.jit(one)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(together[i]), np.asarray(single(keys[i], noisy[i])), atol=1e-3)


def test_faulty_pyrometers_do_what_they_are_set_to():
    faults = pyr.make_faults(N_PYRO, noise=2.0, dropout=0.2, bias=np.arange(N_PYRO, dtype=float))
    state = pyr.initial_state(jax.random.PRNGKey(0), faults, N_PYRO, 20)
    true = jnp.full(N_PYRO, 1000.0)
    present = jnp.ones(N_PYRO, bool)
    seg = jnp.zeros(N_PYRO, jnp.int32)
    read = jax.jit(lambda k, s: pyr.read(k, faults, s, true, present, seg, 20.0))
    out = np.stack([np.asarray(read(k, state)[0]) for k in jax.random.split(jax.random.PRNGKey(1), 400)])
    assert 0.15 < np.mean(np.isnan(out)) < 0.25
    np.testing.assert_allclose(np.nanmean(out, 0) - 1000.0, np.arange(N_PYRO), atol=0.5)
    np.testing.assert_allclose(np.nanstd(out, 0), 2.0, rtol=0.2)
    # scale reads low, as Wien says (an emissivity 15 % below the setting: about 14 K at 1000 C, 1 um)
    assert 10.0 < 1000.0 - float(pyr.apparent_temperature(1000.0, 0.85, 1e-6)) < 20.0
    # one biased pyrometer per zone
    bias = np.asarray(pyr.one_biased_per_zone(jax.random.PRNGKey(2), LINE.pyrometer_zones(), 5.0))
    for z in range(LINE.n_zones):
        assert np.sum(bias[LINE.pyrometer_zones() == z] != 0) == 1
    assert set(np.abs(bias[bias != 0])) == {5.0}
    with pytest.raises(ValueError, match="PyrometerFaults.dropout must be in \\[0, 1\\]"):
        pyr.make_faults(N_PYRO, dropout=1.5)


def test_stuck_pyrometers_repeat_their_reading():
    faults = pyr.make_faults(N_PYRO, noise=1.0, stuck_rate=1.0, stuck_periods=3.0)
    state = pyr.initial_state(jax.random.PRNGKey(0), faults, N_PYRO, 20)
    present = jnp.ones(N_PYRO, bool)
    seg = jnp.zeros(N_PYRO, jnp.int32)
    r1, state = pyr.read(jax.random.PRNGKey(1), faults, state, jnp.full(N_PYRO, 900.0), present, seg, 20.0)
    r2, state = pyr.read(jax.random.PRNGKey(2), faults, state, jnp.full(N_PYRO, 950.0), present, seg, 20.0)
    np.testing.assert_array_equal(np.asarray(r1), np.asarray(r2))  # frozen at what it read before


def test_bad_estimator_settings_fail_naming_the_field():
    with pytest.raises(ValueError, match="EstimatorParams.noise must be in"):
        estimator_params(LP, noise=-1.0)
    with pytest.raises(ValueError, match="unknown EstimatorParams"):
        estimator_params(LP, nosie=3.0)
    with pytest.raises(ValueError, match="n_members must be an integer >= 4"):
        EstimatorConfig(line=CFG, n_members=2)


def test_measurement_from_host_values():
    m = measurement([1000.0] * N_PYRO, [True] * N_PYRO, LINE.recipe_power, 1.5, 0)
    assert m.pyrometer.dtype == jnp.float32 and m.mode.dtype == jnp.int32


def test_the_estimated_observation_runs_the_filter_in_every_episode():
    """The env with faulty pyrometers and the estimator in the loop: observations of the full layout, built
    from the estimate, finite through dropouts; the estimate close to the truth at the end of zone 2."""
    from jaxforge.env import EnvConfig, HeatingEnv, wrap

    env = wrap(HeatingEnv(EnvConfig(line=line_config(LINE, n_segments=20), observation="estimated",
                                    sensors="faulty", estimator_members=16)))
    full = HeatingEnv(EnvConfig(line=line_config(LINE, n_segments=20)))
    assert env.observation_size() == full.observation_size()
    params = env.default_params("train", pyrometer_faults=dict(dropout=0.2))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)

    def body(carry, k):
        obs, state = carry
        obs, state, r, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, None, None))(
            jax.random.split(k, 2), state, jnp.zeros(3), params)
        return (obs, state), (obs, info["estimate_error_upstream"], info["pyrometers_rejected"])

    def episodes(keys, ks):  # the resets and the steps in one compiled call
        return jax.lax.scan(body, jax.vmap(env.reset, in_axes=(0, None))(keys, params), ks)

    _, (obs, err, rejected) = jax.jit(episodes)(keys, jax.random.split(jax.random.PRNGKey(1), 130))  # the heads
    # pass the end of zone 2
    obs, err = np.asarray(obs), np.asarray(err)
    assert np.all(np.isfinite(obs))
    assert np.isfinite(err).sum() > 20 and np.sqrt(np.nanmean(err**2)) < 8.0
    assert int(np.asarray(rejected).sum()) > 0  # the dropouts were seen and screened


def test_the_mismatch_scenario_runs_the_test_plant_under_the_controllers_twin():
    from jaxforge.experiment import Experiment, build_env

    env, params = build_env(Experiment(), "mismatch", observation="estimated")
    nominal_env, nominal = build_env(Experiment(), "train")
    assert env.config.line.axial_conduction and not env.config.model.axial_conduction
    assert env.config.sensors == "faulty" and float(params.zone_bias) == 5.0
    assert float(params.line.diameter) == pytest.approx(0.132) and float(params.estimator.line.diameter) == pytest.approx(0.13)
    np.testing.assert_allclose(np.asarray(params.line.efficiency_above_curie),
                               0.96 * np.asarray(nominal.line.efficiency_above_curie), rtol=1e-6)
    # the policy's targets are the controller's twin's, not the plant's
    np.testing.assert_array_equal(np.asarray(params.target_profile), np.asarray(nominal.target_profile))
    # a line of another layout needs its own test plant
    with pytest.raises(ValueError, match="needs a test plant"):
        four_zones = Path(__file__).parent / "data" / "lines" / "four_zones.toml"
        build_env(Experiment().replace(line=dict(file=str(four_zones))), "mismatch")


def test_blind_updates_and_a_nan_position_do_not_break_the_filter(running_filter):
    """Cycles predicted without readings do not count as repeated readings (no false 'stuck'), and a NaN
    tail position is taken as no movement instead of poisoning the ensemble."""
    est, params, update, e, m, _ = running_filter
    for k in range(3):
        e = update(e, m._replace(present=jnp.zeros_like(m.present), tail=m.tail + 0.2 * k))
        e = update(e, m._replace(tail=m.tail + 0.2 * k + 0.1))
    assert not np.any(np.asarray(e.status) == STUCK)
    e = update(e, m._replace(tail=jnp.float32(jnp.nan)))
    e = update(e, m._replace(tail=m.tail + 0.8))
    mean, std = est.temperature(params, e)
    assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.isfinite(np.asarray(std)))


def test_the_gradient_optimum_and_finetuning_step_an_env_with_faulty_sensors():
    """They step the env with real keys (the faulty pyrometers draw their noise from the step's key)."""
    from jaxforge.env import EnvConfig, HeatingEnv, wrap
    from jaxforge.evaluate.optimum import OptimumConfig, episode_loss

    env = wrap(HeatingEnv(EnvConfig(line=line_config(LINE, n_segments=10), observation="pyrometer",
                                    sensors="faulty")))
    params = env.default_params("train")
    loss = episode_loss(env, params, OptimumConfig())
    out = jax.eval_shape(loss, jnp.zeros((5, 3)), jax.random.PRNGKey(0))
    assert out.shape == ()
