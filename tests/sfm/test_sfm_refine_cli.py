"""`reconstruct --refine` / `localize --refine` on the synthetic walls, after the network: raw matches projected
from the scene (`sfm_raw_matches.py`, jittered on image1's side as a detector-free matcher refines it) are put
in OUT/raw_matches.h5 with the settings the command uses, so that `reconstruct` goes straight to the keypoints."""

import json

import h5py
import numpy as np
import pytest
from conftest import require_pycolmap
from sfm_raw_matches import cli_settings, write_scene_matches
from sfm_scene import make_scene, reconstruct_argv

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.keypoints.merge import scene_keypoints
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs
from topicfm_jax.sfm.pipeline import load_raw


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    return make_scene(tmp_path_factory.mktemp("scene"), n=4)


def jittered_matches(scene, out, args, sigma=0.7, seed=0):
    """Projected matches with image1's keypoints jittered by `sigma` px -> the raw matches written."""
    write_scene_matches(scene, out, cli_settings(args))
    rng = np.random.default_rng(seed)
    pairs = exhaustive_pairs(scene["names"])
    with MatchStore(out / MAIN_FILE, {}) as store:
        raw = load_raw(store, pairs)
        for (a, b), (k0, k1, s) in raw.items():
            store.write(a, b, k0, k1 + rng.normal(0, sigma, k1.shape).astype(np.float32), s)
        return load_raw(store, pairs)


def read_features(path):
    with h5py.File(path) as f:
        return {n: f[n]["keypoints"][()] for n in f}


def read_matches(path):
    out = {}
    with h5py.File(path) as f:
        def visit(name, g):
            if isinstance(g, h5py.Group) and "matches0" in g:
                out[name] = g["matches0"][()]
        f.visititems(visit)
    return out


@pytest.mark.slow  # ~20 s: four reconstructions
def test_refine_none_writes_the_merge_unchanged_ka_moves_keypoints_and_rba_only_the_model(scene, tmp_path, capsys):
    none, ka, kaba, rba = tmp_path / "none", tmp_path / "ka", tmp_path / "kaba", tmp_path / "rba"
    raw = jittered_matches(scene, none, reconstruct_argv(scene, none, "--refine", "none"))
    for out in (ka, kaba, rba):
        jittered_matches(scene, out, reconstruct_argv(scene, out))
    assert cli(reconstruct_argv(scene, none, "--refine", "none")) == 0
    assert cli(reconstruct_argv(scene, ka, "--refine", "ka")) == 0
    assert cli(reconstruct_argv(scene, kaba, "--refine", "ka+ba")) == 0
    assert cli(reconstruct_argv(scene, rba)) == 0  # the default: rba
    capsys.readouterr()
    # none: features.h5 holds exactly the keypoint merge of the raw matches, matches.h5 its index matches
    from topicfm_jax.sfm.io.hloc_files import names_to_pair

    sk = scene_keypoints(raw, 1.0)
    feats = read_features(none / "features.h5")
    assert set(feats) == set(sk.keypoints)
    for n, k in sk.keypoints.items():
        np.testing.assert_array_equal(feats[n], k)
    matches = read_matches(none / "matches.h5")
    for (a, b), m in sk.matches.items():
        m0 = matches[names_to_pair(a, b)]
        assert (m0 >= 0).sum() == len(m)
        np.testing.assert_array_equal(m0[m[:, 0]], m[:, 1])
    s_none = json.loads((none / "summary.json").read_text())
    assert s_none["refinement"] == {"mode": "none"} and s_none["seconds"]["refinement"] == 0.0
    # ka: the same keypoint sets, some moved (within the bound), and the refinement reported
    s_ka = json.loads((ka / "summary.json").read_text())
    r = s_ka["refinement"]
    assert r["mode"] == "ka" and r["features"] == "fine" and r["tracks"] > 100 and r["maps_made"] == 4
    assert 0 < r["median_move_px"] <= r["p95_move_px"] <= r["max_move_px"] <= 4.0 + 1e-3
    assert s_ka["seconds"]["refinement"] > 0 and s_ka["options"]["refine"]["mode"] == "ka"
    moved = read_features(ka / "features.h5")
    assert {n: len(k) for n, k in moved.items()} == {n: len(k) for n, k in feats.items()}
    assert any(np.abs(moved[n] - feats[n]).max() > 0.05 for n in feats)
    assert s_ka["registered"] == 4 and s_ka["mean_reprojection_error"] < s_none["mean_reprojection_error"]
    # ka+ba: the model step reported, and the model's keypoints are those of features.h5 (+0.5)
    s_kaba = json.loads((kaba / "summary.json").read_text())
    m = s_kaba["refinement"]["model"]
    assert s_kaba["refinement"]["mode"] == "ka+ba" and m["tracks"] > 100 and m["bundle_adjustment_s"] > 0
    assert s_kaba["seconds"]["refinement"] > s_kaba["refinement"]["seconds"]
    import pycolmap

    model = pycolmap.Reconstruction(kaba / "model")
    final = read_features(kaba / "features.h5")
    for im in model.images.values():
        np.testing.assert_allclose(np.array([p.xy for p in im.points2D]), final[im.name] + 0.5, atol=1e-4)
    assert s_kaba["registered"] == 4 and s_kaba["mean_reprojection_error"] <= s_ka["mean_reprojection_error"] + 0.02
    # rba (the default): the model bundle-adjusted robustly, no keypoint moved, every observation kept
    s_rba = json.loads((rba / "summary.json").read_text())
    b = s_rba["refinement"]["model"]["bundle"]
    assert s_rba["options"]["refine"]["mode"] == "rba" and b["final_cost"] < b["initial_cost"]
    assert "maps_made" not in s_rba["refinement"]  # no dense map
    for n, k in read_features(rba / "features.h5").items():
        np.testing.assert_array_equal(k, feats[n])  # the merge as it is, as with none
    assert s_rba["registered"] == 4 and s_rba["mean_reprojection_error"] <= s_none["mean_reprojection_error"] + 0.02


@pytest.mark.parametrize("extra, flag", [(["--refine", "sometimes"], "--refine"),
                                         (["--refine-bound", "0"], "--refine-bound"),
                                         (["--refine-bound", "-2"], "--refine-bound"),
                                         (["--refine-max-sigma", "0"], "--refine-max-sigma"),
                                         (["--refine-uncertain", "maybe"], "--refine-uncertain"),
                                         (["--refine-features", "sift"], "--refine-features")])
def test_bad_refine_flags_get_one_line_naming_the_flag(scene, tmp_path, capsys, extra, flag):
    code = cli(reconstruct_argv(scene, tmp_path / "o", *extra))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and flag in err[0], err
    assert not (tmp_path / "o" / MAIN_FILE).exists()  # refused before any matching


def test_localize_refuses_ka_ba(scene, tmp_path, capsys):
    (tmp_path / "q.txt").write_text("view_0.png PINHOLE 320 240 300 300 160 120\n")
    code = cli(["localize", str(scene["gt"]), str(scene["images"]), str(tmp_path / "q.txt"), str(tmp_path / "p.txt"),
                "--refine", "ka+ba"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--refine" in err[0]


def test_settings_of_the_store_do_not_include_the_refinement(scene):
    """A refinement reuses the raw matches of another (they are made before it): the store's settings are the
    matcher's only."""
    from topicfm_jax.cli.main import build_parser
    from topicfm_jax.cli.sfm import build_sfm_matcher

    a = build_sfm_matcher(build_parser().parse_args(reconstruct_argv(scene, "o", "--refine", "none")))
    b = build_sfm_matcher(build_parser().parse_args(reconstruct_argv(scene, "o", "--refine", "ka+ba")))
    assert matcher_settings(a[0], a[1]) == matcher_settings(b[0], b[1])
