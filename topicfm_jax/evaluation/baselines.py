"""Classical baselines as evaluation "methods" (TopicFM's wrapper is in `evaluation.methods`).

A method is a callable `method(image0, image1) -> dict` on numpy images (uint8 or float, gray
[H, W] or RGB [H, W, 3], any size; made gray by `utils.images.to_gray_uint8`) returning
    keypoints0 [N, 2] float32, keypoints1 [N, 2] float32  (x, y) pixels of the images passed in,
    confidence [N] float32, sorted descending.

- SIFT: OpenCV SIFT (all keypoints), brute-force L2 2-NN, Lowe ratio test 0.8;
  confidence = 1 - d1/d2 (the ratio margin).
- ORB: OpenCV ORB (5000 keypoints), brute-force Hamming mutual nearest neighbours (cross-check);
  confidence = 1 - hamming / 256 (the descriptor has 256 bits).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from topicfm_jax.utils.images import to_gray_uint8

Method = Callable[[np.ndarray, np.ndarray], dict]

SIFT_RATIO = 0.8
ORB_FEATURES = 5000
ORB_BITS = 256


def empty_result() -> dict:
    return {
        "keypoints0": np.zeros((0, 2), np.float32),
        "keypoints1": np.zeros((0, 2), np.float32),
        "confidence": np.zeros((0,), np.float32),
    }


def _result(kp0, kp1, idx0, idx1, conf) -> dict:
    if len(idx0) == 0:
        return empty_result()
    pts0 = np.array([kp0[i].pt for i in idx0], dtype=np.float32)
    pts1 = np.array([kp1[j].pt for j in idx1], dtype=np.float32)
    conf = np.asarray(conf, dtype=np.float32)
    order = np.argsort(-conf, kind="stable")
    return {"keypoints0": pts0[order], "keypoints1": pts1[order], "confidence": conf[order]}


def sift_method(ratio: float = SIFT_RATIO, n_features: int = 0) -> Method:
    """SIFT + Lowe ratio test. n_features = 0 keeps every keypoint OpenCV detects."""

    def match(image0: np.ndarray, image1: np.ndarray) -> dict:
        sift = cv2.SIFT_create(nfeatures=n_features)
        kp0, d0 = sift.detectAndCompute(to_gray_uint8(image0), None)
        kp1, d1 = sift.detectAndCompute(to_gray_uint8(image1), None)
        if d0 is None or d1 is None or len(kp0) == 0 or len(kp1) < 2:
            return empty_result()
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
        idx0, idx1, conf = [], [], []
        for pair in knn:
            if len(pair) < 2:
                continue
            m, n = pair
            if n.distance > 0 and m.distance < ratio * n.distance:
                idx0.append(m.queryIdx)
                idx1.append(m.trainIdx)
                conf.append(1.0 - m.distance / n.distance)
        return _result(kp0, kp1, idx0, idx1, conf)

    match.__name__ = "sift"
    return match


def orb_method(n_features: int = ORB_FEATURES) -> Method:
    """ORB + mutual nearest neighbours in Hamming distance."""

    def match(image0: np.ndarray, image1: np.ndarray) -> dict:
        orb = cv2.ORB_create(nfeatures=n_features)
        kp0, d0 = orb.detectAndCompute(to_gray_uint8(image0), None)
        kp1, d1 = orb.detectAndCompute(to_gray_uint8(image1), None)
        if d0 is None or d1 is None or len(kp0) == 0 or len(kp1) == 0:
            return empty_result()
        ms = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d1)
        idx0 = [m.queryIdx for m in ms]
        idx1 = [m.trainIdx for m in ms]
        conf = [1.0 - m.distance / ORB_BITS for m in ms]
        return _result(kp0, kp1, idx0, idx1, conf)

    match.__name__ = "orb"
    return match
