"""The mapping step: keypoints and matches into a COLMAP database, two-view verification, then incremental
mapping from scratch, or triangulation with the poses and intrinsics of a reference model (in blocks when it
is large: `blocks`). One entry, `build_model`, over a keypoint source (scene keypoints in memory, or the
streamed merge of `keypoints.stream`), returning a `MappingResult`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

from topicfm_jax.sfm.io import hloc_files
from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.stream import MergeStats, StreamedMerge, TimedSink, replay
from topicfm_jax.sfm.mapping import colmap
from topicfm_jax.sfm.mapping.blocks import DEFAULT_BLOCK_IMAGES, triangulate_in_blocks
from topicfm_jax.utils.whole_files import written_whole


@dataclasses.dataclass(frozen=True)
class MappingOptions:
    """camera_mode: COLMAP's cameras for a model from scratch (`colmap.CAMERA_MODES`); verify_px: the two-view
    RANSAC threshold; with a reference model: triangulation_ba (COLMAP's adjustment of the points) and
    triangulation_block (more images than this are triangulated in blocks of this many; 0: never)."""

    camera_mode: str = "auto"
    verify_px: float = 4.0  # COLMAP's two-view RANSAC threshold (its default)
    triangulation_ba: bool = True
    triangulation_block: int = DEFAULT_BLOCK_IMAGES


@dataclasses.dataclass
class MappingResult:
    """What `build_model` made: the model (None when nothing registered; with `blocks`, a light model of the
    poses, the full one being on disk), the mapper's other models (places no verified pair joins to the
    largest: `others`, largest first, in work_dir/model_1, model_2, ...), the verified pairs, the seconds of
    each part, the block triangulation's numbers (or None) and, for a streamed source, the merge's statistics
    and seconds and the seconds spent writing features.h5 / matches.h5 beside the database."""

    model: object | None
    verified_pairs: int = 0
    database_s: float = 0.0
    verification_s: float = 0.0
    mapping_s: float = 0.0
    blocks: dict | None = None
    merge: MergeStats | None = None
    keypoints_s: float = 0.0
    files_s: float = 0.0
    others: list = dataclasses.field(default_factory=list)

    @property
    def models(self) -> list:
        """Every model, the largest first (empty when nothing registered)."""
        return ([self.model] if self.model is not None else []) + list(self.others)

    def stats(self, total_images: int) -> colmap.ModelStats:
        """The model's numbers (those of the block triangulation's when the model in memory is light)."""
        if self.blocks is None:
            return colmap.model_stats(self.model, total_images)
        b = self.blocks
        return colmap.ModelStats(b["registered"], total_images, b["points3D"], b["observations"],
                                 b["mean_track_length"], b["mean_reprojection_error"])

    def seconds(self) -> dict[str, float]:
        return {"database_s": self.database_s, "verification_s": self.verification_s, "mapping_s": self.mapping_s}


def build_model(image_dir: Path, names: list[str], source: SceneKeypoints | StreamedMerge, work_dir: Path,
                opts: MappingOptions = MappingOptions(), reference=None, files: bool = False) -> MappingResult:
    """Database of `source` -> verification -> mapping (or triangulation with `reference`) -> work_dir/model.

    source: scene keypoints in memory, or a `StreamedMerge`, whose images and pairs go to the database (and
    with `files` to work_dir's features.h5 and matches.h5) as the merge gives them."""
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    out = MappingResult(None)
    t0 = time.perf_counter()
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
            if isinstance(source, SceneKeypoints):
                replay(source, sinks)
                order = list(source.matches)
            else:
                out.merge = source(sinks)
                out.keypoints_s = out.merge.read_seconds + out.merge.merge_seconds
                order = source.pairs
        if files:
            out.files_s = sinks[1].seconds
        matched = set(writer.matched)
        pairs = [p for p in order if p in matched]  # the pair list's order, whatever order they came in
        t1 = time.perf_counter()
        out.verified_pairs = colmap.verify_matches(db, pairs, work_dir, opts.verify_px) if pairs else 0
    out.database_s, out.verification_s = t_ids + sinks[0].seconds, time.perf_counter() - t1
    db = work_dir / "database.db"
    t2 = time.perf_counter()
    model_dir = work_dir / "model"
    if reference is None:
        models = colmap.incremental_mapping(db, image_dir, work_dir / "mapper")
        out.model, out.others = (models[0], models[1:]) if models else (None, [])
    elif 0 < opts.triangulation_block < reference.num_reg_images():
        with written_whole(model_dir, folder=True) as tmp:  # written block by block; the model is light
            out.model, out.blocks = triangulate_in_blocks(reference, db, image_dir, work_dir / "triangulation", tmp,
                                                          pairs, opts.triangulation_block, opts.triangulation_ba)
    else:
        out.model = colmap.triangulate(colmap.empty_copy(reference), db, image_dir, work_dir / "triangulation",
                                       opts.triangulation_ba)
    out.mapping_s = time.perf_counter() - t2
    if out.model is not None and out.blocks is None:
        write_model(out.model, model_dir)
    for k, other in enumerate(out.others, 1):
        write_model(other, model_path(work_dir, k))
    return out


def model_path(work_dir: Path, k: int) -> Path:
    """work_dir/model for the largest model (k = 0), work_dir/model_k for the k-th other one."""
    return Path(work_dir) / ("model" if k == 0 else f"model_{k}")


def write_model(model, model_dir: Path) -> Path:
    """The binary model into `model_dir`, written whole (a temporary folder renamed)."""
    with written_whole(Path(model_dir), folder=True) as tmp:
        model.write(tmp)
    return Path(model_dir)


__all__ = ["MappingOptions", "MappingResult", "build_model", "model_path", "write_model"]
