"""`topicfm-jax match IMG0 IMG1`: match two image files, draw the matches, optionally save them.

Exit codes: 0 ok, 2 user error (missing/unreadable/too small image, bad option, weights that do
not load or do not fit their config, no weights installed). Every error says what to do.

Geometric check: --ransac F (default: fundamental matrix) | H (homography) | none, with OpenCV's
USAC_MAGSAC (threshold --ransac-px in original pixels, default 1.0 for F and 3.0 for H; confidence
0.999, at most 10000 iterations). Fewer than 8 (F) / 4 (H) matches: every match is an outlier.

Outputs: --out PNG (both images side by side; with a check, inliers as solid green lines and
outliers as thin dashed red ones, a legend with both counts; with --ransac none a line per match
coloured by confidence); with --topics a second picture `<out stem>_topics.png` (the covisible
topics, one colour per topic, on both images); --json FILE.json or FILE.npz (keypoints in original
pixels, confidence, covisible topics and probabilities, topic maps at 1/8 of the resized image; the
inlier mask, num_inliers and num_outliers, null / absent with --ransac none). One summary line on stdout.
--random-weights (plumbing only, with a warning): random params, BatchNorm statistics from the pair.
--precision exact | fast: the precision policy (default: the model's, `exact`); `fast` on a CPU with
bfloat16 units (avx512_bf16 / amx_bf16) also runs the backbone's convolutions as bf16 GEMMs
(docs/matching.md, "Precision and dtype"; TOPICFM_CPU_BF16=0/1 overrides the detection).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from topicfm_jax.cli.common import UserError, fail

RANDOM_WARNING = ("warning: --random-weights: the weights are random, so the matches are meaningless "
                  "(use it to check the plumbing only)")


def read_image(path: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """-> (gray uint8 [H, W] for matching, as the reference reads images; RGB uint8 [H, W, 3] for drawing)."""
    from topicfm_jax.utils.images import ImageReadError
    from topicfm_jax.utils.images import read_image as read

    try:
        return read(path, name, gray=True), read(path, name)
    except ImageReadError as e:
        raise UserError(str(e)) from e


def check_writable(path: Path, option: str) -> None:
    """UserError unless `path` can be written as a file: not a folder, its nearest existing folder writable."""
    import os

    if path.is_dir():
        raise UserError(f"{option}: {path} is a folder; give a file name")
    up = path.parent
    while not up.exists() and up != up.parent:
        up = up.parent
    if not up.is_dir():
        raise UserError(f"{option}: cannot write {path}: {up} is not a folder")
    if not os.access(up, os.W_OK | os.X_OK):
        raise UserError(f"{option}: cannot write {path}: no write permission in {up}")


def with_precision(matcher, args):
    """`matcher` under the precision policy of `args.precision` ('exact', 'fast'; absent or None: the
    model's own, `exact` unless its config says otherwise). `fast` on a CPU with bf16 units also makes
    the backbone's convolutions bfloat16 GEMMs (`topicfm_jax.precision`). Raises UserError."""
    from topicfm_jax.precision import POLICIES
    from topicfm_jax.utils.cpu_features import CpuFeatureError, env_override

    name = getattr(args, "precision", None)
    if name is not None and name not in POLICIES:
        raise UserError(f"--precision must be one of {', '.join(POLICIES)}, got {name!r}")
    m = matcher if name is None else matcher.with_precision(name)
    if m.cfg.precision == "fast":  # a bad TOPICFM_CPU_BF16 is refused here, not mid-way through tracing
        try:
            env_override()
        except CpuFeatureError as e:
            raise UserError(str(e)) from e
    return m


def build_matcher(args):
    """The Matcher the options ask for, with a description for the summary. Raises UserError.

    Reads args.weights, preset, random_weights, threshold, max_matches, resize and, when present,
    precision (`with_precision`; `reconstruct` and `localize` pass theirs through here too)."""
    from topicfm_jax.checkpoint import DEFAULT_SHIPPED, CheckpointError
    from topicfm_jax.config import ConfigError, ResizeConfig
    from topicfm_jax.inference.matcher import Matcher
    from topicfm_jax.utils.images import InputError

    if args.threshold is not None and not 0.0 <= args.threshold < 1.0:
        raise UserError(f"--threshold must be in [0, 1), got {args.threshold}")
    if args.max_matches is not None and args.max_matches < 1:
        raise UserError(f"--max-matches must be >= 1, got {args.max_matches}")
    if args.resize is not None and args.resize < 64:
        raise UserError(f"--resize must be at least 64 (pixels of the resized side), got {args.resize}")
    kw = dict(threshold=args.threshold, max_matches=args.max_matches)
    if args.weights and args.random_weights:
        raise UserError("give either --weights DIR or --random-weights, not both")
    if args.weights and args.preset:
        raise UserError("--preset selects shipped or random weights; with --weights the model comes from "
                        f"{args.weights}/config.json (change its resize and threshold with --resize, --threshold)")
    known = (CheckpointError, ConfigError, InputError)
    try:
        if args.random_weights:
            name = args.preset or DEFAULT_SHIPPED
            m, what = Matcher.random(name, **kw), f"random weights, preset {name}"
        elif args.weights:
            m, what = Matcher.from_checkpoint(args.weights, **kw), f"weights {args.weights}"
        else:
            m = Matcher.default(args.preset, **kw)
            what = f"shipped weights {args.preset or DEFAULT_SHIPPED}"
    except known as e:
        raise UserError(str(e)) from e
    except Exception as e:  # noqa: BLE001 - orbax raises many types for a damaged model directory
        if not args.weights:
            raise
        raise UserError(f"cannot load weights from {args.weights}: {type(e).__name__}: {e}. A model directory "
                        "holds config.json and variables/ as `topicfm-jax convert` writes them") from e
    if args.resize is not None:
        r = m.cfg.resize
        m = m.with_resize(ResizeConfig("longer" if r.mode == "none" else r.mode, int(args.resize), r.only_downscale))
    return with_precision(m, args), what


def draw_topics_panel(rgb0, rgb1, result, path: Path) -> Path:
    """Covisible topics painted per topic on both original images (the maps of the resized images stretched)."""
    from topicfm_jax.viz import draw_topics

    probs = ", ".join(f"{t} ({p:.2f})" for t, p in zip(result.covisible_topics.tolist(),
                                                       result.covisible_probs.tolist()))
    draw_topics(rgb0, rgb1, result.topic_map0, result.topic_map1, result.covisible_topics.tolist(), path=path,
                title=f"covisible topics: {probs}", stride=None)
    return path


def write_matches(path: Path, result, info: dict) -> None:
    """Matches to .json (lists) or .npz (arrays); keypoints (x, y) in original image pixels."""
    arrays = dict(
        keypoints0=result.keypoints0, keypoints1=result.keypoints1, confidence=result.confidence,
        covisible_topics=result.covisible_topics, covisible_probs=result.covisible_probs,
        topic_map0=result.topic_map0, topic_map1=result.topic_map1,
        scale0=np.asarray(result.scale0), scale1=np.asarray(result.scale1),
    )
    if result.inliers is not None:
        arrays["inliers"] = result.inliers
    k = result.num_inliers
    counts = dict(num_matches=len(result), num_inliers=k, num_outliers=None if k is None else len(result) - k)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npz":
        with open(path, "wb") as f:  # a file object: np.savez would append .npz to a name ending in .NPZ
            np.savez(f, **arrays, info=np.asarray(json.dumps(dict(info, **counts))))
        return
    d = dict(info, **counts, inliers=None)
    d.update({k: np.round(v.astype(np.float64), 4).tolist() if v.dtype.kind == "f" else v.tolist()
              for k, v in arrays.items()})
    d["confidence"] = [float(f"{c:.6g}") for c in result.confidence.tolist()]
    path.write_text(json.dumps(d))


def _check_name(result) -> str:
    kind = {"F": "fundamental matrix", "H": "homography"}[result.ransac]
    return f"{result.ransac} check ({kind}, USAC_MAGSAC, {result.ransac_px:g} px)"


def _share(result) -> str:
    return f"{100.0 * result.num_inliers / len(result):.1f}%" if len(result) else "no matches"


def _check_info(result) -> dict | None:
    """The geometric check's settings for --json (None with --ransac none)."""
    from topicfm_jax.geometry import CHECK_CONFIDENCE, CHECK_MAX_ITERS, CHECK_MIN_MATCHES

    if result.ransac is None:
        return None
    return dict(model=result.ransac, method="USAC_MAGSAC", threshold_px=result.ransac_px,
                confidence=CHECK_CONFIDENCE, max_iters=CHECK_MAX_ITERS, min_matches=CHECK_MIN_MATCHES[result.ransac],
                found_model=result.ransac_model is not None)


def _search_counts(result) -> str:
    """'1: 12, 0.5: 6, 2: 311 inliers' (the counts the scale search compared)."""
    return ", ".join(f"{f:g}: {n}" for f, n in result.scale_inliers.items()) + " inliers"


def _search_info(result) -> dict | None:
    """The scale search for --json (None without one)."""
    if result.scale_factor is None:
        return None
    return dict(factors=list(result.scale_inliers), inliers=list(result.scale_inliers.values()),
                chosen=result.scale_factor)


def run_match(args) -> int:
    t0 = time.perf_counter()
    try:
        ransac = getattr(args, "ransac", "F")
        ransac = None if ransac in (None, "none") else str(ransac).upper()
        if ransac not in (None, "F", "H"):
            raise UserError(f"--ransac must be F, H or none, got {args.ransac}")
        ransac_px = getattr(args, "ransac_px", None)
        if ransac_px is not None and not ransac_px > 0:
            raise UserError(f"--ransac-px must be > 0 (pixels of the original images), got {ransac_px}")
        from topicfm_jax.inference.scale_search import parse_factors
        from topicfm_jax.utils.images import InputError

        try:
            factors = parse_factors(getattr(args, "scale_search", None))
        except InputError as e:
            raise UserError(f"--scale-search: {e}") from e
        out = Path(args.out)
        if out.suffix.lower() != ".png":
            raise UserError(f"--out must name a .png file, got {out}")
        js = Path(args.json) if args.json else None
        if js is not None and js.suffix.lower() not in (".json", ".npz"):
            raise UserError(f"--json must end in .json or .npz, got {js}")
        check_writable(out, "--out")  # before the (slow) matching
        if args.topics:
            check_writable(out.with_name(f"{out.stem}_topics.png"), "--topics")
        if js is not None:
            check_writable(js, "--json")
        gray0, rgb0 = read_image(args.image0, "image0")
        gray1, rgb1 = read_image(args.image1, "image1")
        matcher, what = build_matcher(args)
        if matcher.random_weights:
            print(RANDOM_WARNING, file=sys.stderr)
        try:
            matcher.prepare(gray0, f"image0 ({args.image0})")
            matcher.prepare(gray1, f"image1 ({args.image1})")
        except InputError as e:
            raise UserError(str(e)) from e
        if matcher.random_weights:  # BatchNorm statistics of this pair: lines to look at (still meaningless)
            matcher = matcher.calibrated([gray0, gray1])
        if factors is None:
            result = matcher(gray0, gray1, ransac=ransac, ransac_px=ransac_px)
        else:
            try:
                result = matcher.match_scales(gray0, gray1, factors, ransac=ransac, ransac_px=ransac_px)
            except InputError as e:
                raise UserError(f"--scale-search: {e}") from e
        timing = dict(matcher.last_timing)

        from topicfm_jax.precision import uses_bf16
        from topicfm_jax.viz import draw_matches

        title = [f"TopicFM ({what}): {len(result)} matches"]
        if result.scale_factor is not None:
            title[0] += f" at relative scale {result.scale_factor:g} (scale search: {_search_counts(result)})"
        if result.ransac is not None:
            title.append(f"{_check_name(result)}: {result.num_inliers} inliers (green), "
                         f"{len(result) - result.num_inliers} outliers (red, dashed)")
        if matcher.random_weights:
            title.append("RANDOM WEIGHTS - matches are meaningless")
        try:
            draw_matches(rgb0, rgb1, result.keypoints0, result.keypoints1, result.confidence, path=out, title=title,
                         inliers=result.inliers)
            written = [str(out)]
            if args.topics:
                written.append(str(draw_topics_panel(rgb0, rgb1, result, out.with_name(f"{out.stem}_topics.png"))))
            if js is not None:
                info = dict(image0=str(args.image0), image1=str(args.image1),
                            size0=[int(gray0.shape[1]), int(gray0.shape[0])],
                            size1=[int(gray1.shape[1]), int(gray1.shape[0])], model=what,
                            random_weights=matcher.random_weights, threshold=matcher.cfg.match.thr,
                            compute_dtype=matcher.cfg.compute_dtype, precision=matcher.cfg.precision,
                            cpu_bf16=uses_bf16(matcher.cfg, "conv"), resize=dataclasses.asdict(matcher.cfg.resize),
                            ransac=_check_info(result), timing=timing, scale_search=_search_info(result))
                write_matches(js, result, info)
                written.append(str(js))
        except OSError as e:
            raise UserError(f"cannot write the output: {e}") from e
    except UserError as e:
        return fail(str(e), "match")
    total = time.perf_counter() - t0
    checked = "" if result.ransac is None else (
        f", {result.num_inliers} {result.ransac} inliers ({_share(result)})")
    if result.scale_factor is not None:
        checked = f" at relative scale {result.scale_factor:g} (scale search){checked}"
    print(f"{len(result)} matches{checked} in {timing['total_s']:.2f} s (compile {timing['compile_s']:.2f} s, run "
          f"{timing['run_s']:.2f} s; {total:.2f} s in all) -> {', '.join(written)}")
    return 0
