"""Tracks: the keypoints of all images that see one 3D point, from the index matches of all pairs.

A track is a connected component of the match graph (nodes: the keypoints of every image, edges: the
index matches of every pair), found with a union-find over the keypoints that takes the pairs one at
a time, so the matches of a scene never have to be in memory at once (`TrackBuilder`; `build_tracks`
runs it over an iterable of pairs). A component that holds two keypoints of one image is inconsistent
(no 3D point projects twice into one image); it is split: its edges, strongest match first, are joined
only while the two parts have no image in common (Kruskal's order with that constraint), which keeps the
most confident consistent parts. That second pass reads only the edges of inconsistent components.

`Tracks` stores observations (image index, keypoint index), sorted by track and then by image, with
each observation's weight (the summed confidence of its matches; the strongest observation of a track is
its reference in `refine`). Components of one keypoint (no match) are not tracks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable

import numpy as np

PairMatches = tuple[str, str, np.ndarray, np.ndarray]  # (name0, name1, index matches [L, 2], scores [L])


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Observations of every track of a scene (see the module doc).

    names: the images (an observation's `image` indexes it); image [O] int32, keypoint [O] int64 (into
    that image's keypoints), weight [O] float32; offsets [T + 1]: the observations of track t are
    offsets[t]:offsets[t + 1], sorted by image; split: components split because they held two
    keypoints of one image (before the split).
    """

    names: tuple[str, ...]
    image: np.ndarray
    keypoint: np.ndarray
    weight: np.ndarray
    offsets: np.ndarray
    split: int = 0

    @property
    def num_tracks(self) -> int:
        return len(self.offsets) - 1

    @property
    def num_observations(self) -> int:
        return len(self.image)

    @property
    def lengths(self) -> np.ndarray:
        """[T] observations per track."""
        return np.diff(self.offsets)

    @property
    def track_of(self) -> np.ndarray:
        """[O] the track of each observation."""
        return np.repeat(np.arange(self.num_tracks), self.lengths)

    def reference(self) -> np.ndarray:
        """[T] the observation (index into O) of largest weight in each track (the first on ties)."""
        if self.num_tracks == 0:
            return np.zeros(0, np.int64)
        t = self.track_of
        order = np.lexsort((np.arange(len(t)), -self.weight, t))  # per track: heaviest first
        return order[self.offsets[:-1]]

    def track(self, t: int) -> list[tuple[str, int]]:
        """[(image name, keypoint index)] of track t."""
        lo, hi = self.offsets[t], self.offsets[t + 1]
        return [(self.names[i], int(k)) for i, k in zip(self.image[lo:hi], self.keypoint[lo:hi])]

    def of_image(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(observation indices, their keypoint indices) of image `name`."""
        obs = np.flatnonzero(self.image == self.names.index(name))
        return obs, self.keypoint[obs]

    def to_dict(self) -> dict:
        """Summary numbers: tracks, observations, mean and max length, components split."""
        n = self.lengths
        return {"tracks": self.num_tracks, "observations": self.num_observations,
                "mean_length": float(n.mean()) if len(n) else 0.0, "max_length": int(n.max()) if len(n) else 0,
                "split_components": self.split}


class TrackBuilder:
    """Union-find over the keypoints of a scene, fed one pair at a time (`add`), then `finish`.

    counts: {image name: number of keypoints}. Memory: a few arrays of the scene's keypoint count.
    """

    def __init__(self, counts: dict[str, int]):
        self.names = tuple(counts)
        self.index = {n: i for i, n in enumerate(self.names)}
        sizes = np.asarray([int(counts[n]) for n in self.names], np.int64)
        self.start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        total = int(self.start[-1])
        self.parent = np.arange(total, dtype=np.int64)
        self.weight = np.zeros(total, np.float64)
        self.image = np.repeat(np.arange(len(self.names), dtype=np.int32), sizes)

    def nodes(self, name0: str, name1: str, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global node ids of index matches [L, 2] of (name0, name1)."""
        idx = np.asarray(idx, np.int64).reshape(-1, 2)
        return self.start[self.index[name0]] + idx[:, 0], self.start[self.index[name1]] + idx[:, 1]

    def find(self, x: np.ndarray) -> np.ndarray:
        """Roots of nodes x (the queried nodes are pointed at their roots)."""
        r = self.parent[x]
        while True:
            rr = self.parent[r]
            if np.array_equal(rr, r):
                break
            r = rr
        self.parent[x] = r
        return r

    def union(self, a: np.ndarray, b: np.ndarray) -> None:
        """Join the sets of a[i] and b[i] for every i (the smaller root becomes the root)."""
        while len(a):
            ra, rb = self.find(a), self.find(b)
            diff = ra != rb
            if not diff.any():
                return
            a, b, ra, rb = a[diff], b[diff], ra[diff], rb[diff]
            np.minimum.at(self.parent, np.maximum(ra, rb), np.minimum(ra, rb))

    def add(self, name0: str, name1: str, idx: np.ndarray, scores: np.ndarray) -> None:
        """One pair's index matches [L, 2] with their scores [L]."""
        a, b = self.nodes(name0, name1, idx)
        if len(a) == 0:
            return
        s = np.asarray(scores, np.float64).reshape(-1)
        np.add.at(self.weight, a, s)
        np.add.at(self.weight, b, s)
        self.union(a, b)

    def roots(self) -> np.ndarray:
        """[total] the root of every node."""
        return self.find(np.arange(len(self.parent)))

    def conflicted_roots(self, roots: np.ndarray) -> np.ndarray:
        """Roots of the components that hold two keypoints of one image (sorted)."""
        matched = np.flatnonzero(self.weight > 0)
        key = roots[matched] * len(self.names) + self.image[matched]
        uniq, count = np.unique(key, return_counts=True)
        return np.unique(uniq[count > 1] // len(self.names))

    def split(self, roots: np.ndarray, edges: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        """Rebuild the conflicted components from their edges [(a, b, score)] (see the module doc):
        strongest edge first, joined only when the two parts share no image. Updates `roots` in place."""
        if not edges:
            return
        a = np.concatenate([e[0] for e in edges])
        b = np.concatenate([e[1] for e in edges])
        s = np.concatenate([e[2] for e in edges])
        members = np.unique(np.concatenate([a, b]))
        roots[members] = members
        owner = {int(m): int(m) for m in members}
        images = {int(m): {int(self.image[m])} for m in members}
        nodes = {int(m): [int(m)] for m in members}
        for k in np.argsort(-s, kind="stable"):
            ra, rb = owner[int(a[k])], owner[int(b[k])]
            if ra == rb or images[ra] & images[rb]:
                continue
            if len(nodes[ra]) < len(nodes[rb]):
                ra, rb = rb, ra
            for m in nodes[rb]:
                owner[m] = ra
            nodes[ra] += nodes.pop(rb)
            images[ra] |= images.pop(rb)
        for r, ms in nodes.items():
            roots[np.asarray(ms, np.int64)] = r

    def tracks(self, roots: np.ndarray, split: int = 0) -> Tracks:
        """The Tracks of components of two or more matched keypoints."""
        matched = np.flatnonzero(self.weight > 0)
        r = roots[matched]
        _, comp, size = np.unique(r, return_inverse=True, return_counts=True)
        keep = size[comp] >= 2
        matched, comp = matched[keep], comp[keep]
        order = np.lexsort((self.image[matched], comp))
        matched, comp = matched[order], comp[order]
        _, first = np.unique(comp, return_index=True)
        offsets = np.append(first, len(comp)).astype(np.int64)
        img = self.image[matched]
        return Tracks(self.names, img, matched - self.start[img], self.weight[matched].astype(np.float32), offsets,
                      split)


def build_tracks(counts: dict[str, int], pairs: Callable[[], Iterable[PairMatches]]) -> Tracks:
    """Tracks of a scene: counts {image: number of keypoints}; `pairs()` yields (name0, name1, index
    matches [L, 2], scores [L]) for every pair, and is called a second time when some components must be
    split (then only their edges are kept)."""
    tb = TrackBuilder(counts)
    for name0, name1, idx, s in pairs():
        tb.add(name0, name1, idx, s)
    roots = tb.roots()
    bad = tb.conflicted_roots(roots)
    if len(bad):
        edges = []
        for name0, name1, idx, s in pairs():
            a, b = tb.nodes(name0, name1, idx)
            sel = np.isin(roots[a], bad)
            if sel.any():
                edges.append((a[sel], b[sel], np.asarray(s, np.float64).reshape(-1)[sel]))
        tb.split(roots, edges)
    return tb.tracks(roots, split=len(bad))


def scene_tracks(sk) -> Tracks:
    """Tracks of a `keypoints.SceneKeypoints` (its index matches and match scores)."""
    counts = {n: len(k) for n, k in sk.keypoints.items()}

    def pairs():
        for (a, b), m in sk.matches.items():
            yield a, b, m, sk.match_scores[(a, b)]

    return build_tracks(counts, pairs)


__all__ = ["PairMatches", "Tracks", "TrackBuilder", "build_tracks", "scene_tracks"]
