"""Metric code against hand-computed values."""

import numpy as np
import pytest

from topicfm_jax.evaluation import metrics


def test_error_auc_hand_computed():
    # errors (unsorted, one failure) -> sorted [1, 2, 4, inf], N = 4
    # curve points (0, 0), (1, 1/4), (2, 2/4), (4, 3/4), (inf, 1)
    errors = [4.0, np.inf, 1.0, 2.0]
    auc = metrics.error_auc(errors, [1, 3, 5])
    # t = 3: points below 3 are x = 0, 1, 2; held flat at 0.5 up to 3
    #   area = (1-0)(0+.25)/2 + (2-1)(.25+.5)/2 + (3-2)(.5+.5)/2 = .125 + .375 + .5 = 1.0 -> 1.0 / 3
    assert auc["auc@3"] == pytest.approx(1.0 / 3.0)
    # t = 5: x = 0, 1, 2, 4, held at .75 up to 5
    #   area = .125 + .375 + (4-2)(.5+.75)/2 + (5-4)(.75+.75)/2 = .125 + .375 + 1.25 + .75 = 2.5 -> 2.5 / 5
    assert auc["auc@5"] == pytest.approx(0.5)
    # t = 1: only x = 0 lies below 1 (an error equal to t is not counted), flat at 0 -> 0
    assert auc["auc@1"] == pytest.approx(0.0)


def test_error_auc_edge_cases():
    assert metrics.error_auc([0.0, 0.0], [5])["auc@5"] == pytest.approx(1.0)
    assert metrics.error_auc([np.inf] * 3, [5, 10]) == {"auc@5": 0.0, "auc@10": 0.0}
    assert metrics.error_auc([], [5])["auc@5"] == 0.0
    # a single error e < t: area = e * 1/2 + (t - e) * 1 -> (t - e/2) / t
    assert metrics.error_auc([2.0], [10])["auc@10"] == pytest.approx((10 - 1.0) / 10)
    with pytest.raises(ValueError, match="NaN"):
        metrics.error_auc([1.0, np.nan], [5])


def test_error_auc_monotone_in_errors():
    rng = np.random.default_rng(0)
    e = rng.uniform(0, 20, 50)
    a = metrics.error_auc(e, [5, 10, 20])
    b = metrics.error_auc(e * 1.5, [5, 10, 20])
    assert all(b[k] < a[k] for k in a)


def test_mma_hand_computed():
    errs = np.array([0.5, 1.5, 2.5, np.inf])
    mma = metrics.mean_matching_accuracy(errs, thresholds=[1, 2, 3, 10])
    np.testing.assert_allclose(mma, [0.25, 0.5, 0.75, 0.75])
    np.testing.assert_allclose(metrics.mean_matching_accuracy(np.zeros(0)), np.zeros(10))
    assert len(metrics.MMA_THRESHOLDS_PX) == 10 and metrics.MMA_THRESHOLDS_PX[0] == 1


def test_epipolar_precision_and_thresholds():
    assert metrics.epipolar_precision([1e-5, 2e-4, 6e-4, 1e-2], 5e-4) == pytest.approx(0.5)
    assert metrics.epipolar_precision([], 5e-4) == 0.0
    assert metrics.epi_prec_threshold("scannet") == 5e-4
    assert metrics.epi_prec_threshold("megadepth") == 1e-4


def test_success_rate():
    s = metrics.success_rate([0.5, 2.0, 7.0, np.inf], [1, 3, 5, 10])
    assert s == {"success@1": 0.25, "success@3": 0.5, "success@5": 0.5, "success@10": 0.75}
