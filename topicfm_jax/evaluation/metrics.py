"""Scores for matcher evaluation: AUC of error curves, MMA, epipolar precision, success rates.

Pure numpy. Per-pair errors come from `topicfm_jax.geometry`; this module only aggregates them.
A failed estimate is represented by an error of `np.inf` everywhere.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

MMA_THRESHOLDS_PX = tuple(range(1, 11))  # 1..10 px
HOMOGRAPHY_AUC_THRESHOLDS_PX = (3, 5, 10)
POSE_AUC_THRESHOLDS_DEG = (5, 10, 20)
F_SUCCESS_THRESHOLDS_PX = (1, 3, 5, 10)
EPI_PREC_THRESHOLD = {"scannet": 5e-4, "megadepth": 1e-4}  # LoFTR's thresholds (normalised coords)


def _trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    """Area under the piecewise-linear curve through (x[i], y[i]) (np.trapz semantics)."""
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def error_auc(errors: Iterable[float], thresholds: Sequence[float]) -> dict[str, float]:
    """Area under the cumulative error curve up to each threshold, divided by the threshold.

    LoFTR's definition: the errors [N] are sorted, the recall curve is the fraction of pairs with
    error <= e, starting at (0, 0), i.e. points (0, 0), (e_1, 1/N), ..., (e_N, N/N); it is integrated
    with trapezoids from 0 up to the threshold t (the curve held flat from the last error below t to t)
    and the area is divided by t. Failures are np.inf and never enter the integral, but count in N.

    Returns {f"auc@{t}": value in [0, 1]}.
    """
    err = np.sort(np.asarray(list(errors), dtype=np.float64).reshape(-1))
    if np.isnan(err).any():
        raise ValueError("error_auc: errors contain NaN; use np.inf for failures")
    n = len(err)
    out = {}
    for t in thresholds:
        if n == 0:
            out[f"auc@{t}"] = 0.0
            continue
        x = np.concatenate([[0.0], err])
        y = np.linspace(0.0, 1.0, n + 1)  # recall after each sorted error
        k = int(np.searchsorted(x, t))  # points strictly below t (x[0] = 0 always counts)
        k = max(k, 1)
        xs = np.concatenate([x[:k], [t]])
        ys = np.concatenate([y[:k], [y[k - 1]]])
        out[f"auc@{t}"] = _trapezoid(ys, xs) / float(t)
    return out


def mean_matching_accuracy(errors: np.ndarray, thresholds: Sequence[float] = MMA_THRESHOLDS_PX) -> np.ndarray:
    """Fraction of matches with reprojection error <= t, for each t. errors [N] -> [T].

    A pair with no matches scores 0 at every threshold (it is not dropped from the mean).
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(errors) == 0:
        return np.zeros(len(thresholds))
    return np.array([np.mean(errors <= t) for t in thresholds])


def epipolar_precision(epi_errors: np.ndarray, threshold: float) -> float:
    """Share of matches whose symmetric epipolar error [N] is below `threshold` (0 when N = 0)."""
    epi_errors = np.asarray(epi_errors, dtype=np.float64).reshape(-1)
    return float(np.mean(epi_errors < threshold)) if len(epi_errors) else 0.0


def epi_prec_threshold(dataset: str) -> float:
    """LoFTR's epipolar-precision threshold for a dataset: 5e-4 for ScanNet, else 1e-4 (MegaDepth)."""
    key = "scannet" if dataset.lower().startswith("scannet") else "megadepth"
    return EPI_PREC_THRESHOLD[key]


def success_rate(errors: Iterable[float], thresholds: Sequence[float]) -> dict[str, float]:
    """Fraction of pairs whose error is < t, for each t (failures are inf). errors [P]."""
    err = np.asarray(list(errors), dtype=np.float64).reshape(-1)
    return {f"success@{t}": float(np.mean(err < t)) if len(err) else 0.0 for t in thresholds}

