"""Box spaces that state their bounds (gymnax-style, no dependency on gymnax or gymnasium)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Box:
    """A box of ``shape`` with elementwise bounds ``low`` and ``high`` (may be infinite)."""

    low: np.ndarray
    high: np.ndarray
    shape: tuple
    dtype: np.dtype = np.float32

    @classmethod
    def uniform(cls, low: float, high: float, shape: tuple, dtype=np.float32) -> "Box":
        return cls(np.full(shape, low, dtype), np.full(shape, high, dtype), tuple(shape), np.dtype(dtype))

    def sample(self, key):
        low = jnp.where(jnp.isfinite(self.low), self.low, -1.0)
        high = jnp.where(jnp.isfinite(self.high), self.high, 1.0)
        return jax.random.uniform(key, self.shape, self.dtype, low, high)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all(x >= self.low) and np.all(x <= self.high))
