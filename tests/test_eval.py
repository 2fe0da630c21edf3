"""eval.py end to end, and the manifest / HPatches readers it uses."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from topicfm_jax import geometry as geo
from topicfm_jax.data.hpatches import load_hpatches
from topicfm_jax.data.manifest import (
    CorrespondencePair,
    HomographyPair,
    ManifestError,
    PosePair,
    load_manifest,
)

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
CONVENTIONS = {k: "relative to the folder holding this manifest" for k in
               ("paths", "size", "pixel_coords", "homography", "pose", "correspondences")}


def shared_path(*parts) -> Path:
    """A path under ../shared: a test FAILS under CI=true when it is missing, else it skips."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        (pytest.fail if os.environ.get("CI", "").lower() == "true" else pytest.skip)(f"{p} is missing")
    return p


# ----------------------------------------------------------------------------- a synthetic dev set

H_SYN = np.array([[0.9, 0.05, 12.0], [-0.04, 0.95, 8.0], [6e-5, -2e-5, 1.0]])


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.deg2rad(deg))[0]


def _two_view(K0, K1, n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))
    R, t = _rot([0.1, 1.0, 0.0], 10), np.array([-1.0, 0.05, 0.1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t

    def project(K, Xc):
        p = Xc @ K.T
        return p[:, :2] / p[:, 2:]

    return project(K0, X), project(K1, X @ R.T + t), T


def _noise_image(w, h, seed):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A manifest with a homography, two pose (synth and ScanNet-sized) and a correspondences pair,
    images whose sizes need resizing, and the exact matches for each pair in native pixels."""
    root = tmp_path_factory.mktemp("synth")
    pairs, truth = [], {}

    def add_images(name, size0, size1, seed):
        im0, im1 = _noise_image(*size0, seed), _noise_image(*size1, seed + 1)
        cv2.imwrite(str(root / f"{name}0.png"), im0)
        cv2.imwrite(str(root / f"{name}1.png"), im1)
        return {"image0": f"{name}0.png", "image1": f"{name}1.png",
                "size0": list(size0), "size1": list(size1)}

    # homography: 640x512 -> shorter side 480 -> 600x480 in the protocol frame
    e = add_images("h", (640, 512), (640, 512), 0)
    gx, gy = np.meshgrid(np.linspace(50, 550, 12), np.linspace(50, 450, 10))
    k0 = np.stack([gx.ravel(), gy.ravel()], 1)
    truth["h"] = (k0, geo.apply_homography(H_SYN, k0), (640, 512), (640, 512))
    pairs.append({"id": "synth/h", "dataset": "synth", "kind": "homography", "category": "warp",
                  "H_0to1": H_SYN.tolist(), **e})
    # pose, generic dataset: native frame; 324x244 is floored to 320x240 for matching
    K = np.array([[300.0, 0, 162], [0, 300.0, 122], [0, 0, 1]])
    p0, p1, T = _two_view(K, K, 200, 1)
    e = add_images("p", (324, 244), (324, 244), 2)
    truth["p"] = (p0, p1, (324, 244), (324, 244))
    pairs.append({"id": "synth/p", "dataset": "synth", "kind": "pose", "category": "cam", "K0": K.tolist(),
                  "K1": K.tolist(), "T_0to1": T.tolist(), **e})
    # pose, ScanNet: resized to 640x480 and evaluated there with K scaled
    Ks = np.array([[580.0, 0, 324], [0, 580.0, 242], [0, 0, 1]])
    p0, p1, T = _two_view(Ks, Ks, 200, 3)
    e = add_images("s", (648, 484), (648, 484), 4)
    truth["s"] = (p0, p1, (648, 484), (648, 484))
    pairs.append({"id": "scannet/s", "dataset": "scannet", "kind": "pose", "category": "indoor",
                  "K0": Ks.tolist(), "K1": Ks.tolist(), "T_0to1": T.tolist(), **e})
    # correspondences: matches and GT corrs from the same two-view geometry (different points)
    p0, p1, _ = _two_view(K, K, 150, 5)
    g0, g1, _ = _two_view(K, K, 20, 6)
    np.savetxt(root / "corrs.txt", np.concatenate([g0, g1], 1))
    e = add_images("c", (324, 244), (324, 244), 6)
    truth["c"] = (p0, p1, (324, 244), (324, 244))
    pairs.append({"id": "synth/c", "dataset": "synth", "kind": "correspondences", "category": "f",
                  "corrs_file": "corrs.txt", **e})
    (root / "manifest.json").write_text(json.dumps({"conventions": CONVENTIONS, "pairs": pairs}))
    return root / "manifest.json", truth


def _oracle(truth, n_keep=None):
    """A fake method: exact matches of the pair, in the pixels of the (resized) images it is given."""

    def method(image0, image1):
        name = next(k for k, (_, _, s0, _) in truth.items() if _matches_image(image0, k, s0))
        k0, k1, s0, s1 = truth[name]
        f0 = np.array([image0.shape[1] / s0[0], image0.shape[0] / s0[1]])
        f1 = np.array([image1.shape[1] / s1[0], image1.shape[0] / s1[1]])
        k0, k1 = (k0 * f0)[:n_keep], (k1 * f1)[:n_keep]
        return {"keypoints0": k0.astype(np.float32), "keypoints1": k1.astype(np.float32),
                "confidence": np.linspace(1, 0.5, len(k0)).astype(np.float32)}

    return method


_SEEDS = {"h": 0, "p": 2, "s": 4, "c": 6}


def _matches_image(image, name, size):
    """Is `image` (RGB, as eval passes it) the resized image0 of pair `name`? (cv2 wrote the arrays as BGR)"""
    ref = _noise_image(*size, _SEEDS[name])[..., ::-1]
    small = cv2.resize(ref, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    return np.abs(small.astype(int) - image.astype(int)).mean() < 1.0


def test_eval_synthetic_oracle_and_failure(ev, synthetic, tmp_path):
    manifest, truth = synthetic
    doc = ev.main(["--methods", "", "--manifest", str(manifest), "--out", str(tmp_path), "--no-progress"],
                  extra_methods={"oracle": _oracle(truth), "broken": _oracle(truth, n_keep=3)})
    s = doc["summary"]
    # the oracle's exact matches survive the protocol resizes and frame changes: ~zero error
    assert s["homography/synth/warp"]["oracle"]["auc@3"] > 0.99
    assert s["homography/synth/warp"]["oracle"]["mma@1"] == pytest.approx(1.0)
    for key in ("pose/synth/cam", "pose/scannet/indoor"):
        assert s[key]["oracle"]["auc@5"] > 0.99, key
        assert s[key]["oracle"]["epi_precision"] == pytest.approx(1.0)
    assert s["correspondences/synth/f"]["oracle"]["success@1"] == 1.0
    # 3 matches cannot give an H, E or F: failures, infinite errors (null in JSON), AUC 0
    for key in ("homography/synth/warp", "pose/synth/cam", "correspondences/synth/f"):
        assert s[key]["broken"]["failures"] == 1
    assert s["homography/synth/warp"]["broken"]["auc@10"] == 0.0
    saved = json.loads((tmp_path / "results.json").read_text())
    rec = {(r["id"], r["method"]): r for r in saved["pairs"]}
    assert rec[("synth/h", "broken")]["corner_error"] is None
    assert rec[("synth/h", "oracle")]["size0"] == [592, 480]  # shorter side 512 -> 480, 600 floored to 16
    assert rec[("scannet/s", "oracle")]["size0"] == [640, 480]
    assert rec[("synth/p", "oracle")]["size0"] == [320, 240]  # floored to a multiple of 8
    assert rec[("synth/h", "oracle")]["corner_error"] < 1e-3
    assert rec[("synth/p", "oracle")]["pose_error"] < 0.05


def test_eval_cli_errors(ev, synthetic, tmp_path):
    manifest, _ = synthetic
    base = ["--manifest", str(manifest), "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit, match="weights"):
        ev.main(["--methods", "topicfm", *base])
    with pytest.raises(SystemExit, match="unknown method"):
        ev.main(["--methods", "surf", *base])
    with pytest.raises(SystemExit, match="no pairs"):
        ev.main(["--methods", "sift", "--select", "nothing-matches-this", *base])
    with pytest.raises(SystemExit, match="no methods"):
        ev.main(["--methods", "", *base])


# ----------------------------------------------------------------------------- readers


def test_manifest_errors_name_file_and_key(tmp_path):
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), np.zeros((8, 8), np.uint8))
    entry = {"id": "x", "dataset": "d", "kind": "homography", "image0": "a.png", "image1": "a.png",
             "size0": [8, 8], "size1": [8, 8], "H_0to1": np.eye(3).tolist()}
    path = tmp_path / "m.json"

    def write(doc):
        path.write_text(json.dumps(doc))
        return path

    assert isinstance(load_manifest(write({"conventions": CONVENTIONS, "pairs": [entry]}))[0], HomographyPair)
    with pytest.raises(ManifestError, match="conventions"):
        load_manifest(write({"pairs": [entry]}))
    with pytest.raises(ManifestError, match=r"m\.json.*'H_0to1'"):
        no_h = {k: v for k, v in entry.items() if k != "H_0to1"}
        load_manifest(write({"conventions": CONVENTIONS, "pairs": [no_h]}))
    with pytest.raises(ManifestError, match=r"'H_0to1' has shape \(2, 2\), expected \(3, 3\)"):
        load_manifest(write({"conventions": CONVENTIONS, "pairs": [{**entry, "H_0to1": [[1, 0], [0, 1]]}]}))
    with pytest.raises(ManifestError, match="not found.*missing.png"):
        load_manifest(write({"conventions": CONVENTIONS, "pairs": [{**entry, "image1": "missing.png"}]}))
    with pytest.raises(ManifestError, match="'kind'"):
        load_manifest(write({"conventions": CONVENTIONS, "pairs": [{**entry, "kind": "depth"}]}))
    with pytest.raises(ManifestError, match="duplicate id"):
        load_manifest(write({"conventions": CONVENTIONS, "pairs": [entry, entry]}))
    with pytest.raises(ManifestError, match="invalid JSON"):
        path.write_text("{")
        load_manifest(path)


def test_real_manifest_reads():
    pairs = load_manifest(shared_path("data", "manifest.json"))
    kinds = {type(p) for p in pairs}
    assert kinds == {HomographyPair, PosePair, CorrespondencePair}
    for p in pairs:
        assert p.image0.is_file() and p.image1.is_file()
        if isinstance(p, CorrespondencePair):
            assert p.corrs.ndim == 2 and p.corrs.shape[1] == 4
    hp = next(p for p in pairs if p.id == "oxford/graf/1-2")
    img = cv2.imread(str(hp.image0))
    assert (img.shape[1], img.shape[0]) == hp.size0
    assert hp.H_0to1[0, 0] == pytest.approx(0.87976964)  # the well-known graf H1to2p value


def _hpatches_layout(root: Path, size=(32, 24)):
    for seq in ("v_a", "i_b"):
        d = root / seq
        d.mkdir(parents=True)
        for k in range(1, 7):
            cv2.imwrite(str(d / f"{k}.ppm"), np.full((size[1], size[0], 3), 10 * k, np.uint8))
        for k in range(2, 7):
            np.savetxt(d / f"H_1_{k}", np.diag([1.0, 1.0, 1.0]) + np.array([[0, 0, k], [0, 0, 0], [0, 0, 0]]))
    (root / "notes").mkdir()  # not a sequence


def test_hpatches_layout(tmp_path):
    _hpatches_layout(tmp_path)
    pairs = load_hpatches(tmp_path)
    assert len(pairs) == 10
    assert [p.category for p in pairs] == ["illumination"] * 5 + ["viewpoint"] * 5  # sorted: i_b, v_a
    p = pairs[-1]
    assert p.id == "hpatches/v_a/1-6" and p.image0.name == "1.ppm" and p.image1.name == "6.ppm"
    assert p.H_0to1[0, 2] == 6 and p.size0 == (32, 24)
    (tmp_path / "v_a" / "H_1_4").unlink()
    with pytest.raises(ManifestError, match="H_1_4"):
        load_hpatches(tmp_path)


def test_eval_hpatches_folder(ev, tmp_path):
    _hpatches_layout(tmp_path / "hp", size=(64, 48))

    def no_matches(image0, image1):
        return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
                "confidence": np.zeros(0, np.float32)}

    doc = ev.main(["--methods", "", "--hpatches", str(tmp_path / "hp"), "--out", str(tmp_path / "o"),
                   "--no-progress"], extra_methods={"none": no_matches})
    s = doc["summary"]
    for cat in ("viewpoint", "illumination"):
        assert s[f"homography/hpatches/{cat}"]["none"]["pairs"] == 5
        assert s[f"homography/hpatches/{cat}"]["none"]["failures"] == 5
        assert s[f"homography/hpatches/{cat}"]["none"]["mma@10"] == 0.0
    assert s["homography/hpatches/all"]["none"]["pairs"] == 10


# ----------------------------------------------------------------------------- real dev data


def _run_real(ev, out):
    manifest = shared_path("data", "manifest.json")
    argv = ["--methods", "sift,orb", "--manifest", str(manifest), "--out", str(out), "--no-progress",
            "--select", "^(oxford/boat/1-2|middlebury/motorcycle|wxbs/WLABS/kpi)$", "--max-size", "320"]
    return ev.main(argv)


def test_eval_real_pairs_sift_orb(ev, tmp_path, capsys):
    doc = _run_real(ev, tmp_path / "a")
    table = capsys.readouterr().out
    assert "sift" in table and "orb" in table and "max-size 320" in table
    out = tmp_path / "a"
    for name in ("results.json", "tables.txt", "match_grid.png", "curves_homography.png", "curves_pose.png",
                 "curves_correspondences.png"):
        assert (out / name).is_file(), name
    assert len(list((out / "matches").glob("*.png"))) == 6  # 3 example pairs x 2 methods
    saved = json.loads((out / "results.json").read_text())
    assert set(saved) == {"meta", "summary", "pairs", "skipped"} and saved["skipped"] == []
    assert set(saved["meta"]["methods"]) == {"sift", "orb"} and saved["meta"]["max_size"] == 320
    assert len(saved["pairs"]) == 6
    need = {"homography": {"corner_error", "mma", "n_inliers"},
            "pose": {"R_error", "t_error", "epi_precision"},
            "correspondences": {"f_error", "f_error_median"}}
    for r in saved["pairs"]:
        assert need[r["kind"]] <= set(r) and r["n_matches"] > 0
        assert max(r["size0"]) <= 320
    s = saved["summary"]
    homog, pose = s["homography/oxford_affine/zoom_rotation"], s["pose/middlebury2014/rectified_stereo"]
    assert {"auc@3", "auc@5", "auc@10", "mma@1", "mma@10"} <= set(homog["sift"])
    assert {"auc@5", "auc@10", "auc@20", "epi_precision"} <= set(pose["orb"])
    # real behaviour: boat 1-2 (mild zoom + rotation) is easy for SIFT; the stereo pair gives a good pose
    rec = {(r["id"], r["method"]): r for r in saved["pairs"]}
    assert rec[("oxford/boat/1-2", "sift")]["corner_error"] < 5.0
    assert rec[("middlebury/motorcycle", "sift")]["pose_error"] < 5.0
    # deterministic: a second run gives the same per-pair results (timings aside)
    again = _run_real(ev, tmp_path / "b")

    def strip(d):
        pairs = json.loads(json.dumps(ev._json_safe(d)))["pairs"]
        return [{k: v for k, v in r.items() if k != "time_s"} for r in pairs]

    assert strip(doc) == strip(again)


@pytest.mark.slow
def test_eval_topicfm_random_weights(ev, synthetic, tmp_path, capsys):
    pytest.importorskip("topicfm_jax.inference.matcher")
    manifest, _ = synthetic
    doc = ev.main(["--random-weights", "--preset", "small", "--methods", "topicfm,sift", "--manifest",
                   str(manifest), "--select", "^synth/h$", "--max-size", "160", "--out", str(tmp_path),
                   "--no-progress"])
    label = "topicfm[RANDOM-small]"
    assert label in capsys.readouterr().out
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["meta"]["random_weights"] is True and "RANDOM" in saved["meta"]["methods"][label]
    assert {r["method"] for r in saved["pairs"]} == {label, "sift"}
    assert label in doc["summary"]["homography/synth/warp"]
    r = next(r for r in saved["pairs"] if r["method"] == label)
    assert r["size0"] == [160, 128]  # 600x480 capped to 160 on the longer side
