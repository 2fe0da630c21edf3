"""Relative-pose benchmark (ScanNet-1500, MegaDepth-1500 and other calibrated pairs, as LoFTR reports them).

Per pair: the essential matrix from the matches (in the protocol's frame, with the matching K), its
rotation and translation-angle errors against T_0to1 (inf on failure), and the share of matches with
a normalised symmetric epipolar error under the dataset's threshold. Summary: AUC@5/10/20 deg of
max(R error, t error), mean epipolar precision.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topicfm_jax import geometry as geo
from topicfm_jax.data.manifest import PosePair
from topicfm_jax.evaluation import metrics
from topicfm_jax.evaluation.base import NATIVE, Benchmark, EvalOptions, Protocol, failures

SCANNET = Protocol("fixed", 640, "resized")  # 640x480, K scaled
MEGADEPTH = Protocol("longer", 1200, "native")  # keypoints scaled back, native K


class Pose(Benchmark):
    kind = "pose"
    description = (
        "- pose (MegaDepth-1500 / ScanNet-1500): ScanNet resized to 640x480 and evaluated there (K scaled);\n"
        "  MegaDepth longer side 1200 (sides floored to --multiple, 16) and evaluated at native resolution (keypoints\n"
        "  scaled back, native K, as LoFTR); other pose sets at native size. Essential matrix RANSAC\n"
        f"  {geo.POSE_RANSAC_PX:g} px / mean focal, prob {geo.POSE_CONFIDENCE:g}, recoverPose per candidate; "
        "AUC@5/10/20 deg of\n"
        "  max(R err, t err); epipolar precision (5e-4 ScanNet, 1e-4 otherwise)."
    )
    error_key = "pose_error"
    error_keys = ("R_error", "t_error", "pose_error")
    table_rows = (("AUC@5deg", "auc@5", 100), ("AUC@10deg", "auc@10", 100), ("AUC@20deg", "auc@20", 100),
                  ("epi prec", "epi_precision", 100))
    curve_title = "pose error <= x deg"
    curve_max = 20
    caption_label = "pose err"
    caption_unit = "deg"

    def protocol(self, pair: PosePair) -> Protocol:
        ds = pair.dataset.lower()
        if ds.startswith("scannet"):
            return SCANNET
        if ds.startswith("megadepth"):
            return MEGADEPTH
        return NATIVE

    def score(self, pair: PosePair, rs0: geo.Resize, rs1: geo.Resize, proto: Protocol, matches: dict,
              opts: EvalOptions) -> dict:
        """Pose errors (deg) and epipolar precision, in the protocol's frame."""
        k0, k1 = matches["keypoints0"], matches["keypoints1"]
        if proto.frame == "native":
            k0, k1, K0, K1 = rs0.to_native(k0), rs1.to_native(k1), pair.K0, pair.K1
        else:
            K0, K1 = rs0.scale_K(pair.K0), rs1.scale_K(pair.K1)
        info = {}
        est = geo.estimate_pose(k0, k1, K0, K1, seed=opts.seed, info=info)
        R, t, inl = est if est is not None else (None, None, np.zeros(len(k0), bool))
        R_err, t_err = geo.relative_pose_error(pair.T_0to1, R, t)
        thr = metrics.epi_prec_threshold(pair.dataset)
        epi = geo.epipolar_errors_normalized(k0, k1, pair.T_0to1, K0, K1)
        return {
            "R_error": R_err,
            "t_error": t_err,
            "pose_error": geo.pose_error(pair.T_0to1, R, t),
            "epi_threshold": thr,
            "epi_precision": metrics.epipolar_precision(epi, thr),
            "n_inliers": int(np.sum(inl)),
            "solver_note": info.get("fallback"),
        }

    def summarize(self, records: Sequence[dict]) -> dict:
        errs = [r["pose_error"] for r in records]
        out = metrics.error_auc(errs, metrics.POSE_AUC_THRESHOLDS_DEG)
        out["epi_precision"] = float(np.mean([r["epi_precision"] for r in records]))
        out["failures"] = failures(errs)
        return out


BENCHMARK = Pose()
