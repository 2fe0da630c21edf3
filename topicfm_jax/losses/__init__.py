"""TopicFM training losses (coarse, topic, fine) and their weighted total.

`total_loss(outputs, gt, cfg)` reads these model outputs (a mapping of arrays):

- ``conf_matrix``  [B, L, S]   dual-softmax confidences (required unless ELBO mode).
- ``prob_topics0`` [B, L, K], ``prob_topics1`` [B, S, K]  per-cell topic distributions (optional;
  the topic term is 0 without them).
- ``mask1``        [B, h1, w1] or [B, S] bool (optional): real image1 cells, masks topic negatives.
- fine level (optional; the fine term is 0 without ``expec_f``):
  ``expec_f`` [B, M, 3] with either ``expec_f_gt`` [B, M, 2] + ``fine_mask`` [B, M], or the slot ids
  ``b_ids``, ``i_ids``, ``j_ids`` [B, M] int + ``fine_mask`` [B, M] bool, from which the targets are
  computed with `supervision.fine_targets` (slots whose image0 cell has no trustworthy warp,
  ``gt.warp_valid``, are masked out).
- ELBO mode (cfg.loss.elbo_samples = N > 0): ``conf_matrix_samples`` [N, B, L, S] (required) and,
  optionally, ``topic_samples0`` [N, B, L, K] / ``topic_samples1`` [N, B, S, K] (else the topic term
  uses ``prob_topics0/1``). See `elbo_coarse_loss` and `elbo_topic_loss`.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from topicfm_jax.training.supervision import CoarseGT, fine_targets

from ..config import FineConfig, LossConfig
from .coarse import coarse_loss, elbo_coarse_loss, gather_gt_conf, safe_mean
from .fine import fine_loss
from .topic import elbo_topic_loss, negative_offsets, sample_topics, topic_loss, topic_terms

__all__ = [
    "coarse_loss",
    "elbo_coarse_loss",
    "elbo_topic_loss",
    "fine_loss",
    "gather_gt_conf",
    "negative_offsets",
    "safe_mean",
    "sample_topics",
    "topic_loss",
    "topic_terms",
    "total_loss",
]


def _split_cfg(cfg) -> tuple[LossConfig, int]:
    if isinstance(cfg, LossConfig):
        return cfg, FineConfig().window
    if hasattr(cfg, "loss") and isinstance(cfg.loss, LossConfig):
        window = cfg.fine.window if hasattr(cfg, "fine") else FineConfig().window
        return cfg.loss, window
    raise TypeError(f"cfg must be a ModelConfig or a LossConfig, got {type(cfg).__name__}")


def total_loss(outputs: Mapping[str, jax.Array], gt: CoarseGT, cfg) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted sum of the coarse, topic and fine losses.

    outputs: model outputs (keys in the module doc). gt: `CoarseGT` of the batch.
    cfg: a `ModelConfig` (uses cfg.loss and cfg.fine.window) or a `LossConfig` (window 5).
    Returns (loss, metrics) with scalar metrics: loss, loss_c, loss_t, loss_f, n_gt (GT matches in the
    batch), n_fine (fine slots used). Every term is 0, with finite gradients, when its set is empty.
    """
    lc, window = _split_cfg(cfg)
    zero = jnp.zeros((), jnp.float32)
    mask1 = outputs.get("mask1")

    if lc.elbo_samples > 0:
        if "conf_matrix_samples" not in outputs:
            raise KeyError(
                f"cfg.loss.elbo_samples={lc.elbo_samples} needs outputs['conf_matrix_samples'] [N, B, L, S]; "
                f"got keys {sorted(outputs)}"
            )
        cs = outputs["conf_matrix_samples"]
        if cs.shape[0] != lc.elbo_samples:
            raise ValueError(
                f"conf_matrix_samples has {cs.shape[0]} samples, cfg.loss.elbo_samples={lc.elbo_samples}"
            )
        loss_c = elbo_coarse_loss(cs, gt.j_ids, gt.valid, lc.focal_alpha)
    else:
        if "conf_matrix" not in outputs:
            raise KeyError(f"outputs must hold 'conf_matrix' [B, L, S]; got keys {sorted(outputs)}")
        loss_c = coarse_loss(outputs["conf_matrix"], gt.j_ids, gt.valid, lc.focal_alpha)

    if lc.elbo_samples > 0 and "topic_samples0" in outputs and "topic_samples1" in outputs:
        loss_t = elbo_topic_loss(
            outputs["topic_samples0"], outputs["topic_samples1"], gt.j_ids, gt.valid,
            lc.focal_alpha, lc.n_negatives, mask1,
        )  # fmt: skip
    elif "prob_topics0" in outputs and "prob_topics1" in outputs:
        loss_t = topic_loss(
            outputs["prob_topics0"], outputs["prob_topics1"], gt.j_ids, gt.valid,
            lc.focal_alpha, lc.n_negatives, mask1,
        )  # fmt: skip
    else:
        loss_t = zero

    n_fine = jnp.zeros((), jnp.int32)
    if "expec_f" in outputs:
        if "expec_f_gt" in outputs:
            f_gt, f_mask = outputs["expec_f_gt"], outputs["fine_mask"]
        else:
            missing = [k for k in ("b_ids", "i_ids", "j_ids", "fine_mask") if k not in outputs]
            if missing:
                raise KeyError(f"outputs has 'expec_f' but lacks {missing} (or 'expec_f_gt' + 'fine_mask')")
            f_gt, f_mask = fine_targets(
                gt.w_pt0_i, gt.pt1_i, outputs["b_ids"], outputs["i_ids"], outputs["j_ids"],
                outputs["fine_mask"], warp_valid=gt.warp_valid, window=window,
            )  # fmt: skip
        loss_f, n_fine = fine_loss(outputs["expec_f"], f_gt, f_mask, lc.fine_correct_thr)
    else:
        loss_f = zero

    loss = lc.coarse_weight * loss_c + lc.topic_weight * loss_t + lc.fine_weight * loss_f
    metrics = {
        "loss": loss,
        "loss_c": loss_c,
        "loss_t": loss_t,
        "loss_f": loss_f,
        "n_gt": gt.valid.sum().astype(jnp.int32),
        "n_fine": n_fine,
    }
    return loss, metrics
