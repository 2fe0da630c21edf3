"""Stage-by-stage parity with the TopicFM+ reference fixtures (shared/parity/v2: fast_full, plus_small),
through `run_parity`, the CLI, `match(..., return_intermediates=True)` and `Matcher`."""

import json

import jax
import numpy as np
import pytest
from conftest import assert_parity, require_shared, require_torch

from topicfm_jax.config import from_reference_config
from topicfm_jax.reference import parity
from topicfm_jax.reference.convert import load_reference_weights
from topicfm_jax.reference.parity import run_parity

STAGES = ["feat_c0", "feat_c1", "seeds_out", "prob_topics0", "prob_topics1", "topic_assign0", "topic_assign1",
          "theta", "topic_feat_c0", "topic_feat_c1", "conf_matrix", "match set", "match order",
          "match set and order (default route)", "mkpts0_f (default route)", "mkpts1_f (default route)",
          "mconf (default route)", "coarse_mconf", "mkpts0_c", "mkpts1_c", "fine_win0_out", "fine_win1_out",
          "score_map0", "mconf", "mkpts0_f", "mkpts1_f", "forced_win0_out", "forced_win1_out", "forced_score_map0",
          "forced_mconf", "forced_mkpts0_c", "forced_mkpts1_c", "forced_mkpts0_f", "forced_mkpts1_f"]


def _fixture(name):
    folder = require_shared("parity", "v2", name)
    cfg = from_reference_config(json.loads((folder / "config.json").read_text()))
    return folder, cfg


@pytest.mark.slow
def test_parity_fast_full_npz():
    folder, _ = _fixture("fast_full")
    rows = run_parity(folder)
    assert_parity(rows, STAGES + ["feat_f0 (sampled)", "feat_f1 (sampled)"])
    assert "topk_ids" not in {r.quantity for r in rows}  # n_samples 0: no covisible topics


@pytest.mark.slow
def test_parity_plus_small_npz():
    folder, _ = _fixture("plus_small")
    rows = run_parity(folder)
    assert_parity(rows, STAGES + ["feat_f0", "feat_f1", "topk_ids", "topk_probs", "fine_win0", "fine_win1",
                                  "forced_win0", "forced_win1"])


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_parity_plus_small_lightning_ckpt():
    folder, _ = _fixture("plus_small")
    require_torch()
    rows = run_parity(folder, weights="model.ckpt")
    assert rows[0].quantity == "model.ckpt"
    assert_parity(rows, STAGES)


def test_cli_parity_prints_the_table_and_exits_1_beyond_tolerance(capsys, monkeypatch):
    from topicfm_jax.cli.main import main

    folder, _ = _fixture("plus_small")
    assert main(["parity", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "forced_mkpts0_f" in out and "match order" in out and "checks within tolerance" in out
    monkeypatch.setattr(parity, "TOL_PX_PLUS", 1e-7)  # tighter than float32 gets
    assert main(["parity", str(folder)]) == 1
    out = capsys.readouterr().out
    assert "NO" in out


def test_match_intermediates_carry_the_fixture_names():
    """match(..., return_intermediates=True) returns every reference array under its name and shape."""
    from topicfm_jax.inference.network import match

    folder, cfg = _fixture("plus_small")
    v = load_reference_weights(folder / "weights_fp16.npz", cfg)
    inp = np.load(folder / "inputs.npz")
    ref = np.load(folder / "outputs.npz")
    _, ours = match(v, cfg, inp["image0"], inp["image1"], return_intermediates=True)
    names = [k for k in ref.files if not k.startswith("forced_")]
    missing = [k for k in names if k not in ours]
    assert not missing
    for k in names:
        assert ours[k].shape == ref[k].shape, k
    np.testing.assert_array_equal(ours["i_ids"], ref["i_ids"])  # coarse-confidence order
    np.testing.assert_array_equal(ours["j_ids"], ref["j_ids"])
    assert np.all(np.diff(ours["coarse_mconf"]) <= 0)


def test_fine_stage_from_the_forced_windows():
    """The MLP-mixer, detector and dynamic fine matching alone, on the reference's own forced windows."""
    from topicfm_jax.models.fine import MixerFineNet, dynamic_fine_matching, refine_both

    folder, cfg = _fixture("plus_small")
    v = load_reference_weights(folder / "weights_fp16.npz", cfg)
    ref = np.load(folder / "outputs.npz")
    net = MixerFineNet(cfg.fine.window, cfg.fine.d_model, cfg.fine.n_mixer_blocks)
    o0, o1, score = jax.jit(net.apply)({"params": v["params"]["fine_net"]}, ref["forced_win0"], ref["forced_win1"])
    for ours, k in ((o0, "forced_win0_out"), (o1, "forced_win1_out"), (score, "forced_score_map0")):
        assert np.abs(np.asarray(ours) - ref[k]).max() <= 1e-5 * np.abs(ref[k]).max(), k
    fm = dynamic_fine_matching(ref["forced_win0_out"], ref["forced_win1_out"], ref["forced_score_map0"])
    mk0, mk1, mconf = refine_both(ref["forced_mkpts0_c"], ref["forced_mkpts1_c"], ref["forced_coarse_mconf"], fm,
                                  cfg.fine.window, 2.0)
    np.testing.assert_allclose(np.asarray(mk0), ref["forced_mkpts0_f"], atol=1e-3)
    np.testing.assert_allclose(np.asarray(mk1), ref["forced_mkpts1_f"], atol=1e-3)
    np.testing.assert_allclose(np.asarray(mconf), ref["forced_mconf"], rtol=1e-5)


@pytest.mark.slow
def test_matcher_from_a_converted_lightning_checkpoint(tmp_path):
    """`topicfm-jax convert model.ckpt DIR --reference-config config.json`, then `Matcher.from_checkpoint(DIR)`
    on the fixture's images (padded to its 64 px buckets, unequal sizes): the reference's matches."""
    require_torch()
    from topicfm_jax.cli.main import main
    from topicfm_jax.inference.matcher import Matcher

    folder, cfg = _fixture("plus_small")
    out = tmp_path / "plus_small"
    assert main(["convert", str(folder / "model.ckpt"), str(out), "--reference-config",
                 str(folder / "config.json")]) == 0
    m = Matcher.from_checkpoint(out)
    assert m.cfg.plus and m.cfg.coarse == cfg.coarse
    inp, ref = np.load(folder / "inputs.npz"), np.load(folder / "outputs.npz")
    r = m(inp["image0"][0, 0], inp["image1"][0, 0])
    assert len(r) == len(ref["mconf"])
    assert np.all(np.diff(r.confidence) <= 0)  # the Matcher's order: final confidence, descending
    # pair each reference match with ours by position (matches are mutual nearest neighbours, so cells
    # are unique and pixels apart; near-equal confidences may order differently within float noise)
    d = (np.linalg.norm(ref["mkpts0_f"][:, None] - r.keypoints0[None], axis=-1)
         + np.linalg.norm(ref["mkpts1_f"][:, None] - r.keypoints1[None], axis=-1))
    j = d.argmin(axis=1)
    assert len(set(j.tolist())) == len(j), "two reference matches paired with the same match"
    np.testing.assert_allclose(r.keypoints0[j], ref["mkpts0_f"], atol=parity.TOL_PX_PLUS)
    np.testing.assert_allclose(r.keypoints1[j], ref["mkpts1_f"], atol=parity.TOL_PX_PLUS)
    assert np.abs(r.confidence[j] - ref["mconf"]).max() <= parity.TOL_MCONF_PLUS * ref["mconf"].max()
    np.testing.assert_array_equal(r.covisible_topics, ref["topk_ids"][0])


@pytest.mark.parametrize("name", ["fast_full", "plus_small"])
def test_reference_config_gives_the_plus_architecture(name):
    _, cfg = _fixture(name)
    assert cfg.generation == "plus"
    assert cfg.coarse.attention == ("full" if name == "fast_full" else "linear")
    assert cfg.coarse.n_samples == (0 if name == "fast_full" else 4)


@pytest.mark.slow
def test_matcher_batch_equals_single_pairs():
    """Matcher(cfg, variables) with a TopicFM+ config: a batch of two pairs of different sizes (each padded
    to the common bucket with its own masks), in one pass or pair by pair, gives each pair's own result."""
    import dataclasses

    from topicfm_jax.inference.matcher import Matcher

    folder, cfg = _fixture("plus_small")
    v = load_reference_weights(folder / "weights_fp16.npz", cfg)
    inp = np.load(folder / "inputs.npz")
    a, b = inp["image0"][0, 0], inp["image1"][0, 0]
    m = Matcher(cfg, v)
    singles = [m(a, b), m(b, a)]
    assert len(singles[0]) > 50 and len(singles[1]) > 50
    for n in (None, 0):
        batch = Matcher(dataclasses.replace(cfg, pairs_per_pass=n), v).match_batch([(a, b), (b, a)])
        for got, want in zip(batch, singles, strict=True):
            assert len(got) == len(want)
            np.testing.assert_allclose(got.keypoints0, want.keypoints0, atol=1e-3)
            np.testing.assert_allclose(got.keypoints1, want.keypoints1, atol=1e-3)
            np.testing.assert_allclose(got.confidence, want.confidence, rtol=1e-4, atol=1e-6)
            np.testing.assert_array_equal(got.topic_map0, want.topic_map0)
