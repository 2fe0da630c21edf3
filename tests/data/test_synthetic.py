"""Synthetic homography pairs and photometric augmentation."""

import dataclasses

import cv2
import numpy as np
import pytest

from topicfm_jax.data.augment import NO_AUGMENT, PhotometricConfig, jpeg_roundtrip, photometric_augment
from topicfm_jax.data.synthetic import (
    HomographyConfig,
    SyntheticPairs,
    available_skimage_photos,
    collate,
    list_images,
    synthetic_gt,
)

SIZE = (96, 128)


def _texture(seed=0, shape=(300, 400), sigma=3.0):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), sigma)
    return (t - t.min()) / (t.max() - t.min())


def _blobs(shape=(300, 400)):
    """A dark photo with bright Gaussian blobs on a grid (a few of them land in every crop)."""
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    img = np.zeros(shape, np.float32)
    for cy in range(20, shape[0], 45):
        for cx in range(20, shape[1], 45):
            img += np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 3.0**2))
    return np.clip(img, 0, 1)


def _check_item(it, size=SIZE):
    h, w = size
    assert set(it) == {"image0", "image1", "H_0to1", "mask0", "mask1"}
    for k in ("image0", "image1"):
        assert it[k].shape == (h, w) and it[k].dtype == np.float32
        assert 0.0 <= it[k].min() and it[k].max() <= 1.0
    assert it["H_0to1"].shape == (3, 3) and it["H_0to1"].dtype == np.float32
    for k in ("mask0", "mask1"):
        assert it[k].shape == (h // 8, w // 8) and it[k].dtype == bool
    assert it["mask0"].all()


def test_default_source_is_skimage_photos():
    names = available_skimage_photos()
    assert {"astronaut", "camera", "coffee"} <= set(names)
    ds = SyntheticPairs(size=SIZE, length=7)
    assert ds.num_photos == len(names) and len(ds) == 7
    it = ds[3]
    _check_item(it)
    assert it["image0"].std() > 0.02 and it["mask1"].mean() > 0.2
    with pytest.raises(IndexError):
        ds[7]
    np.testing.assert_array_equal(ds[-1]["image1"], ds[6]["image1"])


def test_deterministic_in_seed_and_index_and_random_access():
    src = [_texture(0), _texture(1, (200, 500))]
    a = SyntheticPairs(src, size=SIZE, seed=5)
    b = SyntheticPairs(src, size=SIZE, seed=5)
    first = {k: v.copy() for k, v in a[11].items()}
    _ = a[2], a[40]  # other items in between change nothing
    for k in first:
        np.testing.assert_array_equal(first[k], a[11][k])
        np.testing.assert_array_equal(first[k], b[11][k])
    assert not np.array_equal(a[11]["H_0to1"], a[12]["H_0to1"])
    assert not np.array_equal(a[11]["H_0to1"], SyntheticPairs(src, size=SIZE, seed=6)[11]["H_0to1"])


def _backwarp_error(it, H):
    """Mean |image1(H p) - image0(p)| over image0 pixels p mapped into real image1 cells."""
    im0, im1 = it["image0"], it["image1"]
    h, w = im0.shape
    H = np.asarray(H, np.float64)
    back = cv2.warpPerspective(im1, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    ys, xs = np.mgrid[0:h, 0:w]
    p = cv2.perspectiveTransform(np.stack([xs, ys], -1).reshape(-1, 1, 2).astype(np.float64), H).reshape(
        h, w, 2
    )
    m = (p[..., 0] >= 1) & (p[..., 0] <= w - 2) & (p[..., 1] >= 1) & (p[..., 1] <= h - 2)
    real1 = np.kron(it["mask1"], np.ones((8, 8), bool))
    m &= real1[
        np.clip(np.round(p[..., 1]).astype(int), 0, h - 1), np.clip(np.round(p[..., 0]).astype(int), 0, w - 1)
    ]
    assert m.mean() > 0.2
    return float(np.abs(back - im0)[m].mean())


def test_H_maps_image0_pixels_onto_image1():
    ds = SyntheticPairs([_texture()], size=SIZE, seed=3, photometric=None)
    shift = np.array([[1, 0, 1.0], [0, 1, 0], [0, 0, 1]])  # one pixel off
    for k in range(4):
        it = ds[k]
        assert not np.allclose(it["H_0to1"], np.eye(3), atol=1e-2)
        e_true, e_off = _backwarp_error(it, it["H_0to1"]), _backwarp_error(it, shift @ it["H_0to1"])
        assert e_true < 0.012 and 4 * e_true < e_off, (k, e_true, e_off)


def _peaks(img, thr=0.5):
    """Sub-pixel centroids of bright blobs (3x3 local maxima above thr)."""
    dil = cv2.dilate(img, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero((img == dil) & (img > thr))
    out = []
    for y, x in zip(ys, xs):
        if 3 <= y < img.shape[0] - 3 and 3 <= x < img.shape[1] - 3:
            win = img[y - 3 : y + 4, x - 3 : x + 4]
            gy, gx = np.mgrid[-3:4, -3:4]
            out.append([x + (win * gx).sum() / win.sum(), y + (win * gy).sum() / win.sum()])
    return np.array(out, np.float64).reshape(-1, 2)


def test_H_maps_blob_centres_with_perspective_transform():
    geo = HomographyConfig(max_rotation_deg=20, scale_range=(0.9, 1.1), crop_scale_range=(0.6, 0.8))
    ds = SyntheticPairs([_blobs()], size=SIZE, seed=1, photometric=None, geometry=geo)
    checked = 0
    for k in range(3):
        it = ds[k]
        p0, p1 = _peaks(it["image0"]), _peaks(it["image1"])
        assert len(p0) >= 2 and len(p1) >= 2
        w0 = cv2.perspectiveTransform(p0[:, None], it["H_0to1"].astype(np.float64))[:, 0]
        for q in w0:
            d = np.linalg.norm(p1 - q, axis=1)
            if 6 <= q[0] < SIZE[1] - 6 and 6 <= q[1] < SIZE[0] - 6 and d.min() < 5:
                assert d.min() < 0.6, (k, q, d.min())
                checked += 1
    assert checked >= 4


def _similarity_only(zoom, crop_scale):
    return HomographyConfig(max_rotation_deg=0.0, scale_range=(zoom, zoom), max_translation=0.0,
                            max_perspective=0.0, crop_scale_range=(crop_scale, crop_scale),
                            min_valid_fraction=0.0, max_tries=1)


def _detail(img):
    """Mean absolute Laplacian of the central half (away from any black border)."""
    h, w = img.shape
    lap = cv2.Laplacian(img.astype(np.float32), cv2.CV_32F)
    return float(np.abs(lap[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]).mean())


def test_zoomed_in_image1_keeps_the_photos_detail():
    """A 4x zoom of a photo 4x larger than the output: image1 is rendered from the photo itself,
    not by magnifying image0 (which has averaged the fine texture away), and H still holds."""
    photo = _texture(seed=5, shape=(96 * 4 + 8, 128 * 4 + 8), sigma=1.0)
    ds = SyntheticPairs([photo], size=SIZE, seed=0, photometric=None, geometry=_similarity_only(4.0, 1.0))
    it = ds[0]
    np.testing.assert_allclose(np.linalg.det(it["H_0to1"][:2, :2].astype(np.float64)), 16.0, rtol=1e-3)
    magnified = cv2.warpPerspective(it["image0"], it["H_0to1"].astype(np.float64), SIZE[::-1],
                                    flags=cv2.INTER_LINEAR)
    assert _detail(it["image1"]) > 3 * _detail(magnified), (_detail(it["image1"]), _detail(magnified))
    # and H still holds: at the scale image0 resolves, image1 is image0 magnified
    def coarse(x):
        return cv2.GaussianBlur(x, (0, 0), 6.0)[16:-16, 16:-16].ravel()

    assert np.corrcoef(coarse(it["image1"]), coarse(magnified))[0, 1] > 0.9
    shifted = np.roll(magnified, 8, axis=1)
    assert np.corrcoef(coarse(it["image1"]), coarse(shifted))[0, 1] < 0.7


def test_zoomed_out_image1_does_not_alias():
    """A fine grating (period 3.3 px) at image0's 1:1 scale, zoomed out 3x in image1: above image1's
    Nyquist limit, so area-resizing first leaves it near flat grey, where a bilinear warp would alias
    it."""
    xs = np.arange(128 * 2, dtype=np.float32)  # crop_scale 0.5 of 256 px: image0 is exactly 1:1
    grating = 0.5 + 0.5 * np.sin(2 * np.pi * xs / 3.3)
    photo = np.tile(grating, (200, 1)).astype(np.float32)
    ds = SyntheticPairs([photo], size=SIZE, seed=0, photometric=None, geometry=_similarity_only(1 / 3, 0.5))
    it = ds[0]
    im0, im1, m1 = it["image0"], it["image1"], it["mask1"]
    assert im0.std() > 0.2  # image0 shows the grating (about 1:1; a pure sine has std 0.35)
    inside = np.kron(m1, np.ones((8, 8), bool))
    assert inside.mean() > 0.05
    # the same grating sampled bilinearly every 3 px (what a direct warp does) keeps a strong pattern
    direct = cv2.warpAffine(photo, np.float32([[3, 0, 0], [0, 3, 0]]), (40, 40),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    assert im1[inside].std() < 0.05 < direct.std(), (im1[inside].std(), direct.std())


def test_mild_fraction_mixes_default_ranges_into_wide_warps():
    wide = HomographyConfig(max_rotation_deg=60, scale_range=(0.5, 2.0), max_perspective=0.15,
                            crop_scale_range=(0.6, 0.8), mild_fraction=0.3)
    mild = wide.mild()
    d = HomographyConfig()
    assert (mild.max_rotation_deg, mild.scale_range, mild.max_perspective, mild.mild_fraction) == (
        d.max_rotation_deg, d.scale_range, d.max_perspective, 0.0)
    assert mild.crop_scale_range == (0.6, 0.8)  # the other ranges are kept
    rng = np.random.default_rng(0)
    draws = [wide.draw(rng) for _ in range(2000)]
    share = np.mean([g == mild for g in draws])
    assert abs(share - 0.3) < 0.04 and all(g in (mild, wide) for g in draws)
    # no mixing draws nothing: the pair stream of a config without it is unchanged
    rng = np.random.default_rng(1)
    assert HomographyConfig().draw(rng) == HomographyConfig()
    assert rng.uniform() == np.random.default_rng(1).uniform()
    # every pair of a fully mild run keeps its zoom inside the mild range (measured at image0's centre)
    ds = SyntheticPairs([_texture()], size=SIZE, seed=3, photometric=None,
                        geometry=HomographyConfig(scale_range=(2.5, 3.0), max_perspective=0.0, mild_fraction=1.0))
    c = np.array([(SIZE[1] - 1) / 2, (SIZE[0] - 1) / 2])
    for k in range(4):
        Hm = ds[k]["H_0to1"].astype(np.float64)
        p = cv2.perspectiveTransform(np.array([[c, c + [1, 0], c + [0, 1]]]), Hm)[0]
        zoom = np.sqrt(abs(np.cross(p[1] - p[0], p[2] - p[0])))
        assert 0.8 - 0.05 < zoom < 1.25 + 0.05, (k, zoom)
    with pytest.raises(ValueError, match="mild_fraction"):
        HomographyConfig(mild_fraction=1.5)


def test_mask1_marks_cells_made_of_in_photo_pixels_and_gt_respects_it():
    ones = np.ones((200, 260), np.float32)
    geo = HomographyConfig(max_translation=0.3, scale_range=(0.7, 1.0), min_valid_fraction=0.0, max_tries=1)
    ds = SyntheticPairs([ones], size=SIZE, seed=0, photometric=None, geometry=geo)
    items = [ds[k] for k in range(4)]
    assert any(not it["mask1"].all() for it in items)  # some image1 cells come from outside
    for it in items:
        cells = it["image1"].reshape(SIZE[0] // 8, 8, SIZE[1] // 8, 8)
        full = (cells > 1 - 1e-5).all(axis=(1, 3))
        np.testing.assert_array_equal(it["mask1"], full)
    batch = collate(items)
    assert batch["image0"].shape == (4, *SIZE) and batch["mask1"].shape == (4, SIZE[0] // 8, SIZE[1] // 8)
    gt = synthetic_gt(batch)
    valid, j = np.asarray(gt.valid), np.asarray(gt.j_ids)
    assert valid.sum() > 50
    m1 = batch["mask1"].reshape(4, -1)
    for b in range(4):
        assert m1[b][j[b][valid[b]]].all()
    # without the mask, cells outside the photo would have been matched
    from topicfm_jax.supervision import homography_gt

    loose = homography_gt(batch["H_0to1"], gt_hw := (SIZE[0] // 8, SIZE[1] // 8), gt_hw)
    assert int(np.asarray(loose.valid).sum()) > int(valid.sum())


def test_folder_source_recursive(tmp_path):
    (tmp_path / "a" / "deep").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    cv2.imwrite(str(tmp_path / "a" / "one.png"), (_texture(0, (120, 160)) * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "a" / "deep" / "two.PNG"), (_texture(1, (150, 150)) * 255).astype(np.uint8))
    rgb = (np.stack([_texture(2, (130, 170))] * 3, -1) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "b" / "three.jpg"), rgb)
    (tmp_path / "b" / "notes.txt").write_text("not an image")
    files = list_images(tmp_path)
    assert [f.name for f in files] == ["two.PNG", "one.png", "three.jpg"]
    ds = SyntheticPairs(tmp_path, size=(64, 80), seed=2, cache_size=2)
    assert ds.num_photos == 3
    seen = {id(ds.photo(k)) for k in range(3)}
    assert len(seen) == 3 and len(ds._cache) == 2  # bounded cache
    for k in range(5):
        _check_item(ds[k], (64, 80))
    # file paths and arrays may be mixed in a list
    mixed = SyntheticPairs([files[0], _texture(3)], size=(64, 80))
    assert mixed.num_photos == 2
    _check_item(mixed[0], (64, 80))


def test_bad_sources_and_sizes_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SyntheticPairs(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no image files"):
        SyntheticPairs(tmp_path)
    with pytest.raises(ValueError, match="multiples of 16"):
        SyntheticPairs([_texture()], size=(100, 128))
    with pytest.raises(ValueError, match="empty"):
        SyntheticPairs([])
    with pytest.raises(ValueError, match="scale_range"):
        HomographyConfig(scale_range=(1.2, 1.0))


# ---------------------------------------------------------------------------------------------------
# augmentation

ALWAYS = PhotometricConfig(p_blur=1, p_brightness=1, p_contrast=1, p_gamma=1, p_noise=1, p_jpeg=1)


def test_augment_range_shape_and_determinism():
    img = _texture(0, (64, 96))
    outs = []
    for seed in (0, 0, 1):
        out = photometric_augment(img, np.random.default_rng(seed), ALWAYS)
        assert out.shape == img.shape and out.dtype == np.float32
        assert out.min() >= 0.0 and out.max() <= 1.0
        outs.append(out)
    np.testing.assert_array_equal(outs[0], outs[1])
    assert not np.array_equal(outs[0], outs[2]) and not np.allclose(outs[0], img, atol=1e-3)
    # extreme inputs stay in range
    for x in (np.zeros((32, 32)), np.ones((32, 32)), np.full((32, 32), 2.0)):
        out = photometric_augment(x, np.random.default_rng(3), ALWAYS)
        assert out.min() >= 0.0 and out.max() <= 1.0
    np.testing.assert_array_equal(photometric_augment(img, np.random.default_rng(0), NO_AUGMENT), img)


def _sharpness(x):
    return np.abs(np.diff(x, axis=1)).mean()


AUG_CASES = {
    "brightness": (
        dict(p_brightness=1, brightness=(0.1, 0.1)),
        lambda x, y: np.allclose(y, x + 0.1, atol=1e-6),
    ),
    "contrast": (dict(p_contrast=1, contrast=(0.5, 0.5)), lambda x, y: abs(y.std() / x.std() - 0.5) < 1e-3),
    "gamma": (dict(p_gamma=1, gamma=(2.0, 2.0)), lambda x, y: np.allclose(y, x**2, atol=1e-6)),
    "noise": (dict(p_noise=1, noise_std=(0.02, 0.02)), lambda x, y: 0.015 < (y - x).std() < 0.025),
    "blur": (dict(p_blur=1, blur_sigma=(1.5, 1.5)), lambda x, y: _sharpness(y) < 0.8 * _sharpness(x)),
    "jpeg": (
        dict(p_jpeg=1, jpeg_quality=(30, 30)),
        lambda x, y: np.array_equal(y, jpeg_roundtrip(x, 30)) and not np.allclose(y, x, atol=1e-3),
    ),
}


@pytest.mark.parametrize("name", sorted(AUG_CASES))
def test_each_augmentation_does_its_job(name):
    kw, check = AUG_CASES[name]
    img = 0.2 + 0.6 * _texture(1, (64, 96), sigma=1.0)  # away from the clip bounds
    cfg = dataclasses.replace(NO_AUGMENT, **kw)
    out = photometric_augment(img, np.random.default_rng(0), cfg)
    assert check(img, out), name


def test_augment_config_validation():
    with pytest.raises(ValueError, match="p_noise"):
        PhotometricConfig(p_noise=1.5)
    with pytest.raises(ValueError, match="jpeg_quality"):
        PhotometricConfig(jpeg_quality=(50, 120))
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        photometric_augment(np.zeros((4, 4, 3)), np.random.default_rng(0))
