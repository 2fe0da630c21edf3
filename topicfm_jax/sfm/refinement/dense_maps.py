"""Dense feature maps of a scene's images for the track refinement, made on demand and kept within a memory
bound.

- "fine" (the default): the backbone's 1/2-resolution map of the matcher (`Matcher.extract(...).feat_f`),
  the one TopicFM's fine stage refines with; image pixel p is map pixel p / (2 * scale); its pixels as
  matched are 2 map pixels.
- "image": the image itself, as zero-mean 5x5 patches per pixel (`featuremetric.patch_map`): direct
  photometric (NCC) alignment at the image's own resolution (its pixels are the image's).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io.images import frame_of, read_gray
from topicfm_jax.sfm.refinement.options import DEFAULT_CACHE_MB, FEATURES
from topicfm_jax.utils.lru import BoundedCache
from topicfm_jax.utils.orientation import ImageFrame


@dataclasses.dataclass(frozen=True)
class MapFrame:
    """An image's pixels (its stored frame, as the keypoints are) <-> the pixels of its dense map, made from the
    upright picture: the EXIF turn (`utils.orientation.ImageFrame`), then the map's scale [2]."""

    image: ImageFrame
    scale: np.ndarray

    def to_map(self, xy: np.ndarray) -> np.ndarray:
        return self.image.to_upright(np.asarray(xy, np.float32)) * self.scale

    def from_map(self, xy: np.ndarray) -> np.ndarray:
        return self.image.to_stored(np.asarray(xy, np.float32) / self.scale)


class DenseMaps:
    """Dense maps of the images of `image_dir`, made on demand and kept up to `cache_mb` (least recently
    used out first; at least one kept). `get(name)` -> (map [h, w, C] on the device, its `MapFrame` (image pixels
    of the stored frame <-> map pixels), stride: pixels of the image as matched per map pixel).

    features "fine" needs `matcher` (a `Matcher`, with the resize rule the matches were made with).
    """

    def __init__(self, features: str, image_dir: str | Path, matcher=None, cache_mb: float = DEFAULT_CACHE_MB):
        if features not in FEATURES:
            raise SfmInputError(f"--refine-features must be one of {', '.join(FEATURES)}, got {features!r}")
        if features == "fine" and matcher is None:
            raise ValueError("DenseMaps('fine') needs the matcher")
        self.features, self.image_dir, self.matcher = features, Path(image_dir), matcher
        self.cache = BoundedCache(max_bytes=int(cache_mb * 2**20), keep=1)
        self.made = 0
        self.seconds = 0.0

    def make(self, name: str) -> tuple:
        gray = read_gray(self.image_dir, name)
        frame = frame_of(self.image_dir, name)
        if self.features == "fine":
            feats = self.matcher.extract(gray, name)
            return feats.feat_f[0], MapFrame(frame, 1.0 / (2.0 * np.asarray(feats.scale, np.float32))), 2.0
        import jax.numpy as jnp

        from topicfm_jax.sfm.refinement.featuremetric import patch_map

        return jnp.asarray(patch_map(gray.astype(np.float32) / 255.0)), MapFrame(frame, np.ones(2, np.float32)), 1.0

    @property
    def peak_bytes(self) -> int:
        return self.cache.peak_bytes

    def get(self, name: str) -> tuple:
        item = self.cache.get(name)
        if item is None:
            t = time.perf_counter()
            item = self.make(name)
            self.seconds += time.perf_counter() - t
            self.made += 1
            self.cache.put(name, item)
        return item


__all__ = ["MapFrame", "DenseMaps"]
