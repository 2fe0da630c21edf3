"""Scale search: match a pair at a few relative scales and keep the one the geometry supports best.

The coarse stage compares 8x8 cells, so a pair whose scales differ by 2x or more (a zoom-out of one
image against the other) gives few and mostly wrong matches. Scale search runs the matcher once per
relative factor f, with one image area-downscaled so that the pair's scales meet:

- f = 1: both images as given;
- f < 1 (image1 shows the scene f times smaller than image0): image0 downscaled by f;
- f > 1 (image1 shows it f times larger): image1 downscaled by 1 / f.

Only downscaling, so a candidate costs at most what the plain match costs. Each candidate gets the
geometric check (`geometry.check_matches`, F by default); the one with the most inliers wins (ties:
the earlier factor in the list), and its keypoints come back in the ORIGINAL image coordinates.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np

from topicfm_jax.geometry import ransac_check
from topicfm_jax.utils.images import InputError

DEFAULT_FACTORS = (1.0, 0.5, 2.0)
MIN_SIDE = 32  # a downscaled image keeps at least this many pixels per side


def parse_factors(text: str | None) -> tuple[float, ...] | None:
    """'1,0.5,2' -> (1.0, 0.5, 2.0); None / '' / 'none' -> None (no search). Raises InputError on
    anything that is not a comma list of positive numbers without repeats."""
    if text is None or str(text).strip().lower() in ("", "none"):
        return None
    try:
        factors = tuple(float(v) for v in str(text).split(",") if v.strip())
    except ValueError:
        raise InputError(f"scale factors must be a comma list of numbers like 1,0.5,2, got {text!r}") from None
    return check_factors(factors)


def check_factors(factors) -> tuple[float, ...]:
    """The factors as a tuple of floats; each > 0, no repeats, at least one."""
    factors = tuple(float(f) for f in factors)
    if not factors:
        raise InputError("scale search needs at least one factor (1 is the plain match)")
    bad = [f for f in factors if not f > 0]
    if bad:
        raise InputError(f"scale factors must be > 0, got {bad}")
    if len(set(factors)) != len(factors):
        raise InputError(f"scale factors repeat: {list(factors)}")
    return factors


def downscales(factor: float) -> tuple[float, float]:
    """Relative factor f -> (downscale of image0, downscale of image1), each in (0, 1]."""
    return (factor, 1.0) if factor < 1 else (1.0, 1.0 / factor)


def _shrink(image: np.ndarray, s: float, name: str) -> tuple[np.ndarray, tuple[float, float]]:
    """image [H, W(, C)] area-downscaled by s -> (image, (sx, sy) from its pixels back to the given ones)."""
    image = np.asarray(image)
    if s == 1.0:
        return image, (1.0, 1.0)
    h, w = image.shape[:2]
    nh, nw = max(int(round(h * s)), 1), max(int(round(w * s)), 1)
    if min(nh, nw) < MIN_SIDE:
        raise InputError(f"scale search: {name} of {h}x{w} downscaled by {s:g} is {nh}x{nw}, "
                         f"below {MIN_SIDE} px a side; use factors closer to 1")
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return small, (w / nw, h / nh)


def _rescaled(result, sc0: tuple[float, float], sc1: tuple[float, float]):
    """A MatchResult of downscaled images -> the same matches in the given images' coordinates."""
    def mul(a, b):
        return (a[0] * b[0], a[1] * b[1])

    return dataclasses.replace(
        result,
        keypoints0=(result.keypoints0 * np.asarray(sc0, np.float32)).astype(np.float32),
        keypoints1=(result.keypoints1 * np.asarray(sc1, np.float32)).astype(np.float32),
        scale0=mul(result.scale0, sc0), scale1=mul(result.scale1, sc1))


def match_scales(matcher, image0, image1, factors=DEFAULT_FACTORS, *, ransac: str | None = "F",
                 ransac_px: float | None = None, select: str | None = None):
    """Match one pair at each relative factor -> the best candidate's MatchResult.

    matcher: a `Matcher`; images as `Matcher.__call__` takes them. The winner is the candidate with
    the most `select` inliers ("F" | "H"; default: the `ransac` model, F when `ransac` is None) at
    `ransac_px`. The result carries the check that `ransac` asks for (None: none), `scale_factor`
    (the factor that won) and `scale_inliers` ({factor: inlier count}, in the order tried); its
    keypoints are in the original image coordinates. `matcher.last_timing` (when it has one) becomes
    the sum over the candidates, with total_s the whole search.
    """
    factors = check_factors(factors)
    kind = ransac_check(ransac)
    select = ransac_check(select) or kind or "F"
    t0 = time.perf_counter()
    candidates, timing = [], {}
    for f in factors:
        d0, d1 = downscales(f)
        im0, sc0 = _shrink(image0, d0, "image0")
        im1, sc1 = _shrink(image1, d1, "image1")
        res = matcher(im0, im1)
        for key, v in getattr(matcher, "last_timing", {}).items():
            timing[key] = timing.get(key, 0.0) + v
        candidates.append(_rescaled(res, sc0, sc1).checked(select, ransac_px))
    counts = [int(c.num_inliers) for c in candidates]
    k = int(np.argmax(counts))  # the first of equal counts
    best = candidates[k] if kind == select else candidates[k].checked(kind, ransac_px)
    if hasattr(matcher, "last_timing"):
        matcher.last_timing = {**timing, "total_s": time.perf_counter() - t0}
    return dataclasses.replace(best, scale_factor=factors[k], scale_inliers=dict(zip(factors, counts)))


__all__ = ["DEFAULT_FACTORS", "check_factors", "downscales", "match_scales", "parse_factors"]
