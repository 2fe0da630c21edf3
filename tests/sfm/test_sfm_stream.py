"""The keypoint merge streamed image by image over the raw-match store (`sfm.keypoints.stream`) against the
merge of all raw matches in memory (`keypoints.scene_keypoints`): the same keypoints bit for bit, the same
index matches and scores, on made-up matches and on real TopicFM matches of the dev scenes; the greedy
clustering against the point-by-point walk it replaced; `reconstruct --refine none` writing features.h5,
matches.h5 and the database as the merge goes."""

import h5py
import numpy as np
import pytest
from conftest import require_pycolmap, require_shared
from scipy.spatial import cKDTree

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.keypoints.merge import POSITIONS, greedy_clusters, scene_keypoints
from topicfm_jax.sfm.keypoints.stream import Pending, merge_order, stream_keypoints, streamed_scene_keypoints
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs, sequential_pairs
from topicfm_jax.sfm.pipeline import load_raw


def walk_clusters(points, weights, radius):
    """The greedy clustering point by point: strongest first, each point in no cluster takes every point
    within `radius` that is in none (the walk `greedy_clusters` must reproduce)."""
    order = np.argsort(-weights, kind="stable")
    near = cKDTree(points).query_ball_point(points[order], radius)
    cluster = np.full(len(points), -1, np.int64)
    seeds = []
    for k, ball in zip(order, near):
        if cluster[k] < 0:
            ball = np.asarray(ball, np.int64)
            cluster[ball[cluster[ball] < 0]] = len(seeds)
            seeds.append(k)
    return cluster, np.asarray(seeds, np.int64)


def test_greedy_clusters_equal_the_point_by_point_walk():
    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(1, 400))
        pts = rng.uniform(0, 30, (n, 2))
        pts[: n // 4] = np.round(pts[: n // 4])  # points on a grid: exact distances of 1 and 2
        pts = np.unique(pts, axis=0)
        w = rng.choice([0.5, 1.0, 2.0], len(pts)) if trial % 2 else rng.uniform(0, 1, len(pts))  # ties, or not
        for radius in (0.5, 1.0, 2.0, 5.0):
            c, s = greedy_clusters(pts, w, radius)
            c_ref, s_ref = walk_clusters(pts, w, radius)
            np.testing.assert_array_equal(c, c_ref)
            np.testing.assert_array_equal(s, s_ref)


def made_up_matches(names, pairs, rng, n=120):
    """Raw matches in TopicFM's pattern: image0 at centres of 8 px cells (shared across pairs), image1 anywhere
    with a few repeats and near-repeats, scores with ties."""
    raw = {}
    for a, b in pairs:
        cells = rng.integers(0, 12, (n, 2))
        k0 = (cells * 8 + 3.5).astype(np.float32)
        k1 = rng.uniform(0, 96, (n, 2)).astype(np.float32)
        k1[: n // 5] = k1[n // 5: 2 * (n // 5)] + rng.normal(0, 0.4, (n // 5, 2)).astype(np.float32)
        s = rng.choice([0.2, 0.5, 0.9], n).astype(np.float32) if len(raw) % 2 else rng.uniform(0, 1, n).astype(
            np.float32)
        raw[(a, b)] = (k0, k1, s)
    return raw


def assert_same_scene(a, b):
    assert list(a.keypoints) == list(b.keypoints) and list(a.matches) == list(b.matches)
    for n in a.keypoints:
        assert a.keypoints[n].dtype == b.keypoints[n].dtype == np.float32
        np.testing.assert_array_equal(a.keypoints[n], b.keypoints[n])
        np.testing.assert_array_equal(a.scores[n], b.scores[n])
    for p in a.matches:
        assert a.matches[p].dtype == b.matches[p].dtype
        np.testing.assert_array_equal(a.matches[p], b.matches[p])
        np.testing.assert_array_equal(a.match_scores[p], b.match_scores[p])
    assert a.raw_keypoints == b.raw_keypoints and a.num_keypoints == b.num_keypoints


@pytest.mark.parametrize("pending_mb", [512.0, 0.0])  # all in memory; every waiting assignment spilled
def test_streamed_merge_equals_the_merge_in_memory(tmp_path, pending_mb):
    rng = np.random.default_rng(1)
    names = [f"im{k:02d}.jpg" for k in range(9)]
    pairs = sequential_pairs(names, 3) + [(names[0], names[8])]
    raw = made_up_matches(names, pairs, rng)
    with MatchStore(tmp_path / MAIN_FILE, {"x": 1}) as store:
        for (a, b), m in raw.items():
            store.write(a, b, *m) if (a, b) != pairs[3] else store.write(b, a, m[1], m[0], m[2])  # one reversed
        for radius, position, min_score in ((0.0, "mean", 0.0), (1.0, "mean", 0.0), (2.0, "seed", 0.0),
                                            (3.0, "mean", 0.5)):
            ref = scene_keypoints(load_raw(store, pairs), radius, position, min_score)
            got, stats = streamed_scene_keypoints(store, pairs, radius, position, min_score, pending_mb=pending_mb,
                                                  spill_path=tmp_path / "spill.h5")
            assert_same_scene(ref, got)
            assert stats.pairs == len(pairs) and stats.images == len(names) and stats.merged == ref.num_keypoints
            assert (stats.spilled_mb > 0) == (pending_mb == 0.0) and not (tmp_path / "spill.h5").exists()
            assert 0 < stats.peak_pending_pairs < len(pairs)


def test_sinks_get_each_image_before_its_pairs_and_the_order_keeps_few_pairs_waiting(tmp_path):
    rng = np.random.default_rng(2)
    names = [f"{k:03d}.jpg" for k in range(60)]
    pairs = sequential_pairs(names, 4)
    rng.shuffle(names)  # the names' order says nothing of the graph
    raw = made_up_matches(names, pairs, rng, n=20)

    class Log:
        def __init__(self):
            self.seen, self.events = set(), []

        def image(self, name, kp, s):
            assert name not in self.seen
            self.seen.add(name)
            self.events.append(name)

        def pair(self, pair, m, s):
            assert set(pair) <= self.seen  # both images given before their pair
            self.events.append(pair)

    log = Log()
    with MatchStore(tmp_path / MAIN_FILE, {}) as store:
        for (a, b), m in raw.items():
            store.write(a, b, *m)
        stats = stream_keypoints(store, pairs, 1.0, [log], spill_path=tmp_path / "s.h5")
    assert len(log.events) == len(names) + len(pairs)
    # the walk along the chain keeps a band of the graph waiting, not a share of the scene
    assert stats.peak_pending_pairs <= 12, stats
    order = merge_order(pairs)
    assert sorted(order) == sorted(names)
    pos = {n: i for i, n in enumerate(order)}
    assert max(abs(pos[a] - pos[b]) for a, b in pairs) <= 8  # neighbours stay close in the order


def test_pending_spills_and_reads_back(tmp_path):
    p = Pending(100, tmp_path / "p.h5")
    rng = np.random.default_rng(3)
    arrays = {(k, k % 2): rng.integers(0, 1000, rng.integers(0, 40)) for k in range(30)}
    for key, a in arrays.items():
        p.put(key, a)
    assert p.spilled_bytes > 0 and len(p) == 30
    for key in reversed(list(arrays)):
        got = p.pop(key)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, arrays[key])
    assert len(p) == 0
    p.close()
    assert not (tmp_path / "p.h5").exists()


# ----------------------------------------------------------------------------- the dev scenes' real matches


@pytest.fixture(scope="module", params=["herz_jesu_p8", "fountain_p11"])
def real_store(request, tmp_path_factory):
    """Real TopicFM matches of a dev scene (the shipped weights at a longer side of 320 px), every pair."""
    images = require_shared("data", "multiview", request.param, "images")
    out = tmp_path_factory.mktemp(request.param)
    assert cli(["match-pairs", str(images), str(out), "--shard", "0/1", "--resize", "320", "--no-progress"]) == 0
    return images, out


@pytest.mark.slow  # the matching: ~25 and ~50 s on 2 cores
def test_streamed_merge_equals_the_merge_in_memory_on_real_matches(real_store, tmp_path):
    images, out = real_store
    names = sorted(p.name for p in images.iterdir())
    pairs = exhaustive_pairs(names)
    with MatchStore(out / MAIN_FILE, {}, mode="r") as store:
        assert all(store.has(*p) for p in pairs)
        raw = load_raw(store, pairs)
        for radius in (0.0, 1.0, 2.0):
            ref = scene_keypoints(raw, radius)
            got, _ = streamed_scene_keypoints(store, pairs, radius, spill_path=tmp_path / "s.h5")
            assert_same_scene(ref, got)
            assert sum(len(m) for m in got.matches.values()) > 1000 * len(pairs) // 10  # real matches
        for position in POSITIONS:
            ref = scene_keypoints(raw, 1.0, position)
            got, _ = streamed_scene_keypoints(store, pairs, 1.0, position, spill_path=tmp_path / "s.h5")
            assert_same_scene(ref, got)


@pytest.mark.slow  # the matching (shared with the test above), then 2 reconstructions of seconds
def test_reconstruct_refine_none_streams_the_merge_into_the_files_and_database(real_store, tmp_path, capsys):
    """features.h5, matches.h5 and database.db of `reconstruct --refine none` (written as the merge streams)
    hold exactly the merge of all raw matches in memory, as the files of that merge would."""
    pycolmap = require_pycolmap()
    from topicfm_jax.sfm.io.hloc_files import read_matches
    from topicfm_jax.sfm.mapping.colmap import COLMAP_OFFSET

    images, matched = real_store
    out = tmp_path / "out"
    out.mkdir()
    (out / MAIN_FILE).write_bytes((matched / MAIN_FILE).read_bytes())
    assert cli(["reconstruct", str(images), str(out), "--resize", "320", "--refine", "none", "--no-progress"]) == 0
    assert "images registered" in capsys.readouterr().out
    names = sorted(p.name for p in images.iterdir())
    pairs = exhaustive_pairs(names)
    with MatchStore(out / MAIN_FILE, {}, mode="r") as store:
        ref = scene_keypoints(load_raw(store, pairs), 1.0)  # the sfm protocol's radius
    with h5py.File(out / "features.h5", "r") as f:
        assert sorted(f) == sorted(ref.keypoints)
        for n, k in ref.keypoints.items():
            np.testing.assert_array_equal(f[n]["keypoints"][()], k)
            np.testing.assert_array_equal(f[n]["scores"][()], ref.scores[n])
    for p, m in ref.matches.items():
        got, s = read_matches(out / "matches.h5", *p)
        order = np.argsort(m[:, 0])
        np.testing.assert_array_equal(got, m[order])
        np.testing.assert_array_equal(s, ref.match_scores[p][order])
    with pycolmap.Database.open(out / "database.db") as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for n, k in ref.keypoints.items():
            np.testing.assert_array_equal(db.read_keypoints(ids[n])[:, :2], k + COLMAP_OFFSET)
        for (a, b), m in ref.matches.items():
            np.testing.assert_array_equal(db.read_matches(ids[a], ids[b]), m)
    assert (out / "model").is_dir() and not (out / ".merge_pending.h5").exists()


@pytest.mark.slow  # two subprocesses and a reconstruction
def test_a_run_killed_while_the_merge_streams_leaves_no_file_of_its_own_and_the_rerun_makes_them(tmp_path, capsys):
    """--refine none writes features.h5, matches.h5 and the database together as the merge streams: killed
    after the third dataset of matches.h5, none of the three is under its final name; the rerun writes all."""
    import subprocess
    import sys

    require_pycolmap()
    from sfm_raw_matches import cli_settings, write_scene_matches
    from sfm_scene import make_scene
    from test_sfm_reliability import KILLER, subprocess_env

    scene = make_scene(tmp_path / "scene", n=4)
    out = tmp_path / "out"
    argv = ["reconstruct", str(scene["images"]), str(out), "--no-progress", "--camera-mode", "single",
            "--refine", "none"]
    write_scene_matches(scene, out, cli_settings(argv))
    killed = subprocess.run([sys.executable, "-c", KILLER, "matches", *argv], env=subprocess_env(),
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert [n for n in ("features.h5", "matches.h5", "database.db", "model") if (out / n).exists()] == []
    assert (out / ".matches.h5.partial").exists() and (out / ".features.h5.partial").exists()
    assert cli(argv) == 0
    assert capsys.readouterr().out.startswith("4/4 images registered")
    assert not list(out.glob(".*.partial")) and not (out / ".merge_pending.h5").exists()
    with h5py.File(out / "features.h5", "r") as f:
        assert len(f) == 4
