"""The environment: spaces, action mapping, reward parts, auto-reset and truncation, shield, scenarios (the MDP
core inside the standard wrappers), and the reference rollouts of the env before the wrapper redesign."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_leaves_close

from jaxforge.env import SCENARIOS, EnvConfig, HeatingEnv, Scenario, wrap
from jaxforge.twin import MW, LineConfig

CFG = EnvConfig(line=LineConfig(n_segments=20))


def make(cfg=CFG):
    """The core inside the standard stack of wrappers (what training uses)."""
    return wrap(HeatingEnv(cfg))


def rollout(env, params, action, n_steps, n_envs=8, seed=0):
    """``n_steps`` vmapped steps of ``n_envs`` envs at a constant action, from resets drawn from ``seed``: one
    compiled call (op by op the reset alone would compile a hundred one-primitive programs)."""

    @jax.jit
    def run(params, action, key_reset, key_run):
        obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(key_reset, n_envs), params)

        def body(carry, k):
            obs, state = carry
            obs2, state, r, term, trunc, info = jax.vmap(env.step, (0, 0, None, None))(
                jax.random.split(k, n_envs), state, action, params)
            return (obs2, state), (obs2, r, term, trunc, info)

        (_, final), out = jax.lax.scan(body, (obs, state), jax.random.split(key_run, n_steps))
        return obs, final, out

    return run(params, jnp.asarray(action, jnp.float32), jax.random.PRNGKey(seed), jax.random.PRNGKey(seed + 1))


@pytest.mark.parametrize("observation", ["full", "pyrometer"])
def test_spaces_state_their_bounds_and_hold_every_observation(observation):
    env = make(EnvConfig(line=LineConfig(n_segments=20), observation=observation))
    params = env.default_params()
    a_space, o_space = env.action_space(params), env.observation_space(params)
    assert a_space.shape == (3,) and np.all(a_space.low == -1) and np.all(a_space.high == 1)
    assert o_space.shape == (env.observation_size(),)
    assert o_space.shape[0] == (20 if observation == "full" else 2 * 20) + 5  # pyrometers: reading + presence
    obs0, _, (obs, *_rest) = rollout(env, params, jnp.zeros(3), 200)
    for o in np.concatenate([np.asarray(obs0)[None], np.asarray(obs)]).reshape(-1, o_space.shape[0])[::37]:
        assert o_space.contains(o), o
    assert a_space.contains(np.asarray(a_space.sample(jax.random.PRNGKey(0))))


def test_actions_map_to_zone_powers_and_bad_actions_are_clipped_and_reported():
    env = make()
    params = env.default_params()
    power, fault = env.action_to_power(jnp.array([-1.0, 0.0, 1.0]), params)
    np.testing.assert_allclose(power, [0.0, 0.2 * MW, 0.4 * MW], rtol=1e-6)
    assert not np.any(fault)
    power, fault = env.action_to_power(jnp.array([jnp.nan, 3.0, -7.0]), params)
    np.testing.assert_allclose(power, [0.0, 0.4 * MW, 0.0], atol=1e-3)
    assert np.all(fault)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    obs, state2, r, *_, info = jax.jit(env.step)(jax.random.PRNGKey(1), state, jnp.array([jnp.nan, 2.0, 0.0]), params)
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    np.testing.assert_array_equal(info["power_fault"], [True, True, False])
    np.testing.assert_allclose(info["zone_power"][2:], [0.0, 0.4 * MW, 0.2 * MW], rtol=1e-6)


def test_episode_terminates_when_the_bar_has_left_and_resets_itself():
    env = make()
    params = env.default_params("nominal")
    _, final, (obs, r, term, trunc, info) = rollout(env, params, jnp.zeros(3), 200, n_envs=2)
    term, trunc = np.asarray(term), np.asarray(trunc)
    t_end = int(np.argmax(term[:, 0]))
    assert term[:, 0].sum() >= 1 and not trunc.any()
    assert int(info["pieces"][t_end, 0]) == 20  # all pieces cut at termination
    # Auto-reset: the next observation is a fresh episode (time 0), the final one is reported apart.
    assert float(obs[t_end, 0, -3]) == 0.0
    assert float(info["final_obs"][t_end, 0, -3]) > 0.5
    assert int(info["episode_length"][t_end, 0]) == t_end + 1
    # Recipe on the nominal line: every piece in the desired window.
    assert int(info["pieces_desired"][t_end, 0]) == 20


def test_a_fresh_episode_given_ahead_is_what_the_auto_reset_starts():
    # The trainer draws each env's next episode once per rollout and passes it as reset_to: the step is
    # then the same as with the reset drawn in the step, and a running episode is left alone.
    env = make()
    params = env.default_params("train", max_steps=3)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    reset = jax.jit(jax.vmap(env.reset, (0, None)))  # compiled: op by op these compile hundreds of programs
    step = jax.jit(jax.vmap(env.step, (0, 0, None, None)))
    step_given = jax.jit(jax.vmap(env.step, (0, 0, None, None, 0)))
    _, state = reset(keys, params)
    state = state.replace(step=jnp.array([0, 2, 0, 2], jnp.int32))  # envs 1 and 3 hit the time limit now
    step_keys = jax.random.split(jax.random.PRNGKey(4), 4)
    action = jnp.full(3, 0.3)
    drawn = step(step_keys, state, action, params)
    given = step_given(step_keys, state, action, params, reset(step_keys, params))
    # Equal to float32 rounding: the two are different programs, which XLA may fuse and so round differently
    # (at its default optimisation level they are equal bit for bit; the suite compiles for speed).
    assert_leaves_close(drawn, given, 1e-6)
    # A pool drawn with other keys: the ended envs start it, the others go on unchanged.
    pool_obs, pool_state = reset(jax.random.split(jax.random.PRNGKey(5), 4), params)
    obs, nxt, *_, info = step_given(step_keys, state, action, params, (pool_obs, pool_state))
    np.testing.assert_array_equal(np.asarray(info["done"]), [False, True, False, True])
    for i in (1, 3):
        np.testing.assert_array_equal(np.asarray(obs[i]), np.asarray(pool_obs[i]))
        np.testing.assert_array_equal(np.asarray(nxt.line.enthalpy[i]), np.asarray(pool_state.line.enthalpy[i]))
    for i in (0, 2):
        np.testing.assert_array_equal(np.asarray(obs[i]), np.asarray(drawn[0][i]))
        assert int(nxt.step[i]) == 1


def test_time_limit_truncates_instead_of_terminating():
    env = make()
    params = env.default_params("nominal", max_steps=30)
    _, _, (obs, r, term, trunc, info) = rollout(env, params, jnp.zeros(3), 65, n_envs=2)
    trunc = np.asarray(trunc)
    assert trunc[29, 0] and trunc[59, 0] and trunc.sum() == 4
    assert not np.asarray(term).any()
    assert np.asarray(info["done"])[29, 0]


def test_reward_parts_follow_the_paper():
    env = make()
    params = env.default_params("nominal")
    _, _, (obs, r, term, trunc, info) = rollout(env, params, jnp.zeros(3), 172, n_envs=1)
    r_even, r_move, r_exit = (np.asarray(info[k])[:, 0] for k in ("r_even", "r_move", "r_exit"))
    assert np.all((r_even >= -2) & (r_even <= 1)) and np.all((r_move >= 0) & (r_move <= 3))
    assert np.all(np.diff(r_move[:150]) > 0)  # the head moves forward
    cut_steps = np.asarray(info["pieces"])[:, 0] > np.concatenate([[0], np.asarray(info["pieces"])[:-1, 0]])
    assert np.all(r_exit[~cut_steps] == 0) and np.all(r_exit[cut_steps] > -1.0)  # pieces near 1070 C
    np.testing.assert_allclose(np.asarray(r)[:, 0], r_even + r_move + r_exit + np.asarray(info["r_heat"])[:, 0],
                               rtol=1e-5, atol=1e-5)
    # Full power overheats the bar: R_heat = -5 and the overheat is reported.
    _, _, (_, r_hot, *_, info_hot) = rollout(env, params, jnp.ones(3), 172, n_envs=1)
    assert np.asarray(info_hot["r_heat"]).min() == -5.0 and np.asarray(info_hot["episode_overheated"]).any()


def test_target_and_zone_weight_lookups_match_interp_and_searchsorted():
    env = make()
    params = env.default_params("nominal")
    lp = params.line
    x = np.concatenate([np.linspace(-2.0, 33.0, 2001), np.asarray(lp.coil_start),
                        [0.0, float(lp.line_length)]]).astype(np.float32)
    grid = np.linspace(0.0, float(lp.line_length), params.target_profile.shape[-1])
    np.testing.assert_allclose(np.asarray(env.target_at(jnp.asarray(x), lp, params)),
                               np.interp(x, grid, np.asarray(params.target_profile)), atol=2e-3)
    weights = jnp.asarray([0.5, 1.0, 2.0, 3.0, 4.0])
    starts = np.asarray(lp.coil_start)[::4]
    zone = np.clip(np.searchsorted(starts, x, side="right") - 1, 0, 4)
    np.testing.assert_array_equal(np.asarray(env.zone_weight_at(jnp.asarray(x), lp, weights)),
                                  np.asarray(weights)[zone])


def test_objective_terms_sum_to_the_episode_exit_error_and_overheat():
    from jaxforge.env import episode_objective

    env = make()
    params = env.default_params("nominal")
    @jax.jit
    def episode(action):
        _, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(3), 1), params)

        def body(s, _):
            _, s, _, _, _, info = jax.vmap(env.step_env, (None, 0, None, None))(None, s, action, params)
            return s, {k: info[k] for k in ("exit_sq_error", "pieces_cut", "overheat_sq", "exit_temperature")}

        return jax.lax.scan(body, state, None, int(params.max_steps))

    for action, hot in ((jnp.zeros(3), False), (jnp.full(3, 0.8), True)):
        final, info = episode(action)
        exit_t = np.asarray(final.line.exit_temperature)[0]
        assert float(np.sum(info["pieces_cut"])) == 20.0
        np.testing.assert_allclose(float(np.sum(info["exit_sq_error"])), np.sum(((exit_t - 1070.0) / 5.0) ** 2),
                                   rtol=1e-4)
        excess = np.sum(np.maximum(np.asarray(final.line.max_temperature)[0] - 1097.0, 0.0) ** 2)
        np.testing.assert_allclose(float(np.sum(info["overheat_sq"])), excess, rtol=1e-3, atol=1e-3)
        assert (excess > 0) == hot
        total = episode_objective(*(np.sum(info[k]) for k in ("exit_sq_error", "pieces_cut", "overheat_sq")))
        assert float(total) == pytest.approx(np.mean(((exit_t - 1070.0) / 5.0) ** 2) + 10.0 * excess, rel=1e-3)


def test_shield_cuts_a_zone_near_the_limit_and_is_on_by_default_for_long_bars():
    long_bar = make(EnvConfig(line=LineConfig(n_segments=60)))
    line = long_bar.line.default_params(bar_length=12.0, line_length=30.0)
    params = long_bar.default_params("nominal", line=line)
    _, _, (_, r, term, trunc, info) = rollout(long_bar, params, jnp.ones(3), 200, n_envs=1)
    shielded = np.asarray(info["shield_active"])[:, 0]
    assert shielded.any()
    # The shield holds the elements it sees below the limit for long bars (what reaches zone 5 at full power).
    off = make(EnvConfig(line=LineConfig(n_segments=60), shield="off"))
    _, _, (_, _, _, _, info_off) = rollout(off, params, jnp.ones(3), 200, n_envs=1)
    assert not np.asarray(info_off["shield_active"]).any()
    assert float(np.asarray(info["peak_temperature"]).max()) < float(np.asarray(info_off["peak_temperature"]).max())
    # 4 m bars: off unless asked for
    short = make()
    _, _, (_, _, _, _, info_short) = rollout(short, short.default_params("nominal"), jnp.ones(3), 172, n_envs=1)
    assert not np.asarray(info_short["shield_active"]).any()


def test_scenarios_randomise_within_their_ranges_and_held_out_is_wider():
    env = make()
    params = env.default_params("train")
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    _, states = jax.jit(jax.vmap(env.reset, (0, None)))(keys, params)
    d = np.asarray(states.params.diameter)
    lo, hi = np.asarray(SCENARIOS["train"].diameter_scale) * 0.13
    assert d.min() >= lo - 1e-6 and d.max() <= hi + 1e-6 and d.std() > 0
    head = np.asarray(states.line.tail[:, 0]) + 4.0
    assert head.min() >= 0.0 and head.max() <= 4.0 + 1e-5
    for name in Scenario.__dataclass_fields__:
        tr, ho = np.asarray(getattr(SCENARIOS["train"], name)), np.asarray(getattr(SCENARIOS["held-out"], name))
        assert ho[0] <= tr[0] and ho[1] >= tr[1], name


def test_bad_env_configuration_is_rejected_with_the_field_named():
    with pytest.raises(ValueError, match="mode"):
        EnvConfig(mode="turbo")
    with pytest.raises(ValueError, match="observation"):
        EnvConfig(observation="camera")
    env = make()
    with pytest.raises(ValueError, match="scenario"):
        env.default_params("nowhere")
    with pytest.raises(ValueError, match="max_steps"):
        env.default_params(max_steps=0)
    with pytest.raises(ValueError, match="Scenario.diameter_scale"):
        env.default_params(Scenario.ranges(diameter_scale=(1.1, 0.9)))
    with pytest.raises(ValueError, match="reward.exit"):
        env.default_params(exit=-1.0)


def test_warm_hold_mode_holds_then_restarts_until_the_bar_has_left():
    env = make(EnvConfig(line=LineConfig(n_segments=20), mode="warm-hold"))
    params = env.default_params("nominal")
    _, _, (obs, r, term, trunc, info) = rollout(env, params, jnp.zeros(3), int(params.max_steps), n_envs=1)
    hold_flag = np.asarray(obs)[:, 0, -2]
    assert hold_flag.sum() >= 100  # about 540 s / 5 s of warm hold
    t_end = int(np.argmax(np.asarray(term)[:, 0]))
    assert np.asarray(term)[:, 0].any() and int(info["pieces"][t_end, 0]) == 20
    assert np.all(np.asarray(info["zone_power"])[hold_flag > 0, 0, 0] == 0.0)  # zone 1 off while holding


REFERENCE = Path(__file__).parent / "data" / "reference_rollouts.npz"


@pytest.mark.default_optimisation
def test_the_wrapped_env_reproduces_the_reference_rollouts_bit_for_bit():
    """4 configurations x 4 envs x 260 steps with auto-reset, made on commit 9835aa1 (before the env was
    split into a core and wrappers) by tests/data/make_reference_rollouts_9835aa1.py; the same actions now."""
    from jaxforge.experiment import Experiment, build_env

    ref = np.load(REFERENCE)
    # ideal pyrometers: the reference predates the sensor model ("auto" sensors are faulty for a pyrometer policy)
    # and no safety filter: it is on by default in an experiment, and the reference predates it; the training
    # scenario of the time ('train'; the default is 'upstream-drift' since 2026-12-22)
    configs = {"normal_full": {}, "normal_pyrometer": dict(observation="pyrometer", sensors="ideal"),
               "warm_hold_full": dict(mode="warm-hold"), "normal_shield_on": dict(shield="on")}
    configs = {tag: dict(kw, safety_filter="off", scenario="train") for tag, kw in configs.items()}
    for tag, kw in configs.items():
        env, params = build_env(Experiment().replace(env=kw))
        n_envs, n_steps = 4, 260
        keys = jax.random.split(jax.random.PRNGKey(7), n_envs)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

        def body(carry, k):
            obs, state = carry
            ka, ks = jax.random.split(k)
            action = jnp.tanh(jax.random.normal(ka, (n_envs, env.num_actions)) * 0.8 + 0.3)
            obs2, state2, r, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n_envs), state, action, params)
            return (obs2, state2), dict(obs=obs2, reward=r, terminated=term, truncated=trunc,
                                        final_obs=info["final_obs"], zone_power=info["zone_power"],
                                        exit_sq_error=info["exit_sq_error"], overheat_sq=info["overheat_sq"],
                                        peak=info["peak_temperature"], shield=info["shield_active"],
                                        episode_return=info["episode_return"])

        _, rec = jax.jit(lambda c, ks: jax.lax.scan(body, c, ks))(
            (obs, state), jax.random.split(jax.random.PRNGKey(3), n_steps))
        np.testing.assert_array_equal(np.asarray(obs), ref[f"{tag}/reset_obs"], err_msg=tag)
        for name, value in rec.items():
            np.testing.assert_array_equal(np.asarray(value), ref[f"{tag}/{name}"], err_msg=f"{tag}/{name}")
        if tag != "warm_hold_full":
            assert np.asarray(rec["terminated"]).sum() == 4  # the reference crosses an auto-reset in each env
