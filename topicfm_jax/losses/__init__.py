"""TopicFM training losses (coarse, topic, fine) and their weighted total.

`total_loss(outputs, gt, cfg)` reads these model outputs (a mapping of arrays):

- ``conf_matrix``  [B, L, S]   dual-softmax confidences (required unless ELBO mode).
- ``prob_topics0`` [B, L, K], ``prob_topics1`` [B, S, K]  per-cell topic distributions (optional;
  the topic term is 0 without them).
- ``mask1``        [B, h1, w1] or [B, S] bool (optional): real image1 cells, masks topic negatives.
- fine level, by the fine type (`fine_type_of(cfg)`: cfg.loss.fine_type, else by generation):
  'l2_with_std' (AAAI-23; the fine term is 0 without ``expec_f``):
  ``expec_f`` [B, M, 3] with either ``expec_f_gt`` [B, M, 2] + ``fine_mask`` [B, M], or the slot ids
  ``b_ids``, ``i_ids``, ``j_ids`` [B, M] int + ``fine_mask`` [B, M] bool, from which the targets are
  computed with `supervision.fine_targets` (slots whose image0 cell has no trustworthy warp,
  ``gt.warp_valid``, are masked out).
  'sym_epi' (TopicFM+; the fine term is 0 without ``mkpts0_f``): ``mkpts0_f``, ``mkpts1_f`` [B, M, 2] (both
  refined keypoints, input pixels) with the slot ids and ``fine_mask`` as above, and the pair geometry
  `total_loss(..., geometry=)`: {'F_0to1': [B, 3, 3]} (depth + pose pairs) or {'H_0to1': [B, 3, 3]}
  (homography pairs). See `sym_epi_loss`. The slots are those of 'l2_with_std' (fine_mask, a trustworthy
  warp and the true point within image1's window: ||GT offset||_inf < cfg.loss.fine_correct_thr): the
  epipolar distance of a wrong coarse match is no refinement target (it is minimised anywhere on a line).
- cfg.loss.balance: 'match' (the reference) averages the coarse and topic terms over every GT match of
  the batch, 'pair' averages each pair's mean (`balanced_mean`), so that every pair weighs the same.
- ELBO mode (cfg.loss.elbo_samples = N > 0): ``conf_matrix_samples`` [N, B, L, S] (required) and,
  optionally, ``topic_samples0`` [N, B, L, K] / ``topic_samples1`` [N, B, S, K] (else the topic term
  uses ``prob_topics0/1``). See `elbo_coarse_loss` and `elbo_topic_loss`.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from topicfm_jax.supervision import CoarseGT, fine_targets

from ..config import FINE_STRIDE, FineConfig, LossConfig
from .coarse import balanced_mean, coarse_loss, elbo_coarse_loss, gather_gt_conf, safe_mean
from .epipolar import fundamental_from_pose, symmetric_epipolar_sq, symmetric_transfer_sq
from .fine import fine_loss, sym_epi_loss
from .topic import elbo_topic_loss, negative_offsets, sample_topics, topic_loss, topic_terms

__all__ = [
    "balanced_mean",
    "coarse_loss",
    "elbo_coarse_loss",
    "elbo_topic_loss",
    "fine_loss",
    "fine_type_of",
    "fundamental_from_pose",
    "gather_gt_conf",
    "negative_offsets",
    "safe_mean",
    "sample_topics",
    "sym_epi_loss",
    "symmetric_epipolar_sq",
    "symmetric_transfer_sq",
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


def fine_type_of(cfg) -> str:
    """The fine loss of `cfg` (a ModelConfig or a LossConfig): cfg.loss.fine_type when set, else by
    generation, 'sym_epi' for TopicFM+ ('plus') and 'l2_with_std' for AAAI-23 (and a bare LossConfig)."""
    lc, _ = _split_cfg(cfg)
    if lc.fine_type is not None:
        return lc.fine_type
    return "sym_epi" if getattr(cfg, "generation", "aaai23") == "plus" else "l2_with_std"


def _slot_targets(outputs, gt: CoarseGT, window: int):
    missing = [k for k in ("b_ids", "i_ids", "j_ids", "fine_mask") if k not in outputs]
    if missing:
        raise KeyError(f"the 'sym_epi' fine loss needs the slots; outputs lack {missing}")
    return fine_targets(
        gt.w_pt0_i, gt.pt1_i, outputs["b_ids"], outputs["i_ids"], outputs["j_ids"],
        outputs["fine_mask"], warp_valid=gt.warp_valid, window=window,
    )  # fmt: skip


def _sym_epi_term(outputs, gt: CoarseGT, lc: LossConfig, window: int, geometry):
    if geometry is None or not ({"F_0to1", "H_0to1"} & set(geometry)):
        raise KeyError("the 'sym_epi' fine loss needs the pair geometry: total_loss(..., geometry={'F_0to1': F}) "
                       f"or {{'H_0to1': H}} [B, 3, 3]; got {None if geometry is None else sorted(geometry)}")
    f_gt, f_mask = _slot_targets(outputs, gt, window)
    correct = f_mask & (jnp.max(jnp.abs(f_gt), -1) < lc.fine_correct_thr)  # False for NaN / inf targets
    kind, matrix = ("H", geometry["H_0to1"]) if "H_0to1" in geometry else ("F", geometry["F_0to1"])
    return sym_epi_loss(outputs["mkpts0_f"], outputs["mkpts1_f"], correct, matrix, kind, lc.sym_epi_clamp_px,
                        (window // 2) * FINE_STRIDE)


def total_loss(outputs: Mapping[str, jax.Array], gt: CoarseGT, cfg,
               geometry: Mapping[str, jax.Array] | None = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted sum of the coarse, topic and fine losses.

    outputs: model outputs (keys in the module doc). gt: `CoarseGT` of the batch.
    cfg: a `ModelConfig` (uses cfg.loss, cfg.fine.window and the generation) or a `LossConfig` (window 5).
    geometry: the pairs' GT geometry for the 'sym_epi' fine loss, {'F_0to1': [B, 3, 3]} or {'H_0to1': ...}
    (`training.step.pair_geometry`); unused by 'l2_with_std'.
    Returns (loss, metrics) with scalar metrics: loss, loss_c, loss_t, loss_f, n_gt (GT matches in the
    batch), n_fine (fine slots used). Every term is 0, with finite gradients, when its set is empty.
    """
    lc, window = _split_cfg(cfg)
    fine_type = fine_type_of(cfg)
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
        loss_c = elbo_coarse_loss(cs, gt.j_ids, gt.valid, lc.focal_alpha, lc.balance)
    else:
        if "conf_matrix" not in outputs:
            raise KeyError(f"outputs must hold 'conf_matrix' [B, L, S]; got keys {sorted(outputs)}")
        loss_c = coarse_loss(outputs["conf_matrix"], gt.j_ids, gt.valid, lc.focal_alpha, lc.balance)

    if lc.elbo_samples > 0 and "topic_samples0" in outputs and "topic_samples1" in outputs:
        loss_t = elbo_topic_loss(
            outputs["topic_samples0"], outputs["topic_samples1"], gt.j_ids, gt.valid,
            lc.focal_alpha, lc.n_negatives, mask1, lc.balance,
        )  # fmt: skip
    elif "prob_topics0" in outputs and "prob_topics1" in outputs:
        loss_t = topic_loss(
            outputs["prob_topics0"], outputs["prob_topics1"], gt.j_ids, gt.valid,
            lc.focal_alpha, lc.n_negatives, mask1, lc.balance,
        )  # fmt: skip
    else:
        loss_t = zero

    n_fine = jnp.zeros((), jnp.int32)
    needs, other = ("mkpts0_f", "expec_f") if fine_type == "sym_epi" else ("expec_f", "mkpts0_f")
    if other in outputs and needs not in outputs:
        raise ValueError(f"fine loss {fine_type!r} needs outputs[{needs!r}]; these outputs hold {other!r}, the fine "
                         "level of the other generation: set cfg.loss.fine_type to None (by generation)")
    if fine_type == "sym_epi":
        if "mkpts0_f" in outputs:
            loss_f, n_fine = _sym_epi_term(outputs, gt, lc, window, geometry)
        else:
            loss_f = zero
    elif "expec_f" in outputs:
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
