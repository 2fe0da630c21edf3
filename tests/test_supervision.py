"""Ground truth from hand-made geometry: translations, homographies, a plane seen by two cameras."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax.supervision import (
    CoarseGT,
    dense_conf_gt,
    depth_pose_gt,
    fine_targets,
    grid_points,
    homography_gt,
)

HW = (6, 8)  # coarse grid: 48 x 64 images
L = HW[0] * HW[1]


def _translation(tx, ty):
    return np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], np.float32)


def _cells():
    ys, xs = np.mgrid[0 : HW[0], 0 : HW[1]]
    return xs.reshape(-1), ys.reshape(-1)


def test_grid_points_order():
    pts = np.asarray(grid_points(2, 3))
    np.testing.assert_array_equal(pts, [[0, 0], [8, 0], [16, 0], [0, 8], [8, 8], [16, 8]])


def test_translation_16_8_known_matches_and_zero_fine_targets():
    gt = homography_gt(_translation(16, 8)[None], HW, HW)
    xs, ys = _cells()
    expect_valid = (xs + 2 < HW[1]) & (ys + 1 < HW[0])
    np.testing.assert_array_equal(np.asarray(gt.valid[0]), expect_valid)
    i = np.arange(L)
    np.testing.assert_array_equal(np.asarray(gt.j_ids[0])[expect_valid], (i + 2 + HW[1])[expect_valid])
    np.testing.assert_array_equal(np.asarray(gt.j_ids[0])[~expect_valid], 0)
    # fine targets at the GT matches are exactly zero for whole-cell shifts
    b = jnp.zeros((1, L), jnp.int32)
    f_gt, f_mask = fine_targets(gt.w_pt0_i, gt.pt1_i, b, jnp.arange(L)[None], gt.j_ids, gt.valid)
    assert np.asarray(f_mask).sum() == expect_valid.sum()
    np.testing.assert_allclose(np.asarray(f_gt)[np.asarray(f_mask)], 0.0, atol=1e-6)


def test_translation_10_6_fractional_fine_targets():
    # 10 / 8 = 1.25 -> one column, 6 / 8 = 0.75 -> one row; the residuals (+2, -2) px are
    # (+2, -2) / fine stride 2 / window radius 2 = (+0.5, -0.5).
    # Column 0 has no GT: its match, column 1 of image1 (x = 8), maps back to x = -2, outside image0.
    gt = homography_gt(_translation(10, 6)[None], HW, HW)
    xs, ys = _cells()
    expect_valid = (xs >= 1) & (xs + 1 < HW[1]) & (ys + 1 < HW[0])
    np.testing.assert_array_equal(np.asarray(gt.valid[0]), expect_valid)
    i = np.arange(L)[expect_valid]
    np.testing.assert_array_equal(np.asarray(gt.j_ids[0])[expect_valid], i + 1 + HW[1])
    f_gt, _ = fine_targets(
        gt.w_pt0_i, gt.pt1_i, jnp.zeros(L, jnp.int32), jnp.arange(L), gt.j_ids[0], gt.valid[0]
    )
    np.testing.assert_allclose(np.asarray(f_gt)[expect_valid], np.tile([0.5, -0.5], (len(i), 1)), atol=1e-6)


def test_half_cell_shift_rounds_half_to_even():
    # (12, 8): x / 8 + 1.5 rounds to the even column, so only even columns survive the round trip,
    # and their fine target is (8x + 12 - 8(x + 2)) / 4 = -1 in x.
    gt = homography_gt(_translation(12, 8)[None], HW, HW)
    xs, ys = _cells()
    expect_valid = (xs % 2 == 0) & (xs + 2 < HW[1]) & (ys + 1 < HW[0])
    np.testing.assert_array_equal(np.asarray(gt.valid[0]), expect_valid)
    f_gt, m = fine_targets(
        gt.w_pt0_i, gt.pt1_i, jnp.zeros(L, jnp.int32), jnp.arange(L), gt.j_ids[0], gt.valid[0]
    )
    np.testing.assert_allclose(np.asarray(f_gt)[np.asarray(m)], np.tile([-1.0, 0.0], (expect_valid.sum(), 1)))


def test_identity_keeps_every_cell_and_sign_of_H_is_irrelevant():
    for H in (np.eye(3, dtype=np.float32), -2.0 * np.eye(3, dtype=np.float32)):
        gt = homography_gt(H[None], HW, HW)
        assert bool(gt.valid.all())
        np.testing.assert_array_equal(np.asarray(gt.j_ids[0]), np.arange(L))


def _reference_homography_gt(H, hw0, hw1):
    """Plain-numpy float64 loop: the rules of homography_gt written independently."""
    Hi = np.linalg.inv(H)

    def warp(M, x, y, ref):
        z_ref = M[2] @ np.array([ref[0], ref[1], 1.0])
        p = M @ np.array([x, y, 1.0]) * (1 if z_ref >= 0 else -1)
        if p[2] <= 1e-8:
            return None
        return p[:2] / p[2]

    def cell(p, hw):
        if p is None or p[0] < 0 or p[1] < 0:
            return None
        cx, cy = int(np.round(p[0] / 8)), int(np.round(p[1] / 8))
        if 0 <= cx < hw[1] and 0 <= cy < hw[0]:
            return cy * hw[1] + cx
        return None

    ref0 = ((hw0[1] - 1) * 4, (hw0[0] - 1) * 4)
    ref1 = ((hw1[1] - 1) * 4, (hw1[0] - 1) * 4)
    out = {}
    for i in range(hw0[0] * hw0[1]):
        j = cell(warp(H, 8 * (i % hw0[1]), 8 * (i // hw0[1]), ref0), hw1)
        if j is None:
            continue
        back = cell(warp(Hi, 8 * (j % hw1[1]), 8 * (j // hw1[1]), ref1), hw0)
        if back == i:
            out[i] = j
    return out


def test_general_homography_matches_independent_reference():
    c, s = np.cos(0.3), np.sin(0.3)
    A = np.array([[1.1 * c, -1.1 * s, 20.0], [1.1 * s, 1.1 * c, -14.0], [4e-4, -6e-4, 1.0]])
    hw1 = (7, 9)  # a different size for image1
    gt = homography_gt(A[None].astype(np.float32), HW, hw1)
    ref = _reference_homography_gt(A, HW, hw1)
    assert 10 < len(ref) < L  # the geometry is non-trivial
    valid = np.asarray(gt.valid[0])
    assert set(np.flatnonzero(valid)) == set(ref)
    for i, j in ref.items():
        assert int(gt.j_ids[0, i]) == j
    # one-to-one
    dense = np.asarray(dense_conf_gt(gt, hw1[0] * hw1[1]))[0]
    assert dense.sum(0).max() == 1 and dense.sum(1).max() == 1 and dense.sum() == valid.sum()


def test_padding_masks_remove_gt():
    H = _translation(16, 8)[None]
    mask0 = np.ones((1, *HW), bool)
    mask0[0, 4:] = False  # padded bottom rows of image0
    mask1 = np.ones((1, *HW), bool)
    mask1[0, :, 6:] = False  # padded right columns of image1
    gt = homography_gt(H, HW, HW, mask0=mask0, mask1=mask1)
    xs, ys = _cells()
    expect = (xs + 2 < 6) & (ys + 1 < HW[0]) & (ys < 4)
    np.testing.assert_array_equal(np.asarray(gt.valid[0]), expect)
    # no GT match points into a padded image1 cell
    assert mask1.reshape(-1)[np.asarray(gt.j_ids[0])[expect]].all()


def test_batched_and_jitted_equals_per_pair():
    Hs = np.stack([_translation(16, 8), _translation(-8, 0), np.eye(3, dtype=np.float32)])
    gt = jax.jit(homography_gt, static_argnums=(1, 2))(Hs, HW, HW)
    assert gt.j_ids.shape == (3, L) and gt.j_ids.dtype == jnp.int32
    assert gt.w_pt0_i.shape == (3, L, 2) and gt.pt1_i.shape == (3, L, 2)
    for b in range(3):
        one = homography_gt(Hs[b : b + 1], HW, HW)
        np.testing.assert_array_equal(np.asarray(gt.valid[b]), np.asarray(one.valid[0]))
        np.testing.assert_array_equal(np.asarray(gt.j_ids[b]), np.asarray(one.j_ids[0]))
    assert isinstance(gt, CoarseGT)
    np.testing.assert_array_equal(np.asarray(gt.num_matches), np.asarray(gt.valid.sum(1)))


def test_shape_errors_name_expected_shapes():
    with pytest.raises(ValueError, match=r"\[B, 3, 3\]"):
        homography_gt(np.eye(3, dtype=np.float32), HW, HW)
    with pytest.raises(ValueError, match="mask1"):
        homography_gt(np.eye(3, dtype=np.float32)[None], HW, HW, mask1=np.ones((1, 3, 3), bool))


# ---------------------------------------------------------------------------------------------------
# depth + pose


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.deg2rad(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _plane_scene(deg, t, hw=(16, 20), d=5.0, depth_scale=1, depth_pad=0):
    """A fronto-parallel plane z = d in camera 0, seen from a second camera X1 = R X0 + t.

    depth_scale > 1 gives depth maps at depth_scale x the image resolution (image pixel p has its
    depth at p * depth_scale), zero-padded by depth_pad on the bottom and right."""
    Hi, Wi = 8 * hw[0], 8 * hw[1]
    K = np.array([[150.0, 0, Wi / 2], [0, 150.0, Hi / 2], [0, 0, 1]])
    R = _rot([0.2, 1.0, 0.1], deg)
    t = np.asarray(t, float)
    n = np.array([0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    Dh, Dw = Hi * depth_scale, Wi * depth_scale
    depth0 = np.full((Dh, Dw), d)
    ys, xs = np.mgrid[0:Dh, 0:Dw] / depth_scale  # image pixels of the depth pixels
    rays1 = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # K^-1 u1
    rn = R @ n  # the plane in camera 1: (R n) . X1 = d + (R n) . t
    depth1 = (d + rn @ t) / (rays1 @ rn)
    depth0, depth1 = (np.pad(x, ((0, depth_pad), (0, depth_pad))) for x in (depth0, depth1))
    # plane-induced homography (plane n . X0 = d): X1 = (R + t n^T / d) X0
    H = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
    f32 = lambda a: np.asarray(a, np.float32)[None]
    return dict(
        depth0=f32(depth0),
        depth1=f32(depth1),
        K0=f32(K),
        K1=f32(K),
        T_0to1=f32(T),
        T_1to0=f32(np.linalg.inv(T)),
        H=f32(H),
        hw=hw,
    )


def _depth_gt(sc, **kw):
    args = {k: sc[k] for k in ("depth0", "depth1", "K0", "K1", "T_0to1", "T_1to0")}
    args.update(kw)
    return depth_pose_gt(**args, hw0_c=sc["hw"], hw1_c=sc["hw"])


@pytest.mark.parametrize("deg,t", [(8.0, (0.5, 0.2, 0.3)), (12.0, (0.8, 0.1, 0.3)), (0.0, (0.3, 0.2, 0.3))])
def test_plane_depth_agrees_with_plane_homography(deg, t):
    sc = _plane_scene(deg, t)
    g_h = homography_gt(sc["H"], sc["hw"], sc["hw"])
    g_d = _depth_gt(sc)
    n = int(g_d.valid.sum())
    assert 50 < n < sc["hw"][0] * sc["hw"][1]  # a real, partial overlap
    np.testing.assert_array_equal(np.asarray(g_d.valid), np.asarray(g_h.valid))
    np.testing.assert_array_equal(np.asarray(g_d.j_ids), np.asarray(g_h.j_ids))
    wv = np.asarray(g_d.warp_valid)
    np.testing.assert_allclose(np.asarray(g_d.w_pt0_i)[wv], np.asarray(g_h.w_pt0_i)[wv], atol=1e-3)


def test_native_resolution_depth_with_scale_gives_the_same_gt():
    # MegaDepth convention: depth at the native resolution (here 2x, zero-padded), K of the resized
    # image, depth of image pixel p at p * scale
    sc = _plane_scene(8.0, (0.5, 0.2, 0.3))
    big = _plane_scene(8.0, (0.5, 0.2, 0.3), depth_scale=2, depth_pad=24)
    assert big["depth0"].shape == (1, 2 * 128 + 24, 2 * 160 + 24)
    scale = np.full((1, 2), 2.0, np.float32)
    g, g_big = _depth_gt(sc), _depth_gt(big, scale0=scale, scale1=scale)
    assert int(g.valid.sum()) > 50
    np.testing.assert_array_equal(np.asarray(g_big.valid), np.asarray(g.valid))
    np.testing.assert_array_equal(np.asarray(g_big.j_ids), np.asarray(g.j_ids))
    # ignoring the scale would sample the wrong depth pixels: the GT changes
    assert not np.array_equal(np.asarray(_depth_gt(big).valid), np.asarray(g.valid))


def test_zero_depth_gives_no_gt():
    sc = _plane_scene(8.0, (0.5, 0.2, 0.3))
    assert int(_depth_gt(sc).valid.sum()) > 0
    g = _depth_gt(sc, depth0=np.zeros_like(sc["depth0"]))
    assert not bool(g.valid.any()) and not bool(g.warp_valid.any())
    g = _depth_gt(sc, depth1=np.zeros_like(sc["depth1"]))  # the reverse warp and consistency fail
    assert not bool(g.valid.any())
    # a hole in depth0 removes exactly the cells whose sampled point is in it
    d0 = sc["depth0"].copy()
    d0[0, :64, :] = 0.0  # cell rows 0..7 sample rows 0..56
    g_full, g = _depth_gt(sc), _depth_gt(sc, depth0=d0)
    rows = np.arange(sc["hw"][0] * sc["hw"][1]) // sc["hw"][1]
    v_full, v = np.asarray(g_full.valid[0]), np.asarray(g.valid[0])
    assert not v[rows < 8].any() and v_full[rows < 8].any()
    # (row 8 sits on the hole's edge: the reverse warp of its match may sample the hole)
    np.testing.assert_array_equal(v[rows >= 9], v_full[rows >= 9])


def test_inconsistent_depth_is_rejected():
    sc = _plane_scene(8.0, (0.5, 0.2, 0.3))
    d1 = sc["depth1"].copy()
    d1[0, :, :80] *= 0.7  # an occluder 30 % closer over the left half of image1
    g, g_ref = _depth_gt(sc, depth1=d1), _depth_gt(sc)
    wx = np.asarray(g_ref.w_pt0_i[0, :, 0])
    v, v_ref = np.asarray(g.valid[0]), np.asarray(g_ref.valid[0])
    assert v_ref[wx < 79].any() and not v[wx < 79].any()
    np.testing.assert_array_equal(v[wx >= 81], v_ref[wx >= 81])


def test_depth_padding_masks_remove_gt():
    sc = _plane_scene(8.0, (0.5, 0.2, 0.3))
    h, w = sc["hw"]
    mask0 = np.ones((1, h, w), bool)
    mask0[0, :, 10:] = False
    g, g_ref = _depth_gt(sc, mask0=mask0), _depth_gt(sc)
    v, v_ref = np.asarray(g.valid[0]).reshape(h, w), np.asarray(g_ref.valid[0]).reshape(h, w)
    assert v_ref[:, 10:].any() and not v[:, 10:].any()
    np.testing.assert_array_equal(v[:, :10], v_ref[:, :10])
    mask1 = np.ones((1, h, w), bool)
    mask1[0, 8:] = False
    g = _depth_gt(sc, mask1=mask1)
    j = np.asarray(g.j_ids[0])[np.asarray(g.valid[0])]
    assert len(j) > 0 and (j // w < 8).all()


def test_fine_targets_mask_uses_warp_validity():
    gt = homography_gt(_translation(16, 8)[None], HW, HW)
    i = jnp.array([[0, L - 1, 5]])  # L-1 warps outside image1
    j = jnp.array([[2 + HW[1], 0, 7 + HW[1]]])
    b = jnp.zeros_like(i)
    slot = jnp.array([[True, True, False]])
    f, m = fine_targets(gt.w_pt0_i, gt.pt1_i, b, i, j, slot, warp_valid=gt.warp_valid)
    assert f.shape == (1, 3, 2) and m.shape == (1, 3)
    np.testing.assert_array_equal(np.asarray(m), [[True, False, False]])
    np.testing.assert_allclose(np.asarray(f[0, 0]), [0.0, 0.0], atol=1e-6)
    # slot 2: cell 5 = (5, 0) warps to (56, 8), window centre at cell 7 + w = (56, 8): target 0
    np.testing.assert_allclose(np.asarray(f[0, 2]), [0.0, 0.0], atol=1e-6)
    _, m = fine_targets(gt.w_pt0_i, gt.pt1_i, b, i, j, slot)
    np.testing.assert_array_equal(np.asarray(m), [[True, True, False]])
