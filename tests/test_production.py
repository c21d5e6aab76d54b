"""Continuous production: bars end to end in the twin, unannounced stops of any length, shifts in the env and
the evaluation (jaxforge.env.production, jaxforge.evaluate.shifts)."""

import dataclasses
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.env import EnvConfig, core_env, wrap
from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.shifts import plot_shift, run_shifts, shift_metrics, shift_pieces
from jaxforge.twin import NORMAL, WARM_HOLD, HeatingLine, LineConfig, default_line, line_config, line_params
from jaxforge.twin.description import LineFileError, line_from_dict, line_to_toml
from jaxforge.twin.line import constant_schedule, warm_hold_travel

SEGMENTS = 8
POWERS = jnp.asarray([2.0e6, 4.2e6, 0.2e6, 0.2e6, 0.2e6])


def _twin(n_bars, **static):
    plant = default_line()
    cfg = line_config(plant, n_segments=SEGMENTS, n_bars=n_bars, **static)
    return HeatingLine(cfg), line_params(plant, cfg)


def test_bars_end_to_end_exit_as_the_single_bar_twin_at_constant_powers():
    """Bars queued a pitch apart in as many slots as production uses, and a new bar fed into the first slot once
    its bar has left (queued behind the last, still before the entry): every piece's exit temperature equals the
    single-bar twin's for a bar starting at the same place.  At ambient temperature, so that a bar waiting before the
    entry neither cools nor warms (the fed bar waits for a shorter time than the reference's)."""
    from jaxforge.env import production_slots

    plant = default_line()
    n_slots = production_slots(plant.line_length, plant.bar_length, plant.bar_gap)
    line, p = _twin(n_slots)
    single, p1 = _twin(1)
    AMBIENT = float(p.ambient_temperature)
    pitch = float(p.bar_length + p.bar_gap)
    n = int(math.ceil((float(p.line_length) + n_slots * pitch + float(p.bar_length))
                      / float(p.line_speed * p.control_period))) + 4
    state = line.initial_state(p, temperature_c=AMBIENT)
    step = jax.jit(lambda s: line.step(p, s, POWERS)[0])
    feed = jax.jit(lambda s: line.feed(p, s, jnp.full((n_slots, SEGMENTS), AMBIENT)))
    first, fed = None, False
    for _ in range(n):
        state = step(state)
        if not fed and bool(np.all(np.asarray(state.sheared)[0])):
            first = np.asarray(state.exit_temperature)[0].copy()
            assert float(state.tail[-1]) + float(p.bar_length) < 0.0  # the last bar still waits before the entry
            state, fed = feed(state), True
    assert fed
    exits = {0: first, 1: np.asarray(state.exit_temperature)[1], n_slots - 1: np.asarray(state.exit_temperature)[-1],
             n_slots: np.asarray(state.exit_temperature)[0]}  # the fed bar: the one after the last of the queue
    sim = jax.jit(lambda s: single.simulate(p1, s, constant_schedule(POWERS, n))[0])
    for k, got in exits.items():
        ref = np.asarray(sim(single.initial_state(p1, temperature_c=AMBIENT, head_position=-k * pitch)).exit_temperature)[0]
        assert np.all(np.isfinite(got)) and np.all(np.isfinite(ref))
        np.testing.assert_allclose(got, ref, atol=2e-3, err_msg=f"bar {k}")
    assert abs(float(line.energy_balance_residual(p, state))) < 1e-4


@pytest.mark.parametrize("duration", [30.0, 335.0, 1500.0])
def test_a_stop_of_any_duration_conserves_energy_and_ends_where_the_pattern_leaves_the_bars(duration):
    with jax.enable_x64(True):
        line, p = _twin(3, hold_repeat=True)
        p = p.replace(hold_start=jnp.asarray(100.0), hold_duration=jnp.asarray(duration),
                      hold_cycle=p.hold_duration)
        state = line.initial_state(p, temperature_c=30.0, head_position=20.0)
        period = float(p.control_period)
        steps = int(round((100.0 + duration) / period))
        final, hist = jax.jit(lambda s: line.simulate(p, s, constant_schedule(POWERS, steps + 1)))(state)
        mode = np.asarray(hist.mode)
        assert np.sum(mode == WARM_HOLD) == int(round(duration / period)) and mode[-1] == NORMAL
        i_start = int(np.argmax(mode == WARM_HOLD)) - 1  # the record before the stop: tails where it begins
        i_end = i_start + int(round(duration / period))  # the last record in the stop: at its end
        moved = np.asarray(hist.tail)[i_end] - np.asarray(hist.tail)[i_start]
        expected = float(warm_hold_travel(p, jnp.asarray(duration), repeat=True))
        np.testing.assert_allclose(moved, expected, atol=1e-9)
        if duration > float(p.hold_duration):  # more than one pattern: it repeated (the paper's pattern nets 0)
            assert abs(expected - float(warm_hold_travel(p, jnp.asarray(duration - 540.0), repeat=True))) < 1e-9
        assert abs(float(line.energy_balance_residual(p, final))) < 1e-9


def _production(max_steps=160, observation="full", stop_interval=300.0, stop_duration=(30.0, 200.0)):
    plant = dataclasses.replace(default_line(), stop_interval=stop_interval, stop_duration=stop_duration)
    cfg = EnvConfig(line=line_config(plant, n_segments=SEGMENTS), mode="production", plant=plant,
                    observation=observation)
    env = wrap(core_env(cfg))
    return env, env.default_params("train", max_steps=max_steps)


def test_the_stop_duration_is_not_in_the_observation():
    """Two shifts alike but for how long their first stop will last: every observation is the same until the
    shorter stop ends, and differs after (so the comparison can see a difference)."""
    env, params = _production()
    _, state = env.reset(jax.random.PRNGKey(3), params)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731  (as the env keeps them: one compile)
    lp = state.params.replace(hold_start=f32(20.0))
    short = state.replace(params=lp.replace(hold_duration=f32(60.0)))
    long = state.replace(params=lp.replace(hold_duration=f32(600.0)),
                         production=state.production.replace(
                             stop_duration=state.production.stop_duration.at[0].set(600.0)))
    action = jnp.asarray([0.1, 0.2, -0.5])
    step = jax.jit(lambda s, k: env.step_env(k, s, action, params))
    same_until, differs_after = None, False
    for i in range(30):
        k = jax.random.PRNGKey(100 + i)
        o1, short, *_ , info1 = step(short, k)
        o2, long, *_ , info2 = step(long, k)
        if float(short.line.time) <= 20.0 + 60.0:
            np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2), err_msg=f"step {i}")
            same_until = i
        elif not np.array_equal(np.asarray(o1), np.asarray(o2)):
            differs_after = True
    assert same_until is not None and same_until >= 10 and bool(info2["stopped"]) and differs_after


def test_a_shift_figures_add_up_to_its_pieces(tmp_path):
    env, params = _production(max_steps=240)
    core = env.unwrapped
    c = ctl.recipe(env, params, jnp.asarray([0.3e6, 0.35e6, 0.05e6]), 0.1e6)
    rec, traj = run_shifts(env, params, c, jax.random.split(jax.random.PRNGKey(0), 3), trajectory=True)
    spec = env.spec
    piece_mass = float(params.line.mass_per_metre * params.line.bar_length / SEGMENTS) / 1000.0
    for i in range(3):
        pieces = shift_pieces(jax.tree.map(lambda x: x[i], traj))
        t = pieces["exit_temperature"]
        assert len(t) == rec["pieces"][i] > 0
        assert np.sum((t >= spec.desired_low) & (t <= spec.desired_high)) == rec["pieces_desired"][i]
        assert np.sum((t >= spec.required_low) & (t <= spec.required_high)) == rec["pieces_required"][i]
        assert np.sum(pieces["in_stop"]) == rec["pieces_stop"][i]
        s = pieces["in_stop"]
        assert np.sum(s & (t >= spec.desired_low) & (t <= spec.desired_high)) == rec["pieces_stop_desired"][i]
        assert rec["tonnes"][i] == pytest.approx(len(t) * rec["piece_tonnes"][i], rel=1e-5)
        assert rec["piece_tonnes"][i] == pytest.approx(piece_mass, rel=0.031)  # the shift's diameter: +-1.5 %
        # whole bars come out end to end: bar numbers increase, each bar's pieces counted once
        bars, counts = np.unique(pieces["bar"], return_counts=True)
        assert np.all(counts <= SEGMENTS) and np.all(counts[1:-1] == SEGMENTS)
    assert np.sum(rec["stops_started"]) >= 1  # stops every 300 s on average: some shift had one
    m = shift_metrics(rec, spec)
    assert m["pieces"] == m["pieces_stop"] + m["pieces_no_stop"] == int(np.sum(rec["pieces"]))
    both = m["fraction_desired_no_stop"] * m["pieces_no_stop"] + (
        m["fraction_desired_stop"] * m["pieces_stop"] if m["pieces_stop"] else 0.0)
    assert both == pytest.approx(m["fraction_desired"] * m["pieces"], abs=1e-6)
    assert m["kwh_per_tonne"] == pytest.approx(np.sum(rec["energy_j"]) / 3.6e6 / np.sum(rec["tonnes"]), rel=1e-6)
    assert core.n_slots == 9  # 30 m line, 4 m bars 0.5 m apart: 8 on the line at most, one waiting
    path = tmp_path / "shift.png"
    assert plot_shift(jax.tree.map(lambda x: x[0], traj), env, params, path, "one shift") and path.stat().st_size > 10_000


def test_production_observation_sees_every_bar_and_the_stop_but_not_its_length():
    env, params = _production(observation="pyrometer")
    obs, state = env.reset(jax.random.PRNGKey(1), params)
    core = env.unwrapped
    n = env.config.plant.n_pyrometers
    assert obs.shape == (core.observation_size(),) == (2 * n + 4,)
    present = np.asarray(obs[n:2 * n])
    assert present.mean() > 0.8  # bars end to end: nearly every pyrometer sees one (the gaps excepted)
    reading, seen = core.measured_pyrometers(state)
    assert np.array_equal(np.asarray(seen), present > 0)


def test_bad_production_settings_are_refused_with_the_key():
    text = line_to_toml(default_line())
    bad = text.replace("stop_duration_s = [30.0, 1800.0]", "stop_duration_s = [1.0, 1800.0]")
    with pytest.raises(LineFileError, match="production.stop_duration_s"):
        line_from_dict(tomllib.loads(bad), "bad.toml")
    # A stop shorter than the control period (5 s on the default line) could pass between two reports of the line.
    slow = text.replace("control_period_s = 5.0", "control_period_s = 40.0")
    assert slow != text
    with pytest.raises(LineFileError, match="production.stop_duration_s.*control_period_s = 40"):
        line_from_dict(tomllib.loads(slow.replace("stop_duration_s = [30.0, 1800.0]", "stop_duration_s = [30.0, 60.0]")),
                       "bad.toml")
    bad = text.replace("shift_s = 3600.0", "shift_s = 10.0")
    with pytest.raises(LineFileError, match="production.shift_s"):
        line_from_dict(tomllib.loads(bad), "bad.toml")
    with pytest.raises(ValueError, match="production"):
        EnvConfig(line=line_config(default_line(), n_segments=SEGMENTS), mode="production", observation="estimated")
    assert line_from_dict(tomllib.loads(text), "x.toml").stop_duration == (30.0, 1800.0)
    assert LineConfig().hold_repeat is False  # the paper's hold runs its strokes once


def test_the_evaluation_suite_hands_a_production_env_to_the_shift_evaluation(monkeypatch):
    import jaxforge.evaluate.suite as suite
    from jaxforge.evaluate import EvalConfig

    calls = []
    monkeypatch.setattr(suite, "evaluate_shifts", lambda *a, **k: calls.append(a) or {"mode": "production"})
    env, params = _production(max_steps=20)
    make_env = lambda scenario, observation=None: (env, params)  # noqa: E731
    assert suite.evaluate(make_env, [], EvalConfig(episodes=2, seed=1))["mode"] == "production" and len(calls) == 1
    # The MPC rows go with it (the shift planner: tests/test_mpc.py).
    assert suite.evaluate(make_env, [], EvalConfig(episodes=2, seed=1, mpc=True))["mode"] == "production"
    assert len(calls) == 2 and calls[1][2].mpc


def test_production_runs_on_another_line():
    """The four-zone line (3 coils per zone, 2 controlled): its own slot count, action and observation sizes."""
    from pathlib import Path

    from jaxforge.env import production_slots
    from jaxforge.twin import load_line

    plant = load_line(Path(__file__).parent / "data" / "lines" / "four_zones.toml")
    cfg = EnvConfig(line=line_config(plant, n_segments=SEGMENTS), mode="production", plant=plant,
                    observation="pyrometer")
    env = wrap(core_env(cfg))
    params = env.default_params("train", max_steps=30)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    assert env.unwrapped.n_slots == production_slots(plant.line_length, plant.bar_length, plant.bar_gap)
    assert state.line.tail.shape == (env.unwrapped.n_slots,) and env.num_actions == len(plant.controlled_zones)
    assert obs.shape == (2 * plant.n_pyrometers + 4,)
    step = jax.jit(lambda s, k: env.step(k, s, jnp.zeros(env.num_actions), params))
    for i in range(3):
        obs, state, reward, _, _, info = step(state, jax.random.PRNGKey(i))
    assert np.all(np.isfinite(np.asarray(obs))) and np.isfinite(float(reward))
    assert info["zone_power"].shape == (plant.n_zones,)


def test_the_interlock_alone_leaves_the_controlled_zones_as_asked():
    """``safety_zones="fixed"`` (what the twin PLC runs under the edge's production policy): the fixed zones get the
    interlock's factor (:func:`fixed_zone_interlock` on the state before the period), the controlled zones the
    powers asked for; with ``"all"`` the same full-power periods are filtered in the controlled zones."""
    from jaxforge.env.wrappers import fixed_zone_interlock

    plant = dataclasses.replace(default_line(), stop_interval=300.0, stop_duration=(30.0, 200.0))
    out = {}
    for zones in ("fixed", "all"):
        cfg = EnvConfig(line=line_config(plant, n_segments=SEGMENTS), mode="production", plant=plant,
                        observation="pyrometer", safety_filter="on", safety_zones=zones)
        env = wrap(core_env(cfg))
        params = env.default_params("train", max_steps=60)
        _, state = env.reset(jax.random.PRNGKey(4), params)
        full = jnp.ones(env.num_actions)
        requested, _ = env.action_to_power(full, params)
        step = jax.jit(lambda s, k: env.step_env(k, s, full, params))
        interlock = jax.jit(lambda s: fixed_zone_interlock(env, params, s, requested))
        fixed, ctrl = np.asarray(cfg.fixed), np.asarray(cfg.controlled)
        filtered = 0
        for i in range(40):
            scale, flags = interlock(state)
            base = env.unwrapped.zone_powers(state.replace(production=state.production.replace(
                fixed_scale=jnp.ones_like(state.production.fixed_scale))), params, requested)
            _, state, _, _, _, info = step(state, jax.random.PRNGKey(i))
            power = np.asarray(info["zone_power"])
            filtered += int(np.any(info["filter_active"]))
            if zones == "fixed":
                np.testing.assert_allclose(power[ctrl], np.asarray(requested), rtol=1e-6, err_msg=f"step {i}")
                np.testing.assert_allclose(power[fixed], np.asarray(base)[fixed] * np.asarray(scale), rtol=1e-6)
                np.testing.assert_array_equal(np.asarray(info["interlock_active"]), np.asarray(flags))
        out[zones] = filtered
    assert out["fixed"] == 0 and out["all"] > 0, out
