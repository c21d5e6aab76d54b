"""The bar tracker of continuous production (jaxforge.estimate.tracking) and the safety filter on it
(EnvConfig.safety_state = "tracked"): every bar where the line says, every piece it has seen bounded from above,
and the configuration refused where it has no meaning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import line_with_stops

from jaxforge.batching import batched_with
from jaxforge.env import EnvConfig
from jaxforge.estimate.tracking import BarTracker, tracker_params
from jaxforge.experiment import Experiment, build_env
from jaxforge.twin import HeatingLine, LineConfig

STEPS = 160


@pytest.fixture(scope="module")
def short_stops(tmp_path_factory):
    """A line whose 10-minute shifts have a stop every 150 s on average (30-200 s long: the strokes' rest too)."""
    return line_with_stops(tmp_path_factory.mktemp("line"), 600.0, (30.0, 200.0), 150.0)


def _shifts(line_file, n_shifts=4):
    """Shifts of the held-out scenario under random zone powers with the filter on the tracker: per step the true
    and the tracked temperature of every piece (matched by bar serial), which pieces are in reach of the
    controlled zones, the tails and cut pieces of both, and whether the filter acted."""
    exp = Experiment().replace(line=dict(file=line_file, segments=10),
                               env=dict(mode="production", observation="pyrometer", safety_state="tracked")).validate()
    env, params = build_env(exp, "held-out")
    core = env.unwrapped
    tracker = core.tracker
    tp = core.tracker_params(params)
    zone3 = params.line.coil_start[2 * core.config.line.coils_per_zone]
    zone2_end = params.line.coil_end[2 * core.config.line.coils_per_zone - 1]

    def record(state, info):
        tk = state.extras["tracker"]
        match = (tk.serial[:, None] == state.production.bar_number[None, :]).astype(jnp.float32)  # (tracker, env)
        tracked = jnp.einsum("ij,is->js", match, tracker.temperature(tp, tk))
        tracked_tail = jnp.einsum("ij,i->j", match, tk.line.tail)
        tracked_cut = jnp.einsum("ij,is->js", match, tk.line.sheared.astype(jnp.float32)) > 0.5
        ls = state.line
        centres = core.line.segment_centres(state.params, ls.tail)
        reach = (jnp.sum(match, 0)[:, None] > 0) & ~ls.sheared & (centres >= zone3 - 1.0)
        # Past the fixed zones' last coil: under the controlled zones alone.
        controlled = ~ls.sheared & (centres - 0.5 * core.line.segment_length(state.params) >= zone2_end)
        return dict(true=core.line.temperature(state.params, ls), tracked=tracked, reach=reach,
                    controlled=controlled,
                    tail=ls.tail, tracked_tail=tracked_tail, matched=jnp.sum(match, 0) > 0,
                    cut=ls.sheared, tracked_cut=tracked_cut, stopped=ls.mode != 0,
                    filtered=jnp.any(info["filter_active"]), peak=ls.peak_temperature)

    return _random_power_shifts(env, params, record, n_shifts)


def _random_power_shifts(env, params, record, n_shifts=4):
    """``n_shifts`` shifts of ``STEPS`` periods at random zone powers (up to full), ``record(state, info)`` of every
    step stacked over steps and shifts."""
    def shift(key):
        _, state = env.reset(key, params)

        def body(state, k):
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (env.num_actions,), minval=-0.2, maxval=1.0)
            _, state, _, _, _, info = env.step_env(k_step, state, action, params)
            return state, record(state, info)

        return jax.lax.scan(body, batched_with(state, key), jax.random.split(key, STEPS))[1]

    return jax.device_get(jax.jit(jax.vmap(shift))(jax.random.split(jax.random.PRNGKey(3), n_shifts)))


@pytest.fixture(scope="module")
def shifts(short_stops):
    return _shifts(short_stops)


def test_the_tracker_puts_every_bar_where_the_line_is(shifts):
    """Every bar the line has is in the tracker with its tail where the line's is; its cut pieces are the line's."""
    assert np.all(shifts["matched"])
    np.testing.assert_allclose(shifts["tracked_tail"], shifts["tail"], atol=1e-4)
    assert np.array_equal(shifts["tracked_cut"], shifts["cut"])


def test_the_tracker_bounds_every_piece_in_reach_of_the_controlled_zones(shifts):
    """Through stops and restarts (several per shift) under random zone powers on the held-out line's physics, no
    piece within reach of zones 3-5 is hotter than the tracker says, the bound is not the limit everywhere (it
    follows the readings), and the filter on it holds its limit."""
    assert np.mean(shifts["stopped"]) > 0.2 and np.any(np.diff(shifts["stopped"].astype(int), axis=1) < 0)
    reach = shifts["reach"]
    assert reach.sum() > 1000
    under = np.where(reach, shifts["true"] - shifts["tracked"], -np.inf)
    assert np.max(under) < 0.05, f"a piece {np.max(under):.2f} K hotter than the tracker's bound"
    over = (shifts["tracked"] - shifts["true"])[reach]
    assert np.median(over) < 5.0, f"median over-estimate {np.median(over):.1f} K"
    assert np.any(shifts["filtered"])  # random powers: the filter on the tracker acts
    # The filter keeps every element at or below 1100 C, stops and restarts inside a period included (predicted
    # with the event at each sub-step, held at the limit; the period as it goes on at the limit - 3 K).
    assert np.max(shifts["peak"]) <= 1100.0, np.max(shifts["peak"])


def _heated_past_window(true, under, stopped, top=1090.0 + 3.0):
    """Over the periods without a stop or restart and the pieces under the controlled zones at both ends: how far
    the hottest was heated past ``top`` (K: its end minus the larger of ``top`` and its start), its end temperature,
    and how many such piece-periods there are."""
    steady = np.zeros_like(stopped)
    steady[:, 1:] = stopped[:, 1:] == stopped[:, :-1]
    both = under[:, 1:] & under[:, :-1] & steady[:, 1:, None, None]  # the same slot's piece there at both ends
    heated = np.where(both, true[:, 1:] - np.maximum(true[:, :-1], top), -np.inf)
    return np.max(heated), np.max(np.where(both, true[:, 1:], -np.inf)), int(both.sum())


def test_the_filter_on_the_tracker_holds_the_controlled_zones_within_reach_of_the_window(shifts):
    """In every period in which the line neither stopped nor restarted, no piece under zones 3-5 (past zone 2's last
    coil) was heated above the required window's top plus ``EnvParams.window_margin`` (1093 C on the default line; a
    piece hotter there leaves the shear above the window): it ends the period at most there, or no hotter than it
    began it.  A period with a stop or restart inside is held at the 1100 C limit alone (above), so a piece may come
    out of one hotter, and then only cools; so may one that zone 2 (the line's interlock at 1097 C, not this filter)
    heated past 1093 C on the held-out physics.  With ``window_margin = inf`` the same shifts heat a piece under
    zones 3-5 to 1096.8 C in a steady period (3.5 K above both), and the check fails."""
    heated, hottest, n = _heated_past_window(shifts["true"], shifts["controlled"], shifts["stopped"])
    assert n > 1000
    assert heated <= 0.05, f"a piece heated to {hottest:.2f} C under the controlled zones"
    assert hottest > 1080.0  # random powers up to full: the pieces are driven up to the window's limit


def test_the_filter_on_the_twin_holds_the_controlled_zones_within_reach_of_the_window_too(short_stops):
    """The filter on the twin's own state (``safety_state = "twin"``, production's default in training) holds the
    same top under zones 3-5 as the filter on the tracker: no piece past zone 2's last coil heated above the
    required window's top plus ``window_margin`` in a period without a stop or restart, under random powers up to
    full on the held-out physics; the fixed zones' interlock stays at the limit (1100 C - 3 K).  With
    ``window_margin = inf`` (the limit alone) the same shifts heat such a piece above it."""
    def hottest_heating(window_margin):
        exp = Experiment().replace(line=dict(file=short_stops, segments=10),
                                   env=dict(mode="production", observation="pyrometer", safety_state="twin",
                                            window_margin=window_margin)).validate()
        env, params = build_env(exp, "held-out")
        core = env.unwrapped
        zone2_end = params.line.coil_end[2 * core.config.line.coils_per_zone - 1]

        def record(state, info):
            ls = state.line
            centres = core.line.segment_centres(state.params, ls.tail)
            under = ~ls.sheared & (centres - 0.5 * core.line.segment_length(state.params) >= zone2_end)
            return core.line.temperature(state.params, ls), under, ls.mode != 0, ls.peak_temperature

        true, under, stopped, peak = _random_power_shifts(env, params, record)
        heated, hottest, n = _heated_past_window(true, under, stopped)
        assert n > 1000
        return heated, hottest, np.max(peak)

    heated, hottest, peak = hottest_heating(3.0)
    assert heated <= 0.05, f"a piece heated to {hottest:.2f} C under the controlled zones"
    assert hottest > 1080.0 and peak <= 1100.0, (hottest, peak)
    heated_off, hottest_off, _ = hottest_heating(float("inf"))
    assert heated_off > 0.5, f"without the margin the same shifts reach only {hottest_off:.2f} C"


def test_a_shift_starts_bounded_and_an_edge_start_holds_no_bound_until_the_readings(short_stops):
    """A shift is production with the edge already running: its tracker starts from a bound of the shift's own
    heater (every piece of 64 held-out starts at or below it, every piece bounded).  An edge started on the same
    line holds the heater's pieces at no bound (the filter takes them at its limit) until a reading sets them;
    the bars that enter later are bounded from the hottest stock."""
    exp = Experiment().replace(line=dict(file=short_stops, segments=10),
                               env=dict(mode="production", observation="pyrometer", safety_state="tracked")).validate()
    env, params = build_env(exp, "held-out")
    core = env.unwrapped

    def start(key):
        _, state = env.reset(key, params)
        m = core.line_measurement(state, jnp.zeros(core.config.plant.n_zones, jnp.float32))
        tp = core.tracker_params(params)
        shift, edge = state.extras["tracker"], core.start_tracker(params, m)
        ls = state.line
        in_heater = ~ls.sheared & (core.line.segment_centres(state.params, ls.tail) >= 0.0)
        match = (shift.serial[:, None] == state.production.bar_number[None, :]).astype(jnp.float32)  # (tracker, env)
        tracked = jnp.einsum("ij,is->js", match, core.tracker.temperature(tp, shift))
        in_heater = in_heater & (jnp.sum(match, 0)[:, None] > 0)
        excess = jnp.where(in_heater, core.line.temperature(state.params, ls) - tracked, -jnp.inf)
        tracked_in_heater = ~shift.line.sheared & (core.line.segment_centres(tp.line, shift.line.tail) >= 0.0)
        gap = -jnp.sum(jnp.where(in_heater, excess, 0.0)) / jnp.sum(in_heater)
        return (jnp.max(excess), gap, jnp.all(shift.bounded | ~tracked_in_heater),
                jnp.sum(edge.bounded & tracked_in_heater) / jnp.sum(tracked_in_heater))

    excess, gap, all_bounded, edge_bounded = jax.device_get(jax.jit(jax.vmap(start))(jax.random.split(
        jax.random.PRNGKey(5), 64)))
    assert np.max(excess) <= 1e-3, f"a piece {np.max(excess):.3f} K above the shift's start bound"
    assert np.mean(gap) > 1.0  # a bound, not the truth itself (K on average over the heater's pieces)
    assert np.all(all_bounded)
    assert np.max(edge_bounded) < 0.5  # only the pieces under a pyrometer are read at the edge's first cycle


def test_with_only_its_heating_corner_the_tracker_is_no_bound(short_stops):
    """The check above can fail: a tracker that steps only the heating corner under-estimates pieces that cool
    between coils (a thinner bar at a lower specific heat cools faster than the real one)."""
    exp = Experiment().replace(line=dict(file=short_stops, segments=10),
                               env=dict(mode="production", observation="pyrometer")).validate()
    env, params = build_env(exp, "held-out")
    tp = env.tracker_params(params)
    tracker = env.unwrapped.tracker
    one_corner = tp.replace(corners=jax.tree.map(lambda x: x[:1], tp.corners))  # thin, low specific heat
    # A piece at 1050 C resting outside every coil for a period: the heating corner cools it faster than the slow
    # one, so only the slow corner bounds a real bar of the thickest stock.
    from jaxforge.estimate.tracking import tracked_measurement

    n_pyro = len(np.asarray(params.line.pyrometer_position))
    m = tracked_measurement(np.full(n_pyro, np.nan), np.zeros(n_pyro, bool), np.zeros(5), 29.7, 0, 1, 500.0)
    shape = (tracker.line.config.n_bars, tracker.line.config.n_segments)
    temps = []

    @jax.jit  # one program for both (op by op, the tracker's update compiled about 500 one-operation programs)
    def updated(p):
        st = tracker.update(p, tracker.init(p, m, jnp.full(shape, 1050.0)), m)
        return st.line.sheared, tracker.temperature(p, st)

    for p in (tp, one_corner):
        sheared, temperature = updated(p)
        temps.append(np.where(np.asarray(sheared), np.nan, np.asarray(temperature)))
    assert np.all((temps[0] >= temps[1] - 1e-3) | np.isnan(temps[0]))
    assert np.nanmax(temps[0] - temps[1]) > 0.05


def test_tracked_is_refused_where_it_means_nothing():
    with pytest.raises(ValueError, match="safety_state 'tracked'.*mode 'production'"):
        EnvConfig(safety_state="tracked", safety_filter="on")
    with pytest.raises(ValueError, match="safety_state 'tracked'.*safety_zones"):
        Experiment().replace(env=dict(mode="production", observation="pyrometer", safety_state="tracked",
                                      safety_zones="fixed")).validate()
    with pytest.raises(ValueError, match="safety_state must be one of"):
        Experiment().replace(env=dict(safety_state="estimate")).validate()
    with pytest.raises(ValueError, match="n_radial must be 1"):
        BarTracker(HeatingLine(LineConfig(n_bars=4, n_radial=4)))
    lp = HeatingLine(LineConfig(n_bars=4)).default_params()
    with pytest.raises(ValueError, match="TrackerParams.reading_margin must be in"):
        tracker_params(lp, jax.tree.map(lambda x: x[None], lp), 20.0, reading_margin=-1.0)
