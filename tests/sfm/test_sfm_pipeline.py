"""The SfM pipeline with the network: features once per image, matching many pairs, `reconstruct`, `localize`,
`match-pairs` shards in two processes, and eval.py's multiview kind, on a small synthetic scene
(`sfm_scene.py`) with the shipped weights."""

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import pycolmap
except ImportError:
    if os.environ.get("CI", "").lower() == "true":
        raise ImportError("pycolmap is not installed; CI installs it with .[dev] (the .[sfm] extra)") from None
    pytest.skip("pycolmap is not installed (pip install -e '.[sfm]')", allow_module_level=True)

from sfm_scene import make_scene  # noqa: E402

from topicfm_jax import Matcher  # noqa: E402
from topicfm_jax.cli.main import main as cli  # noqa: E402
from topicfm_jax.evaluation.multiview import localization_error  # noqa: E402
from topicfm_jax.sfm.localization.absolute_pose import QueryResult  # noqa: E402
from topicfm_jax.sfm.localization.queries import read_poses
from topicfm_jax.sfm.matching.pair_matching import match_pairs  # noqa: E402
from topicfm_jax.sfm.matching.store import MatchStore  # noqa: E402
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs  # noqa: E402
from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene"), n=5)


@pytest.fixture(scope="module")
def matcher():
    return apply_protocol(Matcher.default(), PROTOCOLS["sfm"])


@pytest.fixture(scope="module")
def from_scratch(scene, tmp_path_factory):
    """`reconstruct` of the scene from scratch (the network's matching of its 10 pairs, mapping) -> (OUT, exit
    status, stdout). Its OUT/raw_matches.h5 (matcher settings only: the camera mode and a reference model are not
    in them) is copied into the runs after it that need the same pairs, which then find them done."""
    out = tmp_path_factory.mktemp("from_scratch") / "sfm"
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        code = cli(["reconstruct", str(scene["images"]), str(out), "--no-progress", "--camera-mode", "single"])
    return out, code, stdout.getvalue()


def copy_raw_matches(run, out):
    out.mkdir(parents=True)
    shutil.copyfile(run / "raw_matches.h5", out / "raw_matches.h5")


def gray(scene, k):
    import cv2

    return cv2.imread(str(scene["images"] / scene["names"][k]), cv2.IMREAD_GRAYSCALE)


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_features_once_per_image_equal_the_pair_route(scene, matcher):
    a, b = gray(scene, 0), gray(scene, 2)
    small = a[:160, :224]  # another size, another bucket
    direct = [matcher(a, b), matcher(small, b)]
    fa, fb, fs = matcher.extract(a), matcher.extract(b), matcher.extract(small)
    assert fa.bucket != fs.bucket and fa.nbytes > 0
    staged = [matcher.match_features(fa, fb), matcher.match_features(fs, fb)]
    for d, s in zip(direct, staged):
        assert len(d) > 50 and len(d) == len(s)
        np.testing.assert_array_equal(d.keypoints0, s.keypoints0)
        np.testing.assert_allclose(d.keypoints1, s.keypoints1, atol=1e-3)
        np.testing.assert_allclose(d.confidence, s.confidence, atol=1e-5)
    batch = matcher.match_features_batch([(fa, fb), (fb, fa)])
    np.testing.assert_allclose(batch[0].keypoints1, staged[0].keypoints1, atol=1e-3)
    assert len(batch[1]) > 50


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_matching_many_pairs_runs_the_backbone_once_per_image_and_resumes(scene, matcher, tmp_path):
    names = scene["names"]
    calls = []
    real = matcher.extract

    def counting(image, name="image"):
        calls.append(name)
        return real(image, name)

    matcher.extract = counting
    try:
        pairs = exhaustive_pairs(names)
        with MatchStore(tmp_path / "raw.h5", {"w": 1}) as store:
            stats = match_pairs(matcher, scene["images"], pairs, store, progress=False)
            assert sorted(calls) == sorted(names) and stats.extracted == len(names)  # N passes, not N (N - 1)
            assert stats.pairs_matched == len(pairs) == 10 and stats.matches > 10 * 50
            k0, k1, s = store.read(*pairs[3])
            assert len(k0) == len(k1) == len(s) > 50 and np.all(s > 0)
            direct = real.__self__(*(gray(scene, names.index(n)) for n in pairs[3]))
            np.testing.assert_allclose(k1, direct.keypoints1, atol=1e-3)
        calls.clear()
        with MatchStore(tmp_path / "raw.h5", {"w": 1}) as store:  # a rerun: nothing to do
            again = match_pairs(matcher, scene["images"], pairs, store, progress=False)
        assert calls == [] and again.pairs_done_before == len(pairs) and again.pairs_matched == 0
        # a small cache still extracts few images (the cache-friendly order)
        calls.clear()
        with MatchStore(tmp_path / "raw_small.h5", {"w": 1}) as store:
            small = match_pairs(matcher, scene["images"], pairs, store, cache_mb=3 * real(gray(scene, 0)).nbytes
                                / 2**20, progress=False)
        assert small.pairs_matched == 10 and len(names) <= small.extracted <= 8
    finally:
        del matcher.extract


def test_an_unreadable_image_is_skipped_with_its_reason(scene, matcher, tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    for n in scene["names"][:3]:
        (folder / n).write_bytes((scene["images"] / n).read_bytes())
    (folder / "broken.png").write_bytes(b"not a png")
    names = scene["names"][:3] + ["broken.png"]
    with MatchStore(tmp_path / "raw.h5", {"w": 1}) as store:
        stats = match_pairs(matcher, folder, exhaustive_pairs(names), store, progress=False)
    assert stats.pairs_matched == 3 and stats.pairs_skipped == 3
    assert list(stats.skipped_images) == ["broken.png"] and "broken.png" in stats.skipped_images["broken.png"]


def relative_rotation_errors(model, scene):
    from topicfm_jax.sfm.mapping.colmap import world_to_camera

    est = world_to_camera(model)
    gt = dict(zip(scene["names"], scene["poses"]))
    errs = []
    for i, a in enumerate(scene["names"]):
        for b in scene["names"][i + 1:]:
            Re = est[b][0] @ est[a][0].T
            Rg = gt[b][0] @ gt[a][0].T
            errs.append(np.rad2deg(np.arccos(np.clip((np.trace(Re.T @ Rg) - 1) / 2, -1, 1))))
    return np.array(errs)


@pytest.mark.slow
def test_reconstruct_from_scratch_and_from_a_reference_model(scene, from_scratch, tmp_path):
    out, code, line = from_scratch
    assert code == 0
    assert "5/5 images registered" in line
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == summary["images"] == 5 and summary["points3D"] > 500
    assert summary["mean_reprojection_error"] < 1.0 and summary["mean_track_length"] > 2.5
    assert set(summary["seconds"]) >= {"matching", "keypoints", "database_s", "verification_s", "mapping_s", "total"}
    assert summary["matching"]["extracted"] == 5 and (out / "model.png").stat().st_size > 10_000
    model = pycolmap.Reconstruction(out / "model")
    assert relative_rotation_errors(model, scene).max() < 5.0
    # the model's keypoints are those of features.h5 (+0.5, COLMAP's origin) and its 3D points use them
    import h5py

    im = next(iter(model.images.values()))
    with h5py.File(out / "features.h5") as f:
        kp = f[im.name]["keypoints"][()]
    xy = np.array([p.xy for p in im.points2D])
    np.testing.assert_allclose(xy, kp + 0.5, atol=1e-4)
    # with the ground-truth model: triangulation only, poses and intrinsics kept (on the same raw matches)
    tri = tmp_path / "tri"
    copy_raw_matches(out, tri)
    assert cli(["reconstruct", str(scene["images"]), str(tri), "--reference-model", str(scene["gt"]),
                "--no-progress"]) == 0
    t = pycolmap.Reconstruction(tri / "model")
    assert t.num_reg_images() == 5 and t.num_points3D() > 500 and t.compute_mean_reprojection_error() < 1.0
    assert relative_rotation_errors(t, scene).max() < 1e-6
    assert json.loads((tri / "summary.json").read_text())["reference_model"] is True


def write_subset_model(scene, keep, folder):
    """A COLMAP text model of the GT cameras of the images in `keep`."""
    from topicfm_jax.sfm.mapping.colmap import read_model, subset_model

    folder.mkdir(parents=True)
    subset_model(read_model(scene["gt"]), set(keep)).write_text(folder)
    return folder


@pytest.mark.slow
def test_localize_queries_against_a_model(scene, from_scratch, tmp_path, capsys):
    import cv2

    names = scene["names"]
    ref = write_subset_model(scene, names[:2] + names[3:], tmp_path / "ref")
    out = tmp_path / "sfm"
    copy_raw_matches(from_scratch[0], out)  # the model's pairs are among them: no matching before the mapping
    assert cli(["reconstruct", str(scene["images"]), str(out), "--reference-model", str(ref), "--no-progress"]) == 0
    images = tmp_path / "images"
    images.mkdir()
    for n in names:
        (images / n).write_bytes((scene["images"] / n).read_bytes())
    cv2.imwrite(str(images / "blank.png"), np.full(scene["hw"], 127, np.uint8))
    K = scene["K"]
    cam = f"PINHOLE {scene['hw'][1]} {scene['hw'][0]} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}"
    queries = tmp_path / "queries.txt"
    queries.write_text(f"{names[2]} {cam}\nblank.png {cam}\n")
    poses = tmp_path / "poses.txt"
    for extra in ([], ["--top-k", "2", "--refine", "ka"]):  # the default (no query refinement), then ka
        assert cli(["localize", str(out / "model"), str(images), str(queries), str(poses), "--no-progress",
                    "--work", str(tmp_path / f"work{len(extra)}"), *extra]) == 0
        assert "1/2 queries localized" in capsys.readouterr().out
        got = read_poses(poses)
        assert set(got) == {names[2], "blank.png"}
        R, t = scene["poses"][2]
        q, tv = got[names[2]]
        dpos, drot = localization_error(QueryResult(names[2], True, tuple(q)).rotation(), tv, R, t)
        assert dpos < 0.05 and drot < 0.5  # scene units (5 to the walls), degrees
        log = json.loads((tmp_path / "poses_log.json").read_text())
        assert log["localized"] == 1 and [f["name"] for f in log["failed"]] == ["blank.png"]
        assert log["failed"][0]["reason"]
        assert log["pairs"] == (8 if not extra else 4) and log["refine"] == ("ka" if extra else "none")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[2]} {names[1]}\n{names[3]} {names[2]}\n")
    queries.write_text(f"{names[2]} {cam}\n")
    assert cli(["localize", str(out / "model"), str(images), str(queries), str(poses), "--no-progress",
                "--pairs", str(pairs)]) == 0
    assert json.loads((tmp_path / "poses_log.json").read_text())["pairs"] == 2


def test_sfm_commands_refuse_bad_input_with_one_line(scene, tmp_path, capsys, monkeypatch):
    def run(*argv):
        code = cli(list(argv))
        err = capsys.readouterr().err.strip().splitlines()
        return code, err

    code, err = run("reconstruct", str(tmp_path / "nowhere"), str(tmp_path / "o"), "--no-progress")
    assert code == 2 and len(err) == 1 and "image folder" in err[0] and "not found" in err[0]
    (tmp_path / "empty_pairs.txt").write_text("\n")
    code, err = run("reconstruct", str(scene["images"]), str(tmp_path / "o"), "--pairs",
                    str(tmp_path / "empty_pairs.txt"))
    assert code == 2 and len(err) == 1 and "holds no pairs" in err[0]
    other = tmp_path / "other"
    other.mkdir()
    (other / scene["names"][0]).write_bytes((scene["images"] / scene["names"][0]).read_bytes())
    code, err = run("reconstruct", str(other), str(tmp_path / "o"), "--reference-model", str(scene["gt"]))
    assert code == 2 and len(err) == 1 and "4 image(s) of the reference model" in err[0]
    code, err = run("localize", str(scene["gt"]), str(other), str(tmp_path / "q.txt"), str(tmp_path / "p.txt"))
    assert code == 2 and len(err) == 1 and f"are not in {other}" in err[0]
    (tmp_path / "q.txt").write_text("view_0.png PINHOLE 320 240 300\n")
    code, err = run("localize", str(scene["gt"]), str(scene["images"]), str(tmp_path / "q.txt"),
                    str(tmp_path / "p.txt"))
    assert code == 2 and len(err) == 1 and "q.txt:1: PINHOLE takes 4 parameters" in err[0]
    assert not (tmp_path / "p.txt").exists()
    # without pycolmap: one line naming the extra
    import topicfm_jax.sfm.errors as errors

    monkeypatch.setitem(sys.modules, "pycolmap", None)
    code, err = run("reconstruct", str(scene["images"]), str(tmp_path / "o"))
    assert code == 2 and len(err) == 1 and errors.SFM_EXTRA in err[0]
    code, err = run("localize", str(scene["gt"]), str(scene["images"]), str(tmp_path / "q.txt"),
                    str(tmp_path / "p.txt"))
    assert code == 2 and len(err) == 1 and errors.SFM_EXTRA in err[0]


@pytest.mark.slow
def test_match_pairs_in_two_processes_then_merge(scene, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "topicfm_jax.cli", "match-pairs", str(scene["images"]), str(out), "--no-progress",
           "--resize", "256"]
    procs = [subprocess.Popen(cmd + ["--shard", f"{i}/2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    counts = [int(o.split(": ")[1].split(" pairs matched")[0]) for o, _ in outs]
    assert sum(counts) == 10 and min(counts) > 0
    merged = subprocess.run([sys.executable, "-m", "topicfm_jax.cli", "merge-shards", str(out)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert merged.returncode == 0 and "10 pairs merged" in merged.stdout, merged.stderr
    with MatchStore(out / "raw_matches.h5", {}, mode="r") as st:
        assert set(map(frozenset, st.pairs())) == set(map(frozenset, exhaustive_pairs(scene["names"])))
        assert len(st.pairs()) == 10
        k0, k1, s = st.read(scene["names"][0], scene["names"][1])
    m = apply_protocol(Matcher.default(), PROTOCOLS["sfm"], resize=256)
    direct = m(gray(scene, 0), gray(scene, 1))

    def rows(a, b):  # the matches as a set (confidence ties may be ordered either way)
        x = np.round(np.concatenate([a, b], 1), 2)
        return x[np.lexsort(x.T[::-1])]

    np.testing.assert_allclose(rows(k0, k1), rows(direct.keypoints0, direct.keypoints1), atol=0.011)


@pytest.mark.slow
def test_eval_multiview_kind(scene, tmp_path):
    from topicfm_jax.evaluation.runner import main as eval_main

    root = tmp_path / "data"
    root.mkdir()
    rel = os.path.relpath(scene["images"], root)
    manifest = {"conventions": {k: "x" for k in ("size", "pixel_coords", "homography", "pose", "correspondences")},
                "pairs": [], "scenes": [{"id": "synthetic/book", "dataset": "synthetic", "kind": "multiview",
                                         "images": rel, "gt_model": os.path.relpath(scene["gt"], root),
                                         "num_images": 5, "size": [320, 240], "units": "metres"}]}
    manifest["conventions"]["paths"] = "relative to the folder holding this manifest"
    (root / "manifest.json").write_text(json.dumps(manifest))
    doc = eval_main(["--weights", str(ROOT / "topicfm_jax/weights/lite"), "--manifest", str(root / "manifest.json"),
                     "--kinds", "multiview", "--methods", "topicfm,sift,orb", "--out", str(tmp_path / "ev"),
                     "--refine", "none,ka+ba", "--no-progress"])
    recs = {(r["method"], r["refine"]): r for r in doc["multiview"]}
    assert set(recs) == {("topicfm", "none"), ("topicfm", "ka+ba"), ("sift", "none")}  # SIFT: no refinement
    for mode in ("none", "ka+ba"):
        t = recs[("topicfm", mode)]
        assert t["extracted"] == 5 and t["sfm"]["registered"] == 5
        assert 0 <= t["sfm"]["pose_auc@1"] <= t["sfm"]["pose_auc@2"] <= t["sfm"]["pose_auc@5"] <= 1
        assert t["sfm"]["pose_auc@20"] > 0.3
        lo = t["localization"]
        assert len(lo["queries"]) == 5 and lo["recall_5m_10deg"] >= 0.8 and lo["median_error_deg"] < 1.0
    assert "refinement_s" not in recs[("topicfm", "none")]["sfm"]
    refined = recs[("topicfm", "ka+ba")]["sfm"]
    assert refined["refinement_s"] > 0 and refined["refinement"]["mode"] == "ka+ba" and "model" in refined["refinement"]
    assert recs[("sift", "none")]["sfm"]["registered"] >= 2
    table = (tmp_path / "ev" / "multiview.md").read_text()
    assert "synthetic/book | topicfm | none | 5/5" in table and "synthetic/book | topicfm | ka+ba | 5/5" in table
    assert "| AUC@1 | AUC@2 | AUC@5 |" in table
    saved = json.loads((tmp_path / "ev" / "multiview.json").read_text())
    assert [(r["method"], r["refine"]) for r in saved["scenes"]] == [("topicfm", "none"), ("topicfm", "ka+ba"),
                                                                     ("sift", "none")]
    assert saved["meta"]["refine"] == ["none", "ka+ba"]
