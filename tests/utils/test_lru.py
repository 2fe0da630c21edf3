"""utils.lru.BoundedCache: the eviction rule shared by the SfM caches."""

import numpy as np

from topicfm_jax.utils.lru import BoundedCache


def arr(nbytes):
    return np.zeros(nbytes, np.uint8)


def test_bytes_bound_evicts_least_recently_used_and_keeps_the_new_item():
    c = BoundedCache(max_bytes=25)
    for k in "abc":
        c.put(k, arr(10))
    assert list(c.items) == ["b", "c"] and c.bytes == 20 and c.peak_bytes == 30
    assert c.get("b") is not None and c.get("a") is None and (c.hits, c.misses) == (1, 1)
    c.put("d", arr(10))  # b was used last: c goes
    assert list(c.items) == ["b", "d"]
    c.put("big", arr(100))  # over the bound alone: kept (keep=1), everything else goes
    assert list(c.items) == ["big"]


def test_item_bound_and_keep():
    c = BoundedCache(max_items=2, size=lambda v: 0)
    for k in "abc":
        c.put(k, object())
    assert list(c.items) == ["b", "c"]
    k2 = BoundedCache(max_bytes=5, keep=2)
    k2.put("a", arr(10))
    k2.put("b", arr(10))
    assert list(k2.items) == ["a", "b"]  # two kept over the bound
    k2.put("a", arr(1))  # replacing an item counts its new size only
    assert k2.bytes == 11


def test_next_use_evicts_the_item_needed_farthest_ahead():
    when = {"a": 5, "b": float("inf"), "c": 1, "d": 2}
    c = BoundedCache(max_bytes=30, next_use=when.get)
    for k in "abc":
        c.put(k, arr(10))
    c.put("d", arr(10))  # b is never needed again
    assert set(c.items) == {"a", "c", "d"}
    c.put("e", arr(10))  # then a (5) before d (2) and c (1); e itself stays
    assert set(c.items) == {"c", "d", "e"}
