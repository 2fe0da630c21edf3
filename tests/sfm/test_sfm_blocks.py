"""Triangulation in blocks of images (`sfm.mapping.blocks`): the streamed COLMAP model writer read back
by pycolmap, and `reconstruct` with a reference model of more images than a block against COLMAP's
triangulation of the whole model from the same database."""

import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import require_pycolmap

from topicfm_jax.sfm.io.model_files import TRACK_ELEMENT
from topicfm_jax.sfm.mapping.blocks import ModelWriter, blocks

ROOT = Path(__file__).resolve().parents[2]


def test_blocks_cut_the_order_and_refuse_an_empty_block():
    assert blocks(list("abcdefg"), 3) == [list("abc"), list("def"), ["g"]]
    assert blocks(list("ab"), 5) == [["a", "b"]] and blocks([], 4) == []
    with pytest.raises(ValueError, match="block_images must be >= 1"):
        blocks(list("ab"), 0)


def two_view_model():
    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 510.0, 320.0, 240.0], camera_id=3)
    rec.add_camera_with_trivial_rig(cam)
    for iid, x in ((5, 0.0), (9, 1.0)):
        rot = pycolmap.Rotation3d(np.array([0.0, 0.1 * iid, 0.0]))  # angle-axis
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"v{iid}.png", camera_id=3, image_id=iid),
                                         pycolmap.Rigid3d(rot, np.array([-x, 0.0, 0.0])))
    return rec


def test_the_model_writer_writes_what_pycolmap_reads(tmp_path):
    """Two images and three 3D points written as they come (one point seen by one image only is still a
    point: the writer writes what it is given); pycolmap reads the same poses, keypoints, tracks and errors."""
    pycolmap = require_pycolmap()
    ref = two_view_model()
    w = ModelWriter(tmp_path / "m", ref)
    poses = {}
    for iid in (5, 9):
        T = ref.images[iid].cam_from_world()
        x, y, z, qw = T.rotation.quat
        poses[iid] = ((qw, x, y, z), T.translation)
    w.image(5, *poses[5], 3, "v5.png", np.array([[10.5, 20.5], [30.0, 40.0], [50.0, 60.0]]), np.array([7, -1, 8]))
    w.image(9, *poses[9], 3, "v9.png", np.array([[11.0, 21.0], [31.0, 41.0]]), np.array([8, 7]))
    track = np.zeros(5, TRACK_ELEMENT)
    track["image_id"] = [5, 9, 5, 9, 9]
    track["point2D_idx"] = [0, 1, 2, 0, 1]
    # point 7: (5, 0), (9, 1); point 8: (5, 2), (9, 0); before them a block that kept no point
    w.points(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), track[:0], np.zeros(0, np.int64))  # a block
    w.points(np.array([7, 8]), np.array([[0.0, 1.0, 5.0], [1.0, -1.0, 6.0]]), np.array([0.25, 0.5]), track[:4],
             np.array([2, 2]))
    w.close()
    got = pycolmap.Reconstruction(tmp_path / "m")
    assert got.num_reg_images() == 2 and got.num_points3D() == 2 and got.compute_num_observations() == 4
    for iid in (5, 9):
        a, b = got.images[iid], ref.images[iid]
        assert a.name == b.name and a.camera_id == 3
        np.testing.assert_allclose(a.cam_from_world().matrix(), b.cam_from_world().matrix(), atol=1e-12)
    np.testing.assert_array_equal([p.xy for p in got.images[5].points2D], [[10.5, 20.5], [30.0, 40.0], [50.0, 60.0]])
    assert [p.point3D_id if p.has_point3D() else -1 for p in got.images[5].points2D] == [7, -1, 8]
    assert [p.point3D_id for p in got.images[9].points2D] == [8, 7]
    p7, p8 = got.points3D[7], got.points3D[8]
    np.testing.assert_array_equal(p7.xyz, [0.0, 1.0, 5.0])
    assert p7.error == 0.25 and p8.error == 0.5
    assert sorted((e.image_id, e.point2D_idx) for e in p7.track.elements) == [(5, 0), (9, 1)]
    assert sorted((e.image_id, e.point2D_idx) for e in p8.track.elements) == [(5, 2), (9, 0)]
    assert got.cameras[3].params.tolist() == [500.0, 510.0, 320.0, 240.0]
    with open(tmp_path / "m" / "points3D.bin", "rb") as f:
        assert struct.unpack("<Q", f.read(8))[0] == 2



def test_the_model_read_in_parts_reads_what_was_written_across_chunk_borders(tmp_path, monkeypatch):
    """`model_files.BinaryModel` reads images.bin image by image and points3D.bin in chunks: with chunks of
    97 bytes every record is cut somewhere, and the ids, positions and keypoints are still pycolmap's; a
    points3D.bin cut short is refused with its name."""
    pycolmap = require_pycolmap()
    from topicfm_jax.sfm.errors import SfmInputError
    from topicfm_jax.sfm.io import model_files

    ref = two_view_model()
    rng = np.random.default_rng(0)
    n = 300
    lengths = rng.integers(1, 3, n)  # tracks of 1 or 2 views
    ids = rng.permutation(np.arange(10, 10 + 3 * n, 3))
    xyz = rng.normal(size=(n, 3))
    track = np.zeros(int(lengths.sum()), TRACK_ELEMENT)
    track["image_id"] = [iid for ln in lengths for iid in (5, 9)[:ln]]
    track["point2D_idx"] = np.repeat(np.arange(n), lengths)[:len(track)]
    w = ModelWriter(tmp_path / "m", ref)
    for iid in (5, 9):
        T = ref.images[iid].cam_from_world()
        x, y, z, qw = T.rotation.quat
        pid = np.where(lengths >= (1 if iid == 5 else 2), ids, -1)
        w.image(iid, (qw, x, y, z), T.translation, 3, f"v{iid}.png", rng.uniform(0, 400, (n, 2)), pid)
    w.points(ids, xyz, rng.uniform(0, 1, n), track, lengths)
    w.close()
    monkeypatch.setattr(model_files, "READ_CHUNK", 97)
    got, rec = model_files.BinaryModel(tmp_path / "m"), pycolmap.Reconstruction(tmp_path / "m")
    assert got.names() == ["v5.png", "v9.png"] and got.num_points3D == rec.num_points3D() == n
    np.testing.assert_array_equal(got.xyz(ids[::-1]), np.array([rec.points3D[int(i)].xyz for i in ids[::-1]]))
    for iid in (5, 9):
        xy, p3d = got.points2D(f"v{iid}.png")
        pts = rec.images[iid].points2D
        np.testing.assert_array_equal(xy, [p.xy for p in pts])
        np.testing.assert_array_equal(p3d, [p.point3D_id if p.has_point3D() else -1 for p in pts])
    data = (tmp_path / "m" / "points3D.bin").read_bytes()
    (tmp_path / "m" / "points3D.bin").write_bytes(data[:len(data) // 2])
    with pytest.raises(SfmInputError, match="points3D.bin is cut short"):
        _ = model_files.BinaryModel(tmp_path / "m").num_points3D

@pytest.fixture(scope="module")
def street(tmp_path_factory):
    require_pycolmap()
    from benchmarks import sfm_scale

    return sfm_scale


@pytest.mark.slow  # ~40 s on 2 cores: the merge, COLMAP's verification and two triangulations of 36 images
def test_reconstruct_in_blocks_against_the_whole_triangulation(street, tmp_path):
    """36 images along the synthetic street in blocks of 10 (4 blocks): every image in the model, its keypoints
    those of the database, each keypoint on at most one point and every track consistent with the images;
    about as many points and observations as COLMAP's triangulation of the whole model from the same
    database, as precise; the summary's numbers are the written model's."""
    import pycolmap

    from topicfm_jax import Matcher
    from topicfm_jax.sfm.mapping import colmap
    from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
    from topicfm_jax.sfm.pipeline import SfmOptions, reconstruct
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol
    from topicfm_jax.sfm.refinement.options import RefineOptions

    scene = street.Street(36, 0, seed=4)
    proto = PROTOCOLS["aachen"]
    matcher = apply_protocol(Matcher.default(), proto)
    out = tmp_path / "sfm"
    with MatchStore(out / MAIN_FILE, matcher_settings(matcher, "shipped")) as store:
        scene.write_matches(store, scene.pairs, 5)
    (tmp_path / "images").mkdir()
    ref = scene.reference_model()
    opts = SfmOptions(merge_radius=proto.merge_radius, refine=RefineOptions(mode="none"), triangulation_ba=False,
                      triangulation_block=10)
    summary = reconstruct(matcher, tmp_path / "images", out, scene.pairs, scene.names, weights="shipped", opts=opts,
                          reference=ref, progress=False)
    blocked = summary["triangulation_blocks"]
    assert blocked["blocks"] == 4 and 10 < blocked["largest_block_with_margin"] < 36
    got = pycolmap.Reconstruction(out / "model")
    assert summary["registered"] == got.num_reg_images() == 36 and summary["points3D"] == got.num_points3D()
    assert summary["observations"] == got.compute_num_observations()
    assert summary["mean_reprojection_error"] == pytest.approx(got.compute_mean_reprojection_error(), rel=1e-9)
    with pycolmap.Database.open(out / "database.db") as db:
        for im in got.images.values():  # the keypoints of the database, in its order (+0.5 each: COLMAP's)
            kp = db.read_keypoints(im.image_id)[:, :2]
            np.testing.assert_allclose([p.xy for p in im.points2D], kp, atol=1e-4)
    for pid, p in got.points3D.items():
        assert p.track.length() >= 2
        for e in p.track.elements:
            assert got.images[e.image_id].points2D[e.point2D_idx].point3D_id == pid
    seen = sum(p.has_point3D() for im in got.images.values() for p in im.points2D)
    assert seen == got.compute_num_observations()  # no keypoint on two points
    whole = colmap.triangulate(colmap.empty_copy(ref), out / "database.db", tmp_path / "images", tmp_path / "whole",
                               bundle_adjust=False)
    # blocks of 10 images that have some 20 neighbours each: most of a block is near its border, where a track
    # that crosses it is cut in two and an observation alone on its side is lost (at 500 images a block, ~1%)
    assert got.num_points3D() == pytest.approx(whole.num_points3D(), rel=0.1)
    assert got.compute_num_observations() == pytest.approx(whole.compute_num_observations(), rel=0.2)
    assert got.compute_mean_reprojection_error() < 1.2 * whole.compute_mean_reprojection_error()
    # COLMAP's verification in chunks of pairs (colmap.VERIFY_CHUNK) gives the geometries of one call
    import contextlib
    import shutil
    import sqlite3

    def geometries(path):
        with contextlib.closing(sqlite3.connect(path)) as con:
            return {r[0]: r[1:] for r in con.execute("SELECT pair_id, rows, data, config, F, E, H "
                                                      "FROM two_view_geometries")}

    assert len(scene.pairs) < colmap.VERIFY_CHUNK  # reconstruct's was one call
    shutil.copy(out / "database.db", tmp_path / "chunked.db")
    with contextlib.closing(sqlite3.connect(tmp_path / "chunked.db")) as con:
        con.execute("DELETE FROM two_view_geometries")
        con.commit()
    colmap_chunk, colmap.VERIFY_CHUNK = colmap.VERIFY_CHUNK, 37
    try:
        verified = [tuple(line.split()) for line in (out / "verified_pairs.txt").read_text().splitlines()]
        colmap.verify_matches(tmp_path / "chunked.db", verified, tmp_path, opts.verify_px)
    finally:
        colmap.VERIFY_CHUNK = colmap_chunk
    assert geometries(tmp_path / "chunked.db") == geometries(out / "database.db")
    xyz = np.array([p.xyz for p in got.points3D.values()])
    off = np.abs(np.abs(xyz[:, 0]) - (street.HALF_WIDTH + street.relief(xyz[:, 1], xyz[:, 2])))
    assert np.median(off) < 0.01  # m: the points lie on the facades
