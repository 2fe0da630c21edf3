"""One keypoint set per image from the matches of many pairs, and index matches between those keypoints.

A detector-free matcher gives each pair its own keypoints. SfM needs keypoints shared across pairs, so
that a 3D point is seen as one keypoint per image (a track). Per image, every keypoint of every pair
the image is in is pooled; identical positions become one keypoint (with AAAI-23 TopicFM, the keypoints
of image0 are the centres of its coarse grid, the same in every pair), and with `radius` > 0 keypoints
closer than `radius` pixels are merged into one (the paper follows Patch2Pix: 2 px), greedily from the
strongest (the summed confidence of the matches it takes part in). The merged keypoint sits at the
confidence-weighted mean of its members (`position="mean"`) or at its strongest member ("seed").

Each pair's matches are then index pairs into those keypoints; duplicates collapse, and each keypoint
keeps its most confident match in each direction (one-to-one, as hloc's `matches0` and COLMAP expect).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from topicfm_jax.sfm.pairs.lists import Pair

POSITIONS = ("mean", "seed")


def greedy_clusters(points: np.ndarray, weights: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The greedy clustering of `merge_points` on distinct points [K, 2] -> (cluster [K], seeds [M]).

    Strongest first (stable on ties), every point not yet in a cluster seeds one, which takes every point
    within `radius` of it that is in none; clusters are numbered in the order their seeds come. Points
    with no other within `radius` can only seed their own cluster, so the point-by-point walk runs over
    the others only (the pairs within `radius` from one `cKDTree.query_pairs`)."""
    n = len(points)
    order = np.argsort(-np.asarray(weights), kind="stable")
    owner = np.arange(n, dtype=np.int64)  # each point's seed; a point alone is its own
    close = cKDTree(points).query_pairs(radius, output_type="ndarray")
    if len(close):
        a = np.concatenate([close[:, 0], close[:, 1]])
        b = np.concatenate([close[:, 1], close[:, 0]])
        by_a = np.argsort(a, kind="stable")
        a, b = a[by_a], b[by_a]
        start = np.searchsorted(a, np.arange(n + 1))
        linked = np.zeros(n, bool)
        linked[a] = True
        owner[linked] = -1
        for k in order[linked[order]].tolist():
            if owner[k] >= 0:
                continue
            owner[k] = k
            near = b[start[k]:start[k + 1]]
            owner[near[owner[near] < 0]] = k
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    seeds = np.flatnonzero(owner == np.arange(n))
    seeds = seeds[np.argsort(rank[seeds])]
    number = np.empty(n, np.int64)
    number[seeds] = np.arange(len(seeds))
    return number[owner], seeds


def merge_points(points: np.ndarray, weights: np.ndarray, radius: float, position: str = "mean"):
    """Cluster points [K, 2] with weights [K]: (centres [M, 2] float32, weights [M], assignment [K] int64).

    Equal points always merge; with radius > 0 every point within `radius` of a stronger unassigned
    point joins it (greedy, strongest first: no cluster is wider than `radius` around its seed).
    """
    if position not in POSITIONS:
        raise ValueError(f"position must be one of {POSITIONS}, got {position!r}")
    points = np.asarray(points, np.float64).reshape(-1, 2)
    weights = np.asarray(weights, np.float64).reshape(-1)
    if len(points) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    uniq, inv = np.unique(points, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    w = np.bincount(inv, weights, minlength=len(uniq))
    if radius <= 0:
        return uniq.astype(np.float32), w.astype(np.float32), inv.astype(np.int64)
    cluster, seeds = greedy_clusters(uniq, w, radius)
    n = len(seeds)
    wc = np.bincount(cluster, w, minlength=n)
    if position == "seed":
        centres = uniq[seeds]
    else:
        centres = np.stack([np.bincount(cluster, w * uniq[:, d], minlength=n) for d in (0, 1)], -1) / wc[:, None]
    return centres.astype(np.float32), wc.astype(np.float32), cluster[inv]


def one_to_one(idx0: np.ndarray, idx1: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices of the matches kept: the most confident per keypoint of image0, then per keypoint of image1."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    _, first0 = np.unique(idx0[order], return_index=True)
    keep = order[np.sort(first0)]
    _, first1 = np.unique(idx1[keep], return_index=True)
    return np.sort(keep[np.sort(first1)])


def assign_to_keypoints(points: np.ndarray, keypoints: np.ndarray, radius: float,
                        tree: cKDTree | None = None) -> np.ndarray:
    """For each point [K, 2] the index of the nearest of `keypoints` [M, 2] within `radius` px, else -1.

    radius 0 still accepts positions equal to float32 rounding (1e-3 px). tree: `cKDTree` of the keypoints
    (float64), when already made."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if len(points) == 0 or len(keypoints) == 0:
        return np.full(len(points), -1, np.int64)
    r = max(float(radius), 1e-3)
    tree = cKDTree(np.asarray(keypoints, np.float64)) if tree is None else tree
    dist, idx = tree.query(points, distance_upper_bound=r * (1 + 1e-9))
    return np.where(np.isfinite(dist) & (dist <= r), idx, -1).astype(np.int64)


@dataclasses.dataclass
class SceneKeypoints:
    """Keypoints per image and index matches per pair (`scene_keypoints`).

    keypoints {name: [M, 2] float32}, scores {name: [M]} (summed match confidence), matches
    {pair: [L, 2] int64} into the two images' keypoints, match_scores {pair: [L] float32};
    raw_keypoints: keypoint observations before merging (two per raw match).
    """

    keypoints: dict[str, np.ndarray]
    scores: dict[str, np.ndarray]
    matches: dict[Pair, np.ndarray]
    match_scores: dict[Pair, np.ndarray]
    raw_keypoints: int = 0

    @property
    def num_keypoints(self) -> int:
        return int(sum(len(k) for k in self.keypoints.values()))


def scene_keypoints(raw: dict[Pair, tuple[np.ndarray, np.ndarray, np.ndarray]], radius: float,
                    position: str = "mean", min_score: float = 0.0) -> SceneKeypoints:
    """Raw matches {(name0, name1): (keypoints0 [N, 2], keypoints1 [N, 2], scores [N])} -> SceneKeypoints.

    Matches with a score below `min_score` are left out. See the module doc for the merge.
    """
    per_image: dict[str, list] = {}
    kept = {}
    for pair, (k0, k1, s) in raw.items():
        s = np.asarray(s, np.float32).reshape(-1)
        sel = s >= min_score
        kept[pair] = (np.asarray(k0)[sel], np.asarray(k1)[sel], s[sel])
        for side, name in enumerate(pair):
            per_image.setdefault(name, []).append((pair, side))
    keypoints, scores, assign = {}, {}, {}
    n_raw = 0
    for name, uses in per_image.items():
        pts = [kept[p][side] for p, side in uses]
        ws = [kept[p][2] for p, _ in uses]
        n_raw += sum(len(x) for x in pts)
        centres, w, a = merge_points(np.concatenate(pts) if pts else np.zeros((0, 2)),
                                     np.concatenate(ws) if ws else np.zeros(0), radius, position)
        keypoints[name], scores[name] = centres, w
        offsets = np.cumsum([0] + [len(x) for x in pts])
        for (p, side), lo, hi in zip(uses, offsets[:-1], offsets[1:]):
            assign[(p, side)] = a[lo:hi]
    matches, match_scores = {}, {}
    for pair, (_, _, s) in kept.items():
        i0, i1 = assign[(pair, 0)], assign[(pair, 1)]
        keep = one_to_one(i0, i1, s)
        matches[pair] = np.stack([i0[keep], i1[keep]], -1).astype(np.int64).reshape(-1, 2)
        match_scores[pair] = s[keep]
    return SceneKeypoints(keypoints, scores, matches, match_scores, raw_keypoints=n_raw)


__all__ = ["POSITIONS", "greedy_clusters", "merge_points", "one_to_one", "assign_to_keypoints", "SceneKeypoints",
           "scene_keypoints"]
