"""TopicFM+ through the user-facing paths: a packed model folder in `Matcher.from_checkpoint`, results in
final-confidence order (the raw network output in the reference's order), `topicfm-jax match --preset
... --random-weights`, eval.py with a random TopicFM+ preset, and a `jax.export` round trip."""

import json
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from topicfm_jax.checkpoint import load_model, save_model
from topicfm_jax.cli.main import main
from topicfm_jax.inference.export import OUTPUT_KEYS, export_matcher, load_exported
from topicfm_jax.inference.matcher import Matcher
from topicfm_jax.inference.network import compiled_network
from topicfm_jax.utils.images import read_image

ROOT = Path(__file__).resolve().parents[2]
ASSETS = [ROOT / "topicfm_jax" / "assets" / f"san_marco_{k}.jpg" for k in (0, 1)]


@pytest.fixture(scope="module")
def pair():
    return tuple(read_image(p) for p in ASSETS)


@pytest.fixture(scope="module")
def plus(pair):
    """TopicFM+ (plus_small dims) with random weights and the pair's BatchNorm statistics: many (meaningless)
    confident matches (coarse threshold 0.02)."""
    return Matcher.random("plus_small", calibrate_on=list(pair), threshold=0.02)


def _as_f32(variables):
    return jax.tree.map(lambda x: np.asarray(x, np.float32), jax.device_get(variables))


@pytest.mark.slow
def test_packed_folder_loads_in_matcher_from_checkpoint(plus, pair, tmp_path):
    """Model folder -> `topicfm-jax pack` (float32 and float16) -> Matcher.from_checkpoint: the plus config
    and the same matches as the matcher on those (rounded) weights."""
    r = plus(*pair)
    assert len(r) > 20
    save_model(tmp_path / "model", plus.cfg, _as_f32(plus.variables))
    for dtype in ("float32", "float16"):
        packed = tmp_path / f"packed_{dtype}"
        assert main(["pack", str(tmp_path / "model"), str(packed), "--dtype", dtype]) == 0
        m = Matcher.from_checkpoint(packed)
        assert m.cfg == plus.cfg and m.cfg.plus and m.cfg.coarse.n_samples == 4
        got = m(*pair)
        want = r
        if dtype == "float16":
            rounded = jax.tree.map(lambda x: np.asarray(x).astype(np.float16).astype(np.float32),
                                   _as_f32(plus.variables))
            want = Matcher(plus.cfg, rounded)(*pair)
        np.testing.assert_array_equal(got.keypoints0, want.keypoints0)
        np.testing.assert_array_equal(got.keypoints1, want.keypoints1)
        np.testing.assert_array_equal(got.confidence, want.confidence)
        np.testing.assert_array_equal(got.covisible_topics, want.covisible_topics)
    cfg, _ = load_model(tmp_path / "packed_float16")
    assert cfg.generation == "plus"


@pytest.mark.slow
def test_results_are_in_final_confidence_order(plus, pair):
    """TopicFM+'s final confidence (fine x coarse) does not follow the slots' coarse order: the result is
    sorted by it (stable), the raw output keeps the slots' order."""
    out, info = plus.match_batch_raw([pair])
    valid = np.asarray(out.valid[0])
    raw_conf = np.asarray(out.confidence[0])[valid]
    assert np.any(np.diff(raw_conf) > 0)  # not monotone in the network's (coarse) order
    r = plus(*pair)
    assert np.all(np.diff(r.confidence) <= 0)
    order = np.argsort(-raw_conf, kind="stable")
    np.testing.assert_array_equal(r.confidence, raw_conf[order])
    s0, s1 = info[0][2], info[0][3]
    np.testing.assert_allclose(r.keypoints0, np.asarray(out.keypoints0[0])[valid][order] * np.asarray(s0), rtol=1e-6)
    np.testing.assert_allclose(r.keypoints1, np.asarray(out.keypoints1[0])[valid][order] * np.asarray(s1), rtol=1e-6)
    # the geometric check runs on the sorted matches
    checked = r.checked("F")
    assert checked.inliers.shape == r.confidence.shape


@pytest.mark.slow
def test_aaai23_results_keep_the_slot_order(pair):
    """AAAI-23: the final confidence is the coarse one, so the slots already are in confidence order and the
    result is exactly the valid slots in that order."""
    m = Matcher.random("small", calibrate_on=list(pair), threshold=0.02)
    out, _ = m.match_batch_raw([pair])
    valid = np.asarray(out.valid[0])
    r = m(*pair)
    np.testing.assert_array_equal(r.confidence, np.asarray(out.confidence[0])[valid])
    assert len(r) > 0 and np.all(np.diff(r.confidence) <= 0)


@pytest.mark.slow
def test_cli_match_with_a_random_plus_preset(tmp_path, capsys):
    """`topicfm-jax match --preset plus_small --random-weights` (the same route as --preset fast / plus)."""
    out = tmp_path / "m.json"
    rc = main(["match", str(ASSETS[0]), str(ASSETS[1]), "--preset", "plus_small", "--random-weights",
               "--json", str(out), "--out", str(tmp_path / "m.png"), "--ransac", "none"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "random" in cap.err.lower() and (tmp_path / "m.png").is_file()
    d = json.loads(out.read_text())
    n = d["num_matches"]
    assert len(d["keypoints0"]) == len(d["keypoints1"]) == len(d["confidence"]) == n
    assert np.all(np.diff(d["confidence"]) <= 0)
    assert np.asarray(d["topic_map0"]).ndim == 2 and d["num_inliers"] is None


def _manifest(root: Path) -> Path:
    """A homography and a pose pair of noise images (320x240)."""
    rng = np.random.default_rng(0)
    for name in ("h0", "h1", "p0", "p1"):
        cv2.imwrite(str(root / f"{name}.png"), rng.integers(0, 255, (240, 320), dtype=np.uint8))
    K = [[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]
    T = np.eye(4)
    T[:3, 3] = [-0.5, 0.0, 0.05]
    conventions = {k: "relative to the folder holding this manifest" for k in
                   ("paths", "size", "pixel_coords", "homography", "pose", "correspondences")}
    common = {"size0": [320, 240], "size1": [320, 240], "dataset": "synth"}
    pairs = [
        {"id": "synth/h", "kind": "homography", "category": "warp", "image0": "h0.png", "image1": "h1.png",
         "H_0to1": [[1.0, 0.02, 5.0], [-0.01, 1.0, 3.0], [0.0, 0.0, 1.0]], **common},
        {"id": "synth/p", "kind": "pose", "category": "cam", "image0": "p0.png", "image1": "p1.png",
         "K0": K, "K1": K, "T_0to1": T.tolist(), **common},
    ]
    path = root / "manifest.json"
    path.write_text(json.dumps({"conventions": conventions, "pairs": pairs}))
    return path


@pytest.mark.slow
def test_eval_with_a_random_plus_preset(tmp_path):
    from topicfm_jax.evaluation import runner

    manifest = _manifest(tmp_path)
    out = tmp_path / "eval"
    doc = runner.main(["--random-weights", "--preset", "plus_small", "--methods", "topicfm", "--manifest",
                       str(manifest), "--out", str(out), "--no-progress"])
    method = "topicfm[RANDOM-plus_small]"
    assert not doc.get("skipped"), doc.get("skipped")
    assert set(doc["summary"]) == {"homography/synth/warp", "pose/synth/cam"}
    for s in doc["summary"].values():
        assert list(s) == [method]
    saved = json.loads((out / "results.json").read_text())
    assert sorted(r["id"] for r in saved["pairs"]) == ["synth/h", "synth/p"]
    assert saved["meta"]["complete"]


@pytest.mark.slow
def test_export_round_trip_of_a_plus_model(plus, pair, tmp_path):
    """jax.export of TopicFM+ (plus_small): the deserialised matcher gives the jitted network's outputs."""
    shape = (240, 320)
    ims = [cv2.resize(plus.prepare(p)[0], shape[::-1]) for p in pair]
    im0, im1 = (np.asarray(x, np.float32)[None] for x in ims)
    m0 = np.ones((1, shape[0] // 8, shape[1] // 8), bool)
    path = tmp_path / "plus.jaxexp"
    path.write_bytes(export_matcher(plus.variables, plus.cfg, shape, shape, 1))
    run = load_exported(path)
    got = run(im0, im1, m0, m0)
    exe, _ = compiled_network(plus.cfg, plus.variables, 1, shape, shape)
    want = exe(plus.variables, im0, im1, m0, m0)
    assert sorted(got) == sorted(OUTPUT_KEYS)
    # a separately compiled program: float32 rounding differs, and the detector softmax at temperature 0.1
    # amplifies it in the refined keypoints (the parity tolerance TOL_PX_PLUS, 5e-3 px; 1e-3 window units)
    tol = {"keypoints0": dict(rtol=0, atol=5e-3), "keypoints1": dict(rtol=0, atol=5e-3),
           "expec_f": dict(rtol=0, atol=1e-3), "confidence": dict(rtol=1e-3, atol=1e-6)}
    for k in OUTPUT_KEYS:
        w = np.asarray(getattr(want, k))
        assert got[k].shape == w.shape and got[k].dtype == w.dtype, k
        if np.issubdtype(w.dtype, np.floating):
            np.testing.assert_allclose(got[k], w, **tol.get(k, dict(rtol=1e-4, atol=1e-5)), err_msg=k)
        else:
            np.testing.assert_array_equal(got[k], w, err_msg=k)
    assert int(np.asarray(want.valid).sum()) > 20
