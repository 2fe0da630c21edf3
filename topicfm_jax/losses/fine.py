"""Fine losses, static-shape: AAAI-23's L2 weighted by the inverse predicted std (LoFTR's `l2_with_std`,
`fine_loss`) and TopicFM+'s symmetric epipolar distance of both refined keypoints (`sym_epi_loss`)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .coarse import safe_mean
from .epipolar import symmetric_epipolar_sq, symmetric_transfer_sq

STD_MIN = 1e-10


@jax.jit
def fine_loss(expec_f, expec_f_gt, mask, correct_thr: float = 1.0):
    """Scalar fine loss and the number of slots it used.

    expec_f: [..., 3] predicted (x, y, std) in normalised window coordinates ([B, M, 3] for M slots).
    expec_f_gt: [..., 2] GT offsets (`supervision.fine_targets`); mask: [...] bool slot mask.

    Slots are kept when masked in and ||expec_f_gt||_inf < correct_thr. Weights are the inverse
    std (std clamped to >= 1e-10) divided by their mean over the masked-in slots (before the
    correctness filter, as LoFTR), and carry no gradient. Loss = mean over kept slots of
    weight * ||expec_f_gt - expec_f[:2]||^2; 0 when no slot is kept.

    Returns (loss, n_correct) with n_correct an int32 scalar.
    """
    expec_f, expec_f_gt = jnp.asarray(expec_f), jnp.asarray(expec_f_gt)
    mask = jnp.asarray(mask).astype(bool)
    if expec_f.shape[-1] != 3 or expec_f_gt.shape[-1] != 2:
        raise ValueError(
            f"expec_f must be [..., 3] and expec_f_gt [..., 2], got {expec_f.shape}, {expec_f_gt.shape}"
        )
    if expec_f.shape[:-1] != expec_f_gt.shape[:-1] or mask.shape != expec_f.shape[:-1]:
        raise ValueError(
            f"expec_f {expec_f.shape}, expec_f_gt {expec_f_gt.shape} and mask {mask.shape} disagree on slots"
        )
    correct = mask & (jnp.max(jnp.abs(expec_f_gt), -1) < correct_thr)  # False for NaN / inf targets
    gt = jnp.where(correct[..., None], expec_f_gt, 0.0)  # keeps non-finite targets out of the gradient
    inv_std = 1.0 / jnp.maximum(jnp.where(mask, expec_f[..., 2], 1.0), STD_MIN)
    inv_std = jnp.where(mask, inv_std, 0.0)
    mean_inv = inv_std.sum() / jnp.maximum(mask.sum(), 1).astype(inv_std.dtype)
    weight = jax.lax.stop_gradient(inv_std / jnp.where(mean_inv > 0, mean_inv, 1.0))
    l2 = jnp.sum((gt - expec_f[..., :2]) ** 2, -1)
    n_correct = correct.sum()
    loss = jnp.where(correct, weight * l2, 0.0).sum() / jnp.maximum(n_correct, 1).astype(l2.dtype)
    return loss, n_correct.astype(jnp.int32)


@partial(jax.jit, static_argnames=("kind",))
def sym_epi_loss(mkpts0_f, mkpts1_f, mask, matrix, kind: str = "F", clamp_px: float = 16.0, unit_px: float = 4.0):
    """TopicFM+'s fine loss: the clamped symmetric epipolar distance of the refined keypoints.

    mkpts0_f, mkpts1_f: [B, M, 2] refined keypoints of both images in input pixels; mask [B, M] bool,
    the slots to use. matrix [B, 3, 3]: the GT fundamental matrix (kind 'F', x1^T F x0 = 0 in pixels,
    e.g. `epipolar.fundamental_from_pose`) or homography (kind 'H', image0 -> image1 pixels).

    Per slot e^2 = d0^2 + d1^2 in pixels^2: 'F' the squared distances of each keypoint to the other's
    epipolar line (`symmetric_epipolar_sq`), 'H' the symmetric transfer error (`symmetric_transfer_sq`).
    Its value is min(e^2, clamp_px^2) / unit_px^2 (unit_px: the fine window radius in input pixels, so
    the loss is in the window units of `fine_loss`; beyond the clamp a slot adds a constant and no
    gradient). Loss = mean over the masked-in slots where the distance is defined (a degenerate F, e.g.
    no translation, or a keypoint at an epipole drops the slot); 0 when none is.

    Returns (loss, n_used) with n_used an int32 scalar.
    """
    if kind not in ("F", "H"):
        raise ValueError(f"kind must be 'F' (fundamental matrix) or 'H' (homography), got {kind!r}")
    p0, p1 = jnp.asarray(mkpts0_f, jnp.float32), jnp.asarray(mkpts1_f, jnp.float32)
    mask = jnp.asarray(mask).astype(bool)
    matrix = jnp.asarray(matrix, jnp.float32)
    if p0.ndim != 3 or p0.shape[-1] != 2 or p1.shape != p0.shape or mask.shape != p0.shape[:-1]:
        raise ValueError(f"mkpts0_f, mkpts1_f must be [B, M, 2] and mask [B, M], got {p0.shape}, {p1.shape}, "
                         f"{mask.shape}")
    if matrix.shape != (p0.shape[0], 3, 3):
        raise ValueError(f"the {kind} matrix must be [B, 3, 3] = {(p0.shape[0], 3, 3)}, got {matrix.shape}")
    dist = symmetric_epipolar_sq if kind == "F" else symmetric_transfer_sq
    # masked-out slots may hold anything: their points are replaced before the distance (finite gradients)
    keep = mask[..., None]
    d2, ok = dist(jnp.where(keep, p0, 0.0), jnp.where(keep, p1, 0.0), matrix)
    used = mask & ok
    value = jnp.minimum(d2, jnp.float32(clamp_px) ** 2) / jnp.float32(unit_px) ** 2
    return safe_mean(value, used), used.sum().astype(jnp.int32)
