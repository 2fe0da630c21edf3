"""User images -> network-ready arrays: gray float32, resized by the preset rule, padded to a size bucket.

`prepare_image` applies the input rules (`utils/images.to_gray_float`: dtypes and value ranges,
`InputError` / `InputWarning`) and the resize rule (`ResizeConfig` through `utils/images.resize_shape`,
sides floored to 16, cv2 INTER_LINEAR as the reference's loaders); `bucket_shape`, `common_bucket`
and `pad_stack` pad a batch to its compiled size with 1/8 masks of the real cells.
"""

from __future__ import annotations

import math

import numpy as np

from topicfm_jax.config import COARSE_STRIDE, NETWORK_MULTIPLE, ResizeConfig
from topicfm_jax.utils.images import InputError, resize_image, resize_shape, to_gray_float

MIN_SIZE = 64  # smallest side (after resize) that leaves cells inside the border removal


def resized_shape(h: int, w: int, rule: ResizeConfig) -> tuple[int, int]:
    """(H, W) after the resize rule, floored to the network multiple (16).

    mode 'longer'/'shorter': that side becomes `size` (never larger with only_downscale); 'none'
    keeps the size. The other side keeps the aspect ratio (rounded), then both are floored to 16.
    """
    return resize_shape(h, w, rule.mode, rule.size, NETWORK_MULTIPLE, rule.only_downscale)


def bucket_shape(h: int, w: int, bucket: int) -> tuple[int, int]:
    """(H, W) rounded up to multiples of `bucket` pixels (the padded, compiled size)."""
    return int(math.ceil(h / bucket) * bucket), int(math.ceil(w / bucket) * bucket)


def prepare_image(image, rule: ResizeConfig, name: str = "image") -> tuple[np.ndarray, tuple[float, float]]:
    """Any image -> (gray float32 [H', W'] resized by `rule` (cv2 INTER_LINEAR), (sx, sy) = (W / W', H / H')).

    Raises InputError when a side is under 16 px, or under MIN_SIZE after resizing.
    """
    g = to_gray_float(image, name)
    h, w = g.shape
    if min(h, w) < NETWORK_MULTIPLE:
        raise InputError(f"{name} is too small: {w}x{h} (WxH); each side of the image must be at least "
                         f"{NETWORK_MULTIPLE} px (use a larger image)")
    nh, nw = resized_shape(h, w, rule)
    if min(nh, nw) < MIN_SIZE:
        how = "no resize" if rule.mode == "none" or rule.size <= 0 else f"{rule.mode} side resized to {rule.size}"
        raise InputError(
            f"{name} is too small: {w}x{h} (WxH) becomes {nw}x{nh} for the network ({how}, floored to "
            f"multiples of {NETWORK_MULTIPLE}); each side must be at least {MIN_SIZE} px there "
            "(use a larger image, or a larger resize size)"
        )
    return resize_image(g, (nh, nw), "linear"), (w / nw, h / nh)


def common_bucket(shapes, bucket: int) -> tuple[int, int]:
    """The bucket that holds every (H, W) in `shapes`: the largest `bucket_shape` per side."""
    bs = [bucket_shape(h, w, bucket) for h, w in shapes]
    return max(s[0] for s in bs), max(s[1] for s in bs)


def pad_stack(images: list[np.ndarray], hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[H_k, W_k] images -> ([B, H, W] float32 zero-padded bottom/right, [B, H/8, W/8] bool real cells)."""
    ims = np.zeros((len(images), *hw), np.float32)
    masks = np.zeros((len(images), hw[0] // COARSE_STRIDE, hw[1] // COARSE_STRIDE), bool)
    for k, g in enumerate(images):
        ims[k, : g.shape[0], : g.shape[1]] = g
        masks[k, : g.shape[0] // COARSE_STRIDE, : g.shape[1] // COARSE_STRIDE] = True
    return ims, masks


__all__ = ["MIN_SIZE", "resized_shape", "bucket_shape", "prepare_image", "common_bucket", "pad_stack"]
