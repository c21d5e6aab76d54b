"""Past one machine: ``train.py --distributed`` as two processes on the loopback address (jax.distributed,
gloo collectives on the CPU), one CPU device each, trains the same parameters as one process with two
devices; by runs (each process trains its share of the seeds x sweep configurations) and by environments
(the update's reductions cross the processes)."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from jaxforge.experiment.rundir import read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--segments", "10", "--num-envs", "16", "--num-steps", "8", "--num-minibatches", "2", "--update-epochs", "1",
        "--updates-per-chunk", "2", "--total-timesteps", str(16 * 8 * 4), "--hidden", "16", "--eval-episodes", "0",
        "--finetune-steps", "0", "--safety-filter", "off"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(xla_flags="", **extra):
    """The test process's environment for a training process: its XLA flags (the suite's -O0) and
    ``xla_flags``, no distributed settings of its own."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                                                              "JAX_COORDINATOR_ADDRESS")}
    flags = (os.environ.get("XLA_FLAGS", "") + " " + xla_flags).strip()
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **({"XLA_FLAGS": flags} if flags else {}), **extra)
    return env


def _params(run_dir: Path):
    return [np.asarray(x) for x in jax.tree.leaves(read_checkpoint(run_dir)["state"]["params"])]


def test_two_processes_train_what_one_process_with_two_devices_trains(tmp_path):
    # Two runs (a sweep of two learning rates) trained by one process with two (forced host) devices, and by two
    # pairs of processes of one CPU device each, meeting at a coordinator on the loopback address: one pair
    # sharded by runs, one by environments.  All five processes at once.
    base = [sys.executable, str(ROOT / "train.py"), *TINY, "--sweep", "lr=3e-4,1e-3", "--runs-dir", str(tmp_path)]
    popen = lambda args, env: subprocess.Popen(args, env=env, stdout=subprocess.PIPE,  # noqa: E731
                                               stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    one = popen(base + ["--shard", "runs", "--name", "one"], _env("--xla_force_host_platform_device_count=2"))
    pairs = {}
    for shard in ("runs", "envs"):
        port = _free_port()
        pairs[shard] = [popen(base + ["--shard", shard, "--name", f"two_{shard}", "--distributed"],
                              _env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                                   JAX_PROCESS_ID=str(i)))
                        for i in range(2)]
    procs = [one, *pairs["runs"], *pairs["envs"]]
    outs = {}
    for p in procs:
        try:
            outs[p] = p.communicate(timeout=500)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p in procs:
        assert p.returncode == 0, outs[p][1][-3000:]
    a = _params(tmp_path / "one")
    assert len(a) == 9 and a[0].shape[0] == 2  # two runs stacked: the two sweep configurations
    assert not all(np.allclose(x[0], x[1]) for x in a)  # the two runs differ: the comparison has teeth
    rows = lambda d: (d / "progress.csv").read_text().splitlines()  # noqa: E731
    for shard, (p0, p1) in pairs.items():
        log0, log1 = outs[p0][1], outs[p1][1]
        assert f"2 processes, 2 devices, sharded by {shard} (1 on this process)" in log0, shard
        assert "trained 512 env steps" in log0 and "trained" not in log1  # process 0 reports and writes, 1 computes
        b = _params(tmp_path / f"two_{shard}")
        assert len(b) == len(a)
        for x, y in zip(a, b):
            if shard == "runs":  # each device trains whole runs, no reduction crosses a device: the same numbers
                np.testing.assert_array_equal(y, x)
            else:  # the update's sums over the environments are split over the processes (gloo) in another order
                np.testing.assert_allclose(y, x, rtol=2e-4, atol=2e-5)
        assert len(rows(tmp_path / f"two_{shard}")) == len(rows(tmp_path / "one")) == 1 + 2 * 4  # 2 runs x 4 updates
