"""Reference rollouts of the env on commit 9835aa1 (before the wrapper redesign)."""
import sys, numpy as np, jax, jax.numpy as jnp
from jaxforge.training import TrainConfig, make_env

out = {}
for tag, kw in {"normal_full": dict(), "normal_pyrometer": dict(observation="pyrometer"),
                "warm_hold_full": dict(mode="warm-hold"), "normal_shield_on": dict(shield="on")}.items():
    env, params = make_env(TrainConfig(**kw))
    n_envs, n_steps = 4, 260
    keys = jax.random.split(jax.random.PRNGKey(7), n_envs)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    def body(carry, k):
        obs, state = carry
        ka, ks = jax.random.split(k)
        action = jnp.tanh(jax.random.normal(ka, (n_envs, env.num_actions)) * 0.8 + 0.3)
        obs2, state2, r, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(ks, n_envs), state, action, params)
        rec = dict(obs=obs2, reward=r, terminated=term, truncated=trunc, final_obs=info["final_obs"],
                   zone_power=info["zone_power"], exit_sq_error=info["exit_sq_error"],
                   overheat_sq=info["overheat_sq"], peak=info["peak_temperature"],
                   shield=info["shield_active"], episode_return=info["episode_return"])
        return (obs2, state2), rec
    _, rec = jax.jit(lambda c, ks: jax.lax.scan(body, c, ks))((obs, state), jax.random.split(jax.random.PRNGKey(3), n_steps))
    out[f"{tag}/reset_obs"] = np.asarray(obs)
    for k, v in rec.items():
        out[f"{tag}/{k}"] = np.asarray(v)
    print(tag, int(np.sum(rec["terminated"])), int(np.sum(rec["truncated"])), float(np.sum(rec["reward"])))
np.savez_compressed(sys.argv[1], **out)
