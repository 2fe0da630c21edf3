"""TopicFM+ (generation 'plus') model pieces: config and presets, the MLP-mixer fine network and the
dynamic fine matching against their formulas, the backbone's padding, full-attention masking, and the
training-only dropouts. Parity with the reference fixtures: tests/reference/test_topicfm_plus_parity.py."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax.config import (
    PLUS_ATTENTION_DROPOUT,
    PLUS_SEED_DROPOUT,
    ConfigError,
    ModelConfig,
    from_reference_config,
    preset,
)
from topicfm_jax.models.attention import full_attention
from topicfm_jax.models.backbone import FPN
from topicfm_jax.models.fine import MixerFineNet, dynamic_fine_matching, refine_both
from topicfm_jax.models.topic import TopicFormer
from topicfm_jax.variable_shapes import expected_shapes


def _plus_reference_config(**changes) -> dict:
    """A lowered TopicFM+ model config (the shape of shared/parity/v2/*/config.json), with `changes`
    as {"section.key": value} (None removes the key)."""
    d = {
        "backbone_type": "fpn", "resolution": [8, 2], "fine_window_size": 5, "fine_concat_coarse_feat": False,
        "fpn": {"initial_dim": 32, "block_dims": [32, 48, 64, 96]},
        "convnext": {"initial_dim": 128, "block_dims": [128, 192, 256, 384]},
        "coarse": {"d_model": 64, "d_ffn": 64, "nhead": 4, "layer_names": ["seed"] * 5, "attention": "linear",
                   "n_topics": 16, "n_samples": 4, "n_topic_transformers": 2},
        "match_coarse": {"thr": 0.01, "border_rm": 2, "num_coarse_matches": None, "train_coarse_percent": 0.2,
                         "train_pad_num_gt_min": 200, "sparse_spvs": True},
        "fine": {"d_model": 32, "d_ffn": 32, "nhead": 2, "layer_names": ["cross"], "attention": "linear",
                 "n_mlp_mixer_blocks": 2, "n_feats": 25},
        "loss": {"coarse_weight": 1.0, "focal_alpha": 0.25, "pos_weight": 1.0, "neg_weight": 1.0,
                 "fine_type": "sym_epi", "fine_weight": 1.0, "fine_correct_thr": 1.0},
    }
    for key, value in changes.items():
        *path, leaf = key.split(".")
        sect = d
        for p in path:
            sect = sect[p]
        if value is None:
            sect.pop(leaf, None)
        else:
            sect[leaf] = value
    return d


# -- config ------------------------------------------------------------------------------------


def test_from_reference_config_builds_topicfm_plus():
    cfg = from_reference_config({"model_config_lowered": _plus_reference_config()})
    assert cfg.generation == "plus" and cfg.plus
    assert cfg.coarse.n_topic_transformers == 2 and cfg.fine.n_mixer_blocks == 2
    assert (cfg.coarse.seed_dropout, cfg.coarse.attention_dropout) == (PLUS_SEED_DROPOUT, PLUS_ATTENTION_DROPOUT)
    # the detector is what 'sym_epi' builds; either it or the mixer keys tell the generation
    assert from_reference_config(_plus_reference_config(**{"fine.n_mlp_mixer_blocks": None,
                                                            "fine.n_feats": None})).plus
    assert from_reference_config(_plus_reference_config(**{"loss.fine_type": None})).plus
    assert from_reference_config(_plus_reference_config(**{"fine.n_mlp_mixer_blocks": 3})).fine.n_mixer_blocks == 3
    # an AAAI-23 config stays AAAI-23
    aaai = _plus_reference_config(**{"fine.n_mlp_mixer_blocks": None, "fine.n_feats": None,
                                     "loss.fine_type": "l2_with_std", "backbone_type": "FPN"})
    cfg = from_reference_config(aaai)
    assert cfg.generation == "aaai23" and cfg.coarse.seed_dropout == 0.0


@pytest.mark.parametrize("changes, key", [
    ({"loss.fine_type": "l2_with_std"}, "loss.fine_type"),
    ({"backbone_type": "convnext"}, "backbone_type"),
    ({"match_coarse.num_coarse_matches": 500}, "match_coarse.num_coarse_matches"),
    ({"fine.n_feats": 16}, "fine.n_feats"),
    ({"coarse.attention": "flash"}, "coarse.attention"),
    ({"coarse.layer_names": ["seed", "feat"]}, "coarse.layer_names"),
    ({"fine.n_mlp_mixer_blocks": 0}, "fine.n_mixer_blocks"),
])
def test_from_reference_config_names_the_unsupported_key(changes, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        from_reference_config(_plus_reference_config(**changes))


def test_presets_of_topicfm_plus():
    fast, plus = preset("fast"), preset("plus")
    assert fast.plus and plus.plus
    assert (fast.coarse.attention, fast.coarse.nhead, fast.coarse.n_samples, fast.coarse.n_topic_transformers) == (
        "full", 2, 0, 1)
    assert (plus.coarse.attention, plus.coarse.nhead, plus.coarse.n_samples, plus.coarse.n_topic_transformers) == (
        "linear", 8, 8, 2)
    assert preset("plus_indoor").coarse.n_samples == 5 and preset("plus_indoor").resize.size == 640
    assert preset("fast_indoor").coarse == fast.coarse and preset("fast_indoor").resize.size == 640
    for name in ("fast", "fast_indoor", "plus", "plus_indoor", "plus_small"):
        cfg = preset(name)
        assert ModelConfig.from_json(cfg.to_json()) == cfg
    assert ModelConfig.from_dict({}).generation == "aaai23"  # config.json files written before TopicFM+


def test_config_checks_the_plus_settings():
    with pytest.raises(ConfigError, match="generation"):
        ModelConfig(generation="v3")
    c = preset("outdoor").coarse
    with pytest.raises(ConfigError, match=r"coarse\.seed_dropout is a TopicFM\+ setting"):
        ModelConfig(coarse=dataclasses.replace(c, seed_dropout=0.1))
    with pytest.raises(ConfigError, match=r"coarse\.attention_dropout must lie in \[0, 1\)"):
        preset("fast").replace(coarse=dataclasses.replace(preset("fast").coarse, attention_dropout=1.0))


def test_plus_variables_carry_the_reference_names():
    """fast: 2 feat_aug layers, no topic_transformers; plus: 4; the fine_net mixer and detector."""
    for name, n_aug in (("fast", 2), ("plus", 4)):
        keys = {"/".join(k) for k in expected_shapes(preset(name))}
        assert sum(k.startswith("params/coarse_net/feat_aug_") and k.endswith("q_proj/kernel") for k in keys) == n_aug
        assert not any("loftr" in k or "topic_transformers" in k for k in keys)
        assert "params/backbone/layer0/conv/kernel" in keys and "batch_stats/backbone/layer0/norm/var" in keys
        assert "params/backbone/norm_outlayer3/scale" in keys and "params/backbone/norm_outlayer1/bias" in keys
        assert "params/fine_net/encoder_layers_1/mlp1_0/kernel" in keys
        assert "params/fine_net/detector_1/kernel" in keys
    shapes = expected_shapes(preset("fast"))
    assert shapes[("params", "fine_net", "encoder_layers_0", "mlp1_0", "kernel")] == (50, 50)
    assert shapes[("params", "fine_net", "detector_0", "mlp1_0", "kernel")] == (25, 25)


# -- fine network and fine matching against their formulas --------------------------------------


def _gelu(x):
    return 0.5 * x * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))


def _ln(x, p, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _mixer(x, p):
    def mlp(h, a, b):
        return _gelu(h @ a["kernel"] + a["bias"]) @ b["kernel"] + b["bias"]

    x = x + _ln(np.swapaxes(mlp(np.swapaxes(x, -1, -2), p["mlp1_0"], p["mlp1_2"]), -1, -2), p["norm1"])
    return x + _ln(mlp(x, p["mlp2_0"], p["mlp2_2"]), p["norm2"])


@pytest.mark.slow
def test_mixer_fine_net_is_the_formula():
    rng = np.random.default_rng(0)
    n, ww, c = 6, 25, 16
    f0, f1 = (rng.normal(size=(n, ww, c)).astype(np.float32) for _ in range(2))
    net = MixerFineNet(5, c, n_blocks=2)
    params = net.init(jax.random.PRNGKey(1), f0, f1)["params"]
    # non-trivial norms and biases
    params = jax.tree.map(lambda a: np.asarray(a) + rng.normal(scale=0.1, size=a.shape).astype(np.float32), params)
    o0, o1, score = (np.asarray(a) for a in net.apply({"params": params}, f0, f1))
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    x = np.concatenate([f0, f1], axis=1).astype(np.float64)
    for k in ("encoder_layers_0", "encoder_layers_1"):
        x = _mixer(x, p[k])
    r0, r1 = x[:, :ww], x[:, ww:]
    rs = (_mixer(r0, p["detector_0"]) @ p["detector_1"]["kernel"] + p["detector_1"]["bias"])[..., 0]
    for ours, ref in ((o0, r0), (o1, r1), (score, rs)):
        np.testing.assert_allclose(ours, ref, rtol=2e-5, atol=2e-5)


def test_dynamic_fine_matching_is_the_formula():
    rng = np.random.default_rng(1)
    n, c = 7, 8
    o0, o1 = (rng.normal(size=(n, 25, c)).astype(np.float32) for _ in range(2))
    score = rng.normal(scale=0.3, size=(n, 25)).astype(np.float32)
    fm = {k: np.asarray(v) for k, v in dynamic_fine_matching(o0, o1, score).items()}

    def softmax(z):
        e = np.exp(z - z.max(-1, keepdims=True))
        return e / e.sum(-1, keepdims=True)

    lin = np.linspace(-1, 1, 5)
    gx, gy = np.tile(lin, 5), np.repeat(lin, 5)  # row-major taps: x varies fastest
    h0 = softmax(score.astype(np.float64) / 0.1)
    f = (h0[..., None] * o0).sum(1)
    h1 = softmax(np.einsum("nc,nrc->nr", f, o1) / math.sqrt(c))
    np.testing.assert_allclose(fm["coords0"], np.stack([h0 @ gx, h0 @ gy], -1), atol=1e-5)
    np.testing.assert_allclose(fm["coords1"], np.stack([h1 @ gx, h1 @ gy], -1), atol=1e-5)
    np.testing.assert_allclose(fm["fine_conf"], h1.max(-1), rtol=1e-5)
    mk0, mk1 = rng.uniform(0, 300, (n, 2)), rng.uniform(0, 300, (n, 2))
    coarse = rng.uniform(0.2, 1.0, n)
    r0, r1, mconf = (np.asarray(a) for a in refine_both(mk0, mk1, coarse, fm, 5, 2.0))
    np.testing.assert_allclose(r0, mk0 + fm["coords0"] * 2 * 2.0, rtol=1e-6)  # (W // 2) * scale = 4 px
    np.testing.assert_allclose(r1, mk1 + fm["coords1"] * 4.0, rtol=1e-6)
    np.testing.assert_allclose(mconf, fm["fine_conf"] * coarse, rtol=1e-6)


# -- attention masking, backbone padding, dropout ---------------------------------------------------


def test_full_attention_masked_fill_as_the_reference():
    """fill -1e9: real queries as with the mask left out; a padded query gets the mean of all values."""
    rng = np.random.default_rng(2)
    q, k, v = (rng.normal(size=(1, n, 2, 4)).astype(np.float32) for n in (6, 9, 9))
    qm = np.array([[1, 1, 1, 1, 0, 0]], bool)
    km = np.array([[1, 1, 1, 1, 1, 1, 1, 0, 0]], bool)
    plain = np.asarray(full_attention(q, k, v, qm, km))
    filled = np.asarray(full_attention(q, k, v, qm, km, fill=-1e9))
    np.testing.assert_array_equal(filled[:, :4], plain[:, :4])
    np.testing.assert_allclose(filled[0, 4:], np.broadcast_to(v[0].mean(0), (2, 2, 4)), rtol=1e-6)
    assert np.all(plain[:, 4:] == 0)  # the AAAI-23 form: zero message


@pytest.mark.slow
def test_plus_backbone_ignores_padding_when_told():
    cfg = preset("plus_small")
    fpn = FPN(cfg.backbone.initial_dim, cfg.backbone.block_dims, plus=True)
    img = np.random.default_rng(3).uniform(size=(1, 32, 48, 1)).astype(np.float32)
    padded = np.zeros((1, 64, 64, 1), np.float32)
    padded[:, :32, :48] = img
    v = jax.jit(fpn.init)(jax.random.PRNGKey(0), jnp.asarray(img))
    v = {"params": jax.tree.map(lambda a: a + 0.1, v["params"]), "batch_stats": v["batch_stats"]}  # LN bias != 0
    c_alone, f_alone = jax.jit(fpn.apply)(v, jnp.asarray(img))
    c_pad, f_pad = jax.jit(fpn.apply, static_argnums=2)(v, jnp.asarray(padded), False, jnp.asarray([[32, 48]]))
    for pad, alone in ((c_pad[:, :4, :6], c_alone), (f_pad[:, :16, :24], f_alone)):
        # float32 summation order: the padded map's convs block differently (1.8e-5 of the max on an AMD
        # EPYC, under 1e-5 on the earlier machines); padding that leaks in is off by ~0.5 of it
        assert np.abs(np.asarray(pad) - alone).max() <= 1e-4 * np.abs(alone).max()
    # the output LayerNorms would turn the padding into their bias: it is zeroed again, as the unfold pads
    assert np.all(np.asarray(c_pad)[:, 4:] == 0) and np.all(np.asarray(f_pad)[:, :, 24:] == 0)


def _topicformer(n_samples: int, attention: str, **rates):
    c = dataclasses.replace(preset("plus_small").coarse, n_samples=n_samples, attention=attention, **rates)
    return TopicFormer(c, plus=True)


@pytest.mark.slow
@pytest.mark.parametrize("n_samples, attention", [(0, "full"), (4, "linear")])
def test_dropout_acts_in_training_only(n_samples, attention):
    rng = np.random.default_rng(4)
    f0 = jnp.asarray(rng.normal(size=(1, 48, 64)).astype(np.float32))
    f1 = jnp.asarray(rng.normal(size=(1, 40, 64)).astype(np.float32))
    tf = _topicformer(n_samples, attention)
    assert tf.cfg.seed_dropout > 0 and tf.cfg.attention_dropout > 0
    v = jax.jit(tf.init)(jax.random.PRNGKey(0), f0, f1)
    run = jax.jit(lambda r: tf.apply(v, f0, f1, rng=r)["feat0"])
    evaluate = jax.jit(lambda: tf.apply(v, f0, f1)["feat0"])
    eval0 = np.asarray(evaluate())
    np.testing.assert_array_equal(np.asarray(evaluate()), eval0)  # eval: deterministic
    a, b = np.asarray(run(jax.random.PRNGKey(1))), np.asarray(run(jax.random.PRNGKey(2)))
    np.testing.assert_array_equal(np.asarray(run(jax.random.PRNGKey(1))), a)  # a key gives one draw
    assert np.abs(a - b).max() > 1e-4 and np.abs(a - eval0).max() > 1e-4
    if n_samples == 0:  # without dropout the training rng changes nothing (no topics are sampled)
        off = _topicformer(0, attention, seed_dropout=0.0, attention_dropout=0.0)
        got = jax.jit(lambda r: off.apply(v, f0, f1, rng=r)["feat0"])(jax.random.PRNGKey(1))
        np.testing.assert_allclose(np.asarray(got), eval0, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_forward_train_outputs_for_the_plus_fine_loss():
    """TopicFM+ training: no topic mask in the conf matrix, refined keypoints of both images and the
    fine logits per slot, no AAAI-23 expec_f."""
    from topicfm_jax.models.topicfm import TopicFM, init_variables
    from topicfm_jax.supervision import homography_gt

    cfg = preset("plus_small")
    v = init_variables(cfg, jax.random.PRNGKey(0), (64, 64))
    img = jnp.asarray(np.random.default_rng(5).uniform(size=(1, 64, 64, 1)).astype(np.float32))
    gt = homography_gt(jnp.eye(3)[None], (8, 8), (8, 8))
    out, _ = jax.jit(lambda v, a, b, r: TopicFM(cfg).apply(v, a, b, None, None, r, gt, method=TopicFM.forward_train,
                                                           mutable=["batch_stats"]))(v, img, img[:, ::-1],
                                                                                     jax.random.PRNGKey(1))
    M = out["i_ids"].shape[1]
    assert "expec_f" not in out
    for k in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f", "coords0", "coords1"):
        assert out[k].shape == (1, M, 2), k
    assert out["score_map0"].shape == out["logits1"].shape == (1, M, 25) and out["fine_conf"].shape == (1, M)
    conf = np.asarray(out["conf_matrix"])[0]
    t0, t1 = (np.asarray(out[f"prob_topics{k}"])[0].argmax(-1) for k in (0, 1))
    # no topic mask: pairs of cells with different topics keep their confidence (AAAI-23 training zeroes them)
    assert (conf[t0[:, None] != t1[None, :]] > 1e-6).any()
    d = np.abs(np.asarray(out["mkpts0_f"] - out["mkpts0_c"])).max()
    assert 0 < d <= 4.0  # refined within the window: (W // 2) * 2 px


@pytest.mark.slow
def test_fast_topicformer_ignores_padding():
    """TopicFM-fast (full attention, features cross-attending to the seeds) on a padded pair with masks gives
    the unpadded pair's topics and features on the real cells."""
    from topicfm_jax.inference.network import match
    from topicfm_jax.models.topicfm import init_variables

    base = preset("plus_small")
    cfg = base.replace(coarse=dataclasses.replace(base.coarse, attention="full", n_samples=0, n_topic_transformers=1))
    v = init_variables(cfg, jax.random.PRNGKey(2))
    rng = np.random.default_rng(6)
    a, b = (rng.uniform(size=(64, 96)).astype(np.float32) for _ in range(2))
    pa, pb = np.zeros((96, 128), np.float32), np.zeros((96, 128), np.float32)
    pa[:64, :96], pb[:64, :96] = a, b
    m = np.zeros((1, 12, 16), bool)
    m[:, :8, :12] = True
    _, alone = match(v, cfg, a, b, return_intermediates=True)
    _, padded = match(v, cfg, pa, pb, m, m, return_intermediates=True, mask_backbone=True)
    real = (np.arange(8)[:, None] * 16 + np.arange(12)[None]).ravel()
    for k in ("prob_topics0", "prob_topics1", "topic_feat_c0", "topic_feat_c1"):
        ref = alone[k][0]
        assert np.abs(padded[k][0][real] - ref).max() <= 1e-5 * np.abs(ref).max(), k
    np.testing.assert_allclose(padded["theta"], alone["theta"], rtol=1e-4)
    np.testing.assert_allclose(padded["seeds_out"], alone["seeds_out"], rtol=1e-4, atol=1e-5)
