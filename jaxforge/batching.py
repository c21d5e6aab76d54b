"""A tracing aid for ``vmap``: the carry of a ``lax.scan`` batched from the start, so the scan's body is traced once.

Imports nothing of jaxforge (every layer may use it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def batched_with(tree, *anchors):
    """``tree`` unchanged, bit for bit, but every leaf made to depend on ``anchors`` (what ``vmap`` batches: an
    episode's key, a controller's params), so that under ``vmap`` every leaf comes out batched.

    Why: ``vmap`` of a ``lax.scan`` traces the body once more for every round in which a carry that entered
    unbatched leaves batched, until the carry's batching settles.  An episode's carry starts with constants (a
    reset's fixed fields, counters at zero) and took three traces of the env step where one does (0.5 s each
    for a 10-segment env with the safety filter; bench/NOTES.md, "The test suite's time, fifth look").  Each
    leaf becomes a ``select`` of itself on a predicate computed from the anchors: XLA folds it away.  PRNG key
    leaves are left as they are."""
    pred = jnp.asarray(True)
    for a in jax.tree.leaves(anchors):
        a = jnp.asarray(a)
        if a.size == 0:
            continue
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a = jax.random.key_data(a)
        x = jnp.ravel(a)[0]
        pred = pred & (x == x)  # its value does not matter: both branches below are the leaf itself

    def tie(v):
        v = jnp.asarray(v)
        return v if jnp.issubdtype(v.dtype, jax.dtypes.prng_key) else jnp.where(pred, v, v)

    return jax.tree.map(tie, tree)
