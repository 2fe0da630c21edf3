"""Photometric augmentation of grayscale float images, on the host (numpy / OpenCV).

Deterministic given a `numpy.random.Generator`: the same generator state gives the same output.
Each operation is applied with its own probability, in this order: blur, brightness, contrast, gamma,
Gaussian noise, JPEG re-encoding. The image is clipped to [0, 1] after every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricConfig:
    """Probabilities and ranges of the photometric operations (all ranges inclusive, uniform)."""

    p_blur: float = 0.2
    blur_sigma: tuple[float, float] = (0.3, 1.5)  # Gaussian sigma, px
    p_brightness: float = 0.5
    brightness: tuple[float, float] = (-0.15, 0.15)  # additive
    p_contrast: float = 0.5
    contrast: tuple[float, float] = (0.7, 1.3)  # factor about the image mean
    p_gamma: float = 0.3
    gamma: tuple[float, float] = (0.7, 1.4)  # x ** gamma
    p_noise: float = 0.3
    noise_std: tuple[float, float] = (0.0, 0.03)
    p_jpeg: float = 0.2
    jpeg_quality: tuple[int, int] = (40, 95)

    def __post_init__(self):
        for name in ("p_blur", "p_brightness", "p_contrast", "p_gamma", "p_noise", "p_jpeg"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"PhotometricConfig.{name} must lie in [0, 1], got {p}")
        for name in ("blur_sigma", "brightness", "contrast", "gamma", "noise_std", "jpeg_quality"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(
                    f"PhotometricConfig.{name} must be (low, high) with low <= high, got {(lo, hi)}"
                )
        if self.blur_sigma[0] <= 0 or self.contrast[0] < 0 or self.gamma[0] <= 0 or self.noise_std[0] < 0:
            raise ValueError("blur_sigma and gamma must be > 0, contrast and noise_std >= 0")
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise ValueError(f"jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")


NO_AUGMENT = PhotometricConfig(p_blur=0, p_brightness=0, p_contrast=0, p_gamma=0, p_noise=0, p_jpeg=0)
# Wider ranges, each operation more often: exposure and tone changes like the illumination pairs of
# the homography benchmarks (a darkened or brightened copy of the same scene), plus more blur and noise.
STRONG_AUGMENT = PhotometricConfig(p_blur=0.3, blur_sigma=(0.3, 2.0), p_brightness=0.6, brightness=(-0.3, 0.3),
                                   p_contrast=0.6, contrast=(0.4, 1.6), p_gamma=0.5, gamma=(0.45, 2.2),
                                   p_noise=0.4, noise_std=(0.0, 0.04), p_jpeg=0.3, jpeg_quality=(30, 95))
PHOTOMETRIC_PRESETS = {"default": PhotometricConfig(), "strong": STRONG_AUGMENT, "none": NO_AUGMENT}


def _uniform(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    k = 2 * int(np.ceil(3 * sigma)) + 1
    return cv2.GaussianBlur(image, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """Encode [H, W] float [0, 1] as JPEG at `quality` and decode it back to float32."""
    u8 = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise RuntimeError("OpenCV failed to encode a JPEG")
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0


def photometric_augment(
    image: np.ndarray, rng: np.random.Generator, cfg: PhotometricConfig = PhotometricConfig()
) -> np.ndarray:
    """Randomly augment a grayscale image.

    image: [H, W] float in [0, 1]. rng: the generator to draw from (advanced in place).
    Returns a new [H, W] float32 array in [0, 1].
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"photometric_augment expects a grayscale [H, W] image, got shape {image.shape}")
    x = np.clip(image.astype(np.float32), 0.0, 1.0)
    if rng.random() < cfg.p_blur:
        x = np.clip(gaussian_blur(x, _uniform(rng, cfg.blur_sigma)), 0.0, 1.0)
    if rng.random() < cfg.p_brightness:
        x = np.clip(x + _uniform(rng, cfg.brightness), 0.0, 1.0)
    if rng.random() < cfg.p_contrast:
        m = float(x.mean())
        x = np.clip((x - m) * _uniform(rng, cfg.contrast) + m, 0.0, 1.0)
    if rng.random() < cfg.p_gamma:
        x = np.clip(x ** _uniform(rng, cfg.gamma), 0.0, 1.0)
    if rng.random() < cfg.p_noise:
        std = _uniform(rng, cfg.noise_std)
        x = np.clip(x + rng.normal(0.0, std, x.shape).astype(np.float32), 0.0, 1.0)
    if rng.random() < cfg.p_jpeg:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        x = jpeg_roundtrip(x, q)
    return x.astype(np.float32, copy=False)
