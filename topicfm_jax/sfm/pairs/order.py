"""The order in which to match pairs so that a feature cache holding few images runs the backbone few times.

A pair graph from retrieval (each image with its ~20 most covisible ones, as hloc's `pairs-db-covis20.txt`)
is sparse and local: an image shares pairs with its neighbours only. `cache_order` walks it greedily: next
comes the image that is not cached and has the most pairs left with the cached ones (fewest pairs with
uncached images on ties, then the earlier in a reverse Cuthill-McKee order of the graph, which keeps the
walk along a street or across a square instead of jumping); its pairs with the cached images follow,
oldest cached partner first. The walk models a least-recently-used cache of `capacity` images.

The cache that reads the order (`matching.FeatureCache` with `UseSchedule.next_use`) evicts the image
needed farthest ahead (Belady's rule, exact since the order is known). Measured through `match_pairs`
with 500 images paired with their 20 nearest (about 5,200 pairs) and a cache of 16 images: along a
street 1.06 backbone passes per image, on a square 1.62 (an LRU cache on the same order: 1.34 and 1.85;
the earlier greedy order, pairs with both images cached first, with an LRU cache: 2.24 and 5.55).
74,000 pairs (6,697 images) are ordered in under a second.
"""

from __future__ import annotations

import heapq
import itertools
from collections import OrderedDict, defaultdict, deque

from topicfm_jax.sfm.errors import SfmInputError

Pair = tuple[str, str]


def graph_order(pairs: list[Pair]) -> list[str]:
    """The images of `pairs` in reverse Cuthill-McKee order of their graph (neighbours close in the list)."""
    import numpy as np
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    names = list(dict.fromkeys(n for p in pairs for n in p))
    index = {n: i for i, n in enumerate(names)}
    rows = np.array([index[a] for a, _ in pairs], np.int64)
    cols = np.array([index[b] for _, b in pairs], np.int64)
    m = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names))).tocsr()
    return [names[i] for i in reverse_cuthill_mckee((m + m.T).tocsr(), symmetric_mode=True)]


def cache_order(pairs: list[Pair], capacity: int, start: str | None = None) -> list[Pair]:
    """`pairs` reordered so that a cache of `capacity` images (>= 2) extracts few images again (module doc).

    start: an image to begin with (one already extracted). Self-pairs are left out; each pair keeps its
    own order of the two images. Runs in about O(pairs log pairs + backbone passes x capacity).
    """
    if capacity < 2:
        raise SfmInputError(f"the feature cache must hold at least 2 images, got {capacity}")
    left = [p for p in pairs if p[0] != p[1]]
    if not left:
        return []
    walk = graph_order(left)
    pos = {n: i for i, n in enumerate(walk)}
    pending: dict[str, dict[str, int]] = defaultdict(dict)  # image -> {partner: index in left} of pairs left
    for k, (a, b) in enumerate(left):
        pending[a][b] = k
        pending[b][a] = k
    cache: OrderedDict[str, None] = OrderedDict()  # least recently used first
    stamp: dict[str, int] = {}  # image -> when it was last used
    clock = itertools.count()
    gain: dict[str, int] = defaultdict(int)  # uncached image -> its pairs left with cached images (> 0)
    heap: list = []
    order: list[Pair] = []
    nxt = 0

    def key(n: str) -> tuple:
        return -gain[n], len(pending[n]) - gain[n], pos[n]

    def touch(n: str) -> None:
        stamp[n] = next(clock)
        if n in cache:
            cache.move_to_end(n)
            return
        cache[n] = None
        gain.pop(n, None)
        for p in pending[n]:
            if p not in cache:
                gain[p] += 1
                heapq.heappush(heap, (*key(p), p))
        while len(cache) > capacity:
            gone, _ = cache.popitem(last=False)
            for p in pending[gone]:
                if p in cache:
                    gain[gone] += 1
                else:
                    gain[p] -= 1
                    if gain[p]:
                        heapq.heappush(heap, (*key(p), p))
                    else:
                        del gain[p]
            if gain[gone]:
                heapq.heappush(heap, (*key(gone), gone))
            else:
                del gain[gone]

    first = start if start in pending else None
    while len(order) < len(left):
        x, first = first, None
        while x is None and heap:  # the best uncached image (stale heap entries skipped)
            *k, n = heapq.heappop(heap)
            if n not in cache and gain.get(n, 0) and tuple(k) == key(n):
                x = n
        if x is None:  # nothing left touches the cache: the next image of the walk with pairs left
            while not pending[walk[nxt]]:
                nxt += 1
            x = walk[nxt]
            if x in cache:  # cached, its partners not: one of them comes next (always progress)
                x = next(iter(pending[x]))
        partners = sorted((p for p in pending[x] if p in cache), key=stamp.__getitem__)
        if not partners:
            touch(x)
        for p in partners:
            k = pending[x].pop(p)
            del pending[p][x]
            order.append(left[k])
            touch(left[k][0])
            touch(left[k][1])
    return order


class UseSchedule:
    """When each image is used in a pair order: `next_use(name)` is the index of the next pair at or after
    the current one (`advance(i)`) that uses it, or infinity. Images appear in a pair in its order."""

    def __init__(self, order: list[Pair]):
        self.uses: dict[str, deque[int]] = defaultdict(deque)
        for i, (a, b) in enumerate(order):
            self.uses[a].append(i)
            self.uses[b].append(i)
        self.now = 0

    def advance(self, index: int) -> None:
        self.now = index

    def next_use(self, name: str) -> float:
        q = self.uses.get(name)
        while q and q[0] < self.now:
            q.popleft()
        return q[0] if q else float("inf")


__all__ = ["graph_order", "cache_order", "UseSchedule"]
