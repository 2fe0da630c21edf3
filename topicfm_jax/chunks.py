"""Splitting an axis into equal chunks for lax.scan / lax.map, and joining the results back.

`to_chunks(x, size, axis)` pads the axis to a multiple of `size` and moves the chunk index to the
front: [..., N, ...] -> [k, ..., size, ...] with k = ceil(N / size). `from_chunks(y, n, axis)` is
the inverse for a scan's stacked outputs, cutting the padding off again.
"""

from __future__ import annotations

import jax.numpy as jnp


def num_chunks(n: int, size: int) -> int:
    return -(-n // size)


def even_chunk_size(n: int, target: int) -> int:
    """The length of equal chunks of at most `target` covering n (4800, 512 -> 10 x 480)."""
    return -(-n // num_chunks(n, target))


def to_chunks(x, size: int, axis: int = 0, mode: str = "constant"):
    """[..., N, ...] (N on `axis`) -> [k, ..., size, ...], N padded at the end (`jnp.pad` mode)."""
    n = x.shape[axis]
    k = num_chunks(n, size)
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, k * size - n)
    x = jnp.pad(x, pad, mode=mode)
    x = x.reshape(*x.shape[:axis], k, size, *x.shape[axis + 1:])
    return jnp.moveaxis(x, axis, 0)


def from_chunks(y, n: int, axis: int = 0):
    """[k, ..., size, ...] -> [..., n, ...]: the chunks joined along `axis`, padding cut off."""
    y = jnp.moveaxis(y, 0, axis)
    y = y.reshape(*y.shape[:axis], y.shape[axis] * y.shape[axis + 1], *y.shape[axis + 2:])
    return y[(slice(None),) * axis + (slice(0, n),)]
