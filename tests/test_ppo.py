"""PPO's building blocks on hand-made data: GAE with truncation, the episode ring, the minibatch order."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxforge.agents.ppo import HISTORY, EpisodeStats, Transition, _merge_stats, compute_gae, minibatch_order, \
    summarize_stats


def test_gae_bootstraps_at_a_truncation_and_not_at_a_termination():
    f = lambda *x: jnp.asarray(x, jnp.float32)[:, None]  # noqa: E731  (time, 1 env)
    t = Transition(obs=None, action=None, log_prob=None, value=f(0.5, 0.5, 0.5, 0.5), reward=f(1, 1, 1, 1),
                   terminated=f(0, 0, 0, 1).astype(bool), truncated=f(0, 1, 0, 0).astype(bool),
                   final_value=f(0, 2.0, 0, 0))
    adv, ret = compute_gae(t, jnp.asarray([9.0]), gamma=0.9, lam=1.0)
    chex.assert_shape((adv, ret), (4, 1))
    chex.assert_type((adv, ret), jnp.float32)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [0.95 + 0.9 * 2.3, 2.3, 0.95 + 0.9 * 0.5, 0.5], rtol=1e-6)
    chex.assert_trees_all_close(ret, adv + 0.5, rtol=1e-6)
    # The same under jit (the trainer calls it inside its compiled update).
    chex.assert_trees_all_close(jax.jit(compute_gae, static_argnames=("gamma", "lam"))(
        t, jnp.asarray([9.0]), gamma=0.9, lam=1.0), (adv, ret), rtol=1e-6)
    # Treating the truncation as an ending would have lost the bootstrapped value.
    t_end = t.replace(terminated=t.terminated | t.truncated, truncated=jnp.zeros_like(t.truncated))
    adv_end, _ = compute_gae(t_end, jnp.asarray([9.0]), gamma=0.9, lam=1.0)
    assert float(adv_end[1, 0]) == pytest.approx(0.5)


def test_episode_statistics_keep_exactly_the_last_hundred_episodes():
    rng = np.random.default_rng(0)
    stats, episodes, returns = EpisodeStats.empty(("return", "desired")), jnp.asarray(0, jnp.int32), []
    chex.assert_shape([stats.stamp, *stats.values.values()], (HISTORY,))
    merge = jax.jit(_merge_stats)
    for n_steps, p_done in ((16, 0.01), (16, 0.3), (4, 0.0), (16, 0.05), (16, 0.6)):  # 0 to > HISTORY per rollout
        done = rng.random((n_steps, 64)) < p_done
        ret = rng.normal(size=(n_steps, 64)).astype(np.float32)
        episode = {"return": ret, "desired": np.full_like(ret, 0.95)}  # info["episode"]: figures per episode
        new_stats, episodes = merge(stats, episodes, jnp.asarray(done), episode)
        chex.assert_trees_all_equal_shapes_and_dtypes(new_stats, stats)  # a fixed-size ring
        stats = new_stats
        returns += list(ret.reshape(-1)[done.reshape(-1)])  # episode order: time-major, as the rollout flattens
        valid = np.asarray(stats.stamp) >= 0
        assert int(episodes) == len(returns) and valid.sum() == min(len(returns), HISTORY)
        assert sorted(np.asarray(stats.stamp)[valid]) == list(range(max(0, len(returns) - HISTORY), len(returns)))
        np.testing.assert_allclose(sorted(np.asarray(stats.values["return"])[valid]), sorted(returns[-HISTORY:]))
    summary = summarize_stats(stats)
    assert set(summary) == {"return_100", "desired_100"}
    assert float(summary["return_100"]) == pytest.approx(np.mean(returns[-HISTORY:]), rel=1e-5)
    assert float(summary["desired_100"]) == pytest.approx(0.95)
    # Before the first episode the means are NaN, not 0.
    assert np.isnan(float(summarize_stats(EpisodeStats.empty())["return_100"]))


def test_minibatch_order_is_a_permutation_that_puts_each_index_in_a_uniformly_random_minibatch():
    for n in (1, 3, 1000, 4096, (1 << 24) + 5):  # the last one is past the packed sort: argsort of random keys
        order = minibatch_order(jax.random.PRNGKey(n), n)
        chex.assert_shape(order, (n,))
        chex.assert_type(order, jnp.int32)
        np.testing.assert_array_equal(np.sort(np.asarray(order)), np.arange(n))
    n, minibatches, draws = 4096, 4, 400
    orders = np.asarray(jax.vmap(lambda k: minibatch_order(k, n))(jax.random.split(jax.random.PRNGKey(1), draws)))
    minibatch_of = np.argsort(orders, axis=1) // (n // minibatches)  # (draws, index): the minibatch it went to
    for index in (0, 1, n // 2, n - 1):  # the low and high ends of the index bits, and one in between
        counts = np.bincount(minibatch_of[:, index], minlength=minibatches)
        chi2 = np.sum((counts - draws / minibatches) ** 2 / (draws / minibatches))
        assert chi2 < 16.3, (index, counts)  # chi-square, 3 degrees of freedom, p = 0.001
    # Neighbouring indices (one env's consecutive steps) are not kept together.
    together = np.mean(minibatch_of[:, 0] == minibatch_of[:, 1])
    assert abs(together - 1 / minibatches) < 0.1
