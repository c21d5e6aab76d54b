"""``batching.batched_with``: the carry of a vmapped scan batched from the start, so its body is traced once."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxforge.batching import batched_with


def _episode(batched: bool):
    def one(key, gain):
        def body(carry, x):
            total, count, flag = carry
            step = gain * x + jax.random.uniform(jax.random.fold_in(key, 1))
            return (total + step, count + 1, flag | (step > 1.0)), step

        carry = (jnp.zeros(3), jnp.asarray(0, jnp.int32), jnp.asarray(False))
        if batched:
            carry = batched_with(carry, key, gain)
        return jax.lax.scan(body, carry, jnp.linspace(-1.0, 2.0, 5))

    return one


def test_a_vmapped_scan_batches_its_body_once_and_gives_the_same_numbers(monkeypatch):
    # How often vmap's rule for scan batches the body: JAX's own function, counted (a private name: if it moves,
    # this fails loudly rather than passing).
    from jax._src.lax.control_flow import loops

    calls = []
    batch_jaxpr = loops.batching.batch_jaxpr
    monkeypatch.setattr(loops.batching, "batch_jaxpr", lambda *a, **k: calls.append(1) or batch_jaxpr(*a, **k))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    gains = jnp.asarray([-0.0, 0.5, 1.0, 2.0])
    out = {}
    for batched in (False, True):
        calls.clear()
        out[batched] = jax.jit(jax.vmap(_episode(batched)))(keys, gains)
        # Without it the counters and the flag enter unbatched and leave batched: the body is batched a second
        # time; with it, once.
        assert len(calls) == (1 if batched else 2), (batched, len(calls))
    for a, b in zip(jax.tree.leaves(out[False]), jax.tree.leaves(out[True])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.asarray(a).dtype == np.asarray(b).dtype


def test_the_tree_comes_back_unchanged_and_keys_are_left_alone():
    tree = dict(x=jnp.asarray([-0.0, 1.5, jnp.nan, jnp.inf]), n=jnp.arange(3), b=jnp.asarray([True, False]),
                key=jax.random.key(3))
    got = batched_with(tree, jnp.asarray(jnp.nan), jnp.zeros((0,)), jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(got["x"]), np.asarray(tree["x"]))
    assert np.signbit(np.asarray(got["x"])[0])  # -0.0 stays -0.0
    np.testing.assert_array_equal(np.asarray(got["n"]), np.arange(3))
    np.testing.assert_array_equal(np.asarray(got["b"]), [True, False])
    assert got["key"] is tree["key"]
