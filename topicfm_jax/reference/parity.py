"""Stage-by-stage parity against reference fixtures (the format of shared/parity/ and shared/parity/v2/).

A fixture folder holds:
    config.json   {"model_config_lowered": <the reference's lowered yacs model dict>, ...}
    inputs.npz    image0, image1: float32 [1, 1, H, W] in [0, 1]
    outputs.npz   the reference's intermediates (keys as in
                  `topicfm_jax.inference.intermediates.reference_intermediates`, plus optional forced_* arrays)
    weights       weights_fp16.npz / weights.npz (reference names) or model.ckpt / *.pth
`run_parity(folder)` returns rows (stage, quantity, max_abs, rel, tol, ok). The generation (AAAI-23 or
TopicFM+) comes from the config (`from_reference_config`); TopicFM+ also compares the order of the
matches, the detector scores, the final confidence and both refined keypoints.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from topicfm_jax.config import from_reference_config


@dataclasses.dataclass
class Row:
    stage: str
    quantity: str
    value: str
    tol: str
    ok: bool


# Relative tolerances, as max|diff| / max|ref| (features) unless stated.
TOL_FEAT = 1e-5
TOL_PROB = 1e-4
TOL_CONF = 1e-4
TOL_PX = 1e-3
# TopicFM+: the detector softmax at temperature 0.1 amplifies small differences of score_map0 (the
# fixtures' float64 check moves the keypoints by up to 1.4e-3 px), and the final confidence carries them
TOL_PX_PLUS = 5e-3
TOL_MCONF_PLUS = 1e-3


def find_weights(folder: Path, prefer: str | None = None) -> Path:
    if prefer:
        p = folder / prefer
        if not p.exists():
            raise FileNotFoundError(f"{p} not found")
        return p
    for name in ("weights_fp16.npz", "weights.npz", "model.ckpt"):
        if (folder / name).exists():
            return folder / name
    cands = sorted(folder.glob("*.pth")) + sorted(folder.glob("*.ckpt"))
    if not cands:
        raise FileNotFoundError(f"{folder}: no weights (weights_fp16.npz, weights.npz, model.ckpt or *.pth)")
    return cands[0]


def _rel(a, b) -> tuple[float, float]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch: ours {a.shape} vs reference {b.shape}")
    d = np.abs(a - b).max() if a.size else 0.0
    m = np.abs(b).max() if b.size else 0.0
    return float(d), float(d / m) if m > 0 else float(d)


def run_parity(folder: str | Path, weights: str | None = None, min_assign: float | None = None) -> list[Row]:
    """Run the model on a fixture and compare every stage. `min_assign`: required topic-assignment
    agreement (default 1.0, or 0.995 when the fixture's config reports near-ties below 1e-3)."""
    import jax

    from topicfm_jax.inference.network import match
    from topicfm_jax.reference.convert import load_reference_weights

    folder = Path(folder)
    meta = json.loads((folder / "config.json").read_text())
    cfg = from_reference_config(meta)
    wpath = find_weights(folder, weights)
    variables = load_reference_weights(wpath, cfg)
    inp = np.load(folder / "inputs.npz")
    ref = dict(np.load(folder / "outputs.npz"))
    _, ours = match(variables, cfg, inp["image0"], inp["image1"], return_intermediates=True)
    if min_assign is None:
        gaps = meta.get("report", {}).get("topic_logit_gap_top1_top2_f64", {})
        min_assign = 0.995 if gaps.get("n_below_1e-3", 0) else 1.0

    n_leaves = len(jax.tree.leaves(variables))
    rows: list[Row] = [Row("weights", wpath.name, f"{n_leaves} arrays converted ({cfg.generation})", "strict", True)]
    check = _Checker(rows, ref)
    close = check.close

    for k in ("feat_c0", "feat_c1"):
        close("backbone", k, ours[k], TOL_FEAT)
    for k in ("feat_f0", "feat_f1"):
        if k in ref:
            close("backbone", k, ours[k], TOL_FEAT)
        elif f"{k}_idx" in ref:
            f = ours[k][0].reshape(ours[k].shape[1], -1).T  # [Hf*Wf, Cf]
            d, r = _rel(f[ref[f"{k}_idx"]], ref[f"{k}_val"])
            rows.append(Row("backbone", f"{k} (sampled)", f"abs {d:.2e}  rel {r:.2e}", f"rel <= {TOL_FEAT:.0e}",
                            r <= TOL_FEAT))
    close("topicformer", "seeds_out", ours["seeds_out"], TOL_FEAT)
    for k in ("prob_topics0", "prob_topics1"):
        close("topicformer", k, ours[k], TOL_PROB)
    for k in ("topic_assign0", "topic_assign1"):
        agree = float((ours[k] == ref[k]).mean())
        rows.append(Row("topicformer", k, f"{100 * agree:.2f}% equal", f">= {100 * min_assign:.1f}%",
                        agree >= min_assign))
    close("topicformer", "theta", ours["theta"], TOL_PROB)
    if "topk_ids" in ref or not cfg.plus:
        same_topk = "topk_ids" in ours and np.array_equal(ours["topk_ids"], ref["topk_ids"])
        rows.append(Row("topicformer", "topk_ids",
                        "equal" if same_topk else f"{ours.get('topk_ids')} vs {ref['topk_ids']}", "equal", same_topk))
        if same_topk:
            close("topicformer", "topk_probs", ours["topk_probs"], TOL_PROB)
    for k in ("topic_feat_c0", "topic_feat_c1"):
        close("topicformer", k, ours[k], TOL_FEAT)
    close("coarse", "conf_matrix", ours["conf_matrix"], TOL_CONF)
    el = float(np.max(np.abs(ours["conf_matrix"] - ref["conf_matrix"]) / np.abs(ref["conf_matrix"])))
    rows.append(Row("coarse", "conf_matrix (element-wise)", f"max rel {el:.2e}", "report", True))
    # the default route (what Matcher and match() without intermediates run): the matches come from
    # `coarse_matches`, which never forms conf_matrix
    res = match(variables, cfg, inp["image0"], inp["image1"])
    (_plus_rows if cfg.plus else _aaai23_rows)(check, ours, ref, res)

    if "forced_i_ids" in ref:
        _forced_rows(check, variables, cfg, ours, ref, int(inp["image0"].shape[2]))
    return rows


class _Checker:
    """Appends comparison rows against the reference arrays."""

    def __init__(self, rows: list[Row], ref: dict):
        self.rows, self.ref = rows, ref

    def close(self, stage, key, ours_v, tol, ref_key=None):
        d, r = _rel(ours_v, self.ref[ref_key or key])
        self.rows.append(Row(stage, key, f"abs {d:.2e}  rel {r:.2e}", f"rel <= {tol:.0e}", r <= tol))

    def px(self, stage, key, ours_v, tol, ref_key=None):
        d, _ = _rel(ours_v, self.ref[ref_key or key])
        self.rows.append(Row(stage, key, f"{d:.2e} px", f"<= {tol:.0e} px", d <= tol))

    def same(self, stage, key, ok: bool, detail: str):
        self.rows.append(Row(stage, key, detail, "equal", ok))


def _triples(d: dict) -> list[tuple[int, int, int]]:
    return list(zip(d["b_ids"].tolist(), d["i_ids"].tolist(), d["j_ids"].tolist(), strict=True))


def _default_route(res) -> tuple[list[tuple[int, int, int]], dict[str, np.ndarray]]:
    """The valid slots of a MatchOutput in buffer order: [(b, i, j)] and their keypoints / confidence."""
    v = np.asarray(res.valid)
    b_v, s_v = np.nonzero(v)
    trip = list(zip(b_v.tolist(), np.asarray(res.i_ids)[v].tolist(), np.asarray(res.j_ids)[v].tolist(), strict=True))
    arrays = dict(mkpts0_f=np.asarray(res.keypoints0)[b_v, s_v], mkpts1_f=np.asarray(res.keypoints1)[b_v, s_v],
                  mconf=np.asarray(res.confidence)[b_v, s_v])
    return trip, arrays


def _aaai23_rows(check: _Checker, ours, ref, res):
    rows = check.rows
    ref_set = set(_triples(ref))
    our_set = set(_triples(ours))
    same = ref_set == our_set
    rows.append(Row("coarse", "match set", f"{len(our_set)} vs {len(ref_set)} {'equal' if same else 'DIFFER'}",
                    "equal", same))
    trip, arrays = _default_route(res)
    fast = dict(zip(trip, arrays["mkpts1_f"], strict=True))
    same_fast = set(fast) == ref_set
    rows.append(Row("coarse", "match set (default route)",
                    f"{len(fast)} vs {len(ref_set)} {'equal' if same_fast else 'DIFFER'}", "equal", same_fast))
    if same_fast and len(ref_set):
        ref_kp = {k: ref["mkpts1_f"][n] for n, k in enumerate(_triples(ref))}
        d = max(float(np.abs(fast[k] - ref_kp[k]).max()) for k in fast)
        rows.append(Row("fine", "mkpts1_f (default route)", f"{d:.2e} px", f"<= {TOL_PX:.0e} px", d <= TOL_PX))
    if same and len(ref_set):
        check.close("coarse", "mconf", ours["mconf"], TOL_CONF)
        for k in ("mkpts0_c", "mkpts1_c"):
            check.px("coarse", k, ours[k], TOL_PX)
        for k in ("fine_win0", "fine_win1", "fine_win0_out", "fine_win1_out"):
            if k in ref:
                check.close("fine", k, ours[k], TOL_FEAT)
        check.close("fine", "expec_f", ours["expec_f"], TOL_FEAT * 10)
        for k in ("mkpts0_f", "mkpts1_f"):
            check.px("fine", k, ours[k], TOL_PX)


def _plus_rows(check: _Checker, ours, ref, res):
    """TopicFM+: equal match sets in the same (coarse-confidence) order, then the fine stage at them."""
    rows = check.rows
    ref_t, our_t = _triples(ref), _triples(ours)
    same_set = set(ref_t) == set(our_t)
    rows.append(Row("coarse", "match set", f"{len(our_t)} vs {len(ref_t)} {'equal' if same_set else 'DIFFER'}",
                    "equal", same_set))
    same = our_t == ref_t
    check.same("coarse", "match order", same, "equal" if same else "DIFFER")
    trip, arrays = _default_route(res)
    same_fast = trip == ref_t
    check.same("coarse", "match set and order (default route)", same_fast,
               f"{len(trip)} vs {len(ref_t)} {'equal' if same_fast else 'DIFFER'}")
    if same_fast and ref_t:
        for k in ("mkpts0_f", "mkpts1_f"):
            check.px("fine", f"{k} (default route)", arrays[k], TOL_PX_PLUS, k)
        check.close("fine", "mconf (default route)", arrays["mconf"], TOL_MCONF_PLUS, "mconf")
    if same and ref_t:
        check.close("coarse", "coarse_mconf", ours["coarse_mconf"], TOL_CONF)
        for k in ("mkpts0_c", "mkpts1_c"):
            check.px("coarse", k, ours[k], TOL_PX)
        for k in ("fine_win0", "fine_win1", "fine_win0_out", "fine_win1_out", "score_map0"):
            if k in ref:
                check.close("fine", k, ours[k], TOL_FEAT)
        check.close("fine", "mconf", ours["mconf"], TOL_MCONF_PLUS)
        for k in ("mkpts0_f", "mkpts1_f"):
            check.px("fine", k, ours[k], TOL_PX_PLUS)


def _forced_rows(check: _Checker, variables, cfg, ours, ref, image_h0: int):
    """The fine stage alone at the fixture's forced coarse pairs (`intermediates.fine_at`)."""
    import jax.numpy as jnp

    from topicfm_jax.inference.intermediates import fine_at

    hw0_c = ours["feat_c0"].shape[2:]
    hw1_c = ours["feat_c1"].shape[2:]
    f0 = jnp.asarray(ours["feat_f0"].transpose(0, 2, 3, 1))
    f1 = jnp.asarray(ours["feat_f1"].transpose(0, 2, 3, 1))
    fo = fine_at(variables, cfg, f0, f1, ref["forced_b_ids"], ref["forced_i_ids"], ref["forced_j_ids"],
                 hw0_c, hw1_c, image_h0, ref.get("forced_coarse_mconf"))
    stage = "fine (forced)"
    pairs = {"forced_win0": fo["win0"], "forced_win1": fo["win1"], "forced_win0_out": fo["win0_out"],
             "forced_win1_out": fo["win1_out"]}
    if "forced_win0_out_center" in ref:
        pairs["forced_win0_out_center"] = fo["win0_out"][:, fo["win0_out"].shape[1] // 2]
    if cfg.plus:
        pairs["forced_score_map0"] = fo["score_map0"]
    for k, v in pairs.items():
        if k in ref:
            check.close(stage, k, v, TOL_FEAT)
    if cfg.plus:
        check.close(stage, "forced_mconf", fo["mconf"], TOL_MCONF_PLUS)
    else:
        check.close(stage, "forced_expec_f", fo["expec_f"], TOL_FEAT * 10)
    for k in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f"):
        tol = TOL_PX_PLUS if cfg.plus and k.endswith("_f") else TOL_PX
        check.px(stage, f"forced_{k}", fo[k], tol)


def format_table(rows: list[Row]) -> str:
    w = [max(len(getattr(r, f)) for r in rows) for f in ("stage", "quantity", "value", "tol")]
    head = f"{'stage':<{w[0]}}  {'quantity':<{w[1]}}  {'result':<{w[2]}}  {'tolerance':<{w[3]}}  ok"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.stage:<{w[0]}}  {r.quantity:<{w[1]}}  {r.value:<{w[2]}}  {r.tol:<{w[3]}}  "
                     f"{'yes' if r.ok else 'NO'}")
    return "\n".join(lines)
