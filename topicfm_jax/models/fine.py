"""Fine stage: 5x5 windows at the match-buffer slots, two fine cross layers, expectation + std.

Windows are gathered directly at the slots (no full unfold): coarse cell (y, x) is centred on
fine pixel (stride*y, stride*x), stride = H_f / H_c (4), zero padding outside the map, taps in
row-major (ky, kx) order. M slots per pair, W*W = WW taps, Cf channels.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.models.attention import EncoderLayer
from topicfm_jax.precision import dot_precision


def pad_for_windows(feat_f, window: int):
    """[B, Hf, Wf, Cf] -> [B, Hf + 2r, Wf + 2r, Cf], zero border r = window // 2 (for `gather_windows`)."""
    r = window // 2
    return jnp.pad(feat_f, ((0, 0), (r, r), (r, r), (0, 0)))


def gather_windows(feat_f, ids, w_c: int, stride: int, window: int, b_ids=None, padded: bool = False):
    """feat_f [B, Hf, Wf, Cf], ids [B, M] (coarse cell) -> [B, M, window*window, Cf].

    With `b_ids` (same shape as ids: the image of each id) ids may have any shape [...] and the
    result is [..., window*window, Cf]. `padded=True`: feat_f is already `pad_for_windows`'d.
    """
    fp = feat_f if padded else pad_for_windows(feat_f, window)
    cy = (ids // w_c) * stride  # in padded coordinates this is the window's top-left row
    cx = (ids % w_c) * stride
    d = jnp.arange(window)
    ys = cy[..., None, None] + d[:, None]
    xs = cx[..., None, None] + d[None, :]
    if b_ids is None:
        b_ids = jnp.broadcast_to(jnp.arange(feat_f.shape[0])[:, None], ids.shape)
    win = fp[b_ids[..., None, None], ys, xs]  # [..., W, W, Cf]
    return win.reshape(*ids.shape, window * window, feat_f.shape[-1])


class FineTransformer(nn.Module):
    """Always two cross layers (the reference ignores fine.layer_names): f0 = L0(f0, f1); f1 = L1(f1, f0).

    f0, f1 [N, WW, Cf] -> same.
    """

    d_model: int
    nhead: int
    attention: str = "linear"
    dtype: Any = None
    precision: str = "exact"

    def setup(self):
        kw = dict(dtype=self.dtype, precision=self.precision)
        self.layers = [EncoderLayer(self.d_model, self.nhead, self.attention, **kw) for _ in range(2)]

    def __call__(self, f0, f1):
        f0 = self.layers[0](f0, f1)
        f1 = self.layers[1](f1, f0)
        return f0, f1


def _grid(window: int) -> np.ndarray:
    """[WW, 2] (x, y) align-corners grid in [-1, 1], row-major taps."""
    lin = np.linspace(-1.0, 1.0, window, dtype=np.float32)
    gy, gx = np.meshgrid(lin, lin, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)


def fine_expectation(f0, f1, policy: str = "exact"):
    """f0, f1 [..., WW, Cf] (after the fine transformer) -> expec_f [..., 3] = (x, y, std).

    Heatmap = softmax(f0[centre] . f1 / sqrt(Cf)) over the WW taps; (x, y) its expectation on the
    align-corners grid; std = sum over x, y of sqrt(clamp(E[g^2] - E[g]^2, 1e-10)). `policy`: the
    precision policy of the products (`topicfm_jax.precision`).
    """
    ww, c = f0.shape[-2], f0.shape[-1]
    window = int(round(ww**0.5))
    centre = f0[..., ww // 2, :]
    hp = dot_precision(policy)
    sim = jnp.einsum("...c,...rc->...r", centre, f1, precision=hp, preferred_element_type=jnp.float32)
    heat = jax.nn.softmax(sim / jnp.sqrt(jnp.float32(c)), axis=-1)
    g = jnp.asarray(_grid(window))
    mean = jnp.einsum("...r,rd->...d", heat, g, precision=hp)
    var = jnp.einsum("...r,rd->...d", heat, g**2, precision=hp) - mean**2
    std = jnp.sqrt(jnp.maximum(var, 1e-10)).sum(-1)
    return jnp.concatenate([mean, std[..., None]], axis=-1)


def refine_keypoints(mkpts1_c, expec_f, window: int, scale_f: float):
    """mkpts1_f = mkpts1_c + (x, y) * (W // 2) * scale_f, with scale_f = H_i / H_f (image0's, as the reference)."""
    return mkpts1_c + expec_f[..., :2] * (window // 2) * scale_f
