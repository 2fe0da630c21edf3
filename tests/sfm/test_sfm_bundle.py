"""The weighted, robust bundle adjustment in JAX (sfm.refinement.bundle) on synthetic scenes with known cameras:
it reaches COLMAP's own optimum on the same problem, weights and the robust loss keep bad observations from
moving the poses, and held poses stay."""

import numpy as np
import pytest
from conftest import require_pycolmap
from scipy.spatial.transform import Rotation

from topicfm_jax.geometry import angle_error_rotation
from topicfm_jax.sfm.refinement.bundle import (
    BundleOptions,
    Problem,
    bundle_adjust,
    problem_from_model,
    project,
    rotation_update,
    write_to_model,
)

W, H = 960, 640
PARAMS = np.array([800.0, W / 2, H / 2, -0.03])  # SIMPLE_RADIAL: f, cx, cy, k


def synthetic(n_images=5, n_points=600, noise=0.3, seed=0):
    """(true problem, observed problem: poses, points and focal lengths perturbed, observations with noise)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-3, -2, 7], [3, 2, 11], (n_points, 3))
    R = np.stack([Rotation.from_rotvec([0.02 * k, 0.07 * (k - n_images / 2), 0.01]).as_matrix()
                  for k in range(n_images)])
    C = np.stack([[0.5 * (k - n_images / 2), 0.1 * np.sin(k), 0.2 * np.cos(k)] for k in range(n_images)])
    t = -np.einsum("nij,nj->ni", R, C)
    oi, op, oxy = [], [], []
    for i in range(n_images):
        xy = np.stack([np.asarray(project("SIMPLE_RADIAL", PARAMS, R[i] @ x + t[i])) for x in X])
        ok = (xy[:, 0] > 0) & (xy[:, 0] < W) & (xy[:, 1] > 0) & (xy[:, 1] < H) & (rng.random(n_points) < 0.8)
        oi += [i] * int(ok.sum())
        op += list(np.flatnonzero(ok))
        oxy.append(xy[ok])
    oxy = np.concatenate(oxy)
    cams = np.tile(PARAMS, (n_images, 1))
    truth = Problem("SIMPLE_RADIAL", cams, np.arange(n_images), R, t, X, np.asarray(oi), np.asarray(op), oxy,
                    np.ones(len(oi)))
    Rp = np.stack([Rotation.from_rotvec(rng.normal(0, 0.004, 3)).as_matrix() @ r for r in R])
    Rp[0] = R[0]
    tp = t + rng.normal(0, 0.02, t.shape)
    tp[0] = t[0]
    cp = cams.copy()
    cp[:, 0] *= 1 + rng.normal(0, 0.03, n_images)
    cp[:, 3] = 0.0
    observed = Problem("SIMPLE_RADIAL", cp, np.arange(n_images), Rp, tp, X + rng.normal(0, 0.03, X.shape),
                       np.asarray(oi), np.asarray(op), oxy + rng.normal(0, noise, oxy.shape), np.ones(len(oi)))
    return truth, observed


def relative_rotation_errors(a: Problem, b: Problem) -> np.ndarray:
    """[N - 1] deg: each image's rotation relative to the first, a against b (gauge-free)."""
    return np.array([angle_error_rotation(a.R[k] @ a.R[0].T, b.R[k] @ b.R[0].T) for k in range(1, len(a.R))])


def test_rotation_update_is_rodrigues():
    w = np.array([0.3, -0.2, 0.1], np.float32)
    np.testing.assert_allclose(np.asarray(rotation_update(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-6)
    np.testing.assert_allclose(np.asarray(rotation_update(np.zeros(3, np.float32))), np.eye(3), atol=1e-7)


def test_recovers_the_cameras_from_noisy_observations():
    truth, observed = synthetic()
    out, summary = bundle_adjust(observed, BundleOptions(loss="l2"))
    assert summary.final_cost < summary.initial_cost / 100
    rms = np.sqrt(summary.final_cost / observed.num_observations)
    assert rms < 0.3 * np.sqrt(2)  # the noise, less what the parameters absorb
    before, after = relative_rotation_errors(observed, truth), relative_rotation_errors(out, truth)
    assert after.max() < before.max() / 5, (before, after)
    f0, f1 = (np.abs(p.cam_params[:, 0] / PARAMS[0] - 1) for p in (observed, out))
    assert f1.max() < 0.01 and f1.mean() < f0.mean() / 2, (f0, f1)  # the focal lengths closer to the truth
    np.testing.assert_array_equal(out.cam_params[:, 1:3], observed.cam_params[:, 1:3])  # principal point stays
    np.testing.assert_array_equal(out.R[0], observed.R[0])  # the gauge: the first pose stays


@pytest.mark.slow  # three adjustments, each compiled (~10 s)
def test_weights_and_the_robust_loss_keep_outliers_from_the_poses():
    truth, observed = synthetic(seed=1)
    rng = np.random.default_rng(5)
    bad = rng.random(observed.num_observations) < 0.1
    xy = observed.obs_xy.copy()
    xy[bad] += rng.normal(0, 15.0, (bad.sum(), 2))  # a tenth of the observations off by ~15 px
    noisy = Problem(**{**observed.__dict__, "obs_xy": xy})
    plain, _ = bundle_adjust(noisy, BundleOptions(loss="l2"))
    robust, _ = bundle_adjust(noisy, BundleOptions(loss="cauchy", loss_scale=1.0))
    weighted, _ = bundle_adjust(Problem(**{**noisy.__dict__, "obs_weight": np.where(bad, 1e-4, 1.0)}),
                                BundleOptions(loss="l2"))
    e_plain, e_robust, e_weighted = (relative_rotation_errors(p, truth).mean() for p in (plain, robust, weighted))
    assert e_robust < e_plain / 3 and e_weighted < e_plain / 3, (e_plain, e_robust, e_weighted)


def test_fixed_poses_move_only_the_points():
    truth, observed = synthetic(n_images=4, n_points=400, seed=2)
    start = Problem(**{**observed.__dict__, "R": truth.R, "t": truth.t, "cam_params": truth.cam_params})
    out, summary = bundle_adjust(start, BundleOptions(loss="l2", fixed_poses=True, refine_intrinsics=False))
    np.testing.assert_array_equal(out.R, truth.R)
    np.testing.assert_array_equal(out.t, truth.t)
    np.testing.assert_array_equal(out.cam_params, truth.cam_params)
    assert np.median(np.linalg.norm(out.X - truth.X, axis=1)) < np.median(np.linalg.norm(start.X - truth.X, axis=1))


def to_pycolmap(p: Problem):
    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction()
    for k, params in enumerate(p.cam_params):
        cam = pycolmap.Camera(model=p.model, width=W, height=H, params=params, camera_id=k + 1)
        rec.add_camera_with_trivial_rig(cam)
    per_image = [np.flatnonzero(p.obs_image == i) for i in range(p.num_images)]
    for i in range(p.num_images):
        pts = [pycolmap.Point2D(p.obs_xy[o]) for o in per_image[i]]
        im = pycolmap.Image(name=f"{i}.png", points2D=pts, camera_id=int(p.image_camera[i]) + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(p.R[i]), p.t[i]))
    where = {int(o): (i + 1, k) for i in range(p.num_images) for k, o in enumerate(per_image[i])}
    for j in range(len(p.X)):
        track = pycolmap.Track()
        for o in np.flatnonzero(p.obs_point == j):
            track.add_element(*where[int(o)])
        if track.length() >= 2:
            rec.add_point3D(p.X[j], track)
    return rec


@pytest.mark.slow
def test_reaches_colmaps_optimum_and_writes_back_into_the_model():
    pycolmap = require_pycolmap()
    _, observed = synthetic(n_images=5, n_points=800, seed=3)
    rec = to_pycolmap(observed)
    problem, ids = problem_from_model(rec)
    ours, _ = bundle_adjust(problem, BundleOptions(loss="l2", iterations=100))
    theirs = pycolmap.Reconstruction(rec)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    pycolmap.bundle_adjustment(theirs, opts)
    write_to_model(rec, ours, ids)
    for m in (rec, theirs):
        m.update_point_3d_errors()
    err = [m.compute_mean_reprojection_error() for m in (rec, theirs)]
    assert abs(err[0] - err[1]) < 1e-3 * err[1], err
    f = [np.array([m.cameras[c].params[0] for c in sorted(m.cameras)]) for m in (rec, theirs)]
    np.testing.assert_allclose(f[0], f[1], rtol=2e-4)
    mine, colmaps = (problem_from_model(m)[0] for m in (rec, theirs))
    np.testing.assert_allclose(relative_rotation_errors(mine, colmaps), 0.0, atol=1e-4)  # the same poses
