"""Study. Question: Which part of the refinement, the model's or the query's, moves the leave-one-out localization
error? Answer: Neither setting is at or below the unrefined median on every scene; the query's adjustment lowers the
mean errors. Date: 2026-12 (issues 40 and 46). Feeds: docs/sfm-design.md, "Localization: the model's refinement and the
query's".

Leave-one-out localization with the model's refinement and the query's separated (docs/sfm.md,
"Localization: the model's refinement and the query's").

    python -m studies.loo_refine                                   # Herz-Jesu-P8, shipped weights
    python -m studies.loo_refine --scene fountain_p11 --json fountain.json
    python -m studies.loo_refine --images DIR --gt DIR --models none,ka+ba --queries off,ka

Every pair of the scene is matched once (`sfm.matching.pair_matching`, resumable in --work); then for each model
setting (`none`, `ka`, `ka+ba`, with `:stay` for `--refine-uncertain stay`) each fold's model is built
once (`evaluation.multiview.loo_folds`: the other images triangulated from their ground-truth poses, refined
as in SfM) and its query localized with every query setting (`off`: no refinement; `ka`, `ka:stay`: the
query's keypoints adjusted to the model's tracks, uncertain ones dropped or kept where matched). Printed:
median / mean position error (mm) and median / mean rotation error per cell; --json: every query's record.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT.parent / "shared" / "data" / "multiview"


def setting(text: str, modes: tuple[str, ...]) -> tuple[str, str]:
    """'ka+ba:stay' -> ('ka+ba', 'stay'); 'ka' -> ('ka', 'leave'); the mode checked against `modes`."""
    mode, _, uncertain = text.partition(":")
    if mode not in modes or uncertain not in ("", "stay", "leave"):
        raise SystemExit(f"unknown setting {text!r}: MODE[:stay] with MODE one of {', '.join(modes)}")
    return mode, uncertain or "leave"


def run(args) -> dict:
    from topicfm_jax import Matcher
    from topicfm_jax.evaluation.multiview import gt_cameras, localize_query, loo_folds, topicfm_raw_matches
    from topicfm_jax.sfm.io.images import list_images
    from topicfm_jax.sfm.localization.absolute_pose import QueryRefiner
    from topicfm_jax.sfm.mapping.colmap import read_model
    from topicfm_jax.sfm.pipeline import SfmOptions
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol
    from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
    from topicfm_jax.sfm.refinement.options import MODES, RefineOptions

    models = [setting(m, MODES) for m in args.models.split(",")]
    queries = [setting(q, ("off", "ka")) for q in args.queries.split(",")]
    proto = PROTOCOLS["sfm"]
    if args.weights:  # a model folder; its matches stored under the folder's name (as eval.py stores them)
        from topicfm_jax.evaluation.methods import load_topicfm

        matcher, label = load_topicfm(weights=args.weights), args.weights
        matcher = apply_protocol(matcher, proto, args.resize or proto.longer_side)
    else:
        matcher, label = apply_protocol(Matcher.default(args.preset), proto, args.resize), f"shipped:{args.preset}"
    opts = SfmOptions(merge_radius=proto.merge_radius)
    gt_model = read_model(args.gt)
    names = [n for n in list_images(args.images) if gt_model.find_image_with_name(n) is not None]
    cams, gt = gt_cameras(gt_model)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    raw, info = topicfm_raw_matches(matcher, Path(args.images), names, work, label, progress=False)
    cells = []
    for mode, uncertain in models:
        t0 = time.perf_counter()
        maps = DenseMaps("fine", args.images, matcher)  # one cache for the folds and the queries
        refine = RefineOptions(mode=mode, uncertain=uncertain)
        refiner = (maps, refine) if refine.enabled else None
        rows = {q: [] for q in queries}
        for q, model, matches in loo_folds(raw, Path(args.images), names, gt_model, work, opts, refiner,
                                           names[::args.every]):
            for qmode, quncertain in queries:
                qref = None if qmode == "off" else QueryRefiner(
                    maps, dataclasses.replace(refine, mode="ka", uncertain=quncertain), q)
                rec = localize_query(model, cams[q], gt[q], q, matches, opts, args.ransac_px, qref)
                rows[(qmode, quncertain)].append(rec)
        for (qmode, quncertain), recs in rows.items():
            mm = 1000 * np.array([r["error_m"] for r in recs])
            cells.append({"model": mode, "model_uncertain": uncertain, "query": qmode, "query_uncertain": quncertain,
                          "median_mm": float(np.median(mm)), "mean_mm": float(np.mean(mm)),
                          "median_deg": float(np.median([r["error_deg"] for r in recs])),
                          "mean_deg": float(np.mean([r["error_deg"] for r in recs])), "queries": recs})
        print(f"model {mode}{':stay' if uncertain == 'stay' else ''}: {time.perf_counter() - t0:.0f} s",
              file=sys.stderr, flush=True)
    return {"images": str(args.images), "gt": str(args.gt), "names": names, "matching": info, "cells": cells}


def label(mode: str, uncertain: str) -> str:
    return mode + (", uncertain stay" if uncertain == "stay" else "")


def table(d: dict) -> str:
    queries = list(dict.fromkeys((c["query"], c["query_uncertain"]) for c in d["cells"]))
    lines = ["| model | " + " | ".join(f"query {label(*q)}" for q in queries) + " |",
             "|" + "---|" * (len(queries) + 1)]
    for model in dict.fromkeys((c["model"], c["model_uncertain"]) for c in d["cells"]):
        by = {(c["query"], c["query_uncertain"]): c for c in d["cells"]
              if (c["model"], c["model_uncertain"]) == model}
        cell = [f"{by[q]['median_mm']:.2f} / {by[q]['mean_mm']:.2f} mm, {by[q]['median_deg']:.4f} / "
                f"{by[q]['mean_deg']:.4f} deg" for q in queries]
        lines.append(f"| {label(*model)} | " + " | ".join(cell) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="herz_jesu_p8",
                   help="a folder of ../shared/data/multiview (default herz_jesu_p8)")
    p.add_argument("--images", help="the scene's images (default: SCENE/images)")
    p.add_argument("--gt", help="its ground-truth COLMAP model (default: SCENE/gt)")
    p.add_argument("--models", default="none,ka,ka+ba,ka+ba:stay", help="model settings, MODE[:stay]")
    p.add_argument("--queries", default="off,ka,ka:stay", help="query settings: off, ka, ka:stay")
    p.add_argument("--preset", default="lite", help="shipped weights (default lite)")
    p.add_argument("--weights", help="a model folder instead (its matches in --work are eval.py's)")
    p.add_argument("--resize", type=int, help="longer side for matching (default: the sfm protocol's)")
    p.add_argument("--ransac-px", type=float, default=12.0, help="absolute-pose RANSAC threshold (default 12)")
    p.add_argument("--work", default="runs/loo_refine", help="matches (resumable) and the folds' files")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="localize every N-th image only (a large scene's sample; default 1: every image)")
    p.add_argument("--json", help="write every cell and query here")
    args = p.parse_args(argv)
    args.images = Path(args.images or SCENES / args.scene / "images")
    args.gt = Path(args.gt or SCENES / args.scene / "gt")
    for what, path in (("--images", args.images), ("--gt", args.gt)):
        if not path.is_dir():
            print(f"{what}: no folder {path}", file=sys.stderr)
            return 2
    d = run(args)
    print(table(d))
    if args.json:
        from topicfm_jax.utils.strict_json import write_json

        write_json(args.json, d)  # a failed query's errors: null
    return 0


if __name__ == "__main__":
    sys.exit(main())
