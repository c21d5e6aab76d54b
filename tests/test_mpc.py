"""Receding-horizon control through the twin (jaxforge.control.mpc): against the open-loop optimum, the warm
start, the 1100 C limit on a bar built to break it, bad settings refused before compiling."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.control import MpcConfig, Planner
from jaxforge.env import EnvConfig, HeatingEnv, Scenario, wrap
from jaxforge.evaluate import EvalConfig
from jaxforge.evaluate import controllers as ctl
from jaxforge.evaluate.optimum import OptimumConfig, episode_loss, optimise
from jaxforge.evaluate.rollout import episode_keys, metrics, run_episodes
from jaxforge.twin import LineConfig

ENV = wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=8))))
KEYS = episode_keys(jax.random.PRNGKey(3), 1)


@pytest.fixture(scope="module")
def nominal():
    return ENV.default_params("nominal")


def _recipe_actions(params, steps):
    a = ENV.power_to_action(ENV.controlled_power(jnp.asarray(ENV.config.plant.recipe_power, jnp.float32)), params)
    return jnp.broadcast_to(a, (steps, ENV.num_actions))


# Compiled once for the module (the key and the params are arguments, not constants of a fresh closure).
_RESET = jax.jit(lambda key, params: ENV.reset(jax.random.split(key)[0], params)[1])
_STEP = jax.jit(lambda key, s, a, params: ENV.step_env(key, s, a, params)[1])


def _env_state_after(params, key, actions):
    """The env state of the episode of ``key`` after ``actions`` (steps, n)."""
    state = _RESET(key, params)
    for a in actions:
        state = _STEP(key, state, a, params)
    return state


def test_mpc_over_the_whole_episode_matches_the_open_loop_optimum(nominal):
    """A horizon over the whole episode: the first solve is the optimum's problem (same objective, same step
    rule: the same loss after the same steps), and the closed loop from that plan ends at the optimum's exits."""
    steps = int(nominal.max_steps)
    start = _recipe_actions(nominal, steps)
    opt_cfg = OptimumConfig(iterations=80)
    actions, losses = optimise(ENV, nominal, KEYS, start, opt_cfg)
    cfg = MpcConfig(horizon=steps, iterations=80)
    planner = Planner(ENV, nominal, cfg)
    state0 = _env_state_after(nominal, KEYS[0], [])
    plan, best, _ = jax.jit(planner.solve)(planner.bar_from_env(state0), start)
    assert float(best) == pytest.approx(float(losses["final_loss"][0]), rel=0.02, abs=2e-3)
    # The open-loop optimum's loss of the MPC's plan (the episode's objective): as good as its own.
    loss = jax.jit(episode_loss(ENV, nominal, opt_cfg))  # one compiled call, not the reset op by op
    assert float(loss(plan, KEYS[0])) <= float(losses["final_loss"][0]) * 1.05 + 2e-3
    # Closed loop: re-planned every period (one step each, warm-started), from the first plan.
    closed = run_episodes(ENV, nominal, ctl.mpc(ENV, nominal, dataclasses.replace(cfg, iterations=1),
                                                initial_plan=plan), KEYS)
    optimum = run_episodes(ENV, nominal, ctl.schedule(actions), KEYS)
    np.testing.assert_allclose(closed["exit_temperature"], optimum["exit_temperature"], atol=1.0)
    m = metrics(closed, ENV.spec)
    assert m["fraction_desired"] == 1.0 and m["mean_abs_error"] < 0.5
    assert float(losses["initial_loss"][0]) > 2.0 * float(best)  # the recipe's start was not already the optimum


def test_warm_start_converges_in_fewer_iterations(nominal):
    """Mid-bar: from the previous period's plan shifted by one period, the solve gets within 1 % of the best
    cost found in fewer Adam steps than from the recipe."""
    params = ENV.default_params("held-out")
    key = episode_keys(jax.random.PRNGKey(11), 1)[0]
    cfg = MpcConfig(horizon=24, iterations=40)
    planner = Planner(ENV, params, cfg)
    solve = jax.jit(planner.solve)
    t = 110  # the bar's head is past the shear: pieces are cut within the horizon
    recipe = planner.initial_plan()
    before = _env_state_after(params, key, recipe[:1].repeat(t - 1, 0))
    previous, _, _ = solve(planner.bar_from_env(before), recipe)
    now = _env_state_after(params, key, recipe[:1].repeat(t - 1, 0).tolist() + [previous[0]])
    bar = planner.bar_from_env(now)
    _, best_warm, warm = solve(bar, planner.shift(previous))
    _, best_cold, cold = solve(bar, recipe)
    warm, cold = np.asarray(warm), np.asarray(cold)
    best = min(float(best_warm), float(best_cold))
    tol = best + 0.01 * (cold[0] - best)
    first = lambda hist: int(np.argmax(np.minimum.accumulate(hist) <= tol)) if np.any(hist <= tol) else len(hist)  # noqa: E731
    assert cold[0] > warm[0]
    assert first(warm) < first(cold), (first(warm), first(cold))


def test_the_limit_holds_on_hot_stock_that_tempts_it():
    """Stock at 150 C and an exit target of 1098 C: a bar leaves the last zone a few K hotter than it reaches the
    shear, so exits at the target take elements above 1100 C.  The MPC presses against the limit instead: every
    element at most 1100 C, within a few K of it, and the exits below the target (the price of the limit)."""
    hot = ENV.default_params(Scenario.fixed(bar_temperature=150.0), target=1098.0)
    keys = episode_keys(jax.random.PRNGKey(5), 1)
    held = run_episodes(ENV, hot, ctl.mpc(ENV, hot, MpcConfig(horizon=12, iterations=5)), keys)
    limit = ENV.spec.max_temperature
    peak, exits = float(held["peak_temperature"][0]), held["exit_temperature"][0]
    assert limit - 8.0 < peak <= limit, peak
    assert np.all(np.isfinite(exits)) and np.mean(exits) < 1098.0 - 1.0, np.mean(exits)


def test_robust_members_are_drawn_around_the_nominal_twin(nominal):
    planner = Planner(ENV, nominal, MpcConfig(horizon=4, iterations=1, members=3))
    eff = np.asarray(planner.members.efficiency_above_curie)
    assert eff.shape[0] == 3
    np.testing.assert_array_equal(eff[0], np.asarray(nominal.estimator.line.efficiency_above_curie))
    ratio = eff[1:] / eff[0]
    assert np.all((ratio >= 0.97 - 1e-6) & (ratio <= 1.03 + 1e-6)) and np.any(np.abs(ratio - 1) > 1e-4)


@pytest.mark.parametrize("field, value", [("horizon", 0), ("iterations", -1), ("members", 0),
                                          ("learning_rate", 0.0), ("constraint_margin", -1.0)])
def test_bad_mpc_settings_are_refused_before_compiling(nominal, count_compiles, field, value):
    with count_compiles() as seen, pytest.raises(ValueError, match=f"MpcConfig.{field} must be"):
        ctl.mpc(ENV, nominal, MpcConfig(**{field: value}))
    assert seen.compiled == []


def test_the_estimate_is_refused_on_an_env_without_an_estimator(nominal):
    with pytest.raises(ValueError, match="observation 'estimated'"):
        ctl.mpc(ENV, nominal, MpcConfig(horizon=4, iterations=1), estimated=True)


@pytest.mark.parametrize("field, value", [("mpc_horizon", 0), ("mpc_iterations", -3), ("mpc_members", 1),
                                          ("mpc_episodes", -1)])
def test_bad_evaluation_mpc_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"evaluation {field} must be"):
        EvalConfig(mpc=True, **{field: value}).validate()


def test_the_deployed_call_gives_powers_within_bounds_and_carries_the_plan(nominal):
    planner = Planner(ENV, nominal, MpcConfig(horizon=6, iterations=2))
    next_powers = planner.compiled()
    n = ENV.config.line.n_segments
    # A bar under zones 4-5 (its head 1 m before the shear), 30 K colder than the target there.
    bar = Planner.measured(np.full(n, 1040.0), np.ones(n, bool), tail=25.0, time_s=650.0, in_hold=False, hold_time=0.0)
    plan = planner.initial_plan()
    powers, plan2, _ = next_powers(bar, plan)
    p_max = np.asarray(ENV.controlled_power(nominal.line.zone_max_power))
    assert powers.shape == (ENV.num_actions,) and np.all((np.asarray(powers) >= 0) & (np.asarray(powers) <= p_max))
    assert plan2.shape == plan.shape and not np.allclose(plan2, plan)
    # Too cold: the planner asks for more than the recipe in the last zone.
    assert float(powers[-1]) > float(ENV.config.plant.recipe_power[-1])


def test_the_planner_follows_another_line_file():
    """tests/data/lines/four_zones.toml (two controlled zones): one action per controlled zone, the robust
    members drawn, the powers within that line's bounds."""
    from pathlib import Path

    from jaxforge.experiment import Experiment, build_env

    four = str(Path(__file__).parent / "data" / "lines" / "four_zones.toml")
    env, params = build_env(Experiment().replace(line=dict(file=four, segments=6), env=dict(scenario="nominal")))
    planner = Planner(env, params, MpcConfig(horizon=4, iterations=2, members=2))
    n = env.config.line.n_segments
    bar = Planner.measured(np.full(n, 1000.0), np.ones(n, bool), tail=float(params.line.line_length) - 4.5,
                           time_s=600.0, in_hold=False, hold_time=0.0)
    powers, plan, _ = planner.compiled()(bar, planner.initial_plan())
    p_max = np.asarray(env.controlled_power(params.line.zone_max_power))
    assert powers.shape == (2,) and plan.shape == (4, 2)
    assert np.all((np.asarray(powers) >= 0) & (np.asarray(powers) <= p_max))


def test_the_results_table_reproduces_the_mpc_rows_flags():
    from jaxforge.evaluate.table import _eval_flags

    cfg = EvalConfig(mpc=True, mpc_robust=True, mpc_iterations=3, mpc_robust_episodes=200)
    settings = {"mpc": {name: dataclasses.asdict(c) for name, c in cfg.mpc_configs()},
                "mpc_episodes": {name: cfg.mpc_row_episodes(name) for name, _ in cfg.mpc_configs()}}
    flags = _eval_flags({"episodes": 1000, "settings": settings})
    assert flags.split() == ["--mpc", "--mpc-robust", "--mpc-robust-episodes", "200", "--mpc-iterations", "3"]


def test_the_planner_on_a_radial_line_starts_from_the_bars_rings(tmp_path):
    """On a radial twin the planner starts from every ring of the bar (the surface alone is no start: the core
    lags it and the hottest ring lies under it): its horizon cost of the recipe equals the env's own objective
    over the same periods, a surface-only bar is refused naming the rings, and a period's solve improves on the
    recipe."""
    from test_radial import _radial_line

    from jaxforge.env import episode_objective
    from jaxforge.env.heating import OBJECTIVE_TERMS
    from jaxforge.twin import line_config

    plant = _radial_line(tmp_path, 4)
    env = wrap(HeatingEnv(EnvConfig(line=line_config(plant, n_segments=8), plant=plant)))
    params = env.default_params("nominal")
    planner = Planner(env, params, MpcConfig(horizon=12, iterations=5))
    reset = jax.jit(lambda k: env.reset(k, params)[1])
    step = jax.jit(lambda k, s, a: env.step_env(k, s, a, params)[1])
    recipe = planner.initial_plan()
    key = jax.random.PRNGKey(0)
    state = reset(key)
    for _ in range(int(params.max_steps) - 32):  # the first pieces are cut within the horizon from here
        state = step(key, state, recipe[0])
    bar = planner.bar_from_env(state)
    assert bar.temperature.shape == (8, 4)
    rings = np.asarray(bar.temperature)
    assert np.min(rings[:, -1] - rings[:, 0]) > 50.0  # the core behind the surface: the rings matter
    # The horizon cost of the recipe from the bar's rings is the env's objective over those periods (no terminal
    # term: it is the planner's own).  Started from the surface alone it would be a hotter core (checked: 4.0
    # against 5.0 here).
    terms, s = [0.0, 0.0, 0.0], state
    objective = jax.jit(lambda a, b: env.objective_terms(a, b, params))
    for a in recipe:
        new = step(key, s, a)
        terms = [t + float(objective(s, new)[k]) for t, k in zip(terms, OBJECTIVE_TERMS)]
        s = new
    want = float(episode_objective(*terms, overheat_weight=planner.cfg.overheat_weight))
    exact = Planner(env, params, dataclasses.replace(planner.cfg, terminal_weight=0.0))
    track, _ = jax.jit(exact.member_cost)(recipe, jax.tree.map(lambda x: x[0], exact.members), exact.upstream[0],
                                          bar)
    assert want > 1.0 and float(track) == pytest.approx(want, rel=1e-3)
    with pytest.raises(ValueError, match=r"shape \(8, 4\).*n_radial = 4"):
        planner.cost(recipe, bar.replace(temperature=bar.temperature[:, -1]))
    # One period's solve from there: a plan within the power bounds, cheaper than the recipe's.
    action, _, best = jax.jit(planner.act)(bar, recipe)
    assert np.all(np.abs(np.asarray(action)) <= 1.0) and float(best) < float(jax.jit(planner.cost)(recipe, bar))


# ------------------------------------------------------------------------------------------ production
def _production(max_steps=60, stop_interval=120.0, stop_duration=(30.0, 200.0), **env_config):
    from jaxforge.env import core_env
    from jaxforge.twin import default_line, line_config

    plant = dataclasses.replace(default_line(), stop_interval=stop_interval, stop_duration=stop_duration)
    cfg = EnvConfig(line=line_config(plant, n_segments=8), mode="production", plant=plant, **env_config)
    env = wrap(core_env(cfg))
    return env, env.default_params("nominal", max_steps=max_steps)


def test_the_shift_planner_cost_is_the_envs_objective_over_every_bar():
    """On the nominal line (the planner's twin is the plant) the horizon's tracking cost of a schedule, without
    the terminal term, equals the production env's own objective over the same periods: every bar in the heater,
    the pieces cut at the shear and a slot refilled within the horizon (the run lasts long enough for one)."""
    from jaxforge.control import ShiftPlanner
    from jaxforge.env import episode_objective
    from jaxforge.env.heating import OBJECTIVE_TERMS

    env, params = _production()
    core = env.unwrapped
    planner = ShiftPlanner(env, params, MpcConfig(horizon=30, iterations=1, terminal_weight=0.0))
    _, state = core.reset(jax.random.PRNGKey(5), params)
    state = core.without_stops(state)
    recipe = planner.initial_plan()
    actions = recipe + 0.2 * jnp.sin(jnp.arange(30.0))[:, None] * jnp.asarray([1.0, -1.0, 0.5])

    def env_objective(state):
        def body(carry, a):
            s, sums, cut = carry
            _, s2, _, _, _, info = core.step(jax.random.PRNGKey(0), s, a, params)
            emptied = jnp.any(jnp.all(s2.line.sheared, axis=-1) & ~jnp.all(s.line.sheared, axis=-1))
            return (s2, tuple(t + info[k] for t, k in zip(sums, OBJECTIVE_TERMS)), cut | emptied), None

        zero = jnp.asarray(0.0, jnp.float32)
        (_, sums, emptied), _ = jax.lax.scan(body, (state, (zero, zero, zero), jnp.asarray(False)), actions)
        return episode_objective(*sums, overheat_weight=planner.cfg.overheat_weight), sums[1], emptied

    want, pieces, emptied = jax.jit(env_objective)(state)
    track, growth = jax.jit(planner.member_cost)(actions, jax.tree.map(lambda x: x[0], planner.members),
                                                 planner.upstream[0], planner.line_from_env(state))
    assert float(pieces) >= 8 and bool(emptied)  # a whole bar cut within the horizon, its slot refilled
    assert float(track) == pytest.approx(float(want), rel=1e-4, abs=1e-5)
    assert float(growth) == 0.0  # far below the limit at these powers


def test_the_shift_planner_does_not_read_how_long_a_stop_lasts():
    """Two shifts alike but for how long the stop under way will last (the env's draws): the MPC's action is the
    same; a stop 60 s further on (where the strokes have taken the bars) gives another (the comparison can see
    a difference)."""
    env, params = _production()
    core = env.unwrapped
    _, state = core.reset(jax.random.PRNGKey(2), params)
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    state = state.replace(params=state.params.replace(hold_start=f32(0.0), hold_duration=f32(100.0)))
    step = jax.jit(lambda s: core.step(jax.random.PRNGKey(0), s, jnp.zeros(3), params)[1])
    for _ in range(4):
        state = step(state)
    assert int(state.line.mode) != 0  # stopped
    longer = state.replace(params=state.params.replace(hold_duration=f32(1500.0)),
                           production=state.production.replace(
                               stop_duration=state.production.stop_duration.at[:].set(1500.0)))
    mpc = ctl.mpc(env, params, MpcConfig(horizon=6, iterations=3))
    act = jax.jit(lambda s: mpc.act(mpc.params, mpc.init(mpc.params, s), None, s, jax.random.PRNGKey(0))[0])
    a, b = np.asarray(act(state)), np.asarray(act(longer))
    np.testing.assert_array_equal(a, b)
    later = state
    for _ in range(12):
        later = step(later)
    assert int(later.line.mode) != 0 and not np.array_equal(np.asarray(act(later)), a)


def test_the_mpc_on_shifts_keeps_every_piece_closer_than_the_recipe():
    """Closed loop on two short shifts with stops (every controller on the same ones, the line's interlock on every
    zone as in an experiment: a warm-hold stroke takes pieces back under zone 2, which no controlled zone can
    cool): the MPC over every bar in the heater puts the pieces closer to 1070 C than the recipe, every one in
    the required window and none above the limit."""
    from jaxforge.evaluate.shifts import run_shifts, shift_metrics

    env, params = _production(max_steps=80, stop_interval=100.0, stop_duration=(30.0, 120.0), safety_filter="on",
                              safety_zones="all")
    keys = episode_keys(jax.random.PRNGKey(11), 2)
    recipe_w = env.controlled_power(jnp.asarray(env.config.plant.recipe_power, jnp.float32))
    rows = {}
    for c in (ctl.recipe(env, params, recipe_w, 0.15e6), ctl.mpc(env, params, MpcConfig(horizon=8, iterations=3))):
        rows[c.name] = shift_metrics(run_shifts(env, params, c, keys), env.spec)
    m, r = rows["mpc"], rows["recipe"]
    assert m["pieces"] == r["pieces"] > 0 and m["pieces_stop"] > 0  # the same bars through the same stops
    assert m["stops_per_shift"] >= 1
    assert m["mean_abs_error"] < 0.7 * r["mean_abs_error"]
    assert m["shifts_overheated"] == 0 and m["fraction_required"] == 1.0


def test_the_shift_planner_starts_from_the_tracker_and_holds_a_still_line_at_rest():
    """From the bar tracker (what the line measures): every live piece in the heater at or above the twin's own
    temperature (the tracker is an upper bound), matched bar by bar; and a line stopped without its strokes
    ("stopped", ``MeasuredLine.still``) stays at rest in the planner's model, where a warm hold moves the bars."""
    from jaxforge.control import ShiftPlanner
    from jaxforge.twin import WARM_HOLD

    env, params = _production(observation="tracked")
    core = env.unwrapped
    planner = ShiftPlanner(env, params, MpcConfig(horizon=4, iterations=2))
    _, state = jax.jit(core.reset)(jax.random.PRNGKey(4), params)
    step = jax.jit(lambda s: core.step(jax.random.PRNGKey(0), s, jnp.zeros(3), params)[1])
    for _ in range(6):
        state = step(state)
    line = planner.line_from_tracker(state)
    serial = np.asarray(state.extras["tracker"].serial)
    bars = np.asarray(state.production.bar_number)
    truth = np.asarray(core.line.temperature(state.params, state.line))
    centres = np.asarray(core.line.segment_centres(state.params, state.line.tail))
    checked = 0
    for j, s in enumerate(serial):
        (i,) = np.flatnonzero(bars == s)
        live = ~np.asarray(state.line.sheared)[i] & (centres[i] >= 0.0)
        assert np.all(np.asarray(line.temperature)[j][live] >= truth[i][live] - 0.01)  # to float32 rounding
        checked += int(live.sum())
    assert checked > 20
    member = jax.tree.map(lambda x: x[0], planner.members)
    zone_power = jnp.asarray(env.config.plant.recipe_power, jnp.float32)

    def tails_after(still):
        held = line.replace(mode=jnp.asarray(WARM_HOLD, jnp.int32), mode_time=jnp.asarray(0.0),
                            still=jnp.asarray(still))
        lp = planner._model_params(member, held)
        return np.asarray(planner.model.step(lp, planner._line_state(lp, held), zone_power)[0].tail)

    np.testing.assert_array_equal(tails_after(True), np.asarray(line.tail))
    assert not np.allclose(tails_after(False), np.asarray(line.tail))
    power, plan, _ = planner.compiled()(line, planner.initial_plan())
    assert np.all(np.isfinite(np.asarray(power))) and plan.shape == (4, 3)
