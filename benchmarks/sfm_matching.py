"""Exhaustive matching of an N-image scene: features once per image (`sfm.matching.pair_matching`) against matching the
same pairs one by one (`Matcher(image0, image1)`, the backbone twice per pair), timed in the same run.

    python -m benchmarks.sfm_matching                                    # fountain-P11, shipped weights
    python -m benchmarks.sfm_matching --images DIR --limit 6 --resize 640 --json out.json
    python -m benchmarks.sfm_matching --random-weights --preset small --images DIR --limit 3   # smoke test

Each route runs in a fresh subprocess (so that each has its own peak memory), on the same images, the
same pairs and the same matcher settings; each first compiles its programs on one image pair (not
timed), then times the whole scene. Reported per route: seconds, backbone passes (images through the
backbone), matches, the process's peak resident memory (`resource`), and for the staged route the
feature cache's peak. The ratio staged / one-by-one is the speed-up's inverse (the issue's target:
at most 0.5). The images are read from disk in both routes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import sfm_matcher

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_IMAGES = ROOT.parent / "shared" / "data" / "multiview" / "fountain_p11" / "images"


def run_route(args) -> dict:
    """One route in this process -> its numbers."""
    from topicfm_jax.sfm.io.images import list_images, read_gray
    from topicfm_jax.sfm.matching.pair_matching import match_pairs
    from topicfm_jax.sfm.matching.store import MatchStore
    from topicfm_jax.sfm.pairs.lists import exhaustive_pairs
    from topicfm_jax.utils.host_memory import keep_freed_memory

    keep_freed_memory()
    image_dir = Path(args.images)
    names = list_images(image_dir)[: args.limit]
    pairs = exhaustive_pairs(names)
    m = sfm_matcher(args)
    a, b = read_gray(image_dir, names[0]), read_gray(image_dir, names[1])
    t = time.perf_counter()
    if args.route == "staged":  # compile the backbone and the pair stage
        m.match_features(m.extract(a), m.extract(b))
    else:
        m(a, b)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    if args.route == "staged":
        with tempfile.TemporaryDirectory() as tmp, MatchStore(Path(tmp) / "raw.h5", {}) as store:
            st = match_pairs(m, image_dir, pairs, store, cache_mb=args.cache_mb, progress=False)
        passes, matches, cache_mb = st.extracted, st.matches, st.peak_cache_mb
    else:
        passes = matches = 0
        for x, y in pairs:
            r = m(read_gray(image_dir, x), read_gray(image_dir, y))
            passes += 2
            matches += len(r)
        cache_mb = None
    seconds = time.perf_counter() - t
    return {"route": args.route, "images": len(names), "pairs": len(pairs), "seconds": seconds,
            "seconds_per_pair": seconds / len(pairs), "backbone_passes": passes, "matches": matches,
            "compile_s": compile_s, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "peak_cache_mb": cache_mb, "resize": m.cfg.resize.size, "hw": list(m.prepare(a)[0].shape)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", default=str(DEFAULT_IMAGES), help="scene folder (default: fountain-P11)")
    ap.add_argument("--limit", type=int, default=11, help="first N images (default 11)")
    ap.add_argument("--resize", type=int, default=640, help="longer side for matching (default 640)")
    ap.add_argument("--preset", help="preset of the shipped or random weights")
    ap.add_argument("--random-weights", action="store_true")
    ap.add_argument("--cache-mb", type=float, default=2048)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--route", choices=["staged", "pairs"], help=argparse.SUPPRESS)  # a subprocess's route
    args = ap.parse_args(argv)
    if args.route:
        print(json.dumps(run_route(args)))
        return {}
    rows = []
    for route in ("staged", "pairs"):
        cmd = [sys.executable, "-m", "benchmarks.sfm_matching", "--route", route,
               *(argv if argv is not None else sys.argv[1:])]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)  # relative paths stay the caller's
        if proc.returncode:
            sys.exit(f"{route} route failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    staged, pairs = rows
    ratio = staged["seconds"] / pairs["seconds"]
    print(f"{staged['images']} images ({staged['hw'][1]}x{staged['hw'][0]} for the network), {staged['pairs']} pairs")
    print(f"{'route':<12}{'seconds':>9}{'s/pair':>8}{'backbone':>10}{'matches':>9}{'peak RSS MB':>13}"
          f"{'cache MB':>10}")
    for r in rows:
        cache = "-" if r["peak_cache_mb"] is None else f"{r['peak_cache_mb']:.0f}"
        print(f"{r['route']:<12}{r['seconds']:>9.1f}{r['seconds_per_pair']:>8.2f}{r['backbone_passes']:>10}"
              f"{r['matches']:>9}{r['peak_rss_mb']:>13.0f}{cache:>10}")
    print(f"staged / one by one: {ratio:.2f}")
    doc = {"routes": rows, "ratio": ratio}
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return doc


if __name__ == "__main__":
    main()
