"""`localize` at scale, after the network: the poses in the order of the query list, a log per query, the
queries continued one by one by a rerun, hloc's files beside the poses read as hloc's `localize_sfm`
reads them, the binary model read in parts giving the numbers pycolmap gives, and the retrieval's
descriptors and features kept for later. Raw matches are projected from the synthetic walls
(`sfm_raw_matches.py`) into the stores with the commands' settings, so no pair is matched."""

import json

import h5py
import numpy as np
import pytest
from conftest import require_pycolmap
from sfm_raw_matches import cli_settings, project, wall_points
from sfm_scene import make_scene

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.mapping.colmap import COLMAP_OFFSET, read_model, subset_model
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs

MODEL_IMAGES = 4  # views 0-3 make the model; views 6, 4, 5 are the queries, listed in that order


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    return make_scene(tmp_path_factory.mktemp("scene"), n=7)


def write_projected(scene, path, settings, pairs, sigma=0.3, per_pair=None, seed=0):
    """Raw matches of `pairs`: the wall points (the same ones for every call) both cameras see, image1's side
    jittered by `sigma` px (noise drawn from `seed`)."""
    X = wall_points(800, np.random.default_rng(0))
    rng = np.random.default_rng(seed)
    proj = {n: project(X, scene["K"], R, t, scene["hw"]) for n, (R, t) in zip(scene["names"], scene["poses"])}
    with MatchStore(path, settings) as store:
        for a, b in pairs:
            both = np.flatnonzero(proj[a][1] & proj[b][1])[:per_pair]
            k1 = proj[b][0][both] + rng.normal(0, sigma, (len(both), 2)).astype(np.float32)
            store.write(a, b, proj[a][0][both], k1, rng.uniform(0.3, 1.0, len(both)).astype(np.float32))


@pytest.fixture(scope="module")
def run(scene, tmp_path_factory):
    """A model triangulated from views 0-3 (`reconstruct --reference-model`), the queries' list and pairs,
    and their raw matches in localize's work store; query view_5 gets 3 matches in all (it must fail)."""
    tmp = tmp_path_factory.mktemp("run")
    names = scene["names"]
    model_names = names[:MODEL_IMAGES]
    ref = tmp / "ref"
    ref.mkdir()
    subset_model(read_model(scene["gt"]), set(model_names)).write_text(ref)
    out = tmp / "sfm"
    argv = ["reconstruct", str(scene["images"]), str(out), "--reference-model", str(ref), "--refine", "none",
            "--no-progress"]
    settings = cli_settings(argv)
    write_projected(scene, out / MAIN_FILE, settings, exhaustive_pairs(model_names))
    assert cli(argv) == 0
    K, (h, w) = scene["K"], scene["hw"]
    cam = f"PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + COLMAP_OFFSET} {K[1, 2] + COLMAP_OFFSET}"
    queries = [names[6], names[4], names[5]]
    (tmp / "queries.txt").write_text("".join(f"{q} {cam}\n" for q in queries))
    (tmp / "pairs.txt").write_text("".join(f"{q} {m}\n" for q in queries for m in model_names))  # hloc: query first
    work = tmp / "poses_work"
    write_projected(scene, work / MAIN_FILE, settings, [(m, q) for q in queries[:2] for m in model_names], seed=1)
    write_projected(scene, work / MAIN_FILE, settings, [(model_names[0], queries[2])], per_pair=3, seed=2)
    write_projected(scene, work / MAIN_FILE, settings, [(m, queries[2]) for m in model_names[1:]], per_pair=0)
    return {"tmp": tmp, "model": out / "model", "queries": queries, "model_names": model_names}


def localize(run, scene, capsys, *extra):
    tmp = run["tmp"]
    code = cli(["localize", str(run["model"]), str(scene["images"]), str(tmp / "queries.txt"), str(tmp / "poses.txt"),
                "--pairs", str(tmp / "pairs.txt"), "--refine", "none", "--no-progress", *extra])
    assert code == 0
    return capsys.readouterr().out


@pytest.mark.slow  # the model's fixture: a reconstruction (6-7 s on 2 cores)
def test_poses_in_list_order_a_log_per_query_and_a_rerun_continues(run, scene, capsys):
    from topicfm_jax.evaluation.multiview import localization_error
    from topicfm_jax.sfm.localization.absolute_pose import QueryResult
    from topicfm_jax.sfm.localization.query_record import QUERIES_FILE

    line = localize(run, scene, capsys)
    assert "2/3 queries localized" in line and "poses_features.h5" in line
    tmp = run["tmp"]
    lines = (tmp / "poses.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == run["queries"]  # the list's order, whatever order they ran in
    for name, ln in zip(run["queries"][:2], lines):
        k = scene["names"].index(name)
        vals = np.asarray(ln.split()[1:], np.float64)
        dpos, drot = localization_error(QueryResult(name, True, tuple(vals[:4])).rotation(), vals[4:],
                                        *scene["poses"][k])
        assert dpos < 0.05 and drot < 0.5, (name, dpos, drot)
    log = json.loads((tmp / "poses_log.json").read_text())
    by = {r["name"]: r for r in log["results"]}
    for q in run["queries"][:2]:
        r = by[q]
        assert r["success"] and r["pairs_used"] == run["model_names"] and r["num_2d3d"] >= r["num_inliers"] > 50
    bad = by[run["queries"][2]]
    assert not bad["success"] and "2D-3D" in bad["reason"] and bad["num_2d3d"] <= 3
    assert [f["name"] for f in log["failed"]] == [run["queries"][2]]
    assert log["matching"]["localization"]["done_before"] == 0
    # a rerun takes every query from the record; a query taken out of it is localized again, alone
    first = (tmp / "poses.txt").read_text()
    localize(run, scene, capsys)
    assert json.loads((tmp / "poses_log.json").read_text())["matching"]["localization"]["done_before"] == 3
    with h5py.File(tmp / "poses_work" / QUERIES_FILE, "a") as f:
        del f[run["queries"][1]]
    localize(run, scene, capsys)
    assert json.loads((tmp / "poses_log.json").read_text())["matching"]["localization"]["done_before"] == 2
    assert (tmp / "poses.txt").read_text() == first
    # other localization settings: the record starts again
    localize(run, scene, capsys, "--ransac-px", "8")
    log = json.loads((tmp / "poses_log.json").read_text())["matching"]["localization"]
    assert log["done_before"] == 0 and log["record_restarted"]


def hloc_keypoints(path, name):
    """hloc's get_keypoints: f[name]['keypoints']."""
    with h5py.File(path, "r") as f:
        return f[name]["keypoints"].__array__()


def hloc_matches(path, name0, name1):
    """hloc's get_matches: the group names_to_pair(name0, name1) (or the reversed pair's, columns swapped), its
    matches0 (-1: none) and matching_scores0 -> (index pairs [L, 2], scores [L])."""
    def pair(a, b):
        return "/".join((a.replace("/", "-"), b.replace("/", "-")))

    with h5py.File(path, "r") as f:
        rev = pair(name0, name1) not in f
        g = f[pair(name1, name0) if rev else pair(name0, name1)]
        m0, s0 = g["matches0"].__array__(), g["matching_scores0"].__array__()
    idx = np.where(m0 != -1)[0]
    m = np.stack([idx, m0[idx]], -1)
    return (np.flip(m, -1) if rev else m), s0[idx]


@pytest.mark.slow  # the model's fixture: a reconstruction (6-7 s on 2 cores)
def test_hloc_files_beside_the_poses_localize_as_hlocs_localize_sfm_reads_them(run, scene, capsys):
    """hloc's localize_sfm, step by step on these files: the query's keypoints (+0.5, COLMAP's convention) from
    features.h5, for each model image of the pairs file its matches from matches.h5, the 3D points of the model
    image's points2D they index, then COLMAP's absolute pose: the query's pose."""
    pycolmap = require_pycolmap()
    from topicfm_jax.evaluation.multiview import localization_error
    from topicfm_jax.sfm.localization.absolute_pose import QueryResult

    localize(run, scene, capsys)
    tmp = run["tmp"]
    feats, matches, pairs = tmp / "poses_features.h5", tmp / "poses_matches.h5", tmp / "poses_pairs.txt"
    model = pycolmap.Reconstruction(run["model"])
    by_name = {im.name: im for im in model.images.values()}
    for im in by_name.values():  # the model's keypoints: its points2D, our convention
        xy = np.array([p.xy for p in im.points2D], np.float32) - np.float32(COLMAP_OFFSET)
        np.testing.assert_allclose(hloc_keypoints(feats, im.name), xy, atol=1e-4)
    retrieval = {}
    for ln in pairs.read_text().splitlines():
        q, db = ln.split()
        retrieval.setdefault(q, []).append(db)
    # every pair that has matches (the failing query's pairs without any are left out: hloc would not find them)
    assert sorted(retrieval) == sorted(run["queries"]) and retrieval[run["queries"][2]] == run["model_names"][:1]
    assert all(retrieval[q] == run["model_names"] for q in run["queries"][:2])
    K, (h, w) = scene["K"], scene["hw"]
    camera = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                             params=[K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET])
    for q in run["queries"][:2]:
        kpq = hloc_keypoints(feats, q).astype(np.float64) + 0.5
        p2d, p3d = [], []
        for db in retrieval[q]:
            image = by_name[db]
            ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D])
            m, s = hloc_matches(matches, q, db)
            assert len(m) and np.all(s > 0)
            m = m[ids[m[:, 1]] != -1]
            p2d.append(kpq[m[:, 0]])
            p3d.append(np.array([model.points3D[int(i)].xyz for i in ids[m[:, 1]]]))
        ret = pycolmap.estimate_and_refine_absolute_pose(np.concatenate(p2d), np.concatenate(p3d), camera)
        T = ret["cam_from_world"]
        x, y, z, w_ = np.asarray(T.rotation.quat)
        k = scene["names"].index(q)
        dpos, drot = localization_error(QueryResult(q, True, (w_, x, y, z)).rotation(), np.asarray(T.translation),
                                        *scene["poses"][k])
        assert dpos < 0.05 and drot < 0.5, (q, dpos, drot)
    m, _ = hloc_matches(matches, run["model_names"][0], run["queries"][0])  # the reversed lookup too
    assert len(m) and m[:, 1].max() < len(hloc_keypoints(feats, run["queries"][0]))


@pytest.mark.slow  # the model's fixture: a reconstruction (6-7 s on 2 cores)
def test_the_binary_model_read_in_parts_gives_pycolmaps_numbers(run):
    pycolmap = require_pycolmap()
    from topicfm_jax.sfm.io.model_files import BinaryModel
    from topicfm_jax.sfm.localization.absolute_pose import ModelIndex

    rec = pycolmap.Reconstruction(run["model"])
    a, b = ModelIndex(rec), ModelIndex(BinaryModel(run["model"]))
    assert a.registered == b.registered == sorted(run["model_names"]) and a.num_points3D == b.num_points3D > 100
    for name in a.registered:
        xa, pa, _ = a.image(name)
        xb, pb, _ = b.image(name)
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(pa, pb)
        ids = pa[pa >= 0]
        np.testing.assert_array_equal(a.xyz(ids), b.xyz(ids))


def test_retrieval_keeps_its_descriptors_and_features(tmp_path):
    """top_k_pairs extracts each image once: a rerun with the same work folder reads the descriptors instead,
    and the features go into the cache the matching then reads."""
    import types

    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.sfm.localization.queries import Query
    from topicfm_jax.sfm.localization.retrieval import top_k_pairs
    from topicfm_jax.sfm.matching.pair_matching import FeatureCache

    class Feats:
        def __init__(self, k):
            rng = np.random.default_rng(k)
            self.feat_c = rng.normal(size=(1, 12, 4)).astype(np.float32)
            self.mask = np.ones(12, bool)
            self.nbytes = self.feat_c.nbytes

    class Matcher:
        calls = []
        variables = {"params": {"loftr_coarse": {"seed_tokens": np.eye(3, 4, dtype=np.float32)}}}
        cfg = types.SimpleNamespace(generation="aaai23", resize=ResizeConfig())

        def extract(self, image, name):
            self.calls.append(name)
            return Feats(int(name[1]))

    class Image:
        def __init__(self, k):
            self.name, self.image_id, self.has_pose = f"m{k}.png", k, True

    class Model:  # what top_k_pairs reads of a model: registered images, 3D points' tracks
        images = {k: Image(k) for k in range(1, 4)}
        points3D = {}

    import cv2

    for n in ("m1.png", "m2.png", "m3.png", "q7.png"):
        cv2.imwrite(str(tmp_path / n), np.zeros((16, 16), np.uint8))
    queries = [Query("q7.png", "PINHOLE", 16, 16, (10.0, 10.0, 8.0, 8.0))]
    m, cache = Matcher(), FeatureCache(1 << 20)
    first = top_k_pairs(m, tmp_path, queries, Model(), 2, progress=False, work_dir=tmp_path / "w", cache=cache)
    assert sorted(m.calls) == ["m1.png", "m2.png", "m3.png", "q7.png"] and len(first) == 2
    assert all(n in cache for n in m.calls)
    m.calls.clear()
    again = top_k_pairs(m, tmp_path, queries, Model(), 2, progress=False, work_dir=tmp_path / "w")
    assert m.calls == [] and again == first
