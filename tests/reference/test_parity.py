"""Stage-by-stage parity with the PyTorch reference fixtures (shared/parity)."""

import numpy as np
import pytest
from conftest import assert_parity, require_shared, require_torch

from topicfm_jax.models.coarse import match_buffer
from topicfm_jax.reference.parity import run_parity

STAGES = ["feat_c0", "feat_c1", "seeds_out", "prob_topics0", "topic_assign0", "topic_assign1", "theta",
          "topk_ids", "topic_feat_c0", "topic_feat_c1", "conf_matrix", "match set", "mkpts1_f",
          "match set (default route)", "mkpts1_f (default route)",
          "forced_win1_out", "forced_expec_f", "forced_mkpts1_f"]


@pytest.mark.slow
def test_parity_outdoor_full_npz():
    rows = run_parity(require_shared("parity", "outdoor_full"))
    assert_parity(rows, STAGES + ["feat_f0 (sampled)", "forced_win0_out_center"])


@pytest.mark.slow
def test_parity_outdoor_small_npz():
    rows = run_parity(require_shared("parity", "outdoor_small"))
    assert_parity(rows, STAGES + ["feat_f0", "feat_f1", "forced_win0_out", "fine_win1_out"])


@pytest.mark.slow
def test_parity_outdoor_small_lightning_ckpt():
    folder = require_shared("parity", "outdoor_small")
    require_torch()
    rows = run_parity(folder, weights="model.ckpt")
    assert rows[0].quantity == "model.ckpt"
    assert_parity(rows, STAGES)


@pytest.mark.slow
def test_unit_coarse_matching():
    z = np.load(require_shared("parity", "unit", "coarse_matching.npz"))
    conf = z["conf_matrix"]
    hw0_c, hw1_c = tuple(int(x) for x in z["hw0_c"]), tuple(int(x) for x in z["hw1_c"])
    scale = float(z["hw0_i"][0]) / hw0_c[0]
    cm = match_buffer(conf, hw0_c, hw1_c, scale, float(z["thr"]), int(z["border_rm"]))
    v = np.asarray(cm.valid[0])
    assert cm.valid.shape == (1, min(conf.shape[1:]))  # the default buffer holds every mutual NN
    i, j = np.asarray(cm.i_ids[0])[v], np.asarray(cm.j_ids[0])[v]
    order = np.argsort(i)
    np.testing.assert_array_equal(i[order], z["i_ids"])
    np.testing.assert_array_equal(j[order], z["j_ids"])
    np.testing.assert_allclose(np.asarray(cm.confidence[0])[v][order], z["mconf"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(cm.mkpts0_c[0])[v][order], z["mkpts0_c"])
    np.testing.assert_allclose(np.asarray(cm.mkpts1_c[0])[v][order], z["mkpts1_c"])
    # slots are sorted by confidence, invalid slots carry confidence 0
    c = np.asarray(cm.confidence[0])
    assert np.all(np.diff(c[v]) <= 0) and np.all(c[~v] == 0)


@pytest.mark.parametrize("buffer", [5, 23, 40])
def test_unit_coarse_matching_small_buffer_keeps_the_best(buffer):
    z = np.load(require_shared("parity", "unit", "coarse_matching.npz"))
    hw0_c, hw1_c = tuple(int(x) for x in z["hw0_c"]), tuple(int(x) for x in z["hw1_c"])
    cm = match_buffer(z["conf_matrix"], hw0_c, hw1_c, 8.0, float(z["thr"]), int(z["border_rm"]), buffer)
    v = np.asarray(cm.valid[0])
    assert v.sum() == min(buffer, len(z["mconf"]))
    best = np.sort(z["mconf"])[::-1][: v.sum()]
    np.testing.assert_allclose(np.asarray(cm.confidence[0])[v], best, rtol=1e-6)
