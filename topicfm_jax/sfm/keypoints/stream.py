"""The keypoint merge of `keypoints.scene_keypoints`, image by image over the raw-match store: the same
keypoints and index matches, bit for bit, without holding the raw matches of the scene.

The images are visited in reverse Cuthill-McKee order of the pair graph (`pair_order.graph_order`), which
keeps the partners of an image close to it in the order. For each image, the raw keypoints on its side
of every pair it is in are read from the store and pooled in the order of the pair list, as
`scene_keypoints` pools them (so `merge_points` sums the same floats in the same order), and merged; the
merged keypoints go to the sinks at once. Each pair then holds that image's assignment of its raw
keypoints to the merged ones. A pair whose other image came earlier is finished there and then (`one_to_one`
on both assignments, the index matches to the sinks); otherwise the assignment waits (`Pending`: int32 in
memory up to `pending_mb`, then appended to a temporary HDF5 file beside the outputs).

So each pair is read twice (once per image), and memory holds one image's share (the raw keypoints of its
pairs on its side and their assignments, and the merged keypoints) plus the assignments that wait, which
the graph order keeps to the pairs that straddle the walk's front (for a street of 6,697 images with 20
pairs each, under 1% of the pairs; `MergeStats.peak_pending_mb`).

Sinks are objects with `image(name, keypoints [M, 2] float32, scores [M] float32)`, called once per image
as it is merged, and `pair(pair, index matches [L, 2] int64, scores [L] float32)`, called once per pair
as it is finished (both images merged: not in the pair list's order). `SceneCollector` keeps them all and
gives the `SceneKeypoints` of `scene_keypoints`, in its order (what the track refinement works on).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.keypoints.merge import SceneKeypoints, merge_points, one_to_one
from topicfm_jax.sfm.pairs.lists import Pair, pair_images
from topicfm_jax.sfm.pairs.order import graph_order

DEFAULT_PENDING_MB = 512.0  # waiting assignments kept in memory before they go to the spill file


class Pending:
    """The assignments of (pair, side) that wait for the pair's other image: int32 arrays in memory up to
    `max_bytes`, then all of those in memory appended to one resizable dataset of an HDF5 file at
    `spill_path` (made on the first spill, deleted by `close`)."""

    def __init__(self, max_bytes: int, spill_path: str | Path):
        self.max_bytes = int(max_bytes)
        self.spill_path = Path(spill_path)
        self.memory: dict[tuple, np.ndarray] = {}
        self.spilled: dict[tuple, tuple[int, int]] = {}  # key -> (offset, length) in the file
        self.bytes = 0
        self.peak_bytes = 0
        self.spilled_bytes = 0
        self.file = None

    def put(self, key: tuple, assignment: np.ndarray) -> None:
        a = np.asarray(assignment, np.int32)
        self.memory[key] = a
        self.bytes += a.nbytes
        self.peak_bytes = max(self.peak_bytes, self.bytes)
        if self.bytes > self.max_bytes:
            self.spill()

    def spill(self) -> None:
        import h5py

        if not self.memory:
            return
        if self.file is None:
            self.spill_path.parent.mkdir(parents=True, exist_ok=True)
            self.file = h5py.File(self.spill_path, "w")
            self.file.create_dataset("a", shape=(0,), maxshape=(None,), dtype=np.int32, chunks=(1 << 16,))
        ds = self.file["a"]
        start = ds.shape[0]
        block = np.concatenate(list(self.memory.values()))
        ds.resize((start + len(block),))
        ds[start:] = block
        for key, a in self.memory.items():
            self.spilled[key] = (start, len(a))
            start += len(a)
        self.spilled_bytes += block.nbytes
        self.memory.clear()
        self.bytes = 0

    def pop(self, key: tuple) -> np.ndarray:
        """The assignment of `key` as int64 (and forget it)."""
        if key in self.memory:
            a = self.memory.pop(key)
            self.bytes -= a.nbytes
            return a.astype(np.int64)
        lo, n = self.spilled.pop(key)
        return np.asarray(self.file["a"][lo:lo + n], np.int64)

    def __len__(self) -> int:
        return len(self.memory) + len(self.spilled)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
        self.spill_path.unlink(missing_ok=True)


@dataclasses.dataclass
class MergeStats:
    """What `stream_keypoints` did: images and pairs, raw keypoint observations pooled and keypoints merged,
    seconds reading the store and merging (the sinks' time is theirs), the largest image's share (raw
    observations), and the waiting assignments: most at once (pairs, MB in memory) and spilled to disk."""

    images: int = 0
    pairs: int = 0
    raw_observations: int = 0
    merged: int = 0
    read_seconds: float = 0.0
    merge_seconds: float = 0.0
    largest_share: int = 0
    peak_pending_pairs: int = 0
    peak_pending_mb: float = 0.0
    spilled_mb: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def merge_order(pairs: list[Pair]) -> list[str]:
    """The images of `pairs` in the order the merge visits them (reverse Cuthill-McKee of the pair graph)."""
    return graph_order(pairs) if pairs else []


def stream_keypoints(store, pairs: list[Pair], radius: float, sinks, position: str = "mean", min_score: float = 0.0,
                     pending_mb: float = DEFAULT_PENDING_MB, spill_path: str | Path = ".merge_pending.h5",
                     order: list[str] | None = None) -> MergeStats:
    """The merge of `scene_keypoints` over the pairs of `store` (a `store.MatchStore`; `pairs`: pairs it
    holds, in the order `scene_keypoints` would get them), each image and each pair handed to every sink
    as it comes out (see the module doc). order: the images' order (default `merge_order`)."""
    pairs = [tuple(p) for p in pairs]
    order = merge_order(pairs) if order is None else list(order)
    uses: dict[str, list[tuple[int, int]]] = {n: [] for n in order}  # image -> [(pair index, side)], pair order
    for k, pair in enumerate(pairs):
        for side, name in enumerate(pair):
            uses[name].append((k, side))
    stats = MergeStats(images=len(order), pairs=len(pairs))
    done: set[str] = set()
    pending = Pending(int(pending_mb * 2**20), spill_path)
    try:
        for name in order:
            t0 = time.perf_counter()
            pts, scores = [], []
            for k, side in uses[name]:
                kp, s = store.read_side(*pairs[k], side)
                s = np.asarray(s, np.float32).reshape(-1)
                sel = s >= min_score
                pts.append(np.asarray(kp)[sel])
                scores.append(s[sel])
            t1 = time.perf_counter()
            share = sum(len(x) for x in pts)
            centres, w, a = merge_points(np.concatenate(pts) if pts else np.zeros((0, 2)),
                                         np.concatenate(scores) if scores else np.zeros(0), radius, position)
            finished, lo = [], 0
            for (k, side), s in zip(uses[name], scores):
                mine, lo = a[lo:lo + len(s)], lo + len(s)
                if pairs[k][1 - side] in done:
                    theirs = pending.pop((k, 1 - side))
                    i0, i1 = (mine, theirs) if side == 0 else (theirs, mine)
                    keep = one_to_one(i0, i1, s)
                    finished.append((pairs[k], np.stack([i0[keep], i1[keep]], -1).astype(np.int64).reshape(-1, 2),
                                     s[keep]))
                else:
                    pending.put((k, side), mine)
            done.add(name)
            stats.read_seconds += t1 - t0
            stats.merge_seconds += time.perf_counter() - t1
            stats.raw_observations += share
            stats.merged += len(centres)
            stats.largest_share = max(stats.largest_share, share)
            stats.peak_pending_pairs = max(stats.peak_pending_pairs, len(pending))
            for sink in sinks:
                sink.image(name, centres, w)
            for pair, m, s in finished:
                for sink in sinks:
                    sink.pair(pair, m, s)
    finally:
        stats.peak_pending_mb = pending.peak_bytes / 2**20
        stats.spilled_mb = pending.spilled_bytes / 2**20
        pending.close()
    return stats


class SceneCollector:
    """A sink that keeps every image and pair: `scene(pairs)` is then the `SceneKeypoints` that
    `scene_keypoints` gives for the same raw matches (keypoints in the order of the images' first pair,
    matches in the pairs' order)."""

    def __init__(self):
        self.keypoints: dict[str, np.ndarray] = {}
        self.scores: dict[str, np.ndarray] = {}
        self.matches: dict[Pair, np.ndarray] = {}
        self.match_scores: dict[Pair, np.ndarray] = {}

    def image(self, name: str, keypoints: np.ndarray, scores: np.ndarray) -> None:
        self.keypoints[name], self.scores[name] = keypoints, scores

    def pair(self, pair: Pair, matches: np.ndarray, scores: np.ndarray) -> None:
        self.matches[pair], self.match_scores[pair] = matches, scores

    def scene(self, pairs: list[Pair], raw_keypoints: int = 0) -> SceneKeypoints:
        names = pair_images(pairs)
        pairs = [tuple(p) for p in pairs]
        return SceneKeypoints({n: self.keypoints[n] for n in names}, {n: self.scores[n] for n in names},
                              {p: self.matches[p] for p in pairs}, {p: self.match_scores[p] for p in pairs},
                              raw_keypoints=raw_keypoints)


class TimedSink:
    """Passes images and pairs on to `sink`, adding up the seconds that takes (`seconds`)."""

    def __init__(self, sink):
        self.sink = sink
        self.seconds = 0.0

    def image(self, *args) -> None:
        t = time.perf_counter()
        self.sink.image(*args)
        self.seconds += time.perf_counter() - t

    def pair(self, *args) -> None:
        t = time.perf_counter()
        self.sink.pair(*args)
        self.seconds += time.perf_counter() - t


def replay(sk: SceneKeypoints, sinks) -> None:
    """Hand the images, then the pairs, of scene keypoints held in memory to every sink."""
    for name, kp in sk.keypoints.items():
        for sink in sinks:
            sink.image(name, kp, sk.scores[name])
    for pair, m in sk.matches.items():
        for sink in sinks:
            sink.pair(pair, m, sk.match_scores[pair])


def streamed_scene_keypoints(store, pairs: list[Pair], radius: float, position: str = "mean", min_score: float = 0.0,
                             **kw) -> tuple[SceneKeypoints, MergeStats]:
    """`scene_keypoints` of the pairs of `store`, through `stream_keypoints` -> (scene keypoints, statistics)."""
    collector = SceneCollector()
    stats = stream_keypoints(store, pairs, radius, [collector], position, min_score, **kw)
    return collector.scene(pairs, stats.raw_observations), stats


@dataclasses.dataclass
class StreamedMerge:
    """The keypoint merge read from the raw-match store image by image, as a source of `mapping.build_model`:
    calling it with the sinks hands them every image and pair as they come out (`stream_keypoints`)."""

    store: object  # a matching.store.MatchStore
    pairs: list[Pair]  # the pairs the store holds, in the order of the pair list
    radius: float
    position: str = "mean"
    min_score: float = 0.0
    spill_path: Path = Path(".merge_pending.h5")

    def __call__(self, sinks) -> MergeStats:
        return stream_keypoints(self.store, self.pairs, self.radius, sinks, self.position, self.min_score,
                                spill_path=self.spill_path)

    def in_memory(self) -> tuple[SceneKeypoints, MergeStats]:
        """The same merge collected into scene keypoints (`streamed_scene_keypoints`)."""
        return streamed_scene_keypoints(self.store, self.pairs, self.radius, self.position, self.min_score,
                                        spill_path=self.spill_path)


__all__ = ["DEFAULT_PENDING_MB", "Pending", "MergeStats", "merge_order", "stream_keypoints", "SceneCollector",
           "TimedSink", "replay", "streamed_scene_keypoints", "StreamedMerge"]
