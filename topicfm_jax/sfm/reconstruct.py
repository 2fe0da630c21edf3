"""`topicfm-jax reconstruct IMAGES OUT`: match pairs, merge keypoints, COLMAP mapping (or triangulation).

Stages, each timed in `summary.json`:
1. matching (`matching.match_pairs` into `OUT/raw_matches.h5`; a rerun skips the pairs done);
2. keypoints (`keypoints.scene_keypoints`, merge radius `merge_radius`), then the track refinement
   (`refine.refine_scene`: keypoint adjustment along the tracks, `opts.refine`) -> `OUT/features.h5`,
   `OUT/matches.h5` (hloc's layout, `hloc_files`);
3. database (`OUT/database.db`: images, our keypoints and matches, COLMAP's two-view verification);
4. mapping: pycolmap's incremental mapper, or with a reference model (known poses and intrinsics)
   triangulation only, as hloc's triangulation step; with `--refine ka+ba` then the model's tracks
   adjusted again and bundle-adjusted (`model_refine`) -> `OUT/model/` (binary COLMAP model);
5. `OUT/summary.json` (registered / total images, points, mean track length, mean reprojection error,
   seconds per stage, the matching, merge and refinement statistics) and `OUT/model.png` (a top view).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from topicfm_jax.sfm import colmap, hloc_files
from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.keypoints import SceneKeypoints, scene_keypoints
from topicfm_jax.sfm.matching import DEFAULT_CACHE_MB, match_pairs
from topicfm_jax.sfm.pairs import Pair
from topicfm_jax.sfm.refine import DenseMaps, RefineOptions, refine_scene
from topicfm_jax.sfm.store import MAIN_FILE, MatchStore
from topicfm_jax.sfm.summary import clear_downstream, no_model_reason, write_summary
from topicfm_jax.utils.whole_files import written_whole

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
DEFAULT_MERGE_RADIUS = 2.0  # px, as the paper (after Patch2Pix)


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


def build_model(image_dir: Path, names: list[str], sk: SceneKeypoints, work_dir: Path, opts: SfmOptions,
                reference=None) -> tuple[object, dict]:
    """Database of `sk` -> verification -> mapping (or triangulation with `reference`). -> (model, seconds)."""
    t0 = time.perf_counter()
    with written_whole(work_dir / "database.db") as db:  # complete and verified, or absent
        colmap.new_database(db)
        if reference is None:
            ids = colmap.import_images(db, image_dir, names, opts.camera_mode)
        else:
            ids = colmap.database_from_model(db, reference)
        pairs = [p for p, m in sk.matches.items() if len(m) and p[0] in ids and p[1] in ids]
        colmap.write_features_and_matches(db, ids, sk.keypoints, sk.matches)
        t1 = time.perf_counter()
        verified = colmap.verify_matches(db, pairs, work_dir, opts.verify_px) if pairs else 0
    db = work_dir / "database.db"
    t2 = time.perf_counter()
    out = work_dir / "model"
    if reference is None:
        model = colmap.incremental_mapping(db, image_dir, work_dir / "mapper")
    else:
        model = colmap.triangulate(colmap.empty_copy(reference), db, image_dir, work_dir / "triangulation")
    t3 = time.perf_counter()
    if model is not None:
        with written_whole(out, folder=True) as tmp:
            model.write(tmp)
    return model, {"database_s": t1 - t0, "verification_s": t2 - t1, "mapping_s": t3 - t2,
                   "verified_pairs": verified}


def reconstruct(matcher, image_dir: str | Path, out_dir: str | Path, pairs: list[Pair], names: list[str], *,
                weights: str = "", opts: SfmOptions = SfmOptions(), reference=None, progress: bool = True) -> dict:
    """The whole `reconstruct` pipeline (see the module doc). Returns the summary (also in summary.json)."""
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with MatchStore(out_dir / MAIN_FILE, matcher_settings(matcher, weights)) as store:
        mstats = match_pairs(matcher, image_dir, pairs, store, cache_mb=opts.cache_mb, batch=opts.batch,
                             progress=progress)
        raw = load_raw(store, pairs)
    clear_downstream(out_dir)  # what follows is made again; a run killed on the way leaves no older files
    t1 = time.perf_counter()
    sk = scene_keypoints(raw, opts.merge_radius, opts.merge_position, opts.min_score)
    refinement, maps = {"mode": "none"}, None
    if opts.refine.enabled:
        maps = DenseMaps(opts.refine.features, image_dir, matcher, opts.cache_mb)
        sk, refinement = refine_scene(sk, maps, opts.refine)
    write_hloc(out_dir, sk)
    t2 = time.perf_counter()
    usable = [n for n in names if n not in mstats.skipped_images]
    model, secs = build_model(image_dir, usable, sk, out_dir, opts, reference)
    if model is not None and opts.refine.mode == "ka+ba":
        from topicfm_jax.sfm.model_refine import model_keypoints, refine_model

        model, refinement["model"] = refine_model(model, sk, maps, opts.refine, fixed_poses=reference is not None)
        write_hloc(out_dir, model_keypoints(model, sk))
        with written_whole(out_dir / "model", folder=True) as tmp:
            model.write(tmp)
    stats = colmap.model_stats(model, len(names))
    summary = {
        **stats.to_dict(),
        "seconds": {"matching": t1 - t0, "keypoints": t2 - t1 - refinement.get("seconds", 0.0),
                    "refinement": refinement.get("seconds", 0.0) + refinement.get("model", {}).get("seconds", 0.0),
                    **{k: v for k, v in secs.items() if k.endswith("_s")},
                    "total": time.perf_counter() - t0},
        "pairs": len(pairs), "verified_pairs": secs["verified_pairs"],
        "matching": mstats.to_dict(),
        "keypoints": {"raw_observations": sk.raw_keypoints, "merged": sk.num_keypoints,
                      "merge_radius": opts.merge_radius, "merge_position": opts.merge_position},
        "refinement": refinement,
        "reference_model": reference is not None,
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


__all__ = ["IMAGE_SUFFIXES", "DEFAULT_MERGE_RADIUS", "SfmOptions", "list_images", "check_images_exist",
           "matcher_settings", "load_raw", "write_hloc", "build_model", "reconstruct"]
