"""Absolute pose of a query from its matches with the images of a COLMAP model.

A query's matches with a model image are assigned to that image's existing keypoints within `radius`
pixels (as hloc does for dense matchers), which reach the model's 3D points; the 2D-3D matches of all
the query's model images go to `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + non-linear
refinement, threshold `ransac_px`, the query's intrinsics fixed).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from topicfm_jax.sfm.errors import require_pycolmap
from topicfm_jax.sfm.keypoints.merge import assign_to_keypoints
from topicfm_jax.sfm.mapping.colmap import COLMAP_OFFSET
from topicfm_jax.utils.lru import BoundedCache

MIN_2D3D = 4  # fewer 2D-3D matches than this: no pose is tried


@dataclasses.dataclass
class QueryResult:
    """A query's localization: success, the pose (world to camera: qvec (w, x, y, z), tvec), the 2D-3D
    matches tried, RANSAC inliers, the reason of a failure, and the model images it used."""

    name: str
    success: bool
    qvec: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    tvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    num_2d3d: int = 0
    num_inliers: int = 0
    reason: str = ""
    pairs_used: list[str] = dataclasses.field(default_factory=list)  # model images whose matches reached 3D points

    def rotation(self) -> np.ndarray:
        """The world-to-camera rotation matrix [3, 3] of qvec."""
        from scipy.spatial.transform import Rotation

        w, x, y, z = self.qvec
        return Rotation.from_quat([x, y, z, w]).as_matrix()


class ModelIndex:
    """What localization reads of a model: its registered images' keypoints (our pixel convention) with their
    3D point ids and a k-d tree of them, made when an image is first asked for and kept for the
    `cache_images` images used last, and the 3D points' positions by id.

    model: a pycolmap.Reconstruction, or a `model_files.BinaryModel` (a binary model folder read in parts,
    for models too large to load whole). Both give the same numbers for the same model."""

    def __init__(self, model, cache_images: int = 256):
        self.model = model
        self.binary = hasattr(model, "points2D")  # model_files.BinaryModel
        self.cache = BoundedCache(max_items=cache_images, size=lambda item: 0)
        self.made = 0
        if self.binary:
            self.registered = model.names()
        else:
            images = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.image_id)
            self.by_name = {im.name: im for im in images}
            self.registered = list(self.by_name)
        self.known = set(self.registered)

    def __contains__(self, name: str) -> bool:
        return name in self.known

    @property
    def num_points3D(self) -> int:
        return int(self.model.num_points3D if self.binary else self.model.num_points3D())

    def image(self, name: str) -> tuple[np.ndarray, np.ndarray, cKDTree]:
        """(keypoints [M, 2] float64, point3D ids [M] int64 (-1: none), k-d tree of the keypoints) of a
        registered image."""
        item = self.cache.get(name)
        if item is not None:
            return item
        if self.binary:
            xy, p3d = self.model.points2D(name)
            xy = xy - COLMAP_OFFSET
        else:
            pts = self.by_name[name].points2D
            xy = np.array([p.xy for p in pts], np.float64).reshape(-1, 2) - COLMAP_OFFSET
            p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in pts], np.int64)
        item = (xy, p3d, cKDTree(xy) if len(xy) else None)
        self.made += 1
        self.cache.put(name, item)
        return item

    def xyz(self, ids: np.ndarray) -> np.ndarray:
        """[K, 3] float64 positions of the 3D points `ids`."""
        if self.binary:
            return self.model.xyz(ids)
        return np.array([self.model.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)


def assign_to_model(index: ModelIndex, matches: dict[str, tuple[np.ndarray, np.ndarray]],
                    radius: float) -> dict[str, np.ndarray]:
    """{model image name: [N] index of the model keypoint each of its matched keypoints is assigned to (the
    nearest within `radius` px, else -1)} for the registered images among `matches` (see
    `correspondences_2d3d`)."""
    out = {}
    for name, (kq, kd) in matches.items():
        if name not in index or len(kq) == 0:
            continue
        xy, _, tree = index.image(name)
        out[name] = assign_to_keypoints(kd, xy, radius, tree)
    return out


def correspondences_2d3d(model, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float, refine=None,
                         index: ModelIndex | None = None, assigned: dict[str, np.ndarray] | None = None):
    """(query points [K, 2], 3D points [K, 3], point3D ids [K]) from a query's matches with model images.

    matches: {model image name: (query keypoints [N, 2], model-image keypoints [N, 2])}, our pixel
    convention. Each model-image keypoint is assigned to the nearest keypoint of that image in the model
    within `radius` px; those with a 3D point give a 2D-3D match. `refine` (a `QueryRefiner`) then moves
    the query points toward the features of the model keypoints they reached (see `QueryRefiner` for those
    whose aligned position is uncertain). Equal (query point, 3D point) pairs count once. index: the model's
    `ModelIndex` (made here when None); assigned: `assign_to_model`'s result, when already known."""
    index = ModelIndex(model) if index is None else index
    assigned = assign_to_model(index, matches, radius) if assigned is None else assigned
    q_all, ids_all, sources = [], [], []
    for name, (kq, _) in matches.items():
        if name not in assigned:
            continue
        xy, p3d, _ = index.image(name)
        idx = assigned[name]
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
    return q, index.xyz(ids), ids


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
    own refinement made consistent); a point whose aligned position is uncertain stays where it was matched
    (`RefineOptions.uncertain` "stay") or is dropped ("leave"), as is one whose cost ends above max_cost.

    maps: `refine.DenseMaps` of the folder holding the model images and the query; opts:
    `refine.RefineOptions`; query: the query's image name."""

    maps: object
    opts: object
    query: str

    def __call__(self, q_all: list, ids_all: list, sources: list) -> tuple[list, list]:
        from topicfm_jax.sfm.refinement.keypoint_adjustment import align_in_image, features_at, settle

        targets = np.concatenate([features_at(self.maps, name, xy) for name, xy in sources])
        q = np.concatenate(q_all)
        aligned, cost, sigma = align_in_image(self.maps, self.query, q, targets, self.opts)
        moved, keep, _ = settle(q, aligned, cost, sigma, self.opts)
        return [moved[keep].astype(np.float64)], [np.concatenate(ids_all)[keep]]


def localize(model, camera, name: str, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float,
             ransac_px: float, refine: QueryRefiner | None = None, index: ModelIndex | None = None,
             assigned: dict[str, np.ndarray] | None = None) -> QueryResult:
    """One query: its matches with model images -> 2D-3D matches (refined with `refine`) -> pose (see the
    module doc). index, assigned: as `correspondences_2d3d`. The result names the model images whose
    matches reached 3D points (`pairs_used`)."""
    index = ModelIndex(model) if index is None else index
    assigned = assign_to_model(index, matches, radius) if assigned is None else assigned
    q, xyz, _ = correspondences_2d3d(model, matches, radius, refine, index, assigned)
    res = estimate_pose(name, camera, q, xyz, ransac_px)
    res.pairs_used = [n for n, idx in assigned.items() if np.any(index.image(n)[1][idx[idx >= 0]] >= 0)]
    return res


__all__ = ["MIN_2D3D", "QueryResult", "ModelIndex", "assign_to_model", "correspondences_2d3d", "estimate_pose",
           "QueryRefiner", "localize"]
