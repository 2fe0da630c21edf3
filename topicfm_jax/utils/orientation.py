"""EXIF orientation: the stored pixels of a photo and the upright picture a viewer shows.

Phones store a portrait photo as landscape pixels with an EXIF Orientation tag (0x0112) that says how to turn
them upright. The network must see the picture upright (TopicFM is not rotation invariant), while COLMAP, hloc
and image viewers describe a camera by the stored pixels (`pycolmap.import_images` reads the stored size and
never applies the tag). So the matcher reads images upright and every keypoint written for them is mapped back
to the stored frame (`ImageFrame.to_stored`).

The eight orientations, as numpy operations that take the stored array S [H, W] to what a viewer shows (PIL's
`ImageOps.exif_transpose` does the same):

    1 as is            2 S[:, ::-1]        3 S[::-1, ::-1]      4 S[::-1, :]
    5 S transposed     6 S turned 90 deg clockwise               7 S[::-1, ::-1] transposed
    8 S turned 90 deg counter-clockwise

2, 4, 5 and 7 mirror. A file tagged so (a front camera's selfie, shown as in a mirror) holds the sensor's
picture, and the viewer shows its mirror image, which no camera makes: TopicFM cannot match a mirror image with
photos of the scene, and no camera model (COLMAP's included) describes it. So here "upright" turns the stored
pixels by the rotation in the tag only (`TURN`: 2 -> 1, 4 -> 3, 5 -> 6, 7 -> 8): the picture stands upright
and stays the camera's; for the other four tags it is what a viewer shows.

Points are (x, y) = (column, row) with the origin at the centre of the top-left pixel (this package's and
hloc's convention), so that a pixel centre maps to a pixel centre.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

ORIENTATION_TAG = 0x0112
ORIENTATIONS = tuple(range(1, 9))
SWAPS_AXES = frozenset({5, 6, 7, 8})  # the upright picture is the stored one with width and height exchanged
MIRRORED = frozenset({2, 4, 5, 7})
TURN = {1: 1, 2: 1, 3: 3, 4: 3, 5: 6, 6: 6, 7: 8, 8: 8}  # an orientation's rotation, without its mirror


def exif_orientation(path: str | Path) -> int:
    """The EXIF Orientation (1-8) of an image file; 1 for a file without one, an unknown value, or a file
    PIL cannot open."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            value = int(im.getexif().get(ORIENTATION_TAG, 1))
    except Exception:  # noqa: BLE001 - no EXIF, not an image PIL reads: the pixels are taken as they are
        return 1
    return value if value in ORIENTATIONS else 1


def as_shown(image: np.ndarray, orientation: int) -> np.ndarray:
    """Stored pixels `image` [H, W, ...] with EXIF `orientation` as a viewer shows them (mirrors included)."""
    ops = {1: lambda s: s, 2: lambda s: s[:, ::-1], 3: lambda s: s[::-1, ::-1], 4: lambda s: s[::-1, :],
           5: lambda s: s.swapaxes(0, 1), 6: lambda s: np.rot90(s, -1), 7: lambda s: s[::-1, ::-1].swapaxes(0, 1),
           8: lambda s: np.rot90(s, 1)}
    return np.ascontiguousarray(ops[orientation](image))


def upright(image: np.ndarray, orientation: int) -> np.ndarray:
    """The upright picture [H', W', ...] of stored pixels `image` [H, W, ...] with EXIF `orientation`: turned by
    the tag's rotation, never mirrored (module doc)."""
    return as_shown(image, TURN[orientation])


@dataclasses.dataclass(frozen=True)
class ImageFrame:
    """How an image's stored pixels (width x height `stored_wh`) become its upright picture (EXIF `orientation`);
    maps points between the two frames."""

    orientation: int = 1
    stored_wh: tuple[int, int] = (0, 0)

    @property
    def turn(self) -> int:
        """The rotation that makes the picture upright (the orientation without its mirror)."""
        return TURN[self.orientation]

    @property
    def upright_wh(self) -> tuple[int, int]:
        w, h = self.stored_wh
        return (h, w) if self.turn in SWAPS_AXES else (w, h)

    @property
    def identity(self) -> bool:
        return self.turn == 1

    def to_upright(self, xy: np.ndarray) -> np.ndarray:
        """Points [N, 2] of the stored pixels -> the same points of the upright picture."""
        xy = np.asarray(xy)
        if self.identity:
            return xy
        W, H = self.stored_wh
        x, y = xy[..., 0], xy[..., 1]
        out = {3: (W - 1 - x, H - 1 - y), 6: (H - 1 - y, x), 8: (y, W - 1 - x)}[self.turn]
        return np.stack(out, -1).astype(xy.dtype, copy=False)

    def to_stored(self, xy: np.ndarray) -> np.ndarray:
        """Points [N, 2] of the upright picture -> the same points of the stored pixels."""
        xy = np.asarray(xy)
        if self.identity:
            return xy
        W, H = self.stored_wh
        x, y = xy[..., 0], xy[..., 1]
        out = {3: (W - 1 - x, H - 1 - y), 6: (y, H - 1 - x), 8: (W - 1 - y, x)}[self.turn]
        return np.stack(out, -1).astype(xy.dtype, copy=False)

    def rotation(self) -> np.ndarray:
        """[3, 3] M with [x_up, y_up, 1] = M [x_st, y_st, 1]: `to_upright` as a matrix, e.g. to compose a camera
        of the stored pixels with it (K_upright = M K_stored; a rotation in the image plane: det 1)."""
        e = np.eye(3)
        pts = np.stack([self.to_upright(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))], 0)[0]
        o, ex, ey = pts
        e[:2, 0], e[:2, 1], e[:2, 2] = ex - o, ey - o, o
        return e


def image_frame(path: str | Path, stored_wh: tuple[int, int] | None = None) -> ImageFrame:
    """The `ImageFrame` of an image file (`stored_wh`: its stored width and height, read from the file when
    not given and needed: a file without a tag maps points as they are, whatever its size)."""
    orientation = exif_orientation(path)
    if TURN[orientation] == 1 and stored_wh is None:
        return ImageFrame()
    if stored_wh is None:
        from PIL import Image

        with Image.open(path) as im:
            stored_wh = im.size
    return ImageFrame(orientation, (int(stored_wh[0]), int(stored_wh[1])))


__all__ = ["ORIENTATION_TAG", "ORIENTATIONS", "SWAPS_AXES", "MIRRORED", "TURN", "exif_orientation", "as_shown",
           "upright", "ImageFrame", "image_frame"]
