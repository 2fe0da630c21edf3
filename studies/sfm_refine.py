"""Study. Question: Does the track refinement stay within a quarter of the matching time of its scene? Answer: Yes: 0.19
on Herz-Jesu-P8, 0.16 on fountain-P11 (ka+ba, undisturbed 2-core CPU). Date: 2026-12 (issue 40). Feeds:
docs/sfm-design.md, "Time and memory".

The track refinement's own time against the matching time of the same scene (issue 40's budget: the
refinement takes at most 25% of the matching).

    python -m studies.sfm_refine                                        # Herz-Jesu-P8, shipped weights
    python -m studies.sfm_refine --images DIR --resize 640 --json out.json
    python -m studies.sfm_refine --random-weights --preset small --images DIR --resize 160   # smoke test

In one process, on the images' exhaustive pairs, with the `sfm` protocol (or --resize): first the programs are compiled
on one pair and on a dense map of one image (not timed); then the whole scene is matched into a fresh store
(`sfm.matching.pair_matching.match_pairs`, timed), the keypoints merged (`sfm.keypoints.merge`, timed apart) and refined
(`sfm.refinement.keypoint_adjustment.refine_scene` with fresh dense maps: the tracks, one backbone pass per image for
its map, the alignment; timed, with the maps' share apart); with `--refine ka+ba` (its default) the refined keypoints
are then mapped (COLMAP, timed apart, not refinement) and the model's tracks adjusted again and bundle-adjusted
(`sfm.refinement.model_adjustment`, timed as refinement). Printed: both times, their ratio, and how far the keypoints
moved (median, 95th percentile) with the observations that left their tracks. Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import sfm_matcher

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_IMAGES = ROOT.parent / "shared" / "data" / "multiview" / "herz_jesu_p8" / "images"


def run(args) -> dict:
    from topicfm_jax.sfm.io.images import list_images, read_gray
    from topicfm_jax.sfm.keypoints.merge import scene_keypoints
    from topicfm_jax.sfm.mapping.build import build_model
    from topicfm_jax.sfm.matching.pair_matching import match_pairs
    from topicfm_jax.sfm.matching.store import MatchStore
    from topicfm_jax.sfm.pairs.lists import exhaustive_pairs
    from topicfm_jax.sfm.pipeline import SfmOptions, load_raw
    from topicfm_jax.sfm.protocols import PROTOCOLS
    from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
    from topicfm_jax.sfm.refinement.keypoint_adjustment import align_in_image, features_at, refine_scene
    from topicfm_jax.sfm.refinement.options import RefineOptions
    from topicfm_jax.utils.host_memory import keep_freed_memory

    keep_freed_memory()
    image_dir = Path(args.images)
    names = list_images(image_dir)[: args.limit]
    pairs = exhaustive_pairs(names)
    m = sfm_matcher(args)
    opts = RefineOptions(mode=args.refine)
    t = time.perf_counter()  # compile: the backbone, the pair stage, the alignment's first bucket
    a, b = m.extract(read_gray(image_dir, names[0])), m.extract(read_gray(image_dir, names[1]))
    m.match_features(a, b)
    warm = DenseMaps(opts.features, image_dir, m)
    pts = [[8.0, 8.0]]
    align_in_image(warm, names[0], pts, features_at(warm, names[0], pts), opts)
    compile_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        with MatchStore(Path(tmp) / "raw.h5", {"benchmark": 1}) as store:
            stats = match_pairs(m, image_dir, pairs, store, progress=False)
            raw = load_raw(store, pairs)
        matching_s = time.perf_counter() - t
    t = time.perf_counter()
    radius = PROTOCOLS["sfm"].merge_radius
    sk = scene_keypoints(raw, radius)
    merge_s = time.perf_counter() - t
    maps = DenseMaps(opts.features, image_dir, m)
    refined, summary = refine_scene(sk, maps, opts)
    refinement_s, mapping_s, model = summary["seconds"], None, None
    if opts.mode == "ka+ba":
        from topicfm_jax.sfm.refinement.model_adjustment import refine_model

        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            built = build_model(image_dir, names, refined, Path(tmp), SfmOptions(merge_radius=radius).mapping).model
            mapping_s = time.perf_counter() - t
        if built is not None:
            _, model = refine_model(built, refined, maps, opts)
            refinement_s += model["seconds"]
    return {"images": len(names), "pairs": len(pairs), "matches": stats.matches, "compile_s": compile_s,
            "matching_s": matching_s, "merge_s": merge_s, "refinement_s": refinement_s, "mode": opts.mode,
            "refinement_ka_s": summary["seconds"], "refinement_model_s": model["seconds"] if model else None,
            "mapping_s": mapping_s, "model_refinement": model,
            "refinement_maps_s": summary["map_seconds"], "ratio": refinement_s / matching_s,
            "refinement": summary, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "resize": args.resize, "options": {"bound_px": opts.bound_px, "max_sigma_px": opts.max_sigma_px}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--images", default=str(DEFAULT_IMAGES), help="scene folder (default: Herz-Jesu-P8)")
    ap.add_argument("--limit", type=int, help="only the first N images")
    ap.add_argument("--resize", type=int, help="longer side for matching (default: the sfm protocol's)")
    ap.add_argument("--preset", help="preset of the shipped weights or of --random-weights")
    ap.add_argument("--random-weights", action="store_true", help="random weights (smoke test only)")
    ap.add_argument("--refine", default="ka+ba", choices=["ka", "ka+ba"],
                    help="the keypoint adjustment timed: ka, or ka+ba (default, and the model step after mapping)")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args(argv)
    d = run(args)
    r = d["refinement"]
    print(f"{d['images']} images, {d['pairs']} pairs, {d['matches']} matches (compile {d['compile_s']:.1f} s, "
          "not counted)")
    model = (f", the model step {d['refinement_model_s']:.1f} s; mapping {d['mapping_s']:.1f} s not counted"
             if d["refinement_model_s"] is not None else "")
    print(f"matching {d['matching_s']:.1f} s; merge {d['merge_s']:.1f} s; refinement ({d['mode']}) "
          f"{d['refinement_s']:.1f} s (keypoint adjustment {d['refinement_ka_s']:.1f} s with dense maps "
          f"{d['refinement_maps_s']:.1f} s for {r['maps_made']} images{model})")
    print(f"refinement / matching = {d['ratio']:.3f}; {r['tracks']} tracks, {r['adjusted']} observations adjusted, "
          f"moved median {r['median_move_px']:.2f} px, 95th percentile {r['p95_move_px']:.2f} px; "
          f"{r['left_tracks']} left their tracks; peak RSS {d['peak_rss_mb']:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps(d, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
