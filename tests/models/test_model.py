"""Model pieces: upsampling, topic-restricted attention, backbone padding, jit compile count."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import require_torch

from topicfm_jax.config import preset
from topicfm_jax.inference.network import compile_count, match
from topicfm_jax.models.attention import linear_attention
from topicfm_jax.models.backbone import FPN, upsample2x_align_corners
from topicfm_jax.models.topic import segmented_linear_attention
from topicfm_jax.models.topicfm import init_variables


def test_upsample_matches_torch_align_corners():
    require_torch()
    import torch

    x = np.random.default_rng(0).normal(size=(2, 5, 7, 3)).astype(np.float32)
    ours = np.asarray(upsample2x_align_corners(jnp.asarray(x)))
    ref = torch.nn.functional.interpolate(torch.from_numpy(x).permute(0, 3, 1, 2), scale_factor=2.0,
                                          mode="bilinear", align_corners=True).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    # and it is not what jax.image.resize does (half-pixel centres)
    other = np.asarray(jax.image.resize(jnp.asarray(x), (2, 10, 14, 3), "bilinear"))
    assert np.abs(other - ref).max() > 1e-2


def test_gelu_is_the_exact_erf_form():
    """backbone.gelu is x/2 (1 + erf(x / sqrt 2)) to float32 accuracy, not the tanh approximation."""
    import math

    from topicfm_jax.models.backbone import gelu

    x = np.linspace(-10, 10, 4001).astype(np.float32)
    ref = np.array([0.5 * v * (1 + math.erf(v / math.sqrt(2))) for v in x.astype(np.float64)])
    got = np.asarray(gelu(jnp.asarray(x))).astype(np.float64)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=2e-6)
    tanh = np.asarray(jax.nn.gelu(jnp.asarray(x), approximate=True))
    assert np.abs(tanh - ref).max() > 1e-4  # the tolerance above tells the two apart


@pytest.mark.slow
def test_upsample_with_real_extent_equals_upsampling_the_crop():
    x = np.random.default_rng(1).normal(size=(1, 6, 8, 2)).astype(np.float32)
    crop = x[:, :4, :5]
    full = upsample2x_align_corners(jnp.asarray(x), jnp.asarray([[4, 5]]))
    alone = upsample2x_align_corners(jnp.asarray(crop))
    np.testing.assert_allclose(np.asarray(full)[:, :8, :10], np.asarray(alone), atol=1e-6)
    assert np.all(np.asarray(full)[:, 8:] == 0) and np.all(np.asarray(full)[:, :, 10:] == 0)


@pytest.mark.slow
@pytest.mark.parametrize("chunked", [True, False])
@pytest.mark.parametrize("L, S", [(40, 33), (1100, 1030)])  # the second: several padded token chunks
def test_segmented_attention_equals_gathered_per_topic(L, S, chunked):
    """One pass with per-topic sums == the reference's loop over gathered topic sets."""
    rng = np.random.default_rng(2)
    H, D, K = 2, 4, 3
    q = rng.normal(size=(1, L, H, D)).astype(np.float32)
    k = rng.normal(size=(1, S, H, D)).astype(np.float32)
    v = rng.normal(size=(1, S, H, D)).astype(np.float32)
    tq = rng.integers(0, K + 1, size=L)  # K means "no selected topic"
    tk = rng.integers(0, K + 1, size=S)
    sq = np.eye(K + 1, dtype=np.float32)[tq][:, :K][None]
    sk = np.eye(K + 1, dtype=np.float32)[tk][:, :K][None]
    ours = np.asarray(segmented_linear_attention(q, k, v, sq, sk, chunked))[0]
    for t in range(K):
        qi, ki = np.nonzero(tq == t)[0], np.nonzero(tk == t)[0]
        ref = np.asarray(linear_attention(q[:, qi], k[:, ki], v[:, ki]))[0]
        np.testing.assert_allclose(ours[qi], ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(ours[tq == K], 0.0)


@pytest.mark.parametrize("L,S,D", [(25, 25, 32), (7, 9, 32), (60, 80, 8)])
def test_linear_attention_matches_the_formula(L, S, D):
    """Both forms (short windows: (Q K^T) V; otherwise Q (K^T V)) equal the float64 formula, masks included."""
    rng = np.random.default_rng(L)
    B, H = 2, 3
    q, k, v = (rng.normal(size=(B, n, H, D)).astype(np.float32) for n in (L, S, S))
    qm = rng.uniform(size=(B, L)) > 0.2
    km = rng.uniform(size=(B, S)) > 0.3
    ours = np.asarray(linear_attention(*map(jnp.asarray, (q, k, v, qm, km))))
    phi = lambda x: np.where(x > 0, x + 1.0, np.exp(np.minimum(x, 0.0)))  # noqa: E731
    Q = phi(q.astype(np.float64)) * qm[:, :, None, None]
    K = phi(k.astype(np.float64)) * km[:, :, None, None]
    V = v.astype(np.float64) * km[:, :, None, None]
    num = np.einsum("blhd,bshd,bshv->blhv", Q, K, V)
    den = np.einsum("blhd,bshd->blh", Q, K) + 1e-6
    np.testing.assert_allclose(ours, num / den[..., None], rtol=2e-5, atol=1e-6)
    assert (2 * L * S <= D * (L + S)) == (L * S < 1000)  # the cases cover both forms


@pytest.fixture(scope="module")
def small():
    cfg = preset("small")
    return cfg, init_variables(cfg, jax.random.PRNGKey(3))


@pytest.mark.slow
def test_backbone_ignores_padding_when_told(small):
    cfg, v = small
    img = np.random.default_rng(4).uniform(size=(1, 96, 128, 1)).astype(np.float32)
    padded = np.zeros((1, 160, 192, 1), np.float32)
    padded[:, :96, :128] = img
    fpn = FPN(cfg.backbone.initial_dim, cfg.backbone.block_dims)
    bb = {"params": v["params"]["backbone"], "batch_stats": v["batch_stats"]["backbone"]}
    c_alone, f_alone = fpn.apply(bb, jnp.asarray(img))
    c_pad, f_pad = fpn.apply(bb, jnp.asarray(padded), False, jnp.asarray([[96, 128]]))
    np.testing.assert_allclose(np.asarray(c_pad)[:, :12, :16], np.asarray(c_alone), atol=2e-5)
    np.testing.assert_allclose(np.asarray(f_pad)[:, :48, :64], np.asarray(f_alone), atol=2e-5)
    c_ref, _ = fpn.apply(bb, jnp.asarray(padded))  # the reference lets the padding leak in
    assert np.abs(np.asarray(c_ref)[:, :12, :16] - np.asarray(c_alone)).max() > 1e-3


@pytest.mark.slow
def test_match_compiles_once_per_shape(small):
    cfg, v = small
    rng = np.random.default_rng(5)
    a = rng.uniform(size=(1, 96, 128)).astype(np.float32)
    n0 = compile_count()
    r1 = match(v, cfg, a, a[:, ::-1].copy())
    r2 = match(v, cfg, rng.uniform(size=(1, 96, 128)).astype(np.float32), a)
    assert compile_count() == n0 + 1
    assert r1.keypoints0.shape == (1, 192, 2) and r1.valid.dtype == jnp.bool_
    assert r2.confidence.shape == (1, 192)
    match(v, cfg, a[:, :, :112].copy(), a)  # another shape: one more compilation
    assert compile_count() == n0 + 2


@pytest.mark.slow
def test_input_layouts_agree(small):
    cfg, v = small
    a = np.random.default_rng(6).uniform(size=(64, 80)).astype(np.float32)
    b = np.roll(a, 8, axis=1)
    r_hw = match(v, cfg, a, b)
    r_b1hw = match(v, cfg, a[None, None], b[None, None])
    np.testing.assert_array_equal(np.asarray(r_hw.confidence), np.asarray(r_b1hw.confidence))
    with pytest.raises(ValueError, match="multiples of 16"):
        match(v, cfg, a[:60], b)


@pytest.mark.slow
def test_zeroed_topic_quirk_and_its_opt_in_fix(small):
    """A selected topic present in one image only: the reference zeroes those features."""
    cfg, v = small
    from topicfm_jax.models.topic import TopicFormer

    rng = np.random.default_rng(7)
    c = cfg.coarse
    seeds = v["params"]["loftr_coarse"]["seed_tokens"]
    # Features that are exactly seed directions: image0 uses topics 0..1, image1 topics 0..2.
    f0 = np.asarray(seeds)[rng.integers(0, 2, 30)] * 5
    f1 = np.asarray(seeds)[rng.integers(0, 3, 30)] * 5
    tf = TopicFormer(dataclasses.replace(c, n_samples=c.n_topics))  # select every topic
    p = {"params": v["params"]["loftr_coarse"]}
    out = tf.apply(p, jnp.asarray(f0[None]), jnp.asarray(f1[None]))
    a0, a1 = np.asarray(out["topic_assign0"][0]), np.asarray(out["topic_assign1"][0])
    only1 = ~np.isin(a1, a0)
    assert only1.any(), "test setup: some image1 topic must be absent from image0"
    np.testing.assert_array_equal(np.asarray(out["feat1"][0])[only1], 0.0)
    fixed = TopicFormer(dataclasses.replace(c, n_samples=c.n_topics), fix_zeroed_topic_features=True)
    out2 = fixed.apply(p, jnp.asarray(f0[None]), jnp.asarray(f1[None]))
    np.testing.assert_allclose(np.asarray(out2["feat1"][0])[only1], f1[only1], rtol=1e-6)


@pytest.mark.slow
def test_fine_on_valid_slots_equals_the_full_fine_stage(small):
    """The bucketed fine stage (only the leading valid slots) equals running it on every slot."""
    from topicfm_jax.models.coarse import CoarseMatches
    from topicfm_jax.models.topicfm import TopicFM, fine_sizes

    cfg, v = small
    rng = np.random.default_rng(8)
    f0 = jnp.asarray(rng.normal(size=(1, 64, 80, 32)).astype(np.float32))
    f1 = jnp.asarray(rng.normal(size=(1, 64, 80, 32)).astype(np.float32))
    M = 320
    assert fine_sizes(M) == [256, 320]
    i_ids = jnp.asarray(rng.integers(0, 320, (1, M)), jnp.int32)
    j_ids = jnp.asarray(rng.integers(0, 320, (1, M)), jnp.int32)
    model = TopicFM(cfg)
    full = model.apply(v, f0, f1, i_ids, j_ids, (16, 20), (16, 20), method=TopicFM.fine_stage)
    for n_valid in (100, 300):
        valid = jnp.arange(M)[None] < n_valid
        z = jnp.zeros((1, M), jnp.float32)
        cm = CoarseMatches(i_ids, j_ids, z, valid, z[..., None], z[..., None])
        got = model.apply(v, f0, f1, cm, (16, 20), (16, 20), method=TopicFM.fine_on_valid)
        assert got.keys() == full.keys()
        for k in full:
            np.testing.assert_allclose(np.asarray(got[k])[:, :n_valid], np.asarray(full[k])[:, :n_valid], rtol=1e-5,
                                       atol=1e-6, err_msg=k)
        if n_valid == 100:  # slots past the executed branch are zero
            assert np.all(np.asarray(got["expec_f"])[:, 256:] == 0)


@pytest.mark.slow
def test_fine_in_chunks_equals_one_pass(small):
    """The fine transformer over cache-sized chunks of slots gives the one-pass result (B = 2, M not a multiple)."""
    from topicfm_jax.models.topicfm import TopicFM

    cfg, v = small
    rng = np.random.default_rng(9)
    f0 = jnp.asarray(rng.normal(size=(2, 64, 80, 32)).astype(np.float32))
    f1 = jnp.asarray(rng.normal(size=(2, 64, 80, 32)).astype(np.float32))
    i_ids = jnp.asarray(rng.integers(0, 320, (2, 150)), jnp.int32)
    j_ids = jnp.asarray(rng.integers(0, 320, (2, 150)), jnp.int32)

    def run(chunk):
        c = dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine, chunk=chunk))
        return TopicFM(c).apply(v, f0, f1, i_ids, j_ids, (16, 20), (16, 20), method=TopicFM.fine)

    one, chunked = run(0), run(64)  # 300 rows: 5 chunks, the last one padded
    for a, b in zip(chunked, one, strict=True):  # GEMM blocking differs: float32 rounding only
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


# rows_per_block 50: four row blocks, the last one padded; keep_sim: t kept between the passes or computed
# twice; col_tile 45: the 192 columns in 5 tiles of 39, 3 of them filler; masked: padding in both images or none
@pytest.mark.parametrize("rows_per_block,keep_sim,col_tile,masked", [
    (None, None, None, True), (50, True, None, True), (50, False, None, True), (50, True, 45, True),
    (None, None, 45, False)])
@pytest.mark.slow
def test_coarse_matches_equal_the_two_softmax_route(rows_per_block, keep_sim, col_tile, masked, monkeypatch):
    """coarse_matches (log domain, no [L, S] confidences) finds the matches of match_buffer(dual_softmax)."""
    from topicfm_jax.models import coarse
    from topicfm_jax.models.coarse import coarse_matches, dual_softmax, match_buffer

    if col_tile is not None:
        monkeypatch.setattr(coarse, "COL_TILE", col_tile)

    rng = np.random.default_rng(10)
    h, w, C = 12, 16, 32
    f0 = rng.normal(size=(2, h * w, C)).astype(np.float32)
    f1 = np.stack([f0[b, rng.permutation(h * w)] for b in range(2)]) + 0.7 * rng.normal(size=f0.shape)
    f0, f1 = jnp.asarray(f0 * 2.0), jnp.asarray(f1.astype(np.float32) * 2.0)
    m0 = np.ones((2, h, w), bool)
    m0[1, 9:] = False  # padding at the bottom of image 0 of the second pair
    m1 = np.ones((2, h, w), bool)
    m1[0, :, 13:] = False  # and at the right of image 1 of the first pair
    m0, m1 = (jnp.asarray(m0), jnp.asarray(m1)) if masked else (None, None)
    conf = dual_softmax(f0, f1, *((m0.reshape(2, -1), m1.reshape(2, -1)) if masked else (None, None)))
    ref = match_buffer(conf, (h, w), (h, w), 8.0, 0.2, 2, None, m0, m1)
    got = coarse_matches(f0, f1, (h, w), (h, w), 8.0, 0.2, 2, None, m0, m1, rows_per_block, keep_sim)
    assert int(ref.valid.sum()) > 20, "test setup: the planted matches must pass the threshold"
    for b in range(2):
        r = {int(i): (int(j), float(c)) for i, j, c, ok in zip(ref.i_ids[b], ref.j_ids[b], ref.confidence[b],
                                                               ref.valid[b]) if ok}
        g = {int(i): (int(j), float(c)) for i, j, c, ok in zip(got.i_ids[b], got.j_ids[b], got.confidence[b],
                                                               got.valid[b]) if ok}
        assert r.keys() == g.keys()
        assert all(r[i][0] == g[i][0] for i in r)
        np.testing.assert_allclose([g[i][1] for i in r], [r[i][1] for i in r], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(got.confidence) > 0, np.asarray(got.valid))


@pytest.mark.slow
def test_pairs_per_pass_gives_the_one_pass_result(small):
    """The network over one pair at a time (lax.map, padded for B = 3) equals one pass over the batch."""
    from skimage import data

    cfg, v = small
    cam = data.camera().astype(np.float32) / 255
    im0 = np.stack([cam[100 + 40 * b:164 + 40 * b, 100:180] for b in range(3)])
    im1 = np.stack([cam[104 + 40 * b:168 + 40 * b, 96:176] for b in range(3)])
    # thr 0 and no border: every mutual nearest neighbour is a match (random weights are not confident)
    m = dataclasses.replace(cfg.match, thr=0.0, border_rm=0)

    def run(n):
        return match(v, dataclasses.replace(cfg, pairs_per_pass=n, match=m), im0, im1)

    one, each = run(0), run(1)
    assert int(one.valid.sum()) > 5, "test setup: matches expected"
    ok = np.asarray(one.valid)
    np.testing.assert_array_equal(np.asarray(each.valid), ok)
    for k in ("i_ids", "j_ids"):
        np.testing.assert_array_equal(np.asarray(getattr(each, k))[ok], np.asarray(getattr(one, k))[ok], err_msg=k)
    for k in ("topic_map0", "topic_map1", "covisible_topics"):
        np.testing.assert_array_equal(np.asarray(getattr(each, k)), np.asarray(getattr(one, k)), err_msg=k)
    np.testing.assert_allclose(np.asarray(each.keypoints1)[ok], np.asarray(one.keypoints1)[ok], atol=1e-3)
    np.testing.assert_allclose(np.asarray(each.confidence), np.asarray(one.confidence), rtol=1e-4, atol=1e-6)


def test_chunks_round_trip():
    """to_chunks pads the axis and leads with the chunk index; from_chunks joins and cuts it back."""
    from topicfm_jax.utils.chunks import even_chunk_size, from_chunks, to_chunks

    x = jnp.arange(2 * 7 * 3).reshape(2, 7, 3)
    c = to_chunks(x, 3, axis=1)
    assert c.shape == (3, 2, 3, 3)
    np.testing.assert_array_equal(c[1], x[:, 3:6])
    np.testing.assert_array_equal(c[2, :, 1:], 0)  # the padding
    np.testing.assert_array_equal(to_chunks(x, 3, axis=1, mode="edge")[2, :, 1], x[:, 6])
    np.testing.assert_array_equal(from_chunks(c, 7, axis=1), x)
    assert [even_chunk_size(n, 512) for n in (40, 512, 513, 4800)] == [40, 512, 257, 480]
