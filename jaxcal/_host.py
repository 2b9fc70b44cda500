"""Host-side array assembly that compiles nothing.

On CPU (JAX 0.10) every eager device operation compiles a small XLA program the first time it
meets a shape: `jnp.asarray`, `jnp.zeros` and `jnp.full` of host data, an index with a
device array, an `.at[...].set`. Each costs 10-15 ms, and a cold command made 35-65 of them
while building its terms and moving vectors between the solver and the report
(docs/performance.md, "Sixth round"). Here the work is done in NumPy and the result copied
with `jax.device_put`, which compiles nothing. Use these outside traced code only; inside a
jit the ordinary `jnp` operations cost nothing extra.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def device_array(values, dtype=None) -> jax.Array:
    """Host values (NumPy arrays, lists, scalars) as a device array. Device arrays and
    tracers go through `jnp.asarray`, so the term builders that call this stay jit-, vmap-
    and grad-safe."""
    if isinstance(values, jax.Array):
        return jnp.asarray(values, dtype=dtype)
    return jax.device_put(np.asarray(values, dtype=dtype))


def _index(entries) -> np.ndarray:
    return np.asarray(entries, dtype=np.int64).reshape(-1)


def take_entries(x, entries) -> jax.Array:
    """``x[entries]`` (a concrete vector, integer positions) as a device array."""
    return device_array(np.asarray(x)[_index(entries)])


def with_entries(x, entries, values) -> jax.Array:
    """A copy of the concrete vector ``x`` with ``x[entries] = values``, as a device array."""
    out = np.array(x)
    out[_index(entries)] = np.asarray(values)
    return device_array(out)
