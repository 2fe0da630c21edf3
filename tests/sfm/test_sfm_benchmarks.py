"""The SfM benchmarks and studies on a small synthetic scene (tests/sfm/sfm_scene.py), each in a subprocess:
benchmarks.sfm_matching, studies.sfm_refine and studies.loo_refine run and report sane numbers."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_sfm_matching_benchmark_runs(tmp_path):
    """benchmarks/sfm_matching.py on 3 images of the synthetic scene with random small weights: both routes
    run on the same pairs, the staged one with one backbone pass per image."""
    from sfm_scene import make_scene

    scene = make_scene(tmp_path / "scene", n=3)
    out = tmp_path / "sfm.json"
    cmd = [sys.executable, "-m", "benchmarks.sfm_matching", "--images", str(scene["images"]),
           "--limit", "3", "--resize", "160", "--random-weights", "--preset", "small", "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "staged / one by one" in proc.stdout
    d = json.loads(out.read_text())
    staged, pairs = d["routes"]
    assert (staged["route"], pairs["route"]) == ("staged", "pairs")
    assert staged["pairs"] == pairs["pairs"] == 3 and staged["backbone_passes"] == 3 and pairs["backbone_passes"] == 6
    assert staged["matches"] == pairs["matches"] and staged["hw"] == [112, 160]
    assert d["ratio"] == staged["seconds"] / pairs["seconds"] > 0 and staged["peak_rss_mb"] > 0
    assert 0 < staged["peak_cache_mb"]


@pytest.mark.slow  # ~25 s: a subprocess that loads the model, compiles, matches and maps
def test_sfm_refine_benchmark_runs(tmp_path):
    """studies/sfm_refine.py on 4 images of the synthetic scene with the shipped weights at their own size
    (320 px): matching and refinement (ka+ba) timed on the same scene, a map per image."""
    from sfm_scene import make_scene

    scene = make_scene(tmp_path / "scene", n=4)
    out = tmp_path / "refine.json"
    cmd = [sys.executable, "-m", "studies.sfm_refine", "--images", str(scene["images"]),
           "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "refinement / matching" in proc.stdout
    d = json.loads(out.read_text())
    assert d["pairs"] == 6 and d["matching_s"] > 0 and d["refinement"]["maps_made"] == 4
    assert d["ratio"] == d["refinement_s"] / d["matching_s"] and d["refinement_s"] >= d["refinement_maps_s"] > 0
    assert d["mode"] == "ka+ba" and d["mapping_s"] > 0 and d["refinement_model_s"] > 0
    assert d["refinement_s"] == d["refinement_ka_s"] + d["refinement_model_s"]


@pytest.mark.slow  # ~1 min: a subprocess that matches 4 images, then 2 x 4 folds
def test_loo_refine_benchmark_separates_the_model_and_the_query(tmp_path):
    """studies/loo_refine.py on the synthetic scene: a cell per (model setting, query setting), each with
    every image localized once; the query settings share their fold's model, so an unrefined query gives the
    same 2D-3D matches for it whatever the others do, and a refined query that drops uncertain points has
    fewer than one that keeps them."""
    from sfm_scene import make_scene

    scene = make_scene(tmp_path / "scene", n=4)
    out = tmp_path / "loo.json"
    cmd = [sys.executable, "-m", "studies.loo_refine", "--images", str(scene["images"]),
           "--gt", str(scene["gt"]), "--models", "none,ka+ba", "--queries", "off,ka,ka:stay",
           "--work", str(tmp_path / "work"), "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| model | query off | query ka | query ka, uncertain stay |" in proc.stdout
    d = json.loads(out.read_text())
    cells = {(c["model"], c["query"], c["query_uncertain"]): c for c in d["cells"]}
    assert len(cells) == 6 and d["matching"]["pairs_matched"] == 6
    for c in cells.values():
        assert [r["name"] for r in c["queries"]] == scene["names"] and all(r["success"] for r in c["queries"])
        assert c["median_mm"] == pytest.approx(1000 * np.median([r["error_m"] for r in c["queries"]]))
    for model in ("none", "ka+ba"):
        drop, keep = cells[(model, "ka", "leave")]["queries"], cells[(model, "ka", "stay")]["queries"]
        assert all(a["num_2d3d"] <= b["num_2d3d"] for a, b in zip(drop, keep))
        assert sum(a["num_2d3d"] for a in drop) < sum(b["num_2d3d"] for b in keep)
    with_none = [r["points3D"] for r in cells[("none", "off", "leave")]["queries"]]
    assert with_none == [r["points3D"] for r in cells[("none", "ka", "stay")]["queries"]]  # one model per fold
    assert cells[("none", "off", "leave")]["mean_deg"] == pytest.approx(
        np.mean([r["error_deg"] for r in cells[("none", "off", "leave")]["queries"]]))
    # --every 2: every other image localized, each as in the full run (the matches reused from --work)
    half = tmp_path / "half.json"
    proc = subprocess.run(cmd[:cmd.index("--models")] + ["--models", "none", "--queries", "off", "--every", "2",
                                                        "--work", str(tmp_path / "work"), "--json", str(half)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (c,) = json.loads(half.read_text())["cells"]
    full = {r["name"]: r for r in cells[("none", "off", "leave")]["queries"]}
    assert [r["name"] for r in c["queries"]] == scene["names"][::2]
    for r in c["queries"]:
        assert r["error_m"] == pytest.approx(full[r["name"]]["error_m"], rel=1e-6, abs=1e-9)
    bad = subprocess.run([sys.executable, "-m", "studies.loo_refine", "--images",
                          str(scene["images"]), "--gt", str(scene["gt"]), "--models", "sometimes"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "unknown setting 'sometimes'" in bad.stderr


def test_refine_loso_compare(tmp_path):
    """studies/refine_loso's --compare report: per scene and setting in both folders, AUC@1/2/5 of one folder's
    records minus the other's, in points, and the largest difference; settings or scenes that only one folder
    has and COLMAP SIFT are left out."""
    from studies.refine_loso import compare, report

    def record(folder, scene, setting, aucs):
        (folder / scene).mkdir(parents=True, exist_ok=True)
        sfm = {f"pose_auc@{t}": a for t, a in zip((1, 2, 5), aucs)} | {"mean_reprojection_error": 0.5}
        (folder / scene / f"{setting}.json").write_text(json.dumps({"scene": scene, "setting": setting, "sfm": sfm}))

    fast, exact = tmp_path / "fast", tmp_path / "exact"
    record(fast, "herz_jesu_p8", "none", (0.80, 0.90, 0.96))
    record(exact, "herz_jesu_p8", "none", (0.81, 0.895, 0.96))
    record(fast, "herz_jesu_p8", "rba", (0.70, 0.80, 0.90))
    record(exact, "herz_jesu_p8", "rba", (0.70, 0.80, 0.90))
    record(fast, "herz_jesu_p8", "sift", (0.1, 0.2, 0.3))
    record(exact, "herz_jesu_p8", "sift", (0.5, 0.6, 0.7))
    record(fast, "herz_jesu_p8", "ka+ba", (0.1, 0.2, 0.3))  # only in one folder
    record(exact, "fountain_p11", "none", (0.5, 0.6, 0.7))
    text = compare(fast, exact)
    lines = text.splitlines()
    assert len(lines) == 4, text  # header, p8 none, p8 rba, largest
    assert "herz_jesu_p8" in lines[1] and "none" in lines[1] and "-1.00 / +0.50 / +0.00" in lines[1]
    assert "(80.00 / 90.00 / 96.00 against 81.00 / 89.50 / 96.00)" in lines[1]
    assert "rba" in lines[2] and "+0.00 / +0.00 / +0.00" in lines[2]
    assert lines[3] == "largest difference: 1.00 points"
    one = report(fast)  # one scene: its table, nothing held out
    assert "| none | 80.00 / 90.00 / 96.00, 0.500 |" in one and "held out" not in one
