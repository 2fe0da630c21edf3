"""Ranking by global descriptors: each image's K most similar images of a collection, in chunks of rows so that
10,000 images rank in seconds and memory stays a chunk's (`CHUNK` x N similarities).

Before the dot products the descriptors are centred on the collection's mean and L2-normalised again: what
every image of a collection shares (the sky of an outdoor set, the average topic histogram) then counts for
nothing, and what sets images apart counts fully.
"""

from __future__ import annotations

import numpy as np

from topicfm_jax.sfm.pairs.lists import Pair

CHUNK = 1024  # rows of the similarity computed at once


def centred(desc: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """desc [N, D] minus `mean` (default: their own mean), L2-normalised per row."""
    x = np.asarray(desc, np.float32)
    x = x - (x.mean(axis=0) if mean is None else mean)
    return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)


def top_k(query: np.ndarray, db: np.ndarray, k: int, exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(indices [Q, k'] into db, similarities [Q, k']) of each query's k most similar db rows, most similar first
    (k' = min(k, available)); exclude_self: query row i is db row i and is not its own neighbour."""
    n = len(db)
    k = max(0, min(int(k), n - (1 if exclude_self else 0)))
    idx = np.zeros((len(query), k), np.int64)
    sim = np.zeros((len(query), k), np.float32)
    if k == 0:
        return idx, sim
    for lo in range(0, len(query), CHUNK):
        s = query[lo:lo + CHUNK] @ db.T  # [c, N]
        if exclude_self:
            rows = np.arange(len(s))
            s[rows, lo + rows] = -np.inf
        part = np.argpartition(-s, k - 1, axis=1)[:, :k]
        ps = np.take_along_axis(s, part, 1)
        order = np.argsort(-ps, axis=1, kind="stable")
        idx[lo:lo + CHUNK] = np.take_along_axis(part, order, 1)
        sim[lo:lo + CHUNK] = np.take_along_axis(ps, order, 1)
    return idx, sim


def retrieval_pairs(names: list[str], desc: np.ndarray, k: int) -> list[Pair]:
    """Each image with its k most similar others (centred descriptors), as unordered pairs once each, in the
    order they are found (image by image): what `reconstruct --retrieval K` matches."""
    idx, _ = top_k(*(2 * (centred(desc),)), k, exclude_self=True)
    seen, pairs = set(), []
    for i, row in enumerate(idx):
        for j in row:
            key = (min(i, int(j)), max(i, int(j)))
            if key not in seen:
                seen.add(key)
                pairs.append((names[key[0]], names[key[1]]))
    return pairs


def query_pairs(query_names: list[str], query_desc: np.ndarray, db_names: list[str], db_desc: np.ndarray,
                k: int) -> list[Pair]:
    """Each query with its k most similar database images, (query, database image) per line as hloc's
    `pairs_from_retrieval` writes them (descriptors centred on the database's mean)."""
    mean = np.asarray(db_desc, np.float32).mean(axis=0)
    idx, _ = top_k(centred(query_desc, mean), centred(db_desc, mean), k)
    return [(q, db_names[int(j)]) for q, row in zip(query_names, idx) for j in row]


__all__ = ["CHUNK", "centred", "top_k", "retrieval_pairs", "query_pairs"]
