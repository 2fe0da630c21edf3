"""Coarse matching loss: the positive (focal-style) term on the dual-softmax confidence matrix.

All functions are static-shape and safe on empty sets: with no GT match at all the loss is 0 and its
gradient is finite (0), instead of LoFTR's NaN / dummy-match workaround.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from ..config import LOSS_BALANCES

CONF_EPS = 1e-6  # conf is clamped to [CONF_EPS, 1 - CONF_EPS] before the log


def safe_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over `mask` (same shape); 0 when the mask is empty. Masked-out entries are
    replaced by 0 before summing, so non-finite values there affect neither the value nor the gradient
    of the selected ones (the caller must still keep them finite if it differentiates through them)."""
    mask = mask.astype(bool)
    total = jnp.where(mask, values, 0.0).sum()
    return total / jnp.maximum(mask.sum(), 1).astype(values.dtype)


def balanced_mean(values: jax.Array, mask: jax.Array, balance: str = "match") -> jax.Array:
    """Mean of `values` [B, ...] over `mask` (same shape), by `balance`:

    'match': `safe_mean`, every masked-in entry of the batch weighs the same (the reference), so a pair
    weighs as much as it has entries (GT matches): a 3x zoom-in with ~230 GT matches counts about 1/7 of
    a near-identity pair with ~1,600 (`studies/warp_stats.py`).
    'pair': the mean of each pair's own mean, over the pairs with at least one entry: every pair of the
    batch weighs the same, whatever its overlap. Both are 0, with finite gradients, when the mask is empty.
    """
    if balance == "match":
        return safe_mean(values, mask)
    if balance != "pair":
        raise ValueError(f"balance must be one of {LOSS_BALANCES}, got {balance!r}")
    mask = mask.astype(bool)
    axes = tuple(range(1, values.ndim))
    total = jnp.where(mask, values, 0.0).sum(axes)  # [B]
    count = mask.sum(axes)
    per_pair = total / jnp.maximum(count, 1).astype(values.dtype)
    has = count > 0
    return per_pair.sum() / jnp.maximum(has.sum(), 1).astype(values.dtype)


def gather_gt_conf(conf_matrix: jax.Array, j_ids: jax.Array) -> jax.Array:
    """conf_matrix [B, L, S], j_ids [B, L] int -> conf_matrix[b, i, j_ids[b, i]] as [B, L]."""
    return jnp.take_along_axis(conf_matrix, j_ids[..., None].astype(jnp.int32), axis=2)[..., 0]


def _check(conf_matrix, j_ids, valid):
    if conf_matrix.ndim != 3:
        raise ValueError(f"conf_matrix must be [B, L, S], got shape {conf_matrix.shape}")
    if j_ids.shape != conf_matrix.shape[:2] or valid.shape != conf_matrix.shape[:2]:
        raise ValueError(
            f"j_ids and valid must be [B, L] = {conf_matrix.shape[:2]}, got {j_ids.shape} and {valid.shape}"
        )


def positive_nll(conf_matrix: jax.Array, j_ids: jax.Array, alpha: float = 0.25) -> jax.Array:
    """-alpha * log(clamp(conf[b, i, j_ids[b, i]])) as [B, L] (every row, valid or not)."""
    conf = jnp.clip(gather_gt_conf(conf_matrix, j_ids), CONF_EPS, 1.0 - CONF_EPS)
    return -alpha * jnp.log(conf)


@partial(jax.jit, static_argnames=("balance",))
def coarse_loss(conf_matrix, j_ids, valid, alpha: float = 0.25, balance: str = "match") -> jax.Array:
    """Mean over GT matches of -alpha * log(conf): a scalar.

    conf_matrix: [B, L, S] dual-softmax confidences (already masked). j_ids: [B, L] int32 GT cell of
    each image0 cell; valid: [B, L] bool (CoarseGT). Mean over all positives of the batch ('match') or
    of each pair's mean ('pair', see `balanced_mean`); 0 if none.
    """
    conf_matrix = jnp.asarray(conf_matrix)
    j_ids, valid = jnp.asarray(j_ids), jnp.asarray(valid)
    _check(conf_matrix, j_ids, valid)
    return balanced_mean(positive_nll(conf_matrix, j_ids, alpha), valid, balance)


@partial(jax.jit, static_argnames=("balance",))
def elbo_coarse_loss(conf_samples, j_ids, valid, alpha: float = 0.25, balance: str = "match") -> jax.Array:
    """Monte-Carlo estimate of the data term -E_q(z)[log p(M | z, I)] of the paper's ELBO.

    conf_samples: [N, B, L, S], one dual-softmax confidence matrix per topic sample z^(n) ~ q(z | I)
    (the model computes them by running its topic-conditioned coarse matching with N sampled topic
    assignments). Returns (1/N) sum_n coarse_loss(conf_samples[n], ...): with N = 1, or N identical
    samples, it equals `coarse_loss` exactly.
    """
    conf_samples = jnp.asarray(conf_samples)
    if conf_samples.ndim != 4:
        raise ValueError(f"conf_samples must be [N, B, L, S], got shape {conf_samples.shape}")
    j_ids, valid = jnp.asarray(j_ids), jnp.asarray(valid)
    _check(conf_samples[0], j_ids, valid)
    nll = jax.vmap(lambda c: positive_nll(c, j_ids, alpha))(conf_samples)  # [N, B, L]
    return balanced_mean(nll.mean(0), valid, balance)
