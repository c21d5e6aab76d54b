"""The twin in other people's loops: Gymnasium (single and vector env, checker, SB3) and gymnax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import jaxforge.gym as jgym  # noqa: E402

KW = dict(segments=10, scenario="nominal")


@pytest.mark.parametrize("env_id", [jgym.ENV_ID, jgym.WARM_HOLD_ID])
def test_gymnasium_checker_passes_for_both_ids(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, render_mode="rgb_array", **KW)
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    frame = env.render()
    assert frame.shape == (80, 600, 3) and frame.dtype == np.uint8 and frame.std() > 10
    # Seeding is reproducible.
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)


def test_vector_env_equals_the_jax_env_for_the_same_seeds_and_actions():
    vec = gym.make_vec(jgym.ENV_ID, num_envs=4, vectorization_mode="vector_entry_point", **KW)
    assert vec.observation_space.shape == (4, vec.single_observation_space.shape[0])
    obs, _ = vec.reset(seed=7)
    inner = vec.unwrapped if hasattr(vec, "unwrapped") else vec
    env, params = inner.jax_env, inner.params
    key = jax.random.PRNGKey(7)
    key, k = jax.random.split(key)
    obs_ref, state = jax.vmap(env.reset, (0, None))(jax.random.split(k, 4), params)
    np.testing.assert_allclose(obs, obs_ref, atol=1e-6)
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 4, 3)).astype(np.float32)
    step = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))
    for a in actions:
        obs, r, term, trunc, infos = vec.step(a)
        key, k = jax.random.split(key)
        obs_ref, state, r_ref, *_ = step(jax.random.split(k, 4), state, jnp.asarray(a), params)
        np.testing.assert_allclose(obs, obs_ref, atol=1e-5)
        np.testing.assert_allclose(r, r_ref, rtol=1e-5, atol=1e-5)
        assert obs.dtype == np.float32 and vec.observation_space.contains(obs)


def test_stable_baselines3_ppo_learns_on_the_registered_env_and_is_reproducible_for_a_seed():
    sb3 = pytest.importorskip("stable_baselines3")
    import torch

    def learn():
        env = gym.make(jgym.ENV_ID, **KW)
        model = sb3.PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
        before = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(total_timesteps=256)
        return env, model, before

    env, model, before = learn()
    after = model.policy.state_dict()
    # The two rollouts' four gradient steps moved the actor, the critic and the log-std.
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert {"action_net.weight", "value_net.weight", "log_std"} <= changed, changed
    # 256 steps hold exactly one whole episode (the bar leaves after 150-170 steps at any powers: the line
    # speed is fixed), and SB3's Monitor logged it from the env's own termination.
    assert len(model.ep_info_buffer) == 1, list(model.ep_info_buffer)
    episode = model.ep_info_buffer[0]
    assert 150 <= episode["l"] < int(env.unwrapped.params.max_steps) and np.isfinite(episode["r"])
    # Deterministic predictions: the same for the same observation, different for different ones.
    obs0, _ = env.reset(seed=0)
    for _ in range(40):  # the bar's head is under the coils by now: a different observation
        obs40, *_ = env.step(np.zeros(3, np.float32))
    a0, _ = model.predict(obs0, deterministic=True)
    np.testing.assert_array_equal(model.predict(obs0, deterministic=True)[0], a0)
    a40, _ = model.predict(obs40, deterministic=True)
    assert not np.array_equal(a0, a40)
    assert env.action_space.contains(a0.astype(np.float32)) and env.action_space.contains(a40.astype(np.float32))
    # The same seed gives the same learning: identical weights, identical predictions.
    _, again, _ = learn()
    for name, value in again.policy.state_dict().items():
        assert torch.equal(value, after[name]), name
    np.testing.assert_array_equal(again.predict(obs40, deterministic=True)[0], a40)


def test_gymnax_log_wrapper_and_a_purejaxrl_style_loop_run_unchanged():
    pytest.importorskip("gymnax")
    from gymnax.wrappers.purerl import LogWrapper

    from jaxforge.env import EnvConfig, HeatingEnv, wrap
    from jaxforge.env.gymnax import GymnaxHeatingEnv
    from jaxforge.twin import LineConfig

    env = GymnaxHeatingEnv(wrap(HeatingEnv(EnvConfig(line=LineConfig(n_segments=10))), auto_reset=False))
    params = env.default_params
    wrapped = LogWrapper(env)
    n = 8
    obs, state = jax.vmap(wrapped.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)

    def body(carry, k):
        obs, state = carry
        action = jnp.zeros((n, env.num_actions))
        obs, state, reward, term, trunc, info = jax.vmap(wrapped.step, (0, 0, 0, None))(
            jax.random.split(k, n), state, action, params)
        return (obs, state), (term, trunc, reward, info["returned_episode_returns"])

    # Episodes of the training scenario last 150 steps and more (the bar leaves at line speed, whatever the
    # powers), so max_steps + 5 steps hold exactly one whole episode per environment.
    steps = int(params.max_steps) + 5
    _, (term, trunc, reward, returns) = jax.lax.scan(jax.jit(body), (obs, state),
                                                     jax.random.split(jax.random.PRNGKey(1), steps))
    term, trunc, reward = np.asarray(term), np.asarray(trunc), np.asarray(reward)
    # Every bar left the line: one termination per environment, no time limit hit.
    np.testing.assert_array_equal(term.sum(axis=0), np.ones(n))
    assert not trunc.any()
    end = term.argmax(axis=0)
    assert len(set(end.tolist())) > 1  # the scenario is randomised: the episodes end at different steps
    # The wrapper logged each episode's return: the sum of its rewards.
    logged = [float(reward[:end[i] + 1, i].sum()) for i in range(n)]
    np.testing.assert_allclose(np.asarray(returns)[-1], logged, rtol=1e-5)
    assert env.observation_space(params).shape == (env.observation_size(),)
