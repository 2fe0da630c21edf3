"""`topicfm-jax reconstruct | localize | match-pairs | merge-shards`: SfM and visual localization on TopicFM
matches (`topicfm_jax.sfm`).

    topicfm-jax reconstruct IMAGES OUT [--exhaustive | --sequential N | --pairs FILE] [--reference-model DIR]
                [--shard auto]   (one share per process of JAX's runtime; process 0 merges and maps)
    topicfm-jax localize MODEL IMAGES QUERIES POSES [--top-k K | --pairs FILE] [--shard auto]   (process 0 localizes)
    topicfm-jax match-pairs IMAGES OUT --shard I/N|auto ...   (one share of the pairs; then merge-shards OUT,
                which process 0 does itself when every share is a process of one JAX runtime)
    topicfm-jax merge-shards OUT

Exit codes: 0 ok, 2 a user error (one line saying what to fix; nothing computed is lost: matches are
on disk and a rerun continues), 1 when `reconstruct` registers no image, 130 when stopped by Ctrl-C or
SIGTERM (the first one stops the matching after the pairs in flight; a rerun continues).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from topicfm_jax.cli.common import UserError, fail
from topicfm_jax.cli.sfm_shards import add_shard_options, finish_shares, match_share, resolve_share


def add_model_options(p: argparse.ArgumentParser) -> None:
    """The matcher and matching options shared by reconstruct, localize and match-pairs."""
    from topicfm_jax.sfm.matching.pair_matching import DEFAULT_CACHE_MB
    from topicfm_jax.sfm.protocols import DEFAULT_PROTOCOL, PROTOCOLS

    p.add_argument("--weights", help="model directory (topicfm-jax convert / train.py); default: shipped weights")
    p.add_argument("--preset", help="preset of the shipped weights or of --random-weights")
    p.add_argument("--random-weights", action="store_true", help="random weights (plumbing only)")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, choices=list(PROTOCOLS),
                   help="named settings: sfm (default: longer side <= 1600, merge 1 px, RANSAC 12 px), aachen, "
                        "inloc (the paper's localization settings; see topicfm_jax/sfm/protocols.py)")
    p.add_argument("--resize", type=int, help="longer image side for matching (overrides the protocol's)")
    p.add_argument("--cache-mb", type=float, default=DEFAULT_CACHE_MB,
                   help=f"memory for cached image features, MiB (default {DEFAULT_CACHE_MB})")
    p.add_argument("--batch", type=int, help="pairs per pair-stage call (default: 1 on the CPU, 8 on a GPU)")
    p.add_argument("--precision", choices=("exact", "fast"),
                   help="the network's precision policy (default: the model's, exact): fast multiplies in bfloat16 "
                        "where measured safe, on GPUs and on CPUs with bf16 units (docs/matching.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_refine_options(p: argparse.ArgumentParser, modes: str, default: str) -> None:
    """The track refinement's flags (`sfm.refinement`); values are checked by RefineOptions (one line, exit 2)."""
    from topicfm_jax.sfm.refinement.options import (
        DEFAULT_BOUND_PX,
        DEFAULT_LOSS,
        DEFAULT_LOSS_SCALE_PX,
        DEFAULT_MAX_SIGMA_PX,
        DEFAULT_SIGMA_FLOOR_PX,
        DEFAULT_UNCERTAIN,
    )

    p.add_argument("--refine", default=default, metavar="MODE",
                   help=f"track refinement: {modes} (default {default}; see docs/sfm.md)")
    p.add_argument("--refine-features", default="fine", metavar="NAME",
                   help="dense map of the refinement: fine (the backbone's 1/2 map, default) or image (5x5 patches)")
    p.add_argument("--refine-bound", type=float, default=DEFAULT_BOUND_PX, metavar="PX",
                   help=f"largest move of a keypoint, px of the image as matched (default {DEFAULT_BOUND_PX:g})")
    p.add_argument("--refine-max-sigma", type=float, default=DEFAULT_MAX_SIGMA_PX, metavar="PX",
                   help="a keypoint whose adjusted position has a larger standard error is uncertain (px of the "
                        f"image as matched; default {DEFAULT_MAX_SIGMA_PX:g})")
    p.add_argument("--refine-uncertain", default=DEFAULT_UNCERTAIN, metavar="WHAT",
                   help="what an uncertain keypoint does: stay (where it was matched, in its track) or leave "
                        f"(its track; a query keypoint: the pose's input) (default {DEFAULT_UNCERTAIN}; the weighted "
                        "modes keep every keypoint, weighted)")
    p.add_argument("--refine-sigma-floor", type=float, default=DEFAULT_SIGMA_FLOOR_PX, metavar="PX",
                   help="the weighted bundle adjustment (ka+wba, wba): a keypoint whose adjusted position has this "
                        f"standard error weighs 1/2 of an exact one (default {DEFAULT_SIGMA_FLOOR_PX:g})")
    p.add_argument("--refine-loss", default=DEFAULT_LOSS, metavar="NAME",
                   help=f"robust loss of the bundle adjustment after mapping (rba, wba, ka+wba): l2, huber or cauchy "
                        f"(default {DEFAULT_LOSS})")
    p.add_argument("--refine-loss-scale", type=float, default=DEFAULT_LOSS_SCALE_PX, metavar="PX",
                   help=f"scale of that loss, px (default {DEFAULT_LOSS_SCALE_PX:g})")


def refine_options(args):
    """RefineOptions of the --refine flags (SfmInputError naming the flag of a bad value)."""
    from topicfm_jax.sfm.refinement.options import RefineOptions

    return RefineOptions(mode=args.refine, features=args.refine_features, bound_px=args.refine_bound,
                         max_sigma_px=args.refine_max_sigma, uncertain=args.refine_uncertain,
                         sigma_floor_px=args.refine_sigma_floor, loss=args.refine_loss,
                         loss_scale_px=args.refine_loss_scale)


def add_pair_options(p: argparse.ArgumentParser, retrieval: bool = True) -> None:
    from topicfm_jax.sfm.retrieval.descriptors import DEFAULT_KIND, KINDS

    g = p.add_mutually_exclusive_group()
    g.add_argument("--exhaustive", action="store_true", help="every pair of images (the default)")
    g.add_argument("--sequential", type=int, metavar="N", help="each image with the next N (capture order)")
    g.add_argument("--pairs", metavar="FILE", help="an hloc pairs file: 'name0 name1' per line")
    if retrieval:
        g.add_argument("--retrieval", type=int, metavar="K",
                       help="each image with its K most similar images by a global descriptor of TopicFM's features "
                            "(for unordered collections; the descriptors go to global-feats.h5)")
        p.add_argument("--descriptor", default=DEFAULT_KIND, choices=KINDS,
                       help=f"the retrieval's global descriptor (default {DEFAULT_KIND}; docs/sfm.md)")
        p.add_argument("--global-features", metavar="FILE",
                       help="the retrieval's descriptors, hloc's global-feats.h5 layout (default: beside the output)")


def build_sfm_matcher(args):
    """(Matcher with the protocol applied, the weights' label, the protocol)."""
    from topicfm_jax.cli.match import build_matcher
    from topicfm_jax.sfm.protocols import apply_protocol, get_protocol

    if args.resize is not None and args.resize < 64:
        raise UserError(f"--resize must be at least 64 (pixels of the longer side), got {args.resize}")
    if args.batch is not None and args.batch < 1:
        raise UserError(f"--batch must be >= 1, got {args.batch}")
    if args.cache_mb <= 0:
        raise UserError(f"--cache-mb must be > 0, got {args.cache_mb}")
    ns = argparse.Namespace(weights=args.weights, preset=args.preset, random_weights=args.random_weights,
                            threshold=None, max_matches=None, resize=None, precision=args.precision)
    matcher, what = build_matcher(ns)
    proto = get_protocol(args.protocol)
    if matcher.random_weights:
        from topicfm_jax.cli.match import RANDOM_WARNING

        print(RANDOM_WARNING, file=sys.stderr)
    return apply_protocol(matcher, proto, args.resize), what, proto


def choose_pairs(args, names: list[str], matcher=None, what: str = "", default_features: Path | None = None,
                 cache=None):
    """The pairs the pair options ask for; --retrieval runs the retrieval (`matcher` needed; its descriptors in
    --global-features or `default_features`; the features extracted go into `cache`)."""
    from topicfm_jax.sfm.pairs.lists import exhaustive_pairs, read_pairs, sequential_pairs

    if getattr(args, "retrieval", None) is not None:
        from topicfm_jax.sfm.retrieval.retrieve import retrieve

        if args.retrieval < 1:
            raise UserError(f"--retrieval must be >= 1, got {args.retrieval}")
        path = Path(args.global_features) if args.global_features else default_features
        return retrieve(matcher, args.images, names, args.retrieval, path, what, args.descriptor, cache,
                        progress=not args.no_progress)
    if args.pairs:
        return read_pairs(args.pairs, known=set(names))
    if args.sequential is not None:
        return sequential_pairs(names, args.sequential)
    if len(names) < 2:
        raise UserError(f"{args.images} holds {len(names)} image; matching needs at least 2")
    return exhaustive_pairs(names)


def _known_errors():
    from topicfm_jax.checkpoint import CheckpointError
    from topicfm_jax.config import ConfigError
    from topicfm_jax.sfm.errors import MissingExtraError, SfmInputError
    from topicfm_jax.utils.images import InputError

    return (UserError, SfmInputError, MissingExtraError, CheckpointError, ConfigError, InputError)


def stopped(e: KeyboardInterrupt, command: str) -> int:
    """One line for a command stopped by SIGINT (Ctrl-C) or SIGTERM; exit code 130, as train.py."""
    from topicfm_jax.sfm.matching.pair_matching import MatchingStopped
    from topicfm_jax.utils.stop import EXIT_CODE

    msg = str(e) if isinstance(e, MatchingStopped) else (
        "stopped at once (a second Ctrl-C, or one outside the matching); the pairs matched so far are kept and "
        "every file written is whole: run the same command again to continue")
    print(f"topicfm-jax {command}: {msg}", file=sys.stderr)
    return EXIT_CODE


def joined_share(args, command: str, instead: str):
    """This process's share when `command` runs with --shard (every share a process of one JAX runtime, which
    wait for each other), else None; --shard I/N or a SLURM array: one line saying what to run `instead`."""
    if args.shard is None:
        if args.coordinator or args.num_processes is not None or args.process_id is not None:
            raise UserError("--coordinator, --num-processes and --process-id go with --shard auto")
        return None
    share = resolve_share(args)
    if not share.together:
        given = "--shard I/N" if share.source == "--shard" else share.source
        raise UserError(f"{command} --shard needs every share in one JAX runtime, whose processes wait for each "
                        f"other (--shard auto under srun, mpirun or --coordinator); with {given}, run {instead}")
    return share


def cmd_reconstruct(args) -> int:
    try:
        from topicfm_jax.sfm.errors import require_pycolmap
        from topicfm_jax.sfm.io.images import check_images_exist, list_images
        from topicfm_jax.sfm.mapping import colmap
        from topicfm_jax.sfm.matching.pair_matching import FeatureCache
        from topicfm_jax.sfm.pipeline import SfmOptions, reconstruct
        from topicfm_jax.sfm.retrieval.descriptors import GLOBAL_FEATURES

        require_pycolmap()  # before any matching
        share = joined_share(args, "reconstruct", "match-pairs --shard, then merge-shards and reconstruct")
        image_dir, out = Path(args.images), Path(args.out)
        reference = None
        if args.reference_model:
            reference = colmap.read_model(args.reference_model)
            names = sorted(im.name for im in reference.images.values())
            check_images_exist(image_dir, names, f"the reference model {args.reference_model}")
        else:
            names = list_images(image_dir)
        matcher, what, proto = build_sfm_matcher(args)
        cache = FeatureCache(int(args.cache_mb * 2**20))  # the retrieval's features, for the matching
        pairs = choose_pairs(args, names, matcher, what, out / GLOBAL_FEATURES, cache)
        radius = proto.merge_radius if args.merge_radius is None else args.merge_radius
        if radius < 0:
            raise UserError(f"--merge-radius must be >= 0 px, got {radius}")
        opts = SfmOptions(merge_radius=radius, camera_mode=args.camera_mode, cache_mb=args.cache_mb,
                          batch=args.batch, refine=refine_options(args), triangulation_ba=not args.no_triangulation_ba,
                          triangulation_block=args.triangulation_block)
        if args.no_triangulation_ba and reference is None:
            raise UserError("--no-triangulation-ba goes with --reference-model (it is the triangulation's)")
        if args.triangulation_block < 0:
            raise UserError(f"--triangulation-block must be >= 0 images (0: never in blocks), got "
                            f"{args.triangulation_block}")
        if share is not None:
            line, _ = match_share(args, names, pairs, share, matcher, what)
            line += finish_shares(share, out, "reconstruct")
            if share.index:
                print(line)
                return 0
            print(line, file=sys.stderr)
        summary = reconstruct(matcher, image_dir, out, pairs, names, weights=what, opts=opts, reference=reference,
                              progress=not args.no_progress, cache=cache)
    except _known_errors() as e:
        return fail(str(e), "reconstruct")
    except KeyboardInterrupt as e:
        return stopped(e, "reconstruct")
    from topicfm_jax.sfm.summary import result_line

    print(result_line(summary, out))
    return 0 if summary["registered"] else 1


def cmd_localize(args) -> int:
    t0 = time.perf_counter()
    try:
        from topicfm_jax.sfm.errors import require_pycolmap
        from topicfm_jax.sfm.localization import localize as step

        require_pycolmap()
        share = joined_share(args, "localize", "match-pairs --shard on the query pairs into the work folder, then "
                             "merge-shards WORK and localize with --work WORK")
        paths = step.LocalizePaths(Path(args.model), Path(args.images), Path(args.queries), Path(args.poses),
                                   Path(args.work) if args.work else None, Path(args.log) if args.log else None)
        refine = refine_options(args)
        if refine.after_mapping:
            raise UserError("localize --refine takes none or ka (ka+ba and ba are reconstruct's)")
        if args.top_k is not None and args.top_k < 1:
            raise UserError(f"--top-k must be >= 1, got {args.top_k}")
        matcher, what, proto = build_sfm_matcher(args)
        opts = step.LocalizeOptions(
            radius=proto.merge_radius if args.merge_radius is None else args.merge_radius,
            ransac_px=proto.ransac_px if args.ransac_px is None else args.ransac_px, refine=refine, top_k=args.top_k,
            pairs=Path(args.pairs) if args.pairs else None, cache_mb=args.cache_mb, batch=args.batch, weights=what,
            progress=not args.no_progress)
        plan = step.prepare(matcher, paths, opts)
        if share is not None:  # each process matches its share into the work folder; process 0 localizes
            line, _ = match_share(args, plan.image_names, plan.pairs, share, matcher, what, folder=paths.work_dir)
            line += finish_shares(share, paths.work_dir, "localize")
            if share.index:
                print(line)
                return 0
            print(line, file=sys.stderr)
        out = step.run(matcher, plan, paths, opts, {"protocol": proto.name})
    except _known_errors() as e:
        return fail(str(e), "localize")
    except KeyboardInterrupt as e:
        return stopped(e, "localize")
    files = ", ".join(Path(f).name for f in out.stats["localization"]["hloc_files"])
    print(f"{out.localized}/{len(out.results)} queries localized ({time.perf_counter() - t0:.0f} s) -> {out.poses}, "
          f"{out.log}; hloc's files: {files}")
    return 0


def cmd_match_pairs(args) -> int:
    try:
        from topicfm_jax.sfm.io.images import list_images

        share = resolve_share(args)
        names = list_images(args.images)
        matcher, what, _ = build_sfm_matcher(args)
        pairs = choose_pairs(args, names, matcher, what, Path(args.out) / "global-feats.h5")
        line, _ = match_share(args, names, pairs, share, matcher, what)
        line += finish_shares(share, args.out, "match-pairs")
    except _known_errors() as e:
        return fail(str(e), "match-pairs")
    except KeyboardInterrupt as e:
        return stopped(e, "match-pairs")
    print(line)
    return 0


def cmd_merge_shards(args) -> int:
    try:
        from topicfm_jax.sfm.matching.store import merge_shards

        path, copied = merge_shards(args.out)
    except _known_errors() as e:
        return fail(str(e), "merge-shards")
    print(f"{copied} pairs merged into {path}; `topicfm-jax reconstruct IMAGES {args.out}` uses them")
    return 0


def cmd_pairs(args) -> int:
    try:
        from topicfm_jax.sfm.io.images import list_images
        from topicfm_jax.sfm.pairs.lists import write_pairs
        from topicfm_jax.sfm.retrieval.descriptors import GLOBAL_FEATURES

        names = list_images(args.images)
        out = Path(args.output)
        matcher, what = (build_sfm_matcher(args)[:2] if args.retrieval is not None else (None, ""))
        pairs = choose_pairs(args, names, matcher, what, out.parent / GLOBAL_FEATURES)
        write_pairs(out, pairs)
    except _known_errors() as e:
        return fail(str(e), "pairs")
    except KeyboardInterrupt as e:
        return stopped(e, "pairs")
    extra = ""
    if args.retrieval is not None:
        where = Path(args.global_features) if args.global_features else out.parent / GLOBAL_FEATURES
        extra = f"; descriptors in {where}"
    print(f"{len(pairs)} pairs of {len(names)} images -> {out}{extra}")
    return 0


def add_commands(sub) -> None:
    from topicfm_jax.sfm.mapping.blocks import DEFAULT_BLOCK_IMAGES
    from topicfm_jax.sfm.refinement.options import DEFAULT_MODE, DEFAULT_QUERY_MODE

    r = sub.add_parser("reconstruct", help="SfM: match image pairs, COLMAP incremental mapping (or triangulation)")
    r.add_argument("images", help="folder of images (searched recursively; names are paths relative to it)")
    r.add_argument("out", help="output folder: model/, features.h5, matches.h5, summary.json, model.png")
    add_pair_options(r)
    r.add_argument("--reference-model", metavar="DIR",
                   help="COLMAP model (text or binary) with known poses and intrinsics: only triangulate, as "
                        "hloc's triangulation; the images are the model's")
    r.add_argument("--no-triangulation-ba", action="store_true",
                   help="with --reference-model: leave the points as triangulated, without COLMAP's bundle "
                        "adjustment of them (which holds most of the memory and time of a large scene's "
                        "triangulation; docs/sfm.md)")
    r.add_argument("--triangulation-block", type=int, default=DEFAULT_BLOCK_IMAGES, metavar="N",
                   help="with --reference-model of more than N images: triangulate N images at a time, so that "
                        f"memory is bounded by a block (default {DEFAULT_BLOCK_IMAGES}, about 2 GB at TopicFM's "
                        "density; 0: the whole model at once; docs/sfm.md)")
    r.add_argument("--merge-radius", type=float, help="merge keypoints closer than this (px; default: protocol's)")
    r.add_argument("--camera-mode", default="auto", choices=["auto", "single", "per_image"],
                   help="COLMAP cameras for a reconstruction from scratch (default auto, as hloc)")
    add_refine_options(r, "rba (after mapping, a robust bundle adjustment of the model: Cauchy loss, every "
                       "observation kept), none, ka (keypoint adjustment along the tracks before mapping), ka+ba "
                       "(and after mapping the model's tracks again with COLMAP's bundle adjustment), ba (only the "
                       "step after mapping), ka+wba and wba (the same with the robust bundle adjustment, each "
                       "observation weighted by its certainty); docs/sfm.md", DEFAULT_MODE)
    add_model_options(r)
    add_shard_options(r, None)
    r.set_defaults(func=cmd_reconstruct)

    lo = sub.add_parser("localize", help="localize query images in a model made by `reconstruct`")
    lo.add_argument("model", help="COLMAP model folder made by `reconstruct` (OUT/model)")
    lo.add_argument("images", help="image folder holding the model's images and the queries (names relative to it)")
    lo.add_argument("queries", help="query list: 'name MODEL WIDTH HEIGHT params...' per line "
                                    "(hloc's queries_with_intrinsics.txt)")
    lo.add_argument("poses", help="output: 'name qw qx qy qz tx ty tz' per query (world to camera)")
    g = lo.add_mutually_exclusive_group()
    g.add_argument("--top-k", type=int, metavar="K",
                   help="match each query with K model images: the most similar one (global descriptor of the "
                        "coarse features) and its most covisible images (default: all model images)")
    g.add_argument("--pairs", metavar="FILE", help="an hloc pairs file of (query, model image) pairs")
    lo.add_argument("--merge-radius", type=float,
                    help="px within which a match is assigned to a model keypoint (default: protocol's)")
    lo.add_argument("--ransac-px", type=float, help="absolute-pose RANSAC threshold (px; default: protocol's)")
    lo.add_argument("--log", help="JSON log (default: POSES stem + _log.json)")
    lo.add_argument("--work", help="folder for the query matches (default: POSES stem + _work/; a rerun reuses them)")
    add_refine_options(lo, "none, ka (each query keypoint adjusted to the model keypoint it matched)",
                       DEFAULT_QUERY_MODE)
    add_model_options(lo)
    add_shard_options(lo, None)
    lo.set_defaults(func=cmd_localize)

    pr = sub.add_parser("pairs", help="write the pairs to match as an hloc pairs file (--retrieval K: each image with "
                                      "its K most similar, by a global descriptor of TopicFM's features)")
    pr.add_argument("images", help="folder of images (searched recursively)")
    pr.add_argument("output", help="the pairs file: 'name0 name1' per line (hloc's format)")
    add_pair_options(pr)
    add_model_options(pr)
    pr.set_defaults(func=cmd_pairs)

    m = sub.add_parser("match-pairs", help="match one shard of the pairs (for many processes or machines)")
    m.add_argument("images")
    m.add_argument("out", help="output folder (raw_matches.shard-I-of-N.h5)")
    add_pair_options(m, retrieval=False)  # shards take one pair list: `pairs --retrieval K` first
    add_shard_options(m, "0/1")
    add_model_options(m)
    m.set_defaults(func=cmd_match_pairs)

    s = sub.add_parser("merge-shards", help="join the shards of match-pairs into OUT/raw_matches.h5")
    s.add_argument("out")
    s.set_defaults(func=cmd_merge_shards)


__all__ = ["add_commands"]
