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
