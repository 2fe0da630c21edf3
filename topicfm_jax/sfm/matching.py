"""Matching many pairs: each image through the backbone once, the pair stage per pair, results on disk.

`match_pairs(matcher, image_dir, pairs, store)` reads each image once it is first needed, keeps its
backbone features in a `FeatureCache` bounded in bytes (`cache_mb`), visits the pairs in an order that
reuses the cache (`pairs.cache_order`), runs the pair stage `batch` pairs at a time (one call of
`Matcher.match_features_batch` per group of equal buckets; more than 1 pays on a GPU), and writes every
pair to the `MatchStore` as it finishes. Pairs already in the store are skipped, so a rerun continues.
An image that cannot be read or is too small is skipped with its reason (its pairs too); the run goes on.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from topicfm_jax.sfm.pairs import Pair, cache_order, pair_images
from topicfm_jax.sfm.store import MatchStore

DEFAULT_CACHE_MB = 2048  # device memory for cached features (a 640x480 image of `lite` holds ~22 MB)
GPU_BATCH = 8  # pairs per pair-stage call off the CPU (on the CPU pairs go one at a time: no gain from more)


def default_batch() -> int:
    """Pairs per pair-stage call for the running backend: 1 on the CPU, GPU_BATCH elsewhere."""
    import jax

    return 1 if jax.default_backend() == "cpu" else GPU_BATCH


class FeatureCache:
    """Least-recently-used image features, at most `max_bytes` in all (at least the last two kept)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.items: OrderedDict[str, object] = OrderedDict()
        self.bytes = 0
        self.peak_bytes = 0

    def __contains__(self, name: str) -> bool:
        return name in self.items

    def get(self, name: str):
        self.items.move_to_end(name)
        return self.items[name]

    def put(self, name: str, feats) -> None:
        if name in self.items:
            self.bytes -= self.items.pop(name).nbytes
        self.items[name] = feats
        self.bytes += feats.nbytes
        self.peak_bytes = max(self.peak_bytes, self.bytes)
        while self.bytes > self.max_bytes and len(self.items) > 2:
            self.bytes -= self.items.popitem(last=False)[1].nbytes

    def capacity(self, item_bytes: int) -> int:
        """How many images of `item_bytes` the bound holds (at least 2)."""
        return max(2, self.max_bytes // max(1, int(item_bytes)))


@dataclasses.dataclass
class MatchingStats:
    """What a `match_pairs` run did. extracted: backbone passes (images); skipped_images: {name: reason}."""

    pairs_total: int = 0
    pairs_done_before: int = 0
    pairs_matched: int = 0
    pairs_skipped: int = 0
    extracted: int = 0
    matches: int = 0
    seconds: float = 0.0
    extract_seconds: float = 0.0
    pair_seconds: float = 0.0
    peak_cache_mb: float = 0.0
    skipped_images: dict[str, str] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def read_gray(image_dir: Path, name: str) -> np.ndarray:
    """The image `name` of `image_dir` as gray uint8 [H, W] (utils.images.read_image; ImageReadError if not)."""
    from topicfm_jax.utils.images import read_image

    return read_image(image_dir / name, name, gray=True)


def match_pairs(matcher, image_dir: str | Path, pairs: list[Pair], store: MatchStore, *,
                cache_mb: float = DEFAULT_CACHE_MB, batch: int | None = None, progress: bool = True,
                desc: str = "matching") -> MatchingStats:
    """Match `pairs` of images in `image_dir` with `matcher` (a `Matcher`) into `store` (see the module doc).

    Keypoints go to the store in pixels of the original images. batch None: `default_batch()`.
    Returns `MatchingStats`.
    """
    from topicfm_jax.utils.images import ImageReadError, InputError

    t_start = time.perf_counter()
    batch = default_batch() if batch is None else max(1, int(batch))
    image_dir = Path(image_dir)
    stats = MatchingStats(pairs_total=len(pairs))
    todo = [p for p in pairs if not store.has(*p)]
    stats.pairs_done_before = len(pairs) - len(todo)
    cache = FeatureCache(int(cache_mb * 2**20))
    bad: dict[str, str] = {}

    def features(name: str):
        if name in cache:
            return cache.get(name)
        if name in bad:
            return None
        t = time.perf_counter()
        try:
            feats = matcher.extract(read_gray(image_dir, name), name)
        except (ImageReadError, InputError) as e:
            bad[name] = str(e)
            tqdm.write(f"skip image {name}: {e}", file=sys.stderr)
            return None
        stats.extract_seconds += time.perf_counter() - t
        stats.extracted += 1
        cache.put(name, feats)
        return feats

    if todo:  # the order needs the size of one image's features
        first = next((n for n in pair_images(todo) if features(n) is not None), None)
        if first is not None:
            todo = cache_order(todo, cache.capacity(cache.get(first).nbytes))
    bar = tqdm(total=len(todo), desc=desc, unit="pair", disable=not progress, file=sys.stderr)
    for lo in range(0, len(todo), batch):
        chunk = todo[lo:lo + batch]
        ready = []
        for a, b in chunk:
            fa, fb = features(a), features(b)
            if fa is None or fb is None:
                stats.pairs_skipped += 1
            else:
                ready.append(((a, b), fa, fb))
        groups: dict[tuple, list] = {}
        for item in ready:
            groups.setdefault((item[1].bucket, item[2].bucket), []).append(item)
        for items in groups.values():
            t = time.perf_counter()
            results = matcher.match_features_batch([(fa, fb) for _, fa, fb in items])
            stats.pair_seconds += time.perf_counter() - t
            for ((a, b), _, _), r in zip(items, results):
                store.write(a, b, r.keypoints0, r.keypoints1, r.confidence)
                stats.pairs_matched += 1
                stats.matches += len(r)
        bar.update(len(chunk))
    bar.close()
    stats.skipped_images = bad
    stats.peak_cache_mb = cache.peak_bytes / 2**20
    stats.seconds = time.perf_counter() - t_start
    return stats


__all__ = ["DEFAULT_CACHE_MB", "GPU_BATCH", "default_batch", "FeatureCache", "MatchingStats", "read_gray",
           "match_pairs"]
