"""bfloat16 compute against float32 on two real pairs of the dev set, with stated bounds.

There are no trained weights yet: the model is `Matcher.random('small')` with its BatchNorm
statistics calibrated on the four images (so the conf matrix is peaked and there are ~100 mutual
nearest neighbours per pair instead of ~3), threshold 0. Matches are compared as coarse cell pairs
(i, j); refined keypoints of the common matches are compared in ORIGINAL image pixels.

Measured on this CPU (graf 1-2 / boat 1-2, 800x640 / 850x680 read as gray, resized to 320x256):
102 / 133 float32 matches, Jaccard 0.79 / 0.76, recall of the more confident half of the float32
matches 0.90 / 0.93, keypoint shift median 0.05 / 0.08 px, max 0.18 / 0.45 px, confidence median
relative change 7% / 6%, hard topics equal on 98% of the cells, same covisible topics.
Bounds (BOUNDS below): Jaccard >= 0.6, recall of the top half >= 0.75, shift median <= 0.15 px and
max <= 1 px, topic agreement >= 0.95, same covisible topics.
"""

import cv2
import numpy as np
import pytest
from conftest import require_shared

from topicfm_jax.data.manifest import load_manifest
from topicfm_jax.inference.matcher import Matcher

PAIRS = ("oxford/graf/1-2", "oxford/boat/1-2")
BOUNDS = dict(jaccard=0.6, recall_top_half=0.75, shift_median_px=0.15, shift_max_px=1.0, topic_agreement=0.95)


def compare(a, b, info):
    """Per pair: agreement of the (i, j) match sets and shifts of the common matches (original px)."""
    rows = []
    for k, (_, _, _, s1) in enumerate(info):
        sa = {(int(i), int(j)): s for s, (i, j) in enumerate(zip(a.i_ids[k], a.j_ids[k])) if a.valid[k, s]}
        sb = {(int(i), int(j)): s for s, (i, j) in enumerate(zip(b.i_ids[k], b.j_ids[k])) if b.valid[k, s]}
        common = sorted(sa.keys() & sb.keys())
        shift = np.array([np.abs((a.keypoints1[k, sa[c]] - b.keypoints1[k, sb[c]]) * s1).max() for c in common])
        ca = np.array([a.confidence[k, sa[c]] for c in common])
        cb = np.array([b.confidence[k, sb[c]] for c in common])
        conf_a = a.confidence[k][a.valid[k]]
        top = [c for c in sa if a.confidence[k, sa[c]] >= np.median(conf_a)]
        rows.append(dict(
            n32=len(sa), n16=len(sb), jaccard=len(common) / len(sa.keys() | sb.keys()),
            recall_top_half=float(np.mean([c in sb for c in top])),
            shift_median_px=float(np.median(shift)), shift_max_px=float(shift.max()),
            conf_rel_median=float(np.median(np.abs(ca - cb) / ca)),
            topic_agreement=float(np.mean(np.r_[(a.topic_map0[k] == b.topic_map0[k]).ravel(),
                                                (a.topic_map1[k] == b.topic_map1[k]).ravel()])),
            same_covisible=set(a.covisible_topics[k].tolist()) == set(b.covisible_topics[k].tolist()),
        ))
    return rows


@pytest.fixture(scope="module")
def rows():
    pairs = {p.id: p for p in load_manifest(require_shared("data", "manifest.json"))}
    ims = [(cv2.imread(str(pairs[i].image0), cv2.IMREAD_GRAYSCALE), cv2.imread(str(pairs[i].image1),
            cv2.IMREAD_GRAYSCALE)) for i in PAIRS]
    assert all(x is not None for pr in ims for x in pr)
    m = Matcher.random("small", threshold=0.0, calibrate_on=[x for pr in ims for x in pr])
    a, info = m.match_batch_raw(ims)
    b, _ = m.with_dtype("bfloat16").match_batch_raw(ims)
    return compare(a, b, info)


@pytest.mark.slow
def test_bfloat16_matches_agree_with_float32(rows):
    for pid, r in zip(PAIRS, rows):
        print(pid, {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()})
        assert r["n32"] >= 50 and r["n16"] >= 50, r
        assert r["jaccard"] >= BOUNDS["jaccard"], r
        assert r["recall_top_half"] >= BOUNDS["recall_top_half"], r
        assert r["shift_median_px"] <= BOUNDS["shift_median_px"], r
        assert r["shift_max_px"] <= BOUNDS["shift_max_px"], r
        assert r["topic_agreement"] >= BOUNDS["topic_agreement"], r
        assert r["same_covisible"], r


@pytest.mark.slow
def test_bfloat16_really_computes_in_bfloat16(rows):
    # float32 vs float32 would give identical sets and ~1e-7 changes: bf16 must show its 8-bit mantissa
    assert all(r["conf_rel_median"] > 1e-3 for r in rows), rows
    assert any(r["jaccard"] < 1.0 for r in rows), rows


# --------------------------------------------------------------------------------------------
# The precision policy (cfg.precision): 'fast' against 'exact' on the shipped model
# --------------------------------------------------------------------------------------------

# Measured on this CPU (shipped lite model, protocol resize to 640; 7 dev pairs: graf, boat, bikes,
# leuven, wormhole 1-2, a ScanNet pair, Middlebury; 92-3335 matches): Jaccard 0.990-1.0 (median
# 0.994), recall of the top half 1.0, keypoint shift median 0.0017-0.0043 px, max 0.014-0.035 px,
# hard topics 99.3-99.7% equal, same covisible topics. The two pairs below carry the same bounds
# with margin. (XLA:CPU computes float32 products exactly at any precision, so on a CPU the only
# difference is the bfloat16 products; on a GPU TF32 adds its own.) On a CPU with bf16 units `fast` also
# makes the backbone's convolutions bf16 GEMMs (tests/utils/test_cpu_bf16.py); measured with them on the dev
# CPU (avx512_bf16): graf 1-2 / boat 1-2 Jaccard 0.993 / 0.995, top-half recall 1.0, shift median
# 0.0034 / 0.0031 px, max 0.019 / 0.021 px, hard topics 99.7% equal: the same bounds hold.
FAST_PAIRS = ("oxford/graf/1-2", "oxford/boat/1-2")
FAST_BOUNDS = dict(jaccard=0.97, recall_top_half=0.99, shift_median_px=0.02, shift_max_px=0.2, topic_agreement=0.98)


@pytest.fixture(scope="module")
def fast_rows():
    pairs = {p.id: p for p in load_manifest(require_shared("data", "manifest.json"))}
    ims = [(cv2.imread(str(pairs[i].image0), cv2.IMREAD_GRAYSCALE), cv2.imread(str(pairs[i].image1),
            cv2.IMREAD_GRAYSCALE)) for i in FAST_PAIRS]
    m = Matcher.default()
    assert m.cfg.precision == "exact"  # the default
    rows = []
    for pr in ims:  # one pair at a time: each at its own protocol size
        a, info = m.match_batch_raw([pr])
        b, _ = m.with_precision("fast").match_batch_raw([pr])
        rows += compare(a, b, info)
    return rows


@pytest.mark.slow
def test_fast_policy_agrees_with_exact_on_the_shipped_model(fast_rows):
    for pid, r in zip(FAST_PAIRS, fast_rows):
        print(pid, {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()})
        assert r["n32"] >= 200 and r["n16"] >= 200, r
        for k in ("jaccard", "recall_top_half", "topic_agreement"):
            assert r[k] >= FAST_BOUNDS[k], (k, r)
        for k in ("shift_median_px", "shift_max_px"):
            assert r[k] <= FAST_BOUNDS[k], (k, r)
        assert r["same_covisible"], r
    # and it is not exact: the bfloat16 products show
    assert any(r["conf_rel_median"] > 1e-5 for r in fast_rows), fast_rows


def _lowered(policy_name, dtype="float32"):
    import jax

    from topicfm_jax.inference.network import network_fn, network_specs

    m = Matcher.random("small").with_precision(policy_name).with_dtype(dtype)
    return jax.jit(network_fn(m.cfg)).lower(m.variables, *network_specs(1, (64, 96), (64, 96))).as_text()


def test_exact_pins_every_product_and_fast_uses_bf16_products():
    import re

    exact, fast = _lowered("exact"), _lowered("fast")
    ops = lambda t: re.findall(r"stablehlo\.(?:dot_general|convolution)\b.*", t)  # noqa: E731
    assert len(ops(exact)) > 40
    # exact: every dot and convolution (backbone included) at HIGHEST, and no bfloat16 anywhere
    assert all("HIGHEST" in op for op in ops(exact)), [op[:160] for op in ops(exact) if "HIGHEST" not in op][:3]
    assert "bf16" not in exact
    # fast: the backbone's convolutions at the default precision, bfloat16 products in the dense layers
    convs = [op for op in ops(fast) if op.startswith("stablehlo.convolution")]
    assert convs and not any("HIGHEST" in op for op in convs)
    bf16_dots = [op for op in ops(fast) if op.startswith("stablehlo.dot_general") and "bf16>" in op and "f32>" in op]
    assert len(bf16_dots) >= 30, len(bf16_dots)  # 7 layers x 6 dense layers + seed keys + similarity


def test_policy_functions():
    import jax

    from topicfm_jax import precision
    from topicfm_jax.config import ConfigError, preset

    cfg = preset("small")
    assert precision.policy(cfg) == "exact" and precision.conv_precision(cfg) == jax.lax.Precision.HIGHEST
    assert precision.conv_precision("fast") is None and precision.dense_kwargs("exact") == dict(
        precision=jax.lax.Precision.HIGHEST)
    assert precision.dense_kwargs("fast")["dot_general"] is precision.bf16_products
    with pytest.raises(ConfigError, match="precision must be 'exact' or 'fast'"):
        cfg.replace(precision="tf32")
