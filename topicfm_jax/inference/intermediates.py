"""The reference's intermediates for the parity checks (`reference/parity.py`; `match(..., return_intermediates=True)`).

`reference_intermediates` turns the model's raw outputs (NHWC, static match buffer) into the
reference's names and layouts (NCHW features, compacted matches ordered as the reference);
`fine_at` runs the fine stage alone at given coarse pairs (the fixtures' `forced_*` pairs).
Both serve either generation: TopicFM+ (shared/parity/v2/README.md) orders its matches by coarse
confidence, names that `coarse_mconf` and the final one (fine x coarse) `mconf`, and adds the
detector's `score_map0`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.config import ModelConfig
from topicfm_jax.models.coarse import cell_to_pixel
from topicfm_jax.models.fine import refine_both, refine_keypoints
from topicfm_jax.models.topicfm import TopicFM


def reference_intermediates(out: dict) -> dict[str, np.ndarray]:
    """Model outputs -> the reference's intermediates (names/layouts of shared/parity/README.md and,
    for TopicFM+ outputs (they hold `score_map0`), shared/parity/v2/README.md).

    Matches are compacted to the valid slots and ordered as the reference: AAAI-23 b, then i ascending;
    TopicFM+ b, then coarse confidence descending (the buffer's slot order).
    """
    plus = "score_map0" in out
    o = {k: np.asarray(v) for k, v in out.items()}
    r = {
        "feat_c0": o["feat_c0"].transpose(0, 3, 1, 2),
        "feat_c1": o["feat_c1"].transpose(0, 3, 1, 2),
        "feat_f0": o["feat_f0"].transpose(0, 3, 1, 2),
        "feat_f1": o["feat_f1"].transpose(0, 3, 1, 2),
        "seeds_out": o["seeds"],
        "prob_topics0": o["prob_topics0"],
        "prob_topics1": o["prob_topics1"],
        "topic_assign0": o["topic_assign0"],
        "topic_assign1": o["topic_assign1"],
        "theta": o["theta"],
        "topic_feat_c0": o["feat0"],
        "topic_feat_c1": o["feat1"],
        "conf_matrix": o["conf_matrix"],
    }
    if "topk_ids" in o:
        r["topk_ids"], r["topk_probs"] = o["topk_ids"], o["topk_probs"]
    b_ids, slots = np.nonzero(o["valid"])  # b, then slot ascending
    if not plus:
        order = np.lexsort((o["i_ids"][b_ids, slots], b_ids))
        b_ids, slots = b_ids[order], slots[order]
    pick = lambda k: o[k][b_ids, slots]  # noqa: E731
    r.update(
        b_ids=b_ids.astype(np.int32), i_ids=pick("i_ids"), j_ids=pick("j_ids"), mconf=pick("mconf"),
        mkpts0_c=pick("mkpts0_c"), mkpts1_c=pick("mkpts1_c"), expec_f=pick("expec_f"),
        mkpts0_f=pick("mkpts0_f"), mkpts1_f=pick("mkpts1_f"),
        fine_win0=pick("win0"), fine_win1=pick("win1"), fine_win0_out=pick("win0_out"),
        fine_win1_out=pick("win1_out"),
    )
    if plus:
        r.update(coarse_mconf=pick("coarse_mconf"), score_map0=pick("score_map0"))
    return r


@functools.partial(jax.jit, static_argnames=("cfg", "hw0_c", "hw1_c", "scale_c", "scale_f"))
def _fine_core(variables, cfg, feat_f0, feat_f1, i_ids, j_ids, coarse_mconf, hw0_c, hw1_c, scale_c, scale_f):
    fo = TopicFM(cfg).apply(variables, feat_f0, feat_f1, i_ids, j_ids, hw0_c, hw1_c, method=TopicFM.fine_stage)
    mk0 = cell_to_pixel(i_ids, hw0_c[1], scale_c)
    mk1 = cell_to_pixel(j_ids, hw1_c[1], scale_c)
    res = dict(win0=fo["win0"], win1=fo["win1"], win0_out=fo["win0_out"], win1_out=fo["win1_out"],
               expec_f=fo["expec_f"], mkpts0_c=mk0, mkpts1_c=mk1)
    if cfg.plus:
        mk0_f, mk1_f, mconf = refine_both(mk0, mk1, coarse_mconf, fo, cfg.fine.window, scale_f)
        res.update(score_map0=fo["score_map0"], mconf=mconf, mkpts0_f=mk0_f, mkpts1_f=mk1_f)
    else:
        res.update(mkpts0_f=mk0, mkpts1_f=refine_keypoints(mk1, fo["expec_f"], cfg.fine.window, scale_f))
    return res


def fine_at(variables, cfg: ModelConfig, feat_f0, feat_f1, b_ids, i_ids, j_ids, hw0_c, hw1_c, image_h0: int,
            coarse_mconf=None):
    """The fine stage alone at given coarse pairs (the parity fixtures' `forced_*` pairs).

    feat_f0/1 [B, Hf, Wf, Cf] NHWC; b_ids, i_ids, j_ids [M] -> dict of [M, ...] arrays. TopicFM+ also
    returns score_map0 [M, WW] and mconf [M] (fine x `coarse_mconf` [M], default ones) and refines both
    keypoints.
    """
    b_ids, i_ids, j_ids = (np.asarray(x, np.int32) for x in (b_ids, i_ids, j_ids))
    conf = np.ones(len(b_ids), np.float32) if coarse_mconf is None else np.asarray(coarse_mconf, np.float32)
    res: dict[str, np.ndarray] = {}
    for b in np.unique(b_ids):
        sel = np.nonzero(b_ids == b)[0]
        out = _fine_core(variables, cfg, jnp.asarray(feat_f0)[b:b + 1], jnp.asarray(feat_f1)[b:b + 1],
                         jnp.asarray(i_ids[sel])[None], jnp.asarray(j_ids[sel])[None], jnp.asarray(conf[sel])[None],
                         tuple(hw0_c), tuple(hw1_c), image_h0 / hw0_c[0], image_h0 / feat_f0.shape[1])
        for k, v in out.items():
            v = np.asarray(v)[0]
            if k not in res:
                res[k] = np.zeros((len(b_ids), *v.shape[1:]), v.dtype)
            res[k][sel] = v
    return res


__all__ = ["reference_intermediates", "fine_at"]
