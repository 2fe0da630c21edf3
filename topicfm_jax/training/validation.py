"""Held-out validation during training: coarse match precision and, for homography pairs, corner-error AUC.

Runs the inference `match` (BatchNorm in eval mode) on a fixed held-out set of the training
source. A predicted coarse match (i, j) is correct when image0 cell i warps (GT) to within one
coarse cell (8 px, inf-norm) of image1 cell j.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topicfm_jax.config import COARSE_STRIDE, ModelConfig
from topicfm_jax.evaluation.metrics import HOMOGRAPHY_AUC_THRESHOLDS_PX, error_auc
from topicfm_jax.geometry import estimate_homography, homography_corner_error
from topicfm_jax.inference.network import match
from topicfm_jax.training.step import ground_truth


def held_out_scores(variables, cfg: ModelConfig, source, indices: Sequence[int]) -> dict[str, float]:
    """-> {precision, n_matches (mean), auc3/auc5/auc10 (homography pairs only)}.

    The AUCs are `evaluation.metrics.error_auc` of the corner errors at HOMOGRAPHY_AUC_THRESHOLDS_PX
    (its `auc@5` is `auc5` here: the training log and the best checkpoint's score keep that name).
    """
    n_correct = n_pred = 0
    errors, counts = [], []
    for i in indices:
        s = source[int(i)]
        im0, im1 = s["image0"][None], s["image1"][None]
        m0, m1 = s.get("mask0"), s.get("mask1")
        out = match(variables, cfg, im0, im1, None if m0 is None else m0[None], None if m1 is None else m1[None])
        v = np.asarray(out.valid[0])
        ii, jj = np.asarray(out.i_ids[0])[v], np.asarray(out.j_ids[0])[v]
        batch = {k: np.asarray(x)[None] for k, x in s.items()}
        hw0 = (im0.shape[1] // COARSE_STRIDE, im0.shape[2] // COARSE_STRIDE)
        hw1 = (im1.shape[1] // COARSE_STRIDE, im1.shape[2] // COARSE_STRIDE)
        gt = ground_truth(batch, hw0, hw1)
        w = np.asarray(gt.w_pt0_i[0])[ii]
        ok = np.asarray(gt.warp_valid[0])[ii]
        p1 = np.asarray(gt.pt1_i[0])[jj]
        correct = ok & (np.abs(w - p1).max(axis=-1) < COARSE_STRIDE)
        n_correct += int(correct.sum())
        n_pred += int(v.sum())
        counts.append(int(v.sum()))
        if "H_0to1" in s:
            k0 = np.asarray(out.keypoints0[0])[v]
            k1 = np.asarray(out.keypoints1[0])[v]
            H, _ = estimate_homography(k0, k1, np.asarray(out.confidence[0])[v])
            errors.append(homography_corner_error(s["H_0to1"], H, (im0.shape[2], im0.shape[1])))
    res = {"precision": n_correct / max(n_pred, 1), "n_matches": float(np.mean(counts)) if counts else 0.0}
    if errors:
        res.update({k.replace("auc@", "auc"): v for k, v in error_auc(errors, HOMOGRAPHY_AUC_THRESHOLDS_PX).items()})
    return res
