"""The simulation of `benchmarks/sfm_scale.py` at N = 50, through its command line: a synthetic street, raw
matches in TopicFM's pattern written into the stores as if matched, then `reconstruct` against the known poses
(streamed merge, files, database, COLMAP's verification and triangulation with its bundle adjustment,
reconstruct's default) and `localize` of synthetic queries: every image triangulated, every query within
0.25 m and 2 degrees; the stage table and the JSON of the run."""

import inspect
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require_pycolmap

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sfm_scale():
    require_pycolmap()
    from benchmarks import sfm_scale

    return sfm_scale


def test_synthetic_matches_follow_topicfms_pattern(sfm_scale):
    scene = sfm_scale.Street(200, 5, seed=3)
    names = {n for p in scene.pairs for n in p}
    assert names == set(scene.names) and len(set(map(frozenset, scene.pairs))) == len(scene.pairs)
    firsts = {n: 0 for n in scene.names}
    for a, _ in scene.pairs:
        firsts[a] += 1
    counts = {n: sum(n in p for p in scene.pairs) for n in scene.names}
    # each image with its 20 most covisible (fewer where fewer images see its facade: at the street's ends)
    assert np.median(list(counts.values())) >= sfm_scale.PAIRS_PER_IMAGE and min(counts.values()) >= 5
    assert np.mean([firsts[n] / counts[n] for n in scene.names]) == pytest.approx(0.5, abs=0.1)
    assert all(a.startswith("db/") and b.startswith("query/") for a, b in scene.query_pairs)
    rng = np.random.default_rng(0)
    a, b = scene.pairs[len(scene.pairs) // 2]
    k0, k1, s = scene.pair_matches(a, b, rng)
    assert 1350 <= len(s) <= 1650 and k0.dtype == k1.dtype == s.dtype == np.float32
    assert np.all(k0 % sfm_scale.CELL == 0)  # image0: the coarse grid
    assert np.all((s >= 0.2) & (s <= 1.0))
    # image1: the projection of the facade point image0 sees there, 0.5 px of noise, 10-20% outliers
    X, hit = sfm_scale.back_project(*scene.pose(a), k0.astype(np.float64))
    uv, seen = sfm_scale.project(*scene.pose(b), X)
    assert hit.all() and seen.all()
    err = np.linalg.norm(k1 - uv, axis=1)
    inlier = err < 3.0
    assert 0.78 <= inlier.mean() <= 0.92
    assert np.sqrt(np.mean(err[inlier] ** 2)) == pytest.approx(0.5 * np.sqrt(2), rel=0.1)


@pytest.mark.slow  # ~60 s on 2 cores: COLMAP's verification and triangulation of 415 pairs
def test_fifty_images_all_triangulated_and_every_query_localized(sfm_scale, tmp_path, capsys):
    """The benchmark's command line at N = 50 (one size in the process, as `--images` runs it), with
    reconstruct's default bundle adjustment of the triangulation: the stage table printed, the JSON's stages
    timed and measured, the targets met (exit status 0), and the numbers of every stage."""
    out = tmp_path / "scale.json"
    code = sfm_scale.main(["--images", "50", "--queries", "20", "--triangulation-ba", "on", "--json", str(out),
                           "--work", str(tmp_path / "work")])
    stdout = capsys.readouterr().out
    assert code == 0, stdout[-3000:]
    assert "| N | pairs | queries (pairs) | peak RSS MB (COLMAP's stages) |" in stdout
    assert "N=50:" in stdout and "20/20 queries within 0.25 m / 2.0 deg" in stdout
    (r,) = json.loads(out.read_text())["results"]
    assert r["images"] == 50 and r["pairs"] >= 50 * 5 and r["query_pairs"] > 20 and r["triangulation_ba"] is True
    assert r["registered"] == 50 and r["triangulated_images"] == 50 and r["registration_ok"]
    assert r["localized"] == r["queries"] == 20 and r["localization_ok"]
    assert r["median_point_error_m"] < 0.01 and r["mean_reprojection_error"] < 1.0
    assert r["median_query_error"][0] < 0.02 and r["median_query_error"][1] < 0.1  # m, deg
    stages = r["stages"]
    assert set(stages) >= {"merge + files + database", "verification (COLMAP)", "triangulation (COLMAP)",
                           "localization"}
    assert all(s["seconds"] > 0 and s["peak_rss_mb"] > 0 for s in stages.values()), stages
    assert r["peak_rss_mb"] == max(s["peak_rss_mb"] for s in stages.values())
    assert r["colmap_peak_rss_mb"] == max(stages["verification (COLMAP)"]["peak_rss_mb"],
                                          stages["triangulation (COLMAP)"]["peak_rss_mb"])
    k = r["keypoints"]
    assert k["raw_observations"] == 2 * r["raw_matches"] and 0 < k["merged"] < k["raw_observations"]
    assert 0 < k["peak_pending_pairs"] < r["pairs"] // 2  # the merge's order: a band of the street waits


def test_the_benchmarks_triangulation_ba_is_off_unless_asked(sfm_scale, monkeypatch, tmp_path):
    """`--images N` runs `run_size` in this process with the bundle adjustment of the triangulation off by
    default (the module doc: the scale runs leave it out) and on with `--triangulation-ba on`."""
    seen = []

    class Stop(Exception):
        pass

    def run_size(*args, **kwargs):
        seen.append(inspect.signature(real).bind(*args, **kwargs).arguments)
        raise Stop  # nothing is run

    real = sfm_scale.run_size
    monkeypatch.setattr(sfm_scale, "run_size", run_size)
    for extra in ([], ["--triangulation-ba", "on"]):
        with pytest.raises(Stop):
            sfm_scale.main(["--images", "12", "--queries", "4", "--work", str(tmp_path), *extra])
    assert [(a["images"], a["queries"], a["triangulation_ba"]) for a in seen] == [(12, 4, False), (12, 4, True)]


def test_no_triangulation_ba_goes_with_a_reference_model(tmp_path, capsys):
    """--no-triangulation-ba is the triangulation's: without --reference-model, one line naming it and exit 2,
    before any matching."""
    require_pycolmap()
    import cv2

    from topicfm_jax.cli.main import main as cli

    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        cv2.imwrite(str(images / f"{k}.png"), np.zeros((64, 64), np.uint8))
    code = cli(["reconstruct", str(images), str(tmp_path / "out"), "--no-triangulation-ba", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--no-triangulation-ba" in err[0] and "--reference-model" in err[0]
    assert not (tmp_path / "out" / "raw_matches.h5").exists()


def test_the_report_compares_each_size_with_the_next_smaller_one_run(sfm_scale, tmp_path, capsys):
    """--report reads earlier runs' JSON files: the stage tables, and the ratios of each size to the next
    smaller size among them (here 500 and 6,697 without 2,000), with the peak memory against its targets."""
    def run(n, pairs, secs, peak):
        stages = {s: {"seconds": secs, "cpu_seconds": 2 * secs, "peak_rss_mb": peak} for s in sfm_scale.STAGE_ORDER}
        return {"images": n, "pairs": pairs, "queries": 1, "query_pairs": 50, "stages": stages,
                "peak_rss_mb": peak, "colmap_peak_rss_mb": peak, "stopped_after": "verification", "raw_matches": 1,
                "keypoints": {"merged": 1}, "verified_pairs": pairs, "registration_ok": None,
                "localization_ok": None}

    files = []
    for n, pairs, secs, peak in ((500, 6000, 10.0, 1500.0), (6697, 78000, 150.0, 2700.0)):
        files.append(tmp_path / f"{n}.json")
        files[-1].write_text(json.dumps({"results": [run(n, pairs, secs, peak)]}))
    assert sfm_scale.main(["--report", *map(str, files)]) == 0
    out = capsys.readouterr().out
    assert "6697/500: pairs x13.00; seconds x: setup (imports, matcher) 15.00," in out
    assert "6697/500: pairs x13.00; cpu seconds x:" in out
    assert "peak RSS 6697 / 500: 1.80 (target <= 2); 6697: 2.70 GB (target <= 4)" in out
    assert "| 6,697 | 78,000 | 1 (50) | 2,700 (2,700) |" in out
