"""utils/images: the one image reader, the converters and the one resize rule ((H, W) order)."""

import cv2
import numpy as np
import pytest

from topicfm_jax.utils import images
from topicfm_jax.utils.images import (
    ImageReadError,
    InputError,
    jpeg_cut_short,
    read_image,
    resize_image,
    resize_shape,
    to_gray_float,
    to_gray_uint8,
    to_rgb_uint8,
)


def _rgb(h=24, w=40):
    """An RGB uint8 picture with distinct channels: red rises along x, green along y, blue constant."""
    x = np.linspace(0, 255, w)[None].repeat(h, 0)
    y = np.linspace(0, 255, h)[:, None].repeat(w, 1)
    return np.stack([x, y, np.full((h, w), 40.0)], -1).round().astype(np.uint8)


# -- reading --------------------------------------------------------------------------------------


def test_read_image_gives_rgb_in_h_w_3(tmp_path):
    rgb = _rgb()
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    got = read_image(path)
    assert got.shape == (24, 40, 3) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, rgb)  # RGB, not OpenCV's BGR
    gray = read_image(str(path), gray=True)
    assert gray.shape == (24, 40) and gray.dtype == np.uint8
    np.testing.assert_array_equal(gray, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))


def test_read_image_errors_name_the_argument_and_file(tmp_path):
    with pytest.raises(ImageReadError, match=r"image0: file not found: .*missing\.png"):
        read_image(tmp_path / "missing.png", "image0")
    with pytest.raises(ImageReadError, match=r"pair 3: .* is not a file"):
        read_image(tmp_path, "pair 3")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(ImageReadError, match=rf"image: cannot read {junk} as an image"):
        read_image(junk)
    assert issubclass(ImageReadError, OSError)


def _jpeg_bytes() -> bytes:
    from skimage import data

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    return buf.tobytes()


def test_a_jpeg_cut_short_is_refused_naming_the_file(tmp_path):
    whole = _jpeg_bytes()
    # an APP1 (EXIF-like) segment holding a thumbnail with its own end marker, before the image data
    thumb = b"Exif\x00\x00" + b"\xff\xd8\xff\xd9"
    with_thumb = whole[:2] + b"\xff\xe1" + (len(thumb) + 2).to_bytes(2, "big") + thumb + whole[2:]
    for tag, blob in (("plain", whole), ("thumb", with_thumb)):
        good, cut = tmp_path / f"{tag}.jpg", tmp_path / f"{tag}_half.jpg"
        good.write_bytes(blob)
        cut.write_bytes(blob[:len(blob) // 2])
        assert cv2.imread(str(cut)) is not None  # what OpenCV does alone: a picture, its lower half grey
        assert read_image(good).shape == (512, 512, 3) and not jpeg_cut_short(good)
        with pytest.raises(ImageReadError, match=rf"photo: {cut} is an incomplete JPEG \(cut short"):
            read_image(cut, "photo", gray=True)
    padded = tmp_path / "padded.jpg"  # data after the end marker (some cameras append it) is fine
    padded.write_bytes(whole + b"\x00" * 100)
    np.testing.assert_array_equal(read_image(padded), read_image(tmp_path / "plain.jpg"))
    for cut_at in (3, 30, len(whole) - 2, len(whole) - 1):  # in the headers, and just before the end
        (tmp_path / "c.jpg").write_bytes(whole[:cut_at])
        assert jpeg_cut_short(tmp_path / "c.jpg"), cut_at
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), _rgb())
    png.write_bytes(png.read_bytes()[:-20])
    assert not jpeg_cut_short(png)  # not a JPEG: OpenCV refuses a cut PNG itself
    with pytest.raises(ImageReadError, match="cannot read"):
        read_image(png)


# -- lenient converters ---------------------------------------------------------------------------


def test_to_rgb_uint8_channels_and_ranges():
    g = np.arange(12, dtype=np.uint8).reshape(3, 4)
    out = to_rgb_uint8(g)
    assert out.shape == (3, 4, 3) and all((out[..., c] == g).all() for c in range(3))
    np.testing.assert_array_equal(to_rgb_uint8(g[..., None]), out)
    rgba = np.dstack([_rgb(), np.full((24, 40), 7, np.uint8)])
    np.testing.assert_array_equal(to_rgb_uint8(rgba), _rgb())  # alpha dropped, channel order kept
    f01 = np.array([[0.0, 0.5, 1.0, 0.002]])
    np.testing.assert_array_equal(to_rgb_uint8(f01)[..., 0], [[0, 128, 255, 1]])  # [0, 1] scaled, rounded
    f255 = np.array([[0.0, 2.4, 2.6, 300.0, -5.0]])
    np.testing.assert_array_equal(to_rgb_uint8(f255)[..., 0], [[0, 2, 3, 255, 0]])  # [0, 255] kept, clipped
    with pytest.raises(ValueError, match=r"image: expected \[H, W\] or \[H, W, 1\|3\|4\], got shape \(4, 4, 2\)"):
        to_rgb_uint8(np.zeros((4, 4, 2)))
    with pytest.raises(InputError, match=r"img: .*shape \(2, 2, 2, 2\)"):
        to_rgb_uint8(np.zeros((2, 2, 2, 2)), "img")


def test_to_gray_uint8_uses_rgb_weights():
    rgb = _rgb()
    np.testing.assert_array_equal(to_gray_uint8(rgb), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    assert not np.array_equal(to_gray_uint8(rgb), cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY))  # RGB, not BGR
    np.testing.assert_array_equal(to_gray_uint8(rgb / 255.0), to_gray_uint8(rgb))
    g = np.arange(6, dtype=np.uint8).reshape(2, 3)
    np.testing.assert_array_equal(to_gray_uint8(g[..., None]), g)
    with pytest.raises(ValueError, match="shape"):
        to_gray_uint8(np.zeros((4, 4, 2), np.uint8))


def test_to_gray_float_is_the_strict_rule():
    rgb = _rgb()
    want = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    np.testing.assert_allclose(to_gray_float(rgb), want)
    np.testing.assert_allclose(to_gray_float(rgb.astype(np.float32)), want, atol=1 / 255)  # not rounded to 8 bits
    assert to_gray_float(rgb).dtype == np.float32
    with pytest.raises(InputError, match=r"image1: expected a gray \[H, W\] or colour \[H, W, 3\] image"):
        to_gray_float(np.zeros((4, 4, 2)), "image1")
    with pytest.raises(InputError, match=r"dtype bool"):
        to_gray_float(np.zeros((4, 4), bool))
    assert set(images.INPUT_RANGES) == {"uint8", "uint16", "other integers", "floats", "refused"}


# -- the one resize rule ----------------------------------------------------------------------------


def test_resize_shape_is_h_w_in_and_out():
    # a portrait image: H 1000 > W 700. Shorter side (W) to 480: H = 685.7 -> 686 -> 680 (multiple 8)
    assert resize_shape(1000, 700, "shorter_down", 480, 8) == (680, 480)
    assert resize_shape(700, 1000, "shorter_down", 480, 8) == (480, 680)
    assert resize_shape(301, 403, "shorter_down", 480, 8) == (296, 400)  # no upscaling; floor to 8
    assert resize_shape(301, 403, "shorter", 480, 8) == (480, 640)  # 'shorter' may upscale: 642.6 -> 640
    assert resize_shape(301, 403, "shorter", 480, 8, only_downscale=True) == (296, 400)
    assert resize_shape(1000, 1600, "longer", 1200, 8) == (744, 1200)  # 750 -> 744
    assert resize_shape(968, 1296, "fixed", 640, 8) == (480, 640)  # landscape 4:3, whatever the input
    assert resize_shape(1296, 968, "fixed", 640, 8) == (480, 640)
    assert resize_shape(968, 1296, "fixed", 640, 8, max_size=320) == (240, 320)
    assert resize_shape(333, 517, "none", 0, 16) == (320, 512)  # floored to the network multiple


def test_resize_shape_rounds_then_floors():
    # longer 640 of 333x517: 333 * 640 / 517 = 412.2 -> 412 -> 400 at multiple 16 (408 at 8, 412 at 1)
    assert resize_shape(333, 517, "longer", 640, 16) == (400, 640)
    assert resize_shape(333, 517, "longer", 640, 8) == (408, 640)
    assert resize_shape(333, 517, "longer", 640) == (412, 640)
    # round half to even as Python's round: 10 * 1.25 = 12.5 -> 12, 14 * 1.25 = 17.5 -> 18
    assert resize_shape(10, 16, "longer", 20) == (12, 20)
    assert resize_shape(14, 16, "longer", 20) == (18, 20)
    # max_size scales both sides again, rounding each
    assert resize_shape(999, 1000, "none", max_size=500) == (500, 500)
    # a side never drops below one multiple
    assert resize_shape(10, 2000, "longer", 640, 16) == (16, 640)
    assert resize_shape(10, 20, "longer", 0, 1) == (10, 20)  # size 0: native


def test_resize_shape_errors():
    with pytest.raises(InputError, match=r"unknown rule 'bogus'.*shorter_down"):
        resize_shape(10, 10, "bogus")
    with pytest.raises(InputError, match=r"'fixed' needs size > 0"):
        resize_shape(10, 10, "fixed")


def test_resize_image_takes_h_w_and_picks_the_filter():
    img = _rgb(40, 60)
    out = resize_image(img, (20, 30))
    assert out.shape == (20, 30, 3)
    np.testing.assert_array_equal(out, cv2.resize(img, (30, 20), interpolation=cv2.INTER_AREA))  # shrink: area
    up = resize_image(img, (50, 90))
    np.testing.assert_array_equal(up, cv2.resize(img, (90, 50), interpolation=cv2.INTER_LINEAR))  # grow: linear
    lin = resize_image(img, (20, 30), "linear")
    np.testing.assert_array_equal(lin, cv2.resize(img, (30, 20), interpolation=cv2.INTER_LINEAR))
    assert resize_image(img, (40, 60)) is img
    with pytest.raises(InputError, match=r"interpolation must be one of auto, linear, area, got 'cubic'"):
        resize_image(img, (20, 30), "cubic")


def test_geometry_and_matcher_use_the_one_rule():
    from topicfm_jax import geometry as geo
    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.inference.preprocess import resized_shape

    img = _rgb(301, 403)
    out, rs = geo.protocol_resize(img, "shorter_down", 240)
    assert out.shape[:2] == (240, 320) == resize_shape(301, 403, "shorter_down", 240, 8)
    assert rs.native == (403, 301) and rs.new == (320, 240)  # Resize keeps (w, h) sizes, as OpenCV's dsize
    np.testing.assert_array_equal(out, resize_image(img, (240, 320)))
    rule = ResizeConfig("longer", 640, False)
    assert resized_shape(333, 517, rule) == resize_shape(333, 517, "longer", 640, 16)
