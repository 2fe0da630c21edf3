"""The evaluation end to end (evaluation.runner.main, what eval.py runs), each benchmark kind's scoring
and summary in process, and the manifest / HPatches readers the runner uses."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import require_shared

from topicfm_jax import geometry as geo
from topicfm_jax.data.hpatches import load_hpatches
from topicfm_jax.data.manifest import (
    CorrespondencePair,
    HomographyPair,
    ManifestError,
    PosePair,
    load_manifest,
)
from topicfm_jax.evaluation import registry, report, runner
from topicfm_jax.evaluation.base import EvalOptions, Protocol

CONVENTIONS = {k: "relative to the folder holding this manifest" for k in
               ("paths", "size", "pixel_coords", "homography", "pose", "correspondences")}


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


def test_eval_synthetic_oracle_and_failure(synthetic, tmp_path):
    manifest, truth = synthetic
    doc = runner.main(["--methods", "", "--manifest", str(manifest), "--out", str(tmp_path), "--no-progress"],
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


def test_eval_cli_errors(synthetic, tmp_path):
    manifest, _ = synthetic
    base = ["--manifest", str(manifest), "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit, match="weights"):
        runner.main(["--methods", "topicfm", *base])
    with pytest.raises(SystemExit, match="unknown method"):
        runner.main(["--methods", "surf", *base])
    with pytest.raises(SystemExit, match="no pairs"):
        runner.main(["--methods", "sift", "--select", "nothing-matches-this", *base])
    with pytest.raises(SystemExit, match="no methods"):
        runner.main(["--methods", "", *base])


# ----------------------------------------------------------------------------- each benchmark kind in process


def _matches(k0, k1):
    return {"keypoints0": np.asarray(k0, np.float32), "keypoints1": np.asarray(k1, np.float32),
            "confidence": np.linspace(1, 0.5, len(k0)).astype(np.float32)}


def _record(kind, method="m", **fields):
    return {"id": f"{kind}/{len(fields)}", "dataset": "syn", "category": "c", "kind": kind, "method": method,
            "n_matches": 10, "time_s": 0.5, **fields}


def _pair(cls, kind, size=(640, 512), dataset="syn", **fields):
    return cls(id=f"{dataset}/x", dataset=dataset, kind=kind, category="c", image0=Path("a.png"),
               image1=Path("b.png"), size0=size, size1=size, **fields)


def test_registry_covers_the_manifest_kinds():
    assert set(registry.KINDS) == {"homography", "pose", "correspondences"}
    for kind, bench in registry.BENCHMARKS.items():
        assert bench.kind == kind and bench.description.startswith(f"- {kind} (")
        assert bench.description in runner.description()  # --help shows each kind's protocol
        assert bench.error_key in bench.error_keys
    with pytest.raises(ValueError, match="unknown benchmark kind 'depth'"):
        registry.get("depth")
    assert set(registry.error_keys()) == {"corner_error", "R_error", "t_error", "pose_error", "f_error",
                                          "f_error_median"}


def test_protocols_per_kind():
    hom = registry.get("homography").protocol(_pair(HomographyPair, "homography"))
    assert (hom.rule, hom.size, hom.frame) == ("shorter_down", 480, "resized")
    p = registry.get("pose")
    assert p.protocol(_pair(PosePair, "pose", dataset="scannet")) == Protocol("fixed", 640, "resized")
    assert p.protocol(_pair(PosePair, "pose", dataset="MegaDepth1500")) == Protocol("longer", 1200, "native")
    assert p.protocol(_pair(PosePair, "pose", dataset="middlebury2014")) == Protocol("none", 0, "native")
    c = registry.get("correspondences").protocol(_pair(CorrespondencePair, "correspondences"))
    assert c == Protocol("none", 0, "native")


def test_homography_score_known_H():
    bench = registry.get("homography")
    pair = _pair(HomographyPair, "homography", H_0to1=H_SYN)
    rs0 = rs1 = geo.Resize((640, 512), (592, 480))
    # the GT H in the resized frames, written out here: S H S^-1 with S = diag(592/640, 480/512, 1)
    S = np.diag([592 / 640, 480 / 512, 1.0])
    H_r = S @ H_SYN @ np.linalg.inv(S)
    gx, gy = np.meshgrid(np.linspace(20, 560, 10), np.linspace(20, 450, 8))
    k0 = np.stack([gx.ravel(), gy.ravel()], 1)
    p = np.c_[k0, np.ones(len(k0))] @ H_r.T
    k1 = p[:, :2] / p[:, 2:]
    opts = EvalOptions()
    r = bench.score(pair, rs0, rs1, bench.protocol(pair), _matches(k0, k1), opts)
    assert r["corner_error"] < 1e-2 and r["n_inliers"] == len(k0)
    assert r["mma"] == [1.0] * 10
    np.testing.assert_allclose(np.array(r["H_est"]) / r["H_est"][2][2], H_r / H_r[2, 2], atol=1e-4)
    # every match 1.5 px off in x: the estimate is H followed by that shift, so each corner is 1.5 px off
    r = bench.score(pair, rs0, rs1, bench.protocol(pair), _matches(k0, k1 + [1.5, 0.0]), opts)
    assert r["corner_error"] == pytest.approx(1.5, abs=1e-2)
    assert r["mma"] == [0.0] + [1.0] * 9  # reprojection error 1.5 px: above 1, within 2..10
    # 3 matches give no H: an infinite corner error, no estimate, MMA still over the 3 matches
    r = bench.score(pair, rs0, rs1, bench.protocol(pair), _matches(k0[:3], k1[:3]), opts)
    assert r["corner_error"] == np.inf and r["H_est"] is None and r["mma"] == [1.0] * 10


def test_homography_summary():
    bench = registry.get("homography")
    mma = [np.linspace(0.1, 1.0, 10), np.full(10, 0.5), np.zeros(10), np.ones(10)]
    recs = [_record("homography", corner_error=e, mma=list(m)) for e, m in zip([4.0, np.inf, 1.0, 2.0], mma)]
    s = bench.summarize(recs)
    # sorted errors 1, 2, 4 (and a failure) of N = 4: the recall curve (0,0) (1,.25) (2,.5) (4,.75)
    # t = 3: (.125 + .375 + .5) / 3; t = 5: (.125 + .375 + 1.25 + .75) / 5; t = 10: (2.5 - .75 + 6 * .75) / 10
    assert s["auc@3"] == pytest.approx(1.0 / 3.0)
    assert s["auc@5"] == pytest.approx(0.5)
    assert s["auc@10"] == pytest.approx(0.625)
    assert s["mma@1"] == pytest.approx((0.1 + 0.5 + 0 + 1) / 4)
    assert s["mma@10"] == pytest.approx((1.0 + 0.5 + 0 + 1) / 4)
    assert s["failures"] == 1
    full = report.summarize(recs)
    assert list(full)[:3] == ["pairs", "matches", "time_s"] and full["pairs"] == 4 and full["time_s"] == 0.5


def _synth_pose(n, seed, K=None):
    K = np.array([[300.0, 0, 162], [0, 300.0, 122], [0, 0, 1]]) if K is None else K
    k0, k1, T = _two_view(K, K, n, seed)
    return K, k0, k1, T


@pytest.mark.parametrize("dataset", ["syn", "scannet"])
def test_pose_score_known_pose(dataset):
    bench = registry.get("pose")
    K, k0, k1, T = _synth_pose(200, 1)
    pair = _pair(PosePair, "pose", size=(324, 244), dataset=dataset, K0=K, K1=K, T_0to1=T)
    proto = bench.protocol(pair)
    new = (640, 480) if dataset == "scannet" else (320, 240)
    rs = geo.Resize((324, 244), new)
    scale = np.array([new[0] / 324, new[1] / 244])  # the matcher sees the resized images
    r = bench.score(pair, rs, rs, proto, _matches(k0 * scale, k1 * scale), EvalOptions())
    assert r["R_error"] < 0.05 and r["t_error"] < 0.05
    assert r["pose_error"] == max(r["R_error"], r["t_error"])
    assert r["epi_threshold"] == (5e-4 if dataset == "scannet" else 1e-4)
    assert r["epi_precision"] == 1.0 and r["n_inliers"] >= 190
    # half the matches moved 20 px down (off their epipolar lines, which run along the x axis here):
    # the pose still comes from the other half, and the GT epipolar precision is exactly one half
    k1_bad = k1.copy()
    k1_bad[::2, 1] += 20.0
    r = bench.score(pair, rs, rs, proto, _matches(k0 * scale, k1_bad * scale), EvalOptions())
    assert r["epi_precision"] == 0.5 and r["pose_error"] < 0.5
    r = bench.score(pair, rs, rs, proto, _matches(k0[:3], k1[:3]), EvalOptions())
    assert r["R_error"] == r["t_error"] == r["pose_error"] == np.inf and r["n_inliers"] == 0


def test_pose_summary():
    bench = registry.get("pose")
    recs = [_record("pose", pose_error=e, epi_precision=p) for e, p in zip([4.0, np.inf, 1.0, 2.0], [1, 0, .5, .5])]
    s = bench.summarize(recs)
    # the same curve as above: t = 5 gives 0.5; t = 10: 6.25 / 10; t = 20: (1.75 + 16 * .75) / 20
    assert s["auc@5"] == pytest.approx(0.5)
    assert s["auc@10"] == pytest.approx(0.625)
    assert s["auc@20"] == pytest.approx(13.75 / 20)
    assert s["epi_precision"] == pytest.approx(0.5) and s["failures"] == 1


def test_correspondences_score_rectified_stereo():
    """A sideways camera move: epipolar lines are image rows, so a GT point moved d px down lies d px
    from its line in each image and its symmetric distance is sqrt(2) d."""
    bench = registry.get("correspondences")
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)

    def project(X):
        p = X @ K.T
        return p[:, :2] / p[:, 2:]

    X, G = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (150, 3)), rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (9, 3))
    t = np.array([-0.5, 0.0, 0.0])
    d = np.array([0.1, 0.2, 0.3, 0.5, 0.8, 1.3, 2.1, 3.4, 5.5])
    g0, g1 = project(G), project(G + t) + np.c_[np.zeros(9), d]
    pair = _pair(CorrespondencePair, "correspondences", size=(320, 240), corrs=np.c_[g0, g1])
    rs = geo.Resize((320, 240), (320, 240))
    for f_method in ("magsac", "ransac"):
        r = bench.score(pair, rs, rs, bench.protocol(pair), _matches(project(X), project(X + t)),
                        EvalOptions(f_method=f_method))
        assert r["f_error"] == pytest.approx(np.sqrt(2) * d.mean(), abs=1e-3), f_method
        assert r["f_error_median"] == pytest.approx(np.sqrt(2) * 0.8, abs=1e-3)
        assert r["n_inliers"] == 150
    # matches given in a frame resized to half: the score maps them back to native pixels first
    half = geo.Resize((320, 240), (160, 120))
    r = bench.score(pair, half, half, bench.protocol(pair), _matches(project(X) / 2, project(X + t) / 2),
                    EvalOptions())
    assert r["f_error"] == pytest.approx(np.sqrt(2) * d.mean(), abs=1e-2)
    r = bench.score(pair, rs, rs, bench.protocol(pair), _matches(project(X)[:7], project(X + t)[:7]), EvalOptions())
    assert r["f_error"] == r["f_error_median"] == np.inf and r["n_inliers"] == 0


def test_correspondences_summary():
    bench = registry.get("correspondences")
    s = bench.summarize([_record("correspondences", f_error=e) for e in [0.5, 2.0, 7.0, np.inf]])
    assert s == {"success@1": 0.25, "success@3": 0.5, "success@5": 0.5, "success@10": 0.75,
                 "median_f_error": 4.5, "failures": 1}


def test_report_tables_curves_and_captions():
    recs = [_record("homography", method=m, corner_error=e, mma=[0.5] * 10)
            for m, e in (("a", 1.0), ("b", np.inf))]
    recs += [_record("pose", method=m, pose_error=e, epi_precision=1.0) for m, e in (("a", 3.0), ("b", 30.0))]
    summ = report.summaries(recs)
    assert set(summ) == {"homography/syn/c", "pose/syn/c"}
    table = report.format_tables(summ, ["a", "b"], "head")
    lines = table.splitlines()
    assert lines[0] == "head"
    row = next(line for line in lines if line.startswith("AUC@3px")).split()
    # one error of 1 px under t = 3: (3 - 1/2) / 3 in %; b failed
    assert row[1:] == [f"{100 * 2.5 / 3:.1f}", "0.0"]
    assert next(line for line in lines if line.startswith("failures")).split()[1:] == ["0", "1"]
    assert any(line.startswith("epi prec") for line in lines) and "inf" not in table
    panels = registry.get("homography").curves("syn", recs[:2], ["a", "b"])
    assert list(panels) == ["syn: corner error <= x px", "syn: MMA at x px"]
    x, y = panels["syn: corner error <= x px"]["a"]
    np.testing.assert_array_equal(x, np.arange(1, 11))
    np.testing.assert_array_equal(y, np.ones(10))
    x, y = registry.get("pose").curves("syn", recs[2:], ["a", "b"])["syn: pose error <= x deg"]["a"]
    np.testing.assert_array_equal(y, (np.arange(1, 21) >= 3).astype(float))
    assert report.example_caption("a", recs[0]) == [recs[0]["id"], "a: 10 matches, corner err 1.00px"]
    assert report.example_caption("b", recs[3])[1] == "b: 10 matches, pose err 30.00deg"
    f_rec = _record("correspondences", f_error=0.25)
    assert report.example_caption("c", f_rec)[1] == "c: 10 matches, F err 0.25px"
    # results.json: infinite errors as null, and back to inf when a run is continued
    saved = json.loads(json.dumps(report.json_safe(recs[1])))
    assert saved["corner_error"] is None and report.restore_failures(saved)["corner_error"] == np.inf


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
    pairs = load_manifest(require_shared("data", "manifest.json"))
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


def test_eval_hpatches_folder(tmp_path):
    _hpatches_layout(tmp_path / "hp", size=(64, 48))

    def no_matches(image0, image1):
        return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
                "confidence": np.zeros(0, np.float32)}

    doc = runner.main(["--methods", "", "--hpatches", str(tmp_path / "hp"), "--out", str(tmp_path / "o"),
                   "--no-progress"], extra_methods={"none": no_matches})
    s = doc["summary"]
    for cat in ("viewpoint", "illumination"):
        assert s[f"homography/hpatches/{cat}"]["none"]["pairs"] == 5
        assert s[f"homography/hpatches/{cat}"]["none"]["failures"] == 5
        assert s[f"homography/hpatches/{cat}"]["none"]["mma@10"] == 0.0
    assert s["homography/hpatches/all"]["none"]["pairs"] == 10


# ----------------------------------------------------------------------------- real dev data


def _run_real(out):
    manifest = require_shared("data", "manifest.json")
    argv = ["--methods", "sift,orb", "--manifest", str(manifest), "--out", str(out), "--no-progress",
            "--select", "^(oxford/boat/1-2|middlebury/motorcycle|wxbs/WLABS/kpi)$", "--max-size", "320"]
    return runner.main(argv)


@pytest.mark.slow
def test_eval_real_pairs_sift_orb(tmp_path, capsys):
    doc = _run_real(tmp_path / "a")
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
    again = _run_real(tmp_path / "b")

    def strip(d):
        pairs = json.loads(json.dumps(report.json_safe(d)))["pairs"]
        return [{k: v for k, v in r.items() if k != "time_s"} for r in pairs]

    assert strip(doc) == strip(again)


@pytest.mark.slow
def test_eval_topicfm_random_weights(synthetic, tmp_path, capsys):
    pytest.importorskip("topicfm_jax.inference.matcher")
    manifest, _ = synthetic
    doc = runner.main(["--random-weights", "--preset", "small", "--methods", "topicfm,sift", "--manifest",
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


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_eval_scale_search_option(synthetic, tmp_path, capsys):
    manifest, _ = synthetic
    base = ["--random-weights", "--preset", "small", "--methods", "topicfm", "--manifest", str(manifest),
            "--select", "^synth/h$", "--max-size", "160", "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit) as e:
        runner.main([*base, "--scale-search", "1,zero"])
    assert e.value.code == 2 and "--scale-search" in capsys.readouterr().err
    runner.main([*base, "--scale-search", "1,0.5"])
    label = "topicfm[RANDOM-small][scales 1,0.5]"
    saved = json.loads((tmp_path / "results.json").read_text())
    assert "scale search" in saved["meta"]["methods"][label]
    assert {r["method"] for r in saved["pairs"]} == {label}


def test_rotation_angle_keeps_small_angles_of_nearly_orthonormal_rotations():
    """A ground-truth rotation written with a few digits is orthonormal to ~1e-6; the angle to it must still
    resolve hundredths of a degree (the arccos of the trace alone read them as 0), and large angles stay exact."""
    from scipy.spatial.transform import Rotation

    R_gt = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    noisy_gt = R_gt * (1 + 1e-6)  # what a rotation written to six digits can be off by
    for deg in (0.005, 0.01, 0.05, 1.0, 90.0, 179.0):
        R = Rotation.from_rotvec(np.deg2rad(deg) * np.array([0.6, 0.0, 0.8])).as_matrix() @ R_gt
        assert geo.angle_error_rotation(R, noisy_gt) == pytest.approx(deg, rel=1e-3, abs=2e-4)
        assert geo.angle_error_rotation(R, R_gt) == pytest.approx(deg, rel=1e-6, abs=1e-7)
    assert geo.angle_error_rotation(R_gt, R_gt) == 0.0
