"""Visual localization against a COLMAP model: 2D-3D matches through the model's keypoints, absolute pose.

A query's matches with a model image are assigned to that image's existing keypoints within `radius`
pixels (as hloc does for dense matchers), which reach the model's 3D points; the 2D-3D matches of all
the query's model images go to `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + refinement,
threshold `ransac_px`). Queries come as hloc's `queries_with_intrinsics.txt` lines (`name MODEL W H
params...`); poses are written as the visual-localization benchmark's `name qw qx qy qz tx ty tz`
(world to camera).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.colmap import COLMAP_OFFSET
from topicfm_jax.sfm.errors import SfmInputError, require_pycolmap
from topicfm_jax.sfm.keypoints import assign_to_keypoints

MIN_2D3D = 4  # fewer 2D-3D matches than this: no pose is tried


@dataclasses.dataclass(frozen=True)
class Query:
    """One query image: name (relative to the query image folder) and its camera (a COLMAP model name,
    width, height and the model's parameters)."""

    name: str
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def camera(self):
        pycolmap = require_pycolmap()
        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=np.asarray(self.params, np.float64))


def read_queries(path: str | Path) -> list[Query]:
    """Queries of an hloc `queries_with_intrinsics.txt` file: `name MODEL W H params...` per line.

    Blank lines and '#' comments are skipped. A line that does not parse (too few fields, a size or
    parameter that is not a number, an unknown camera model or a wrong number of parameters) is an
    error naming the file and line. An empty file is an error.
    """
    pycolmap = require_pycolmap()
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise SfmInputError(f"cannot read the query list {path}: {e.strerror or e}") from None
    out, seen = [], set()
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{n}"
        if len(parts) < 5:
            raise SfmInputError(f"{where}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}")
        name, model, w, h, *params = parts
        try:
            w, h, params = int(w), int(h), tuple(float(p) for p in params)
        except ValueError:
            raise SfmInputError(f"{where}: width, height and parameters must be numbers, got {line!r}") from None
        try:
            cam = pycolmap.Camera(model=model, width=w, height=h, params=np.asarray(params, np.float64))
            ok = cam.verify_params()
        except Exception:  # noqa: BLE001 - pycolmap rejects unknown models with its own error types
            raise SfmInputError(f"{where}: unknown camera model {model!r} (COLMAP's names: SIMPLE_PINHOLE, "
                                "PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, ...)") from None
        if not ok:
            raise SfmInputError(f"{where}: {model} takes {len(cam.params_info.split(','))} parameters "
                                f"({cam.params_info}), got {len(params)}")
        if w <= 0 or h <= 0:
            raise SfmInputError(f"{where}: width and height must be positive, got {w}x{h}")
        if name in seen:
            raise SfmInputError(f"{where}: query {name!r} is listed twice")
        seen.add(name)
        out.append(Query(name, model, w, h, params))
    if not out:
        raise SfmInputError(f"the query list {path} holds no queries")
    return out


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
        w, x, y, z = self.qvec
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def correspondences_2d3d(model, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float):
    """(query points [K, 2], 3D points [K, 3], point3D ids [K]) from a query's matches with model images.

    matches: {model image name: (query keypoints [N, 2], model-image keypoints [N, 2])}, our pixel
    convention. Each model-image keypoint is assigned to the nearest keypoint of that image in the model
    within `radius` px; those with a 3D point give a 2D-3D match. Equal (query point, 3D point) pairs
    count once."""
    by_name = {im.name: im for im in model.images.values() if im.has_pose}
    q_all, ids_all = [], []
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
    if not q_all:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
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


def localize(model, camera, name: str, matches: dict[str, tuple[np.ndarray, np.ndarray]], radius: float,
             ransac_px: float) -> QueryResult:
    """One query: its matches with model images -> 2D-3D matches -> pose (see the module doc)."""
    q, xyz, _ = correspondences_2d3d(model, matches, radius)
    return estimate_pose(name, camera, q, xyz, ransac_px)


def write_poses(path: str | Path, results: list[QueryResult]) -> Path:
    """`name qw qx qy qz tx ty tz` per query, world to camera (a failed query gets the identity pose)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{r.name} {' '.join(f'{v:.10g}' for v in (*r.qvec, *r.tvec))}\n" for r in results))
    return path


def read_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (qvec [4] (w, x, y, z), tvec [3])} of a poses file."""
    out = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 8:
            raise SfmInputError(f"{path}:{n}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        out[parts[0]] = (np.asarray(parts[1:5], np.float64), np.asarray(parts[5:], np.float64))
    return out


__all__ = ["MIN_2D3D", "Query", "read_queries", "QueryResult", "correspondences_2d3d", "estimate_pose", "localize",
           "write_poses", "read_poses"]
