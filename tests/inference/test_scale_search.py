"""Scale search (inference.scale_search, Matcher.match_scales, eval/invariance --scale-search): which
image each factor shrinks, keypoints back in the original coordinates, the most inliers wins, and
the shipped model's candidates land in the original pixels."""

import numpy as np
import pytest

from topicfm_jax import geometry as geo
from topicfm_jax.evaluation.methods import build_methods
from topicfm_jax.inference.matcher import Matcher, MatchResult
from topicfm_jax.inference.scale_search import downscales, match_scales, parse_factors
from topicfm_jax.utils.images import InputError

ZOOM = 2.5  # image1 shows image0's content this many times larger


def zoom_h(zoom: float, size) -> np.ndarray:
    """[3, 3]: image0 pixels -> image1 pixels, a zoom about the centre of an (H, W) frame."""
    h, w = size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    H = np.diag([zoom, zoom, 1.0])
    H[:2, 2] = c - zoom * c
    return H


class GeometryMatcher:
    """Stands in for a Matcher and knows the truth: given images of the two original (H, W) frames,
    shrunk or not, it returns 200 correct matches (in the pixels of the images it gets) when their
    relative scale is within 1.4x of 1 after the shrinking, else 200 random pairs of points."""

    def __init__(self, size, zoom):
        self.size, self.zoom, self.calls = size, zoom, []
        self.rng = np.random.default_rng(0)

    def __call__(self, im0, im1):
        self.calls.append((im0.shape, im1.shape))
        h, w = self.size
        s0, s1 = im0.shape[1] / w, im1.shape[1] / w  # the shrink of each image
        n = 200
        k0 = self.rng.uniform([w * 0.4, h * 0.4], [w * 0.6, h * 0.6], (n, 2))  # original image0 pixels
        if 1 / 1.4 < self.zoom * s1 / s0 < 1.4:
            k1 = geo.apply_homography(zoom_h(self.zoom, self.size), k0)
        else:
            k1 = self.rng.uniform([0, 0], [w, h], (n, 2))
        z = np.zeros((2, 2), np.int32)
        return MatchResult(keypoints0=(k0 * s0).astype(np.float32), keypoints1=(k1 * s1).astype(np.float32),
                           confidence=np.linspace(1, 0.5, n, dtype=np.float32), topic_map0=z, topic_map1=z,
                           covisible_topics=np.zeros(1, np.int32), covisible_probs=np.ones(1, np.float32),
                           scale0=(1.0, 1.0), scale1=(1.0, 1.0))


def test_parse_and_downscales():
    assert parse_factors("1,0.5,2") == (1.0, 0.5, 2.0)
    assert parse_factors(None) is None and parse_factors("none") is None and parse_factors("") is None
    for bad in ("1,x", "1,0", "1,-2", "2,2"):
        with pytest.raises(InputError):
            parse_factors(bad)
    assert downscales(1.0) == (1.0, 1.0)
    assert downscales(0.5) == (0.5, 1.0)  # image1 shows the scene smaller: shrink image0
    assert downscales(2.0) == (1.0, 0.5)  # image1 shows it larger: shrink image1


def test_search_picks_the_scale_and_maps_back():
    size = (240, 320)
    fake = GeometryMatcher(size, ZOOM)
    img = np.zeros(size, np.uint8)
    res = match_scales(fake, img, img, (1.0, 0.5, 2.0), ransac="H")
    # the shapes the matcher got: as given, image0 halved, image1 halved
    assert fake.calls == [(size, size), ((120, 160), size), (size, (120, 160))]
    assert res.scale_factor == 2.0
    assert list(res.scale_inliers) == [1.0, 0.5, 2.0]
    assert res.scale_inliers[2.0] >= 190 and res.scale_inliers[1.0] < 50 and res.scale_inliers[0.5] < 50
    # keypoints are in the original images' pixels: they follow the true zoom exactly
    err = geo.reprojection_errors(zoom_h(ZOOM, size), res.keypoints0, res.keypoints1)
    assert np.abs(err).max() < 1e-2
    assert res.scale1 == (2.0, 2.0) and res.scale0 == (1.0, 1.0)
    assert res.ransac == "H" and res.inliers.sum() == res.scale_inliers[2.0]


def test_search_without_a_check_and_zoom_out():
    size = (240, 320)
    fake = GeometryMatcher(size, 1 / ZOOM)  # image1 shows the scene smaller: factor 0.5 must win
    img = np.zeros(size, np.uint8)
    res = match_scales(fake, img, img, (1.0, 0.5, 2.0), ransac=None)
    assert res.scale_factor == 0.5 and res.inliers is None and res.ransac is None
    err = geo.reprojection_errors(zoom_h(1 / ZOOM, size), res.keypoints0, res.keypoints1)
    assert np.abs(err).max() < 1e-2
    with pytest.raises(InputError, match="below 32 px"):
        match_scales(fake, img, img, (1.0, 0.1))


@pytest.mark.slow
def test_shipped_model_candidates_map_back():
    """The shipped model on zooms of a scikit-image photo: every candidate's checked matches, shrunk
    image and all, follow the true zoom in the original pixels, and the search keeps the best count."""
    import cv2
    import skimage.data

    size = (256, 320)
    photo = cv2.resize(cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY), (size[1], size[0]),
                       interpolation=cv2.INTER_AREA)
    matcher = Matcher.default()
    for zoom, factor in ((ZOOM, 2.0), (1 / ZOOM, 0.5)):
        H = zoom_h(zoom, size)
        image1 = cv2.warpPerspective(photo, H, (size[1], size[0]), flags=cv2.INTER_LINEAR)
        one = matcher.match_scales(photo, image1, (factor,), ransac="H")
        assert one.scale_factor == factor and one.num_inliers >= 30
        err = geo.reprojection_errors(H, one.keypoints0[one.inliers], one.keypoints1[one.inliers])
        assert np.median(err) < 3.0  # pixels of image1: a wrong mapping back would be off by tens
        best = matcher.match_scales(photo, image1, (1.0, 0.5, 2.0), ransac="H")
        assert best.scale_inliers[factor] == one.num_inliers  # the same candidate, computed again
        assert best.num_inliers == max(best.scale_inliers.values())
        assert best.scale_inliers[best.scale_factor] == best.num_inliers


def test_eval_methods_label_and_refusal():
    methods, about = build_methods("topicfm", random_preset="small", scale_factors=(1, 0.5, 2))
    (label,) = methods
    assert label == "topicfm[RANDOM-small][scales 1,0.5,2]" and "scale search" in about[label]
    with pytest.raises(InputError):
        build_methods("topicfm", random_preset="small", scale_factors=(1, 1))


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_cli_scale_search(tmp_path, capsys):
    import json

    import cv2
    from conftest import textured_scene as scene

    from topicfm_jax.cli.main import main

    big = scene(176, 208, 5)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), big[:128, :160])
    cv2.imwrite(str(b), big[40:168, 30:190])
    js = tmp_path / "m.json"
    base = ["match", str(a), str(b), "--random-weights", "--preset", "small", "--threshold", "0", "--resize", "160",
            "--out", str(tmp_path / "r.png"), "--json", str(js)]
    assert main([*base, "--scale-search", "1,0.5,2", "--ransac", "H"]) == 0
    d = json.loads(js.read_text())
    s = d["scale_search"]
    assert s["factors"] == [1.0, 0.5, 2.0] and len(s["inliers"]) == 3 and s["chosen"] in s["factors"]
    assert s["inliers"][s["factors"].index(s["chosen"])] == max(s["inliers"]) == d["num_inliers"]
    assert f"at relative scale {s['chosen']:g} (scale search)" in capsys.readouterr().out
    assert main(base) == 0 and json.loads(js.read_text())["scale_search"] is None
    assert main([*base, "--scale-search", "1,-1"]) == 2
    assert "--scale-search" in capsys.readouterr().err
    assert main([*base, "--scale-search", "1,0.1"]) == 2  # 128x160 shrunk by 0.1 is too small
    assert "below 32 px" in capsys.readouterr().err
