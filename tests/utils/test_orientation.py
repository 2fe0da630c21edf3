"""EXIF orientation (utils.orientation, utils.images.read_image's frame): the eight orientations turn the stored
pixels as PIL and OpenCV turn them, and points map between the stored and the upright frame pixel centre to
pixel centre."""

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from topicfm_jax.utils.images import read_image
from topicfm_jax.utils.orientation import (
    MIRRORED,
    ORIENTATION_TAG,
    ORIENTATIONS,
    TURN,
    ImageFrame,
    as_shown,
    exif_orientation,
    image_frame,
    upright,
)


def tagged(path, pixels: np.ndarray, orientation: int, fmt: str):
    im = Image.fromarray(pixels)
    exif = Image.Exif()
    exif[ORIENTATION_TAG] = orientation
    im.save(path, format=fmt, exif=exif.tobytes(), **({"quality": 95} if fmt == "JPEG" else {}))
    return path


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_upright_pictures_as_pil_and_opencv_turn_them(tmp_path, orientation):
    rng = np.random.default_rng(orientation)
    stored = rng.integers(0, 255, (24, 40, 3), np.uint8)
    png = tagged(tmp_path / "a.png", stored, orientation, "PNG")
    assert exif_orientation(png) == orientation
    np.testing.assert_array_equal(read_image(png, frame="stored"), stored)
    turned = tagged(tmp_path / "b.png", stored, TURN[orientation], "PNG")  # the rotation alone, no mirror
    with Image.open(turned) as im:
        np.testing.assert_array_equal(read_image(png), np.asarray(ImageOps.exif_transpose(im).convert("RGB")))
    with Image.open(png) as im:  # a viewer's picture: the mirror too
        np.testing.assert_array_equal(as_shown(stored, orientation), np.asarray(ImageOps.exif_transpose(im)))
    gray = read_image(png, gray=True)
    assert gray.shape == read_image(png).shape[:2]
    jpg = tagged(tmp_path / "a.jpg", stored, orientation, "JPEG")  # OpenCV applies the tag of a JPEG itself
    ours = read_image(jpg)
    theirs = cv2.cvtColor(cv2.imread(str(jpg), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(as_shown(read_image(jpg, frame="stored"), orientation), theirs)
    if orientation not in MIRRORED:
        np.testing.assert_array_equal(ours, theirs)
    assert image_frame(jpg, stored.shape[1::-1]).upright_wh == (ours.shape[1], ours.shape[0])
    if TURN[orientation] != 1:  # the size is read when the points need it
        assert image_frame(jpg).stored_wh == (stored.shape[1], stored.shape[0])


@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_points_map_pixel_centre_to_pixel_centre_and_back(orientation):
    H, W = 7, 11
    stored = np.arange(H * W).reshape(H, W)
    up = upright(stored, orientation)
    frame = ImageFrame(orientation, (W, H))
    np.testing.assert_array_equal(up, as_shown(stored, TURN[orientation]))
    assert frame.upright_wh == (up.shape[1], up.shape[0])
    ys, xs = np.mgrid[0:H, 0:W]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    q = frame.to_upright(p)
    np.testing.assert_array_equal(up[q[:, 1].astype(int), q[:, 0].astype(int)], stored[ys.ravel(), xs.ravel()])
    np.testing.assert_allclose(frame.to_stored(q), p)
    sub = np.array([[2.25, 3.5], [0.0, 6.75]])  # sub-pixel points go the same way
    np.testing.assert_allclose(frame.to_stored(frame.to_upright(sub)), sub)
    M = frame.rotation()
    np.testing.assert_allclose((M @ np.c_[sub, np.ones(2)].T).T[:, :2], frame.to_upright(sub))
    assert np.isclose(np.linalg.det(M), 1)  # a rotation: the picture stays the camera's


def test_files_without_a_tag_are_as_stored(tmp_path):
    path = tmp_path / "plain.png"
    cv2.imwrite(str(path), np.zeros((5, 8), np.uint8))
    assert exif_orientation(path) == 1 and image_frame(path).identity
    assert image_frame(path, (8, 5)) == ImageFrame(1, (8, 5))
    assert exif_orientation(tmp_path / "missing.png") == 1
    with pytest.raises(ValueError, match="frame"):
        read_image(path, frame="sideways")
