"""Coarse matching: dual softmax, border removal, mutual nearest neighbours, match buffer.

conf [B, L, S] with L = h0*w0 and S = h1*w1 coarse cells (cell i = y * w + x).
The buffer has a static size M; its slots are sorted by confidence (descending), invalid
slots have valid=False and confidence 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

NEG_INF_FILL = -1e9


def dual_softmax(feat0, feat1, mask0=None, mask1=None, pair_mask=None):
    """conf = softmax_L(sim) * softmax_S(sim), sim = f0 f1^T / sqrt(C).

    feat0 [B, L, C], feat1 [B, S, C], masks [B, L] / [B, S] (True = real) -> [B, L, S] float32.
    `pair_mask` [B, L, S] (training: same hard topic) also fills -1e9 where False.
    """
    c = feat0.shape[-1]
    sim = jnp.einsum("blc,bsc->bls", feat0, feat1, precision=jax.lax.Precision.HIGHEST).astype(jnp.float32)
    sim = sim / jnp.sqrt(jnp.float32(c))
    valid = None
    if mask0 is not None and mask1 is not None:
        valid = mask0[:, :, None] & mask1[:, None, :]
    if pair_mask is not None:
        valid = pair_mask if valid is None else valid & pair_mask
    if valid is not None:
        sim = jnp.where(valid, sim, NEG_INF_FILL)
    return jax.nn.softmax(sim, axis=1) * jax.nn.softmax(sim, axis=2)


def border_keep(hw_c: tuple[int, int], border_rm: int, mask=None):
    """[B?, h*w] bool: cells at least `border_rm` cells inside the (unpadded) image.

    With a padding mask [B, h, w] the valid extent per image is (max column sum, max row sum),
    as the reference's `mask_border_with_padding` computes it.
    """
    h, w = hw_c
    ys = jnp.arange(h)[:, None]
    xs = jnp.arange(w)[None, :]
    if mask is None:
        keep = (ys >= border_rm) & (ys < h - border_rm) & (xs >= border_rm) & (xs < w - border_rm)
        return keep.reshape(1, h * w)
    hs = mask.sum(axis=1).max(axis=-1)[:, None, None]
    ws = mask.sum(axis=2).max(axis=-1)[:, None, None]
    keep = (ys >= border_rm) & (ys < hs - border_rm) & (xs >= border_rm) & (xs < ws - border_rm)
    if border_rm <= 0:
        keep = jnp.ones_like(keep)
    return keep.reshape(mask.shape[0], h * w)


@struct.dataclass
class CoarseMatches:
    """Fixed-size coarse match buffer. All [B, M] except keypoints [B, M, 2]."""

    i_ids: jax.Array
    j_ids: jax.Array
    confidence: jax.Array
    valid: jax.Array
    mkpts0_c: jax.Array
    mkpts1_c: jax.Array


def mutual_nn_mask(conf, hw0_c, hw1_c, thr, border_rm, mask0_c=None, mask1_c=None):
    """[B, L, S] bool: conf > thr, inside the borders, and the max of its row and of its column."""
    keep0 = border_keep(hw0_c, border_rm, mask0_c)
    keep1 = border_keep(hw1_c, border_rm, mask1_c)
    m = (conf > thr) & keep0[:, :, None] & keep1[:, None, :]
    m = m & (conf == conf.max(axis=2, keepdims=True)) & (conf == conf.max(axis=1, keepdims=True))
    return m


def match_buffer(conf, hw0_c, hw1_c, scale: float, thr, border_rm, max_matches=None, mask0_c=None, mask1_c=None):
    """Mutual-NN matches of conf [B, L, S] into a buffer of M = max_matches (default min(L, S)) slots.

    For each row i the first j that passes is taken (as `mask.max(dim=2)` does); each j can be the
    column max of one row only (ties aside), so M = min(L, S) holds every match.
    `scale` maps coarse cells to input pixels (image0's ratio, used for both images as the reference).
    """
    B, L, S = conf.shape
    M = min(L, S) if max_matches is None else int(max_matches)
    m = mutual_nn_mask(conf, hw0_c, hw1_c, thr, border_rm, mask0_c, mask1_c)
    row_valid = m.any(axis=2)
    row_j = jnp.argmax(m, axis=2).astype(jnp.int32)
    row_conf = jnp.take_along_axis(conf, row_j[..., None], axis=2)[..., 0]
    score = jnp.where(row_valid, row_conf, -1.0)
    k = min(M, L)
    _, i_ids = jax.lax.top_k(score, k)
    i_ids = i_ids.astype(jnp.int32)
    if k < M:  # more slots than rows: pad with invalid slots
        i_ids = jnp.concatenate([i_ids, jnp.zeros((B, M - k), jnp.int32)], axis=1)
    valid = jnp.take_along_axis(row_valid, i_ids, axis=1)
    if k < M:
        valid = valid & (jnp.arange(M) < k)[None]
    j_ids = jnp.take_along_axis(row_j, i_ids, axis=1)
    mconf = jnp.where(valid, jnp.take_along_axis(row_conf, i_ids, axis=1), 0.0)
    return CoarseMatches(
        i_ids=i_ids,
        j_ids=j_ids,
        confidence=mconf,
        valid=valid,
        mkpts0_c=cell_to_pixel(i_ids, hw0_c[1], scale),
        mkpts1_c=cell_to_pixel(j_ids, hw1_c[1], scale),
    )


def cell_to_pixel(ids, w: int, scale: float):
    """Cell index [...] -> (x, y) pixel [..., 2] = (i % w, i // w) * scale."""
    return jnp.stack([ids % w, ids // w], axis=-1).astype(jnp.float32) * scale
