"""The 1-D device mesh that training, the env benchmark and the warm-hold search shard their batch over.

Every batched program here has one axis of independent work: the environments of training and of the
env-only benchmark, the patterns of the warm-hold search. ``batch_mesh`` lays that axis over the first
``devices`` visible devices; the callers place (or ``shard_map``) their arrays with
``NamedSharding(mesh, PartitionSpec(axis))`` and XLA runs the program SPMD, one share per device.
In a multi-host run (``jax.distributed.initialize()`` called first) ``jax.devices()`` spans every host.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def batch_mesh(devices: int, axis: str):
    """A 1-D mesh named ``axis`` over the first ``devices`` devices (0: all visible); None for one device.

    Raises ValueError naming ``devices`` and the allowed range when more devices are asked for than are
    visible, or a negative count."""
    visible = jax.devices()
    if devices < 0 or devices > len(visible):
        raise ValueError(f"devices must be 0 (all) or 1..{len(visible)} (the visible devices), got {devices}")
    n = devices or len(visible)
    if n == 1:
        return None
    from jax.sharding import Mesh

    return Mesh(np.asarray(visible[:n]), (axis,))


def mesh_size(mesh) -> int:
    """Devices in ``mesh`` (1 for None)."""
    return 1 if mesh is None else int(mesh.devices.size)


def map_batches(f, xs, batch_size: int):
    """``lax.map(f, xs, batch_size=...)`` (``f`` vmapped over ``batch_size`` items at a time, the batches in
    sequence) without a remainder: ``xs`` is padded to a whole number of batches (its last item repeated, the
    copies' outputs dropped).  ``lax.map`` traces and compiles ``f`` a second time for a remainder batch; for a
    whole-episode ``f`` that doubles the compile.  Traceable (call it inside ``jit``)."""
    n = jax.tree.leaves(xs)[0].shape[0]
    size = max(1, min(batch_size, n))
    padded = -(-n // size) * size
    if padded > n:
        xs = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], padded - n, axis=0)]), xs)
    out = jax.lax.map(f, xs, batch_size=size)
    return jax.tree.map(lambda a: a[:n], out)
