"""Matching many pairs: each image through the backbone once, the pair stage per pair, results on disk.

`match_pairs(matcher, image_dir, pairs, store)` reads each image once it is first needed, keeps its
backbone features in a `FeatureCache` bounded in bytes (`cache_mb`), visits the pairs in an order that
reuses the cache (`pair_order.cache_order`; the cache evicts the image needed farthest ahead in it), runs
the pair stage `batch` pairs at a time (one call of `Matcher.match_features_batch` per group of equal
buckets; more than 1 pays on a GPU), and writes every pair to the `MatchStore` as it finishes, its keypoints
in each image's stored frame (the matcher sees the images upright: `io.images`). Pairs already in the store
are skipped, so a rerun continues.
An image that cannot be read or is too small is skipped with its reason (its pairs too); the run goes on.
A first SIGINT (Ctrl-C) or SIGTERM stops it after the pairs in flight (`MatchingStopped`,
through `utils.stop.StopOnSignal`).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from topicfm_jax.sfm.io.images import frame_of, read_gray
from topicfm_jax.sfm.matching.store import MatchStore
from topicfm_jax.sfm.pairs.lists import Pair, pair_images
from topicfm_jax.sfm.pairs.order import UseSchedule, cache_order
from topicfm_jax.utils.lru import BoundedCache
from topicfm_jax.utils.orientation import ImageFrame
from topicfm_jax.utils.stop import StopOnSignal

log = logging.getLogger(__name__)

DEFAULT_CACHE_MB = 2048  # device memory for cached features (a 640x480 image of `lite` holds ~22 MB)
GPU_BATCH = 8  # pairs per pair-stage call off the CPU (on the CPU pairs go one at a time: no gain from more)


def default_batch() -> int:
    """Pairs per pair-stage call for the running backend: 1 on the CPU, GPU_BATCH elsewhere."""
    import jax

    return 1 if jax.default_backend() == "cpu" else GPU_BATCH


class MatchingStopped(KeyboardInterrupt):
    """Matching stopped on a signal between pairs: `done` of `total` pairs in `store` (finished ones kept).

    A KeyboardInterrupt, so that code which handles Ctrl-C handles it, and uncaught it ends a program alike.
    """

    def __init__(self, signame: str, done: int, total: int, store):
        self.signame, self.done, self.total, self.store = signame, done, total, store
        super().__init__(f"stopped by {signame}: {done} of {total} pairs are matched and kept in {store}; run the "
                         "same command again to continue")


class FeatureCache(BoundedCache):
    """Image features, at most `max_bytes` in all (at least two kept, the image just put among them).

    Over the bound, it evicts the image whose `next_use(name)` is farthest (Belady's rule: `match_pairs`
    passes the pair order's `UseSchedule.next_use`, never-needed-again images first), least recently
    used first among equals; without `next_use`, the least recently used (`utils.lru.BoundedCache`). Counts
    hits and misses.
    """

    def __init__(self, max_bytes: int, next_use=None):
        super().__init__(max_bytes=max_bytes, keep=2, next_use=next_use)

    def lookup(self, name: str):
        """The features of `name` (a hit), or None (a miss): what `match_pairs` asks before extracting."""
        return self.get(name)

    def capacity(self, item_bytes: int) -> int:
        """How many images of `item_bytes` the bound holds (at least 2)."""
        return max(2, self.max_bytes // max(1, int(item_bytes)))


@dataclasses.dataclass
class MatchingStats:
    """What a `match_pairs` run did. extracted: backbone passes (images); skipped_images: {name: reason}.

    The feature cache: cache_images (how many images the order was made for), cache_hits and cache_misses
    (look-ups of an image's features; a miss runs the backbone), images_extracted (distinct images),
    passes_per_image (extracted / images_extracted) and max_passes_per_image.
    """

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
    cache_images: int = 0
    cache_hits: int = 0
    cache_misses: int = 0
    images_extracted: int = 0
    passes_per_image: float = 0.0
    max_passes_per_image: int = 0
    skipped_images: dict[str, str] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def match_pairs(matcher, image_dir: str | Path, pairs: list[Pair], store: MatchStore, *,
                cache_mb: float = DEFAULT_CACHE_MB, batch: int | None = None, progress: bool = True,
                desc: str = "matching", cache: FeatureCache | None = None) -> MatchingStats:
    """Match `pairs` of images in `image_dir` with `matcher` (a `Matcher`) into `store` (see the module doc).

    Keypoints go to the store in pixels of the original images. batch None: `default_batch()`. cache: a
    `FeatureCache` already holding some images' features (e.g. those a retrieval extracted), used instead
    of a new one of `cache_mb`. Returns `MatchingStats`.
    """
    from topicfm_jax.utils.images import ImageReadError, InputError

    t_start = time.perf_counter()
    batch = default_batch() if batch is None else max(1, int(batch))
    image_dir = Path(image_dir)
    stats = MatchingStats(pairs_total=len(pairs))
    todo = [p for p in pairs if not store.has(*p)]
    stats.pairs_done_before = len(pairs) - len(todo)
    schedule = UseSchedule([])
    if cache is None:
        cache = FeatureCache(int(cache_mb * 2**20))
    cache.next_use = lambda n: schedule.next_use(n)
    bad: dict[str, str] = {}
    passes: Counter[str] = Counter()
    frames: dict[str, ImageFrame] = {}

    def frame(name: str) -> ImageFrame:
        if name not in frames:
            frames[name] = frame_of(image_dir, name)
        return frames[name]

    def features(name: str):
        if name in bad:
            return None
        feats = cache.lookup(name)
        if feats is not None:
            return feats
        t = time.perf_counter()
        try:
            feats = matcher.extract(read_gray(image_dir, name), name)
        except (ImageReadError, InputError) as e:
            bad[name] = str(e)
            log.warning("skip image %s: %s", name, e)
            return None
        stats.extract_seconds += time.perf_counter() - t
        stats.extracted += 1
        passes[name] += 1
        cache.put(name, feats)
        return feats

    with StopOnSignal("the pairs in flight") as stop:  # a first Ctrl-C / SIGTERM: stop after the pairs in flight
        if todo:  # the order needs the size of one image's features
            first = next((n for n in pair_images(todo) if features(n) is not None), None)
            if first is not None:
                stats.cache_images = cache.capacity(cache.items[first].nbytes)
                todo = cache_order(todo, stats.cache_images, start=first)
                schedule = UseSchedule(todo)
        bar = tqdm(total=len(todo), desc=desc, unit="pair", disable=not progress, file=sys.stderr)
        for lo in range(0, len(todo), batch):
            chunk = todo[lo:lo + batch]
            ready = []
            for i, (a, b) in enumerate(chunk, lo):
                schedule.advance(i)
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
                for ((a, b), _, _), r in zip(items, results):  # matched upright, stored as the files are
                    store.write(a, b, frame(a).to_stored(r.keypoints0), frame(b).to_stored(r.keypoints1),
                                r.confidence)
                    stats.pairs_matched += 1
                    stats.matches += len(r)
            bar.update(len(chunk))
            if stop.requested:
                break
        bar.close()
    stats.skipped_images = bad
    stats.peak_cache_mb = cache.peak_bytes / 2**20
    stats.cache_hits, stats.cache_misses = cache.hits, cache.misses
    stats.images_extracted = len(passes)
    stats.passes_per_image = stats.extracted / max(1, len(passes))
    stats.max_passes_per_image = max(passes.values(), default=0)
    stats.seconds = time.perf_counter() - t_start
    if stop.requested:
        raise MatchingStopped(stop.requested, stats.pairs_done_before + stats.pairs_matched, len(pairs), store.path)
    return stats


__all__ = ["DEFAULT_CACHE_MB", "GPU_BATCH", "default_batch", "MatchingStopped", "FeatureCache", "MatchingStats",
           "match_pairs"]
