"""MegaDepth reader: tiny generated scenes in the real index format, and the real test index."""

import pickle
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import require_shared

from topicfm_jax.data import megadepth

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
MD_INDEX = SHARED / "data" / "indices" / "megadepth_test_1500_scene_info"

SIZES = [(100, 60), (60, 100), (90, 70)]  # (w, h) of the three images




def rigid(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
    T[:3, 3] = rng.normal(size=3)
    return T


def make_scene(tmp_path: Path, name: str = "0001_0.1_0.7", overlaps=(0.05, 0.3, 0.8)) -> tuple[Path, Path]:
    """Writes root/{Undistorted_SfM,phoenix}/... and index/<name>.npz (a pickled dict, as the real ones)."""
    rng = np.random.default_rng(0)
    root, index = tmp_path / "megadepth", tmp_path / "index"
    index.mkdir(exist_ok=True)
    scene = name.split("_")[0]
    n = len(SIZES) + 2  # two unused images with None entries, as in the real files
    info = {
        k: np.array([None] * n, dtype=object) for k in ("image_paths", "depth_paths", "intrinsics", "poses")
    }
    for j, (w, h) in enumerate(SIZES):
        i = j + 1
        img = f"Undistorted_SfM/{scene}/images/im{j}.jpg"
        dep = f"phoenix/S6/zl548/MegaDepth_v1/{scene}/dense0/depths/im{j}.h5"
        for p in (img, dep):
            (root / p).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / img), rng.integers(0, 256, (h, w), dtype=np.uint8))
        with h5py.File(root / dep, "w") as f:
            f["depth"] = rng.uniform(1, 10, (h, w)).astype(np.float32)
        info["image_paths"][i], info["depth_paths"][i] = img, dep
        info["intrinsics"][i] = np.array([[80.0 + j, 0, w / 2], [0, 81.0, h / 2], [0, 0, 1]])
        info["poses"][i] = rigid(rng)
    info["pair_infos"] = [
        (np.array([1, 2]), overlaps[0], np.zeros(4)),
        (np.array([2, 3]), overlaps[1], np.zeros(4)),
        (np.array([1, 3]), overlaps[2], np.zeros(4)),
    ]
    with open(index / f"{name}.npz", "wb") as f:
        pickle.dump(info, f)
    return root, index / f"{name}.npz"


def test_sample_layout_resize_pad_mask(tmp_path):
    root, npz = make_scene(tmp_path)
    ds = megadepth.MegaDepthDataset(root, npz, "train", img_resize=64, depth_pad=128)
    assert len(ds) == 3
    s = ds[0]  # images 1 (100x60) and 2 (60x100)
    # 100x60 -> longer side 64: 64 x round(38.4)=38 -> floored to 8: 64 x 32
    raw = cv2.imread(str(root / "Undistorted_SfM/0001/images/im0.jpg"), cv2.IMREAD_GRAYSCALE)
    want = cv2.resize(raw, (64, 32)).astype(np.float32) / 255
    assert s["image0"].shape == (64, 64) and s["image0"].dtype == np.float32
    np.testing.assert_array_equal(s["image0"][:32], want)
    assert not s["image0"][32:].any()
    assert s["mask0"].shape == (8, 8) and s["mask0"].dtype == bool
    assert s["mask0"][:4].all() and not s["mask0"][4:].any()
    assert s["mask1"][:, :4].all() and not s["mask1"][:, 4:].any()  # 60x100 -> 32 wide, 64 high
    np.testing.assert_allclose(s["scale0"], [100 / 64, 60 / 32])
    np.testing.assert_allclose(s["scale1"], [60 / 32, 100 / 64])
    assert (
        s["depth0"].shape == (128, 128) and s["depth0"][60:].sum() == 0 and s["depth0"][:60, :100].min() >= 1
    )
    for k in ("K0", "K1", "T_0to1", "T_1to0", "scale0"):
        assert s[k].dtype == np.float32
    assert s["pair_id"] == "0001_0.1_0.7/im0-im1"


def test_geometry_conventions(tmp_path):
    """A world point seen by both cameras: T_0to1 and the resized K agree with native projection."""
    root, npz = make_scene(tmp_path)
    info = megadepth.read_scene_info(npz)
    ds = megadepth.MegaDepthDataset(root, npz, "train", img_resize=64, depth_pad=128)
    s = ds[2]  # images 1 and 3
    T0, T1 = info["poses"][1], info["poses"][3]
    X = np.array([0.3, -0.2, 5.0, 1.0])
    x0, x1 = T0 @ X, T1 @ X
    np.testing.assert_allclose(s["T_0to1"] @ x0, x1, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s["T_1to0"] @ x1, x0, rtol=1e-5, atol=1e-5)
    u_native = info["intrinsics"][1] @ x0[:3]
    u_native = u_native[:2] / u_native[2]
    u_resized = s["K0"] @ x0[:3]
    u_resized = u_resized[:2] / u_resized[2]
    np.testing.assert_allclose(u_resized * s["scale0"], u_native, rtol=1e-5)


def test_overlap_filter_and_test_mode(tmp_path):
    root, npz = make_scene(tmp_path)
    assert len(megadepth.MegaDepthDataset(root, npz, min_overlap=0.1, max_overlap=0.5)) == 1
    assert len(megadepth.MegaDepthDataset(root, npz, min_overlap=0.3)) == 1  # strict '>' as the reference
    ds = megadepth.MegaDepthDataset(root, npz, "test", img_resize=48)
    s = ds[0]
    assert s["depth0"].shape == (0, 0)  # test mode reads no depth
    assert s["image0"].shape == (48, 48) and s["mask0"].shape == (6, 6)


def test_unpadded_depth_and_images(tmp_path):
    root, npz = make_scene(tmp_path)
    ds = megadepth.MegaDepthDataset(root, npz, img_resize=None, depth_pad=None, img_padding=False)
    s = ds[0]
    assert s["image0"].shape == (56, 96)  # 60x100 floored to multiples of 8
    assert s["mask0"].shape == (7, 12) and s["mask0"].all()
    with h5py.File(root / "phoenix/S6/zl548/MegaDepth_v1/0001/dense0/depths/im0.h5") as f:
        np.testing.assert_array_equal(s["depth0"], f["depth"][()])


def test_index_forms_and_errors(tmp_path):
    root, npz = make_scene(tmp_path, "0001_0.1_0.3")
    make_scene(tmp_path, "0001_0.3_0.5")
    (tmp_path / "index" / "list.txt").write_text("0001_0.3_0.5\n0001_0.1_0.3\n")
    assert [p.name for p in megadepth.scene_info_paths(tmp_path / "index" / "list.txt")] == [
        "0001_0.3_0.5.npz",
        "0001_0.1_0.3.npz",
    ]
    assert len(megadepth.scene_info_paths(tmp_path / "index")) == 2
    pairs = megadepth.load_test_pairs(tmp_path / "index" / "list.txt", root)
    assert len(pairs) == 6 and pairs[0]["dataset"] == "megadepth"
    assert Path(pairs[0]["image0"]).is_absolute() and Path(pairs[0]["image0"]).is_file()
    np.testing.assert_array_equal(pairs[0]["K0"], megadepth.read_scene_info(npz)["intrinsics"][1])
    with pytest.raises(FileNotFoundError, match=r"/nowhere/Undistorted_SfM/0001/images/im0.jpg[\s\S]*layout"):
        megadepth.MegaDepthDataset(tmp_path / "nowhere", npz)
    with pytest.raises(FileNotFoundError, match="im0.jpg"):
        megadepth.load_test_pairs(npz, tmp_path / "nowhere")
    (tmp_path / "index" / "bad.txt").write_text("0001_0.1_0.3\nmissing_scene\n")
    with pytest.raises(FileNotFoundError, match="missing_scene.npz"):
        megadepth.scene_info_paths(tmp_path / "index" / "bad.txt")
    with open(tmp_path / "index" / "nokeys.npz", "wb") as f:
        pickle.dump({"image_paths": np.array([None])}, f)
    with pytest.raises(KeyError, match="pair_infos"):
        megadepth.read_scene_info(tmp_path / "index" / "nokeys.npz")


def test_real_megadepth_1500_index():
    listing = require_shared(MD_INDEX / "megadepth_test_1500.txt")
    pairs = megadepth.load_test_pairs(listing, "/absent/megadepth", check_files=False)
    assert len(pairs) == 1500  # 5 scene info files x 300 pairs
    assert len({p["pair_id"] for p in pairs}) == 1500
    scenes = sorted({p["pair_id"].split("/")[0] for p in pairs})
    assert scenes == ["0015_0.1_0.3", "0015_0.3_0.5", "0022_0.1_0.3", "0022_0.3_0.5", "0022_0.5_0.7"]
    T = np.stack([p["T_0to1"] for p in pairs])
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1], (1500, 4)))
    K = np.stack([p["K0"] for p in pairs])
    assert (K[:, 0, 0] > 0).all() and (K[:, 2] == [0, 0, 1]).all()
    assert pairs[0]["image0"].startswith("/absent/megadepth/Undistorted_SfM/0022/images/")
    # overlap ranges named by the files hold for the test pairs
    for path in megadepth.scene_info_paths(listing):
        lo, hi = map(float, path.stem.split("_")[1:])
        scores = [s for _, s, _ in megadepth.read_scene_info(path)["pair_infos"]]
        assert len(scores) == 300 and lo <= min(scores) and max(scores) <= hi
