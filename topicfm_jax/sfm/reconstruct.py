"""`topicfm-jax reconstruct IMAGES OUT`: match pairs, merge keypoints, COLMAP mapping (or triangulation).

Stages, each timed in `summary.json`:
1. matching (`matching.match_pairs` into `OUT/raw_matches.h5`; a rerun skips the pairs done);
2. keypoints: the merge of `keypoints.scene_keypoints` (merge radius `merge_radius`), read from the store
   image by image (`keypoint_stream`); with `opts.refine` (ka, ka+ba) the scene's keypoints and matches
   are then held in memory for the track refinement (`refine.refine_scene`: keypoint adjustment along the
   tracks) -> `OUT/features.h5`, `OUT/matches.h5` (hloc's layout, `hloc_files`);
3. database (`OUT/database.db`: images, our keypoints and matches, COLMAP's two-view verification). With
   refine "none", stages 2 and 3 are one stream: each image's keypoints and each pair's matches go to
   features.h5, matches.h5 and the database as the merge gives them, and nothing of the scene is held;
4. mapping: pycolmap's incremental mapper, or with a reference model (known poses and intrinsics)
   triangulation only, as hloc's triangulation step; with `--refine ka+ba` then the model's tracks
   adjusted again and bundle-adjusted (`model_refine`) -> `OUT/model/` (binary COLMAP model);
5. `OUT/summary.json` (registered / total images, points, mean track length, mean reprojection error,
   seconds per stage, the matching, merge and refinement statistics) and `OUT/model.png` (a top view).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

from topicfm_jax.sfm import colmap, hloc_files
from topicfm_jax.sfm.block_triangulation import DEFAULT_BLOCK_IMAGES, triangulate_in_blocks
from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.keypoint_stream import MergeStats, TimedSink, replay, stream_keypoints, streamed_scene_keypoints
from topicfm_jax.sfm.keypoints import SceneKeypoints
from topicfm_jax.sfm.matching import DEFAULT_CACHE_MB, match_pairs
from topicfm_jax.sfm.pairs import Pair
from topicfm_jax.sfm.refine import DenseMaps, RefineOptions, refine_scene
from topicfm_jax.sfm.store import MAIN_FILE, MatchStore
from topicfm_jax.sfm.summary import clear_downstream, no_model_reason, write_summary
from topicfm_jax.utils.whole_files import written_whole

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
DEFAULT_MERGE_RADIUS = 2.0  # px, as the paper (after Patch2Pix)
PENDING_FILE = ".merge_pending.h5"  # the merge's waiting assignments beyond memory (deleted when it ends)


@dataclasses.dataclass(frozen=True)
class SfmOptions:
    """Settings of the keypoint, database and mapping stages (the matching settings are the Matcher's)."""

    merge_radius: float = DEFAULT_MERGE_RADIUS
    merge_position: str = "mean"
    min_score: float = 0.0  # matches below this confidence are left out
    camera_mode: str = "auto"
    verify_px: float = 4.0  # COLMAP's two-view RANSAC threshold (its default)
    cache_mb: float = DEFAULT_CACHE_MB
    batch: int | None = None  # pairs per pair-stage call (None: 1 on the CPU, 8 on a GPU)
    refine: RefineOptions = RefineOptions()  # the track refinement (`refine`); mode "none" skips it
    triangulation_ba: bool = True  # with a reference model: COLMAP's adjustment of the points (`colmap.triangulate`)
    # with a reference model of more images than this: triangulated in blocks of this many (`block_triangulation`;
    # 0: never)
    triangulation_block: int = DEFAULT_BLOCK_IMAGES


def list_images(image_dir: str | Path) -> list[str]:
    """Image files under `image_dir` (recursively; by suffix), as '/'-separated relative names, sorted."""
    root = Path(image_dir)
    if not root.is_dir():
        raise SfmInputError(f"image folder {root} not found")
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise SfmInputError(f"no images in {root} (looked for {', '.join(IMAGE_SUFFIXES)})")
    return names


def check_images_exist(image_dir: Path, names: list[str], what: str) -> None:
    """SfmInputError naming the first missing images of `names` in `image_dir` (`what` says where they come from)."""
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise SfmInputError(f"{len(missing)} image(s) of {what} are not in {image_dir}: "
                            f"{', '.join(missing[:3])}{more}")


def matcher_settings(matcher, weights: str) -> dict:
    """What must agree for stored raw matches to be reused: weights, resize rule, match settings, K_co."""
    cfg = matcher.cfg
    return {"weights": weights, "resize": dataclasses.asdict(cfg.resize), "match": dataclasses.asdict(cfg.match),
            "n_samples": cfg.coarse.n_samples, "compute_dtype": cfg.compute_dtype, "precision": cfg.precision}


def load_raw(store: MatchStore, pairs: list[Pair]) -> dict:
    """{pair: (keypoints0, keypoints1, scores)} of the pairs the store holds (missing ones left out)."""
    return {p: store.read(*p) for p in pairs if store.has(*p)}


def write_hloc(out_dir: Path, sk: SceneKeypoints, sizes: dict[str, tuple[int, int]] | None = None) -> tuple[Path, Path]:
    """features.h5 and matches.h5 of the scene keypoints in out_dir (hloc's layout)."""
    feats = hloc_files.write_features(out_dir / "features.h5", sk.keypoints, sk.scores, sizes)
    nk = {n: len(k) for n, k in sk.keypoints.items()}
    matches = hloc_files.write_matches(out_dir / "matches.h5", sk.matches, sk.match_scores, nk)
    return feats, matches


@dataclasses.dataclass
class StreamedMerge:
    """The keypoint merge read from the raw-match store image by image (`keypoint_stream`), as the source of
    `build_model`: calling it with the sinks hands them every image and pair as they come out."""

    store: MatchStore
    pairs: list[Pair]  # the pairs the store holds, in the order of the pair list
    opts: SfmOptions
    spill_path: Path

    def __call__(self, sinks) -> MergeStats:
        o = self.opts
        return stream_keypoints(self.store, self.pairs, o.merge_radius, sinks, o.merge_position, o.min_score,
                                spill_path=self.spill_path)


def build_model(image_dir: Path, names: list[str], sk: SceneKeypoints | StreamedMerge, work_dir: Path,
                opts: SfmOptions, reference=None, files: bool = False) -> tuple[object, dict]:
    """Database of `sk` -> verification -> mapping (or triangulation with `reference`). -> (model, seconds).

    sk: scene keypoints in memory, or a `StreamedMerge`, whose images and pairs go to the database (and
    with `files` to work_dir's features.h5 and matches.h5) as the merge gives them; the merge's statistics
    are then under "merge" of the result, its seconds under "keypoints_s" and the files' under "files_s"."""
    t0 = time.perf_counter()
    merge, files_s = None, 0.0
    with written_whole(work_dir / "database.db") as db:  # complete and verified, or absent
        colmap.new_database(db)
        if reference is None:
            ids = colmap.import_images(db, image_dir, names, opts.camera_mode)
        else:
            ids = colmap.database_from_model(db, reference)
        t_ids = time.perf_counter() - t0
        with contextlib.ExitStack() as stack:
            writer = stack.enter_context(colmap.DatabaseWriter(db, ids))
            sinks = [TimedSink(writer)]
            if files:
                sinks.append(TimedSink(stack.enter_context(hloc_files.SceneFiles(work_dir))))
            if isinstance(sk, SceneKeypoints):
                replay(sk, sinks)
                order = list(sk.matches)
            else:
                merge = sk(sinks)
                order = sk.pairs
        if files:
            files_s = sinks[1].seconds
        matched = set(writer.matched)
        pairs = [p for p in order if p in matched]  # the pair list's order, whatever order they came in
        t1 = time.perf_counter()
        verified = colmap.verify_matches(db, pairs, work_dir, opts.verify_px) if pairs else 0
    db = work_dir / "database.db"
    t2 = time.perf_counter()
    model_dir = work_dir / "model"
    blocked = None
    if reference is None:
        model = colmap.incremental_mapping(db, image_dir, work_dir / "mapper")
    elif 0 < opts.triangulation_block < reference.num_reg_images():
        with written_whole(model_dir, folder=True) as tmp:  # written block by block; the model is light
            model, blocked = triangulate_in_blocks(reference, db, image_dir, work_dir / "triangulation", tmp, pairs,
                                                   opts.triangulation_block, opts.triangulation_ba)
    else:
        model = colmap.triangulate(colmap.empty_copy(reference), db, image_dir, work_dir / "triangulation",
                                   opts.triangulation_ba)
    t3 = time.perf_counter()
    if model is not None and blocked is None:
        with written_whole(model_dir, folder=True) as tmp:
            model.write(tmp)
    out = {"database_s": t_ids + sinks[0].seconds, "verification_s": t2 - t1, "mapping_s": t3 - t2,
           "verified_pairs": verified}
    if blocked is not None:
        out["blocks"] = blocked
    if merge is not None:
        out.update(merge=merge.to_dict(), keypoints_s=merge.read_seconds + merge.merge_seconds, files_s=files_s)
    return model, out


def reconstruct(matcher, image_dir: str | Path, out_dir: str | Path, pairs: list[Pair], names: list[str], *,
                weights: str = "", opts: SfmOptions = SfmOptions(), reference=None, progress: bool = True) -> dict:
    """The whole `reconstruct` pipeline (see the module doc). Returns the summary (also in summary.json)."""
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with MatchStore(out_dir / MAIN_FILE, matcher_settings(matcher, weights)) as store:
        mstats = match_pairs(matcher, image_dir, pairs, store, cache_mb=opts.cache_mb, batch=opts.batch,
                             progress=progress)
        clear_downstream(out_dir)  # what follows is made again; a run killed on the way leaves no older files
        t1 = time.perf_counter()
        merge = StreamedMerge(store, [p for p in pairs if store.has(*p)], opts, out_dir / PENDING_FILE)
        usable = [n for n in names if n not in mstats.skipped_images]
        refinement, maps = {"mode": "none"}, None
        if opts.refine.enabled:  # the refinement works on the whole scene's keypoints and matches in memory
            sk, mstats_merge = streamed_scene_keypoints(store, merge.pairs, opts.merge_radius, opts.merge_position,
                                                        opts.min_score, spill_path=merge.spill_path)
            t_merge = time.perf_counter() - t1
            maps = DenseMaps(opts.refine.features, image_dir, matcher, opts.cache_mb)
            sk, refinement = refine_scene(sk, maps, opts.refine)
            t = time.perf_counter()
            write_hloc(out_dir, sk)
            t2 = time.perf_counter()
            model, secs = build_model(image_dir, usable, sk, out_dir, opts, reference)
            secs.update(merge=mstats_merge.to_dict(), keypoints_s=t_merge, files_s=t2 - t)
        else:  # streamed: features.h5, matches.h5 and the database written as the merge gives them
            model, secs = build_model(image_dir, usable, merge, out_dir, opts, reference, files=True)
            sk = None
    blocked = secs.pop("blocks", None)  # the model in memory is then light (poses, a sample of the points)
    if model is not None and opts.refine.mode == "ka+ba":
        from topicfm_jax.sfm.model_refine import model_keypoints, refine_model

        if blocked is not None:  # the model step adjusts the whole model's tracks
            model, blocked = colmap.read_model(out_dir / "model"), None
        model, refinement["model"] = refine_model(model, sk, maps, opts.refine, fixed_poses=reference is not None)
        write_hloc(out_dir, model_keypoints(model, sk))
        with written_whole(out_dir / "model", folder=True) as tmp:
            model.write(tmp)
    stats = colmap.model_stats(model, len(names))
    if blocked is not None:
        stats = colmap.ModelStats(blocked["registered"], len(names), blocked["points3D"], blocked["observations"],
                                  blocked["mean_track_length"], blocked["mean_reprojection_error"])
    m = secs.pop("merge")
    summary = {
        **stats.to_dict(),
        "seconds": {"matching": t1 - t0, "keypoints": secs.pop("keypoints_s"), "files": secs.pop("files_s"),
                    "refinement": refinement.get("seconds", 0.0) + refinement.get("model", {}).get("seconds", 0.0),
                    **{k: v for k, v in secs.items() if k.endswith("_s")},
                    "total": time.perf_counter() - t0},
        "pairs": len(pairs), "verified_pairs": secs["verified_pairs"],
        "matching": mstats.to_dict(),
        "keypoints": {"raw_observations": m["raw_observations"], "merged": m["merged"],
                      "merge_radius": opts.merge_radius, "merge_position": opts.merge_position,
                      "largest_share": m["largest_share"], "peak_pending_pairs": m["peak_pending_pairs"],
                      "peak_pending_mb": m["peak_pending_mb"], "spilled_mb": m["spilled_mb"]},
        "refinement": refinement,
        "reference_model": reference is not None,
        "triangulation_blocks": blocked,
        "options": dataclasses.asdict(opts),
        "model": str(out_dir / "model") if model is not None else None,
    }
    if model is not None:
        from topicfm_jax.sfm.topview import draw_top_view

        draw_top_view(model, out_dir / "model.png", title=f"{stats.registered}/{len(names)} images, "
                      f"{stats.points3D} points, reprojection error {stats.mean_reprojection_error:.2f} px")
    if model is None:
        summary["no_model"] = no_model_reason(out_dir / "database.db", usable, mstats.skipped_images)
    write_summary(out_dir / "summary.json", summary)
    return summary


__all__ = ["IMAGE_SUFFIXES", "DEFAULT_MERGE_RADIUS", "PENDING_FILE", "SfmOptions", "list_images", "check_images_exist",
           "matcher_settings", "load_raw", "write_hloc", "StreamedMerge", "build_model", "reconstruct"]
