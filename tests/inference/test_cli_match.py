"""`topicfm-jax match`, in-process: pictures and match files written, random-weight warning, user errors -> 2."""

import json

import cv2
import numpy as np
import pytest
from conftest import textured_scene as scene

from topicfm_jax import checkpoint
from topicfm_jax.checkpoint import save_model
from topicfm_jax.cli.main import main
from topicfm_jax.cli.match import RANDOM_WARNING
from topicfm_jax.inference.matcher import Matcher

# --resize 160 keeps the 128x160 images at their size: one small bucket
RANDOM = ["--random-weights", "--preset", "small", "--threshold", "0", "--resize", "160"]


@pytest.fixture
def images(tmp_path):
    big = scene(176, 208, 5)
    a, b = tmp_path / "a.png", tmp_path / "b.jpg"
    cv2.imwrite(str(a), big[:128, :160])
    cv2.imwrite(str(b), cv2.cvtColor(big[40:168, 30:190], cv2.COLOR_GRAY2BGR))  # colour file
    return str(a), str(b)


@pytest.mark.slow
def test_match_writes_pictures_and_matches(images, tmp_path, capsys):
    out, js = tmp_path / "o" / "res.png", tmp_path / "o" / "m.json"
    rc = main(["match", *images, *RANDOM, "--out", str(out), "--json", str(js), "--topics", "--max-matches", "12"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert RANDOM_WARNING in cap.err
    line = cap.out.strip().splitlines()
    assert len(line) == 1 and " F inliers (" in line[0] and " in " in line[0] and str(out) in line[0]
    pic = cv2.imread(str(out))
    assert pic.shape == (128, 160 + 10 + 160, 3)
    topics = cv2.imread(str(tmp_path / "o" / "res_topics.png"))
    assert topics.shape == pic.shape
    d = json.loads(js.read_text())
    n = d["num_matches"]
    assert line[0].startswith(f"{n} matches")
    assert 0 < n <= 12 and len(d["keypoints0"]) == len(d["keypoints1"]) == len(d["confidence"]) == n
    assert d["random_weights"] is True and d["size0"] == [160, 128] and d["threshold"] == 0.0
    assert len(d["covisible_topics"]) == 4 and np.asarray(d["topic_map0"]).shape == (16, 20)
    assert d["confidence"] == sorted(d["confidence"], reverse=True)
    # the default geometric check: F with USAC_MAGSAC, the mask and both counts
    assert d["ransac"]["model"] == "F" and d["ransac"]["method"] == "USAC_MAGSAC"
    assert d["ransac"]["threshold_px"] == 1.0 and d["ransac"]["confidence"] == 0.999
    k = d["num_inliers"]
    assert len(d["inliers"]) == n and sum(d["inliers"]) == k and d["num_outliers"] == n - k
    assert f"{n} matches, {k} F inliers" in line[0]

    npz = tmp_path / "m.npz"  # the same matches as arrays (same bucket: no new compilation)
    assert main(["match", *images, *RANDOM, "--out", str(out), "--json", str(npz), "--max-matches", "12"]) == 0
    z = np.load(npz)
    np.testing.assert_allclose(z["keypoints0"], d["keypoints0"], atol=1e-3)
    info = json.loads(str(z["info"]))
    assert info["model"] == "random weights, preset small"
    assert z["inliers"].tolist() == d["inliers"] and info["num_inliers"] == k


@pytest.mark.slow
def test_ransac_options(images, tmp_path, capsys):
    js = tmp_path / "m.json"
    base = ["match", *images, *RANDOM, "--out", str(tmp_path / "r.png"), "--json", str(js)]
    assert main([*base, "--ransac", "none"]) == 0
    d = json.loads(js.read_text())
    assert d["ransac"] is None and d["inliers"] is None and d["num_inliers"] is None and d["num_outliers"] is None
    assert " inliers" not in capsys.readouterr().out
    npz = tmp_path / "m.npz"
    assert main(["match", *images, *RANDOM, "--out", str(tmp_path / "r.png"), "--json", str(npz), "--ransac",
                 "none"]) == 0
    assert "inliers" not in np.load(npz).files
    assert main([*base, "--ransac", "h", "--ransac-px", "2.5"]) == 0
    d = json.loads(js.read_text())
    assert d["ransac"]["model"] == "H" and d["ransac"]["threshold_px"] == 2.5 and d["ransac"]["min_matches"] == 4
    assert len(d["inliers"]) == d["num_matches"] == d["num_inliers"] + d["num_outliers"]
    assert " H inliers (" in capsys.readouterr().out
    # too few matches for F (buffer of 5 < 8): every match an outlier, no model, no crash
    assert main([*base, "--max-matches", "5"]) == 0
    d = json.loads(js.read_text())
    assert d["num_matches"] <= 5 and d["num_inliers"] == 0 and d["num_outliers"] == d["num_matches"]
    assert d["ransac"]["found_model"] is False and not any(d["inliers"])
    assert main([*base, "--ransac-px", "0"]) == 2
    assert "--ransac-px must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: not a choice
        main([*base, "--ransac", "E"])
    assert e.value.code == 2


@pytest.mark.slow
def test_user_errors_exit_2_with_what_to_do(images, tmp_path, capsys, monkeypatch):
    a, b = images
    out = ["--out", str(tmp_path / "r.png")]

    def err(argv):
        rc = main(["match", *argv])
        e = capsys.readouterr().err
        assert rc == 2, e
        return e

    missing = str(tmp_path / "nope.png")
    assert f"image1: file not found: {missing}" in err([a, missing, *RANDOM, *out])
    junk = tmp_path / "junk.png"
    junk.write_text("not a picture")
    assert f"cannot read {junk} as an image" in err([str(junk), b, *RANDOM, *out])
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((30, 400), np.uint8))
    e = err([a, str(tiny), *RANDOM, *out])
    assert "too small" in e and str(tiny) in e and "larger" in e
    assert "--json must end in .json or .npz" in err([a, b, *RANDOM, *out, "--json", "m.txt"])
    assert "--threshold" in err([a, b, *RANDOM[:-4], "--threshold", "1.5", *out])

    monkeypatch.setattr(checkpoint, "WEIGHTS_ROOT", tmp_path / "no_weights")
    e = err([a, b, *out])
    assert "no shipped weights" in e and "topicfm-jax convert" in e and "train" in e

    m = Matcher.random("small")
    d = save_model(tmp_path / "model", m.cfg, m.variables)
    cfg = json.loads((d / "config.json").read_text())
    cfg["model"]["backbone"]["initial_dim"] = 48  # config no longer fits the weights
    (d / "config.json").write_text(json.dumps(cfg))
    e = err([a, b, "--weights", str(d), *out])
    assert "do not fit" in e and "conv1" in e
    assert "not found" in err([a, b, "--weights", str(tmp_path / "none"), *out])
    assert "--preset selects" in err([a, b, "--weights", str(d), "--preset", "small", *out])
