"""Evaluate TopicFM beside SIFT and ORB on homography, relative-pose and correspondence-GT pairs.

    python eval.py --weights DIR --manifest ../shared/data/manifest.json --out runs/eval
    python eval.py --random-weights --preset small --manifest ../shared/data/manifest.json --limit 4
    python eval.py --methods sift,orb --manifest ../shared/data/manifest.json --hpatches /data/hpatches
    python eval.py --weights DIR --scene-info indices/scannet_test_1500/test.npz --data-root /data/scannet

Every method sees the same protocol-resized images and goes through the same solvers:
- homography (HPatches as TopicFM/LoFTR report it): shorter side to 480 when larger, sides floored
  to the network multiple (16 for this FPN; --multiple), GT H rescaled into the resized frames;
  top 1088 matches by confidence;
  cv2.findHomography RANSAC 3 px, confidence 0.99999; mean corner error in the resized frame,
  AUC@3/5/10 px (failure = inf); MMA@1..10 px of all matches under the GT H.
- pose (MegaDepth-1500 / ScanNet-1500): ScanNet resized to 640x480 and evaluated there (K scaled);
  MegaDepth longer side 1200 (sides floored to 8) and evaluated at native resolution (keypoints
  scaled back, native K, as LoFTR); other pose sets at native size. Essential matrix RANSAC
  0.5 px / mean focal, prob 0.99999, recoverPose per candidate; AUC@5/10/20 deg of
  max(R err, t err); epipolar precision (5e-4 ScanNet, 1e-4 otherwise).
- correspondences (WxBS): native size; F by cv2.findFundamentalMat (USAC_MAGSAC by default,
  1 px, 0.9999, 10000 iterations); per pair the mean symmetric epipolar distance (pixels) of the
  GT correspondences; success rate at 1/3/5/10 px (failure = inf).
Outputs in --out: results.json (per-pair results and summaries), curves_<kind>.png, match_grid.png,
and the tables on stdout. JSON writes infinite errors as null.

Bad inputs and interrupted runs:
- Before matching, every pair is checked (topicfm_jax.data.manifest.validate_pairs): entries that do
  not parse, missing or undecodable images, declared sizes that disagree with the files, a singular
  or all-zero H_0to1, a K that is not a pinhole matrix with positive focal lengths, a T_0to1 that is
  not rigid. All problems are printed at once and those pairs are skipped (--strict: refuse, exit 2;
  exit 2 as well when no pair is left).
- A pair whose evaluation raises is skipped with one line naming it and the error; the run goes on.
  Skipped pairs are listed in results.json under "skipped" with the reason.
- results.json is rewritten (atomically) after every pair, "meta.complete" false until the end. A
  re-run with the same --out continues: pairs already there are not recomputed when the settings
  (methods, weights, solver options) match; other settings are refused (exit 2). --restart ignores
  the old results. Example pictures only show pairs computed in the current run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from topicfm_jax import geometry as geo
from topicfm_jax import viz
from topicfm_jax.data.manifest import (
    CorrespondencePair,
    HomographyPair,
    ManifestError,
    PosePair,
    pose_pair_from_dict,
    read_manifest,
    validate_pairs,
)
from topicfm_jax.evaluation import methods as methods_mod
from topicfm_jax.evaluation import metrics
from topicfm_jax.utils.host_memory import keep_freed_memory

# ----------------------------------------------------------------------------- protocol tables


@dataclass(frozen=True)
class Protocol:
    rule: str  # geo.resize_shape rule
    size: int
    frame: str  # where errors are computed: 'resized' or 'native'


def protocol_for(pair) -> Protocol:
    """The resize rule and evaluation frame for a pair (see the module docstring)."""
    if isinstance(pair, HomographyPair):
        return Protocol("shorter_down", 480, "resized")
    if isinstance(pair, PosePair):
        ds = pair.dataset.lower()
        if ds.startswith("scannet"):
            return Protocol("fixed", 640, "resized")
        if ds.startswith("megadepth"):
            return Protocol("longer", 1200, "native")
        return Protocol("none", 0, "native")
    return Protocol("none", 0, "native")


EXAMPLE_LINES = 300  # match lines drawn per example picture (highest confidence)

# ----------------------------------------------------------------------------- inputs


def collect_pairs(args) -> tuple[list, list[tuple[str, str]]]:
    """Pairs from the manifest, an HPatches folder and a scene-info index, filtered by --select / --limit.

    Returns (good pairs, problems): problems are (pair id, message) for the manifest entries that do
    not parse and the pairs that fail `validate_pairs` (images decoded once here); those pairs are
    left out of the list. Raises SystemExit when no pair is selected at all.
    """
    pairs, bad = [], []  # bad: EntryProblem of entries that do not parse
    if args.manifest:
        try:
            got, bad = read_manifest(args.manifest, check_exists=False)
        except ManifestError as e:
            raise SystemExit(f"error: {e}") from None
        pairs += got
    if args.hpatches:
        from topicfm_jax.data.hpatches import load_hpatches

        pairs += load_hpatches(args.hpatches, read_sizes=False)
    if args.scene_info:
        pairs += load_scene_info_pairs(args.scene_info, args.data_root, args.scene_info_dataset)
    if args.kinds:
        kinds = set(args.kinds.split(","))
        pairs = [p for p in pairs if p.kind in kinds]
        bad = [b for b in bad if b.kind is None or b.kind in kinds]
    if args.select:
        rx = re.compile(args.select)
        pairs = [p for p in pairs if rx.search(p.id)]
        bad = [b for b in bad if b.id is None or rx.search(b.id)]
    if args.limit is not None:
        pairs = pairs[: args.limit]
    if not pairs and not bad:
        raise SystemExit("no pairs to evaluate: give --manifest, --hpatches or --scene-info "
                         "(check --select / --kinds)")
    problems = [(b.id or "?", b.message) for b in bad]
    found = validate_pairs(pairs)
    for p in pairs:
        problems += [(p.id, msg) for msg in found.get(p.id, [])]
    return [p for p in pairs if p.id not in found], problems


def load_scene_info_pairs(index: str, data_root: str | None, dataset: str) -> list[PosePair]:
    """LoFTR scene-info pairs via the dataset readers (imported lazily)."""
    if data_root is None:
        raise SystemExit("--scene-info needs --data-root (the folder its image paths are relative to)")
    if dataset == "auto":
        dataset = "scannet" if "scannet" in str(index).lower() else "megadepth"
    if dataset == "scannet":
        from topicfm_jax.data.scannet import load_test_pairs
    else:
        from topicfm_jax.data.megadepth import load_test_pairs
    return [pose_pair_from_dict(d, i, str(index)) for i, d in enumerate(load_test_pairs(index, data_root))]


def read_rgb(path: Path, declared: tuple[int, int] | None, where: str) -> np.ndarray:
    """Image file -> RGB uint8 [H, W, 3]; checks the declared (w, h) when given (and non-zero)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ManifestError(f"{where}: cannot read image {path}")
    h, w = img.shape[:2]
    if declared and all(declared) and tuple(declared) != (w, h):
        raise ManifestError(f"{where}: image {path} is {w}x{h}, the pair says {declared[0]}x{declared[1]}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def prepare(pair, multiple: int, max_size: int | None):
    """Load both images and apply the protocol resize. Returns (img0, img1, Resize0, Resize1, Protocol)."""
    proto = protocol_for(pair)
    out = []
    for path, declared in ((pair.image0, pair.size0), (pair.image1, pair.size1)):
        img = read_rgb(path, declared, pair.id)
        w, h = img.shape[1], img.shape[0]
        new = geo.resize_shape(w, h, proto.rule, proto.size, multiple, max_size)
        out.append((geo.resize_image(img, new), geo.Resize((w, h), new)))
    (img0, rs0), (img1, rs1) = out
    return img0, img1, rs0, rs1, proto


# ----------------------------------------------------------------------------- scoring per kind


def score_homography(pair: HomographyPair, rs0, rs1, m: dict, seed: int) -> dict:
    """Corner error (resized frame), MMA@1..10, #inliers. m: keypoints in the resized frames."""
    H_gt = geo.rescale_homography(pair.H_0to1, rs0.scale, rs1.scale)
    H, inl = geo.estimate_homography(m["keypoints0"], m["keypoints1"], m["confidence"], seed=seed)
    err = geo.homography_corner_error(H_gt, H, rs0.new)
    reproj = geo.reprojection_errors(H_gt, m["keypoints0"], m["keypoints1"])
    return {
        "corner_error": err,
        "mma": metrics.mean_matching_accuracy(reproj).tolist(),
        "n_inliers": int(inl.sum()),
        "H_est": None if H is None else H.tolist(),
    }


def score_pose(pair: PosePair, rs0, rs1, proto: Protocol, m: dict, seed: int) -> dict:
    """Pose errors (deg) and epipolar precision, in the protocol's frame."""
    k0, k1 = m["keypoints0"], m["keypoints1"]
    if proto.frame == "native":
        k0, k1, K0, K1 = rs0.to_native(k0), rs1.to_native(k1), pair.K0, pair.K1
    else:
        K0, K1 = rs0.scale_K(pair.K0), rs1.scale_K(pair.K1)
    info = {}
    est = geo.estimate_pose(k0, k1, K0, K1, seed=seed, info=info)
    R, t, inl = est if est is not None else (None, None, np.zeros(len(k0), bool))
    R_err, t_err = geo.relative_pose_error(pair.T_0to1, R, t)
    epi = geo.epipolar_errors_normalized(k0, k1, pair.T_0to1, K0, K1)
    thr = metrics.epi_prec_threshold(pair.dataset)
    return {
        "R_error": R_err,
        "t_error": t_err,
        "pose_error": max(R_err, t_err),
        "epi_threshold": thr,
        "epi_precision": metrics.epipolar_precision(epi, thr),
        "n_inliers": int(np.sum(inl)),
        "solver_note": info.get("fallback"),
    }


def score_correspondences(pair: CorrespondencePair, rs0, rs1, m: dict, f_method: str, seed: int) -> dict:
    """Mean symmetric epipolar distance (native px) of the GT correspondences under the estimated F."""
    k0, k1 = rs0.to_native(m["keypoints0"]), rs1.to_native(m["keypoints1"])
    F, inl = geo.estimate_fundamental(k0, k1, method=f_method, seed=seed)
    if F is None:
        err, med = float("inf"), float("inf")
    else:
        d = geo.symmetric_epipolar_distance_px(pair.corrs[:, :2], pair.corrs[:, 2:], F)
        err, med = float(np.mean(d)), float(np.median(d))
    return {"f_error": err, "f_error_median": med, "n_inliers": int(inl.sum())}


def score(pair, rs0, rs1, proto, m, args) -> dict:
    if isinstance(pair, HomographyPair):
        return score_homography(pair, rs0, rs1, m, args.seed)
    if isinstance(pair, PosePair):
        return score_pose(pair, rs0, rs1, proto, m, args.seed)
    return score_correspondences(pair, rs0, rs1, m, args.f_method, args.seed)


# ----------------------------------------------------------------------------- the loop


def evaluate(pairs: list, methods: dict, args, progress: bool = True, done: dict | None = None,
             on_pair=None):
    """Run every method on every pair. Returns (records, examples, skipped).

    records: one dict per (pair, method), in pair order. examples: the pairs chosen by `pick_examples`
    (among those computed now), with their resized images and each method's matches. skipped: one
    {"id", "stage": "run", "reason"} per pair whose evaluation raised (its records are dropped, so every
    method is summarized on the same pairs). done: {pair id: records} from an earlier run, reused as
    they are. on_pair(records, skipped) is called after each pair (eval.py writes results.json there).
    """
    done = done or {}
    records, examples, skipped = [], [], []
    example_ids = pick_examples([p for p in pairs if p.id not in done], args.n_examples)
    bar = tqdm(pairs, desc="pairs", unit="pair", disable=not progress, file=sys.stderr)
    for pair in bar:
        bar.set_postfix_str(pair.id[-40:])
        if pair.id in done:
            records += done[pair.id]
            continue
        try:
            recs, ex = evaluate_pair(pair, methods, args, keep=pair.id in example_ids)
        except Exception as e:  # noqa: BLE001 - one bad pair must not end the run
            reason = f"{type(e).__name__}: {e}"
            tqdm.write(f"skip {pair.id}: {reason}", file=sys.stderr)
            skipped.append({"id": pair.id, "stage": "run", "reason": reason})
        else:
            records += recs
            if ex is not None:
                examples.append(ex)
        if on_pair is not None:
            on_pair(records, skipped)
    return records, examples, skipped


def evaluate_pair(pair, methods: dict, args, keep: bool):
    """All methods on one pair -> (records, example or None)."""
    records = []
    img0, img1, rs0, rs1, proto = prepare(pair, args.multiple, args.max_size)
    ex = {"pair": pair, "images": (img0, img1), "matches": {}, "scores": {}} if keep else None
    for name, method in methods.items():
        t0 = time.perf_counter()
        m = method(img0, img1)
        dt = time.perf_counter() - t0
        rec = {
            "id": pair.id,
            "dataset": pair.dataset,
            "category": pair.category,
            "kind": pair.kind,
            "method": name,
            "size0": list(rs0.new),
            "size1": list(rs1.new),
            "n_matches": int(len(m["confidence"])),
            "time_s": dt,
        }
        rec.update(score(pair, rs0, rs1, proto, m, args))
        records.append(rec)
        if ex is not None:
            ex["matches"][name] = m
            ex["scores"][name] = rec
    return records, ex


# ----------------------------------------------------------------------------- aggregation


def summarize(recs: list[dict]) -> dict:
    """Aggregate records of one method and one group (all of the same kind)."""
    kind = recs[0]["kind"]
    out = {"pairs": len(recs), "matches": float(np.mean([r["n_matches"] for r in recs])),
           "time_s": float(np.mean([r["time_s"] for r in recs]))}
    if kind == "homography":
        errs = [r["corner_error"] for r in recs]
        out.update(metrics.error_auc(errs, metrics.HOMOGRAPHY_AUC_THRESHOLDS_PX))
        mma = np.mean([r["mma"] for r in recs], axis=0)
        out.update({f"mma@{t}": float(v) for t, v in zip(metrics.MMA_THRESHOLDS_PX, mma)})
        out["failures"] = int(np.sum(np.isinf(errs)))
    elif kind == "pose":
        errs = [r["pose_error"] for r in recs]
        out.update(metrics.error_auc(errs, metrics.POSE_AUC_THRESHOLDS_DEG))
        out["epi_precision"] = float(np.mean([r["epi_precision"] for r in recs]))
        out["failures"] = int(np.sum(np.isinf(errs)))
    else:
        errs = [r["f_error"] for r in recs]
        out.update(metrics.success_rate(errs, metrics.F_SUCCESS_THRESHOLDS_PX))
        out["median_f_error"] = float(np.median(errs))
        out["failures"] = int(np.sum(np.isinf(errs)))
    return out


def group_records(records: list[dict]) -> dict:
    """{(kind, dataset, category): {method: [records]}} plus 'all' categories where a dataset has several
    and an 'all' dataset per kind where there are several datasets."""
    groups = defaultdict(lambda: defaultdict(list))
    for r in records:
        groups[(r["kind"], r["dataset"], r["category"])][r["method"]].append(r)
    for kind in sorted({k[0] for k in groups}):
        datasets = sorted({k[1] for k in groups if k[0] == kind})
        for ds in datasets:
            cats = [k for k in groups if k[0] == kind and k[1] == ds]
            if len(cats) > 1:
                for r in records:
                    if r["kind"] == kind and r["dataset"] == ds:
                        groups[(kind, ds, "all")][r["method"]].append(r)
        if len(datasets) > 1:
            for r in records:
                if r["kind"] == kind:
                    groups[(kind, "all", "all")][r["method"]].append(r)
    return groups


def summaries(records: list[dict]) -> dict:
    """{"kind/dataset/category": {method: summary}}."""
    groups = group_records(records)
    return {"/".join(k): {m: summarize(rs) for m, rs in per.items()} for k, per in groups.items()}


TABLE_ROWS = {
    "homography": [("AUC@3px", "auc@3", 100), ("AUC@5px", "auc@5", 100), ("AUC@10px", "auc@10", 100),
                   ("MMA@1px", "mma@1", 100), ("MMA@3px", "mma@3", 100), ("MMA@5px", "mma@5", 100),
                   ("MMA@10px", "mma@10", 100)],
    "pose": [("AUC@5deg", "auc@5", 100), ("AUC@10deg", "auc@10", 100), ("AUC@20deg", "auc@20", 100),
             ("epi prec", "epi_precision", 100)],
    "correspondences": [("succ@1px", "success@1", 100), ("succ@3px", "success@3", 100),
                        ("succ@5px", "success@5", 100), ("succ@10px", "success@10", 100),
                        ("median err px", "median_f_error", 1)],
}
COMMON_ROWS = [("matches", "matches", 1), ("failures", "failures", 1), ("time s/pair", "time_s", 1)]


def format_tables(summ: dict, method_names: list[str], header: str) -> str:
    """Text tables, one block per kind/dataset/category, methods side by side (percent where scaled)."""
    lines = [header]
    w = max(12, *(len(m) + 2 for m in method_names))
    for key in sorted(summ, key=lambda k: (k.split("/")[0], k.split("/")[1] == "all", k)):
        kind = key.split("/")[0]
        per = summ[key]
        n = max(s["pairs"] for s in per.values())
        lines.append("")
        lines.append(f"== {key}  ({n} pairs; AUC/MMA/precision/success in %) ==")
        lines.append(f"{'metric':<16}" + "".join(f"{m:>{w}}" for m in method_names))
        for label, k, scale in TABLE_ROWS[kind] + COMMON_ROWS:
            cells = []
            for m in method_names:
                v = per.get(m, {}).get(k)
                if v is None:
                    cells.append(f"{'-':>{w}}")
                elif k == "failures":
                    cells.append(f"{int(v):>{w}d}")
                elif not np.isfinite(v):
                    cells.append(f"{'inf':>{w}}")
                else:
                    prec = 3 if k == "time_s" else (1 if scale == 100 or k == "matches" else 2)
                    cells.append(f"{v * scale:>{w}.{prec}f}")
            lines.append(f"{label:<16}" + "".join(cells))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- outputs


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


ERROR_KEYS = ("corner_error", "R_error", "t_error", "pose_error", "f_error", "f_error_median")


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write doc as JSON through a temporary sibling and os.replace: a reader (or a crash) never sees
    half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_json_safe(doc), indent=1))
    os.replace(tmp, path)


def run_settings(args, names: list[str]) -> dict:
    """What must agree for an earlier results.json in --out to be continued."""
    return {"methods": names, "weights": args.weights, "random_weights": bool(args.random_weights),
            "preset": args.preset if args.random_weights else None, "seed": args.seed,
            "f_method": args.f_method, "multiple": args.multiple, "max_size": args.max_size}


def load_previous(path: Path, settings: dict) -> dict:
    """{pair id: records} of an earlier run in the same --out with the same settings. Exit 2 when the
    file is unreadable or was written with other settings (the caller skips this under --restart)."""
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
        old = doc["meta"]["settings"]
        recs = doc["pairs"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: cannot continue from {path} ({type(e).__name__}: {e}); "
              "use --restart to overwrite it or another --out", file=sys.stderr)
        raise SystemExit(2) from None
    if old != settings:
        diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        print(f"error: {path} was written with other settings ({', '.join(diff)} differ); "
              "use --restart to overwrite it or another --out", file=sys.stderr)
        raise SystemExit(2)
    done = defaultdict(list)
    for r in recs:
        r = dict(r)
        for k in ERROR_KEYS:
            if k in r and r[k] is None:
                r[k] = float("inf")
        done[r["id"]].append(r)
    names = set(settings["methods"])
    return {pid: rs for pid, rs in done.items() if {r["method"] for r in rs} == names}


def write_plots(records: list[dict], out: Path, method_names: list[str]) -> list[Path]:
    """curves_<kind>.png per kind present: per dataset, the cumulative error curves and (homography) MMA."""
    paths = []
    by_kind = defaultdict(list)
    for r in records:
        by_kind[r["kind"]].append(r)
    for kind, recs in sorted(by_kind.items()):
        datasets = sorted({r["dataset"] for r in recs})
        panels = {}
        for ds in datasets:
            sub = [r for r in recs if r["dataset"] == ds]
            if kind == "homography":
                x = np.arange(1, 11)
                panels[f"{ds}: corner error <= x px"] = {
                    m: viz.cumulative_curve([r["corner_error"] for r in sub if r["method"] == m], x)
                    for m in method_names}
                panels[f"{ds}: MMA at x px"] = {
                    m: (x, np.mean([r["mma"] for r in sub if r["method"] == m], axis=0))
                    for m in method_names}
            elif kind == "pose":
                x = np.arange(1, 21)
                panels[f"{ds}: pose error <= x deg"] = {
                    m: viz.cumulative_curve([r["pose_error"] for r in sub if r["method"] == m], x)
                    for m in method_names}
            else:
                x = np.arange(1, 11)
                panels[f"{ds}: mean epipolar error of GT < x px"] = {
                    m: viz.cumulative_curve([r["f_error"] for r in sub if r["method"] == m], x)
                    for m in method_names}
        p = out / f"curves_{kind}.png"
        viz.plot_curves(panels, p, title=f"{kind} ({len(recs) // max(1, len(method_names))} pairs)",
                        ncols=2 if kind == "homography" else 3)
        paths.append(p)
    return paths


def _example_caption(name: str, rec: dict) -> list[str]:
    line = f"{name}: {rec['n_matches']} matches"
    if rec["kind"] == "homography":
        line += f", corner err {rec['corner_error']:.2f}px"
    elif rec["kind"] == "pose":
        line += f", pose err {rec['pose_error']:.2f}deg"
    else:
        line += f", F err {rec['f_error']:.2f}px"
    return [rec["id"], line]


def write_examples(examples: list[dict], out: Path, method_names: list[str]) -> Path | None:
    """match_grid.png: rows = example pairs, columns = methods; each picture also in matches/."""
    if not examples:
        return None
    rows, caps = [], []
    for ex in examples:
        row, cap = [], []
        for name in method_names:
            m, rec = ex["matches"][name], ex["scores"][name]
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{ex['pair'].id}__{name}")
            text = _example_caption(name, rec)
            pic = viz.draw_matches(*ex["images"], m["keypoints0"], m["keypoints1"], m["confidence"],
                                   max_lines=EXAMPLE_LINES)
            viz.save_png(viz.annotate(pic.copy(), text), out / "matches" / f"{safe}.png")
            if "topic_map0" in m:  # TopicFM: the covisible topics of the pair
                viz.draw_topics(*ex["images"], m["topic_map0"], m["topic_map1"], m["covisible_topics"],
                                path=out / "topics" / f"{safe}.png", title=f"{name}: covisible topics")
            row.append(pic)
            cap.append(text)
        rows.append(row)
        caps.append(cap)
    return viz.match_grid(rows, captions=caps, path=out / "match_grid.png")


def pick_examples(pairs: list, n: int) -> set[str]:
    """Ids of up to n example pairs: the first pair of each (kind, dataset, category) group, taken
    round-robin over the kinds so that every kind present is shown."""
    firsts = defaultdict(list)
    seen = set()
    for p in pairs:
        g = (p.kind, p.dataset, p.category)
        if g not in seen:
            seen.add(g)
            firsts[p.kind].append(p.id)
    chosen, queues = [], [list(v) for _, v in sorted(firsts.items())]
    while len(chosen) < n and any(queues):
        for q in queues:
            if q and len(chosen) < n:
                chosen.append(q.pop(0))
    return set(chosen)


# ----------------------------------------------------------------------------- methods and CLI


def build_methods(args) -> tuple[dict, dict]:
    """{label: method} and {label: description}, in the order of --methods."""
    return methods_mod.build_methods(args.methods, weights=args.weights,
                                     random_preset=args.preset if args.random_weights else None, seed=args.seed)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", help="TopicFM checkpoint folder (Matcher.from_checkpoint)")
    ap.add_argument("--random-weights", action="store_true", help="TopicFM with random weights (smoke test)")
    ap.add_argument("--preset", default="small", help="preset for --random-weights (default small)")
    ap.add_argument("--manifest", help="dev-set manifest.json")
    ap.add_argument("--hpatches", help="HPatches full-sequences root (v_*/i_* folders)")
    ap.add_argument("--scene-info", help="LoFTR scene-info index (MegaDepth npz/txt, ScanNet test.npz)")
    ap.add_argument("--scene-info-dataset", default="auto", choices=["auto", "megadepth", "scannet"])
    ap.add_argument("--data-root", help="image root for --scene-info")
    ap.add_argument("--out", default="runs/eval", help="output folder (default runs/eval)")
    ap.add_argument("--methods", default="topicfm,sift,orb", help="comma list of topicfm, sift, orb")
    ap.add_argument("--limit", type=int, default=None, help="only the first N pairs (after --select)")
    ap.add_argument("--select", help="regex on pair ids, e.g. 'hpatches|wxbs'")
    ap.add_argument("--kinds", help="comma list of homography, pose, correspondences")
    ap.add_argument("--multiple", type=int, default=16,
                    help="floor resized sides to this multiple (default 16, the FPN multiple)")
    ap.add_argument("--max-size", type=int, default=None,
                    help="cap the longer side after the protocol resize (quick runs; NOT the protocol)")
    ap.add_argument("--f-method", default="magsac", choices=sorted(geo.F_METHODS), help="F estimator (WxBS)")
    ap.add_argument("--seed", type=int, default=0, help="cv2.setRNGSeed before every solver call")
    ap.add_argument("--n-examples", type=int, default=6, help="example pairs in match_grid.png")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--strict", action="store_true",
                    help="refuse to run (exit 2) when any pair has a problem, instead of skipping it")
    ap.add_argument("--restart", action="store_true",
                    help="ignore an earlier results.json in --out (default: continue it, same settings)")
    return ap.parse_args(argv)


def main(argv=None, extra_methods: dict | None = None) -> dict:
    """CLI entry; extra_methods ({label: method}) lets tests add methods. Returns the JSON document."""
    args = parse_args(argv)
    keep_freed_memory()  # before the first JAX computation, see topicfm_jax.utils.host_memory
    pairs, problems = collect_pairs(args)
    if problems:
        print(f"{len(problems)} input problem(s); "
              f"{'refusing (--strict)' if args.strict else 'these pairs are skipped'}:", file=sys.stderr)
        for pid, msg in problems:
            print(f"  skip {pid}: {msg}", file=sys.stderr)
        if args.strict:
            raise SystemExit(2)
    if not pairs:
        print("error: no valid pair left to evaluate", file=sys.stderr)
        raise SystemExit(2)
    methods, about = build_methods(args)
    for label, m in (extra_methods or {}).items():
        methods[label] = m
        about[label] = getattr(m, "__doc__", None) or label
    if not methods:
        raise SystemExit("no methods: --methods is empty")
    names = list(methods)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = run_settings(args, names)
    results = out / "results.json"
    done = {} if args.restart else load_previous(results, settings)
    done = {p.id: done[p.id] for p in pairs if p.id in done}
    if done:
        print(f"continuing {results}: {len(done)} of {len(pairs)} pairs already done "
              "(--restart to recompute)", file=sys.stderr)
    skipped = [{"id": pid, "stage": "input", "reason": msg} for pid, msg in problems]

    notes = []
    if args.random_weights:
        notes.append(f"TopicFM uses RANDOM weights (preset {args.preset}): not a trained model")
    if args.max_size:
        notes.append(f"--max-size {args.max_size}: images capped below the protocol size (not the protocol)")
    meta = {
        "argv": sys.argv if argv is None else list(argv),
        "methods": about,
        "random_weights": bool(args.random_weights),
        "notes": notes,
        "opencv": cv2.__version__,
        "f_method": args.f_method,
        "multiple": args.multiple,
        "max_size": args.max_size,
        "inf_as": "null (a failed estimate: infinite error)",
        "settings": settings,
    }

    def save(records, run_skipped, summ=None):
        write_json_atomic(results, {"meta": {**meta, "complete": summ is not None}, "summary": summ or {},
                                    "pairs": records, "skipped": skipped + run_skipped})

    records, examples, run_skipped = evaluate(pairs, methods, args, progress=not args.no_progress,
                                              done=done, on_pair=save)
    summ = summaries(records)
    n_skip = len(skipped) + len(run_skipped)
    header = "\n".join([f"TopicFM evaluation: {len(pairs) - len(run_skipped)} pairs"
                        + (f" ({n_skip} skipped, see results.json)" if n_skip else "")
                        + f", methods: {', '.join(names)}"] + [f"NOTE: {n}" for n in notes])
    table = format_tables(summ, names, header)
    print(table)
    save(records, run_skipped, summ)
    doc = {"meta": {**meta, "complete": True}, "summary": summ, "pairs": records,
           "skipped": skipped + run_skipped}
    (out / "tables.txt").write_text(table + "\n")
    write_plots(records, out, names)
    write_examples(examples, out, names)
    print(f"\nwrote {out}/results.json, tables.txt, curves_*.png, match_grid.png", file=sys.stderr)
    return doc


if __name__ == "__main__":
    main()
