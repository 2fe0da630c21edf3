"""What `reconstruct` reports when it ends: summary.json (strict JSON: a number that is not finite, such as
the reprojection error of an empty model, is null), why no model came out when none did, and the one
line the command prints (what was written, and the numbers or the reason).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from topicfm_jax.sfm.mapping.build import model_path
from topicfm_jax.utils.strict_json import finite
from topicfm_jax.utils.whole_files import written_whole

OUTPUTS = ("raw_matches.h5", "features.h5", "matches.h5", "database.db", "summary.json", "model.png")
DOWNSTREAM = ("features.h5", "matches.h5", "database.db", "model", "model.png", "summary.json")  # from raw matches


def write_summary(path: str | Path, summary: dict) -> Path:
    """summary.json (non-finite numbers as null), written whole."""
    path = Path(path)
    with written_whole(path) as tmp:
        tmp.write_text(json.dumps(finite(summary), indent=1, allow_nan=False))
    return path


def clear_downstream(out_dir: Path) -> None:
    """Remove what an earlier run made from its raw matches (features.h5 ... summary.json, model/), so that a
    run killed on the way leaves only files of its own, each complete, never a mix with an older run's."""
    from topicfm_jax.utils.whole_files import remove

    for name in DOWNSTREAM:
        remove(out_dir / name)
    for extra in Path(out_dir).glob("model_*"):  # the mapper's other models
        if extra.is_dir() and extra.name[len("model_"):].isdigit():
            remove(extra)


def _some(names: list[str], k: int = 3) -> str:
    more = f" and {len(names) - k} more" if len(names) > k else ""
    return ", ".join(names[:k]) + more


def no_model_reason(db_path: Path, names: list[str], skipped: dict[str, str]) -> dict:
    """Why the mapper built no model, from the database: {"reason": one sentence, "verified_pairs",
    "matched_pairs", "images_without_verified_pair"}. names: the images given to COLMAP."""
    from topicfm_jax.sfm.errors import require_pycolmap
    from topicfm_jax.sfm.mapping import colmap

    pycolmap = require_pycolmap()
    verified, matched = [], 0
    if Path(db_path).is_file():
        verified = colmap.verified_image_pairs(db_path)
        with pycolmap.Database.open(db_path) as db:
            matched = int(db.num_matched_image_pairs())
    seen = {n for p in verified for n in p}
    alone = [n for n in names if n not in seen]
    if not names:
        reason = f"no image could be read ({_some(sorted(skipped))}; see skipped_images)"
    elif not matched:
        reason = "no pair of images has matches"
    elif not verified:
        reason = f"no pair passed COLMAP's two-view verification (0 of {matched} pairs with matches)"
    else:
        reason = (f"COLMAP's mapper found no initial pair among the {len(verified)} verified pairs (of {matched} "
                  "with matches): too few inliers or too little baseline between the images")
    if alone and names:
        reason += f"; {len(alone)} of {len(names)} images without a verified pair: {_some(alone)}"
    return {"reason": reason, "verified_pairs": len(verified), "matched_pairs": matched,
            "images_without_verified_pair": alone}


def build_summary(names: list[str], usable: list[str], pairs: list, matching, mapping, refinement: dict, opts,
                  out_dir: Path, reference: bool, matching_s: float, total_s: float) -> dict:
    """summary.json's content from the steps' results: the model's numbers (`mapping.stats`), seconds per step,
    the matching (`MatchingStats`), the merge (`MergeStats` of `mapping.merge`), the refinement's record, the
    options (`SfmOptions`) and, when no model came out, why (`no_model_reason`)."""
    m = mapping.merge.to_dict() if mapping.merge is not None else {}
    refine_s = refinement.get("seconds", 0.0) + refinement.get("model", {}).get("seconds", 0.0)
    summary = {
        **mapping.stats(len(names)).to_dict(),
        "seconds": {"matching": matching_s, "keypoints": mapping.keypoints_s, "files": mapping.files_s,
                    "refinement": refine_s, **mapping.seconds(), "total": total_s},
        "pairs": len(pairs), "verified_pairs": mapping.verified_pairs,
        "matching": matching.to_dict(),
        "keypoints": {"raw_observations": m.get("raw_observations", 0), "merged": m.get("merged", 0),
                      "merge_radius": opts.merge_radius, "merge_position": opts.merge_position,
                      "largest_share": m.get("largest_share", 0), "peak_pending_pairs": m.get("peak_pending_pairs", 0),
                      "peak_pending_mb": m.get("peak_pending_mb", 0.0), "spilled_mb": m.get("spilled_mb", 0.0)},
        "refinement": refinement,
        "reference_model": reference,
        "triangulation_blocks": mapping.blocks,
        "options": dataclasses.asdict(opts),
        "model": str(Path(out_dir) / "model") if mapping.model is not None else None,
        "models": [{"path": str(model_path(out_dir, k)), "registered": int(m.num_reg_images()),
                    "points3D": int(m.num_points3D()), "images": sorted(im.name for im in m.images.values()
                                                                         if im.has_pose)}
                   for k, m in enumerate(mapping.models)] if mapping.blocks is None else
        [{"path": str(model_path(out_dir, 0)), "registered": mapping.blocks["registered"],
          "points3D": mapping.blocks["points3D"]}],
    }
    if mapping.model is None:
        summary["no_model"] = no_model_reason(Path(out_dir) / "database.db", usable, matching.skipped_images)
    return summary


def result_line(summary: dict, out_dir: str | Path) -> str:
    """The line `reconstruct` prints at the end: the model's numbers, or why there is none; what was written."""
    out = Path(out_dir)
    written = [n for n in OUTPUTS if (out / n).exists()]
    skipped = summary["matching"]["skipped_images"]
    tail = f"; {len(skipped)} image(s) skipped, see summary.json" if skipped else ""
    secs = f"{summary['seconds']['total']:.0f} s"
    if summary.get("model") is None:
        why = summary.get("no_model", {}).get("reason", "the mapper registered no image")
        return (f"no model: {summary['registered']}/{summary['images']} images registered: {why} ({secs}) -> "
                f"{out}/{', '.join(written)}{tail}")
    err = summary["mean_reprojection_error"]
    err = "n/a" if err is None or not math.isfinite(err) else f"{err:.3f} px"
    others = summary.get("models", [])[1:]
    more = "".join(f"; {Path(m['path']).name}: {m['registered']} images, {m['points3D']} points" for m in others)
    more = (f"; {len(others)} more model(s) of images no verified pair joins to it" + more) if others else ""
    return (f"{summary['registered']}/{summary['images']} images registered, {summary['points3D']} points, mean track "
            f"length {summary['mean_track_length']:.2f}, reprojection error {err}{more} ({secs}) -> {out}/model, "
            f"{', '.join(written)}{tail}")


__all__ = ["OUTPUTS", "DOWNSTREAM", "write_summary", "build_summary", "clear_downstream", "no_model_reason",
           "result_line"]
