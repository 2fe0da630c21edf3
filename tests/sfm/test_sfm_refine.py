"""Keypoint adjustment (topicfm_jax.sfm.refinement.keypoint_adjustment, .featuremetric) on a synthetic multi-view scene
whose images are rendered from textured walls (tests/sfm/sfm_scene.py), so that a feature is a function of the surface:
keypoints jittered off the true projections of known 3D points come back toward them."""

import jax.numpy as jnp
import numpy as np
import pytest
from sfm_scene import make_scene, scene_keypoints_of

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.tracks import scene_tracks
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.featuremetric import align, patch_map, sample
from topicfm_jax.sfm.refinement.keypoint_adjustment import observation_positions, refine_keypoints
from topicfm_jax.sfm.refinement.options import RefineOptions


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("refine_scene"), n=4)


def errors(keypoints, truth, names):
    return {n: np.linalg.norm(keypoints[n] - truth[n], axis=1) for n in names}


def test_jittered_keypoints_come_back_toward_the_true_projections(scene):
    sk, truth, is_ref = scene_keypoints_of(scene)
    names = scene["names"]
    tracks = scene_tracks(sk)
    assert tracks.num_tracks > 100
    maps = DenseMaps("image", scene["images"])
    opts = RefineOptions(features="image", bound_px=4.0, max_sigma_px=None)
    out, adj, stats = refine_keypoints(sk, tracks, maps, opts)
    before, after = errors(sk.keypoints, truth, names), errors(out.keypoints, truth, names)
    moved = np.concatenate([~is_ref[n][:-1] for n in names])
    e0 = np.concatenate([before[n][:-1] for n in names])[moved]
    e1 = np.concatenate([after[n][:-1] for n in names])[moved]
    assert np.median(e1) < np.median(e0) / 2, (np.median(e0), np.median(e1))
    for n in names:  # references and the unmatched keypoint stay where they were
        stay = is_ref[n].copy()
        stay[-1] = True
        np.testing.assert_array_equal(out.keypoints[n][stay], sk.keypoints[n][stay])
    assert stats.adjusted == int(moved.sum()) and stats.maps_made == len(names)
    assert 0 < stats.median_move_px <= stats.p95_move_px <= stats.max_move_px <= opts.bound_px + 1e-4
    assert stats.left_tracks == 0 and stats.matches_dropped == 0
    for pair, m in sk.matches.items():  # the matches are kept as they were
        np.testing.assert_array_equal(out.matches[pair], m)


def test_no_keypoint_moves_beyond_the_bound(scene):
    sk, _, _ = scene_keypoints_of(scene, points=200, seed=1)
    tracks = scene_tracks(sk)
    bound = 0.5
    out, _, stats = refine_keypoints(sk, tracks, DenseMaps("image", scene["images"]),
                                     RefineOptions(features="image", bound_px=bound, max_sigma_px=None))
    move = np.concatenate([np.linalg.norm(out.keypoints[n] - sk.keypoints[n], axis=1) for n in scene["names"]])
    assert move.max() <= bound + 1e-4 and stats.max_move_px <= bound + 1e-4
    assert (move > bound * 0.99).any()  # with 1 px of jitter the bound is reached


def test_observations_far_from_their_reference_leave_the_track(scene):
    sk, _, _ = scene_keypoints_of(scene, points=200, seed=2)
    names = scene["names"]
    bad = sk.keypoints[names[1]].copy()
    centre = np.array(scene["hw"][::-1], np.float32) / 2
    bad[:10] += 40.0 * np.sign(centre - bad[:10])  # ten wrong matches: other surface points, far beyond the bound
    sk.keypoints[names[1]] = bad
    tracks = scene_tracks(sk)
    out, adj, stats = refine_keypoints(sk, tracks, DenseMaps("image", scene["images"]),
                                       RefineOptions(features="image", max_cost=0.5, max_sigma_px=None))
    np.testing.assert_array_equal(adj.keep, adj.cost <= 0.5)  # references: cost 0
    wrong = (tracks.image == 1) & (tracks.keypoint < 10)
    left_wrong, left_right = np.mean(~adj.keep[wrong]), np.mean(~adj.keep[adj.moved & ~wrong])
    assert left_wrong >= 0.7 and left_right < left_wrong / 3, (left_wrong, left_right)
    assert stats.left_tracks == int((~adj.keep).sum())
    gone = {int(k) for k in tracks.keypoint[(tracks.image == 1) & ~adj.keep]}
    for (a, b), m in out.matches.items():
        if names[1] in (a, b):
            side = m[:, 0] if a == names[1] else m[:, 1]
            assert not (set(side.tolist()) & gone)
    assert stats.matches_dropped > 0


@pytest.mark.parametrize("uncertain", ["stay", "leave"])
def test_uncertain_observations_stay_where_matched_or_leave_their_track(scene, uncertain):
    sk, _, _ = scene_keypoints_of(scene, points=200, seed=5)
    tracks = scene_tracks(sk)
    maps = DenseMaps("image", scene["images"])
    free = refine_keypoints(sk, tracks, maps, RefineOptions(features="image", max_sigma_px=None))[1]
    limit = float(np.median(free.sigma[free.moved]))  # about half the adjusted observations are uncertain
    out, adj, stats = refine_keypoints(sk, tracks, maps, RefineOptions(features="image", max_sigma_px=limit,
                                                                       uncertain=uncertain))
    np.testing.assert_array_equal(adj.uncertain, adj.moved & (free.sigma > limit))
    assert 0.3 < adj.uncertain.sum() / adj.moved.sum() < 0.7 and stats.uncertain == int(adj.uncertain.sum())
    start, end = observation_positions(tracks, sk.keypoints), observation_positions(tracks, out.keypoints)
    settled = adj.moved & ~adj.uncertain
    np.testing.assert_array_equal(end[settled], free.positions[settled])  # the others move as without a limit
    if uncertain == "stay":  # where they were matched, in their tracks, every match kept
        np.testing.assert_array_equal(end[adj.uncertain], start[adj.uncertain])
        assert adj.keep.all() and stats.left_tracks == 0 and stats.matches_dropped == 0
        for pair, m in sk.matches.items():
            np.testing.assert_array_equal(out.matches[pair], m)
    else:  # they leave: their matches dropped
        np.testing.assert_array_equal(adj.keep, ~adj.uncertain)
        assert stats.left_tracks == int(adj.uncertain.sum()) and stats.matches_dropped > 0
    shifted = settled if uncertain == "stay" else adj.moved  # a leaving keypoint moves, unmatched
    moved = np.linalg.norm(adj.positions - start, axis=1)[shifted]
    assert stats.median_move_px == pytest.approx(float(np.median(moved)))  # over the keypoints that moved


def test_settle_applies_each_limit():
    from topicfm_jax.sfm.refinement.keypoint_adjustment import settle

    start = np.zeros((4, 2), np.float32)
    aligned = np.ones((4, 2), np.float32)
    cost = np.array([0.1, 0.1, 0.9, 0.9], np.float32)
    sigma = np.array([0.1, 0.5, 0.1, 0.5], np.float32)
    for uncertain, keep in [("stay", [True, True, False, False]), ("leave", [True, False, False, False])]:
        pos, k, u = settle(start, aligned, cost, sigma, RefineOptions(max_cost=0.5, max_sigma_px=0.3,
                                                                      uncertain=uncertain))
        np.testing.assert_array_equal(u, [False, True, False, True])
        np.testing.assert_array_equal(k, keep)
        np.testing.assert_array_equal(pos[:, 0], [1, 0, 1, 0] if uncertain == "stay" else [1, 1, 1, 1])
    pos, k, u = settle(start, aligned, cost, sigma, RefineOptions(max_sigma_px=None))
    assert k.all() and not u.any() and (pos == 1).all()


def test_tracks_of_one_image_and_keypoints_without_matches_are_left_alone(scene):
    names = scene["names"]
    rng = np.random.default_rng(3)
    kp = {n: rng.uniform(20, 200, (5, 2)).astype(np.float32) for n in names[:2]}
    # a0-b0 and b0-a1: one component with two keypoints of image a; its weaker edge (b0-a1) is cut, and
    # a1 (then on its own) and the unmatched a2..a4, b1..b4 must not move
    sk = SceneKeypoints(kp, {}, {(names[0], names[1]): np.array([[0, 0], [1, 0]])},
                        {(names[0], names[1]): np.array([0.9, 0.2], np.float32)})
    tracks = scene_tracks(sk)
    assert tracks.num_tracks == 1 and tracks.split == 1
    out, _, stats = refine_keypoints(sk, tracks, DenseMaps("image", scene["images"]),
                                     RefineOptions(features="image", max_sigma_px=None))
    # b0 is the reference (its matches weigh 0.9 + 0.2), a0 the one observation adjusted
    np.testing.assert_array_equal(out.keypoints[names[0]][1:], kp[names[0]][1:])
    np.testing.assert_array_equal(out.keypoints[names[1]], kp[names[1]])
    assert stats.adjusted == 1


def test_empty_scene_and_scene_without_tracks_pass_through(scene):
    maps = DenseMaps("image", scene["images"])
    empty = SceneKeypoints({}, {}, {}, {})
    out, _, stats = refine_keypoints(empty, scene_tracks(empty), maps, RefineOptions(features="image"))
    assert out.keypoints == {} and out.matches == {} and stats.tracks == 0 and stats.maps_made == 0
    kp = {scene["names"][0]: np.array([[10.0, 12.0]], np.float32), scene["names"][1]: np.zeros((0, 2), np.float32)}
    lone = SceneKeypoints(kp, {}, {(scene["names"][0], scene["names"][1]): np.zeros((0, 2), np.int64)},
                          {(scene["names"][0], scene["names"][1]): np.zeros(0, np.float32)})
    out, _, stats = refine_keypoints(lone, scene_tracks(lone), maps, RefineOptions(features="image"))
    np.testing.assert_array_equal(out.keypoints[scene["names"][0]], kp[scene["names"][0]])
    assert stats.adjusted == 0 and stats.maps_made == 0


def test_align_recovers_shifts_of_a_smooth_texture():
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 2.0)
    fmap = jnp.asarray(patch_map(img))
    true = rng.uniform(20, 100, (300, 2)).astype(np.float32)
    start = true + rng.normal(0, 1.0, true.shape).astype(np.float32)
    xy, c0, c1, _ = align(fmap, jnp.asarray(start), sample(fmap, jnp.asarray(true)), jnp.ones(300, bool), 4.0)
    err = np.linalg.norm(np.asarray(xy) - true, axis=1)
    assert np.median(err) < 0.05 and np.all(np.asarray(c1) <= np.asarray(c0) + 1e-6)
    frozen, _, _, _ = align(fmap, jnp.asarray(start), sample(fmap, jnp.asarray(true)), jnp.zeros(300, bool), 4.0)
    np.testing.assert_array_equal(np.asarray(frozen), start)  # invalid points stay


@pytest.mark.parametrize("kw, flag", [({"mode": "sometimes"}, "--refine"), ({"bound_px": 0.0}, "--refine-bound"),
                                      ({"bound_px": -1.0}, "--refine-bound"),
                                      ({"features": "sift"}, "--refine-features"),
                                      ({"max_cost": 0.0}, "--refine-max-cost"),
                                      ({"max_sigma_px": -0.1}, "--refine-max-sigma"),
                                      ({"uncertain": "sometimes"}, "--refine-uncertain")])
def test_bad_options_name_their_flag(kw, flag):
    with pytest.raises(SfmInputError, match=flag):
        RefineOptions(**kw)


@pytest.mark.slow
def test_fine_maps_of_the_shipped_model_bring_keypoints_back(scene):
    from topicfm_jax.inference.matcher import Matcher

    sk, truth, is_ref = scene_keypoints_of(scene, seed=4)
    names = scene["names"]
    maps = DenseMaps("fine", scene["images"], Matcher.default())
    out, adj, stats = refine_keypoints(sk, scene_tracks(sk), maps, RefineOptions(max_sigma_px=None))
    moved = np.concatenate([~is_ref[n][:-1] for n in names])
    e0 = np.concatenate([errors(sk.keypoints, truth, names)[n][:-1] for n in names])[moved]
    e1 = np.concatenate([errors(out.keypoints, truth, names)[n][:-1] for n in names])[moved]
    assert np.median(e1) < np.median(e0) / 2, (np.median(e0), np.median(e1))
    scale = 1 / (2 * maps.get(names[0])[1].scale)  # image pixels per pixel as matched
    assert stats.maps_made == len(names) and stats.max_move_px <= RefineOptions().bound_px * scale.max() + 1e-3
    # the default limit on the standard error keeps most of these (textured, exact) observations
    kept = RefineOptions().max_sigma_px >= adj.sigma[adj.moved]
    assert kept.mean() > 0.5


def test_follow_keypoints_keeps_matches_on_the_keypoints_they_matched():
    from topicfm_jax.sfm.refinement.keypoint_adjustment import follow_keypoints

    before = np.array([[10.0, 10.0], [20.0, 10.0], [30.0, 30.0]], np.float32)
    after = before + np.array([[0.8, -0.6], [0.0, 0.0], [-1.5, 0.4]], np.float32)  # as a refinement moved them
    points = np.array([[10.0, 10.0], [20.4, 10.2], [30.0, 30.0], [50.0, 50.0]], np.float32)
    out = follow_keypoints(points, before, after, radius=1.0)
    np.testing.assert_array_equal(out[:3], after)  # each onto its keypoint's new place
    np.testing.assert_array_equal(out[3], points[3])  # near no keypoint: stays
    assert follow_keypoints(np.zeros((0, 2)), before, after, 1.0).shape == (0, 2)
