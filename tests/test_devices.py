"""Sharding over devices: 2 (forced host) devices give the result of 1, for training (the environments)
and for the warm-hold search (the patterns)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    from jaxforge.experiment import Experiment
    from jaxforge.training import Trainer
    assert len(jax.devices()) == 2, jax.devices()
    out = {}
    for devices in (1, 2):
        cfg = Experiment().replace(line=dict(segments=10), run=dict(devices=devices), env=dict(safety_filter="off"),
                                   ppo=dict(num_envs=16, num_steps=8, num_minibatches=2, update_epochs=2,
                                            updates_per_chunk=2, total_timesteps=16 * 8 * 2, hidden=(16,)))
        t = Trainer(cfg)
        state = t.initial_state()
        shards = len(state.env_state.line.tail.sharding.device_set)
        state, m = t.chunk(state)
        out[devices] = dict(shards=shards, out_shards=len(state.env_state.line.tail.sharding.device_set),
                            params=[np.asarray(x).ravel().tolist() for x in jax.tree.leaves(state.params)],
                            tail=np.asarray(state.env_state.line.tail).ravel().tolist(),
                            loss=np.asarray(m["value_loss"]).ravel().tolist())
    try:
        Experiment().replace(ppo=dict(num_envs=15, num_minibatches=5), run=dict(devices=2)).validate()
    except ValueError as err:
        out["error"] = str(err)
    print("RESULT" + json.dumps(out))
""")


def _two_devices_env():
    """The test process's environment with two forced host devices (its XLA flags kept: the suite's -O0)."""
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")


def test_two_devices_give_the_same_training_as_one():
    env = _two_devices_env()
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    one, two = out["1"], out["2"]
    assert one["shards"] == 1 and two["shards"] == 2 and two["out_shards"] == 2
    import numpy as np

    assert len(one["tail"]) == len(two["tail"]) == 16  # one bar tail per environment
    np.testing.assert_allclose(two["tail"], one["tail"], rtol=1e-6)  # the same environments, stepped the same
    # Actor and critic with one hidden layer each: 2 layers x (kernel, bias) x 2, and the log-std.
    assert len(two["params"]) == len(one["params"]) == 9
    for a, b in zip(one["params"], two["params"]):
        np.testing.assert_allclose(b, a, rtol=2e-4, atol=2e-5)  # sums over the batch may be ordered differently
    assert len(one["loss"]) == len(two["loss"]) == 2  # one value loss per update of the chunk
    np.testing.assert_allclose(two["loss"], one["loss"], rtol=2e-3)
    assert "divisible by devices" in out["error"]


SEARCH_SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    from jaxforge.search import GridSpec, WarmHoldSearch
    assert len(jax.devices()) == 2, jax.devices()
    # Five patterns: two devices get three each, the last one repeated to fill the second share.
    grid = GridSpec(base=(50.0, 64.0), delta=(0.0,), n_turns=(4,), hold_speed=(0.03,), hold_power=(0.05, 0.1, 0.15),
                    zone2_hold_power=(0.5,), stop_heads=(20.0,))
    out = {}
    for devices in (1, 2):
        search = WarmHoldSearch(grid, n_segments=12, batch_size=2, devices=devices)
        patterns = {k: v[:5] for k, v in search.patterns().items()}
        compiled, xs = search.compile(patterns)
        scores = compiled(xs)
        out[devices] = dict(shards=len(scores["score"].sharding.device_set),
                            **{k: np.asarray(v, np.float64).tolist() for k, v in scores.items()})
    try:
        WarmHoldSearch(grid, n_segments=12, devices=3)
    except ValueError as err:
        out["error"] = str(err)
    # The env-only benchmark shards its environments the same way (bench/throughput.py --devices).
    import sys
    sys.path.insert(0, sys.argv[1])
    import throughput
    out["bench"] = throughput.bench_env(16, 4, 1, rollout=2, devices=2)
    print("RESULT" + json.dumps(out))
""")


def test_two_devices_score_the_warm_hold_patterns_as_one():
    env = _two_devices_env()
    bench = str(Path(__file__).resolve().parents[1] / "bench")
    proc = subprocess.run([sys.executable, "-c", SEARCH_SCRIPT, bench], env=env, capture_output=True, text=True,
                          timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    one, two = out.pop("1"), out.pop("2")
    assert one.pop("shards") == 1 and two.pop("shards") == 2
    import numpy as np

    assert len(one["score"]) == len(two["score"]) == 5  # the padding pattern is not returned
    assert len(set(one["score"])) > 1  # different patterns, different scores: the comparison has teeth
    for key in one:
        np.testing.assert_allclose(two[key], one[key], rtol=1e-6, atol=1e-4, err_msg=key)
    assert "devices must be 0 (all) or 1..2" in out["error"]
    # The bench row describes what it ran, and its rates are its own timings: 16 envs x 4 steps per call,
    # each step 40 segments x 2 sub-steps (the default env).
    bench = out["bench"]
    assert {k: bench[k] for k in ("devices", "num_envs", "steps", "rollout", "segments", "substeps")} == dict(
        devices=2, num_envs=16, steps=4, rollout=2, segments=40, substeps=2)
    for suffix in ("", "_drawn_ahead"):  # the drawn-ahead run is two rollouts of two steps: 4 steps as well
        sps = bench["env_steps_per_second" + suffix]
        assert sps == pytest.approx(16 * 4 / bench["median_seconds" + suffix], rel=1e-12)
        assert bench["segment_updates_per_second" + suffix] == pytest.approx(sps * 40 * 2, rel=1e-12)
