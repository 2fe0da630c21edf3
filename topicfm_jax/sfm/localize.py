"""Visual localization against a COLMAP model: 2D-3D matches through the model's keypoints, absolute pose.

A query's matches with a model image are assigned to that image's existing keypoints within `radius`
pixels (as hloc does for dense matchers), which reach the model's 3D points; the 2D-3D matches of all
the query's model images go to `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + refinement,
threshold `ransac_px`). Queries come as hloc's `queries_with_intrinsics.txt` lines (`name MODEL W H
params...`); poses are written as the visual-localization benchmark's `name qw qx qy qz tx ty tz`
(world to camera).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections import Counter
from pathlib import Path

import h5py
import numpy as np

from topicfm_jax.sfm.absolute_pose import QueryResult
from topicfm_jax.sfm.errors import SfmInputError, require_pycolmap
from topicfm_jax.sfm.pairs import Pair, text_lines, write_lines

DESCRIPTORS_FILE = "descriptors.h5"  # retrieval descriptors of a localize run's work folder (`top_k_pairs`)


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
    """Names of the model's registered images (a pycolmap.Reconstruction or a `model_files.BinaryModel`), in
    image-id order."""
    from topicfm_jax.sfm.model_files import BinaryModel

    if isinstance(model, BinaryModel):
        return model.names()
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


def top_k_pairs(matcher, image_dir: Path, queries: list[Query], model, k: int, progress: bool = True,
                work_dir: str | Path | None = None, cache=None) -> list[Pair]:
    """Each query with k model images: the most similar one by `global_descriptor` (the anchor), then the
    anchor's most covisible images (most shared 3D points). Pairs are (model image, query).

    work_dir: descriptors are kept in work_dir/DESCRIPTORS_FILE as they are made, and read from it by a
    rerun (no backbone pass); cache: a `matching.FeatureCache` the extracted features are put in, so that
    the matching that follows finds those it still holds."""
    from tqdm import tqdm

    from topicfm_jax.sfm.matching import read_gray

    names = model_image_names(model)
    co = covisibility(model)
    desc = {}
    with contextlib.ExitStack() as stack:
        known = None
        if work_dir is not None:
            Path(work_dir).mkdir(parents=True, exist_ok=True)
            known = stack.enter_context(h5py.File(Path(work_dir) / DESCRIPTORS_FILE, "a"))
        bar = tqdm(names + [q.name for q in queries], desc="retrieval", unit="image", disable=not progress)
        for n in bar:
            if known is not None and n in known:
                desc[n] = known[n][()]
                continue
            feats = matcher.extract(read_gray(image_dir, n), n)
            desc[n] = global_descriptor(feats)
            if cache is not None:
                cache.put(n, feats)
            if known is not None:
                known.create_dataset(n, data=desc[n])
                known.flush()
    db = np.stack([desc[n] for n in names])
    pairs = []
    for q in queries:
        others = [k for k, n in enumerate(names) if n != q.name]  # a query that is also a model image
        anchor = names[others[int(np.argmax(db[others] @ desc[q.name]))]]
        chosen = [anchor] + [n for n, _ in co[anchor].most_common() if n != anchor]
        chosen += [n for n in names if n not in chosen]  # fewer covisible images than k: by model order
        pairs += [(n, q.name) for n in [n for n in chosen if n != q.name][:k]]
    return pairs


def query_order(queries: list[Query], pairs: list[Pair]) -> list[Query]:
    """The queries in the order they are localized: along the pair graph (reverse Cuthill-McKee), so that
    consecutive queries share model images (whose keypoints `absolute_pose.ModelIndex` keeps); queries
    without pairs last, in list order."""
    from topicfm_jax.sfm.pair_order import graph_order

    by_name = {q.name: q for q in queries}
    walk = [by_name[n] for n in (graph_order(pairs) if pairs else []) if n in by_name]
    seen = {q.name for q in walk}
    return walk + [q for q in queries if q.name not in seen]


def localize_queries(matcher, model, image_dir: str | Path, queries: list[Query], pairs: list[Pair], work_dir: Path,
                     weights: str, radius: float, ransac_px: float, cache_mb: float, batch: int | None = None,
                     progress: bool = True, refine=None, poses: str | Path | None = None,
                     cache=None) -> tuple[list[QueryResult], dict]:
    """Match `pairs` ((model image, query); raw matches in work_dir, resumable), then localize every query,
    its keypoints adjusted to the model's with `refine` (`refine.RefineOptions`, mode "ka"; None or "none":
    as matched).

    model: a pycolmap.Reconstruction, a `model_files.BinaryModel` or an `absolute_pose.ModelIndex`. The
    queries go one at a time, in `query_order`, each reading its own pairs' matches from the store; each
    finished query is kept in work_dir's `query_record.QueryRecord`, which a rerun continues. With `poses`
    (the poses file's path), hloc's files of the queries are written beside it (`write_hloc_files`, prefix
    the poses file's path without its suffix). cache: as `matching.match_pairs`.

    Returns (one QueryResult per query, in the order of `queries`; the matching's statistics with the
    localization's under "localization")."""
    import time

    from topicfm_jax.sfm.absolute_pose import ModelIndex, QueryRefiner, assign_to_model, localize
    from topicfm_jax.sfm.matching import match_pairs
    from topicfm_jax.sfm.query_record import QUERIES_FILE, QueryRecord, query_matches, write_hloc_files
    from topicfm_jax.sfm.reconstruct import matcher_settings
    from topicfm_jax.sfm.store import MAIN_FILE, MatchStore

    t0 = time.perf_counter()
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    index = model if isinstance(model, ModelIndex) else ModelIndex(model)
    settings = matcher_settings(matcher, weights)
    maps = None
    if refine is not None and refine.enabled:
        from topicfm_jax.sfm.refine import DenseMaps

        maps = DenseMaps(refine.features, image_dir, matcher, cache_mb)
    record_settings = {"matches": settings, "radius": float(radius), "ransac_px": float(ransac_px),
                       "refine": dataclasses.asdict(refine) if maps is not None else None,
                       "model": {"images": len(index.registered), "points3D": index.num_points3D}}
    with MatchStore(work_dir / MAIN_FILE, settings) as store, \
            QueryRecord(work_dir / QUERIES_FILE, record_settings) as record:
        stats = match_pairs(matcher, image_dir, pairs, store, cache_mb=cache_mb, batch=batch, progress=progress,
                            desc="query pairs", cache=cache)
        t1 = time.perf_counter()
        of_query: dict[str, list[str]] = {q.name: [] for q in queries}
        for db_name, q in pairs:
            if q in of_query and store.has(db_name, q):
                of_query[q].append(db_name)
        results, before = {}, 0
        for q in query_order(queries, pairs):
            if q.name in stats.skipped_images:
                results[q.name] = QueryResult(q.name, False, reason=f"image not read: {stats.skipped_images[q.name]}")
                continue
            if record.has(q.name, of_query[q.name]):
                results[q.name] = record.result(q.name)
                before += 1
                continue
            raw = {}
            for db_name in of_query[q.name]:  # this query's matches only
                kd, kq, s = store.read(db_name, q.name)
                raw[db_name] = (kq, kd, s)
            assigned = assign_to_model(index, {n: (kq, kd) for n, (kq, kd, _) in raw.items()}, radius)
            refiner = None if maps is None else QueryRefiner(maps, refine, q.name)
            res = localize(None, q.camera(), q.name, {n: (kq, kd) for n, (kq, kd, _) in raw.items()}, radius,
                           ransac_px, refiner, index, assigned)
            record.write(res, query_matches(raw, assigned, radius), of_query[q.name])
            results[q.name] = res
        t2 = time.perf_counter()
        files = write_hloc_files(record, index, [q.name for q in queries], Path(poses).with_suffix("")) \
            if poses is not None else ()
    out = stats.to_dict()
    out["localization"] = {"queries": len(queries), "done_before": before, "seconds": t2 - t1,
                           "hloc_files_s": time.perf_counter() - t2, "model_images_read": index.made,
                           "record_restarted": record.restarted, "hloc_files": [str(f) for f in files],
                           "total_s": time.perf_counter() - t0}
    return [results[q.name] for q in queries], out


def write_log(path: str | Path, results: list[QueryResult], meta: dict) -> Path:
    """The run's JSON log: every query's success, 2D-3D matches, inliers and, for a failure, the reason."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    failed = [dataclasses.asdict(r) for r in results if not r.success]
    path.write_text(json.dumps({**meta, "queries": len(results), "localized": len(results) - len(failed),
                                "failed": failed, "results": [dataclasses.asdict(r) for r in results]}, indent=1))
    return path


__all__ = ["DESCRIPTORS_FILE", "Query", "read_queries", "write_poses", "read_poses", "model_image_names",
           "covisibility", "global_descriptor", "top_k_pairs", "query_order", "localize_queries", "write_log"]
