"""Compaction: interpolate and shade only the candidate slots that hold a face.

The candidates are a dense (HS, WS, K) array, but many slots are empty (background pixels,
pixels with fewer than K candidates). When the candidate faces are concrete (outside a user's
`jit`, also under `jax.grad`) the number of filled slots is known before compiling, so the
compiled step gathers just those `n` slots (`n` rounded up, static) and works on flat (n,)
arrays (XLA:CPU is several times faster on flat arrays than on (HS, WS, K, 3)-shaped ones),
which `Fragments` keeps (its dense views are scattered only on access). Inside a user's
`jit` every slot is processed (same values, more work).

The capacity `n` of each structure is remembered and reused while `count <= n <= 2 count`, so
re-rendering with moving geometry rarely recompiles.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._params import concrete_value

__all__ = ["capacity", "select", "first_true", "scatter", "materialize", "materialize_index"]

_CACHE: dict = {}
_CACHE_SIZE = 128


def _round_up(count: int) -> int:
    """`count` rounded up to 1/8 of its power of two (at least 256): <= 12.5% waste."""
    count = max(int(count), 1)
    step = max(256, 1 << max(0, int(np.ceil(np.log2(count))) - 3))
    return -(-count // step) * step


def capacity(face, key) -> int | None:
    """The static number of slots to process for candidate faces `face` (None: all of them,
    because `face` is traced; a NumPy array is taken as the concrete candidates). `key` names
    the structure (for the reuse cache)."""
    v = face if isinstance(face, np.ndarray) else concrete_value(jax.lax.stop_gradient(face))
    if v is None:
        return None
    count = int(np.count_nonzero(v >= 0))
    total = v.size
    old = _CACHE.get(key)
    if old is not None and count <= old <= max(2 * count, 256):
        return min(old, total)
    # outgrown (the geometry grows): room to grow into, as the binning plan gets
    n = min(_round_up(math.ceil(count * 1.25) if old is not None and count > old else count),
            total)
    if len(_CACHE) >= _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = n
    return n


def select(face_flat, n: int | None):
    """Flat slot indices to process and their validity. Padding slots point past the end
    (index `N0`), so `scatter` drops them."""
    total = face_flat.shape[0]
    filled = face_flat >= 0
    if n is None or n >= total:       # every slot, in order (slot i is sample i // K)
        return jnp.arange(total, dtype=jnp.int32), filled
    idx = first_true(filled, n)
    return idx, idx < total


def first_true(mask, n: int):
    """The indices of the first `n` True entries of the 1-D `mask`, in order, padded with
    `mask.size`: `jnp.nonzero(mask, size=n, fill_value=mask.size)[0]` as int32.

    `jnp.nonzero` is a cumulative sum, which XLA:CPU runs as a reduce-window; here the count
    is a log-depth `associative_scan` and each True entry's index lands in the slot of its
    count by a scatter-min over sorted keys (the min picks the True entry among the False ones
    that share its count). 524,288 entries, 262,144 slots: 8.7 -> 3.3 ms (in one process); soft
    Phong forward of torus-256 under `jit` with `plan_for_jit`: 42.8-54.7 -> 38.7-50.0 ms, user
    CPU 86-100 -> 74-89 ms (three alternating runs)."""
    total = mask.shape[0]
    count = jax.lax.associative_scan(jnp.add, mask.astype(jnp.int32))
    index = jnp.where(mask, jnp.arange(total, dtype=jnp.int32), total)
    out = jnp.full((n + 1,), total, jnp.int32).at[count].min(index, mode="drop",
                                                            indices_are_sorted=True)
    return out[1:]


def scatter(values, idx, total: int, fill=0.0):
    """Dense (total, ...) array with `values` at `idx` and `fill` elsewhere."""
    out = jnp.full((total,) + values.shape[1:], fill, values.dtype)
    return out.at[idx].set(values, mode="drop", unique_indices=True)


def materialize(table):
    """`table` unchanged, computed once into its own buffer before it is gathered from.

    XLA:CPU fuses a cheap producer (here: a per-face table built from gathers of per-vertex
    data) into every gather that reads it, recomputing it per gathered element: a double
    gather per slot, ~4 ns per element against ~0.3 for a row gather of a stored table.
    A row scatter is never fused with its operand, so writing the rows through one keeps the
    table in memory (`optimization_barrier` is removed by XLA:CPU before fusion). Identity
    in value and gradient.
    """
    rows = jnp.arange(table.shape[0], dtype=jnp.int32)
    return jnp.zeros_like(table).at[rows].set(table, indices_are_sorted=True,
                                              unique_indices=True)


def materialize_index(index):
    """A 1-D gather index computed once into its own buffer (`materialize`).

    XLA:CPU fuses the computation of an index into the gather that uses it and runs it once
    per gathered *element*: with an inner gather in it (a slot's face read from the dense
    candidates, then the face's row of a table) that is a double gather per element. Measured
    on 262,144 slots and a (2304, 31) table: 16 ms fused, 2.8 ms with the index stored first.
    """
    return materialize(index[:, None])[:, 0]
