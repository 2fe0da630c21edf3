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
from topicfm_jax.matcher import Matcher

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


def test_bfloat16_really_computes_in_bfloat16(rows):
    # float32 vs float32 would give identical sets and ~1e-7 changes: bf16 must show its 8-bit mantissa
    assert all(r["conf_rel_median"] > 1e-3 for r in rows), rows
    assert any(r["jaccard"] < 1.0 for r in rows), rows
