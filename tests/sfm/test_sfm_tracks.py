"""Tracks from index matches (topicfm_jax.sfm.keypoints.tracks): components, the split of inconsistent ones,
streaming."""

import numpy as np

from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.tracks import TrackBuilder, build_tracks, scene_tracks


def _pairs(items):
    return lambda: iter([(a, b, np.asarray(m, np.int64).reshape(-1, 2), np.asarray(s, np.float32))
                         for a, b, m, s in items])


def _as_sets(tracks):
    return {frozenset(tracks.track(t)) for t in range(tracks.num_tracks)}


# Images a, b, c, d with 4 keypoints each. Components by construction:
#   T1 = a0-b0-c0-d0 (a chain through all four images)
#   T2 = a1-b1 (two views)
#   T3: a2-b2 (0.9), b2-c2 (0.8), c2-a3 (0.3): holds a2 and a3 of image a -> split at its weakest edge
#   a4.. do not exist; d1, d2, d3 and c3 have no match (no track)
ITEMS = [
    ("a", "b", [[0, 0], [1, 1], [2, 2]], [1.0, 0.7, 0.9]),
    ("b", "c", [[0, 0], [2, 2]], [1.0, 0.8]),
    ("c", "d", [[0, 0]], [0.6]),
    ("c", "a", [[2, 3]], [0.3]),
]
COUNTS = {"a": 4, "b": 4, "c": 4, "d": 4}


def test_components_and_the_split_of_a_track_with_two_keypoints_of_one_image():
    tr = build_tracks(COUNTS, _pairs(ITEMS))
    assert _as_sets(tr) == {
        frozenset({("a", 0), ("b", 0), ("c", 0), ("d", 0)}),
        frozenset({("a", 1), ("b", 1)}),
        frozenset({("a", 2), ("b", 2), ("c", 2)}),  # a3 left alone: its only edge was the weakest
    }
    assert tr.split == 1
    assert tr.num_observations == 9 and sorted(tr.lengths.tolist()) == [2, 3, 4]
    for t in range(tr.num_tracks):  # one keypoint per image, observations sorted by image
        imgs = [n for n, _ in tr.track(t)]
        assert imgs == sorted(set(imgs))


def test_split_keeps_the_strongest_consistent_part():
    # a0-b0 (0.2), b0-a1 (0.9), a1-c0 (0.5): a0 and a1 conflict; the strong edges b0-a1 and a1-c0 win
    items = [("a", "b", [[0, 0], [1, 0]], [0.2, 0.9]), ("a", "c", [[1, 0]], [0.5])]
    tr = build_tracks({"a": 2, "b": 1, "c": 1}, _pairs(items))
    assert _as_sets(tr) == {frozenset({("a", 1), ("b", 0), ("c", 0)})}


def test_pair_order_does_not_change_the_tracks_and_reference_is_the_heaviest():
    a = build_tracks(COUNTS, _pairs(ITEMS))
    b = build_tracks(COUNTS, _pairs(ITEMS[::-1]))
    assert _as_sets(a) == _as_sets(b)
    ref = a.reference()
    by_track = {frozenset(a.track(t)): a.track(t)[int(ref[t] - a.offsets[t])] for t in range(a.num_tracks)}
    # b0 has matches 1.0 (a) + 1.0 (c): the heaviest of the chain
    assert by_track[frozenset({("a", 0), ("b", 0), ("c", 0), ("d", 0)})] == ("b", 0)


def test_union_find_on_a_long_chain_fed_in_pieces():
    n = 2000  # keypoint k of image "x" matched with keypoint k of "y", and y_k with x_{k+1}: one component
    tb = TrackBuilder({"x": n, "y": n})
    k = np.arange(n)
    rng = np.random.default_rng(0)
    for part in np.array_split(rng.permutation(n), 7):
        tb.add("x", "y", np.stack([k[part], k[part]], -1), np.ones(len(part)))
    for part in np.array_split(rng.permutation(n - 1), 5):
        tb.add("y", "x", np.stack([k[part], k[part] + 1], -1), np.ones(len(part)))
    roots = tb.roots()
    assert len(np.unique(roots)) == 1
    assert len(tb.conflicted_roots(roots)) == 1  # 2n keypoints of two images in one component


def test_scene_tracks_and_empty_scenes():
    sk = SceneKeypoints({"a": np.zeros((2, 2), np.float32), "b": np.zeros((1, 2), np.float32)}, {},
                        {("a", "b"): np.array([[1, 0]])}, {("a", "b"): np.array([0.5], np.float32)})
    tr = scene_tracks(sk)
    assert _as_sets(tr) == {frozenset({("a", 1), ("b", 0)})}
    none = scene_tracks(SceneKeypoints({"a": np.zeros((3, 2), np.float32)}, {}, {}, {}))
    assert none.num_tracks == 0 and none.num_observations == 0 and len(none.reference()) == 0
    empty = build_tracks({}, lambda: iter([]))
    assert empty.num_tracks == 0 and empty.to_dict()["tracks"] == 0
