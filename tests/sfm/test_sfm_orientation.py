"""Photos stored sideways with an EXIF Orientation tag, as phones store portrait shots (issue 48): on a dev scene
(Herz-Jesu-P8) with some images stored turned (and one mirrored tag), `reconstruct` registers what the original
folder registers with the same pose accuracy once the ground truth is turned with each image, every keypoint of
features.h5 and of the model lies inside its camera (the stored pixels), and `localize` of a turned query finds
its pose."""

import contextlib
import io
import json
import shutil

import cv2
import h5py
import numpy as np
import pytest
from conftest import require_pycolmap, require_shared
from PIL import Image

from topicfm_jax.cli.main import main as cli
from topicfm_jax.evaluation.metrics import error_auc
from topicfm_jax.evaluation.multiview import relative_pose_errors
from topicfm_jax.geometry import angle_error_rotation
from topicfm_jax.sfm.localization.queries import read_poses
from topicfm_jax.sfm.mapping.colmap import read_model, world_to_camera
from topicfm_jax.utils.orientation import ORIENTATION_TAG, TURN, ImageFrame

# stored turned: image -> EXIF tag (5 is a mirrored tag: its picture is turned like 6 and never mirrored)
TAGS = {"0000.jpg": 6, "0002.jpg": 8, "0004.jpg": 3, "0005.jpg": 5}
IMAGES = [f"{k:04d}.jpg" for k in range(6)]  # six of the eight (15 pairs): the test stays short
RESIZE = "480"


def store_turned(src, dst, tag):
    """dst holds src's picture as a camera turned by `tag` stores it: pixels turned back, the tag set."""
    pixels = cv2.cvtColor(cv2.imread(str(src)), cv2.COLOR_BGR2RGB)
    k = {1: 0, 3: 2, 6: 1, 8: -1}[TURN[tag]]  # upright = turned clockwise by 90 k deg -> stored = turned back
    stored = np.ascontiguousarray(np.rot90(pixels, k))
    exif = Image.Exif()
    exif[ORIENTATION_TAG] = tag
    Image.fromarray(stored).save(dst, quality=95, exif=exif.tobytes())


def stored_camera(K: np.ndarray, frame: ImageFrame) -> tuple[np.ndarray, np.ndarray]:
    """(K of the stored pixels, Q: the camera frame's turn about its axis, X_stored = Q X_upright) of an upright
    camera K whose picture is stored as `frame` says."""
    M = frame.rotation()  # upright pixel = M stored pixel
    A = np.linalg.inv(K) @ M  # stored pixel -> upright normalised ray
    Q = np.eye(3)
    Q[:2, :2] = np.round(A[:2, :2] / np.abs(A[:2, :2]).max())  # a turn by a multiple of 90 deg
    Q = Q.T  # X_st = Q X_up
    return np.linalg.inv(A) @ Q.T, Q  # x_st ~ M^-1 K X_up = M^-1 K Q^T X_st


def turned_gt(gt: dict, names: list[str], frames: dict) -> dict:
    """{name: (R, t)} of the ground truth with each turned image's camera turned as it is stored."""
    out = {}
    for n in names:
        R, t = gt[n]
        _, Q = stored_camera(np.diag([1.0, 1.0, 1.0]), frames[n]) if n in frames else (None, np.eye(3))
        out[n] = (Q @ R, Q @ t)
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    src = require_shared("data", "multiview", "herz_jesu_p8")
    root = tmp_path_factory.mktemp("turned")
    plain, turned = root / "plain", root / "turned"
    for folder in (plain, turned):
        folder.mkdir()
        for n in IMAGES:
            shutil.copy(src / "images" / n, folder / n)
    for name, tag in TAGS.items():
        store_turned(plain / name, turned / name, tag)
    runs = {}
    for label, images in (("plain", plain), ("turned", turned)):
        out = root / f"out_{label}"
        with contextlib.redirect_stdout(io.StringIO()):
            assert cli(["reconstruct", str(images), str(out), "--resize", RESIZE, "--refine", "none",
                        "--no-progress"]) == 0
        runs[label] = out
    return {"src": src, "plain": plain, "turned": turned, "runs": runs, "root": root}


@pytest.mark.slow  # two reconstructions of six dev-scene images at 480 px and a localization
def test_turned_photos_register_alike_with_keypoints_inside_their_cameras(scene):
    gt_model = read_model(scene["src"] / "gt")
    names = IMAGES
    gt = {n: p for n, p in world_to_camera(gt_model).items() if n in names}
    frames = {n: ImageFrame(tag, Image.open(scene["turned"] / n).size) for n, tag in TAGS.items()}
    aucs = {}
    for label, truth in (("plain", gt), ("turned", turned_gt(gt, names, frames))):
        model = read_model(scene["runs"][label] / "model")
        assert model.num_reg_images() == len(names), label
        errs = relative_pose_errors(world_to_camera(model), truth)
        aucs[label] = error_auc(errs, (1, 2, 5))
    for t, noise in (("auc@2", 0.06), ("auc@5", 0.03)):  # within the mapper's noise at this size
        assert abs(aucs["turned"][t] - aucs["plain"][t]) < noise, aucs
    model = read_model(scene["runs"]["turned"] / "model")
    with h5py.File(scene["runs"]["turned"] / "features.h5") as f:
        for im in model.images.values():
            cam = model.cameras[im.camera_id]
            w, h = Image.open(scene["turned"] / im.name).size  # the stored pixels
            assert (cam.width, cam.height) == (w, h), im.name
            for xy in (f[im.name]["keypoints"][()], np.array([p.xy for p in im.points2D]) - 0.5):
                assert (xy >= -0.5).all() and (xy[:, 0] <= w - 0.5).all() and (xy[:, 1] <= h - 0.5).all(), im.name
    summary = json.loads((scene["runs"]["turned"] / "summary.json").read_text())
    assert summary["registered"] == len(names)


@pytest.mark.slow
def test_a_turned_query_is_localized(scene):
    gt_model = read_model(scene["src"] / "gt")
    name = "0000.jpg"  # stored turned, tag 6
    frame = ImageFrame(TAGS[name], Image.open(scene["turned"] / name).size)
    im = next(i for i in gt_model.images.values() if i.name == name)
    cam = gt_model.cameras[im.camera_id]
    fx, fy, cx, cy = cam.params
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])  # our pixel convention
    K_st, Q = stored_camera(K, frame)
    w, h = frame.stored_wh
    queries = scene["root"] / "queries.txt"
    queries.write_text(f"{name} PINHOLE {w} {h} {K_st[0, 0]:.6f} {K_st[1, 1]:.6f} {K_st[0, 2] + 0.5:.6f} "
                       f"{K_st[1, 2] + 0.5:.6f}\n")
    poses = scene["root"] / "poses.txt"
    model = scene["runs"]["turned"] / "model"
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli(["localize", str(model), str(scene["turned"]), str(queries), str(poses), "--resize", RESIZE,
                    "--top-k", "4", "--no-progress"]) == 0
    from scipy.spatial.transform import Rotation

    q, t = read_poses(poses)[name]
    R = Rotation.from_quat([*q[1:], q[0]]).as_matrix()  # world to camera, in the model's frame
    est = world_to_camera(read_model(model))
    R_model, t_model = est[name]  # the same photo as the model registered it
    # a frame mixed up would be 90 or 180 deg off; at 480 px the model's own pose of the photo (self-calibrated)
    # and the localized one (the true intrinsics) agree within a degree or two
    assert angle_error_rotation(R, R_model) < 2.0
    centres = np.stack([-Rm.T @ tm for Rm, tm in est.values()])
    spread = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    assert np.linalg.norm(-R.T @ t + R_model.T @ t_model) < 0.1 * spread
    assert json.loads((scene["root"] / "poses_log.json").read_text())["results"][0]["num_inliers"] > 100
    with h5py.File(scene["root"] / "poses_features.h5") as f:  # hloc's files: the query's keypoints, stored frame
        xy = f[name]["keypoints"][()]
        assert len(xy) and (xy >= -0.5).all() and (xy[:, 0] <= w - 0.5).all() and (xy[:, 1] <= h - 0.5).all()
