"""The track refinement judged by what it is for, the poses: on a synthetic scene of textured walls
(tests/sfm/sfm_scene.py) whose keypoints carry a known noise, SfM from scratch with each refinement must get the
relative poses closer to the ground truth than SfM on the keypoints as they are, not only lower the reprojection
error."""

import numpy as np
import pytest
from conftest import require_pycolmap
from sfm_scene import make_scene, scene_keypoints_of

from topicfm_jax.evaluation.metrics import error_auc
from topicfm_jax.evaluation.multiview import relative_pose_errors
from topicfm_jax.sfm.mapping.colmap import read_model, world_to_camera
from topicfm_jax.sfm.pipeline import SfmOptions, map_scene
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.options import RefineOptions


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    return make_scene(tmp_path_factory.mktemp("pose_scene"), n=6, hw=(480, 640), focal=500.0)


def sfm(scene, sk, work, refine):
    opts = SfmOptions(merge_radius=0.0, refine=refine)
    maps = DenseMaps("image", scene["images"]) if refine.enabled else None
    out = map_scene(scene["images"], scene["names"], sk, work, opts, maps)
    assert out.model is not None and out.model.num_reg_images() == len(scene["names"])
    errs = relative_pose_errors(world_to_camera(out.model), world_to_camera(read_model(scene["gt"])))
    return np.asarray(errs), out.model.compute_mean_reprojection_error()


@pytest.fixture(scope="module")
def noisy(scene, tmp_path_factory):
    """(the scene keypoints with 1 px of noise, SfM's pose errors and reprojection error without a refinement)."""
    sk, _, _ = scene_keypoints_of(scene, points=2000, seed=7, jitter=1.0)
    return sk, *sfm(scene, sk, tmp_path_factory.mktemp("none"), RefineOptions(mode="none"))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["ka+ba", "ka+wba", "wba"])
def test_each_refinement_brings_the_poses_closer_to_the_truth(scene, noisy, tmp_path, mode):
    sk, base, reproj0 = noisy
    refined, reproj1 = sfm(scene, sk, tmp_path / mode, RefineOptions(mode=mode, features="image"))
    assert reproj1 < reproj0
    assert np.mean(refined) < 0.8 * np.mean(base), (np.mean(base), np.mean(refined))
    auc0, auc1 = (error_auc(e, (1, 2))["auc@1"] for e in (base, refined))
    assert auc1 > auc0, (auc0, auc1)


@pytest.mark.slow
def test_the_robust_adjustment_keeps_outliers_from_the_poses(scene, tmp_path):
    """The default (`rba`): keypoints with a known heavy-tailed noise (0.3 px Gaussian, and 10% of the observations
    off by 2-3.5 px, which the mapper's 4 px filter lets through): the robust bundle adjustment after mapping must
    bring the poses closer to the truth than the mapper's own least squares."""
    sk, _, _ = scene_keypoints_of(scene, points=2000, seed=7, jitter=0.3, outliers=0.1)
    base, reproj0 = sfm(scene, sk, tmp_path / "none", RefineOptions(mode="none"))
    refined, reproj1 = sfm(scene, sk, tmp_path / "rba", RefineOptions(mode="rba"))
    assert reproj1 < reproj0
    assert np.mean(refined) < 0.8 * np.mean(base), (np.mean(base), np.mean(refined))
    assert np.median(refined) < 0.8 * np.median(base), (np.median(base), np.median(refined))
