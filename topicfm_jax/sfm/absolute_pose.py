"""Absolute pose of a query from its matches with the images of a COLMAP model.

A query's matches with a model image are assigned to that image's existing keypoints within `radius`
pixels (as hloc does for dense matchers), which reach the model's 3D points; the 2D-3D matches of all
the query's model images go to `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + non-linear
refinement, threshold `ransac_px`, the query's intrinsics fixed).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from topicfm_jax.sfm.colmap import COLMAP_OFFSET
from topicfm_jax.sfm.errors import require_pycolmap
from topicfm_jax.sfm.keypoints import assign_to_keypoints

MIN_2D3D = 4  # fewer 2D-3D matches than this: no pose is tried


@dataclasses.dataclass
class QueryResult:
    """A query's localization: success, the pose (world to camera: qvec (w, x, y, z), tvec), the 2D-3D
    matches tried, RANSAC inliers, and the reason of a failure."""

    name: str
    success: bool
    qvec: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    tvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    num_2d3d: int = 0
    num_inliers: int = 0
    reason: str = ""

    def rotation(self) -> np.ndarray:
        """The world-to-camera rotation matrix [3, 3] of qvec."""
        from scipy.spatial.transform import Rotation

        w, x, y, z = self.qvec
        return Rotation.from_quat([x, y, z, w]).as_matrix()


def correspondences_2d3d(model, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float, refine=None):
    """(query points [K, 2], 3D points [K, 3], point3D ids [K]) from a query's matches with model images.

    matches: {model image name: (query keypoints [N, 2], model-image keypoints [N, 2])}, our pixel
    convention. Each model-image keypoint is assigned to the nearest keypoint of that image in the model
    within `radius` px; those with a 3D point give a 2D-3D match. `refine` (a `QueryRefiner`) then moves
    the query points toward the features of the model keypoints they reached, leaving out those whose
    position stays uncertain. Equal (query point, 3D point) pairs count once."""
    by_name = {im.name: im for im in model.images.values() if im.has_pose}
    q_all, ids_all, sources = [], [], []
    for name, (kq, kd) in matches.items():
        im = by_name.get(name)
        if im is None or len(kq) == 0:
            continue
        pts = im.points2D
        xy = np.array([p.xy for p in pts], np.float64).reshape(-1, 2) - COLMAP_OFFSET
        p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in pts], np.int64)
        idx = assign_to_keypoints(kd, xy, radius)
        ok = idx >= 0
        ok[ok] = p3d[idx[ok]] >= 0
        q_all.append(np.asarray(kq, np.float64)[ok])
        ids_all.append(p3d[idx[ok]])
        sources.append((name, xy[idx[ok]]))
    if not q_all:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
    if refine is not None:
        q_all, ids_all = refine(q_all, ids_all, sources)
    q, ids = np.concatenate(q_all), np.concatenate(ids_all)
    _, first = np.unique(np.concatenate([np.round(q, 3), ids[:, None].astype(np.float64)], 1), axis=0,
                         return_index=True)
    first = np.sort(first)
    q, ids = q[first], ids[first]
    xyz = np.array([model.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)
    return q, xyz, ids


def estimate_pose(name: str, camera, points2d: np.ndarray, points3d: np.ndarray, ransac_px: float) -> QueryResult:
    """Absolute pose of one query from 2D-3D matches (our pixel convention for points2d)."""
    pycolmap = require_pycolmap()
    n = len(points2d)
    if n < MIN_2D3D:
        return QueryResult(name, False, num_2d3d=n, reason=f"{n} 2D-3D matches (at least {MIN_2D3D} needed)")
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(ransac_px)
    est.ransac.random_seed = 0
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ret = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2d, np.float64) + COLMAP_OFFSET,
                                                     np.asarray(points3d, np.float64), camera, est, ref)
    if ret is None:
        return QueryResult(name, False, num_2d3d=n, reason="no pose: RANSAC found no model")
    T = ret["cam_from_world"]
    x, y, z, w = np.asarray(T.rotation.quat, np.float64)
    inl = int(ret.get("num_inliers", np.sum(ret.get("inlier_mask", []))))
    return QueryResult(name, True, (float(w), float(x), float(y), float(z)),
                       tuple(float(v) for v in np.asarray(T.translation)), n, inl)


@dataclasses.dataclass
class QueryRefiner:
    """Keypoint adjustment of one query's points (`refine`): each query point moves, within the bound,
    toward the feature of the model keypoint it was matched with (a keypoint of a track that the model's
    own refinement made consistent); points left with an uncertain position are dropped.

    maps: `refine.DenseMaps` of the folder holding the model images and the query; opts:
    `refine.RefineOptions`; query: the query's image name."""

    maps: object
    opts: object
    query: str

    def __call__(self, q_all: list, ids_all: list, sources: list) -> tuple[list, list]:
        from topicfm_jax.sfm.refine import align_in_image, features_at, within_limits

        targets = np.concatenate([features_at(self.maps, name, xy) for name, xy in sources])
        q = np.concatenate(q_all)
        moved, cost, sigma = align_in_image(self.maps, self.query, q, targets, self.opts)
        keep = within_limits(cost, sigma, self.opts)
        return [moved[keep].astype(np.float64)], [np.concatenate(ids_all)[keep]]


def localize(model, camera, name: str, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float,
             ransac_px: float, refine: QueryRefiner | None = None) -> QueryResult:
    """One query: its matches with model images -> 2D-3D matches (refined with `refine`) -> pose (see the
    module doc)."""
    q, xyz, _ = correspondences_2d3d(model, matches, radius, refine)
    return estimate_pose(name, camera, q, xyz, ransac_px)


__all__ = ["MIN_2D3D", "QueryResult", "correspondences_2d3d", "estimate_pose", "QueryRefiner", "localize"]
