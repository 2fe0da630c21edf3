"""Matcher: any image in (size, dtype, gray/RGB, numpy/jax), original coordinates out, batching, compile cache.

Random 'small' weights with BatchNorm statistics calibrated on the test images, so that there are
plenty of (meaningless) matches to compare; threshold 0. Buckets are shared between tests to keep
compilations few: (192, 320) for the 333x517 / 192x320 / 300x500 images, (320, 320) for 250x250.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import textured_scene as scene

from topicfm_jax import checkpoint
from topicfm_jax.checkpoint import CheckpointError, save_model
from topicfm_jax.config import preset
from topicfm_jax.inference.matcher import Matcher
from topicfm_jax.inference.network import compile_count
from topicfm_jax.inference.preprocess import resized_shape
from topicfm_jax.utils.images import InputError

BIG = scene(420, 620, 0)
A0, A1 = BIG[:333, :517], BIG[40:373, 60:577]  # two overlapping 333x517 views
P2 = (scene(250, 250, 1), scene(250, 250, 1)[::-1].copy())  # another size (bucket 320x320)


@pytest.fixture(scope="module")
def m():
    return Matcher.random("small", threshold=0.0, calibrate_on=[A0, A1, *P2])


def assert_same(r, s, tol=1e-3):
    assert len(r) == len(s) > 0
    np.testing.assert_allclose(r.keypoints0, s.keypoints0, atol=tol)
    np.testing.assert_allclose(r.keypoints1, s.keypoints1, atol=tol)
    np.testing.assert_allclose(r.confidence, s.confidence, rtol=1e-3, atol=1e-7)
    np.testing.assert_array_equal(r.topic_map0, s.topic_map0)
    np.testing.assert_array_equal(r.topic_map1, s.topic_map1)
    np.testing.assert_array_equal(r.covisible_topics, s.covisible_topics)
    np.testing.assert_allclose(r.covisible_probs, s.covisible_probs, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_odd_size_result_in_original_coordinates(m):
    r = m(A0, A1)
    assert resized_shape(333, 517, m.cfg.resize) == (192, 320)
    assert r.scale0 == pytest.approx((517 / 320, 333 / 192))
    assert len(r) >= 20, "calibrated random weights should give many matches"
    assert r.keypoints0.shape == r.keypoints1.shape == (len(r), 2) and r.confidence.shape == (len(r),)
    assert np.all(np.diff(r.confidence) <= 0), "confidence must be sorted descending"
    # image0 keypoints are coarse cells (not refined): multiples of 8 in the resized image
    cells = r.keypoints0 / np.asarray(r.scale0, np.float32)
    np.testing.assert_allclose(cells, np.round(cells / 8) * 8, atol=1e-3)
    for kp in (r.keypoints0, r.keypoints1):
        assert kp.min() >= 0 and np.all(kp.max(axis=0) <= [517, 333])
    assert r.topic_map0.shape == r.topic_map1.shape == (24, 40)
    k = m.cfg.coarse.n_samples
    assert r.covisible_topics.shape == r.covisible_probs.shape == (k,)
    assert np.all(np.diff(r.covisible_probs) <= 0) and len(set(r.covisible_topics.tolist())) == k
    assert r.topic_map0.min() >= 0 and r.topic_map0.max() < m.cfg.coarse.n_topics


@pytest.mark.slow
def test_input_kinds_give_the_same_matches(m):
    ref = m(A0, A1)
    f0, f1 = A0.astype(np.float32) / 255, A1.astype(np.float32) / 255
    rgb0 = np.repeat(A0[..., None], 3, axis=2)
    rgba1 = np.concatenate([np.repeat(A1[..., None], 3, axis=2), np.full((*A1.shape, 1), 255, np.uint8)], axis=2)
    for a, b in [
        (f0, f1),  # float in [0, 1]
        (A0.astype(np.float64), A1.astype(np.float32)),  # float in [0, 255]
        (rgb0, rgba1),  # RGB / RGBA uint8
        (jnp.asarray(f0), jnp.asarray(A1)),  # jax arrays
        (A0[..., None], A1),  # [H, W, 1]
    ]:
        assert_same(m(a, b), ref, tol=1e-4)
    with pytest.raises(InputError, match="image0"):
        m(np.zeros((3, 333, 517), np.uint8), A1)  # CHW is not an image layout we guess


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_keypoints_scale_with_an_upscaled_image(m):
    a = scene(192, 320, 3)  # exactly the network size of the small preset: not resized
    up = np.repeat(np.repeat(a, 2, axis=0), 2, axis=1)  # 2x; INTER_LINEAR halving gives back `a` exactly
    same = m(a, a)
    assert len(same) > 0
    r = m(a, up)
    np.testing.assert_allclose(r.keypoints0, same.keypoints0, atol=1e-4)
    np.testing.assert_allclose(r.keypoints1, 2 * same.keypoints1, atol=1e-3)
    assert r.scale1 == (2.0, 2.0) and r.scale0 == (1.0, 1.0)
    r = m(up, a)
    np.testing.assert_allclose(r.keypoints0, 2 * same.keypoints0, atol=1e-3)
    np.testing.assert_allclose(r.keypoints1, same.keypoints1, atol=1e-4)
    np.testing.assert_allclose(r.confidence, same.confidence, rtol=1e-5)


@pytest.mark.slow
def test_batch_equals_each_pair_alone_across_sizes(m):
    p1 = (A0, A1)
    alone = [m(*p1), m(*P2)]
    both = m.match_batch([p1, P2])  # p1 padded from 192x320 to the 320x320 bucket
    assert m.last_timing["run_s"] > 0
    for a, b in zip(alone, both):
        assert_same(a, b)
    assert m.match_batch([]) == []


@pytest.mark.slow
def test_same_bucket_does_not_recompile(m):
    m(A0, A1)  # bucket (192, 320) x (192, 320), batch 1
    n = compile_count()
    b0, b1 = BIG[:300, :500], BIG[100:400, 100:600]  # other sizes, same bucket
    assert resized_shape(300, 500, m.cfg.resize) == (192, 320)
    m(b0, b1)
    m(A1, b0)
    assert compile_count() == n
    assert m.compile(1, (192, 320), (192, 320)) == 0.0  # cached
    m(A0, P2[0])  # bucket (192, 320) x (320, 320): a new executable
    assert compile_count() == n + 1
    m(A1, P2[1])
    assert compile_count() == n + 1


def test_too_small_or_bad_images_are_refused(m):
    with pytest.raises(InputError, match=r"image0 is too small: 10x10"):
        m(np.zeros((10, 10), np.uint8), A1)
    with pytest.raises(InputError, match=r"image1 is too small: 1000x30"):  # 30 px high -> 8 px after resize
        m(A0, np.zeros((30, 1000), np.uint8))
    with pytest.raises(InputError, match="NaN"):
        m(np.full((100, 100), np.nan, np.float32), A1)
    with pytest.raises(InputError, match="dtype"):
        m(np.zeros((100, 100), bool), A1)


def test_variables_must_fit_the_config(m):
    with pytest.raises(InputError, match=r"157 problems.*backbone/bn1/mean: variables \(32,\) vs config \(64,\)"):
        Matcher(preset("lite"), m.variables)
    with pytest.raises(InputError, match="bucket"):
        Matcher(m.cfg, m.variables, bucket=40)


def test_from_checkpoint_and_default(m, tmp_path, monkeypatch):
    d = save_model(tmp_path / "model", m.cfg, m.variables)
    loaded = Matcher.from_checkpoint(d)
    assert loaded.cfg == m.cfg
    assert_same(loaded(A0, A1), m(A0, A1), tol=0)
    with pytest.raises(CheckpointError, match="not found"):
        Matcher.from_checkpoint(tmp_path / "nowhere")
    monkeypatch.setattr(checkpoint, "WEIGHTS_ROOT", tmp_path / "no_weights")
    with pytest.raises(CheckpointError, match=r"topicfm-jax convert .*train"):
        Matcher.default()


def test_with_dtype_and_resize_keep_weights(m):
    b = m.with_dtype("bfloat16")
    assert b.cfg.compute_dtype == "bfloat16" and m.cfg.compute_dtype == "float32"
    assert b.variables is m.variables and b.cfg.match == m.cfg.match
    r = m.with_resize(dataclasses.replace(m.cfg.resize, size=160))
    assert r.prepare(A0)[0].shape == (96, 160) and m.prepare(A0)[0].shape == (192, 320)


def test_ransac_keyword_adds_an_inlier_mask(m):
    plain = m(A0, A1)
    assert plain.inliers is None and plain.ransac is None  # default: no check, results unchanged
    for kind, n_min in (("F", 8), ("H", 4)):
        r = m(A0, A1, ransac=kind)
        assert_same(r, plain)
        assert r.ransac == kind and r.inliers.dtype == bool and r.inliers.shape == (len(r),)
        np.testing.assert_array_equal(r.inliers, plain.checked(kind).inliers)  # the same check as on the result
        assert len(r) >= n_min and "ransac_s" in m.last_timing
    (b,) = m.match_batch([(A0, A1)], ransac="h", ransac_px=5.0)
    assert b.ransac == "H" and b.ransac_px == 5.0
    with pytest.raises(InputError, match="ransac must be"):
        m(A0, A1, ransac="homography")


def test_match_returns_the_reference_intermediates(m):
    """`match(..., return_intermediates=True)`: the parity route, NCHW features, compacted matches; the fine
    stage alone (`fine_at`) at those pairs gives the same fine keypoints."""
    from topicfm_jax.inference.intermediates import fine_at
    from topicfm_jax.inference.network import match

    g0, g1 = m.prepare(A0)[0], m.prepare(A1)[0]  # 192x320: coarse 24x40
    res, inter = match(m.variables, m.cfg, g0, g1, return_intermediates=True)
    n = int(np.asarray(res.valid).sum())
    assert n >= 20 and len(inter["mconf"]) == n and inter["b_ids"].dtype == np.int32
    c = inter["feat_c0"].shape[1]
    assert inter["feat_c0"].shape == (1, c, 24, 40) and inter["conf_matrix"].shape == (1, 24 * 40, 24 * 40)
    assert np.all(np.diff(inter["i_ids"]) >= 0), "matches ordered as the reference: i ascending"
    f0, f1 = (inter[k].transpose(0, 2, 3, 1) for k in ("feat_f0", "feat_f1"))
    fo = fine_at(m.variables, m.cfg, f0, f1, inter["b_ids"], inter["i_ids"], inter["j_ids"], (24, 40), (24, 40), 192)
    np.testing.assert_allclose(fo["mkpts0_f"], inter["mkpts0_f"], atol=1e-4)
    np.testing.assert_allclose(fo["mkpts1_f"], inter["mkpts1_f"], atol=1e-3)
