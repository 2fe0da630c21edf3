"""Where a matcher stops working: homography success over a grid of in-plane rotation x zoom.

    python -m benchmarks.invariance --weights topicfm_jax/weights/lite --methods topicfm,sift

Each pair is made from one held-out photo (default: `../shared/data/natural/phototourism`, photos that
no training run of this repo reads): image0 is a centre crop of the photo resized to --size, image1
the same photo under an exact similarity about image0's centre, rotated by `rot` degrees and zoomed
by `zoom` (image0's content appears `zoom` times larger in image1; below 1, smaller, amid more of
the photo). No perspective, no photometric change: the grid isolates the two nuisances. Both images
are rendered like the training pairs (`data.synthetic.render`: area-resized first where they show
the photo below 1:1); every pixel of image1 outside the photo is black.
Per pair: RANSAC homography from the top matches (the homography benchmark's `estimate_homography`)
and its mean corner error in image0's frame; a pair succeeds when that error is below --px.

Prints, per method, the success rate (%) of each (rotation, zoom) cell over the photos and writes
them to --json. `--shifts` adds a check of the sub-pixel refinement: image1 is image0 translated by
dx px to the right (less than half a coarse cell), and the table gives the median measured x offset
of the matches (robust to the few wrong ones) against dx. An unbiased refinement gives a ratio of 1;
a ratio below 1 means the refined keypoints are pulled toward the centres of their coarse cells.

These are synthetic pairs for a diagnosis, not a benchmark of record: the dev-set numbers come
from eval.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from topicfm_jax import geometry as geo  # noqa: E402
from topicfm_jax.data.synthetic import list_images, read_gray, render  # noqa: E402

DEFAULT_PHOTOS = ROOT.parent / "shared" / "data" / "natural" / "phototourism"


def similarity(rot_deg: float, zoom: float, size: tuple[int, int]) -> np.ndarray:
    """[3, 3] float64: image0 pixels -> image1 pixels, rotation and zoom about the centre of a
    size = (H, W) frame."""
    h, w = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    t = np.deg2rad(rot_deg)
    R = zoom * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    S = np.eye(3)
    S[:2, :2] = R
    S[:2, 2] = c - R @ c
    return S


def cover(photo: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[3, 3]: photo pixels -> image0 pixels, the photo scaled to cover the (H, W) frame, centred."""
    H, W = size
    ph, pw = photo.shape
    f = max(H / ph, W / pw)
    return np.array([[f, 0, (W - pw * f) / 2], [0, f, (H - ph * f) / 2], [0, 0, 1.0]])


def make_pair(photo: np.ndarray, rot_deg: float, zoom: float, size: tuple[int, int]):
    """(image0 [H, W], image1 [H, W], H_0to1 [3, 3]) from a gray float photo [h, w]."""
    A = cover(photo, size)
    S = similarity(rot_deg, zoom, size)
    image0, _ = render(photo, A, size, border=cv2.BORDER_REPLICATE)
    image1, _ = render(photo, S @ A, size, border=cv2.BORDER_CONSTANT)
    return image0, image1, S


def corner_error(method, image0, image1, H_gt) -> float:
    """Mean corner error (px, image0's frame) of the RANSAC homography of the method's matches."""
    m = method(image0, image1)
    H, _ = geo.estimate_homography(m["keypoints0"], m["keypoints1"], m["confidence"])
    return geo.homography_corner_error(H_gt, H, image0.shape[::-1])


def run(methods: dict, photos: list[np.ndarray], rotations, zooms, size, px: float, log=print) -> dict:
    """{method: {"success": [R, Z] %, "median_error": [R, Z] px, "seconds": total}}."""
    out = {}
    for name, method in methods.items():
        succ = np.zeros((len(rotations), len(zooms)))
        med = np.zeros_like(succ)
        t0 = time.perf_counter()
        for i, r in enumerate(rotations):
            for j, z in enumerate(zooms):
                errs = [corner_error(method, *make_pair(p, r, z, size)) for p in photos]
                succ[i, j] = 100.0 * np.mean(np.asarray(errs) < px)
                med[i, j] = float(np.median(errs))
            log(f"  {name}: rotation {r:g} done")
        out[name] = {"success": succ.tolist(), "median_error": med.tolist(),
                     "seconds": time.perf_counter() - t0}
    return out


def shift_response(method, photos: list[np.ndarray], shifts, size, margin: int = 16) -> list[dict]:
    """Per shift dx: {"dx", "median" (measured x offset k1 - k0, px, over the matches of all photos
    whose image0 keypoint lies `margin` px inside both images), "ratio" = median / dx, "within_0.5px"
    (share of those matches whose offset is within 0.5 px of (dx, 0)), "n"}."""
    out = []
    for dx in shifts:
        offsets = []
        for p in photos:
            image0, _ = render(p, cover(p, size), size, border=cv2.BORDER_REPLICATE)
            image1 = cv2.warpAffine(image0, np.float32([[1, 0, dx], [0, 1, 0]]), size[::-1], flags=cv2.INTER_LINEAR)
            m = method(image0, image1)
            k0, k1 = m["keypoints0"], m["keypoints1"]
            inside = ((k0[:, 0] >= margin) & (k0[:, 0] < size[1] - margin - abs(dx))
                      & (k0[:, 1] >= margin) & (k0[:, 1] < size[0] - margin))
            offsets.append((k1 - k0)[inside])
        d = np.concatenate(offsets) if offsets else np.zeros((0, 2))
        med = float(np.median(d[:, 0])) if len(d) else float("nan")
        close = float(np.mean(np.hypot(d[:, 0] - dx, d[:, 1]) < 0.5)) if len(d) else float("nan")
        out.append({"dx": dx, "median": med, "ratio": med / dx if dx else float("nan"),
                    "within_0.5px": close, "n": len(d)})
    return out


def shift_table(name: str, rows: list[dict]) -> str:
    head = f"{name}: sub-pixel refinement, image1 = image0 shifted by dx px\n" \
           "    dx | median measured | ratio | within 0.5 px | matches"
    body = [f"{r['dx']:6g} | {r['median']:15.3f} | {r['ratio']:5.2f} | {100 * r['within_0.5px']:12.0f}% | {r['n']}"
            for r in rows]
    return "\n".join([head, *body])


def table(name: str, succ, rotations, zooms, px: float) -> str:
    head = f"{name}: success (corner error < {px:g} px, %)\n" + "rot \\ zoom | " + " | ".join(
        f"{z:g}x" for z in zooms)
    rows = [f"{r:>10g} | " + " | ".join(f"{v:5.0f}" for v in row) for r, row in zip(rotations, succ)]
    return "\n".join([head, *rows])


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", help="a model folder (default: the shipped weights)")
    p.add_argument("--random-preset", help="random weights of this preset instead (for smoke tests)")
    p.add_argument("--methods", default="topicfm,sift", help="comma list of topicfm, sift, orb")
    p.add_argument("--photos", default=str(DEFAULT_PHOTOS), help="a folder of photos (held out from training)")
    p.add_argument("--max-photos", type=int, default=6)
    p.add_argument("--size", default="480x640", help="HxW of both images (multiples of 16)")
    p.add_argument("--rotations", default="0,30,45,60,90,180", help="degrees, comma list")
    p.add_argument("--zooms", default="0.35,0.5,0.7,1,1.5,2,2.8",
                   help="comma list; below 1 image1 shows image0 smaller")
    p.add_argument("--px", type=float, default=5.0, help="success threshold on the corner error")
    p.add_argument("--shifts", default="1,2,3", help="sub-cell shifts (px) for the refinement check; '' skips it")
    p.add_argument("--scale-search", metavar="FACTORS",
                   help="TopicFM with scale search over these relative factors (e.g. 1,0.5,2)")
    p.add_argument("--json", help="write the grids here")
    a = p.parse_args(argv)

    from topicfm_jax.evaluation.methods import build_methods
    from topicfm_jax.inference.scale_search import parse_factors

    files = list_images(a.photos)[: a.max_photos]
    if not files:
        p.error(f"no photos in {a.photos}")
    photos = [read_gray(f) for f in files]
    size = tuple(int(v) for v in a.size.lower().split("x"))
    rotations, zooms = floats(a.rotations), floats(a.zooms)
    weights = a.weights
    if weights is None and a.random_preset is None:
        weights = str(ROOT / "topicfm_jax" / "weights" / "lite")
    try:
        factors = parse_factors(a.scale_search)
    except ValueError as e:  # InputError
        p.error(f"--scale-search: {e}")
    methods, _ = build_methods(a.methods, weights=weights, random_preset=a.random_preset, scale_factors=factors)
    print(f"{len(photos)} photos from {a.photos}, {size[0]}x{size[1]}, weights {weights or a.random_preset}")
    res = run(methods, photos, rotations, zooms, size, a.px) if rotations and zooms else {}
    for name, r in res.items():
        print()
        print(table(name, r["success"], rotations, zooms, a.px))
        print(f"({r['seconds']:.0f} s)")
    shifts = {name: shift_response(m, photos, floats(a.shifts), size) for name, m in methods.items()}
    for name, rows in shifts.items():
        if rows:
            print()
            print(shift_table(name, rows))
    if a.json:
        Path(a.json).write_text(json.dumps({
            "photos": [str(f) for f in files], "size": size, "rotations": rotations, "zooms": zooms,
            "px": a.px, "weights": weights or f"random {a.random_preset}", "results": res,
            "shifts": shifts}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
