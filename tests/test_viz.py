"""Pictures: shapes, colours where they should be, PNGs written."""

import cv2
import matplotlib
import numpy as np
import pytest

from topicfm_jax import viz


def test_draw_matches_layout_and_colour(tmp_path):
    a = np.zeros((40, 60), np.uint8)  # gray input
    b = np.zeros((50, 30, 3), np.uint8)  # RGB input, taller
    k0 = np.array([[10.0, 20.0]])
    k1 = np.array([[10.0, 20.0]])
    out = viz.draw_matches(a, b, k0, k1, np.array([1.0]), path=tmp_path / "m.png", line_alpha=1.0)
    assert out.shape == (50, 60 + viz.GAP + 30, 3) and out.dtype == np.uint8
    # the line is horizontal at y = 20 from x = 10 to x = 60 + GAP + 10; it has jet(1.0)'s hue (dark red;
    # anti-aliasing of a 1-px line lowers the intensity a little)
    jet1 = np.array(matplotlib.colormaps["jet"](1.0)[:3])
    assert jet1[0] > 0.4 and jet1[1] == 0 and jet1[2] == 0
    r, g, bl = out[20, 40].astype(int)
    assert r > 90 and g == 0 and bl == 0
    assert out[5, 40].sum() == 0  # away from the line: black image pixel
    gap = out[:, 60 : 60 + viz.GAP]
    assert (gap[[y for y in range(50) if abs(y - 20) > 2]] == 255).all()  # white gap, except at the line
    assert out[45, 20].tolist() == [255, 255, 255]  # below the shorter image0: white canvas
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "m.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, out)


def test_draw_matches_low_confidence_is_blue_and_checks_lengths():
    a = np.zeros((40, 60), np.uint8)
    out = viz.draw_matches(a, a, [[5.0, 10.0]], [[5.0, 10.0]], [0.0], line_alpha=1.0)
    r, g, bl = out[10, 40].astype(int)
    assert bl > 100 and r < 20  # jet(0) is dark blue
    with pytest.raises(ValueError, match="differ"):
        viz.draw_matches(a, a, np.zeros((2, 2)), np.zeros((3, 2)), np.zeros(2))


def test_draw_topics_colours_covisible_cells(tmp_path):
    img = np.full((48, 64, 3), 200, np.uint8)  # 6 x 8 cells at stride 8
    tm = np.array([[3, 3, 1, 1, 1, 1, 1], [1] * 7, [1] * 7, [1] * 7, [5] * 7])  # [5, 7]: padding-cropped
    out = viz.draw_topics(img, img, tm, tm, covisible_ids=[3, 5], path=tmp_path / "t.png")
    assert out.shape == (48, 64 * 2 + viz.GAP, 3)
    c3, c5 = viz.topic_colors(2).astype(float)
    alpha = 0.55
    np.testing.assert_allclose(out[4, 4], (1 - alpha) * 200 + alpha * c3, atol=1.0)  # cell (0, 0): topic 3
    np.testing.assert_allclose(out[36, 20], (1 - alpha) * 200 + alpha * c5, atol=1.0)  # row 4: topic 5
    right = 64 + viz.GAP
    np.testing.assert_allclose(out[4, right + 4], out[4, 4])  # same colour for the topic in image1
    for y, x in [(12, 30), (44, 10), (10, 60)]:  # topic 1 (not covisible), below the map, right of it
        p = out[y, x].astype(int)
        assert p[0] == p[1] == p[2] and p[0] < 200  # greyed and dimmed
    assert (tmp_path / "t.png").is_file()
    with pytest.raises(ValueError, match="larger"):
        viz.draw_topics(img, img, np.zeros((10, 10), int), tm, [0])


def test_topic_map_stretched_over_a_whole_image():
    """stride=None: a map of the resized image (here 2 x 3 cells) drawn on an original of another size."""
    tm = np.array([[0, 1, 2], [2, 2, 0]])
    np.testing.assert_array_equal(viz.stretch_topic_map(tm, (4, 5)),
                                  [[0, 0, 1, 1, 2], [0, 0, 1, 1, 2], [2, 2, 2, 2, 0], [2, 2, 2, 2, 0]])
    img = np.full((30, 50, 3), 200, np.uint8)
    out = viz.draw_topics(img, img[:20], tm, tm, [2], stride=None)
    assert out.shape == (30, 50 * 2 + viz.GAP, 3)
    c2 = viz.topic_colors(1)[0].astype(float)
    blend = 0.45 * 200 + 0.55 * c2
    np.testing.assert_allclose(out[5, 45], blend, atol=1.0)  # cell (0, 2) covers x >= 34 of 50
    np.testing.assert_allclose(out[25, 5], blend, atol=1.0)  # row 1 covers y >= 15 of 30
    np.testing.assert_allclose(out[15, 50 + viz.GAP + 5], blend, atol=1.0)  # image1 is 20 rows: y >= 10
    p = out[5, 5].astype(int)
    assert p[0] == p[1] == p[2] < 200  # topic 0 is not covisible: greyed


def test_match_grid_and_curves(tmp_path):
    pics = [[np.zeros((100, 200, 3), np.uint8), np.zeros((50, 50), np.uint8)],
            [None, np.ones((80, 80, 3), np.uint8)]]
    caps = [["a", "b"], [None, ["c", "d"]]]
    g = viz.match_grid(pics, captions=caps, cell_height=60, path=tmp_path / "g.png")
    assert g.shape[0] == 2 * 60 + 3 * 6 and g.shape[1] == 2 * 120 + 3 * 6  # widest cell: 200 * 60/100
    assert (tmp_path / "g.png").is_file()
    x, y = viz.cumulative_curve([1.0, 2.0, np.inf, 5.0], [1, 3, 10])
    np.testing.assert_allclose(y, [0.25, 0.5, 0.75])
    panels = {"p1": {"sift": (x, y), "orb": (x, y / 2)}, "p2": {"sift": (x, y)}}
    viz.plot_curves(panels, path=tmp_path / "c.png")
    assert cv2.imread(str(tmp_path / "c.png")) is not None
    with pytest.raises(ValueError):
        viz.match_grid([[None]])


def test_draw_matches_inliers_and_outliers_differ(tmp_path):
    a = np.zeros((120, 200), np.uint8)
    k0 = np.array([[20.0, 30.0], [20.0, 90.0]])
    k1 = np.array([[20.0, 30.0], [20.0, 90.0]])
    inl = np.array([True, False])
    out = viz.draw_matches(a, a, k0, k1, np.array([0.2, 0.9]), inliers=inl, line_alpha=1.0, legend=False,
                           path=tmp_path / "i.png")
    assert out.shape == (120, 2 * 200 + viz.GAP, 3)
    inlier_row = out[30, 30:210].astype(int)  # solid green: every pixel along the line
    assert (inlier_row[:, 1] > 150).all() and (inlier_row[:, 0] < 80).all() and (inlier_row[:, 2] < 80).all()
    outlier_row = out[90, 30:195].astype(int)  # dashed red, translucent: red where drawn, gaps between dashes
    drawn = outlier_row[:, 0] > 60
    assert 0.3 < drawn.mean() < 0.8, "a dashed line"
    assert (outlier_row[drawn, 1] < 40).all() and outlier_row[:, 0].max() < 230, "red, not opaque"
    assert (tmp_path / "i.png").is_file()
    # the legend (bottom-left, on a darkened box) gives both counts; without inliers no legend is drawn
    img = np.full((120, 200), 200, np.uint8)
    with_legend = viz.draw_matches(img, img, k0, k1, [0.2, 0.9], inliers=inl)
    plain = viz.draw_matches(img, img, k0, k1, [0.2, 0.9])
    assert with_legend[115, 3].max() < 100 and plain[115, 3].tolist() == [200, 200, 200]
    with pytest.raises(ValueError, match="inlier flags"):
        viz.draw_matches(a, a, k0, k1, [0.2, 0.9], inliers=[True])
