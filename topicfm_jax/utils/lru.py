"""A cache bounded in bytes or in items: the one eviction rule of the package's caches (the SfM matching's image
features, the refinement's dense maps, the localization's model images).

Over its bound it evicts, among the items other than the one just put, the least recently used, or with
`next_use` (a function of the key: when it is needed next, larger is later) the one needed farthest ahead
(Belady's rule; the least recently used first among equals), always keeping at least `keep` items.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable


def nbytes(value) -> int:
    """An item's size: its `nbytes` (an array; a tuple or list of them: the first's)."""
    if isinstance(value, tuple | list):
        return int(value[0].nbytes)
    return int(value.nbytes)


class BoundedCache:
    """{key: value} within `max_bytes` (sizes by `size`) and/or `max_items`; see the module doc.

    Counts the look-ups that found their key (`hits`) and those that did not (`misses`), and the largest
    number of bytes held at once (`peak_bytes`)."""

    def __init__(self, max_bytes: int | None = None, max_items: int | None = None, keep: int = 1,
                 size: Callable[[object], int] = nbytes, next_use: Callable[[Hashable], float] | None = None):
        self.max_bytes = None if max_bytes is None else int(max_bytes)
        self.max_items = None if max_items is None else max(int(max_items), 1)
        self.keep, self.size, self.next_use = max(int(keep), 1), size, next_use
        self.items: OrderedDict[Hashable, object] = OrderedDict()
        self.bytes = self.peak_bytes = self.hits = self.misses = 0

    def __contains__(self, key: Hashable) -> bool:
        return key in self.items

    def __len__(self) -> int:
        return len(self.items)

    def get(self, key: Hashable):
        """The value of `key` (now the most recently used), or None; counted as a hit or a miss."""
        if key not in self.items:
            self.misses += 1
            return None
        self.hits += 1
        self.items.move_to_end(key)
        return self.items[key]

    def put(self, key: Hashable, value) -> None:
        if key in self.items:
            self.bytes -= self.size(self.items.pop(key))
        self.items[key] = value
        self.bytes += self.size(value)
        self.peak_bytes = max(self.peak_bytes, self.bytes)
        while self._over() and len(self.items) > self.keep:
            others = [k for k in self.items if k != key]  # least recently used first
            gone = others[0] if self.next_use is None else max(others, key=self.next_use)  # max: first of ties
            self.bytes -= self.size(self.items.pop(gone))

    def _over(self) -> bool:
        return ((self.max_bytes is not None and self.bytes > self.max_bytes)
                or (self.max_items is not None and len(self.items) > self.max_items))


__all__ = ["nbytes", "BoundedCache"]
