"""The one home of image reading, converting and resizing (numpy / OpenCV, no JAX).

Shapes are (H, W) = (rows, cols) everywhere in this module: `resize_shape(h, w, ...)` takes and
returns (H, W) and `resize_image(image, (H, W))` resizes to it. Keypoints elsewhere are (x, y).

- `read_image(path, name)`: a file -> RGB uint8 [H, W, 3] (or gray uint8 [H, W], as the reference
  reads images); `ImageReadError` names the file and what is wrong (also for a JPEG cut short,
  `jpeg_cut_short`, which OpenCV decodes with its missing part grey).
- `to_gray_float(image, name)`: the matcher's strict input rules (`INPUT_RANGES`, `input_scale`;
  `InputError`, `InputWarning`) -> float32 [H, W] in [0, 1].
- `to_gray_uint8(image)`, `to_rgb_uint8(image)`: lenient conversions for drawing and the classical
  baselines (uint8 as is; floats in [0, 1] scaled by 255, larger floats read as 0..255).
- `resize_shape(h, w, rule, size, ...)`: the one resize rule (the matcher's `ResizeConfig` modes and
  the evaluation protocols); `resize_image` applies it with OpenCV.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np


class InputError(ValueError):
    """An input the matcher cannot use (names the argument, expected and actual shapes)."""


class InputWarning(UserWarning):
    """An input the matcher uses but whose values look wrong for their type (e.g. 8-bit data in uint16)."""


class ImageReadError(OSError):
    """An image file that cannot be read: missing, not a file, or not decodable (names the file)."""


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

READABLE = "a PNG, JPEG, BMP, TIFF or WebP file"
FRAMES = ("upright", "stored")  # read_image's frames: EXIF orientation applied, or the pixels as stored


def read_image(path: str | Path, name: str = "image", gray: bool = False, frame: str = "upright") -> np.ndarray:
    """An image file -> RGB uint8 [H, W, 3], or with gray=True gray uint8 [H, W].

    frame: "upright" (the default) turns the stored pixels as the file's EXIF Orientation says, as a viewer
    shows the photo and as the matcher must see it, but never mirrors them (a mirrored tag's picture stays
    the camera's: `utils.orientation`); "stored" leaves them as stored, the frame COLMAP and hloc describe
    cameras in (`utils.orientation.image_frame(path).to_stored` maps upright points back).
    gray=True decodes straight to gray (cv2.IMREAD_GRAYSCALE, as the reference's loaders read
    images; for JPEG this differs slightly from converting the RGB picture). Raises ImageReadError
    `"<name>: ..."` naming the file when it is missing, not a file, not decodable, or a JPEG cut short
    (`jpeg_cut_short`: OpenCV would decode it without a word, the missing part grey).
    """
    p = Path(path)
    if not p.exists():
        raise ImageReadError(f"{name}: file not found: {p}")
    if not p.is_file():
        raise ImageReadError(f"{name}: {p} is not a file")
    if jpeg_cut_short(p):
        raise ImageReadError(f"{name}: {p} is an incomplete JPEG (cut short: no end-of-image marker after its "
                             "image data); copy or download the file again")
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    flags = (cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imread(str(p), flags)
    if img is None:
        raise ImageReadError(f"{name}: cannot read {p} as an image (OpenCV could not decode it); use {READABLE}")
    if frame == "upright":
        from topicfm_jax.utils.orientation import exif_orientation, upright

        img = upright(img, exif_orientation(p))
    return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


JPEG_SOI, JPEG_EOI, JPEG_SOS = b"\xff\xd8", b"\xff\xd9", 0xDA
JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # markers without a length field (TEM, RST0-7)


def jpeg_cut_short(path: str | Path) -> bool:
    """True for a JPEG file with no end-of-image marker (FF D9) after the start of its image data.

    OpenCV's decoder fills a truncated JPEG with grey and returns it. Inside the entropy-coded data a
    0xFF byte is always followed by 0x00 or a restart marker, so FF D9 there can only be the end; an
    EXIF thumbnail's own FF D9 comes before the first scan and is skipped. Cheap: the last two bytes
    first (most files end with FF D9); only a file that does not (trailing data, or cut short) is read
    through. False for anything that is not a JPEG, or whose markers do not parse (the decoder judges).
    """
    with open(path, "rb") as f:
        if f.read(2) != JPEG_SOI:
            return False
        f.seek(0, 2)
        if f.tell() >= 4:
            f.seek(-2, 2)
            if f.read(2) == JPEG_EOI:
                return False
        f.seek(0)
        data = f.read()
    pos = 2
    while pos + 4 <= len(data):  # the marker segments before the first scan (start of scan: FF DA)
        if data[pos] != 0xFF:
            return False
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
        elif marker in JPEG_STANDALONE:
            pos += 2
        elif marker == JPEG_SOS:
            return data.find(JPEG_EOI, pos) < 0
        else:
            pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return True  # cut short before the image data began


# --------------------------------------------------------------------------------------------
# Lenient conversions (drawing, classical baselines)
# --------------------------------------------------------------------------------------------


def _channels_last(image, name: str) -> np.ndarray:
    """[H, W] / [H, W, 1|3|4] -> [H, W] or [H, W, 3] (a single channel squeezed, alpha dropped)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[..., 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return img[..., :3]
    if img.ndim != 2:
        raise InputError(f"{name}: expected [H, W] or [H, W, 1|3|4], got shape {img.shape}")
    return img


def _as_uint8(img: np.ndarray) -> np.ndarray:
    """uint8 as is; other dtypes as floats, scaled by 255 when the maximum is <= 1, rounded, clipped to 0..255."""
    if img.dtype == np.uint8:
        return img
    f = img.astype(np.float32)
    if f.size and f.max() <= 1.0:
        f = f * 255.0
    return np.clip(np.round(f), 0, 255).astype(np.uint8)


def to_gray_uint8(image, name: str = "image") -> np.ndarray:
    """[H, W] / [H, W, 1|3|4], uint8 or float ([0, 1] or [0, 255]) -> [H, W] uint8 (cv2 RGB2GRAY)."""
    img = _as_uint8(_channels_last(image, name))
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def to_rgb_uint8(image, name: str = "image") -> np.ndarray:
    """[H, W] / [H, W, 1|3|4], uint8 or float ([0, 1] or [0, 255]) -> [H, W, 3] uint8 (gray repeated)."""
    img = _as_uint8(_channels_last(image, name))
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img)


# --------------------------------------------------------------------------------------------
# The matcher's strict conversion
# --------------------------------------------------------------------------------------------

FLOAT_TOLERANCE = 1e-3  # floats may exceed [0, 1] / [0, 255] by this much (rounding), then are clipped
INPUT_RANGES = {  # the one table of accepted image values (README "Errors and limits"); see `input_scale`
    "uint8": "0..255, divided by 255",
    "uint16": "0..65535, divided by 65535 (a warning when every value is <= 255: 8-bit data in a 16-bit array)",
    "other integers": "int8/16/32/64, uint32/64: must hold 0..255 (read as 8-bit, divided by 255); "
                      "anything else is refused: give 16-bit data as uint16",
    "floats": "float16/32/64, finite: [0, 1] as they are, or [0, 255] (divided by 255) when the maximum "
              "exceeds 1; below 0 or above 255 refused",
    "refused": "bool, complex and non-numeric arrays, NaN/inf, empty arrays",
}


def _range_text(lo: float, hi: float) -> str:
    return f"{lo:g}..{hi:g}"


def _numeric(a: np.ndarray) -> bool:
    return a.dtype != bool and (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating))


def input_scale(a: np.ndarray, name: str = "image") -> float:
    """The divisor that maps image array `a` (any dtype the matcher takes) to [0, 1], by `INPUT_RANGES`.

    Raises InputError (naming `name`, the dtype and the range of values seen) when the values do
    not fit the dtype's rule; warns (InputWarning) on a uint16 array holding only 0..255.
    """
    if not _numeric(a):
        raise InputError(f"{name}: expected a numeric image (uint8, uint16, other integers holding 0..255, or "
                         f"float), got dtype {a.dtype}")
    if a.size == 0:
        raise InputError(f"{name}: the image is empty (shape {a.shape})")
    if a.dtype == np.uint8:
        return 255.0
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise InputError(f"{name}: the image holds NaN or inf values")
    lo, hi = float(a.min()), float(a.max())
    if a.dtype == np.uint16:
        if 0 < hi <= 255:
            warnings.warn(f"{name}: uint16 image with values {_range_text(lo, hi)}: this looks like 8-bit data in a "
                          "16-bit array; it is read as 16-bit (divided by 65535, nearly black). Pass "
                          "image.astype(np.uint8) if it is 8-bit", InputWarning, stacklevel=4)
        return 65535.0
    if np.issubdtype(a.dtype, np.integer):
        if lo < 0 or hi > 255:
            raise InputError(f"{name}: {a.dtype} image with values {_range_text(lo, hi)}: integer images other than "
                             "uint8/uint16 must hold 0..255 (read as 8-bit); give 16-bit data as uint16 "
                             "(image.astype(np.uint16)), or floats in [0, 1]")
        return 255.0
    if lo < -FLOAT_TOLERANCE or hi > 255.0 + FLOAT_TOLERANCE:
        hint = " (for values in [-1, 1] pass (image + 1) / 2)" if lo >= -1 - FLOAT_TOLERANCE and hi <= 1 + 1e-3 else ""
        raise InputError(f"{name}: float image with values {_range_text(lo, hi)}: float images must lie in [0, 1] "
                         f"(or [0, 255]){hint}")
    return 1.0 if hi <= 1.0 + FLOAT_TOLERANCE else 255.0


def to_gray_float(image, name: str = "image") -> np.ndarray:
    """numpy/jax image [H, W] or [H, W, 1|3|4] -> float32 [H, W] in [0, 1].

    Values are read by the one table `INPUT_RANGES` (`input_scale`): uint8 / 255, uint16 / 65535,
    other integers holding 0..255 / 255, floats in [0, 1] as they are or in [0, 255] / 255; other
    values, NaN/inf and empty arrays raise InputError. RGB(A) is converted with the BT.601 weights
    (cv2 RGB2GRAY; alpha dropped).
    """
    a = np.asarray(image)
    if not _numeric(a):
        input_scale(a, name)  # raises: not numeric
    colour = a.ndim == 3 and a.shape[-1] in (1, 3, 4)
    if a.ndim != 2 and not colour:
        raise InputError(f"{name}: expected a gray [H, W] or colour [H, W, 3] image, got shape {a.shape}")
    if a.size == 0:
        raise InputError(f"{name}: the image is empty (shape {a.shape})")
    scale = input_scale(a[..., :3] if colour else a, name)
    if colour:
        if a.shape[-1] == 1:
            a = a[..., 0]
        else:
            a = np.ascontiguousarray(a[..., :3])
            if a.dtype not in (np.uint8, np.uint16, np.float32):
                a = a.astype(np.float32)
            a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    a = a.astype(np.float32)
    if scale != 1.0:
        a = a / scale
    return np.clip(a, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Resizing: one rule, (H, W) order
# --------------------------------------------------------------------------------------------

RESIZE_RULES = ("none", "longer", "shorter", "shorter_down", "fixed")


def resize_shape(h: int, w: int, rule: str, size: int = 0, multiple: int = 1, only_downscale: bool = False,
                 max_size: int | None = None) -> tuple[int, int]:
    """New (H, W) of an H x W image under a resize rule, each side floored to `multiple` (at least `multiple`).

    rule: 'longer' / 'shorter': that side becomes `size`, the other keeps the aspect ratio
    (Python round); with only_downscale the scale is capped at 1. 'shorter_down' is 'shorter' with
    only_downscale (HPatches). 'fixed': exactly (size * 3 // 4, size), a landscape 4:3 frame
    (ScanNet 480x640 for size 640). 'none', or size <= 0 with a scaling rule: the native size.
    max_size then caps the longer side (rounded again). The matcher uses multiple 16 (the network's),
    the evaluation protocols 8.
    """
    if rule not in RESIZE_RULES:
        raise InputError(f"resize_shape: unknown rule {rule!r}; expected one of {', '.join(RESIZE_RULES)}")
    if rule == "fixed":
        if size <= 0:
            raise InputError(f"resize_shape: rule 'fixed' needs size > 0, got {size}")
        nh, nw = size * 3 // 4, size
    else:
        s = 1.0
        if rule != "none" and size > 0:
            s = size / (max(h, w) if rule == "longer" else min(h, w))
            if only_downscale or rule == "shorter_down":
                s = min(s, 1.0)
        nh, nw = int(round(h * s)), int(round(w * s))
    if max_size is not None and max(nh, nw) > max_size:
        c = max_size / max(nh, nw)
        nh, nw = int(round(nh * c)), int(round(nw * c))
    return max(multiple, nh // multiple * multiple), max(multiple, nw // multiple * multiple)


INTERPOLATIONS = ("auto", "linear", "area")


def resize_image(image: np.ndarray, hw: tuple[int, int], interpolation: str = "auto") -> np.ndarray:
    """cv2.resize of [H, W(, C)] to hw = (H', W'); the image itself when the size is already hw.

    interpolation 'linear' (cv2.INTER_LINEAR, the reference's loaders and the matcher), 'area'
    (cv2.INTER_AREA), or 'auto' (the evaluation protocols): area when the result has fewer pixels,
    linear otherwise.
    """
    if interpolation not in INTERPOLATIONS:
        raise InputError(f"resize_image: interpolation must be one of {', '.join(INTERPOLATIONS)}, "
                         f"got {interpolation!r}")
    h, w = image.shape[:2]
    nh, nw = int(hw[0]), int(hw[1])
    if (nh, nw) == (h, w):
        return image
    if interpolation == "auto":
        interpolation = "area" if nh * nw < h * w else "linear"
    flag = cv2.INTER_AREA if interpolation == "area" else cv2.INTER_LINEAR
    return cv2.resize(image, (nw, nh), interpolation=flag)


__all__ = [
    "InputError", "InputWarning", "ImageReadError", "read_image", "jpeg_cut_short", "to_gray_uint8", "to_rgb_uint8",
    "INPUT_RANGES", "input_scale", "to_gray_float", "RESIZE_RULES", "resize_shape", "resize_image",
]
