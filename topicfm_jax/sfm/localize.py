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
import json
from collections import Counter
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.absolute_pose import QueryResult
from topicfm_jax.sfm.errors import SfmInputError, require_pycolmap
from topicfm_jax.sfm.pairs import Pair, text_lines, write_lines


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
    out, seen = [], set()
    for n, parts in text_lines(path, "the query list"):
        line = " ".join(parts)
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


def write_poses(path: str | Path, results: list[QueryResult]) -> Path:
    """`name qw qx qy qz tx ty tz` per query, world to camera (a failed query gets the identity pose)."""
    return write_lines(path, (f"{r.name} {' '.join(f'{v:.10g}' for v in (*r.qvec, *r.tvec))}" for r in results))


def read_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (qvec [4] (w, x, y, z), tvec [3])} of a poses file."""
    out = {}
    for n, parts in text_lines(path, "the poses file"):
        line = " ".join(parts)
        if len(parts) != 8:
            raise SfmInputError(f"{path}:{n}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        out[parts[0]] = (np.asarray(parts[1:5], np.float64), np.asarray(parts[5:], np.float64))
    return out




# ----------------------------------------------------------------------------- the localization run


def model_image_names(model) -> list[str]:
    """Names of the model's registered images, in image-id order."""
    return [im.name for im in sorted(model.images.values(), key=lambda im: im.image_id) if im.has_pose]


def covisibility(model) -> dict[str, Counter]:
    """{image name: Counter(other image name -> 3D points both see)} over the model's registered images."""
    names = {im.image_id: im.name for im in model.images.values()}
    co: dict[str, Counter] = {n: Counter() for n in model_image_names(model)}
    for p in model.points3D.values():
        ids = sorted({names[e.image_id] for e in p.track.elements})
        for a in ids:
            co[a].update(b for b in ids if b != a)
    return co


def global_descriptor(feats) -> np.ndarray:
    """A retrieval descriptor of an image from its coarse backbone features (`ImageFeatures`): the mean of
    the L2-normalised features of its real cells, L2-normalised [C]."""
    f = np.asarray(feats.feat_c[0], np.float32)[feats.mask]
    f /= np.linalg.norm(f, axis=-1, keepdims=True) + 1e-8
    d = f.mean(axis=0)
    return d / (np.linalg.norm(d) + 1e-8)


def top_k_pairs(matcher, image_dir: Path, queries: list[Query], model, k: int, progress: bool = True) -> list[Pair]:
    """Each query with k model images: the most similar one by `global_descriptor` (the anchor), then the
    anchor's most covisible images (most shared 3D points). Pairs are (model image, query)."""
    from tqdm import tqdm

    from topicfm_jax.sfm.matching import read_gray

    names = model_image_names(model)
    co = covisibility(model)
    bar = tqdm(names + [q.name for q in queries], desc="retrieval", unit="image", disable=not progress)
    desc = {n: global_descriptor(matcher.extract(read_gray(image_dir, n), n)) for n in bar}
    db = np.stack([desc[n] for n in names])
    pairs = []
    for q in queries:
        others = [k for k, n in enumerate(names) if n != q.name]  # a query that is also a model image
        anchor = names[others[int(np.argmax(db[others] @ desc[q.name]))]]
        chosen = [anchor] + [n for n, _ in co[anchor].most_common() if n != anchor]
        chosen += [n for n in names if n not in chosen]  # fewer covisible images than k: by model order
        pairs += [(n, q.name) for n in [n for n in chosen if n != q.name][:k]]
    return pairs


def localize_queries(matcher, model, image_dir: str | Path, queries: list[Query], pairs: list[Pair], work_dir: Path,
                     weights: str, radius: float, ransac_px: float, cache_mb: float, batch: int | None = None,
                     progress: bool = True, refine=None) -> tuple[list[QueryResult], dict]:
    """Match `pairs` ((model image, query); raw matches in work_dir, resumable), then localize every query,
    its keypoints adjusted to the model's with `refine` (`refine.RefineOptions`, mode "ka"; None or "none":
    as matched).

    Returns (one QueryResult per query, in the order of `queries`; matching statistics)."""
    from topicfm_jax.sfm.absolute_pose import QueryRefiner, localize
    from topicfm_jax.sfm.matching import match_pairs
    from topicfm_jax.sfm.reconstruct import matcher_settings
    from topicfm_jax.sfm.store import MAIN_FILE, MatchStore

    image_dir = Path(image_dir)
    with MatchStore(Path(work_dir) / MAIN_FILE, matcher_settings(matcher, weights)) as store:
        stats = match_pairs(matcher, image_dir, pairs, store, cache_mb=cache_mb, batch=batch, progress=progress,
                            desc="query pairs")
        by_query: dict[str, dict] = {q.name: {} for q in queries}
        for db_name, q in pairs:
            if store.has(db_name, q):
                kd, kq, _ = store.read(db_name, q)
                by_query[q][db_name] = (kq, kd)
    maps = None
    if refine is not None and refine.enabled:
        from topicfm_jax.sfm.refine import DenseMaps

        maps = DenseMaps(refine.features, image_dir, matcher, cache_mb)
    results = []
    for q in queries:
        if q.name in stats.skipped_images:
            results.append(QueryResult(q.name, False, reason=f"image not read: {stats.skipped_images[q.name]}"))
            continue
        refiner = None if maps is None else QueryRefiner(maps, refine, q.name)
        results.append(localize(model, q.camera(), q.name, by_query[q.name], radius, ransac_px, refiner))
    return results, stats.to_dict()


def write_log(path: str | Path, results: list[QueryResult], meta: dict) -> Path:
    """The run's JSON log: every query's success, 2D-3D matches, inliers and, for a failure, the reason."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    failed = [dataclasses.asdict(r) for r in results if not r.success]
    path.write_text(json.dumps({**meta, "queries": len(results), "localized": len(results) - len(failed),
                                "failed": failed, "results": [dataclasses.asdict(r) for r in results]}, indent=1))
    return path


__all__ = ["Query", "read_queries", "write_poses", "read_poses", "model_image_names", "covisibility",
           "global_descriptor", "top_k_pairs", "localize_queries", "write_log"]
