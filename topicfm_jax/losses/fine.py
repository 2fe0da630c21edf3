"""Fine regression loss: L2 weighted by inverse predicted std (LoFTR's `l2_with_std`), static-shape."""

from __future__ import annotations

import jax
import jax.numpy as jnp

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
