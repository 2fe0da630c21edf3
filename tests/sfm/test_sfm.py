"""The SfM building blocks without the network: pairs, shards, cache order, the raw-match store, the keypoint
merge, hloc's file layout, query lists and poses files, protocols."""

import dataclasses
import json

import h5py
import numpy as np
import pytest
from conftest import require_pycolmap

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io import hloc_files
from topicfm_jax.sfm.keypoints.merge import assign_to_keypoints, merge_points, one_to_one, scene_keypoints
from topicfm_jax.sfm.matching.pair_matching import FeatureCache
from topicfm_jax.sfm.matching.store import MatchStore, merge_shards, shard_path
from topicfm_jax.sfm.pairs.lists import (
    exhaustive_pairs,
    pair_images,
    parse_shard,
    read_pairs,
    sequential_pairs,
    shard_pairs,
    write_pairs,
)
from topicfm_jax.sfm.pairs.order import cache_order

NAMES = [f"im{i}.jpg" for i in range(7)]


# ----------------------------------------------------------------------------- pairs


def test_exhaustive_and_sequential_pairs():
    ex = exhaustive_pairs(NAMES)
    assert len(ex) == 21 and len({frozenset(p) for p in ex}) == 21
    seq = sequential_pairs(NAMES, 2)
    assert seq[:3] == [("im0.jpg", "im1.jpg"), ("im2.jpg", "im0.jpg"), ("im1.jpg", "im2.jpg")]
    assert {frozenset(p) for p in seq} <= {frozenset(p) for p in ex}
    firsts = [a for a, _ in ex]
    assert all(firsts.count(n) == 3 for n in NAMES)  # each image first in half of its 6 pairs
    assert len(seq) == 6 * 2 - 1  # the last image has no successor, the one before it one
    with pytest.raises(SfmInputError, match="at least 1"):
        sequential_pairs(NAMES, 0)


def test_pairs_file_round_trip_and_errors(tmp_path):
    f = write_pairs(tmp_path / "pairs.txt", [("a/x.jpg", "b.jpg"), ("b.jpg", "c.jpg")])
    f.write_text(f.read_text() + "# comment\n\nb.jpg a/x.jpg\nc.jpg c.jpg\n")
    assert read_pairs(f, known={"a/x.jpg", "b.jpg", "c.jpg"}) == [("a/x.jpg", "b.jpg"), ("b.jpg", "c.jpg")]
    with pytest.raises(SfmInputError, match=r"pairs.txt:2: image 'c.jpg' is not in the image folder"):
        read_pairs(f, known={"a/x.jpg", "b.jpg"})
    (tmp_path / "bad.txt").write_text("a.jpg b.jpg c.jpg\n")
    with pytest.raises(SfmInputError, match=r"bad.txt:1: expected 'name0 name1'"):
        read_pairs(tmp_path / "bad.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(SfmInputError, match="holds no pairs"):
        read_pairs(tmp_path / "empty.txt")
    with pytest.raises(SfmInputError, match="cannot read the pairs file"):
        read_pairs(tmp_path / "missing.txt")


def test_shards_are_disjoint_and_cover_the_pairs():
    pairs = exhaustive_pairs(NAMES)
    for n in (1, 2, 3, 5):
        shares = [shard_pairs(pairs, i, n) for i in range(n)]
        flat = [p for s in shares for p in s]
        assert sorted(flat) == sorted(pairs) and len(flat) == len(set(flat))
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "1", "a/b", "0/0"):
        with pytest.raises(SfmInputError, match="--shard"):
            parse_shard(bad)


def extractions(order, capacity):
    """Backbone passes an LRU cache of `capacity` images needs for `order`."""
    cache, n = [], 0
    for a, b in order:
        for name in (a, b):
            if name in cache:
                cache.remove(name)
            else:
                n += 1
            cache.append(name)
            if len(cache) > capacity:
                cache.pop(0)
    return n


def test_cache_order_keeps_the_pairs_and_reuses_a_small_cache():
    names = [f"im{i}" for i in range(12)]
    pairs = exhaustive_pairs(names)
    rng = np.random.default_rng(0)
    shuffled = [pairs[i] for i in rng.permutation(len(pairs))]
    for capacity in (3, 5, 8):
        order = cache_order(shuffled, capacity)
        assert sorted(order) == sorted(shuffled)
        assert extractions(order, capacity) < extractions(shuffled, capacity)
    assert extractions(cache_order(shuffled, 12), 12) == 12  # the whole scene fits: each image once
    assert pair_images(pairs)[:3] == ["im0", "im1", "im2"]
    with pytest.raises(SfmInputError, match="at least 2"):
        cache_order(pairs, 1)


def test_feature_cache_bound():
    class F:
        def __init__(self, nbytes):
            self.nbytes = nbytes

    c = FeatureCache(250)
    for i in range(5):
        c.put(f"im{i}", F(100))
    assert list(c.items) == ["im3", "im4"] and c.bytes == 200 and c.peak_bytes == 300
    c.get("im3")
    c.put("im5", F(100))
    assert list(c.items) == ["im3", "im5"]
    assert c.capacity(100) == 2 and FeatureCache(1000).capacity(100) == 10


# ----------------------------------------------------------------------------- the raw-match store


def test_store_resumes_refuses_other_settings_and_reads_both_orders(tmp_path):
    path = tmp_path / "raw_matches.h5"
    k0, k1, s = np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[5.0, 6.0], [7.0, 8.0]]), np.array([0.5, 0.9])
    with MatchStore(path, {"weights": "w", "resize": 640}) as st:
        st.write("a/x.jpg", "b.jpg", k0, k1, s)
        st.file.create_group(MatchStore.key("b.jpg", "c.jpg"))  # an unfinished group (killed mid-write)
    with MatchStore(path, {"weights": "w", "resize": 640}) as st:
        assert st.has("a/x.jpg", "b.jpg") and st.has("b.jpg", "a/x.jpg") and not st.has("b.jpg", "c.jpg")
        r0, r1, rs = st.read("b.jpg", "a/x.jpg")
        np.testing.assert_array_equal(r0, k1)
        np.testing.assert_array_equal(r1, k0)
        assert st.pairs() == [("a/x.jpg", "b.jpg")]
    with pytest.raises(SfmInputError, match=r"other settings \(resize differ\)"):
        MatchStore(path, {"weights": "w", "resize": 1024})


def test_merge_shards(tmp_path):
    settings = {"weights": "w"}
    pairs = exhaustive_pairs(NAMES[:4])
    for i in range(2):
        share = shard_pairs(pairs, i, 2)
        with MatchStore(shard_path(tmp_path, i, 2), settings) as st:
            st.file.attrs["shard"] = json.dumps({"index": i, "count": 2, "pairs": len(share)})
            for a, b in share:
                st.write(a, b, np.zeros((1, 2)), np.ones((1, 2)), [float(len(a + b))])
    path, copied = merge_shards(tmp_path)
    assert copied == len(pairs)
    with MatchStore(path, settings) as st:
        assert sorted(st.pairs()) == sorted(pairs)
    shard_path(tmp_path, 1, 2).unlink()
    with pytest.raises(SfmInputError, match=r"shards \[1\] of 2 are missing"):
        merge_shards(tmp_path)


def test_merge_shards_refuses_an_unfinished_shard(tmp_path):
    for i in range(2):
        with MatchStore(shard_path(tmp_path, i, 2), {"weights": "w"}) as st:
            st.file.attrs["shard"] = json.dumps({"index": i, "count": 2, "pairs": 2})
            st.write(f"a{i}", "b", np.zeros((1, 2)), np.zeros((1, 2)), [1.0])
    with pytest.raises(SfmInputError, match="holds 1 of its 2 pairs; rerun that shard"):
        merge_shards(tmp_path)


# ----------------------------------------------------------------------------- keypoints


def test_merge_points_radius_and_positions():
    pts = np.array([[10.0, 10.0], [10.0, 10.0], [10.8, 10.0], [13.0, 10.0], [50.0, 50.0]])
    w = np.array([1.0, 1.0, 1.0, 3.0, 1.0])
    c, cw, a = merge_points(pts, w, radius=0)
    assert len(c) == 4 and a[0] == a[1] and cw[a[0]] == 2.0  # only equal points merge
    c, cw, a = merge_points(pts, w, radius=1.0)
    assert a[0] == a[1] == a[2] != a[3] != a[4]
    np.testing.assert_allclose(c[a[0]], [(10 * 2 + 10.8) / 3, 10.0], atol=1e-5)  # weighted mean
    assert cw.sum() == w.sum()
    c, _, a = merge_points(pts, w, radius=3.0, position="seed")
    np.testing.assert_allclose(c[a[0]], [13.0, 10.0])  # the strongest point seeds, the others join it
    assert a[0] == a[3] != a[4]
    rng = np.random.default_rng(1)
    many = rng.uniform(0, 20, (500, 2))
    c, _, a = merge_points(many, rng.uniform(0.1, 1, 500), radius=1.5, position="seed")
    assert np.linalg.norm(many - c[a], axis=1).max() <= 1.5 + 1e-6  # no member beyond the radius of its seed
    with pytest.raises(ValueError, match="position"):
        merge_points(pts, w, 1.0, position="median")


def test_one_to_one_and_assign():
    i0, i1, s = np.array([0, 0, 1, 2, 2]), np.array([5, 6, 5, 7, 7]), np.array([0.2, 0.9, 0.8, 0.4, 0.5])
    keep = one_to_one(i0, i1, s)
    assert sorted(zip(i0[keep], i1[keep])) == [(0, 6), (1, 5), (2, 7)]
    kp = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_array_equal(assign_to_keypoints(np.array([[0.5, 0.0], [9.0, 0.0], [5.0, 5.0]]), kp, 1.0),
                                  [0, 0 + 1, -1])
    np.testing.assert_array_equal(assign_to_keypoints(np.array([[10.0, 0.0], [10.1, 0.0]]), kp, 0.0), [1, -1])


def test_scene_keypoints_builds_shared_tracks():
    # image b is image1 of (a, b) and image0 of (b, c): its keypoints come from both pairs
    raw = {("a", "b"): (np.array([[0.0, 0.0], [8.0, 0.0]]), np.array([[1.0, 1.0], [9.0, 1.0]]), np.array([0.9, 0.8])),
           ("b", "c"): (np.array([[1.2, 1.0], [30.0, 30.0]]), np.array([[2.0, 2.0], [3.0, 3.0]]), np.array([0.7, 0.1]))}
    sk = scene_keypoints(raw, radius=0.5)
    assert len(sk.keypoints["b"]) == 3  # (1, 1) and (1.2, 1) merged, (9, 1), (30, 30)
    assert sk.raw_keypoints == 8
    (ia, ib), = sk.matches[("a", "b")][:1]
    (jb, jc), = sk.matches[("b", "c")][:1]
    assert ib == jb  # one keypoint of b links a to c: a track of length 3
    assert len(scene_keypoints(raw, radius=0.5, min_score=0.5).matches[("b", "c")]) == 1


# ----------------------------------------------------------------------------- hloc's files


def hloc_style_read(features, matches, name0, name1):
    """What hloc does with the files (its documented layout): f[name]['keypoints'], and for a pair the
    group names_to_pair(name0, name1) = '/'.join(n.replace('/', '-')) with matches0 / matching_scores0."""
    with h5py.File(features, "r") as f:
        kp0, kp1 = f[name0]["keypoints"].__array__(), f[name1]["keypoints"].__array__()
    with h5py.File(matches, "r") as f:
        g = f["/".join((name0.replace("/", "-"), name1.replace("/", "-")))]
        m0, s0 = g["matches0"].__array__(), g["matching_scores0"].__array__()
    idx = np.where(m0 != -1)[0]
    return kp0, kp1, np.stack([idx, m0[idx]], -1), s0[idx]


def test_hloc_layout(tmp_path):
    kps = {"db/a.jpg": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]), "q.jpg": np.array([[7.0, 8.0], [9.0, 0.5]])}
    feats = hloc_files.write_features(tmp_path / "features.h5", kps, {n: np.ones(len(k)) for n, k in kps.items()},
                                      {n: (640, 480) for n in kps})
    m = {("db/a.jpg", "q.jpg"): np.array([[2, 0], [0, 1]])}
    matches = hloc_files.write_matches(tmp_path / "matches.h5", m, {("db/a.jpg", "q.jpg"): np.array([0.5, 0.25])},
                                       {n: len(k) for n, k in kps.items()})
    kp0, kp1, idx, sc = hloc_style_read(feats, matches, "db/a.jpg", "q.jpg")
    np.testing.assert_array_equal(kp0, kps["db/a.jpg"])
    np.testing.assert_array_equal(kp1, kps["q.jpg"])
    assert sorted(map(tuple, idx)) == [(0, 1), (2, 0)]
    assert sorted(sc.tolist()) == [0.25, 0.5]
    with h5py.File(feats) as f:
        assert f["db"]["a.jpg"]["keypoints"].dtype == np.float32 and tuple(f["q.jpg"]["image_size"]) == (640, 480)
        assert f["db/a.jpg/scores"].shape == (3,)
    assert hloc_files.list_images(feats) == ["db/a.jpg", "q.jpg"]
    r, s = hloc_files.read_matches(matches, "q.jpg", "db/a.jpg")  # reversed lookup, as hloc's
    assert sorted(map(tuple, r)) == [(0, 2), (1, 0)] and sorted(s.tolist()) == [0.25, 0.5]
    with pytest.raises(SfmInputError, match="no matches for the pair"):
        hloc_files.read_matches(matches, "q.jpg", "other.jpg")


# ----------------------------------------------------------------------------- queries, poses, protocols


def test_query_list_and_poses_files(tmp_path):
    require_pycolmap()
    from topicfm_jax.sfm.localization.absolute_pose import QueryResult
    from topicfm_jax.sfm.localization.queries import read_poses, read_queries, write_poses

    f = tmp_path / "queries.txt"
    f.write_text("# name MODEL W H params\nq/0.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\n\n"
                 "q/1.jpg PINHOLE 640 480 500 501 320 240\n")
    qs = read_queries(f)
    assert [q.name for q in qs] == ["q/0.jpg", "q/1.jpg"] and qs[1].params == (500.0, 501.0, 320.0, 240.0)
    assert qs[0].camera().width == 640
    bad = {"q.jpg PINHOLE 640 480 500 501 320\n": "PINHOLE takes 4 parameters",
           "q.jpg FISHY 640 480 500\n": "unknown camera model 'FISHY'",
           "q.jpg PINHOLE 640 x 1 2 3 4\n": "must be numbers",
           "q.jpg PINHOLE 640\n": "expected 'name MODEL WIDTH HEIGHT",
           "a.jpg PINHOLE 64 48 5 5 3 3\na.jpg PINHOLE 64 48 5 5 3 3\n": "listed twice",
           "\n# only a comment\n": "holds no queries"}
    for text, msg in bad.items():
        f.write_text(text)
        with pytest.raises(SfmInputError, match=msg):
            read_queries(f)
    res = [QueryResult("q/0.jpg", True, (0.5, 0.5, 0.5, 0.5), (1.0, 2.0, 3.0), 10, 8), QueryResult("q/1.jpg", False)]
    poses = read_poses(write_poses(tmp_path / "poses.txt", res))
    np.testing.assert_allclose(poses["q/0.jpg"][0], [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(poses["q/0.jpg"][1], [1, 2, 3])
    np.testing.assert_allclose(poses["q/1.jpg"][0], [1, 0, 0, 0])  # a failed query still gets a line
    R = res[0].rotation()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_protocols_apply_the_papers_settings():
    from topicfm_jax import Matcher
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol, get_protocol

    m = Matcher.random("lite")
    a = apply_protocol(m, PROTOCOLS["aachen"])
    assert (a.cfg.resize.mode, a.cfg.resize.size, a.cfg.coarse.n_samples, a.cfg.match.thr) == ("longer", 1200, 6, 0.2)
    i = apply_protocol(m, get_protocol("inloc"))
    assert (i.cfg.resize.size, i.cfg.coarse.n_samples, i.cfg.match.thr, i.cfg.match.max_matches) == (1024, 8, 0.1, 2048)
    assert PROTOCOLS["aachen"].ransac_px == 25 and PROTOCOLS["inloc"].ransac_px == 48
    s = apply_protocol(m, get_protocol("sfm"), resize=800)
    assert (s.cfg.resize.size, s.cfg.resize.only_downscale, s.cfg.match.thr) == (800, True, m.cfg.match.thr)
    with pytest.raises(SfmInputError, match="unknown protocol"):
        get_protocol("cambridge")
    many = dataclasses.replace(PROTOCOLS["inloc"], n_samples=64)
    with pytest.raises(SfmInputError, match="K_co = 64 covisible topics, but this model has only 32 topics"):
        apply_protocol(m, many)


def test_eval_runs_scenes_only_when_asked(tmp_path):
    """The multiview kind is opt-in (--kinds multiview): a manifest with scenes still gives a quick pair run."""
    from topicfm_jax.evaluation.runner import collect_scenes, parse_args

    (tmp_path / "imgs").mkdir()
    (tmp_path / "gt").mkdir()
    for f in ("cameras.txt", "images.txt"):
        (tmp_path / "gt" / f).write_text("")
    scene = {"id": "s/one", "kind": "multiview", "images": "imgs", "gt_model": "gt", "num_images": 2, "size": [64, 48]}
    bad = {"id": "s/two", "kind": "multiview", "images": "nowhere", "gt_model": "gt", "num_images": 2,
           "size": [64, 48]}
    (tmp_path / "m.json").write_text(json.dumps({"pairs": [], "scenes": [scene, bad]}))
    m = str(tmp_path / "m.json")
    assert collect_scenes(parse_args(["--manifest", m])) == ([], [])
    assert collect_scenes(parse_args(["--manifest", m, "--kinds", "homography,pose"])) == ([], [])
    scenes, problems = collect_scenes(parse_args(["--manifest", m, "--kinds", "multiview"]))
    assert [s.id for s in scenes] == ["s/one"] and scenes[0].images == tmp_path / "imgs"
    assert problems[0][0] == "s/two" and "image folder" in problems[0][1] and "not found" in problems[0][1]
    assert collect_scenes(parse_args(["--manifest", m, "--kinds", "multiview", "--select", "two"]))[0] == []


def test_cache_order_leaves_out_self_pairs():
    assert sorted(cache_order([("a", "a"), ("a", "b"), ("b", "c")], 2)) == [("a", "b"), ("b", "c")]
