"""Coarse, topic and fine losses: values against plain numpy, empty-set safety, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax import geometry
from topicfm_jax.config import ConfigError, LossConfig, preset
from topicfm_jax.losses import (
    balanced_mean,
    coarse_loss,
    elbo_coarse_loss,
    elbo_topic_loss,
    fine_loss,
    fine_type_of,
    fundamental_from_pose,
    negative_offsets,
    sample_topics,
    sym_epi_loss,
    symmetric_epipolar_sq,
    symmetric_transfer_sq,
    topic_loss,
    total_loss,
)
from topicfm_jax.supervision import CoarseGT, homography_gt

B, L, S, K = 2, 12, 15, 5
ALPHA = 0.25


def _softmax(x, axis):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(B, L, S)) * 2
    conf = (_softmax(logits, 1) * _softmax(logits, 2)).astype(np.float32)
    t0 = _softmax(rng.normal(size=(B, L, K)) * 2, -1).astype(np.float32)
    t1 = _softmax(rng.normal(size=(B, S, K)) * 2, -1).astype(np.float32)
    j_ids = rng.permutation(S)[:L][None].repeat(B, 0).astype(np.int32)
    j_ids[1] = rng.permutation(S)[:L]
    valid = rng.random((B, L)) < 0.6
    valid[0, 0] = valid[1, 0] = True
    return conf, t0, t1, j_ids, valid


def _gt(j_ids, valid):
    w = np.zeros((B, L, 2), np.float32)
    return CoarseGT(
        jnp.asarray(j_ids), jnp.asarray(valid), jnp.asarray(w), jnp.zeros((B, S, 2)), jnp.asarray(valid)
    )


# ---------------------------------------------------------------------------------------------------
# coarse


def test_coarse_loss_matches_numpy_and_clamps():
    conf, _, _, j, v = _inputs()
    conf[0, 0, j[0, 0]] = 0.0  # clamped to 1e-6, not -log(0)
    got = float(coarse_loss(conf, j, v, ALPHA))
    vals = [
        -ALPHA * np.log(np.clip(conf[b, i, j[b, i]], 1e-6, 1 - 1e-6))
        for b in range(B)
        for i in range(L)
        if v[b, i]
    ]
    np.testing.assert_allclose(got, np.mean(vals), rtol=1e-5)
    assert got > -ALPHA * np.log(1e-6) / len(vals)  # the clamped entry contributes ~13.8 * alpha


def test_coarse_loss_ignores_rows_without_gt():
    conf, _, _, j, v = _inputs()
    conf2 = conf.copy()
    conf2[~v] = 0.5
    assert float(coarse_loss(conf, j, v)) == pytest.approx(float(coarse_loss(conf2, j, v)), rel=1e-6)
    conf2[0, 0, j[0, 0]] *= 0.5  # a GT entry does count
    assert float(coarse_loss(conf2, j, v)) > float(coarse_loss(conf, j, v))


def test_coarse_loss_empty_is_zero_with_finite_grad():
    conf, _, _, j, v = _inputs()
    none = np.zeros_like(v)
    assert float(coarse_loss(conf, j, none)) == 0.0
    g = jax.grad(lambda c: coarse_loss(c, j, none))(jnp.asarray(conf))
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g).max()) == 0.0
    g = jax.grad(lambda c: coarse_loss(c, j, v))(jnp.asarray(conf))
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g).max()) > 0


def test_pair_balance_weighs_every_pair_the_same():
    """'pair': the mean of the per-pair means over the pairs with GT; 'match' (the default) weighs a pair
    by its GT count. They agree when every pair has as many matches, and both ignore a pair without GT."""
    conf, _, _, j, v = _inputs()
    v = v.copy()
    v[0] = False
    v[0, :2] = True  # pair 0: 2 GT matches, pair 1: several
    nll = -ALPHA * np.log(np.clip(np.take_along_axis(conf, j[..., None], 2)[..., 0], 1e-6, 1 - 1e-6))
    per_pair = [nll[b][v[b]].mean() for b in range(B)]
    np.testing.assert_allclose(float(coarse_loss(conf, j, v, ALPHA, "pair")), np.mean(per_pair), rtol=1e-5)
    np.testing.assert_allclose(float(coarse_loss(conf, j, v, ALPHA)), nll[v].mean(), rtol=1e-5)
    assert abs(np.mean(per_pair) - nll[v].mean()) > 1e-3  # the two weightings differ here
    one = v.copy()
    one[0] = False  # pair 0 has no GT: it is left out of the mean, not counted as a 0
    np.testing.assert_allclose(float(coarse_loss(conf, j, one, ALPHA, "pair")), nll[1][one[1]].mean(), rtol=1e-5)
    same = np.zeros_like(v)
    same[:, :4] = True  # equal counts: the weightings agree
    np.testing.assert_allclose(float(coarse_loss(conf, j, same, ALPHA, "pair")),
                               float(coarse_loss(conf, j, same, ALPHA)), rtol=1e-6)
    none = np.zeros_like(v)
    assert float(balanced_mean(jnp.asarray(nll), jnp.asarray(none), "pair")) == 0.0
    g = jax.grad(lambda c: coarse_loss(c, j, none, ALPHA, "pair"))(jnp.asarray(conf))
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g).max()) == 0.0
    with pytest.raises(ValueError, match="balance must be one of"):
        balanced_mean(jnp.asarray(nll), jnp.asarray(v), "pixel")


# ---------------------------------------------------------------------------------------------------
# topic


@pytest.mark.parametrize("n_cells", list(range(1, 40)) + [4800])
def test_negative_offsets_never_hit_the_match(n_cells):
    offs = negative_offsets(n_cells, 10)
    assert all(o % n_cells != 0 for o in offs) and len(set(offs)) == len(offs)
    if n_cells > 31:
        assert offs == tuple(3 * d + 1 for d in range(1, 11))


def _topic_numpy(t0, t1, j, v, n_neg, mask1=None):
    offs = [3 * d + 1 for d in range(1, n_neg + 1)]
    pos, neg = [], []
    for b in range(B):
        for i in range(L):
            if not v[b, i]:
                continue
            pos.append(-np.log(t0[b, i] @ t1[b, j[b, i]] + 1e-6))
            used = set()
            for o in offs:
                n = (j[b, i] + o) % S
                if n == j[b, i] or o % S in used or (mask1 is not None and not mask1[b, n]):
                    continue
                used.add(o % S)
                neg.append(-np.log(1 - t0[b, i] @ t1[b, n] + 1e-6))
    return ALPHA * (np.mean(pos) + np.mean(neg))


def test_topic_loss_matches_numpy():
    _, t0, t1, j, v = _inputs()
    for n_neg in (10, 3):
        got = float(topic_loss(t0, t1, j, v, ALPHA, n_neg))
        np.testing.assert_allclose(got, _topic_numpy(t0, t1, j, v, n_neg), rtol=1e-5)


def test_topic_loss_rewards_shared_topics_and_masks_padded_negatives():
    _, _, _, j, v = _inputs()
    # matched cells share a one-hot topic and every image1 cell has its own topic: near-zero loss
    t1 = np.eye(S, dtype=np.float32)[None].repeat(B, 0)  # K = S topics
    t0 = np.take_along_axis(t1, j[..., None], 1)
    low = float(topic_loss(t0, t1, j, v, ALPHA, 10))
    assert low < 1e-4
    # all cells on one topic: negatives pay -log(1e-6)
    same = np.zeros((B, S, S), np.float32)
    same[..., 0] = 1
    high = float(topic_loss(same[:, :L], same, j, v, ALPHA, 10))
    np.testing.assert_allclose(high, ALPHA * -np.log(1e-6), rtol=1e-3)
    # padded image1 cells are never used as negatives
    _, t0, t1, j, v = _inputs(1)
    mask1 = np.ones((B, S), bool)
    mask1[:, 11:] = False
    t1b = t1.copy()
    t1b[:, 11:] = _softmax(np.random.default_rng(5).normal(size=(B, 4, K)) * 5, -1)
    keep = v & mask1[np.arange(B)[:, None], j]  # GT never points into padding
    a = float(topic_loss(t0, t1, j, keep, ALPHA, 10, mask1=mask1))
    b = float(topic_loss(t0, t1b, j, keep, ALPHA, 10, mask1=mask1))
    assert a == pytest.approx(b, rel=1e-6)
    np.testing.assert_allclose(a, _topic_numpy(t0, t1, j, keep, 10, mask1), rtol=1e-5)
    assert float(topic_loss(t0, t1b, j, keep, ALPHA, 10)) != pytest.approx(a, rel=1e-4)


def test_topic_loss_empty_is_zero_with_finite_grad():
    _, t0, t1, j, v = _inputs()
    none = np.zeros_like(v)
    assert float(topic_loss(t0, t1, j, none)) == 0.0
    g0, g1 = jax.grad(lambda a, b: topic_loss(a, b, j, none), argnums=(0, 1))(
        jnp.asarray(t0), jnp.asarray(t1)
    )
    assert np.isfinite(np.asarray(g0)).all() and np.isfinite(np.asarray(g1)).all()


# ---------------------------------------------------------------------------------------------------
# fine


def _fine_inputs(seed=0, M=9):
    rng = np.random.default_rng(seed)
    f = np.concatenate([rng.uniform(-1, 1, (B, M, 2)), rng.uniform(0.05, 1.0, (B, M, 1))], -1).astype(
        np.float32
    )
    gt = rng.uniform(-1.4, 1.4, (B, M, 2)).astype(np.float32)
    mask = rng.random((B, M)) < 0.8
    return f, gt, mask


def test_fine_loss_matches_numpy():
    f, gt, mask = _fine_inputs()
    got, n = fine_loss(f, gt, mask, 1.0)
    inv = 1 / f[..., 2][mask]
    w = inv / inv.mean()
    corr = np.abs(gt[mask]).max(-1) < 1.0
    l2 = ((gt[mask] - f[mask][:, :2]) ** 2).sum(-1)
    assert int(n) == corr.sum() > 0
    np.testing.assert_allclose(float(got), (w[corr] * l2[corr]).mean(), rtol=1e-5)


def test_fine_loss_weight_has_no_gradient_and_bad_targets_are_safe():
    f, gt, mask = _fine_inputs()
    gt[0, 0] = [np.inf, 0.0]
    gt[0, 1] = [np.nan, 0.2]
    mask[0, :2] = True
    g = jax.grad(lambda x: fine_loss(x, gt, mask)[0])(jnp.asarray(f))
    g = np.asarray(g)
    assert np.isfinite(g).all()
    assert np.abs(g[..., 2]).max() == 0.0  # stop_gradient on the std weight
    assert np.abs(g[0, :2]).max() == 0.0 and np.abs(g[..., :2]).max() > 0
    f2 = f.copy()
    f2[..., 2] = 1e-12  # std below the clamp
    val, _ = fine_loss(f2, gt, mask)
    assert np.isfinite(float(val))


def test_fine_loss_empty_is_zero_with_finite_grad():
    f, gt, mask = _fine_inputs()
    for m, g_ in ((np.zeros_like(mask), gt), (mask, gt + 5.0)):  # no slot / no correct slot
        val, n = fine_loss(f, g_, m)
        assert float(val) == 0.0 and int(n) == 0
        g = jax.grad(lambda x, m=m, g_=g_: fine_loss(x, g_, m)[0])(jnp.asarray(f))
        assert np.isfinite(np.asarray(g)).all()


# ---------------------------------------------------------------------------------------------------
# ELBO


def _key(seed):
    # RBG keys: the sampler compiles several times faster on CPU than with the default threefry
    return jax.random.key(seed, impl="rbg")


def test_elbo_coarse_reduces_to_coarse_and_averages_samples():
    conf, _, _, j, v = _inputs()
    conf_b = _inputs(3)[0]
    base = float(coarse_loss(conf, j, v))
    assert float(elbo_coarse_loss(conf[None], j, v)) == pytest.approx(base, rel=1e-6)
    assert float(elbo_coarse_loss(np.stack([conf] * 4), j, v)) == pytest.approx(base, rel=1e-6)
    mixed = float(elbo_coarse_loss(np.stack([conf, conf_b]), j, v))
    assert mixed == pytest.approx((base + float(coarse_loss(conf_b, j, v))) / 2, rel=1e-5)
    assert float(elbo_coarse_loss(np.stack([conf] * 3), j, np.zeros_like(v))) == 0.0


def test_elbo_topic_reduces_to_topic_and_samples_are_finite():
    _, t0, t1, j, v = _inputs()
    base = float(topic_loss(t0, t1, j, v))
    assert float(elbo_topic_loss(t0[None], t1[None], j, v)) == pytest.approx(base, rel=1e-6)

    def loss(a, b):
        # one draw for both images (one sampler to compile); hard samples with straight-through
        # gradients, which flow through the relaxed sample, so this covers the soft path too
        z = sample_topics(_key(0), jnp.concatenate([a, b], 1), 8, temperature=0.5, hard=True)
        return elbo_topic_loss(z[:, :, :L], z[:, :, L:], j, v)

    val, (g0, g1) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(jnp.asarray(t0), jnp.asarray(t1))
    assert np.isfinite(float(val)) and float(val) > 0
    assert np.isfinite(np.asarray(g0)).all() and np.isfinite(np.asarray(g1)).all()
    assert float(jnp.abs(g0).max()) > 0


def test_sample_topics_hard_draws_follow_theta():
    theta = jnp.asarray([[[0.7, 0.2, 0.1, 0.0]]], jnp.float32)  # [1, 1, 4]
    z = sample_topics(_key(1), theta, 4000, hard=True)
    assert z.shape == (4000, 1, 1, 4)
    z = np.asarray(z)
    np.testing.assert_allclose(z.sum(-1), 1.0, atol=1e-6)
    assert set(np.unique(np.round(z, 6))) <= {0.0, 1.0}
    np.testing.assert_allclose(z.mean((0, 1, 2)), [0.7, 0.2, 0.1, 0.0], atol=0.03)
    soft = np.asarray(sample_topics(_key(1), theta, 4000, temperature=0.5))
    np.testing.assert_allclose(soft.sum(-1), 1.0, atol=1e-5)
    assert (soft[..., 3] < 1e-6).all() and 0.0 < soft[..., 1].mean() < 1.0
    # same key: the relaxed sample's argmax is the hard draw
    np.testing.assert_array_equal(soft.argmax(-1), z.argmax(-1))


# ---------------------------------------------------------------------------------------------------
# total


def _outputs(seed=0):
    conf, t0, t1, j, v = _inputs(seed)
    f, fgt, fm = _fine_inputs(seed)
    return dict(
        conf_matrix=conf, prob_topics0=t0, prob_topics1=t1, expec_f=f, expec_f_gt=fgt, fine_mask=fm
    ), (j, v)


def test_total_loss_is_the_weighted_sum():
    out, (j, v) = _outputs()
    cfg = dataclasses.replace(LossConfig(), coarse_weight=0.5, topic_weight=2.0, fine_weight=3.0)
    loss, m = jax.jit(lambda o, g: total_loss(o, g, cfg))(out, _gt(j, v))
    lc = float(coarse_loss(out["conf_matrix"], j, v, cfg.focal_alpha))
    lt = float(topic_loss(out["prob_topics0"], out["prob_topics1"], j, v, cfg.focal_alpha, cfg.n_negatives))
    lf = float(fine_loss(out["expec_f"], out["expec_f_gt"], out["fine_mask"], cfg.fine_correct_thr)[0])
    np.testing.assert_allclose(float(loss), 0.5 * lc + 2.0 * lt + 3.0 * lf, rtol=1e-5)
    np.testing.assert_allclose(
        [float(m["loss_c"]), float(m["loss_t"]), float(m["loss_f"])], [lc, lt, lf], rtol=1e-5
    )
    assert int(m["n_gt"]) == v.sum() and float(m["loss"]) == float(loss)


def test_total_loss_pair_balance_reaches_coarse_and_topic_terms():
    out, (j, v) = _outputs()
    v = v.copy()
    v[0, 2:] = False  # unequal GT counts, so that 'pair' and 'match' differ
    cfg = dataclasses.replace(LossConfig(), balance="pair")
    _, m = jax.jit(lambda o, g: total_loss(o, g, cfg))(out, _gt(j, v))
    _, m_ref = jax.jit(lambda o, g: total_loss(o, g, LossConfig()))(out, _gt(j, v))
    lc = float(coarse_loss(out["conf_matrix"], j, v, cfg.focal_alpha, "pair"))
    lt = float(topic_loss(out["prob_topics0"], out["prob_topics1"], j, v, cfg.focal_alpha, cfg.n_negatives,
                          balance="pair"))
    np.testing.assert_allclose([float(m["loss_c"]), float(m["loss_t"])], [lc, lt], rtol=1e-5)
    assert abs(float(m["loss_c"]) - float(m_ref["loss_c"])) > 1e-4
    assert abs(float(m["loss_t"]) - float(m_ref["loss_t"])) > 1e-4
    assert float(m["loss_f"]) == float(m_ref["loss_f"])  # the fine term averages its slots either way
    with pytest.raises(ConfigError, match="loss.balance must be"):
        LossConfig(balance="pixel")


def test_total_loss_computes_fine_targets_from_slot_ids():
    # a real GT: translation (10, 6) on a 3 x 5 grid; slots at a few GT matches and one junk slot
    gt = homography_gt(np.array([[[1, 0, 10], [0, 1, 6], [0, 0, 1]]], np.float32), (3, 5), (3, 5))
    Lc = 15
    i = np.array([[1, 2, 6, 14]])
    jj = np.asarray(gt.j_ids)[0, i]
    jj[0, 3] = 0  # cell 14 has no trustworthy warp: masked out through gt.warp_valid
    f = np.zeros((1, 4, 3), np.float32)
    f[..., 2] = 0.5
    out = dict(
        conf_matrix=np.full((1, Lc, Lc), 0.5, np.float32),
        expec_f=f,
        b_ids=np.zeros((1, 4), np.int32),
        i_ids=i,
        j_ids=jj,
        fine_mask=np.ones((1, 4), bool),
    )
    loss, m = jax.jit(lambda o, g: total_loss(o, g, preset("small")))(out, gt)
    assert int(m["n_fine"]) == 3
    np.testing.assert_allclose(float(m["loss_f"]), 0.5**2 + 0.5**2, rtol=1e-5)  # targets (0.5, -0.5)
    assert float(m["loss_t"]) == 0.0  # no topic outputs given


@pytest.mark.parametrize("elbo", [0, 3])
def test_total_loss_without_any_gt_is_zero_with_finite_grads(elbo):
    out, (j, v) = _outputs()
    cfg = dataclasses.replace(LossConfig(), elbo_samples=elbo)
    if elbo:
        out["conf_matrix_samples"] = np.stack([out.pop("conf_matrix")] * elbo)
    fine_mask = np.zeros_like(out.pop("fine_mask"))
    floats = {k: jnp.asarray(x) for k, x in out.items()}

    def loss_of(valid):
        gt = _gt(j, valid)
        return jax.jit(jax.value_and_grad(lambda o: total_loss(o | {"fine_mask": fine_mask}, gt, cfg)[0]))(
            floats
        )

    val, grads = loss_of(np.zeros_like(v))
    assert float(val) == 0.0
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(grads))
    # one pair without GT, the other with: finite and positive
    some = v.copy()
    some[0] = False
    val, grads = loss_of(some)
    assert float(val) > 0 and all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(grads))
    key = "conf_matrix_samples" if elbo else "conf_matrix"
    g = grads[key] if elbo else grads[key][None]
    assert float(jnp.abs(g[:, 0]).max()) == 0.0 < float(jnp.abs(g).max())  # the pair without GT


def test_total_loss_elbo_needs_samples():
    out, (j, v) = _outputs()
    cfg = dataclasses.replace(LossConfig(), elbo_samples=2)
    with pytest.raises(KeyError, match="conf_matrix_samples"):
        total_loss(out, _gt(j, v), cfg)
    out["conf_matrix_samples"] = np.stack([out["conf_matrix"]] * 3)
    with pytest.raises(ValueError, match="elbo_samples=2"):
        total_loss(out, _gt(j, v), cfg)
    out["conf_matrix_samples"] = np.stack([out["conf_matrix"]] * 2)
    a, _ = total_loss(out, _gt(j, v), cfg)
    b, _ = total_loss(out, _gt(j, v), LossConfig())
    assert float(a) == pytest.approx(float(b), rel=1e-6)  # identical samples: the non-ELBO value


# ---------------------------------------------------------------------------------------------------
# sym_epi (TopicFM+)


def _rotation(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.deg2rad(deg)
    return np.eye(3) + np.sin(th) * A + (1 - np.cos(th)) * A @ A


def _two_views(n=40, seed=0):
    """Two cameras (different K, rotation + translation) and n exact correspondences (float64 pixels)."""
    rng = np.random.default_rng(seed)
    K0 = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    K1 = np.array([[450.0, 0, 300], [0, 460, 250], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation([0.1, 1.0, 0.05], 12), [-0.9, 0.1, 0.2]
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))
    x0 = X @ K0.T
    x1 = (X @ T[:3, :3].T + T[:3, 3]) @ K1.T
    return K0, K1, T, x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]


def test_fundamental_from_pose_matches_geometry_up_to_scale():
    K0, K1, T, _, _ = _two_views()
    got = np.asarray(fundamental_from_pose(K0[None], K1[None], T[None]))[0].astype(np.float64)
    want = geometry.fundamental_from_pose(T, K0, K1)
    want /= np.linalg.norm(want)
    np.testing.assert_allclose(np.linalg.norm(got), 1.0, rtol=1e-6)
    np.testing.assert_allclose(got * np.sign(np.sum(got * want)), want, atol=1e-6)


def test_symmetric_epipolar_sq_against_geometry_and_zero_on_exact_matches():
    K0, K1, T, p0, p1 = _two_views()
    F64 = geometry.fundamental_from_pose(T, K0, K1)
    F = fundamental_from_pose(K0[None], K1[None], T[None])
    exact, ok = symmetric_epipolar_sq(p0[None].astype(np.float32), p1[None].astype(np.float32), F)
    assert bool(np.all(ok)) and float(np.sqrt(np.asarray(exact)).max()) < 2e-3  # px, float32 rounding
    noisy = p1 + np.random.default_rng(1).normal(scale=3.0, size=p1.shape)
    got, ok = symmetric_epipolar_sq(p0[None].astype(np.float32), noisy[None].astype(np.float32), F)
    want = geometry.symmetric_epipolar_distance_sq(p0, noisy, F64)
    assert bool(np.all(ok))
    np.testing.assert_allclose(np.asarray(got)[0], want, rtol=1e-3, atol=1e-4)


def test_symmetric_transfer_sq_against_numpy():
    H = np.array([[0.9, 0.08, 12.0], [-0.05, 1.1, -7.0], [2e-4, -1e-4, 1.0]])
    rng = np.random.default_rng(2)
    p0 = rng.uniform(0, 300, (30, 2))
    p1 = geometry.apply_homography(H, p0) + rng.normal(scale=2.0, size=(30, 2))
    want = (np.sum((p1 - geometry.apply_homography(H, p0)) ** 2, 1)
            + np.sum((p0 - geometry.apply_homography(np.linalg.inv(H), p1)) ** 2, 1))
    got, ok = symmetric_transfer_sq(p0[None].astype(np.float32), p1[None].astype(np.float32), -3.0 * H[None])
    assert bool(np.all(ok))  # the sign and scale of H do not matter
    np.testing.assert_allclose(np.asarray(got)[0], want, rtol=1e-3, atol=1e-4)


def _stereo_F(f=400.0, cx=160.0, cy=120.0):
    """Rectified stereo (same K, baseline along x): epipolar lines are image rows in both images."""
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1.0
    return np.asarray(fundamental_from_pose(K[None], K[None], T[None]))


def test_sym_epi_loss_known_offsets_clamp_and_mask():
    """Rows as epipolar lines: a vertical offset dy of image1's keypoint gives d0 = d1 = |dy|, so
    e^2 = 2 dy^2 (the horizontal disparity is free); value min(e^2, clamp^2) / unit^2, mean over used slots."""
    F = _stereo_F()
    rng = np.random.default_rng(3)
    dy = np.array([0.0, 1.0, 3.0, 20.0, 5.0])
    p0 = rng.uniform(20, 300, (1, 5, 2)).astype(np.float32)
    p1 = p0 + np.stack([rng.uniform(-30, 0, 5), dy], -1)[None].astype(np.float32)
    mask = np.array([[True, True, True, True, False]])
    p1[0, 4] = 1e6  # a masked-out slot holding junk
    clamp, unit = 16.0, 4.0
    loss, n = sym_epi_loss(p0, p1, mask, F, "F", clamp, unit)
    want = np.minimum(2 * dy[:4] ** 2, clamp**2) / unit**2  # slot 3: 800 px^2 > 256, clamped
    assert int(n) == 4
    np.testing.assert_allclose(float(loss), want.mean(), rtol=1e-4)
    g0, g1 = jax.grad(lambda a, b: sym_epi_loss(a, b, mask, F, "F", clamp, unit)[0], argnums=(0, 1))(p0, p1)
    g1 = np.asarray(g1)
    # d/dy1 of 2 (y1 - y0)^2 / unit^2 / 4 slots; no gradient beyond the clamp, none on the masked slot
    np.testing.assert_allclose(g1[0, :4, 1], [0.0, 4 * 1.0 / 16 / 4, 4 * 3.0 / 16 / 4, 0.0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(g0)[0, :4, 1], -g1[0, :4, 1], atol=1e-4)
    assert np.all(g1[0, 4] == 0) and np.all(np.asarray(g0)[0, 4] == 0)
    assert np.all(np.isfinite(g1)) and np.abs(g1[0, :4, 0]).max() < 1e-4  # along the line: free
    # homography: x1 = H x0 + delta with H a zoom s and a shift: e^2 = |delta|^2 (1 + 1 / s^2)
    s = 1.25
    H = np.array([[[s, 0, 7.0], [0, s, -3.0], [0, 0, 1]]], np.float32)
    delta = np.array([[0.0, 0.0], [1.0, 2.0], [-3.0, 0.5], [15.0, 0.0]])
    q1 = (p0[:, :4] * s + np.array([7.0, -3.0]) + delta).astype(np.float32)
    loss, n = sym_epi_loss(p0[:, :4], q1, np.ones((1, 4), bool), H, "H", clamp, unit)
    e2 = np.sum(delta**2, 1) * (1 + 1 / s**2)
    np.testing.assert_allclose(float(loss), np.mean(np.minimum(e2, clamp**2)) / unit**2, rtol=1e-4)
    assert int(n) == 4


def test_sym_epi_loss_degenerate_and_empty_are_zero_with_finite_grads():
    p = np.random.default_rng(4).uniform(0, 100, (2, 3, 2)).astype(np.float32)
    no_translation = np.asarray(fundamental_from_pose(np.eye(3)[None], np.eye(3)[None], np.eye(4)[None]))
    F = np.concatenate([no_translation, _stereo_F()])  # pair 0 has no epipolar geometry
    loss_grad = jax.value_and_grad(lambda a, m, F: sym_epi_loss(a, a + 1.0, m, F, "F")[0])
    for mask, Fm in ((np.ones((2, 3), bool), np.concatenate([no_translation] * 2)), (np.zeros((2, 3), bool), F)):
        val, g = loss_grad(p, mask, Fm)
        assert float(val) == 0.0 and np.all(np.isfinite(np.asarray(g)))
        assert int(sym_epi_loss(p, p + 1.0, mask, Fm, "F")[1]) == 0
    # pair 0 drops out (no F), pair 1 counts: d = 1 px per keypoint, e^2 = 2
    loss, n = sym_epi_loss(p, p + 1.0, np.ones((2, 3), bool), F, "F", 16.0, 4.0)
    assert int(n) == 3
    np.testing.assert_allclose(float(loss), 2.0 / 16.0, rtol=1e-4)
    with pytest.raises(ValueError, match="kind"):
        sym_epi_loss(p, p, np.ones((2, 3), bool), F, "E")


def test_fine_type_by_generation_and_explicit():
    assert fine_type_of(preset("plus_small")) == fine_type_of(preset("fast")) == "sym_epi"
    assert fine_type_of(preset("small")) == fine_type_of(LossConfig()) == "l2_with_std"
    assert fine_type_of(LossConfig(fine_type="sym_epi")) == "sym_epi"
    cfg = preset("plus")
    assert fine_type_of(cfg.replace(loss=dataclasses.replace(cfg.loss, fine_type="l2_with_std"))) == "l2_with_std"


def _plus_outputs():
    """Slots on a translation-by-(10, 6) homography GT on a 3 x 5 grid: cells 1, 2, 6 at their GT cells,
    cell 14 (no trustworthy warp) and cell 7 paired with a cell two columns off (not within the window)."""
    Ht = np.array([[1, 0, 10], [0, 1, 6], [0, 0, 1]], np.float32)
    gt = homography_gt(Ht[None], (3, 5), (3, 5))
    i = np.array([[1, 2, 6, 14, 7]])
    jj = np.asarray(gt.j_ids)[0, i].copy()
    jj[0, 3], jj[0, 4] = 0, np.asarray(gt.j_ids)[0, 7] + 2
    rng = np.random.default_rng(5)
    mk0 = (np.stack([i % 5, i // 5], -1) * 8 + rng.uniform(-3, 3, (1, 5, 2))).astype(np.float32)
    mk1 = (mk0 + np.array([10.0, 6.0]) + rng.uniform(-2, 2, (1, 5, 2))).astype(np.float32)
    out = dict(conf_matrix=np.full((1, 15, 15), 0.5, np.float32), b_ids=np.zeros((1, 5), np.int32), i_ids=i,
               j_ids=jj, fine_mask=np.ones((1, 5), bool), mkpts0_f=mk0, mkpts1_f=mk1)
    return out, gt, Ht


def test_total_loss_sym_epi_on_the_correct_slots():
    out, gt, Ht = _plus_outputs()
    cfg = preset("plus_small")
    loss, m = jax.jit(lambda o, g, h: total_loss(o, g, cfg, {"H_0to1": h}))(out, gt, Ht[None])
    d = out["mkpts1_f"][0, :3] - out["mkpts0_f"][0, :3] - np.array([10.0, 6.0])  # pure shift: both sides
    want = np.mean(np.minimum(2 * np.sum(d.astype(np.float64) ** 2, 1), 16.0**2)) / 4.0**2
    assert int(m["n_fine"]) == 3
    np.testing.assert_allclose(float(m["loss_f"]), want, rtol=1e-4)
    np.testing.assert_allclose(float(loss), float(m["loss_c"]) + float(m["loss_f"]), rtol=1e-6)  # no topics
    # a fundamental matrix instead: the rows of this shift are not epipolar lines, the value changes
    F = _stereo_F()
    _, mF = total_loss(out, gt, cfg, {"F_0to1": F})
    dF = geometry.symmetric_epipolar_distance_sq(out["mkpts0_f"][0, :3], out["mkpts1_f"][0, :3], F[0])
    np.testing.assert_allclose(float(mF["loss_f"]), np.mean(np.minimum(dF, 256.0)) / 16.0, rtol=1e-3)


def test_total_loss_fine_type_errors():
    out, gt, Ht = _plus_outputs()
    with pytest.raises(KeyError, match="geometry"):
        total_loss(out, gt, preset("plus_small"))
    with pytest.raises(ValueError, match="'l2_with_std' needs outputs\\['expec_f'\\]"):
        total_loss(out, gt, preset("small"), {"H_0to1": Ht[None]})
    aaai, (j, v) = _outputs()
    with pytest.raises(ValueError, match="'sym_epi' needs outputs\\['mkpts0_f'\\]"):
        total_loss(aaai, _gt(j, v), preset("plus_small"))
    # without any fine outputs the fine term is 0 for either type
    bare = {k: out[k] for k in ("conf_matrix",)}
    _, m = total_loss(bare, gt, preset("plus_small"))
    assert float(m["loss_f"]) == 0.0 and int(m["n_fine"]) == 0
