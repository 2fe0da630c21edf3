"""Study. Question: Where does the synthetic training signal go: how many pairs and coarse GT matches per zoom of the
warp? Answer: Printed per zoom bin for the warp flags given; it showed that low-overlap pairs carry little of the loss,
which --loss-balance pair answers. Date: 2026-11. Feeds: docs/training.md (--loss-balance).

Where the synthetic training signal goes: pairs and coarse GT matches per zoom of the warp.

    python -m studies.warp_stats --data-dir ../shared/data/train_photos,skimage --size 320x448 \
        --warp-rotation 180 --warp-scale 0.3,3.3 --warp-perspective 0.15 --warp-mild-fraction 0.5

Draws --pairs training pairs with train.py's warp flags (same names, same defaults) and bins them by
the zoom of H_0to1 at image1's centre (above 1, image0's content appears larger in image1). Per bin it
prints the share of pairs, the median number of coarse GT matches (`synthetic_gt`, with its cycle
check) and the share of the coarse loss each bin carries under both `--loss-balance` settings: 'match'
weighs a pair by its GT matches, 'pair' weighs every pair with GT the same.

With `--weights DIR` it also scores that model on each bin's pairs as the held-out validation does
(`training.validation.held_out_scores`: the share of correct coarse matches and the corner-error AUC),
which tells whether a zoom fails on pairs drawn like the training pairs, not only on real ones. Give a
`--seed` other than the run's, so that the pairs are not the ones it trained on:

    python -m studies.warp_stats --weights topicfm_jax/weights/lite --seed 999 --pairs 90 \
        --data-dir ../shared/data/train_photos,skimage --size 320x448 --warp-rotation 180 \
        --warp-scale 0.3,3.3 --warp-perspective 0.15 --warp-mild-fraction 0 --photometric strong \
        --edges 0.5,0.7,1.4,2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from topicfm_jax.data.augment import PHOTOMETRIC_PRESETS  # noqa: E402
from topicfm_jax.data.synthetic import SyntheticPairs, collate, local_scale, synthetic_gt  # noqa: E402
from topicfm_jax.training import flags  # noqa: E402
from topicfm_jax.training.run_config import RunConfig, default  # noqa: E402

ZOOM_EDGES = (0.35, 0.5, 0.7, 0.9, 1.1, 1.4, 2.0, 2.8)  # bin edges; the outer bins are open


def zoom_edges(text: str) -> tuple[float, ...]:
    """'0.5,0.7,1.4,2' -> increasing positive bin edges."""
    edges = tuple(float(x) for x in text.split(",") if x.strip())
    if not edges or any(e <= 0 for e in edges) or list(edges) != sorted(set(edges)):
        raise argparse.ArgumentTypeError(f"expected increasing positive zooms like 0.5,1,2; got {text!r}")
    return edges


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


def score_bins(variables, cfg, source, zooms: np.ndarray, rows: list[dict], edges=ZOOM_EDGES) -> None:
    """Adds each bin's held-out scores to its row: precision (% of correct coarse matches), auc5 (%)."""
    from topicfm_jax.training.validation import held_out_scores

    which = np.digitize(zooms, edges)
    for k, row in enumerate(rows):
        idx = np.nonzero(which == k)[0]
        if len(idx):
            r = held_out_scores(variables, cfg, source, idx)
            row["precision_pct"], row["auc5_pct"] = 100.0 * r["precision"], 100.0 * r.get("auc5", float("nan"))


def format_table(rows: list[dict]) -> str:
    scored = any("auc5_pct" in r for r in rows)
    head = "zoom      | pairs % | median GT | loss share 'match' % | loss share 'pair' %"
    lines = [head + (" | correct matches % | AUC@5 %" if scored else "")]
    for r in rows:
        line = (f"{r['zoom']:<9} | {r['pairs_pct']:7.1f} | {r['median_gt']:9.0f} | "
                f"{r['match_weight_pct']:20.1f} | {r['pair_weight_pct']:19.1f}")
        if scored:
            line += f" | {r.get('precision_pct', float('nan')):17.1f} | {r.get('auc5_pct', float('nan')):7.1f}"
        lines.append(line)
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", action="append", help="photo folders, as train.py's flag (default: scikit-image's)")
    p.add_argument("--size", default="240x320", type=flags.image_size, help="HxW as train.py's --size")
    p.add_argument("--warp-rotation", type=flags.non_negative, default=default("warp_rotation"))
    p.add_argument("--warp-scale", type=flags.scale_range, default=default("warp_scale"))
    p.add_argument("--warp-perspective", type=flags.non_negative, default=default("warp_perspective"))
    p.add_argument("--warp-mild-fraction", type=flags.fraction, default=default("warp_mild_fraction"))
    p.add_argument("--photometric", choices=list(PHOTOMETRIC_PRESETS), default=default("photometric"))
    p.add_argument("--pairs", type=int, default=400)
    p.add_argument("--seed", type=int, default=0, help="the dataset seed (train.py's --seed)")
    p.add_argument("--edges", type=zoom_edges, default=ZOOM_EDGES, help="zoom bin edges, comma list")
    p.add_argument("--weights", help="also score this model folder on each bin's pairs")
    p.add_argument("--json", help="write the table here")
    a = p.parse_args(argv)

    from topicfm_jax.data.sources import make_source

    run = RunConfig(steps=1, data_dir=tuple(a.data_dir or ()), warp_rotation=a.warp_rotation,
                    warp_scale=tuple(a.warp_scale), warp_perspective=a.warp_perspective,
                    warp_mild_fraction=a.warp_mild_fraction, photometric=a.photometric)
    source = make_source("synthetic", run.source_dir(), None, tuple(a.size), a.seed, None, None, run.geometry(),
                         run.photometric_config())  # what train.py reads
    zooms, counts = pair_stats(source.reader, a.pairs)
    rows = bin_table(zooms, counts, a.edges)
    if a.weights:
        from topicfm_jax.checkpoint import load_model

        cfg, variables = load_model(a.weights)
        score_bins(variables, cfg, source, zooms, rows, a.edges)
    print(f"{a.pairs} pairs, {a.size[0]}x{a.size[1]}, {run.geometry()}, photometric {a.photometric}")
    print(format_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"geometry": str(run.geometry()), "weights": a.weights, "rows": rows},
                                           indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
