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


def test_a_few_hundred_steps_of_stable_baselines3_ppo_run_on_the_registered_env():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(jgym.ENV_ID, **KW)
    model = sb3.PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))


def test_gymnax_log_wrapper_and_a_purejaxrl_style_loop_run_unchanged():
    pytest.importorskip("gymnax")
    from gymnax.wrappers.purerl import LogWrapper

    from jaxforge.env import EnvConfig, HeatingEnv
    from jaxforge.env.gymnax import GymnaxHeatingEnv
    from jaxforge.twin import LineConfig

    env = GymnaxHeatingEnv(HeatingEnv(EnvConfig(line=LineConfig(n_segments=10))))
    params = env.default_params
    wrapped = LogWrapper(env)
    n = 8
    obs, state = jax.vmap(wrapped.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)

    def body(carry, k):
        obs, state = carry
        action = jnp.zeros((n, env.num_actions))
        obs, state, reward, term, trunc, info = jax.vmap(wrapped.step, (0, 0, 0, None))(
            jax.random.split(k, n), state, action, params)
        return (obs, state), (term | trunc, info["returned_episode_returns"])

    steps = int(params.max_steps) + 5
    _, (done, returns) = jax.lax.scan(jax.jit(body), (obs, state), jax.random.split(jax.random.PRNGKey(1), steps))
    assert bool(np.asarray(done).any())  # every bar left the line and the wrapper logged the episode
    assert np.all(np.asarray(returns)[-1] > 0)
    assert env.observation_space(params).shape == (env.observation_size(),)
