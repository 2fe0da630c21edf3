"""Geometric check of matches (geometry.check_matches, MatchResult.checked): USAC_MAGSAC F and H find
injected outliers, the threshold is in pixels, too few matches give all outliers without a crash."""

import numpy as np
import pytest

from topicfm_jax.geometry import (
    CHECK_PX,
    apply_homography,
    check_matches,
    reprojection_errors,
    symmetric_epipolar_distance_px,
)
from topicfm_jax.inference.matcher import MatchResult, ransac_check
from topicfm_jax.utils.images import InputError

H_TRUE = np.array([[0.92, 0.06, 25.0], [-0.05, 1.08, 12.0], [1.2e-4, 2.5e-4, 1.0]])


def homography_matches(n=300, n_out=90, noise=0.3, seed=0):
    """n matches following H_TRUE (Gaussian noise in image1), the first n_out replaced by random points."""
    rng = np.random.default_rng(seed)
    k0 = rng.uniform([0, 0], [640, 480], (n, 2))
    k1 = apply_homography(H_TRUE, k0) + rng.normal(0, noise, (n, 2))
    k1[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    truth = np.ones(n, bool)
    truth[:n_out] = False
    return k0, k1, truth


def two_view_matches(n=300, n_out=90, noise=0.2, seed=1):
    """Projections of random 3D points into two calibrated cameras (a general, non-planar scene)."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 9, n)]
    a, b = 0.12, -0.08
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.array(
        [[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    t = np.array([-1.0, 0.15, 0.3])

    def project(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    k0 = project(X) + rng.normal(0, noise, (n, 2))
    k1 = project(X @ R.T + t) + rng.normal(0, noise, (n, 2))
    k1[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    truth = np.ones(n, bool)
    truth[:n_out] = False
    return k0, k1, truth


def test_homography_check_finds_the_injected_outliers():
    k0, k1, truth = homography_matches()
    H, inl = check_matches(k0, k1, "H")
    assert inl.dtype == bool and inl.shape == truth.shape
    assert inl[truth].mean() >= 0.98, "true matches must pass"
    assert inl[~truth].sum() <= 2, "random matches must fail"
    H = H / H[2, 2]
    corners = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float)
    assert np.abs(apply_homography(H, corners) - apply_homography(H_TRUE, corners)).max() < 2.0


def test_fundamental_check_finds_the_injected_outliers():
    k0, k1, truth = two_view_matches()
    F, inl = check_matches(k0, k1, "F")
    assert inl[truth].mean() >= 0.95
    assert inl[~truth].sum() <= 4  # a random point can fall within 1 px of its epipolar line
    assert np.median(symmetric_epipolar_distance_px(k0[truth], k1[truth], F)) < 0.5
    # a homography cannot explain this 3D scene with parallax: far fewer of the true matches fit one
    _, inl_h = check_matches(k0, k1, "H")
    assert inl_h[truth].mean() < 0.6


def test_threshold_is_in_pixels():
    """An inlier is a match whose error under the model found is below ransac_px (pixels)."""
    rng = np.random.default_rng(3)
    k0 = rng.uniform([0, 0], [640, 480], (400, 2))
    off = np.r_[np.zeros(200), rng.uniform(0.5, 4, 200)]  # half exact, half displaced by a known distance
    ang = rng.uniform(0, 2 * np.pi, 400)
    k1 = apply_homography(H_TRUE, k0) + off[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    for px in (1.0, 2.0, 3.0):
        H, inl = check_matches(k0, k1, "H", ransac_px=px)
        assert inl[off < px - 0.2].all() and not inl[off > px + 0.2].any()
        err = reprojection_errors(H, k0, k1)
        assert err[inl].max() <= px and err[~inl].min() >= px - 0.05
    _, default = check_matches(k0, k1, "H")
    _, three = check_matches(k0, k1, "H", ransac_px=CHECK_PX["H"])
    np.testing.assert_array_equal(default, three)


@pytest.mark.parametrize("model, need", [("F", 8), ("H", 4)])
def test_too_few_matches_are_all_outliers(model, need):
    k0, k1, _ = homography_matches(n=need - 1, n_out=0, noise=0.0)
    M, inl = check_matches(k0, k1, model)
    assert M is None and inl.shape == (need - 1,) and not inl.any()
    M, inl = check_matches(np.zeros((0, 2)), np.zeros((0, 2)), model)
    assert M is None and inl.shape == (0,)
    k0, k1, _ = homography_matches(n=need, n_out=0, noise=0.0)  # exactly enough: a model is tried
    M, inl = check_matches(k0, k1, model)
    assert inl.shape == (need,)
    same = np.tile([[100.0, 100.0]], (20, 1))  # degenerate: one point repeated; no crash
    M, inl = check_matches(same, same + 5, model)
    assert inl.shape == (20,) and inl.dtype == bool
    with pytest.raises(ValueError, match="differ"):
        check_matches(np.zeros((9, 2)), np.zeros((8, 2)), model)


def result_of(k0, k1):
    n = len(k0)
    return MatchResult(
        keypoints0=k0.astype(np.float32), keypoints1=k1.astype(np.float32),
        confidence=np.linspace(1, 0.1, n).astype(np.float32), topic_map0=np.zeros((2, 2), np.int32),
        topic_map1=np.zeros((2, 2), np.int32), covisible_topics=np.zeros(1, np.int32),
        covisible_probs=np.ones(1, np.float32), scale0=(1.0, 1.0), scale1=(1.0, 1.0))


def test_match_result_checked():
    k0, k1, truth = homography_matches()
    r = result_of(k0, k1)
    assert r.inliers is None and r.num_inliers is None and r.ransac is None
    c = r.checked("h")
    assert c.ransac == "H" and c.ransac_px == 3.0 and c.ransac_model.shape == (3, 3)
    assert c.num_inliers == int(c.inliers.sum()) and abs(c.num_inliers - truth.sum()) <= 3
    assert (c.inliers == truth).mean() >= 0.98
    np.testing.assert_array_equal(c.keypoints0, r.keypoints0)  # the matches themselves are unchanged
    assert r.checked("F", ransac_px=2.5).ransac_px == 2.5
    assert c.checked("none").inliers is None and c.checked(None).ransac is None
    few = result_of(k0[:5], k1[:5]).checked("F")
    assert few.num_inliers == 0 and few.ransac_model is None and few.inliers.shape == (5,)
    with pytest.raises(InputError, match="ransac must be"):
        r.checked("E")
    with pytest.raises(InputError, match="> 0"):
        r.checked("F", ransac_px=0)
    assert [ransac_check(x) for x in (None, "none", "NONE", "f", "F", "h")] == [None, None, None, "F", "F", "H"]
