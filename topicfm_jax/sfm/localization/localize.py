"""The localization step: query photos against a COLMAP model, as hloc's `localize_sfm.main` takes its paths.

`localize_sfm(matcher, paths, opts)` is the whole step: `prepare` reads the model (whole, or in parts when it
is a large binary model: `io.model_files`) and the query list, checks that every image is in the folder,
and chooses the pairs (every model image, `--top-k` retrieval or a pairs file); `run` matches those pairs
into the work folder (`matching.pair_matching`, resumable), localizes every query (`localize_queries`:
2D-3D matches through the model's keypoints, absolute pose, the query's keypoints refined with
`opts.refine`), and writes the poses, the JSON log and hloc's files beside the poses. `topicfm-jax localize`
runs the two with its sharding in between (each process of one JAX runtime matches its share of the pairs).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io.images import check_images_exist
from topicfm_jax.sfm.io.model_files import BinaryModel, is_binary_model
from topicfm_jax.sfm.localization.absolute_pose import ModelIndex, QueryRefiner, QueryResult, assign_to_model, localize
from topicfm_jax.sfm.localization.queries import Query, read_queries, write_log, write_poses
from topicfm_jax.sfm.localization.query_record import QUERIES_FILE, QueryRecord, query_matches, write_hloc_files
from topicfm_jax.sfm.localization.retrieval import model_image_names, top_k_pairs
from topicfm_jax.sfm.mapping import colmap
from topicfm_jax.sfm.matching.pair_matching import DEFAULT_CACHE_MB, FeatureCache, match_pairs
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
from topicfm_jax.sfm.pairs.lists import Pair, read_pairs
from topicfm_jax.sfm.pairs.order import graph_order
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.options import DEFAULT_QUERY_MODE, RefineOptions

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class LocalizePaths:
    """The step's files: the model folder, the image folder (the model's images and the queries), the query
    list, the poses file written; the work folder of the query matches (default POSES stem + `_work`) and the
    JSON log (default POSES stem + `_log.json`)."""

    model: Path
    images: Path
    queries: Path
    poses: Path
    work: Path | None = None
    log: Path | None = None

    @property
    def work_dir(self) -> Path:
        return Path(self.work) if self.work else Path(self.poses).parent / f"{Path(self.poses).stem}_work"

    @property
    def log_path(self) -> Path:
        return Path(self.log) if self.log else Path(self.poses).parent / f"{Path(self.poses).stem}_log.json"


@dataclasses.dataclass(frozen=True)
class LocalizeOptions:
    """radius: px within which a query match is assigned to a model keypoint; ransac_px: the absolute pose's
    RANSAC threshold; refine: the query keypoints' adjustment (mode "none" or "ka"); top_k: match each query
    with K retrieved model images (None: with every model image); pairs: an hloc pairs file of (query, model
    image) pairs instead; cache_mb, batch: as the matching's; weights: the matcher's label (kept with the
    matches); progress: progress bars."""

    radius: float
    ransac_px: float
    refine: RefineOptions = RefineOptions(mode=DEFAULT_QUERY_MODE)
    top_k: int | None = None
    pairs: Path | None = None
    cache_mb: float = DEFAULT_CACHE_MB
    batch: int | None = None
    weights: str = ""
    progress: bool = True

    def __post_init__(self):
        if self.refine.mode not in ("none", "ka"):
            raise SfmInputError("localize --refine takes none or ka (ka+ba is reconstruct's)")
        if self.top_k is not None and self.top_k < 1:
            raise SfmInputError(f"--top-k must be >= 1, got {self.top_k}")
        if not self.ransac_px > 0:
            raise SfmInputError(f"--ransac-px must be > 0, got {self.ransac_px}")


@dataclasses.dataclass
class LocalizationPlan:
    """What `prepare` found: the model (a pycolmap.Reconstruction or a `BinaryModel`), its registered image
    names, the queries, the (model image, query) pairs to match, and the feature cache the retrieval filled."""

    model: object
    names: list[str]
    queries: list[Query]
    pairs: list[Pair]
    cache: FeatureCache

    @property
    def image_names(self) -> list[str]:
        """Every image the pairs may read: the model's and the queries'."""
        return self.names + sorted({q.name for q in self.queries})


@dataclasses.dataclass
class LocalizeResult:
    """The step's outcome: one QueryResult per query (in the query list's order), the matching's and the
    localization's statistics, and the files written."""

    results: list[QueryResult]
    stats: dict
    poses: Path
    log: Path

    @property
    def localized(self) -> int:
        return sum(r.success for r in self.results)


def query_pairs(path: Path, names: list[str], queries: list[Query]) -> list[Pair]:
    """The (model image, query) pairs of an hloc pairs file (either order per line); a line joining two model
    images or two queries is an error naming it."""
    qnames = {q.name for q in queries}
    pairs = []
    for a, b in read_pairs(path, known=set(names) | qnames):
        if (a in qnames) == (b in qnames):
            raise SfmInputError(f"{path}: the pair ({a}, {b}) must join a query and a model image")
        pairs.append((b, a) if a in qnames else (a, b))
    return pairs


def prepare(matcher, paths: LocalizePaths, opts: LocalizeOptions) -> LocalizationPlan:
    """Read and check the model and the queries, and choose the pairs (see the module doc)."""
    if opts.top_k is None and is_binary_model(paths.model):  # read in parts: a model too large to load whole
        model = BinaryModel(paths.model)
    else:  # the retrieval's covisibility reads the whole model
        model = colmap.read_model(paths.model)
    names = model_image_names(model)
    if not names:
        raise SfmInputError(f"the model {paths.model} has no registered images")
    image_dir = Path(paths.images)
    check_images_exist(image_dir, names, f"the model {paths.model}")
    queries = read_queries(paths.queries)
    check_images_exist(image_dir, [q.name for q in queries], f"the query list {paths.queries}")
    cache = FeatureCache(int(opts.cache_mb * 2**20))  # the retrieval's features, for the matching
    if opts.pairs:
        pairs = query_pairs(Path(opts.pairs), names, queries)
    elif opts.top_k is not None:
        pairs = top_k_pairs(matcher, image_dir, queries, model, opts.top_k, progress=opts.progress,
                            work_dir=paths.work_dir, cache=cache, weights=opts.weights)
    else:
        pairs = [(n, q.name) for q in queries for n in names if n != q.name]
    log.info("%d queries, %d model images, %d pairs", len(queries), len(names), len(pairs))
    return LocalizationPlan(model, names, queries, pairs, cache)


def query_order(queries: list[Query], pairs: list[Pair]) -> list[Query]:
    """The queries in the order they are localized: along the pair graph (reverse Cuthill-McKee), so that
    consecutive queries share model images (whose keypoints `absolute_pose.ModelIndex` keeps); queries
    without pairs last, in list order."""
    by_name = {q.name: q for q in queries}
    walk = [by_name[n] for n in (graph_order(pairs) if pairs else []) if n in by_name]
    seen = {q.name for q in walk}
    return walk + [q for q in queries if q.name not in seen]


def localize_queries(matcher, model, image_dir: str | Path, queries: list[Query], pairs: list[Pair], work_dir: Path,
                     weights: str, radius: float, ransac_px: float, cache_mb: float, batch: int | None = None,
                     progress: bool = True, refine=None, poses: str | Path | None = None,
                     cache=None) -> tuple[list[QueryResult], dict]:
    """Match `pairs` ((model image, query); raw matches in work_dir, resumable), then localize every query,
    its keypoints adjusted to the model's with `refine` (`RefineOptions`, mode "ka"; None or "none": as
    matched).

    model: a pycolmap.Reconstruction, a `model_files.BinaryModel` or an `absolute_pose.ModelIndex`. The
    queries go one at a time, in `query_order`, each reading its own pairs' matches from the store; each
    finished query is kept in work_dir's `query_record.QueryRecord`, which a rerun continues. With `poses`
    (the poses file's path), hloc's files of the queries are written beside it (`write_hloc_files`, prefix
    the poses file's path without its suffix). cache: as `matching.match_pairs`.

    Returns (one QueryResult per query, in the order of `queries`; the matching's statistics with the
    localization's under "localization")."""
    t0 = time.perf_counter()
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    index = model if isinstance(model, ModelIndex) else ModelIndex(model)
    settings = matcher_settings(matcher, weights)
    maps = None
    if refine is not None and refine.enabled:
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
            log.debug("%s: %s, %d 2D-3D matches, %d inliers%s", q.name, "localized" if res.success else "failed",
                      res.num_2d3d, res.num_inliers, f" ({res.reason})" if res.reason else "")
        t2 = time.perf_counter()
        files = write_hloc_files(record, index, [q.name for q in queries], Path(poses).with_suffix("")) \
            if poses is not None else ()
    out = stats.to_dict()
    out["localization"] = {"queries": len(queries), "done_before": before, "seconds": t2 - t1,
                           "hloc_files_s": time.perf_counter() - t2, "model_images_read": index.made,
                           "record_restarted": record.restarted, "hloc_files": [str(f) for f in files],
                           "total_s": time.perf_counter() - t0}
    return [results[q.name] for q in queries], out


def run(matcher, plan: LocalizationPlan, paths: LocalizePaths, opts: LocalizeOptions,
        meta: dict | None = None) -> LocalizeResult:
    """Match the plan's pairs, localize every query, write the poses, the JSON log (with `meta`) and hloc's
    files."""
    t0 = time.perf_counter()
    results, stats = localize_queries(matcher, plan.model, paths.images, plan.queries, plan.pairs, paths.work_dir,
                                      opts.weights, opts.radius, opts.ransac_px, opts.cache_mb, opts.batch,
                                      progress=opts.progress, refine=opts.refine, poses=paths.poses,
                                      cache=plan.cache)
    poses = write_poses(paths.poses, results)
    logged = write_log(paths.log_path, results, {
        "model": str(paths.model), "weights": opts.weights, "merge_radius": opts.radius,
        "ransac_px": opts.ransac_px, "pairs": len(plan.pairs), "refine": opts.refine.mode, "matching": stats,
        "seconds": time.perf_counter() - t0, **(meta or {})})
    out = LocalizeResult(results, stats, poses, logged)
    log.info("%d/%d queries localized -> %s", out.localized, len(results), poses)
    return out


def localize_sfm(matcher, paths: LocalizePaths, opts: LocalizeOptions, meta: dict | None = None) -> LocalizeResult:
    """The whole step in one process: `prepare`, then `run`."""
    return run(matcher, prepare(matcher, paths, opts), paths, opts, meta)


__all__ = ["LocalizePaths", "LocalizeOptions", "LocalizationPlan", "LocalizeResult", "query_pairs", "prepare",
           "query_order", "localize_queries", "run", "localize_sfm"]
