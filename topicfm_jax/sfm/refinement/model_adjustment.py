"""After mapping (`reconstruct --refine ka+ba`): the model's own tracks adjusted again, then COLMAP's bundle
adjustment with the adjusted keypoints.

The mapper's tracks are the verified ones (each 3D point's observations, outliers left out, tracks
continued and merged by COLMAP's triangulator), so a second keypoint adjustment (`refine.adjust`, the
same targets and bound) works on cleaner and longer tracks than the first. Observations that leave their
track (`RefineOptions.max_cost`; `max_sigma_px` with `uncertain="leave"`) are deleted from the model; the
moved ones replace their keypoints (uncertain ones with "stay" keep theirs); then
`pycolmap.bundle_adjustment` refines points, poses and intrinsics (points only for a model with known
poses, `fixed_poses`), and observations reprojecting beyond COLMAP's mapper limit
(4 px) or behind a camera are filtered, as the mapper does after its own bundle adjustments.
"""

from __future__ import annotations

import time

import numpy as np

from topicfm_jax.sfm.errors import require_pycolmap
from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.tracks import Tracks
from topicfm_jax.sfm.mapping.colmap import COLMAP_OFFSET, captured_stderr, quiet_logs
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.keypoint_adjustment import adjust
from topicfm_jax.sfm.refinement.options import RefineOptions

FILTER_MAX_REPROJ_PX = 4.0  # COLMAP's mapper default (filter_max_reproj_error)


def model_tracks(model, scores: dict[str, np.ndarray] | None = None) -> tuple[Tracks, list[int]]:
    """The 3D points of a pycolmap model as Tracks over its registered images -> (tracks, image ids of
    tracks.names). An observation's keypoint is its point2D index; its weight the keypoint's score in
    `scores` ({name: [M]}, e.g. SceneKeypoints.scores), else 1."""
    images = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.image_id)
    ids = [int(im.image_id) for im in images]
    names = tuple(im.name for im in images)
    index = {iid: k for k, iid in enumerate(ids)}
    img, kp, off = [], [], [0]
    for pid in sorted(model.point3D_ids()):
        els = sorted((index[e.image_id], e.point2D_idx) for e in model.points3D[pid].track.elements
                      if e.image_id in index)
        img += [i for i, _ in els]
        kp += [k for _, k in els]
        off.append(len(img))
    img, kp = np.asarray(img, np.int32), np.asarray(kp, np.int64)
    weight = np.ones(len(img), np.float32)
    if scores:
        for i, name in enumerate(names):
            sel = np.flatnonzero(img == i)
            if name in scores and len(scores[name]):
                weight[sel] = np.asarray(scores[name], np.float32)[kp[sel]]
    return Tracks(names, img, kp, weight, np.asarray(off, np.int64)), ids


def model_positions(model, tracks: Tracks, ids: list[int]) -> np.ndarray:
    """[O, 2] the observations' keypoints in our pixel convention."""
    out = np.zeros((tracks.num_observations, 2), np.float32)
    for i, iid in enumerate(ids):
        obs = np.flatnonzero(tracks.image == i)
        pts = model.images[iid].points2D
        out[obs] = [np.asarray(pts[int(k)].xy) - COLMAP_OFFSET for k in tracks.keypoint[obs]]
    return out


def observation_weights(sigma: np.ndarray, moved: np.ndarray, floor_px: float) -> np.ndarray:
    """[O] each observation's weight in the weighted bundle adjustment: floor^2 / (floor^2 + sigma^2), sigma the
    standard error of its adjusted position (`Adjustment.sigma`; a track's reference, not adjusted, weighs 1)."""
    s2 = np.where(moved, np.asarray(sigma, np.float64) ** 2, 0.0)
    return np.where(np.isfinite(s2), floor_px ** 2 / (floor_px ** 2 + s2), 0.0)


def weighted_bundle_adjustment(model, tracks: Tracks, ids: list[int], adj, opts: RefineOptions,
                               fixed_poses: bool) -> dict:
    """`bundle.bundle_adjust` of the model (in place) with each observation weighted by the certainty of its
    adjusted position (`observation_weights`) and the robust loss of `opts` -> the summary's numbers."""
    from topicfm_jax.sfm.refinement.bundle import BundleOptions, bundle_adjust, problem_from_model, write_to_model

    w = observation_weights(adj.sigma, adj.moved, opts.sigma_floor_px)
    weights = {(ids[int(i)], int(k)): float(x) for i, k, x in zip(tracks.image, tracks.keypoint, w)}
    problem, pids = problem_from_model(model, weights)
    bopts = BundleOptions(loss=opts.loss, loss_scale=opts.loss_scale_px, fixed_poses=fixed_poses,
                          refine_intrinsics=not fixed_poses)
    problem, summary = bundle_adjust(problem, bopts)
    write_to_model(model, problem, pids)
    return {"bundle": summary.to_dict(), "median_weight": float(np.median(w)) if len(w) else 0.0}


def robust_bundle_adjustment(model, opts: RefineOptions, fixed_poses: bool = False) -> tuple[object, dict]:
    """`refine --refine rba`: the model bundle-adjusted again by `bundle` with the robust loss of `opts`, every
    observation at weight 1 and where it was matched, then COLMAP's filter of observations beyond 4 px, in
    place -> (model, summary). COLMAP's mapper ends with a least-squares adjustment, in which the few bad
    observations that survive its filters pull the cameras; the robust loss lets them go."""
    from topicfm_jax.sfm.refinement.bundle import BundleOptions, bundle_adjust, problem_from_model, write_to_model

    pycolmap = require_pycolmap()
    t0 = time.perf_counter()
    problem, pids = problem_from_model(model)
    problem, summary = bundle_adjust(problem, BundleOptions(loss=opts.loss, loss_scale=opts.loss_scale_px,
                                                            fixed_poses=fixed_poses,
                                                            refine_intrinsics=not fixed_poses))
    write_to_model(model, problem, pids)
    manager = pycolmap.ObservationManager(model)
    filtered = manager.filter_all_points3D(FILTER_MAX_REPROJ_PX, 1.5)
    filtered += manager.filter_observations_with_negative_depth()
    model.update_point_3d_errors()
    return model, {"observations": problem.num_observations, "filtered_observations": int(filtered),
                   "bundle": summary.to_dict(), "bundle_adjustment_s": summary.seconds,
                   "seconds": time.perf_counter() - t0}


def refine_model(model, sk: SceneKeypoints | None, maps: DenseMaps | None, opts: RefineOptions,
                 fixed_poses: bool = False) -> tuple[object, dict]:
    """The second adjustment (dense maps `maps`) and the bundle adjustment (module doc), in place ->
    (model, summary). With mode "rba": `robust_bundle_adjustment` alone (no `sk` or `maps` needed)."""
    if not opts.adjusts_model_keypoints:
        return robust_bundle_adjustment(model, opts, fixed_poses)
    pycolmap = require_pycolmap()
    t0 = time.perf_counter()
    tracks, ids = model_tracks(model, sk.scores)
    start = model_positions(model, tracks, ids)
    adj = adjust(tracks, start, maps, opts)
    t1 = time.perf_counter()
    for i, iid in enumerate(ids):
        obs = np.flatnonzero(tracks.image == i)
        pts = model.images[iid].points2D
        for o in obs[adj.keep[obs] & adj.moved[obs] & ~adj.uncertain[obs]]:
            pts[int(tracks.keypoint[o])].xy = adj.positions[o] + COLMAP_OFFSET
        for o in obs[~adj.keep[obs]]:
            if pts[int(tracks.keypoint[o])].has_point3D():
                model.delete_observation(iid, int(tracks.keypoint[o]))
    bundle = {}
    if opts.weighted:
        bundle = weighted_bundle_adjustment(model, tracks, ids, adj, opts, fixed_poses)
    else:
        ba = pycolmap.BundleAdjustmentOptions()
        ba.print_summary = False
        if fixed_poses:
            ba.refine_rig_from_world = False
            ba.refine_sensor_from_rig = False
            ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        with quiet_logs(), captured_stderr():
            pycolmap.bundle_adjustment(model, ba)
    manager = pycolmap.ObservationManager(model)
    filtered = manager.filter_all_points3D(FILTER_MAX_REPROJ_PX, 1.5)
    filtered += manager.filter_observations_with_negative_depth()
    model.update_point_3d_errors()  # the points' errors as the adjusted model has them (the summary reports them)
    move = np.linalg.norm(adj.positions - start, axis=1)[adj.moved & adj.keep & ~adj.uncertain]
    summary = {"tracks": tracks.num_tracks, "observations": tracks.num_observations,
               "adjusted": int(adj.moved.sum()), "uncertain": int(adj.uncertain.sum()),
               "left_tracks": int((~adj.keep).sum()),
               "median_move_px": float(np.median(move)) if len(move) else 0.0,
               "p95_move_px": float(np.percentile(move, 95)) if len(move) else 0.0,
               "filtered_observations": int(filtered), "adjust_s": t1 - t0, **bundle,
               "bundle_adjustment_s": time.perf_counter() - t1, "seconds": time.perf_counter() - t0}
    return model, summary


def model_keypoints(model, sk: SceneKeypoints) -> SceneKeypoints:
    """`sk` with the keypoints of the model's registered images taken from the model (its point2D
    positions: after `refine_model` they are the adjusted ones), for features.h5."""
    keypoints = dict(sk.keypoints)
    for im in model.images.values():
        if im.has_pose and im.name in keypoints and len(im.points2D) == len(keypoints[im.name]):
            keypoints[im.name] = (np.array([p.xy for p in im.points2D], np.float32).reshape(-1, 2)
                                  - COLMAP_OFFSET)
    return SceneKeypoints(keypoints, sk.scores, sk.matches, sk.match_scores, sk.raw_keypoints)


__all__ = ["FILTER_MAX_REPROJ_PX", "model_tracks", "model_positions", "observation_weights",
           "weighted_bundle_adjustment", "robust_bundle_adjustment", "refine_model", "model_keypoints"]
