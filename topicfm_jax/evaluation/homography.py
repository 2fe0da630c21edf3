"""Homography benchmark (HPatches and the Oxford affine set, as TopicFM/LoFTR report them).

Per pair: the GT H rescaled into the protocol-resized frames, cv2.findHomography on the top matches,
the mean corner error of the estimate in the resized frame (inf on failure) and the share of all
matches within 1..10 px under the GT H. Summary: AUC@3/5/10 px of the corner errors, MMA@1..10 px.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topicfm_jax import geometry as geo
from topicfm_jax.data.manifest import HomographyPair
from topicfm_jax.evaluation import metrics
from topicfm_jax.evaluation.base import Benchmark, EvalOptions, Protocol, failures

SHORTER_SIDE = 480


class Homography(Benchmark):
    kind = "homography"
    description = (
        f"- homography (HPatches as TopicFM/LoFTR report it): shorter side to {SHORTER_SIDE} when larger, "
        "sides floored\n"
        "  to the network multiple (16 for this FPN; --multiple), GT H rescaled into the resized frames;\n"
        f"  top {geo.HOMOGRAPHY_TOP_K} matches by confidence;\n"
        f"  cv2.findHomography RANSAC {geo.HOMOGRAPHY_RANSAC_PX:g} px, confidence {geo.HOMOGRAPHY_CONFIDENCE:g}; "
        "mean corner error in the resized frame,\n"
        "  AUC@3/5/10 px (failure = inf); MMA@1..10 px of all matches under the GT H."
    )
    error_key = "corner_error"
    error_keys = ("corner_error",)
    table_rows = (("AUC@3px", "auc@3", 100), ("AUC@5px", "auc@5", 100), ("AUC@10px", "auc@10", 100),
                  ("MMA@1px", "mma@1", 100), ("MMA@3px", "mma@3", 100), ("MMA@5px", "mma@5", 100),
                  ("MMA@10px", "mma@10", 100))
    curve_title = "corner error <= x px"
    curve_ncols = 2
    caption_label = "corner err"
    caption_unit = "px"

    def protocol(self, pair: HomographyPair) -> Protocol:
        return Protocol("shorter_down", SHORTER_SIDE, "resized")

    def score(self, pair: HomographyPair, rs0: geo.Resize, rs1: geo.Resize, proto: Protocol, matches: dict,
              opts: EvalOptions) -> dict:
        """Corner error (resized frame), MMA@1..10, #inliers, the estimate. Keypoints in the resized frames."""
        k0, k1 = matches["keypoints0"], matches["keypoints1"]
        H_gt = geo.rescale_homography(pair.H_0to1, rs0.scale, rs1.scale)
        H, inl = geo.estimate_homography(k0, k1, matches["confidence"], seed=opts.seed)
        return {
            "corner_error": geo.homography_corner_error(H_gt, H, rs0.new),
            "mma": metrics.mean_matching_accuracy(geo.reprojection_errors(H_gt, k0, k1)).tolist(),
            "n_inliers": int(inl.sum()),
            "H_est": None if H is None else H.tolist(),
        }

    def summarize(self, records: Sequence[dict]) -> dict:
        errs = [r["corner_error"] for r in records]
        out = metrics.error_auc(errs, metrics.HOMOGRAPHY_AUC_THRESHOLDS_PX)
        mma = np.mean([r["mma"] for r in records], axis=0)
        out.update({f"mma@{t}": float(v) for t, v in zip(metrics.MMA_THRESHOLDS_PX, mma)})
        out["failures"] = failures(errs)
        return out

    def curves(self, dataset, records, method_names):
        """The cumulative corner-error curve and the mean MMA curve."""
        out = super().curves(dataset, records, method_names)
        x = np.asarray(metrics.MMA_THRESHOLDS_PX)
        out[f"{dataset}: MMA at x px"] = {
            m: (x, np.mean([r["mma"] for r in records if r["method"] == m], axis=0)) for m in method_names}
        return out


BENCHMARK = Homography()
