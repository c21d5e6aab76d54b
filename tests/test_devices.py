"""Sharding the environments over devices: 2 (forced host) devices give the result of 1."""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    from jaxforge.training import TrainConfig, Trainer
    assert len(jax.devices()) == 2, jax.devices()
    out = {}
    for devices in (1, 2):
        cfg = TrainConfig(segments=10, num_envs=16, num_steps=8, num_minibatches=2, update_epochs=2,
                          updates_per_chunk=2, total_timesteps=16 * 8 * 2, hidden=(16,), devices=devices)
        t = Trainer(cfg)
        state = t.initial_state()
        shards = len(state.env_state.line.tail.sharding.device_set)
        state, m = t.chunk(state)
        out[devices] = dict(shards=shards, out_shards=len(state.env_state.line.tail.sharding.device_set),
                            params=[np.asarray(x).ravel().tolist() for x in jax.tree.leaves(state.params)],
                            tail=np.asarray(state.env_state.line.tail).ravel().tolist(),
                            loss=np.asarray(m["value_loss"]).ravel().tolist())
    try:
        TrainConfig(num_envs=15, num_minibatches=5, devices=2).validate()
    except ValueError as err:
        out["error"] = str(err)
    print("RESULT" + json.dumps(out))
""")


def test_two_devices_give_the_same_training_as_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    one, two = out["1"], out["2"]
    assert one["shards"] == 1 and two["shards"] == 2 and two["out_shards"] == 2
    import numpy as np

    np.testing.assert_allclose(two["tail"], one["tail"], rtol=1e-6)  # the same environments, stepped the same
    for a, b in zip(one["params"], two["params"]):
        np.testing.assert_allclose(b, a, rtol=2e-4, atol=2e-5)  # sums over the batch may be ordered differently
    np.testing.assert_allclose(two["loss"], one["loss"], rtol=2e-3)
    assert "divisible by devices" in out["error"]
