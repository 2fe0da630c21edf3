"""benchmarks/invariance.py: its pairs carry the right homography (SIFT, which is rotation and scale
invariant, succeeds on them and fails against a wrong GT), its shift check reads an unbiased
detector as ratio 1, and the CLI prints both tables and writes the JSON."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from topicfm_jax.data.synthetic import load_skimage_photo
from topicfm_jax.evaluation.baselines import sift_method

ROOT = Path(__file__).resolve().parents[2]
SIZE = (240, 320)


def _module():
    return importlib.import_module("benchmarks.invariance")


@pytest.fixture(scope="module")
def inv():
    return _module()


@pytest.fixture(scope="module")
def photo():
    img = load_skimage_photo("astronaut")
    if img is None:
        pytest.skip("scikit-image's astronaut photo is not installed")
    return img


def test_similarity_fixes_the_centre_and_scales_by_zoom(inv):
    S = inv.similarity(30.0, 2.0, SIZE)
    c = np.array([(SIZE[1] - 1) / 2, (SIZE[0] - 1) / 2, 1.0])
    np.testing.assert_allclose(S @ c, c, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(S[:2, :2]), 4.0)
    np.testing.assert_allclose(np.degrees(np.arctan2(S[1, 0], S[0, 0])), 30.0)


def test_sift_succeeds_on_the_pairs_and_fails_against_a_wrong_gt(inv, photo):
    sift = sift_method()
    for rot, zoom in ((0.0, 1.0), (45.0, 1.5), (180.0, 1.0), (30.0, 0.6)):
        im0, im1, H = inv.make_pair(photo, rot, zoom, SIZE)
        assert im0.shape == im1.shape == SIZE and im0.dtype == np.float32
        assert inv.corner_error(sift, im0, im1, H) < 2.0, (rot, zoom)
    im0, im1, H = inv.make_pair(photo, 45.0, 1.5, SIZE)
    assert inv.corner_error(sift, im0, im1, inv.similarity(0.0, 1.5, SIZE)) > 20.0


def test_shift_check_reads_an_unbiased_detector_as_one(inv, photo):
    rows = inv.shift_response(sift_method(), [photo], [1.0, 2.5], SIZE)
    assert [r["dx"] for r in rows] == [1.0, 2.5]
    for r in rows:
        assert r["n"] > 50
        assert abs(r["ratio"] - 1.0) < 0.05 and r["within_0.5px"] > 0.8, r


def test_cli_prints_the_tables_and_writes_json(tmp_path, photo):
    import cv2

    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), (photo * 255).astype(np.uint8))
    out = tmp_path / "inv.json"
    cmd = [sys.executable, "-m", "benchmarks.invariance", "--methods", "sift", "--photos",
           str(folder), "--size", "240x320", "--rotations", "0,90", "--zooms", "1,2", "--shifts", "2",
           "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "sift: success (corner error < 5 px, %)" in proc.stdout and "sub-pixel refinement" in proc.stdout
    d = json.loads(out.read_text())
    assert d["rotations"] == [0.0, 90.0] and d["zooms"] == [1.0, 2.0]
    succ = np.asarray(d["results"]["sift"]["success"])
    assert succ.shape == (2, 2) and succ[0, 0] == 100.0
    assert d["shifts"]["sift"][0]["dx"] == 2.0


@pytest.mark.slow
def test_fine_heldout_uses_fixed_pairs_and_prints_a_line_per_model(tmp_path, photo, capsys):
    """studies/fine_heldout.py: the synthetic pairs are the same on every call (so every model is
    scored on the same pairs), distinct from one another, with an invertible GT; the CLI scores each
    model on them and prints its line."""
    import re

    import cv2

    mod = importlib.import_module("studies.fine_heldout")
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), (photo * 255).astype(np.uint8))
    a, b = (mod.held_out_pairs(str(folder), 2, (128, 160)) for _ in range(2))
    for x, y in zip(a, b):
        assert x["image0"].shape == (128, 160) and 0 <= x["image0"].min() and x["image1"].max() <= 1
        np.testing.assert_array_equal(x["image1"], y["image1"])
        np.testing.assert_array_equal(x["H_0to1"], y["H_0to1"])
        assert abs(np.linalg.det(x["H_0to1"])) > 1e-6
    assert not np.allclose(a[0]["H_0to1"], a[1]["H_0to1"])
    assert mod.main(["--random-preset", "small", "--photos", str(folder), "--pairs", "2", "--size", "128x160"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("RANDOM-small:")]
    assert len(lines) == 1, lines
    m = re.search(r"AUC@1/3/5 ([\d.]+) / ([\d.]+) / ([\d.]+), median err", lines[0])
    assert m and all(0 <= float(v) <= 100 for v in m.groups()), lines[0]
    assert "shifts: mean ratio" in lines[0]
