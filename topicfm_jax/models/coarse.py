"""Coarse matching: dual softmax, border removal, mutual nearest neighbours, match buffer.

conf [B, L, S] with L = h0*w0 and S = h1*w1 coarse cells (cell i = y * w + x).
The buffer has a static size M; its slots are sorted by confidence (descending), invalid
slots have valid=False and confidence 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from topicfm_jax.precision import dot_precision, product_operands
from topicfm_jax.utils.chunks import from_chunks, num_chunks, to_chunks

NEG_INF_FILL = -1e9


def dual_softmax(feat0, feat1, mask0=None, mask1=None, pair_mask=None, policy: str = "exact"):
    """conf = softmax_L(sim) * softmax_S(sim), sim = f0 f1^T / sqrt(C).

    feat0 [B, L, C], feat1 [B, S, C], masks [B, L] / [B, S] (True = real) -> [B, L, S] float32.
    `pair_mask` [B, L, S] (training: same hard topic) also fills -1e9 where False. `policy`: the
    precision policy of the similarity (see `similarity`).
    """
    sim = similarity(feat0, feat1, policy)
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
    m = mutual_nn_mask(conf, hw0_c, hw1_c, thr, border_rm, mask0_c, mask1_c)
    row_valid = m.any(axis=2)
    row_j = jnp.argmax(m, axis=2).astype(jnp.int32)
    row_conf = jnp.take_along_axis(conf, row_j[..., None], axis=2)[..., 0]
    return rows_to_buffer(row_valid, row_j, row_conf, hw0_c, hw1_c, scale, max_matches)


def similarity(feat0, feat1, policy: str = "exact"):
    """sim [B, L, S] = f0 f1^T / sqrt(C) in float32.

    feat0 is scaled before the product (exact when sqrt(C) is a power of two, as for C = 256).
    'exact': the product at HIGHEST precision in the features' dtype; 'fast': bfloat16 operands,
    float32 accumulation (`topicfm_jax.precision`).
    """
    c = feat0.shape[-1]
    f0 = feat0 * jnp.asarray(1.0 / c**0.5, feat0.dtype)
    f0, f1 = product_operands(policy, "similarity", f0, feat1)
    return jnp.einsum("blc,bsc->bls", f0, f1, precision=dot_precision(policy),
                      preferred_element_type=jnp.float32)


def coarse_matches(feat0, feat1, hw0_c, hw1_c, scale: float, thr, border_rm, max_matches=None, mask0_c=None,
                   mask1_c=None, rows_per_block: int | None = None, keep_sim: bool | None = None,
                   col_tile: int | None = None, keep_bytes: int | None = None, policy: str = "exact"):
    """`match_buffer(dual_softmax(feat0, feat1, ...), ...)` without forming the [B, L, S] confidences.

    log conf_ij = 2 sim_ij - r_i - c_j, with r, c the row and column log-sum-exp of sim. So the
    row maximum of conf is at argmax_j (2 sim_ij - c_j), and (i, j) is the maximum of its column
    when 2 sim_ij - r_i equals max_i' (2 sim_i'j - r_i'). t = 2 sim is the only [L, S] quantity; the
    rest are plain max / sum reductions over it (t - r_i is computed the same way on both sides of the
    equality test, so it is exact). Same matches as the two-softmax route, except for exact ties
    of conf within a row, where the first maximum is taken.
    Rows go in blocks (`rows_per_block`, default ROWS_PER_BLOCK; 0 = all rows), two passes over the
    blocks (the column log-sum-exp accumulates online), so that the reductions read cache-resident
    blocks instead of a [L, S] matrix of up to a gigabyte; each block's columns go in tiles of at most
    `col_tile` (default COL_TILE; 0 = all columns). The first pass keeps its blocks of t for the second
    when they fit in `keep_bytes` (default KEEP_BYTES; 0 = always) or when `keep_sim` says so;
    otherwise the second pass computes them again (the GEMM twice, no [L, S] array). These defaults
    are the CPU's; GPUs and TPUs take one block and one tile (`ExecutionConfig`). `policy`: the
    precision policy of the GEMM ('exact': float32 operands at HIGHEST; 'fast': bfloat16 operands;
    float32 accumulation and t either way).
    feat0 [B, L, C], feat1 [B, S, C], coarse masks [B, h, w] (True = real).
    """
    B, L, C = feat0.shape
    S = feat1.shape[1]
    has_mask = mask0_c is not None and mask1_c is not None
    m0 = mask0_c.reshape(B, L) if has_mask else jnp.ones((B, L), bool)
    m1 = mask1_c.reshape(B, S) if has_mask else jnp.ones((B, S), bool)
    # Columns go in k tiles of T <= COL_TILE (XLA:CPU's column reductions slow down 3-10x past 16384
    # columns); the filler columns that round S up to k T are padding that no reduction sees.
    col_tile = COL_TILE if col_tile is None else col_tile
    k = num_chunks(S, col_tile) if col_tile > 0 else 1
    T = num_chunks(S, k)
    m1_t = jnp.pad(m1, ((0, 0), (0, k * T - S)))
    # t = 2 sim from the GEMM (2 / sqrt(C) is a power of two for C = 4^k: exact). Padding enters
    # as -1e9 through two extra feature columns, so every reduction below is over t alone.
    f0, f1 = product_operands(policy, "similarity", feat0 * jnp.asarray(2.0 / C**0.5, feat0.dtype), feat1,
                              exact_dtype=jnp.float32)
    f1 = jnp.pad(f1, ((0, 0), (0, k * T - S), (0, 0)))
    dt = f0.dtype
    if has_mask or k * T > S:
        pad0 = jnp.where(m0, 0.0, 2 * NEG_INF_FILL).astype(dt)[..., None]
        pad1 = jnp.where(m1_t, 0.0, 2 * NEG_INF_FILL).astype(dt)[..., None]
        # [f0, pad0, 1, 0...] . [f1, 1, pad1, 0...]: six zero columns make K = C + 8, a GEMM-friendly width
        f0 = jnp.concatenate([f0, pad0, jnp.ones_like(pad0), jnp.zeros((B, L, 6), dt)], axis=-1)
        f1 = jnp.concatenate([f1, jnp.ones_like(pad1), pad1, jnp.zeros((B, k * T, 6), dt)], axis=-1)
    if rows_per_block is None:
        rows_per_block = ROWS_PER_BLOCK
    n = min(rows_per_block, L) if rows_per_block > 0 else L
    if keep_sim is None:
        keep_bytes = KEEP_BYTES if keep_bytes is None else keep_bytes
        # float32 blocks, padded rows too
        keep_sim = keep_bytes <= 0 or B * num_chunks(L, n) * n * k * T * 4 <= keep_bytes
    f1 = f1.reshape(B, k, T, f1.shape[-1])
    row_j, t_ij, col_max, c = _mutual_parts(f0, f1, m0, m1_t.reshape(B, k, T), n, keep_sim, dot_precision(policy))
    col_max, c = col_max.reshape(B, k * T)[:, :S], c.reshape(B, k * T)[:, :S]
    row_conf = jnp.exp(t_ij - jnp.take_along_axis(c, row_j, axis=1))
    keep0 = border_keep(hw0_c, border_rm, mask0_c) & m0
    keep1 = border_keep(hw1_c, border_rm, mask1_c) & m1
    mutual = t_ij == jnp.take_along_axis(col_max, row_j, axis=1)
    row_valid = mutual & (row_conf > thr) & keep0 & jnp.take_along_axis(keep1, row_j, axis=1)
    return rows_to_buffer(row_valid, row_j, row_conf, hw0_c, hw1_c, scale, max_matches)


# The defaults of `coarse_matches`, tuned for XLA:CPU (`chunks.CPU_EXECUTION` holds the same values)
ROWS_PER_BLOCK = 256  # rows of the similarity per block of `coarse_matches`
COL_TILE = 8192  # most columns per tile of a block
KEEP_BYTES = 1 << 28  # up to this size (256 MB) the first pass keeps t for the second, which then skips the GEMM


def _row_parts(t, c, r):
    """For a block t [B, k, l, T] of 2 sim (k column tiles of T): first j at each row's max of
    t - c_j, t_ij - r_i there, and each column's max of t - r_i over the block's rows.
    c [B, k, T], r [B, l] -> row_j [B, l] (j = tile * T + column), t_ij [B, l], [B, k, T]."""
    B, k, n, T = t.shape
    row_t = t - c[:, :, None, :]
    row_max = row_t.max(axis=3).max(axis=1)
    # first j at the row maximum, as a float min-reduction (indices < 2^24 are exact): XLA:CPU runs
    # it far faster than argmax's variadic reduce or an int32 min
    j = (jnp.arange(k)[:, None] * T + jnp.arange(T)).astype(jnp.float32)[None, :, None, :]
    row_j = jnp.where(row_t == row_max[:, None, :, None], j, float(k * T)).min(axis=3).min(axis=1).astype(jnp.int32)
    t_j = jnp.take_along_axis(t, (row_j % T)[:, None, :, None], axis=3)[..., 0]  # [B, k, l]: column j % T of each tile
    t_ij = jnp.take_along_axis(t_j, (row_j // T)[:, None, :], axis=1)[:, 0] - r
    return row_j, t_ij, (t - r[:, None, :, None]).max(axis=2)


def _fix_padding(r, c, m0, m1):
    # padded rows / columns never win a maximum (and never match: row_valid needs m0 and m1)
    return jnp.where(m0, r, -NEG_INF_FILL), jnp.where(m1, c, -NEG_INF_FILL)


def _mutual_parts(f0, f1, m0, m1, n: int, keep: bool, precision=jax.lax.Precision.HIGHEST):
    """Row maxima, their t_ij - r_i, column maxima and c, over blocks of n rows of t = f0 f1^T.

    f0 [B, L, C'], f1 [B, k, T, C'] (k column tiles), m0 [B, L], m1 [B, k, T] -> row_j, t_ij
    [B, L], col_max, c [B, k, T]. Two passes (lax.scan): the first takes the row log-sum-exp r and
    the column log-sum-exp c online, the second the maxima, which need c and r. With `keep` the
    first pass returns its blocks of t for the second; otherwise the GEMM runs in both. Rows added
    to fill the last block are left out of every reduction. One block is one pass of each (no loop).
    """
    B, L, _ = f0.shape
    k, T = f1.shape[1:3]
    blocks = to_chunks(f0, n, axis=1)  # [nb, B, n, C']
    real = to_chunks(jnp.ones((B, L), bool), n, axis=1)  # False on the filler rows

    def sim(fb, rb):  # [B, k, n, T]
        # the tiles as a GEMM batch dimension (with k as a free dimension XLA:CPU's GEMM is slower)
        fk = jnp.broadcast_to(fb[:, None], (fb.shape[0], k, *fb.shape[1:]))
        t = jnp.einsum("bklc,bksc->bkls", fk, f1, precision=precision, preferred_element_type=jnp.float32)
        return jnp.where(rb[:, None, :, None], t, 4 * NEG_INF_FILL)

    def pass1(carry, xs):  # row log-sum-exp; online column log-sum-exp
        cm, cs = carry
        t2 = sim(*xs)
        t = 0.5 * t2
        bm = jnp.maximum(cm, t.max(axis=2))
        cs = cs * jnp.exp(cm - bm) + jnp.exp(t - bm[:, :, None, :]).sum(axis=2)
        rm = t.max(axis=3).max(axis=1)  # finite: padding is a finite fill
        r = rm + jnp.log(jnp.exp(t - rm[:, None, :, None]).sum(axis=3).sum(axis=1))
        return (bm, cs), (r, t2 if keep else None)

    init = (jnp.full((B, k, T), -jnp.inf, jnp.float32), jnp.zeros((B, k, T), jnp.float32))
    (cm, cs), (r, kept) = _scan(pass1, init, (blocks, real))
    r, c = _fix_padding(from_chunks(r, L, axis=1), cm + jnp.log(cs), m0, m1)

    def pass2(col_max, xs):
        fb, rb, r_b, t2 = xs
        row_j, t_ij, cmax = _row_parts(sim(fb, rb) if t2 is None else t2, c, r_b)
        return jnp.maximum(col_max, cmax), (row_j, t_ij)

    col_max, (row_j, t_ij) = _scan(pass2, jnp.full((B, k, T), -jnp.inf, jnp.float32),
                                   (blocks, real, to_chunks(r, n, axis=1), kept))
    return from_chunks(row_j, L, axis=1), from_chunks(t_ij, L, axis=1), col_max, c


def _scan(f, init, xs):
    """jax.lax.scan(f, init, xs), with one step called directly (no loop for the one-block case)."""
    if jax.tree.leaves(xs)[0].shape[0] > 1:
        return jax.lax.scan(f, init, xs)
    carry, ys = f(init, jax.tree.map(lambda a: a[0], xs))
    return carry, jax.tree.map(lambda a: a[None], ys)


def rows_to_buffer(row_valid, row_j, row_conf, hw0_c, hw1_c, scale: float, max_matches=None):
    """Per-row matches (valid [B, L], j [B, L], confidence [B, L]) -> CoarseMatches of M slots, sorted."""
    B, L = row_valid.shape
    M = min(L, hw1_c[0] * hw1_c[1]) if max_matches is None else int(max_matches)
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
