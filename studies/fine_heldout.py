"""Study. Question: Which training settings help the fine stage away from the dev set? Answer: One line per model
folder: homography AUC@1/3/5 on 40 held-out synthetic pairs and the sub-cell shift check. Date: 2026-11. Feeds:
docs/training.md, "Held-out checks".

Held-out check of the fine stage: the same pairs for every model folder given.

    python -m studies.fine_heldout topicfm_jax/weights/lite ../runs/lite_v9_packed

(a) `--pairs` synthetic pairs (default 40) made from the held-out photos (default
`../shared/data/natural/phototourism`, which no training run reads and the dev set does not hold)
with the shipped training recipe's mild warps and strong photometric changes (seed 12345, --size,
default 480x640): homography AUC@1/3/5 px of the corner error, from the network's matches at that
size (`inference.network.match`, RANSAC as in the homography benchmark), and the median error.
(b) the sub-pixel shift check of `benchmarks/invariance.py` on the first 6 photos, 15 shifts of
0.25-3.75 px: mean measured/true ratio and mean share of matches within 0.5 px.

One line per model. A diagnosis for training choices made away from the dev set, not a benchmark
of record (that is eval.py). `--random-preset P` scores random weights (smoke tests).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from benchmarks import invariance

SHIFTS = tuple(0.25 * k for k in range(1, 16))


def held_out_pairs(photos: str, n: int, size: tuple[int, int]) -> list[dict]:
    """n synthetic pairs from `photos`: mild warps (the default ranges), strong photometric changes."""
    from topicfm_jax.data.sources import make_source
    from topicfm_jax.training.run_config import RunConfig

    run = RunConfig(steps=1, photometric="strong", warp_mild_fraction=1.0)
    src = make_source("synthetic", photos, size=size, seed=12345, length=n, geometry=run.geometry(),
                      photometric=run.photometric_config())
    return [src[i] for i in range(n)]


def pair_errors(matcher, pairs: list[dict]) -> np.ndarray:
    """Mean corner error (px) of the RANSAC homography from the network's matches (the matcher's config
    and variables, at the pairs' own size), per pair [n]."""
    from topicfm_jax.geometry import estimate_homography, homography_corner_error
    from topicfm_jax.inference.network import match

    errs = []
    for p in pairs:
        out = match(matcher.variables, matcher.cfg, p["image0"][None], p["image1"][None])
        v = np.asarray(out.valid[0])
        k0, k1 = np.asarray(out.keypoints0[0])[v], np.asarray(out.keypoints1[0])[v]
        H, _ = estimate_homography(k0, k1, np.asarray(out.confidence[0])[v])
        h, w = p["image0"].shape
        errs.append(homography_corner_error(p["H_0to1"], H, (w, h)))
    return np.asarray(errs, np.float64)


def finite_mean(values) -> float:
    """Mean of the finite values (nan when none: a model without matches)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("weights", nargs="*", help="model folders")
    p.add_argument("--random-preset", help="also score random weights of this preset (smoke tests)")
    p.add_argument("--photos", default=str(invariance.DEFAULT_PHOTOS), help="held-out photos")
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--size", default="480x640", help="HxW (multiples of 16)")
    a = p.parse_args(argv)
    if not a.weights and a.random_preset is None:
        p.error("give one or more model folders (or --random-preset)")
    size = tuple(int(v) for v in a.size.lower().split("x"))
    files = invariance.list_images(a.photos)
    if not files:
        p.error(f"no photos in {a.photos}")

    from topicfm_jax.evaluation.methods import load_topicfm, topicfm_method
    from topicfm_jax.evaluation.metrics import error_auc

    pairs = held_out_pairs(a.photos, a.pairs, size)
    photos = [invariance.read_gray(f) for f in files[:6]]
    models = [(w, None) for w in a.weights] + ([(None, a.random_preset)] if a.random_preset else [])
    for weights, rand in models:
        matcher = load_topicfm(weights, rand)  # loaded once: the network for (a), the method for (b)
        errs = pair_errors(matcher, pairs)
        auc = error_auc(list(errs), (1, 3, 5))
        rows = invariance.shift_response(topicfm_method(matcher), photos, SHIFTS, size)
        ratio, close = (finite_mean([r[k] for r in rows]) for k in ("ratio", "within_0.5px"))
        close *= 100
        print(f"{weights or 'RANDOM-' + rand}: synthetic AUC@1/3/5 "
              + " / ".join(f"{100 * v:.1f}" for v in auc.values())
              + f", median err {np.median(errs):.2f} px; shifts: mean ratio {ratio:.3f}, within 0.5 px {close:.1f}%",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
