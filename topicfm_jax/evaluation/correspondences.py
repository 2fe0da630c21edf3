"""Correspondence-GT benchmark (WxBS: hand-picked correspondences, no calibration).

Per pair: F from the matches at native resolution, and the mean (and median) symmetric epipolar
distance in pixels of the GT correspondences under it (inf on failure). Summary: success rate at
1/3/5/10 px, median error.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topicfm_jax import geometry as geo
from topicfm_jax.data.manifest import CorrespondencePair
from topicfm_jax.evaluation import metrics
from topicfm_jax.evaluation.base import NATIVE, Benchmark, EvalOptions, Protocol, failures


class Correspondences(Benchmark):
    kind = "correspondences"
    description = (
        "- correspondences (WxBS): native size; F by cv2.findFundamentalMat (USAC_MAGSAC by default,\n"
        f"  {geo.F_RANSAC_PX:g} px, {geo.F_CONFIDENCE:g}, {geo.F_MAX_ITERS} iterations); per pair the mean "
        "symmetric epipolar distance (pixels) of the\n"
        "  GT correspondences; success rate at 1/3/5/10 px (failure = inf)."
    )
    error_key = "f_error"
    error_keys = ("f_error", "f_error_median")
    table_rows = (("succ@1px", "success@1", 100), ("succ@3px", "success@3", 100),
                  ("succ@5px", "success@5", 100), ("succ@10px", "success@10", 100),
                  ("median err px", "median_f_error", 1))
    curve_title = "mean epipolar error of GT < x px"
    caption_label = "F err"
    caption_unit = "px"

    def protocol(self, pair: CorrespondencePair) -> Protocol:
        return NATIVE

    def score(self, pair: CorrespondencePair, rs0: geo.Resize, rs1: geo.Resize, proto: Protocol,
              matches: dict, opts: EvalOptions) -> dict:
        """Mean / median symmetric epipolar distance (native px) of the GT correspondences under the estimated F."""
        k0, k1 = rs0.to_native(matches["keypoints0"]), rs1.to_native(matches["keypoints1"])
        F, inl = geo.estimate_fundamental(k0, k1, method=opts.f_method, seed=opts.seed)
        if F is None:
            err, med = float("inf"), float("inf")
        else:
            d = geo.symmetric_epipolar_distance_px(pair.corrs[:, :2], pair.corrs[:, 2:], F)
            err, med = float(np.mean(d)), float(np.median(d))
        return {"f_error": err, "f_error_median": med, "n_inliers": int(inl.sum())}

    def summarize(self, records: Sequence[dict]) -> dict:
        errs = [r["f_error"] for r in records]
        out = metrics.success_rate(errs, metrics.F_SUCCESS_THRESHOLDS_PX)
        out["median_f_error"] = float(np.median(errs))
        out["failures"] = failures(errs)
        return out


BENCHMARK = Correspondences()
