"""Study. Question: Which HDF5 layout for the raw-match store and hloc's matches.h5 (size, write and read time)? Answer:
keypoints0 and scores gzip level 1 after the byte shuffle, keypoints1 contiguous (a synthetic 100-image store: 30.6 MB
against 35.5 MB contiguous; a real Herz-Jesu-P8 store 2.5 against 3.8 MB); matches.h5 compressed whole (41.2 against
212.7 MB). Date: 2026-12 (issue 42). Feeds: docs/sfm-design.md, "At Aachen's scale" (how the store is laid out).

How to store raw matches and hloc's matches.h5: file size, write and read time of each HDF5 layout
(issue 42, item 2: "the store chunked and compressed where that pays").

    python -m studies.sfm_store                                   # synthetic street matches (sfm_scale.py)
    python -m studies.sfm_store --store OUT/raw_matches.h5        # the pairs of a real store, e.g. a dev scene's

Raw matches (`sfm.matching.store`): each pair's keypoints0 [N, 2], keypoints1 [N, 2] and scores [N] float32 written
as `MatchStore.write` writes them (a group per pair, flushed), then read back as the merge reads them
(`read_side`: one side and the scores), with each layout: every dataset contiguous; every dataset gzip
level 1 after the byte shuffle (one chunk per dataset); lzf; and the package's choice (`store.COMPRESSED`:
keypoints0 and scores compressed, keypoints1 contiguous). matches.h5 (`hloc_files.MatchesWriter`): dense
matches0 / matching_scores0 over image0's keypoints for index matches of the same pairs, contiguous or
gzip 1 + shuffle. Printed per layout: MB on disk, ms per pair to write and to read.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GZIP = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
LAYOUTS = {"contiguous": {}, "gzip 1 + shuffle, all": {"all": GZIP}, "lzf + shuffle, all": {
    "all": {"compression": "lzf", "shuffle": True}}, "chosen: keypoints0 + scores gzip": {"some": GZIP}}


def synthetic_pairs(images: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from benchmarks import sfm_scale

    scene = sfm_scale.Street(images, 0, seed)
    rng = np.random.default_rng(seed)
    return [scene.pair_matches(a, b, rng) for a, b in scene.pairs]


def store_pairs(path: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from topicfm_jax.sfm.matching.store import MatchStore

    with MatchStore(path, {}, mode="r") as store:
        return [store.read(*p) for p in store.pairs()]


def raw_layouts(pairs, tmp: Path) -> list[dict]:
    from topicfm_jax.sfm.matching.store import COMPRESSED

    rows = []
    for name, layout in LAYOUTS.items():
        path = tmp / "raw.h5"
        path.unlink(missing_ok=True)
        t = time.perf_counter()
        with h5py.File(path, "w") as f:
            for k, (k0, k1, s) in enumerate(pairs):
                g = f.create_group(f"p{k}")
                for ds, data in (("keypoints0", k0), ("keypoints1", k1), ("scores", s)):
                    kw = layout.get("all") or (layout.get("some") if ds in COMPRESSED else None) or {}
                    g.create_dataset(ds, data=data, **({"chunks": data.shape, **kw} if kw and len(data) else {}))
                f.flush()
                g.attrs["done"] = True
                f.flush()
        write_s = time.perf_counter() - t
        t = time.perf_counter()
        with h5py.File(path, "r") as f:
            for k in range(len(pairs)):
                g = f[f"p{k}"]
                for side in (0, 1):  # as the merge reads: each image's side with the scores
                    np.asarray(g[f"keypoints{side}"]), np.asarray(g["scores"])
        read_s = time.perf_counter() - t
        rows.append({"file": "raw_matches.h5", "layout": name, "mb": path.stat().st_size / 2**20,
                     "write_ms_per_pair": 1e3 * write_s / len(pairs), "read_ms_per_pair": 1e3 * read_s / len(pairs)})
    return rows


def matches_layouts(pairs, tmp: Path, keypoints0: int) -> list[dict]:
    """matches.h5 of one-to-one index matches of the pairs (image0 with `keypoints0` keypoints)."""
    rng = np.random.default_rng(0)
    rows = []
    for name, kw in (("contiguous", {}), ("gzip 1 + shuffle", GZIP)):
        path = tmp / "matches.h5"
        path.unlink(missing_ok=True)
        t = time.perf_counter()
        with h5py.File(path, "w") as f:
            for k, (_, _, s) in enumerate(pairs):
                n = min(len(s), keypoints0)
                m0 = np.full(keypoints0, -1, np.int32)
                s0 = np.zeros(keypoints0, np.float32)
                at = rng.choice(keypoints0, n, replace=False)
                m0[at] = rng.integers(0, keypoints0, n)
                s0[at] = s[:n]
                g = f.create_group(f"p{k}")
                for ds, data in (("matches0", m0), ("matching_scores0", s0)):
                    g.create_dataset(ds, data=data, **({"chunks": data.shape, **kw} if kw else {}))
        write_s = time.perf_counter() - t
        t = time.perf_counter()
        with h5py.File(path, "r") as f:
            for k in range(len(pairs)):
                np.asarray(f[f"p{k}"]["matches0"]), np.asarray(f[f"p{k}"]["matching_scores0"])
        read_s = time.perf_counter() - t
        rows.append({"file": f"matches.h5 ({keypoints0:,} keypoints in image0)", "layout": name,
                     "mb": path.stat().st_size / 2**20, "write_ms_per_pair": 1e3 * write_s / len(pairs),
                     "read_ms_per_pair": 1e3 * read_s / len(pairs)})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--store", help="a raw-match store to take the pairs from (default: synthetic street matches)")
    p.add_argument("--images", type=int, default=100, help="images of the synthetic street (default 100)")
    p.add_argument("--keypoints0", type=int, default=23000,
                   help="keypoints of image0 in matches.h5 (default 23,000: sfm_scale.py's merged keypoints per image)")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args(argv)
    pairs = store_pairs(args.store) if args.store else synthetic_pairs(args.images)
    source = args.store or f"synthetic street of {args.images} images"
    with tempfile.TemporaryDirectory(prefix="sfm_store_") as tmp:
        rows = raw_layouts(pairs, Path(tmp)) + matches_layouts(pairs, Path(tmp), args.keypoints0)
    print(f"{len(pairs)} pairs, {sum(len(s) for _, _, s in pairs):,} matches ({source})")
    print("| file | layout | MB | write ms / pair | read ms / pair |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['file']} | {r['layout']} | {r['mb']:.1f} | {r['write_ms_per_pair']:.2f} | "
              f"{r['read_ms_per_pair']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"source": source, "pairs": len(pairs), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
