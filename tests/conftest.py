import contextlib
import dataclasses
import os
import tempfile

import pytest

# Tests run on the CPU: the CI machine has 2 cores and no accelerator.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# The suite's time is XLA compiling, not computing (a test's programs run for milliseconds): LLVM at -O0 compiles
# them 2-3x faster (bench/NOTES.md, "The test suite's time"), and XLA:CPU's older loop emitters instead of its
# MLIR fusion emitters compile them in about two thirds of the time again ("The test suite's time, sixth look").
# Both change the last bits of float results (no fused multiply-adds), so the tests that compare against stored
# bit-exact references are marked ``default_optimisation`` and run again in a process at XLA's defaults
# (``_rerun_at_default``).  The subprocesses of tests inherit the flags.  JAXFORGE_TEST_XLA_OPT=default runs
# everything at XLA's defaults.
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
AT_O0 = os.environ.get("JAXFORGE_TEST_XLA_OPT", "O0") != "default"
if AT_O0:
    _flags = os.environ.get("XLA_FLAGS", "").split()
    os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in FAST_COMPILE_FLAGS if f not in _flags])

import jax  # noqa: E402

# Many tests compile the same small configurations (the tiny trainer, the 10-segment env): a compilation
# cache shared by the test processes of one run compiles each graph once.
# Made once, by the first process (a worker or subprocess finds it in its environment and makes no directory).
_CACHE = os.environ.get("JAXFORGE_TEST_COMPILE_CACHE") or tempfile.mkdtemp(prefix="jaxforge-xla-cache-")
os.environ["JAXFORGE_TEST_COMPILE_CACHE"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)  # for the examples run in subprocesses
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# The files that take longest, longest first (measured one at a time on the 2-core machine).  The suite runs on
# 2 workers with --dist loadfile: each file whole on one worker, handed out in collection order as workers come
# free (xdist >= 3.8 would otherwise order the files by their number of tests: pytest_configure turns that off).
# Long files first and the short ones filling in at the end keep a long file from starting last on one worker
# while the other has nothing left.  A file not listed keeps its place after these.
SLOW_FILES = ("test_train.py", "test_docs.py", "test_evaluate.py", "test_production.py", "test_distributed.py",
              "test_sweep.py", "test_calibrate.py", "test_mpc.py", "test_hmi.py",
              "test_radial.py", "test_deploy.py", "test_devices.py", "test_env.py", "test_estimate.py",
              "test_twin.py", "test_deploy_security.py", "test_drift.py", "test_safety.py", "test_search.py")


def pytest_configure(config):
    config.option.loadscopereorder = False  # --no-loadscope-reorder (pytest-xdist >= 3.8; ignored before)
    config.addinivalue_line("markers", "default_optimisation: compares against stored bit-exact references, so it "
                                       "runs at XLA's default optimisation level (in a subprocess when the suite "
                                       "runs at -O0)")


def pytest_runtest_call(item):
    if AT_O0 and item.get_closest_marker("default_optimisation") is not None:
        _rerun_at_default(item)
        item.runtest = lambda: None  # ran in the subprocess


def _rerun_at_default(item):
    """Run ``item`` alone in a fresh pytest process with XLA at its default optimisation level; fail with its
    output if it fails there."""
    import subprocess
    import sys

    env = dict(os.environ, JAXFORGE_TEST_XLA_OPT="default")
    flags = " ".join(f for f in env.get("XLA_FLAGS", "").split() if f not in FAST_COMPILE_FLAGS)
    env["XLA_FLAGS"] = flags
    if not flags:
        env.pop("XLA_FLAGS")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
                           item.nodeid], cwd=str(item.config.rootpath), env=env, capture_output=True, text=True,
                          timeout=900)
    if proc.returncode != 0:
        pytest.fail(f"{item.nodeid} at XLA's default optimisation level:\n{proc.stdout[-6000:]}{proc.stderr[-2000:]}",
                    pytrace=False)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's tests in their order


# The duration events JAX records for each function it traces to a jaxpr and each XLA compilation (the
# latter also when the executable comes from the persistent cache above); jax/_src/dispatch.py.
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@dataclasses.dataclass
class Compilations:
    """The functions JAX traced and compiled inside a ``count_compiles()`` block (names, in order)."""

    traced: list = dataclasses.field(default_factory=list)
    compiled: list = dataclasses.field(default_factory=list)


@contextlib.contextmanager
def _count_compiles():
    seen = Compilations()

    def listener(event, duration, **kwargs):
        if event == TRACE_EVENT:
            seen.traced.append(kwargs.get("fun_name"))
        elif event == COMPILE_EVENT:
            seen.compiled.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


@pytest.fixture
def count_compiles():
    """``with count_compiles() as seen: ...``, then ``seen.traced`` / ``seen.compiled`` list what JAX traced
    and compiled in the block.  Work already in JAX's in-memory caches is neither traced nor compiled again."""
    return _count_compiles


def _free_endpoint():
    """An OPC-UA endpoint on a loopback port that is free now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"opc.tcp://127.0.0.1:{port}/jaxforge/"


@pytest.fixture(scope="session")
def free_endpoint():
    """``free_endpoint()``: a fresh loopback endpoint per call (the deployment tests' PLCs)."""
    return _free_endpoint


def assert_leaves_close(a, b, rtol: float):
    """Every leaf of the pytrees ``a`` and ``b`` equal to ``rtol`` of itself, with an absolute slack of ``rtol``
    times the leaf's largest magnitude (values near 0 in a leaf of large ones); NaN equals NaN.  For two programs
    that compute the same thing but that XLA may fuse, and so round, differently."""
    import numpy as np

    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        y = np.asarray(y)
        np.testing.assert_allclose(np.asarray(x), y, rtol=rtol, atol=rtol * float(np.nanmax(np.abs(y), initial=0)))


def line_with_stops(directory, shift_s: float, stop_duration_s: tuple, mean_time_between_stops_s: float) -> str:
    """The default line's file with its ``[production]`` shifts and stops replaced, written into ``directory``:
    many stops in a short test."""
    from jaxforge.twin import default_line
    from jaxforge.twin.description import line_to_toml

    text = line_to_toml(default_line())
    lo, hi = stop_duration_s
    for old, new in (("shift_s = 3600.0", f"shift_s = {shift_s!r}"),
                     ("stop_duration_s = [30.0, 1800.0]", f"stop_duration_s = [{lo!r}, {hi!r}]"),
                     ("mean_time_between_stops_s = 1200.0",
                      f"mean_time_between_stops_s = {mean_time_between_stops_s!r}")):
        assert old in text
        text = text.replace(old, new)
    path = directory / "short_stops.toml"
    path.write_text(text)
    return str(path)


def untrained_run(root, name: str, env: dict | None = None, **line):
    """``(run_dir, cfg)``: the run directory ``root/name`` of a tiny nominal-scenario experiment on ``line`` (the
    experiment's line section: file, segments) with its untrained policy saved: the deployment's plumbing
    without learning.  ``env``: more of the experiment's env section (mode, observation)."""
    from jaxforge.experiment import Experiment, describe
    from jaxforge.experiment.rundir import save_checkpoint, save_config
    from jaxforge.training import Trainer

    cfg = Experiment().replace(run=dict(name=name, runs_dir=str(root)), line=line,
                               ppo=dict(num_envs=16, num_steps=8, num_minibatches=2, hidden=(16,)),
                               env=dict(scenario="nominal", **(env or {})))
    run_dir = root / name
    run_dir.mkdir()
    save_config(run_dir, cfg, describe(cfg))
    save_checkpoint(run_dir, Trainer(cfg).initial_state(), cfg, {"env_steps": 0})
    return run_dir, cfg


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """``(run_dir, cfg)``: a run directory whose policy is untrained: its mean action is about 0, i.e. 0.2 MW
    per zone, which on the nominal line is the calibrated recipe.  For the deployment tests, which test the
    plumbing, not learning; made once per test process and only read (each test writes into its own tmp_path)."""
    return untrained_run(tmp_path_factory.mktemp("runs"), "tiny", segments=10)
