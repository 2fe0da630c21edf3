"""`topicfm-jax reconstruct IMAGES OUT`: the SfM pipeline, one step after another.

1. matching (`matching.pair_matching.match_pairs` into `OUT/raw_matches.h5`; a rerun skips the pairs done);
2. keypoints: the merge of `keypoints.merge.scene_keypoints` (merge radius `merge_radius`), read from the
   store image by image (`keypoints.stream`);
3. refinement before mapping (the modes that start with "ka", `opts.refine`): the scene's keypoints and
   matches held in memory for the track refinement (`refinement.keypoint_adjustment.refine_scene`);
4. mapping (`mapping.build.build_model`): `OUT/database.db` (images, our keypoints and matches, COLMAP's
   two-view verification), then pycolmap's incremental mapper, or with a reference model (known poses and
   intrinsics) triangulation only, as hloc's triangulation step -> `OUT/model/` (binary COLMAP model); then
   the step after mapping (`refinement.model_adjustment`): with `--refine rba` (the default) the robust
   bundle adjustment of the model alone, with `ka+ba` / `ba` / `wba` the model's tracks adjusted first.
   `OUT/features.h5` and `OUT/matches.h5` (hloc's layout) hold the keypoints the model uses. Unless a mode
   moves keypoints (`none`, `rba`), steps 2 and 4 are one stream: each image's keypoints and each pair's
   matches go to the files and the database as the merge gives them, and nothing of the scene is held;
5. `OUT/summary.json` (`summary.build_summary`) and `OUT/model.png` (a top view).

`map_scene` is steps 3-4 on scene keypoints in memory: what the evaluation's multi-view kind runs too.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from topicfm_jax.sfm.io import hloc_files
from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.stream import StreamedMerge
from topicfm_jax.sfm.mapping import colmap
from topicfm_jax.sfm.mapping.blocks import DEFAULT_BLOCK_IMAGES
from topicfm_jax.sfm.mapping.build import MappingOptions, MappingResult, build_model, model_path, write_model
from topicfm_jax.sfm.matching.pair_matching import DEFAULT_CACHE_MB, match_pairs
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
from topicfm_jax.sfm.pairs.lists import Pair
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.keypoint_adjustment import refine_scene
from topicfm_jax.sfm.refinement.options import RefineOptions
from topicfm_jax.sfm.summary import build_summary, clear_downstream, write_summary

log = logging.getLogger(__name__)

DEFAULT_MERGE_RADIUS = 2.0  # px, as the paper (after Patch2Pix)
PENDING_FILE = ".merge_pending.h5"  # the merge's waiting assignments beyond memory (deleted when it ends)


@dataclasses.dataclass(frozen=True)
class SfmOptions:
    """Settings of the keypoint, refinement and mapping steps (the matching settings are the Matcher's)."""

    merge_radius: float = DEFAULT_MERGE_RADIUS
    merge_position: str = "mean"
    min_score: float = 0.0  # matches below this confidence are left out
    camera_mode: str = "auto"
    verify_px: float = 4.0  # COLMAP's two-view RANSAC threshold (its default)
    cache_mb: float = DEFAULT_CACHE_MB
    batch: int | None = None  # pairs per pair-stage call (None: 1 on the CPU, 8 on a GPU)
    refine: RefineOptions = RefineOptions()  # the track refinement (`refinement`); mode "none" skips it
    triangulation_ba: bool = True  # with a reference model: COLMAP's adjustment of the points (`colmap.triangulate`)
    # with a reference model of more images than this: triangulated in blocks of this many (`mapping.blocks`;
    # 0: never)
    triangulation_block: int = DEFAULT_BLOCK_IMAGES

    @property
    def mapping(self) -> MappingOptions:
        """The mapping step's share of the settings."""
        return MappingOptions(self.camera_mode, self.verify_px, self.triangulation_ba, self.triangulation_block)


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
class SceneModel:
    """What `map_scene` made: the mapping step's result (its model refined after mapping with ka+ba), the
    refinement's record ({"mode": "none"} without one; the model step's under "model"), and the scene
    keypoints the model uses (as refined; after ka+ba, those of the model)."""

    mapping: MappingResult
    refinement: dict
    keypoints: SceneKeypoints

    @property
    def model(self):
        return self.mapping.model


def map_scene(image_dir: Path, names: list[str], sk: SceneKeypoints, work_dir: Path, opts: SfmOptions,
              maps: DenseMaps | None = None, reference=None, files: bool = False, builder=build_model) -> SceneModel:
    """Steps 3-4 on scene keypoints in memory: the track refinement of `opts.refine` (dense maps `maps`,
    needed unless its mode is "none"), the mapping (`build_model` into work_dir) and, with ka+ba, the model's
    tracks adjusted (again) and bundle-adjusted (poses fixed with a `reference`). With `files`, work_dir's
    features.h5 and matches.h5 are written before the database (what a rerun after a kill finds in that order)
    and again after a step after mapping (the keypoints the model holds). `builder`: the mapping step
    (`build_model`'s arguments and result; a study can hand in one that reuses a mapping of the same input)."""
    refinement = {"mode": opts.refine.mode}
    if opts.refine.before_mapping:
        sk, refinement = refine_scene(sk, maps, opts.refine)
    t = time.perf_counter()
    if files:
        write_hloc(Path(work_dir), sk)
    files_s = time.perf_counter() - t
    mapping = builder(image_dir, names, sk, work_dir, opts.mapping, reference)
    mapping.files_s = files_s
    sk = refine_models(mapping, sk, maps, opts.refine, Path(work_dir), reference, refinement)
    if files and opts.refine.adjusts_model_keypoints and mapping.model is not None:
        t = time.perf_counter()
        write_hloc(Path(work_dir), sk)
        mapping.files_s += time.perf_counter() - t
    return SceneModel(mapping, refinement, sk)


def refine_models(mapping: MappingResult, sk: SceneKeypoints | None, maps: DenseMaps | None, refine: RefineOptions,
                  work_dir: Path, reference, record: dict) -> SceneKeypoints | None:
    """The step after mapping (`refine.after_mapping`) on every model of `mapping`, the largest first, each
    written again to work_dir; its summary under record["model"] (the others' under "other_models"). -> the
    scene keypoints as the models hold them (`sk` when the step moves no keypoint)."""
    if mapping.model is None or not refine.after_mapping:
        return sk
    from topicfm_jax.sfm.refinement.model_adjustment import model_keypoints, refine_model

    if mapping.blocks is not None:  # the step adjusts the whole model
        mapping.model, mapping.blocks = colmap.read_model(work_dir / "model"), None
    for k, model in enumerate(mapping.models):  # the largest, then the mapper's other models
        model, summary = refine_model(model, sk, maps, refine, fixed_poses=reference is not None)
        if k == 0:
            mapping.model, record["model"] = model, summary
        else:
            mapping.others[k - 1] = model
            record.setdefault("other_models", []).append(summary)
        if refine.adjusts_model_keypoints:
            sk = model_keypoints(model, sk)
        write_model(model, model_path(work_dir, k))
    return sk


def reconstruct(matcher, image_dir: str | Path, out_dir: str | Path, pairs: list[Pair], names: list[str], *,
                weights: str = "", opts: SfmOptions = SfmOptions(), reference=None, progress: bool = True,
                cache=None) -> dict:
    """The whole `reconstruct` pipeline (see the module doc). Returns the summary (also in summary.json).
    cache: a `matching.FeatureCache` holding features extracted before (the retrieval's), for the matching."""
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with MatchStore(out_dir / MAIN_FILE, matcher_settings(matcher, weights)) as store:
        matching = match_pairs(matcher, image_dir, pairs, store, cache_mb=opts.cache_mb, batch=opts.batch,
                               progress=progress, cache=cache)
        clear_downstream(out_dir)  # what follows is made again; a run killed on the way leaves no older files
        t1 = time.perf_counter()
        merge = StreamedMerge(store, [p for p in pairs if store.has(*p)], opts.merge_radius, opts.merge_position,
                              opts.min_score, out_dir / PENDING_FILE)
        usable = [n for n in names if n not in matching.skipped_images]
        if opts.refine.needs_scene:  # the keypoint adjustment works on the scene's keypoints and matches in memory
            log.info("merging the keypoints of %d pairs for the track refinement", len(merge.pairs))
            sk, merge_stats = merge.in_memory()
            t_merge = time.perf_counter() - t1
            maps = DenseMaps(opts.refine.features, image_dir, matcher, opts.cache_mb)
            scene = map_scene(image_dir, usable, sk, out_dir, opts, maps, reference, files=True)
            mapping, refinement = scene.mapping, scene.refinement
            mapping.merge, mapping.keypoints_s = merge_stats, t_merge
        else:  # streamed: features.h5, matches.h5 and the database written as the merge gives them
            mapping = build_model(image_dir, usable, merge, out_dir, opts.mapping, reference, files=True)
            refinement = {"mode": opts.refine.mode}
            refine_models(mapping, None, None, opts.refine, out_dir, reference, refinement)  # rba: the model alone
    summary = build_summary(names, usable, pairs, matching, mapping, refinement, opts, out_dir,
                            reference is not None, matching_s=t1 - t0, total_s=time.perf_counter() - t0)
    if mapping.model is not None:
        from topicfm_jax.sfm.io.topview import draw_top_view

        draw_top_view(mapping.model, out_dir / "model.png", title=f"{summary['registered']}/{len(names)} images, "
                      f"{summary['points3D']} points, reprojection error {summary['mean_reprojection_error']:.2f} px")
    write_summary(out_dir / "summary.json", summary)
    return summary


__all__ = ["DEFAULT_MERGE_RADIUS", "PENDING_FILE", "SfmOptions", "load_raw", "write_hloc", "SceneModel", "map_scene",
           "refine_models", "reconstruct"]
