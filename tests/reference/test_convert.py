"""Converter: the name table both ways, strictness, and clear errors."""

import numpy as np
import pytest
from conftest import require_shared, require_torch
from flax import traverse_util

from topicfm_jax.config import preset
from topicfm_jax.models.topicfm import init_variables
from topicfm_jax.reference.convert import (
    WeightsError,
    convert_state_dict,
    load_reference_weights,
    read_state_dict,
    to_reference_state_dict,
)


@pytest.fixture(scope="module")
def small():
    cfg = preset("small")
    return cfg, init_variables(cfg)


def test_round_trip_random_variables(small):
    cfg, v = small
    sd = to_reference_state_dict(v)
    assert "backbone.layer1.0.conv.weight" in sd and sd["backbone.conv1.weight"].shape == (32, 1, 7, 7)
    assert "loftr_coarse.topic_transformers.1.mlp.2.weight" in sd
    assert sd["loftr_fine.layers.0.mlp.0.weight"].shape == (64, 64)
    assert "backbone.layer3_outconv2.1.weight" in sd and "backbone.layer3_outconv2.0.bn.running_var" in sd
    back = convert_state_dict(sd, cfg)
    a, b = traverse_util.flatten_dict(v), traverse_util.flatten_dict(back)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), b[k], err_msg=str(k))


def test_reference_key_names_match_fixture(small):
    """Our inverse table produces exactly the reference's 157 names."""
    cfg, v = small
    ref = read_state_dict(require_shared("parity", "outdoor_small", "weights_fp16.npz"))
    assert set(to_reference_state_dict(v)) == set(ref)


def test_missing_key(small):
    cfg, v = small
    sd = to_reference_state_dict(v)
    del sd["loftr_coarse.layers.2.norm1.bias"]
    with pytest.raises(WeightsError, match=r"not in the weights: .*loftr_coarse/layers_2/norm1/bias"):
        convert_state_dict(sd, cfg)


def test_unexpected_key(small):
    cfg, v = small
    sd = to_reference_state_dict(v)
    sd["loftr_coarse.extra_head.weight"] = np.zeros((3, 3), np.float32)
    with pytest.raises(WeightsError, match=r"unexpected keys .*loftr_coarse.extra_head.weight"):
        convert_state_dict(sd, cfg)


def test_wrong_shape(small):
    cfg, v = small
    sd = to_reference_state_dict(v)
    sd["loftr_fine.layers.1.q_proj.weight"] = np.zeros((32, 31), np.float32)
    with pytest.raises(WeightsError, match=r"loftr_fine.layers.1.q_proj.weight: weights \(32, 31\)"):
        convert_state_dict(sd, cfg)


def test_config_mismatch_names_the_field(small):
    cfg, v = small
    sd = to_reference_state_dict(v)
    wrong = cfg.replace(coarse=cfg.coarse.__class__(**{**cfg.coarse.__dict__, "n_topics": 100}))
    with pytest.raises(WeightsError, match=r"coarse.n_topics: config says 100, weights have 16"):
        convert_state_dict(sd, wrong)
    with pytest.raises(WeightsError, match=r"backbone.block_dims: config says \(128, 192, 256, 384\)"):
        convert_state_dict(sd, preset("outdoor"))


def test_npz_file_and_prefix_and_num_batches_tracked(tmp_path, small):
    cfg, v = small
    sd = {"matcher." + k: a for k, a in to_reference_state_dict(v).items()}
    sd["matcher.backbone.bn1.num_batches_tracked"] = np.array(7)
    np.savez(tmp_path / "w.npz", **sd)
    back = load_reference_weights(tmp_path / "w.npz", cfg)
    np.testing.assert_array_equal(back["params"]["loftr_coarse"]["seed_tokens"],
                                  np.asarray(v["params"]["loftr_coarse"]["seed_tokens"]))


def test_bad_format_and_missing_file(tmp_path, small):
    cfg, _ = small
    with pytest.raises(FileNotFoundError, match="not found"):
        load_reference_weights(tmp_path / "nope.ckpt", cfg)
    (tmp_path / "w.h5").write_bytes(b"x")
    with pytest.raises(WeightsError, match="unsupported weights format"):
        load_reference_weights(tmp_path / "w.h5", cfg)


def test_plain_pth_state_dict(tmp_path, small):
    require_torch()
    import torch

    cfg, v = small
    sd = {k: torch.from_numpy(np.array(a)) for k, a in to_reference_state_dict(v).items()}
    torch.save(sd, tmp_path / "w.pth")
    back = load_reference_weights(tmp_path / "w.pth", cfg)
    np.testing.assert_array_equal(back["batch_stats"]["backbone"]["bn1"]["var"],
                                  np.asarray(v["batch_stats"]["backbone"]["bn1"]["var"]))


# -- TopicFM+ (shared/parity/v2) ----------------------------------------------------------------


def _v2(name):
    import json

    from topicfm_jax.config import from_reference_config

    folder = require_shared("parity", "v2", name)
    return folder, from_reference_config(json.loads((folder / "config.json").read_text()))


@pytest.mark.parametrize("name, n", [("fast_full", 179), ("plus_small", 199)])
def test_v2_names_both_ways(name, n):
    """Every fixture name maps to a model variable and back; the arrays come back unchanged."""
    from topicfm_jax.reference.convert import reference_name
    from topicfm_jax.variable_shapes import expected_shapes

    folder, cfg = _v2(name)
    sd = read_state_dict(folder / "weights_fp16.npz")
    assert len(sd) == n
    assert {reference_name(k[0], k[1:]) for k in expected_shapes(cfg)} == set(sd)
    v = load_reference_weights(folder / "weights_fp16.npz", cfg)
    assert v["batch_stats"]["backbone"]["layer1_0"]["norm"]["var"].shape == (cfg.backbone.block_dims[0],)
    assert "norm_outlayer3" in v["params"]["backbone"] and "norm_outlayer3" not in v["batch_stats"]["backbone"]
    back = to_reference_state_dict(v)
    assert set(back) == set(sd)
    for k, a in sd.items():
        np.testing.assert_array_equal(back[k], a.astype(np.float32), err_msg=k)


def test_v2_lightning_ckpt_equals_npz():
    require_torch()
    folder, cfg = _v2("plus_small")
    a = traverse_util.flatten_dict(load_reference_weights(folder / "model.ckpt", cfg))
    b = traverse_util.flatten_dict(load_reference_weights(folder / "weights_fp16.npz", cfg))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=str(k))


def test_v2_batchnorm_told_by_its_running_statistics():
    """TopicFM+ names the ConvBlocks' BatchNorms `norm`, like its LayerNorms: the running statistics decide."""
    folder, cfg = _v2("plus_small")
    sd = read_state_dict(folder / "weights_fp16.npz")
    no_stats = {k: v for k, v in sd.items() if k != "backbone.layer2.1.norm.running_var"}
    with pytest.raises(WeightsError, match=r"not in the weights: batch_stats/backbone/layer2_1/norm/var"):
        convert_state_dict(no_stats, cfg)
    extra = dict(sd, **{"backbone.norm_outlayer3.running_mean": np.zeros(64, np.float32)})
    with pytest.raises(WeightsError, match=r"unexpected keys .*backbone.norm_outlayer3.running_mean"):
        convert_state_dict(extra, cfg)


def test_v2_mismatches_name_the_generation_and_fields():
    folder, cfg = _v2("plus_small")
    sd = read_state_dict(folder / "weights_fp16.npz")
    named = r"generation: config says 'aaai23', weights have 'plus'[\s\S]*use a TopicFM\+ preset"
    with pytest.raises(WeightsError, match=named):
        convert_state_dict(sd, preset("small"))
    one = cfg.replace(coarse=cfg.coarse.__class__(**{**cfg.coarse.__dict__, "n_topic_transformers": 1}))
    with pytest.raises(WeightsError, match=r"coarse.n_topic_transformers: config says 1, weights have 2"):
        convert_state_dict(sd, one)
    three = cfg.replace(fine=cfg.fine.__class__(**{**cfg.fine.__dict__, "n_mixer_blocks": 3}))
    with pytest.raises(WeightsError, match=r"fine.n_mixer_blocks: config says 3, weights have 2"):
        convert_state_dict(sd, three)
    v1 = read_state_dict(require_shared("parity", "outdoor_small", "weights_fp16.npz"))
    with pytest.raises(WeightsError, match=r"generation: config says 'plus', weights have 'aaai23'"):
        convert_state_dict(v1, cfg)


def test_convert_cli_published_fast_checkpoint(tmp_path, capsys):
    """`topicfm-jax convert topicfm_fast.ckpt DIR --preset fast` on a checkpoint laid out as the published one
    (Lightning: 'matcher.'-prefixed state dict with num_batches_tracked, training bookkeeping beside it)."""
    require_torch()
    import torch

    from topicfm_jax.checkpoint import load_model
    from topicfm_jax.cli.main import main

    folder, _ = _v2("fast_full")
    sd = read_state_dict(folder / "weights_fp16.npz")
    state = {"matcher." + k: torch.from_numpy(a.astype(np.float32)) for k, a in sd.items()}
    for k in sd:
        if k.endswith(".norm.running_var"):
            state["matcher." + k.replace("running_var", "num_batches_tracked")] = torch.tensor(1000, dtype=torch.int64)
    ckpt = tmp_path / "topicfm_fast.ckpt"
    torch.save({"epoch": 29, "global_step": 120000, "pytorch-lightning_version": "1.9.0", "state_dict": state,
                "optimizer_states": [], "lr_schedulers": [], "callbacks": {}}, ckpt)
    out = tmp_path / "fast"
    assert main(["convert", str(ckpt), str(out), "--preset", "fast"]) == 0
    cfg, v = load_model(out)
    assert cfg == preset("fast")
    ref = traverse_util.flatten_dict(load_reference_weights(folder / "weights_fp16.npz", cfg))
    got = traverse_util.flatten_dict(v)
    assert got.keys() == ref.keys()
    for k in ref:
        np.testing.assert_array_equal(np.asarray(got[k]), ref[k], err_msg=str(k))
    capsys.readouterr()
    assert main(["convert", str(ckpt), str(tmp_path / "wrong"), "--preset", "outdoor"]) == 2
    err = capsys.readouterr().err
    assert "generation: config says 'aaai23', weights have 'plus'" in err and "backbone.block_dims" not in err
