"""The predictive safety filter (jaxforge.env.wrappers: SafetyFilter, safe_zone_power, safe_setpoints)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_leaves_close

from jaxforge.env import EnvConfig, HeatingEnv, Scenario, wrap
from jaxforge.env.scenarios import SCENARIOS, Uncertainty
from jaxforge.env.wrappers import (controlled_zone_bounds, predicted_peaks, safe_action, safe_setpoints,
                                   safe_zone_power, worst_case_line)
from jaxforge.twin import LineConfig

SEGMENTS = 20


def make(safety_filter="on", **kw):
    return wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=SEGMENTS), safety_filter=safety_filter, **kw)))


_RUNS = {}


def episodes(env, params, action, n_envs, seed=0):
    """Whole episodes at a constant action (no auto-reset): the per-step info, axes (step, env).  Compiled once
    per env and size (params and action are arguments)."""
    n_steps = int(params.max_steps)
    key = (id(env), n_envs, n_steps)
    if key not in _RUNS:
        def run(keys, params, action, k_run):
            _, state = jax.vmap(env.reset, (0, None))(keys, params)

            def body(s, k):
                _, s, _, _, _, info = jax.vmap(env.step_env, (0, 0, None, None))(jax.random.split(k, n_envs), s,
                                                                                 action, params)
                return s, {k_: info[k_] for k_ in ("peak_temperature", "zone_power", "filter_active",
                                                   "filter_power_cut", "power_fault", "pieces",
                                                   "exit_temperature")}
            return jax.lax.scan(body, state, jax.random.split(k_run, n_steps))[1]
        _RUNS[key] = jax.jit(run)
    out = _RUNS[key](jax.random.split(jax.random.PRNGKey(seed), n_envs), params, jnp.asarray(action, jnp.float32),
                     jax.random.PRNGKey(seed + 1))
    return jax.tree.map(np.asarray, out)


# Plants at the hottest corner of the ranges the filter is told, with the stock at its warmest, and one at the
# opposite corner: the truth anywhere inside what the filter was given.
CORNER = ("diameter_scale", "cp_scale", "efficiency_scale", "emissivity", "ambient_temperature",
          "upstream_power_scale", "bar_temperature")
HOTTEST = (0, 0, 1, 0, 1, 1, 1)  # which end of each range heats the bar most


def corner(scenario, hot=True):
    return {k: float(getattr(SCENARIOS[scenario], k)[end if hot else 1 - end]) for k, end in zip(CORNER, HOTTEST)}


def test_the_filter_holds_every_element_below_the_limit_under_all_zones_at_maximum():
    env, off = make(), make("off")
    full = jnp.ones(env.num_actions)
    for scenario, hot in (("train", True), ("held-out", True), ("held-out", False)):
        told = Uncertainty.from_scenario(SCENARIOS[scenario])
        params = env.default_params(Scenario.fixed(**corner(scenario, hot)), safety_uncertainty=told)
        limit = env.spec.max_temperature - float(params.safety_margin)
        info = episodes(env, params, full, 2)
        # What no action can prevent: the fixed zones alone (the controlled ones at 0 W, no filter).
        unavoidable = episodes(off, params, -full, 2)["peak_temperature"].max()
        peak = info["peak_temperature"].max()
        assert peak <= max(limit, unavoidable) + 1e-3, (scenario, hot, peak, unavoidable)
        if scenario == "train":  # the training corner is controllable: the limit holds outright
            assert unavoidable < limit and peak <= limit + 1e-3
        if hot:  # without the filter the same episode overheats; with it the zones are cut
            assert episodes(off, params, full, 2)["peak_temperature"].max() > 1100.0
            assert info["filter_active"].any() and (info["filter_power_cut"] >= 0).all()
        assert not info["power_fault"].any()  # a filtered action is not the controller's fault
        assert info["pieces"][-1].min() == SEGMENTS  # the bar still leaves the line
    # Random plants drawn from the held-out ranges, the filter told the held-out ranges.
    params = env.default_params("held-out")
    info = episodes(env, params, full, 16, seed=5)
    unavoidable = episodes(off, params, -full, 16, seed=5)["peak_temperature"].max(axis=0)
    limit = env.spec.max_temperature - float(params.safety_margin)
    assert np.all(info["peak_temperature"].max(axis=0) <= np.maximum(limit, unavoidable) + 1e-3)
    # And within reach of the required window: no element under a controlled zone above its top plus
    # ``window_margin`` (3 K), so no piece leaves the shear above it; with the limit alone (``inf``) the same
    # episodes shear pieces up to 1092.7 C.
    top = env.spec.required_high
    assert np.nanmax(info["exit_temperature"]) <= top, np.nanmax(info["exit_temperature"])
    wide = episodes(env, params.replace(window_margin=jnp.asarray(np.inf, jnp.float32)), full, 16, seed=5)
    assert np.nanmax(wide["exit_temperature"]) > top + 1.0
    assert np.all(wide["peak_temperature"].max(axis=0) <= np.maximum(limit, unavoidable) + 1e-3)


def test_the_interlock_on_the_fixed_zones_holds_what_the_controlled_zones_cannot():
    """safety_zones="all": a bar the fixed zones alone take over the limit (the held-out hot corner, zone 2 at
    110 % of its recipe) stays at or below it, whatever the controlled zones do; the episode's converter factor
    comes back after each step, and the bar still leaves the line."""
    env, controlled, off = make(safety_zones="all"), make(), make("off")
    told = Uncertainty.from_scenario(SCENARIOS["held-out"])
    params = env.default_params(Scenario.fixed(**corner("held-out")), safety_uncertainty=told)
    params = params.replace(production_power=params.production_power * jnp.asarray([1.0, 1.1]))
    limit = env.spec.max_temperature - float(params.safety_margin)
    full = jnp.ones(env.num_actions)
    unavoidable = episodes(off, params, -full, 2)["peak_temperature"].max()
    assert unavoidable > 1100.0  # the fixed zones alone overheat this bar
    assert episodes(controlled, params, full, 2)["peak_temperature"].max() > limit  # the controlled filter cannot
    for action in (full, -full):
        info = episodes(env, params, action, 2)
        assert info["peak_temperature"].max() <= limit + 1e-3
        assert info["pieces"][-1].min() == SEGMENTS
    _, state = env.reset(jax.random.PRNGKey(0), params)
    _, after, *_ = env.step_env(jax.random.PRNGKey(1), state, full, params)
    np.testing.assert_array_equal(after.upstream_scale, state.upstream_scale)
    with pytest.raises(ValueError, match=r"EnvConfig.safety_zones must be one of \('controlled', 'all', 'fixed'\)"):
        make(safety_zones="fixd")


def test_the_filter_leaves_safe_actions_unchanged_bit_for_bit():
    env, off = make(), make("off")
    params = env.default_params("train")
    recipe = env.power_to_action(env.controlled_power(jnp.asarray(env.config.plant.recipe_power)), params)
    on_info, off_info = episodes(env, params, recipe, 4), episodes(off, params, recipe, 4)
    assert not on_info["filter_active"].any() and not on_info["filter_power_cut"].any()
    np.testing.assert_array_equal(on_info["zone_power"], off_info["zone_power"])
    np.testing.assert_array_equal(on_info["peak_temperature"], off_info["peak_temperature"])


def test_safe_zone_power_returns_the_largest_safe_fraction_below_the_request():
    env = make()
    # The limit alone (no top at the required window's plus a margin: the first test holds that one), the same
    # limit in the env's filter, the edge's and ``safe_zone_power`` called here.
    params = env.default_params("nominal", window_margin=float("inf"))
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(lambda s, a: env.step_env(jax.random.PRNGKey(1), s, a, params))
    full = jnp.ones(env.num_actions)
    for _ in range(int(params.max_steps)):  # to the first period the filter reduces a zone at full power
        stepped = step(state, full)
        if np.any(stepped[-1]["filter_active"]):
            break
        state = stepped[1]
    lp, ls = state.params, state.line
    lp_worst = worst_case_line(lp, params.line, params.safety_uncertainty)
    lo, hi = controlled_zone_bounds(env, params.line)
    limit = env.spec.max_temperature - float(params.safety_margin)
    temperature = env.line.temperature(lp, ls)
    request = env.zone_powers(state, params, env.controlled_power(params.line.zone_max_power))
    ctrl = env.config.controlled
    # Everything below compiled (op by op it would compile a few hundred one-primitive programs).
    filter_at = jax.jit(lambda t, p, iterations: safe_zone_power(env.line, lp_worst, ls, t, p, ctrl, lo, hi, limit,
                                                                 iterations), static_argnums=2)
    hottest_peak = jax.jit(lambda p: jnp.max(jnp.where(ls.sheared, -jnp.inf,
                                                       predicted_peaks(env.line, lp_worst, ls, temperature, p)[0])))
    for iterations in (1, 3):
        power, scale, flagged = filter_at(temperature, request, iterations)
        power, scale, flagged = np.asarray(power), np.asarray(scale), np.asarray(flagged)
        assert flagged.any() and np.all((scale >= 0) & (scale <= 1)) and np.all(scale[~flagged] == 1.0)
        asked = np.asarray(request)
        assert np.all(power <= asked) and np.all(power[list(ctrl)][flagged] < asked[list(ctrl)][flagged])
        assert float(hottest_peak(jnp.asarray(power))) <= limit + 1e-3
        # Close to the largest safe fraction, found here by a dense scan of the reduced zone's power.
        z = int(np.flatnonzero(flagged)[0])
        grid = jnp.linspace(0.0, 1.0, 101)
        peaks = jax.vmap(lambda f: hottest_peak(jnp.asarray(power).at[ctrl[z]].set(f * request[ctrl[z]])))(grid)
        best = np.asarray(grid)[np.asarray(peaks) <= limit].max()
        assert scale[z] <= best + 0.01
        assert scale[z] >= best - (0.12 if iterations == 1 else 0.03), (iterations, scale[z], best)
    # What the edge controller calls, on the same bar as measured values, gives the env's filtered powers.
    action_safe, flagged_env, _ = jax.jit(lambda s: safe_action(env, s, full, params))(state)
    power_env, _ = env.action_to_power(action_safe, params)
    power_edge, flagged_edge = jax.jit(lambda t, present, tail, time_s: safe_setpoints(
        env, params, env.controlled_power(params.line.zone_max_power), t, present, tail, time_s, False, 0.0))(
        temperature[0], ~ls.sheared[0], ls.tail[0], ls.time)
    np.testing.assert_array_equal(np.asarray(flagged_edge), np.asarray(flagged_env))
    np.testing.assert_allclose(np.asarray(power_edge), np.asarray(power_env), rtol=1e-3, atol=50.0)
    # A safe request comes back exactly.
    safe = env.zone_powers(state, params, jnp.zeros(env.num_actions))
    power, scale, flagged = filter_at(temperature, safe, 1)
    assert not np.asarray(flagged).any()
    np.testing.assert_array_equal(np.asarray(power), np.asarray(safe))
    # Batched (the predictions run for a whole batch or are skipped for it): every env gets what it gets alone,
    # in a batch with flagged envs, in one with none, and through nested vmaps.
    def filtered(t, p):
        return safe_zone_power(env.line, lp_worst, ls, t, p, ctrl, lo, hi, limit)

    one = jax.jit(filtered)

    def alone(requests):
        return [np.stack([np.asarray(one(temperature, r)[i]) for r in requests]) for i in range(3)]

    mixed, cool = jnp.stack([request, safe, request, safe]), jnp.stack([safe] * 4)
    for requests in (mixed, cool):
        for got, want in zip(jax.jit(jax.vmap(filtered, (None, 0)))(temperature, requests), alone(requests)):
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6)
    nested = jax.jit(jax.vmap(jax.vmap(filtered, (None, 0)), (None, 0)))(temperature, mixed.reshape(2, 2, -1))
    for got, want in zip(nested, alone(mixed)):
        np.testing.assert_allclose(np.asarray(got).reshape(want.shape), want, rtol=1e-6)
    # Reverse mode (fine-tuning through the twin differentiates the filter, vmapped over its envs): the gradient
    # of the applied powers is the plain filter's, whose check always runs, in a batch with flagged envs and in
    # one without.  (Unbatched, the edge controller's form, is never differentiated.)
    from jaxforge.env.wrappers import _filter_inputs, _filter_rounds, _may_pass_limit

    def plain(t, p):
        ops, static, c0 = _filter_inputs(env.line, lp_worst, ls, t, p, ctrl, lo, hi, limit)
        c = _filter_rounds(static, ops, c0, 0, static["n_rounds"])
        c = jax.tree.map(lambda a, b: jnp.where(_may_pass_limit(env.line, ops), a, b), c, c0)
        idx = jnp.asarray(ctrl)
        return p.at[idx].set(jnp.where(c["flagged"], p[idx] * c["scale"], p[idx]))

    weights = jnp.linspace(1.0, 2.0, request.shape[0])
    grad = jax.jit(jax.vmap(jax.grad(lambda t, p: jnp.sum(filtered(t, p)[0] * weights), argnums=(0, 1)),
                            (None, 0)))
    grad_plain = jax.jit(jax.vmap(jax.grad(lambda t, p: jnp.sum(plain(t, p) * weights), argnums=(0, 1)),
                                  (None, 0)))
    for requests in (mixed, cool):
        got, want = grad(temperature, requests), grad_plain(temperature, requests)
        assert np.any(np.asarray(got[1]) != 0)
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-9)


def test_bad_filter_settings_are_rejected_with_the_field_named():
    with pytest.raises(ValueError, match="safety_filter"):
        EnvConfig(safety_filter="maybe")
    with pytest.raises(ValueError, match="safety_iterations"):
        EnvConfig(safety_iterations=0)
    with pytest.raises(ValueError, match="Uncertainty.efficiency_scale"):
        Uncertainty.ranges(efficiency_scale=(1.1, 0.9))
    with pytest.raises(ValueError, match="safety_margin"):
        make().default_params(safety_margin=-1.0)
    from jaxforge.experiment import Experiment
    with pytest.raises(ValueError, match="safety_margin"):
        Experiment().replace(env=dict(safety_margin=500.0)).validate()
    with pytest.raises(ValueError, match="safety_filter"):
        Experiment().replace(env=dict(safety_filter="sometimes")).validate()
    with pytest.raises(ValueError, match=r"window_margin must be in \[0, 200\] K or inf"):
        make().default_params(window_margin=-1.0)
    with pytest.raises(ValueError, match=r"window_margin must be in \[0, 200\] K or inf"):
        Experiment().replace(env=dict(window_margin=float("nan"))).validate()
    assert float(make().default_params(window_margin=float("inf")).window_margin) == float("inf")  # off


def test_the_bound_that_skips_the_check_never_skips_a_period_the_check_flags():
    # The filter runs its twin check only where a bound without the twin says an element could pass the limit
    # (wrappers.peak_bound): along whole episodes at full power and at the recipe, at the hottest corner, every
    # live element's predicted peak is at or below its bound, every period the check flags (any zone, the
    # fixed ones too) has the bound saying so, and the bound lets some periods go unchecked.
    from jaxforge.env.wrappers import _filter_inputs, _filter_rounds, _may_pass_limit, peak_bound
    env = make("off")
    params = env.default_params("held-out")
    cpz = env.config.line.coils_per_zone
    lo, hi = params.line.coil_start[::cpz], params.line.coil_end[cpz - 1::cpz]
    limit = env.spec.max_temperature - params.safety_margin
    recipe = env.power_to_action(env.controlled_power(jnp.asarray(env.config.plant.recipe_power)), params)

    def period(state, action):
        lp_worst = worst_case_line(state.params, params.line, params.safety_uncertainty)
        zone_power = env.zone_powers(state, params, env.action_to_power(action, params)[0])
        ops, static, c0 = _filter_inputs(env.line, lp_worst, state.line,
                                         env.line.temperature(state.params, state.line), zone_power,
                                         tuple(range(env.config.plant.n_zones)), lo, hi, limit)
        checked = _filter_rounds(static, ops, c0, 0, 1)
        above = jnp.where(state.line.sheared, -jnp.inf, checked["peak_hi"] - peak_bound(env.line, ops)[0])
        return _may_pass_limit(env.line, ops), jnp.any(checked["flagged"]), jnp.max(above)

    @jax.jit
    def run(keys, action):
        _, state = jax.vmap(env.reset, (0, None))(keys, params)

        def body(s, k):
            out = jax.vmap(period, (0, None))(s, action)
            _, s, *_ = jax.vmap(env.step_env, (0, 0, None, None))(jax.random.split(k, keys.shape[0]), s, action,
                                                                  params)
            return s, out
        return jax.lax.scan(body, state, jax.random.split(keys[0], int(params.max_steps)))[1]

    # The share of env-periods it lets go unchecked: 0.773 at full power and 0.967 at the recipe (the bound with
    # every watt at the higher efficiency and no loss, before its second and third passes: 0.756 and 0.952).
    keys = jax.random.split(jax.random.PRNGKey(4), 16)
    for action, skipped in ((jnp.ones(env.num_actions), 0.76), (recipe, 0.96)):
        needed, flagged, above = (np.asarray(x) for x in run(keys, jnp.asarray(action, jnp.float32)))
        assert above.max() <= 1e-3 and flagged.any() and not (flagged & ~needed).any()
        assert (~needed).mean() > skipped, (~needed).mean()


def test_a_large_batch_runs_the_predictions_on_the_few_envs_that_need_them_with_the_same_result(monkeypatch):
    # In a batch of at least FILTER_FEW_FROM envs, at most FILTER_FEW of which need the filter's predictions,
    # they run on those envs alone (gathered, scattered back): the step equals the one-cond path's, with 0, 1,
    # FILTER_FEW and more envs needing them, the filter cutting power in the hot ones.
    from jaxforge.env import wrappers
    env = make()
    params = env.default_params("held-out")
    n = 8
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    full = jnp.ones(env.num_actions, jnp.float32)

    def compiled(few_from, few):
        monkeypatch.setattr(wrappers, "FILTER_FEW_FROM", few_from)
        monkeypatch.setattr(wrappers, "FILTER_FEW", few)
        return jax.jit(jax.vmap(lambda k, s: env.step_env(k, s, full, params)))  # traced at its first call

    def active(info):  # (n,) whether the filter cut a zone of each env
        return np.asarray(info["filter_active"]).reshape(n, -1).any(-1)

    _, cold = jax.jit(jax.vmap(env.reset, (0, None)))(keys, params)
    one_cond = compiled(10**9, 2)
    hot, cut = cold, None
    for _ in range(int(params.max_steps)):  # full power until the filter cuts in every env
        _, nxt, _, _, _, info = one_cond(keys, hot)
        if active(info).all():
            cut = np.asarray(info["filter_power_cut"]).reshape(n, -1).sum(-1)
            break
        hot = nxt
    assert cut is not None and (cut > 0).all()
    gathered = compiled(4, 2)
    for n_hot in (0, 1, 2, 3, n):
        batch = jax.tree.map(lambda c, h, k=n_hot: c.at[:k].set(h[:k]), cold, hot)
        a, b = one_cond(keys, batch), gathered(keys, batch)
        np.testing.assert_array_equal(active(b[-1]), np.arange(n) < n_hot)
        # To rounding: the search's trials in a program of 2 envs round differently (a cut 5e-6 apart).
        assert_leaves_close(a, b, 2e-5)
