"""ScanNet reader: a tiny generated scene in the real index format, and the real ScanNet-1500 index."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_shared

from topicfm_jax.data import scannet

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
SN_INDEX = SHARED / "data" / "indices" / "scannet_test_1500"
SN_DEV = SHARED / "data" / "pose" / "scannet"

STEMS = (0, 15, 30)




def c2w(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0]
    T[:3, 3] = rng.normal(size=3)
    return T


def make_scene(tmp_path: Path, image_size=(160, 120), rel_pose=False) -> tuple[Path, Path]:
    """root/scene0005_01/{color,depth,pose}/ and index/{test.npz,intrinsics.npz}."""
    rng = np.random.default_rng(0)
    root, index = tmp_path / "scannet", tmp_path / "index"
    scene = root / "scene0005_01"
    for sub in ("color", "depth", "pose"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    index.mkdir(exist_ok=True)
    poses = {}
    for stem in STEMS:
        w, h = image_size
        cv2.imwrite(str(scene / "color" / f"{stem}.jpg"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        cv2.imwrite(
            str(scene / "depth" / f"{stem}.png"), rng.integers(500, 5000, (480, 640), dtype=np.uint16)
        )
        poses[stem] = c2w(rng)
        np.savetxt(scene / "pose" / f"{stem}.txt", poses[stem])
    names = np.array([[5, 1, 0, 15], [5, 1, 15, 30], [5, 1, 0, 30]], np.uint16)
    extra = {"score": np.array([0.2, 0.5, 0.7])}
    if rel_pose:
        extra["rel_pose"] = np.stack(
            [(np.linalg.inv(poses[b]) @ poses[a])[:3].reshape(12) for _, _, a, b in names]
        ).astype(np.float32)
    np.savez(index / "test.npz", name=names, **extra)
    K = np.array([[500.0, 0, 320], [0, 502, 240], [0, 0, 1]])
    np.savez(index / "intrinsics.npz", scene0005_01=K, scene0006_00=K * 2)
    (index / "list.txt").write_text("test.npz")
    return root, index


def test_sample_layout(tmp_path):
    root, index = make_scene(tmp_path)
    ds = scannet.ScanNetDataset(root, index / "test.npz", mode="val")
    assert len(ds) == 3  # no score filter outside training
    s = ds[1]
    raw = cv2.imread(str(root / "scene0005_01/color/15.jpg"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(s["image0"], cv2.resize(raw, (640, 480)).astype(np.float32) / 255)
    assert s["image1"].shape == (480, 640) and s["image1"].dtype == np.float32
    assert s["mask0"].shape == (60, 80) and s["mask0"].all()
    depth = cv2.imread(str(root / "scene0005_01/depth/30.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(s["depth1"], depth / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(s["scale0"], [160 / 640, 120 / 480])
    np.testing.assert_array_equal(s["K0"], np.float32([[500, 0, 320], [0, 502, 240], [0, 0, 1]]))
    assert s["pair_id"] == "scene0005_01/15-30"


def test_relative_pose_convention(tmp_path):
    root, index = make_scene(tmp_path)
    s = scannet.ScanNetDataset(root, index / "test.npz", mode="val")[0]
    c0 = np.loadtxt(root / "scene0005_01/pose/0.txt")
    c1 = np.loadtxt(root / "scene0005_01/pose/15.txt")
    X = np.array([0.4, 0.1, 3.0, 1.0])
    x0, x1 = np.linalg.inv(c0) @ X, np.linalg.inv(c1) @ X  # camera coordinates of one world point
    np.testing.assert_allclose(s["T_0to1"] @ x0, x1, atol=1e-5)
    np.testing.assert_allclose(s["T_1to0"] @ x1, x0, atol=1e-5)


def test_train_filter_and_test_mode(tmp_path):
    root, index = make_scene(tmp_path)
    ds = scannet.ScanNetDataset(root, index / "list.txt", mode="train", min_overlap=0.4)
    assert [tuple(n) for n in ds.names] == [(5, 1, 15, 30), (5, 1, 0, 30)]
    t = scannet.ScanNetDataset(root, index / "test.npz", mode="test")
    assert len(t) == 3 and t[0]["depth0"].shape == (0, 0)


def test_test_pairs_rel_pose_equals_pose_files(tmp_path):
    root, index = make_scene(tmp_path, image_size=(1296, 968), rel_pose=False)
    from_files = scannet.load_test_pairs(index / "list.txt", root)
    root2, index2 = make_scene(tmp_path / "b", image_size=(1296, 968), rel_pose=True)
    for sub in ("pose",):  # rel_pose in the index makes pose files unnecessary
        for f in (root2 / "scene0005_01" / sub).iterdir():
            f.unlink()
    from_index = scannet.load_test_pairs(index2 / "test.npz", root2)
    assert len(from_files) == len(from_index) == 3
    for a, b in zip(from_files, from_index):
        np.testing.assert_allclose(a["T_0to1"], b["T_0to1"], atol=1e-6)
        assert a["pair_id"] == b["pair_id"] and a["dataset"] == "scannet"
    # K is scaled from 640x480 to the native 1296x968 images that exist
    np.testing.assert_allclose(from_files[0]["K0"][0], [500 * 1296 / 640, 0, 320 * 1296 / 640])
    np.testing.assert_allclose(from_files[0]["K0"][1], [0, 502 * 968 / 480, 240 * 968 / 480])


def test_errors(tmp_path):
    root, index = make_scene(tmp_path)
    # mode 'train' keeps score > 0.4, so pair 15-30 comes first
    with pytest.raises(FileNotFoundError, match=r"nowhere/scene0005_01/color/15.jpg[\s\S]*layout"):
        scannet.ScanNetDataset(tmp_path / "nowhere", index / "test.npz")
    with pytest.raises(FileNotFoundError, match="0.jpg"):
        scannet.load_test_pairs(index / "test.npz", tmp_path / "nowhere")
    np.savez(index / "other.npz", name=np.array([[7, 0, 1, 2]]))
    with pytest.raises(KeyError, match="scene0007_00"):
        scannet.ScanNetDataset(root, index / "other.npz", intrinsics_path=index / "intrinsics.npz")
    np.savez(index / "bad.npz", name=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"expected \[N, 4\]"):
        scannet.read_index(index / "bad.npz")


def test_real_scannet_1500_index():
    listing = require_shared(SN_INDEX / "scannet_test.txt")
    pairs = scannet.load_test_pairs(listing, "/absent/scannet", check_files=False)
    assert len(pairs) == 1500
    per_scene = {}
    for p in pairs:
        scene = p["pair_id"].split("/")[0]
        per_scene[scene] = per_scene.get(scene, 0) + 1
    assert per_scene == json.loads((SN_INDEX / "statistics.json").read_text())  # 100 scenes x 15
    assert pairs[0]["pair_id"] == "scene0707_00/15-585"
    assert pairs[0]["image0"] == "/absent/scannet/scene0707_00/color/15.jpg"
    T = np.stack([p["T_0to1"] for p in pairs])
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)


def test_real_index_against_dev_set(tmp_path):
    """The dev set's ScanNet frames (native 1296x968) laid out as ScanNet: K and T match its GT."""
    require_shared(SN_INDEX / "test.npz")
    gt_file = require_shared(SN_DEV / "pairs_with_gt.txt")
    gt = {}
    for line in gt_file.read_text().splitlines():
        f = line.split()
        scene = f[0][:12]
        stems = [int(n.split("frame-")[1].split(".")[0]) for n in f[:2]]
        for n, stem in zip(f[:2], stems):
            (tmp_path / scene / "color").mkdir(parents=True, exist_ok=True)
            os.symlink(SN_DEV / n, tmp_path / scene / "color" / f"{stem}.jpg")
        v = np.array(f[4:], float)
        gt[f"{scene}/{stems[0]}-{stems[1]}"] = (
            v[:9].reshape(3, 3),
            v[9:18].reshape(3, 3),
            v[18:].reshape(4, 4),
        )
    pairs = [
        p
        for p in scannet.load_test_pairs(SN_INDEX / "test.npz", tmp_path, check_files=False)
        if p["pair_id"] in gt
    ]
    assert len(pairs) == 7  # all dev pairs but scene0743, which is not in ScanNet-1500
    for p in pairs:
        K0, K1, T = gt[p["pair_id"]]
        np.testing.assert_allclose(p["K0"], K0, atol=1e-6)
        np.testing.assert_allclose(p["K1"], K1, atol=1e-6)
        np.testing.assert_allclose(p["T_0to1"], T, atol=1e-6)
