"""Bilinear x2 upsampling with align_corners=True as a 2-tap gather.

A drop-in for `backbone.upsample2x_align_corners` (same signature, same values): each output row
(column) is (1 - a) x[i0] + a x[i0 + 1] for the align-corners source position, so it reads two
input rows per output row instead of multiplying by a dense [2n, n] interpolation matrix (2n^2
multiply-adds per column instead of 4n, and a matrix product that GPUs would run at the precision
policy's mercy). The weights are computed exactly as the dense matrices' entries, so the result is
the dense form's up to the rounding of one addition (within an ulp; the parity fixtures are unchanged).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i0, i1, a) [n_out]: output o = (1 - a) in[i0] + a in[i1], align_corners=True (as
    `backbone._interp_matrix`: float64 source positions, float32 weights)."""
    if n_in == 1:
        z = np.zeros(n_out, np.int32)
        return z, z, np.zeros(n_out, np.float32)
    src = np.arange(n_out, dtype=np.float64) * (n_in - 1) / (n_out - 1)
    i0 = np.clip(np.floor(src).astype(np.int32), 0, n_in - 2)
    return i0, i0 + 1, (src - i0).astype(np.float32)


def _taps_dynamic(n_real, n_in: int):
    """(i0, i1 [B, 2 n_in] int32, a, keep [B, 2 n_in] float32) for a real extent n_real [B] inside
    n_in cells (as `backbone._interp_matrix_dynamic`): output rows past 2 n_real get keep = 0."""
    n = n_real.astype(jnp.float32)[:, None]
    o = jnp.arange(2 * n_in, dtype=jnp.float32)[None]
    src = o * (n - 1.0) / jnp.maximum(2.0 * n - 1.0, 1.0)
    i0 = jnp.clip(jnp.floor(src), 0.0, jnp.maximum(n - 2.0, 0.0))
    a = jnp.where(n > 1, src - i0, 0.0)
    i0 = i0.astype(jnp.int32)
    return i0, jnp.minimum(i0 + 1, n_in - 1), a, (o < 2 * n).astype(jnp.float32)


def _blend(x0, x1, w0, w1):
    return x0 * w0 + x1 * w1


def upsample2x_align_corners(x: jax.Array, valid_hw=None) -> jax.Array:
    """Bilinear x2 upsampling, align_corners=True. [B, H, W, C] -> [B, 2H, 2W, C].

    With `valid_hw` [B, 2] (real rows, cols of this map), each image is upsampled as if it were
    its real size alone (the padding to the right and bottom is ignored; output rows and columns
    past twice the real size are zero).
    """
    _, h, w, _ = x.shape
    dt = x.dtype
    if valid_hw is None:
        i0, i1, a = _taps(h, 2 * h)
        wa = jnp.asarray(a, jnp.float32)
        x = _blend(x[:, i0], x[:, i1], (1.0 - wa).astype(dt)[:, None, None], wa.astype(dt)[:, None, None])
        i0, i1, a = _taps(w, 2 * w)
        wa = jnp.asarray(a, jnp.float32)
        return _blend(x[:, :, i0], x[:, :, i1], (1.0 - wa).astype(dt)[:, None], wa.astype(dt)[:, None])
    i0, i1, a, keep = _taps_dynamic(valid_hw[:, 0], h)
    w0, w1 = ((1.0 - a) * keep).astype(dt), (a * keep).astype(dt)
    x = _blend(jnp.take_along_axis(x, i0[:, :, None, None], axis=1),
               jnp.take_along_axis(x, i1[:, :, None, None], axis=1), w0[:, :, None, None], w1[:, :, None, None])
    i0, i1, a, keep = _taps_dynamic(valid_hw[:, 1], w)
    w0, w1 = ((1.0 - a) * keep).astype(dt), (a * keep).astype(dt)
    return _blend(jnp.take_along_axis(x, i0[:, None, :, None], axis=2),
                  jnp.take_along_axis(x, i1[:, None, :, None], axis=2), w0[:, None, :, None], w1[:, None, :, None])
