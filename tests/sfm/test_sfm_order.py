"""The pair order at retrieval scale: a feature cache far smaller than the scene still runs the backbone
about once per image, measured through `match_pairs` (its real cache and statistics) with a stand-in
matcher whose features are 1,000 bytes, so that the cache's bound counts images."""

import numpy as np
import pytest
from sfm_stand_in import ITEM, Features, StandIn, Store

import topicfm_jax.sfm.matching.pair_matching as matching
from topicfm_jax.sfm.matching.pair_matching import FeatureCache, match_pairs
from topicfm_jax.sfm.pairs.order import UseSchedule, cache_order, graph_order


def nearest_pairs(points: np.ndarray, k: int, rng) -> list[tuple[str, str]]:
    """Each image paired with its k nearest (as retrieval gives), the union without duplicates, shuffled;
    names shuffled too, so that neither the names nor the input order follow the street."""
    names = [f"db/{i:05d}.jpg" for i in rng.permutation(len(points))]
    pairs = set()
    for i, p in enumerate(points):
        d = np.linalg.norm(points - p, axis=1)
        for j in np.argsort(d)[1:k + 1]:
            pairs.add((names[i], names[j]) if (i + j) % 2 else (names[j], names[i]))
    unique = {frozenset(p): p for p in sorted(pairs)}
    out = list(unique.values())
    return [out[i] for i in rng.permutation(len(out))]


def street(n, rng):
    return np.cumsum(rng.uniform(0.5, 1.5, n))[:, None]  # images along a street, irregularly spaced


def square(n, rng):
    return rng.uniform(0, np.sqrt(n), (n, 2))  # images spread over a square


def run(pairs, cache_images, monkeypatch, batch=1):
    monkeypatch.setattr(matching, "read_gray", lambda folder, name: np.zeros((8, 8), np.uint8))
    matcher, store = StandIn(), Store()
    stats = match_pairs(matcher, "images", pairs, store, cache_mb=cache_images * ITEM / 2**20, batch=batch,
                        progress=False)
    return stats, matcher, store


@pytest.mark.parametrize("layout, cache_images, bound", [(street, 16, 1.1), (square, 24, 1.5)])
def test_retrieval_pairs_with_a_small_cache_run_the_backbone_about_once_per_image(monkeypatch, layout,
                                                                                   cache_images, bound):
    """500 images, each paired with its 20 nearest (about 5,200 pairs), a cache of 16 or 24 images. Measured:
    1.06 passes per image along the street, 1.43 on the square; the order that came before this one (pairs with
    both images cached first, an LRU cache) took 2.24 and 2.92 (so it fails both bounds), the shuffled input
    order 20.1 and 21.7."""
    rng = np.random.default_rng(0)
    pairs = nearest_pairs(layout(500, rng), 20, rng)
    stats, matcher, store = run(pairs, cache_images, monkeypatch)
    assert sorted(store.written) == sorted(pairs)  # every pair once, each in its own image order
    assert stats.pairs_matched == len(pairs) > 5000 and stats.cache_images == cache_images
    assert stats.images_extracted == 500 and stats.extracted == len(matcher.extracted)
    assert stats.passes_per_image == pytest.approx(stats.extracted / 500)
    assert stats.passes_per_image <= bound, stats
    assert stats.max_passes_per_image <= 6  # no image thrashes (measured: 5 on the street, 3 on the square)
    assert stats.cache_misses == stats.extracted and stats.cache_hits + stats.cache_misses == 2 * len(pairs) + 1
    # the shuffled input order through the same cache policy, for scale: many times more passes
    assert lru_passes(pairs, cache_images) > 8 * stats.extracted


def lru_passes(order, capacity):
    cache = FeatureCache(capacity * ITEM)
    n = 0
    for pair in order:
        for name in pair:
            if cache.lookup(name) is None:
                n += 1
                cache.put(name, Features())
    return n


def test_pairs_per_call_do_not_change_the_passes(monkeypatch):
    rng = np.random.default_rng(1)
    pairs = nearest_pairs(street(200, rng), 20, rng)
    one = run(pairs, 16, monkeypatch)[0]
    eight = run(pairs, 16, monkeypatch, batch=8)[0]
    assert one.extracted == eight.extracted and one.passes_per_image <= 1.2


def test_the_cache_evicts_the_image_needed_farthest_ahead():
    order = [("a", "b"), ("a", "c"), ("b", "c"), ("d", "b")]
    schedule = UseSchedule(order)
    schedule.advance(2)  # at pair 2, (b, c): a is never needed again, b and c now, d at pair 3
    assert [schedule.next_use(n) for n in "abcd"] == [float("inf"), 2, 2, 3]
    cache = FeatureCache(2 * ITEM + 1, next_use=schedule.next_use)  # room for two
    lru = FeatureCache(2 * ITEM + 1)
    for c in (cache, lru):
        for name in "bac":
            c.put(name, Features())
    assert set(cache.items) == {"b", "c"}  # a goes: never needed again
    assert set(lru.items) == {"a", "c"}  # without a schedule: the least recently used (b) goes
    assert cache.lookup("b") is not None and cache.lookup("a") is None and (cache.hits, cache.misses) == (1, 1)


def test_cache_order_starts_where_asked_and_keeps_components_together():
    pairs = [("a", "b"), ("b", "c"), ("x", "y"), ("y", "z"), ("c", "a")]
    order = cache_order(pairs, 2, start="y")
    assert sorted(order) == sorted(pairs) and "y" in order[0]
    comp = ["xyz".find(a) >= 0 for a, _ in order]
    assert comp == sorted(comp, reverse=True)  # one component after the other, not interleaved
    names = graph_order(pairs)
    assert sorted(names) == sorted("abcxyz")


def test_cache_order_keeps_every_pair_of_any_graph_and_cache():
    """Random graphs (sparse to complete, several components), caches from 2 images to the whole scene."""
    from topicfm_jax.sfm.pairs.lists import exhaustive_pairs

    rng = np.random.default_rng(0)
    for _ in range(400):
        n = int(rng.integers(2, 25))
        every = exhaustive_pairs([f"i{k}" for k in range(n)])
        pairs = [every[i] for i in rng.choice(len(every), int(rng.integers(1, len(every) + 1)), replace=False)]
        capacity = int(rng.integers(2, n + 2))
        order = cache_order(pairs, capacity, start=f"i{rng.integers(n)}")
        assert sorted(order) == sorted(pairs)
        if capacity > n:  # everything fits: each image through the backbone once
            assert lru_passes(order, capacity) == len({m for p in pairs for m in p})
