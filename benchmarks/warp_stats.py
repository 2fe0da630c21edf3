"""Where the synthetic training signal goes: pairs and coarse GT matches per zoom of the warp.

    python benchmarks/warp_stats.py --data-dir ../shared/data/train_photos,skimage --size 320x448 \
        --warp-rotation 180 --warp-scale 0.3,3.3 --warp-perspective 0.15 --warp-mild-fraction 0.5

Draws --pairs training pairs with train.py's warp flags (same names, same defaults) and bins them by
the zoom of H_0to1 at image1's centre (above 1, image0's content appears larger in image1). Per bin it
prints the share of pairs, the median number of coarse GT matches (`synthetic_gt`, with its cycle
check) and the share of the coarse loss each bin carries under both `--loss-balance` settings: 'match'
weighs a pair by its GT matches, 'pair' weighs every pair with GT the same. No model is run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from topicfm_jax.data.synthetic import SyntheticPairs, collate, local_scale, synthetic_gt  # noqa: E402
from topicfm_jax.training import flags  # noqa: E402
from topicfm_jax.training.run_config import RunConfig, default  # noqa: E402

ZOOM_EDGES = (0.35, 0.5, 0.7, 0.9, 1.1, 1.4, 2.0, 2.8)  # bin edges; the outer bins are open


def zoom_bin_labels(edges=ZOOM_EDGES) -> list[str]:
    inner = [f"{a:g}-{b:g}x" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [f"<{edges[0]:g}x", *inner, f">={edges[-1]:g}x"]


def pair_stats(source: SyntheticPairs, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(zoom [n], coarse GT matches [n]) of the source's first n items."""
    H, W = source.size
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    zooms, counts = np.zeros(n), np.zeros(n, np.int64)
    for i in range(n):
        item = source[i]
        zooms[i] = local_scale(item["H_0to1"].astype(np.float64), centre)
        counts[i] = int(np.asarray(synthetic_gt(collate([item])).valid).sum())
    return zooms, counts


def bin_table(zooms: np.ndarray, counts: np.ndarray, edges=ZOOM_EDGES) -> list[dict]:
    """Per zoom bin: share of pairs, median GT matches, and the loss share under 'match' and 'pair' (%)."""
    which = np.digitize(zooms, edges)
    total_gt, with_gt = max(int(counts.sum()), 1), max(int((counts > 0).sum()), 1)
    rows = []
    for k, label in enumerate(zoom_bin_labels(edges)):
        m = which == k
        rows.append({
            "zoom": label, "pairs": int(m.sum()), "pairs_pct": 100.0 * m.mean(),
            "median_gt": float(np.median(counts[m])) if m.any() else 0.0,
            "match_weight_pct": 100.0 * counts[m].sum() / total_gt,
            "pair_weight_pct": 100.0 * (counts[m] > 0).sum() / with_gt,
        })
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["zoom      | pairs % | median GT | loss share 'match' % | loss share 'pair' %"]
    for r in rows:
        lines.append(f"{r['zoom']:<9} | {r['pairs_pct']:7.1f} | {r['median_gt']:9.0f} | "
                     f"{r['match_weight_pct']:20.1f} | {r['pair_weight_pct']:19.1f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", action="append", help="photo folders, as train.py's flag (default: scikit-image's)")
    p.add_argument("--size", default="240x320", type=flags.image_size, help="HxW as train.py's --size")
    p.add_argument("--warp-rotation", type=flags.non_negative, default=default("warp_rotation"))
    p.add_argument("--warp-scale", type=flags.scale_range, default=default("warp_scale"))
    p.add_argument("--warp-perspective", type=flags.non_negative, default=default("warp_perspective"))
    p.add_argument("--warp-mild-fraction", type=flags.fraction, default=default("warp_mild_fraction"))
    p.add_argument("--pairs", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the table here")
    a = p.parse_args(argv)

    from topicfm_jax.data.sources import make_source

    run = RunConfig(steps=1, data_dir=tuple(a.data_dir or ()), warp_rotation=a.warp_rotation,
                    warp_scale=tuple(a.warp_scale), warp_perspective=a.warp_perspective,
                    warp_mild_fraction=a.warp_mild_fraction)
    pairs = make_source("synthetic", run.source_dir(), None, tuple(a.size), a.seed, None, None, run.geometry(),
                        run.photometric_config()).reader  # the SyntheticPairs that train.py reads
    zooms, counts = pair_stats(pairs, a.pairs)
    rows = bin_table(zooms, counts)
    print(f"{a.pairs} pairs, {a.size[0]}x{a.size[1]}, {run.geometry()}")
    print(format_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"geometry": str(run.geometry()), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
