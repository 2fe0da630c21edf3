"""Training ground truth at the coarse (1/8) and fine (1/2) levels, as static-shape jnp functions.

Conventions (shared with the model):
- Coarse cell index `i = y * w + x` on a grid of `w` columns. The cell's image point is
  `(8 * x, 8 * y)` (the LoFTR convention, not the cell centre). `L = h0 * w0`, `S = h1 * w1`.
- Padding masks at 1/8 resolution, `mask [B, h, w]` bool, True = real image. Padded cells get no GT.
- Pixel coordinates follow OpenCV: pixel (x, y) has its centre at integer (x, y).

The coarse GT is a per-row index: for each image0 cell `i`, `j_ids[b, i]` is its ground-truth cell in
image1 and `valid[b, i]` says whether it has one. The mutual (round trip) check makes the ground truth
one-to-one, so this holds exactly the same information as LoFTR's dense `conf_matrix_gt [B, L, S]`
(see `dense_conf_gt`). Everything is jittable with static shapes; per-pair functions are vmapped.

Rounding to the nearest cell uses `jnp.round` (round half to even, like `torch.round`). A warp that
lands exactly half-way between two cells therefore rounds towards the even cell, and the round trip
then succeeds only for part of the cells (e.g. a pure (12, 8) px shift: only even columns are mutual).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

from topicfm_jax.config import COARSE_STRIDE, FINE_STRIDE

# Depth-consistency rule of LoFTR: |d_computed - d_sampled| / d_sampled < DEPTH_REL_THR.
DEPTH_REL_THR = 0.2
_COORD_CLIP = 1e6  # warped coordinates are clipped to +-this before rounding (keeps int32 casts defined)
_Z_EPS = 1e-8


@struct.dataclass
class CoarseGT:
    """Coarse ground truth of a batch of pairs (a pytree; every field is an array).

    j_ids:      [B, L] int32  GT cell in image1 of each image0 cell (0 where `valid` is False).
    valid:      [B, L] bool   image0 cell i has a (mutual, in-bounds, unpadded) GT match j_ids[b, i].
    w_pt0_i:    [B, L, 2] float32  image0 cell points warped into image1 pixels. Homography GT: the
                exact warp (0 only beyond the horizon). Depth GT: 0 wherever the depth warp fails
                (zero depth, behind camera 1, outside image1, inconsistent depth), as LoFTR.
    pt1_i:      [B, S, 2] float32  image1 cell points (8 * x, 8 * y).
    warp_valid: [B, L] bool   cell i is real and its warp w_pt0_i is trustworthy and lands on a
                real (unpadded) cell of image1's grid, before the mutual check (used to mask fine
                targets of slots that the model fills with predicted, possibly non-GT, matches).
    """

    j_ids: jax.Array
    valid: jax.Array
    w_pt0_i: jax.Array
    pt1_i: jax.Array
    warp_valid: jax.Array

    @property
    def num_matches(self) -> jax.Array:
        """[B] int32 number of GT matches per pair."""
        return self.valid.sum(-1).astype(jnp.int32)


def grid_points(h: int, w: int, stride: int = COARSE_STRIDE) -> jax.Array:
    """Cell points of an h x w grid in image pixels: [h * w, 2] float32 (x, y) = stride * (col, row),
    ordered i = row * w + col."""
    ys, xs = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    return (jnp.stack([xs.reshape(-1), ys.reshape(-1)], -1) * stride).astype(jnp.float32)


def dense_conf_gt(gt: CoarseGT, n_cells1: int) -> jax.Array:
    """LoFTR's dense GT matrix: [B, L, S] bool, True at (b, i, j_ids[b, i]) where valid."""
    onehot = jax.nn.one_hot(gt.j_ids, n_cells1, dtype=jnp.bool_)
    return onehot & gt.valid[..., None]


# ---------------------------------------------------------------------------------------------------
# shared helpers (single pair)


def _check_hw(name: str, hw) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a static pair of ints (h, w), got {hw!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"{name} must be positive, got {hw!r}")
    return h, w


def _mask_or_ones(mask, batch: int, hw: tuple[int, int], name: str) -> jax.Array:
    if mask is None:
        return jnp.ones((batch, hw[0] * hw[1]), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (batch, *hw):
        raise ValueError(f"{name} must have shape [B, h, w] = {(batch, *hw)}, got {mask.shape}")
    return mask.reshape(batch, -1).astype(bool)


def _nearest_cell(pts: jax.Array, h: int, w: int, stride: int = COARSE_STRIDE):
    """pts [N, 2] pixels -> (index [N] int32 (0 when outside), inside [N] bool)."""
    c = jnp.round(jnp.clip(pts, -_COORD_CLIP, _COORD_CLIP) / stride).astype(jnp.int32)
    cx, cy = c[:, 0], c[:, 1]
    inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    return jnp.where(inside, cy * w + cx, 0), inside


def _mutual(j_of_i, ok0, i_of_j, ok1):
    """Round-trip check. j_of_i [L] int32, ok0 [L] bool, i_of_j [S] int32, ok1 [S] bool -> [L] bool."""
    back = jnp.take(i_of_j, j_of_i)
    return ok0 & jnp.take(ok1, j_of_i) & (back == jnp.arange(j_of_i.shape[0]))


def _gt_from_warps(w0, wv0, w1, wv1, m0, m1, hw0, hw1):
    """Combine the two warps of one pair into its GT.

    w0 [L, 2] image0 points in image1, wv0 [L] warp defined; w1 [S, 2], wv1 [S] the reverse;
    m0 [L], m1 [S] real-cell masks.
    """
    j_of_i, in1 = _nearest_cell(w0, *hw1)
    i_of_j, in0 = _nearest_cell(w1, *hw0)
    ok0 = wv0 & m0 & in1 & jnp.take(m1, j_of_i)
    ok1 = wv1 & m1 & in0 & jnp.take(m0, i_of_j)
    valid = _mutual(j_of_i, ok0, i_of_j, ok1)
    return jnp.where(valid, j_of_i, 0).astype(jnp.int32), valid, ok0


# ---------------------------------------------------------------------------------------------------
# (a) homography


def _warp_homography(H: jax.Array, pts: jax.Array, ref: jax.Array):
    """Apply H [3, 3] to pts [N, 2]; returns (warped [N, 2], defined [N] bool).

    A homography is defined up to scale, including its sign. We orient it so that the reference point
    `ref [2]` (the centre of the source image) maps with a positive third coordinate; points with a
    non-positive third coordinate lie beyond the horizon line and have no image.
    """
    hom = jnp.concatenate([pts, jnp.ones_like(pts[:, :1])], -1) @ H.T
    z_ref = H[2, 0] * ref[0] + H[2, 1] * ref[1] + H[2, 2]
    sign = jnp.where(z_ref < 0, -1.0, 1.0)
    z = hom[:, 2] * sign
    ok = z > _Z_EPS
    xy = hom[:, :2] * sign / jnp.where(ok, z, 1.0)[:, None]
    ok = ok & jnp.all(jnp.isfinite(xy), -1)
    xy = jnp.where(ok[:, None], xy, 0.0)
    # Inside the target image on the low side too: without this, points in (-4, 0) px would round onto
    # cell column/row 0. (On the high side the grid rounding is the stricter bound.)
    return xy, ok & jnp.all(xy >= 0, -1)


def homography_gt(H_0to1, hw0_c, hw1_c, mask0=None, mask1=None) -> CoarseGT:
    """Coarse GT of pairs related by a homography.

    H_0to1: [B, 3, 3] maps image0 pixels to image1 pixels (OpenCV convention).
    hw0_c, hw1_c: static (h, w) of the coarse grids (image size / 8).
    mask0: [B, h0, w0] bool or None (all real); mask1: [B, h1, w1] bool or None.

    Cell i is valid when H maps its point in front of the horizon to x, y >= 0, it rounds to a real
    cell j of image1's grid, and H^-1 maps j's point back (by the same rules) to a cell that rounds to i.
    On a plane seen by two cameras this agrees with `depth_pose_gt`, except that the depth rule
    (LoFTR's) also drops points landing exactly on x = 0 or y = 0.
    """
    hw0, hw1 = _check_hw("hw0_c", hw0_c), _check_hw("hw1_c", hw1_c)
    return _homography_gt(H_0to1, hw0, hw1, mask0, mask1)


@partial(jax.jit, static_argnames=("hw0", "hw1"))
def _homography_gt(H_0to1, hw0, hw1, mask0, mask1) -> CoarseGT:
    H = jnp.asarray(H_0to1, jnp.float32)
    if H.ndim != 3 or H.shape[1:] != (3, 3):
        raise ValueError(f"H_0to1 must have shape [B, 3, 3], got {H.shape}")
    B = H.shape[0]
    m0 = _mask_or_ones(mask0, B, hw0, "mask0")
    m1 = _mask_or_ones(mask1, B, hw1, "mask1")
    pt0, pt1 = grid_points(*hw0), grid_points(*hw1)
    c0 = jnp.array([(hw0[1] - 1) * COARSE_STRIDE / 2, (hw0[0] - 1) * COARSE_STRIDE / 2], jnp.float32)
    c1 = jnp.array([(hw1[1] - 1) * COARSE_STRIDE / 2, (hw1[0] - 1) * COARSE_STRIDE / 2], jnp.float32)

    def one(Hb, m0b, m1b):
        w0, wv0 = _warp_homography(Hb, pt0, c0)
        w1, wv1 = _warp_homography(jnp.linalg.inv(Hb), pt1, c1)
        j, valid, wvalid = _gt_from_warps(w0, wv0, w1, wv1, m0b, m1b, hw0, hw1)
        return j, valid, w0, wvalid

    j, valid, w0, wvalid = jax.vmap(one)(H, m0, m1)
    return CoarseGT(j, valid, w0, jnp.broadcast_to(pt1, (B, *pt1.shape)), wvalid)


# ---------------------------------------------------------------------------------------------------
# (b) depth + pose


def _warp_depth(pts, depth_a, depth_b, K_a, K_b, T_ab, scale_a, scale_b, img_hw_b):
    """Warp pixel points of image a into image b through depth (LoFTR's warp_kpts).

    pts [N, 2] image-a pixels; depth_a [Da_h, Da_w], depth_b [Db_h, Db_w], where image pixel p has
    its depth at depth pixel p * scale ([2] (x, y) factors, 1 when depth is at image resolution);
    K_a, K_b [3, 3] intrinsics of the images (not of the depth maps); T_ab [4, 4]; img_hw_b: static
    (H, W) of image b. Returns (warped [N, 2] in image-b pixels (0 where invalid), valid [N] bool).
    Valid = nonzero depth at round(p * scale_a), in front of camera b, strictly inside image b
    (0 < x < W - 1, 0 < y < H - 1), and the depth of the transformed point agrees within 20 % with
    depth_b at the truncated pixel (as LoFTR's .long()) of w * scale_b.
    """
    Ha, Wa = depth_a.shape
    Hb, Wb = depth_b.shape
    qa = jnp.round(pts * scale_a).astype(jnp.int32)
    in_a = (qa[:, 0] >= 0) & (qa[:, 0] < Wa) & (qa[:, 1] >= 0) & (qa[:, 1] < Ha)
    d = depth_a[jnp.clip(qa[:, 1], 0, Ha - 1), jnp.clip(qa[:, 0], 0, Wa - 1)]
    nonzero = in_a & (d > 0)
    hom = jnp.stack([pts[:, 0] * d, pts[:, 1] * d, d], -1)  # [N, 3]
    X_a = hom @ jnp.linalg.inv(K_a).T
    X_b = X_a @ T_ab[:3, :3].T + T_ab[:3, 3]
    z = X_b[:, 2]
    front = z > _Z_EPS
    uvw = X_b @ K_b.T
    w = uvw[:, :2] / jnp.where(front, uvw[:, 2], 1.0)[:, None]
    w = jnp.clip(jnp.where(jnp.isfinite(w), w, -1.0), -_COORD_CLIP, _COORD_CLIP)
    H_img, W_img = img_hw_b
    covis = (w[:, 0] > 0) & (w[:, 0] < W_img - 1) & (w[:, 1] > 0) & (w[:, 1] < H_img - 1)
    qb = (w * scale_b).astype(jnp.int32)  # truncation; w > 0 here wherever it matters
    in_b = (qb[:, 0] < Wb) & (qb[:, 1] < Hb)
    d_b = depth_b[jnp.clip(qb[:, 1], 0, Hb - 1), jnp.clip(qb[:, 0], 0, Wb - 1)]
    consistent = in_b & (d_b > 0) & (jnp.abs(d_b - z) < DEPTH_REL_THR * d_b)
    valid = nonzero & front & covis & consistent
    return jnp.where(valid[:, None], w, 0.0), valid


def depth_pose_gt(
    depth0,
    depth1,
    K0,
    K1,
    T_0to1,
    T_1to0,
    hw0_c,
    hw1_c,
    mask0=None,
    mask1=None,
    *,
    scale0=None,
    scale1=None,
) -> CoarseGT:
    """Coarse GT from depth maps and relative pose (LoFTR / TopicFM `spvs_coarse`).

    depth0: [B, D0h, D0w], depth1: [B, D1h, D1w] float (0 = no depth). K0, K1: [B, 3, 3] intrinsics
    of the (resized) images. T_0to1, T_1to0: [B, 4, 4] (X1 = R X0 + t). hw0_c, hw1_c: static coarse
    grid sizes (h, w); the images are (8 h) x (8 w). mask0 [B, h0, w0], mask1 [B, h1, w1] bool or None.
    scale0, scale1: [B, 2] (x, y) or None: image pixel p has its depth at depth pixel p * scale (the
    MegaDepth reader's convention: native-resolution depth, K scaled to the resized image); None
    means the depth maps are at image resolution.

    Image0's cell points are warped into image1 (see `_warp_depth` for the per-point checks), rounded
    to the nearest image1 cell; image1's cell points are warped back the same way with T_1to0, and
    a cell is a GT match only when the round trip returns to it and both cells are real.
    """
    hw0, hw1 = _check_hw("hw0_c", hw0_c), _check_hw("hw1_c", hw1_c)
    return _depth_pose_gt(depth0, depth1, K0, K1, T_0to1, T_1to0, hw0, hw1, mask0, mask1, scale0, scale1)


@partial(jax.jit, static_argnames=("hw0", "hw1"))
def _depth_pose_gt(depth0, depth1, K0, K1, T_0to1, T_1to0, hw0, hw1, mask0, mask1, scale0, scale1):
    depth0 = jnp.asarray(depth0, jnp.float32)
    depth1 = jnp.asarray(depth1, jnp.float32)
    if depth0.ndim != 3 or depth1.ndim != 3:
        raise ValueError(f"depth0/depth1 must be [B, H, W], got {depth0.shape} and {depth1.shape}")
    B = depth0.shape[0]
    if depth1.shape[0] != B:
        raise ValueError(f"depth1 batch {depth1.shape[0]} != depth0 batch {B}")
    ones = jnp.ones((B, 2), jnp.float32)
    arrs = {}
    for name, a, shape in (
        ("K0", K0, (3, 3)),
        ("K1", K1, (3, 3)),
        ("T_0to1", T_0to1, (4, 4)),
        ("T_1to0", T_1to0, (4, 4)),
        ("scale0", ones if scale0 is None else scale0, (2,)),
        ("scale1", ones if scale1 is None else scale1, (2,)),
    ):
        a = jnp.asarray(a, jnp.float32)
        if a.shape != (B, *shape):
            raise ValueError(f"{name} must have shape {(B, *shape)}, got {a.shape}")
        arrs[name] = a
    m0 = _mask_or_ones(mask0, B, hw0, "mask0")
    m1 = _mask_or_ones(mask1, B, hw1, "mask1")
    pt0, pt1 = grid_points(*hw0), grid_points(*hw1)
    img0 = (hw0[0] * COARSE_STRIDE, hw0[1] * COARSE_STRIDE)
    img1 = (hw1[0] * COARSE_STRIDE, hw1[1] * COARSE_STRIDE)

    def one(d0, d1, k0, k1, t01, t10, s0, s1, m0b, m1b):
        w0, wv0 = _warp_depth(pt0, d0, d1, k0, k1, t01, s0, s1, img1)
        w1, wv1 = _warp_depth(pt1, d1, d0, k1, k0, t10, s1, s0, img0)
        j, valid, wvalid = _gt_from_warps(w0, wv0, w1, wv1, m0b, m1b, hw0, hw1)
        return j, valid, w0, wvalid

    j, valid, w0, wvalid = jax.vmap(one)(
        depth0, depth1, *(arrs[k] for k in ("K0", "K1", "T_0to1", "T_1to0", "scale0", "scale1")), m0, m1
    )
    return CoarseGT(j, valid, w0, jnp.broadcast_to(pt1, (B, *pt1.shape)), wvalid)


# ---------------------------------------------------------------------------------------------------
# fine level


@partial(jax.jit, static_argnames=("window", "fine_stride"))
def fine_targets(
    w_pt0_i,
    pt1_i,
    b,
    i,
    j,
    valid,
    *,
    warp_valid=None,
    window: int = 5,
    fine_stride: int = FINE_STRIDE,
):
    """Fine regression targets of matched slots (LoFTR `spvs_fine`).

    w_pt0_i: [B, L, 2] warped image0 cell points, pt1_i: [B, S, 2] image1 cell points (from CoarseGT).
    b, i, j: int arrays of any common shape [...] (e.g. [B, M]): batch, image0 cell, image1 cell of
    each slot. valid: [...] bool slot mask. warp_valid: optional [B, L] bool (CoarseGT.warp_valid);
    when given, slots whose image0 cell has no trustworthy warp are masked out.

    Returns (expec_f_gt [..., 2] float32, mask [...] bool), with
    expec_f_gt = (w_pt0_i[b, i] - pt1_i[b, j]) / fine_stride / (window // 2),
    the GT offset in the normalised [-1, 1] coordinates of the fine window around pt1_i[b, j].
    """
    w_pt0_i = jnp.asarray(w_pt0_i, jnp.float32)
    pt1_i = jnp.asarray(pt1_i, jnp.float32)
    if w_pt0_i.ndim != 3 or w_pt0_i.shape[-1] != 2 or pt1_i.ndim != 3 or pt1_i.shape[-1] != 2:
        raise ValueError(f"w_pt0_i / pt1_i must be [B, L, 2] / [B, S, 2], got {w_pt0_i.shape}, {pt1_i.shape}")
    b, i, j, valid = (jnp.asarray(a) for a in (b, i, j, valid))
    if not (b.shape == i.shape == j.shape == valid.shape):
        raise ValueError(
            f"b, i, j, valid must share a shape, got {b.shape}, {i.shape}, {j.shape}, {valid.shape}"
        )
    radius = window // 2
    if radius < 1:
        raise ValueError(f"window must be >= 3, got {window}")
    gt = (w_pt0_i[b, i] - pt1_i[b, j]) / fine_stride / radius
    mask = valid.astype(bool)
    if warp_valid is not None:
        mask = mask & jnp.asarray(warp_valid, bool)[b, i]
    return gt, mask
