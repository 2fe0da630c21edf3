"""Stand-ins for the Matcher and the MatchStore, with the calls `match_pairs` makes of them: tests of its
order, cache, statistics, skips and stops without the network. Features are ITEM bytes, so that a cache
bound counts images."""

import numpy as np

ITEM = 1000  # bytes of one image's stand-in features


class Features:
    nbytes = ITEM
    bucket = (1, 1)


class NoMatches:
    keypoints0 = keypoints1 = np.zeros((0, 2), np.float32)
    confidence = np.zeros(0, np.float32)

    def __len__(self):
        return 0


class StandIn:
    """The two calls `match_pairs` makes of a Matcher; records the backbone calls."""

    def __init__(self):
        self.extracted = []

    def extract(self, image, name="image"):
        self.extracted.append(name)
        return Features()

    def match_features_batch(self, items):
        return [NoMatches() for _ in items]


class Store:
    """The two calls `match_pairs` makes of a MatchStore; records the pairs written."""

    def __init__(self):
        self.written = []

    def has(self, a, b):
        return False

    def write(self, a, b, *arrays):
        self.written.append((a, b))
