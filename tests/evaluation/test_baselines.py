"""SIFT / ORB methods (evaluation.baselines) and the TopicFM wrapper (evaluation.methods) on synthetic
warps of a scikit-image photo."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import skimage.data

from topicfm_jax import geometry as geo
from topicfm_jax.evaluation import baselines, methods
from topicfm_jax.utils import images

H = np.array([[0.95, 0.08, 15.0], [-0.06, 1.0, 10.0], [5e-5, -3e-5, 1.0]])


@pytest.fixture(scope="module")
def pair():
    img = skimage.data.astronaut()  # 512x512 RGB uint8
    img = cv2.resize(img, (384, 320), interpolation=cv2.INTER_AREA)
    return img, cv2.warpPerspective(img, H, (384, 320))


def _check_format(m):
    k0, k1, c = m["keypoints0"], m["keypoints1"], m["confidence"]
    assert k0.dtype == np.float32 and k1.dtype == np.float32 and c.dtype == np.float32
    assert k0.ndim == 2 and k0.shape[1] == 2 and k0.shape == k1.shape and c.shape == (len(k0),)
    assert np.all(np.diff(c) <= 0), "confidence must be sorted descending"
    assert np.all((c >= 0) & (c <= 1))


@pytest.mark.parametrize("make", [baselines.sift_method, baselines.orb_method])
def test_methods_find_the_warp(pair, make):
    img0, img1 = pair
    m = make()(img0, img1)
    _check_format(m)
    assert len(m["confidence"]) > 50
    err = geo.reprojection_errors(H, m["keypoints0"], m["keypoints1"])
    assert np.mean(err < 3) > 0.7  # coordinates are (x, y) pixels of the images passed in
    # the most confident half is at least as accurate as the whole set
    half = len(err) // 2
    assert np.mean(err[:half] < 3) >= np.mean(err < 3) - 0.05


@pytest.mark.parametrize("make", [baselines.sift_method, baselines.orb_method])
def test_input_types_agree(pair, make):
    img0, img1 = pair
    method = make()
    a = method(img0, img1)
    b = method(img0.astype(np.float32) / 255.0, img1.astype(np.float32) / 255.0)  # float in [0, 1]
    c = method(cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY), cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY))
    for other in (b, c):
        np.testing.assert_array_equal(a["keypoints0"], other["keypoints0"])
        np.testing.assert_array_equal(a["confidence"], other["confidence"])


def test_orb_is_mutual_nn_and_sift_ratio(pair):
    img0, img1 = pair
    m = baselines.orb_method()(img0, img1)
    # mutual nearest neighbours: no keypoint index is used twice, hence no repeated location pair
    assert len(np.unique(m["keypoints0"], axis=0)) >= len(m["keypoints0"]) * 0.95
    s = baselines.sift_method(ratio=0.8)(img0, img1)
    strict = baselines.sift_method(ratio=0.6)(img0, img1)
    assert len(strict["confidence"]) < len(s["confidence"])
    assert s["confidence"].min() > 1 - 0.8 - 1e-6  # confidence = 1 - ratio > 0.2


@pytest.mark.parametrize("make", [baselines.sift_method, baselines.orb_method])
def test_flat_images_give_empty_result(make):
    flat = np.full((64, 80), 128, np.uint8)
    m = make()(flat, flat)
    _check_format(m)
    assert len(m["confidence"]) == 0


@pytest.mark.parametrize("make", [baselines.sift_method, baselines.orb_method])
def test_gray_conversion_errors(make):
    bad = np.zeros((4, 4, 2), np.uint8)
    with pytest.raises(ValueError, match="shape"):
        images.to_gray_uint8(bad)  # the conversion the baselines use
    with pytest.raises(ValueError, match="shape"):
        make()(bad, bad)


def test_topicfm_wrapper_sorts_and_checks():
    res = SimpleNamespace(
        keypoints0=np.array([[1, 2], [3, 4], [5, 6]], np.float64),
        keypoints1=np.array([[7, 8], [9, 10], [11, 12]], np.float64),
        confidence=np.array([0.2, 0.9, 0.5]),
        topic_map0=np.zeros((2, 2), int),
        topic_map1=np.ones((2, 2), int),
        covisible_topics=np.array([0, 1]),
    )
    m = methods.topicfm_method(lambda a, b: res)(None, None)
    _check_format(m)
    np.testing.assert_array_equal(m["keypoints0"], [[3, 4], [5, 6], [1, 2]])
    np.testing.assert_array_equal(m["keypoints1"], [[9, 10], [11, 12], [7, 8]])
    assert m["topic_map1"].shape == (2, 2)
    bad = SimpleNamespace(keypoints0=np.zeros((3, 2)), keypoints1=np.zeros((2, 2)), confidence=np.zeros(3))
    with pytest.raises(ValueError, match="keypoints1"):
        methods.topicfm_method(lambda a, b: bad)(None, None)


def test_build_methods_order_labels_and_errors():
    built, about = methods.build_methods(" orb, sift ")
    assert list(built) == ["orb", "sift"] and list(about) == ["orb", "sift"]
    assert "Lowe ratio 0.8" in about["sift"] and "5000 kpts" in about["orb"]
    assert built["sift"].__name__ == "sift" and built["orb"].__name__ == "orb"
    assert methods.build_methods("") == ({}, {})
    with pytest.raises(SystemExit, match="needs --weights"):
        methods.build_methods("topicfm")
    with pytest.raises(SystemExit, match="unknown method 'surf'; choose from topicfm, sift, orb"):
        methods.build_methods("sift,surf")
    with pytest.raises(ValueError, match="weights directory or a random preset"):
        methods.load_topicfm()
