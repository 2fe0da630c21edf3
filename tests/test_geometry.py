"""Geometry: known perturbations, and estimation on synthetic data."""

import cv2
import numpy as np
import pytest
import skimage.data

from topicfm_jax import geometry as geo
from topicfm_jax.evaluation import baselines


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.deg2rad(deg))[0]


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_corner_error_translation():
    H = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1.0]])
    assert geo.homography_corner_error(np.eye(3), H, (640, 480)) == pytest.approx(5.0)
    assert geo.homography_corner_error(np.eye(3), None, (640, 480)) == np.inf


def test_corner_error_scale_uses_corners():
    # H = 2x scale: corners (0,0), (9,0), (0,4), (9,4) move by 0, 9, 4, sqrt(81+16)
    H = np.diag([2.0, 2.0, 1.0])
    expected = (0 + 9 + 4 + np.sqrt(97)) / 4
    assert geo.homography_corner_error(np.eye(3), H, (10, 5)) == pytest.approx(expected)


def test_rescale_homography():
    rng = np.random.default_rng(0)
    H = np.array([[1.1, 0.05, 10], [-0.03, 0.95, -5], [1e-4, 2e-5, 1.0]])
    s0, s1 = (0.5, 0.25), (2.0, 0.75)
    H2 = geo.rescale_homography(H, s0, s1)
    p0 = rng.uniform(0, 300, (10, 2))
    p1 = geo.apply_homography(H, p0)
    np.testing.assert_allclose(geo.apply_homography(H2, p0 * s0), p1 * s1, rtol=1e-10)


def _synthetic_homography_pair():
    img = skimage.data.camera()  # 512x512 gray
    H = np.array([[0.9, 0.1, 20.0], [-0.08, 0.95, 30.0], [1e-4, -5e-5, 1.0]])
    warped = cv2.warpPerspective(img, H, (512, 512))
    return img, warped, H


def test_homography_estimation_sift_synthetic():
    img, warped, H = _synthetic_homography_pair()
    m = baselines.sift_method()(img, warped)
    assert len(m["confidence"]) > 100
    H_est, inl = geo.estimate_homography(m["keypoints0"], m["keypoints1"], m["confidence"])
    assert H_est is not None and inl.sum() > 50
    assert geo.homography_corner_error(H, H_est, (512, 512)) < 1.0
    # deterministic: same result again
    H_again, _ = geo.estimate_homography(m["keypoints0"], m["keypoints1"], m["confidence"])
    np.testing.assert_array_equal(H_est, H_again)


def test_homography_top_k_and_failures():
    rng = np.random.default_rng(0)
    H = np.array([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]])
    good = rng.uniform(0, 400, (50, 2))
    bad0, bad1 = rng.uniform(0, 400, (500, 2)), rng.uniform(0, 400, (500, 2))
    k0 = np.concatenate([good, bad0])
    k1 = np.concatenate([geo.apply_homography(H, good), bad1])
    conf = np.concatenate([np.ones(50), np.zeros(500)])
    H_est, inl = geo.estimate_homography(k0, k1, conf, top_k=50)
    np.testing.assert_allclose(H_est / H_est[2, 2], H, atol=1e-6)
    assert inl[:50].all() and not inl[50:].any()  # the low-confidence outliers were never used
    assert geo.estimate_homography(k0[:3], k1[:3], conf[:3])[0] is None


def test_reprojection_errors():
    H = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1.0]])
    e = geo.reprojection_errors(H, np.array([[0, 0], [10, 10.0]]), np.array([[3, 4], [10, 10.0]]))
    np.testing.assert_allclose(e, [0.0, 5.0])


def test_pose_error_known_perturbation():
    R = _rot([0.2, 1.0, -0.3], 30)
    t = np.array([0.5, -0.1, 1.0])
    T = _T(R, t)
    R_pert = _rot([1.0, 0.0, 0.0], 5) @ R
    R_err, t_err = geo.relative_pose_error(T, R_pert, t * 3.0)  # t scale does not matter
    assert R_err == pytest.approx(5.0, abs=1e-6)
    assert t_err == pytest.approx(0.0, abs=1e-5)
    # a sign-flipped t is no error (E's ambiguity); a perpendicular one is 90 degrees
    assert geo.relative_pose_error(T, R, -t)[1] == pytest.approx(0.0, abs=1e-5)
    perp = np.cross(t, [0, 0, 1.0])
    assert geo.relative_pose_error(T, R, perp)[1] == pytest.approx(90.0)
    assert geo.pose_error(T, R_pert, t) == pytest.approx(5.0, abs=1e-6)
    assert geo.pose_error(T, None, None) == np.inf


def _synthetic_two_view(n=300, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))
    R = _rot([0.1, 1.0, 0.05], 12)
    t = np.array([-1.0, 0.1, 0.2])
    K0 = np.array([[520.0, 0, 320], [0, 515.0, 240], [0, 0, 1]])
    K1 = np.array([[600.0, 0, 300], [0, 610.0, 250], [0, 0, 1]])

    def project(K, Xc):
        p = Xc @ K.T
        return p[:, :2] / p[:, 2:]

    p0 = project(K0, X) + rng.normal(0, noise, (n, 2))
    p1 = project(K1, X @ R.T + t) + rng.normal(0, noise, (n, 2))
    return p0, p1, K0, K1, _T(R, t)


def test_essential_pose_synthetic():
    p0, p1, K0, K1, T = _synthetic_two_view(noise=0.2)
    rng = np.random.default_rng(1)
    out0, out1 = rng.uniform(0, 640, (60, 2)), rng.uniform(0, 480, (60, 2))  # 60 outliers
    R, t, inl = geo.estimate_pose(np.concatenate([p0, out0]), np.concatenate([p1, out1]), K0, K1)
    assert geo.pose_error(T, R, t) < 1.0
    assert inl[:300].mean() > 0.8 and inl[300:].mean() < 0.2
    assert geo.estimate_pose(p0[:4], p1[:4], K0, K1) is None


def test_estimate_pose_with_repeated_keypoints():
    # ratio-test matching is many-to-one: here 15 image0 points all match image1's first point. OpenCV
    # 5.1's five-point solver raises on such samples; estimate_pose must still return the pose.
    p0, p1, K0, K1, T = _synthetic_two_view(n=60, noise=0.1)
    rng = np.random.default_rng(0)
    k0 = np.concatenate([p0[:30], rng.uniform(0, 640, (15, 2))])
    k1 = np.concatenate([p1[:30], np.tile(p1[:1], (15, 1))])
    info = {}
    res = geo.estimate_pose(k0, k1, K0, K1, info=info)
    assert res is not None and len(res[2]) == len(k0)
    assert geo.pose_error(T, res[0], res[1]) < 2.0
    if "fallback" in info:
        assert "deduplicated 15" in info["fallback"]
    keep = geo.unique_matches_mask(k0, k1)
    assert keep[:30].all() and not keep[30:].any()


def test_epipolar_distance_known_F():
    # rectified stereo: F x0 is the horizontal line y = y0 in image1, F^T x1 is y = y1 in image0
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    p0 = np.array([[10.0, 20.0], [50.0, 7.0]])
    p1 = np.array([[3.0, 23.0], [80.0, 7.0]])  # vertical offsets 3 and 0
    # squared distances: 3^2 in image1 + 3^2 in image0 = 18, and 0
    np.testing.assert_allclose(geo.symmetric_epipolar_distance_sq(p0, p1, F), [18.0, 0.0])
    np.testing.assert_allclose(geo.symmetric_epipolar_distance_px(p0, p1, F), [np.sqrt(18.0), 0.0])


def test_gt_epipolar_errors_vanish_on_true_matches():
    p0, p1, K0, K1, T = _synthetic_two_view(n=50)
    assert geo.epipolar_errors_normalized(p0, p1, T, K0, K1).max() < 1e-12
    F = geo.fundamental_from_pose(T, K0, K1)
    assert geo.symmetric_epipolar_distance_px(p0, p1, F).max() < 1e-6
    # a 5 px vertical shift in image1 gives a clearly non-zero error
    assert geo.symmetric_epipolar_distance_px(p0, p1 + [0, 5.0], F).mean() > 1.0


@pytest.mark.parametrize("method", ["magsac", "ransac"])
def test_fundamental_estimation_synthetic(method):
    p0, p1, K0, K1, T = _synthetic_two_view(n=200, noise=0.3)
    rng = np.random.default_rng(2)
    k0 = np.concatenate([p0, rng.uniform(0, 640, (40, 2))])
    k1 = np.concatenate([p1, rng.uniform(0, 480, (40, 2))])
    F, inl = geo.estimate_fundamental(k0, k1, method=method)
    assert F is not None and inl[:200].mean() > 0.8
    clean0, clean1, *_ = _synthetic_two_view(n=30, noise=0.0, seed=5)  # held-out true matches
    assert np.mean(geo.symmetric_epipolar_distance_px(clean0, clean1, F)) < 1.5
    F2, _ = geo.estimate_fundamental(k0, k1, method=method)
    np.testing.assert_array_equal(F, F2)
    assert geo.estimate_fundamental(k0[:7], k1[:7])[0] is None
    with pytest.raises(ValueError, match="method"):
        geo.estimate_fundamental(k0, k1, method="lmeds")


def test_resize_rules():
    def new(w, h, *args, **kw):  # the protocol resize of a w x h image -> (its Resize.new (w, h), image shape)
        img, rs = geo.protocol_resize(np.zeros((h, w), np.uint8), *args, **kw)
        assert img.shape == rs.new[::-1] and rs.native == (w, h)
        return rs.new

    assert new(1000, 700, "shorter_down", 480) == (680, 480)  # 685.7 -> 686 -> 680
    assert new(403, 301, "shorter_down", 480) == (400, 296)  # no upscaling; floor to 8
    assert new(1296, 968, "fixed", 640) == (640, 480)
    assert new(1600, 1000, "longer", 1200) == (1200, 744)  # 750 -> 744
    assert new(1296, 968, "fixed", 640, max_size=320) == (320, 240)
    with pytest.raises(ValueError, match="rule"):
        new(10, 10, "bogus")


def test_resize_scales_K_consistently():
    p0, _, K0, _, _ = _synthetic_two_view(n=20)
    rs = geo.Resize((640, 480), (320, 232))
    # normalised coordinates are the same in both frames
    np.testing.assert_allclose(geo.normalize_keypoints(rs.to_new(p0), rs.scale_K(K0)),
                               geo.normalize_keypoints(p0, K0), atol=1e-12)
    np.testing.assert_allclose(rs.to_native(rs.to_new(p0)), p0)
