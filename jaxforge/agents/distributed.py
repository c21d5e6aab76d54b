"""JAX's multi-process runtime for training (``train.py --distributed``): started before anything else.

``jax.distributed.initialize`` must run before JAX's backend starts, and importing most of jaxforge starts it
(the scenarios are arrays made at import).  So this module imports nothing of jaxforge, and train.py calls
:func:`initialize` before it imports the trainer.  After it, ``jax.devices()`` lists every process's devices and
a mesh over them runs one SPMD program across the processes (jaxforge/training.py shards the runs or the
environments over it).
"""

from __future__ import annotations

import os

import jax

#: How long a process waits at the end for the others (s): process 0 evaluates the run after training while
#: the others have finished; a process that dies is noticed by the heartbeat long before (100 s).
SHUTDOWN_TIMEOUT_S = 24 * 3600


def initialize(**overrides) -> None:
    """``jax.distributed.initialize`` for this process.

    On SLURM (and the other clusters JAX detects: Open MPI, Kubernetes, Cloud TPU) the coordinator, the process
    count and the process id come from the cluster's environment.  Elsewhere set ``JAX_COORDINATOR_ADDRESS``
    (host:port of process 0) in every process's environment, which JAX reads, and ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID``, which this reads (JAX does not).  CPU devices exchange data over gloo
    (``jax_cpu_collectives_implementation``, set before the backend starts; GPUs use NCCL).  ``overrides``:
    keyword arguments of ``jax.distributed.initialize``.  ValueError naming the variable or the cause."""
    if jax.distributed.is_initialized():
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {}
    for env, key in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        if os.environ.get(env, "") != "":
            try:
                kwargs[key] = int(os.environ[env])
            except ValueError:
                raise ValueError(f"--distributed: {env} must be an integer, got {os.environ[env]!r}") from None
    kwargs.update(overrides)
    try:
        jax.distributed.initialize(shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S, **kwargs)
    except RuntimeError as err:
        if "must be called before" in str(err):
            raise ValueError("--distributed: JAX's backend had started before jax.distributed.initialize (importing "
                             "jaxforge creates arrays); start the run with train.py --distributed, which initialises "
                             "first") from None
        raise
    except ValueError as err:  # no coordinator address and no cluster environment detected
        raise ValueError(f"--distributed: {err} (on SLURM run it under srun; elsewhere set JAX_COORDINATOR_ADDRESS, "
                         "JAX_NUM_PROCESSES and JAX_PROCESS_ID: docs/training.md)") from None
