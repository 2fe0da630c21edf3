"""The multi-view benchmark kind: SfM from scratch and leave-one-out localization on scenes with
ground-truth cameras (the manifest's `scenes`), TopicFM beside COLMAP's SIFT through the same mapper
and the same localizer.

Per scene and method:
- every pair of images is matched once (TopicFM: `sfm.matching.pair_matching`, one backbone pass per image; SIFT:
  pycolmap's extraction and exhaustive matching, its matches read back as coordinates), giving raw
  matches per pair; everything after that is the same code for both methods;
- SfM from scratch: keypoints merged (`sfm.keypoints.merge`), the track refinement of TopicFM's keypoints
  (`sfm.refinement`, each mode of --refine a row of its own, all from the same matches), COLMAP database,
  two-view verification, pycolmap's incremental mapper. Reported: registered images, points, track length,
  reprojection error and the relative-pose AUC@1/2/5/10/20 deg over all image pairs against the ground
  truth (the error of a pair is max(rotation angle, angle between the translation directions); a pair
  with an unregistered image counts as failed; scale-free, the IMC-style measure);
- localization, leave one out: for each image q, the other images are triangulated from their
  ground-truth poses with the matches among them only (refined as in SfM), then q is localized from its
  matches with them (`sfm.localization.localize`; with a refinement, q's keypoints adjusted to the model's tracks).
  Reported: the recall at (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) (Aachen's thresholds; positions
  in the scene's units) and the median position and rotation errors.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from topicfm_jax.evaluation.methods import load_topicfm
from topicfm_jax.evaluation.metrics import error_auc
from topicfm_jax.geometry import angle_error_rotation
from topicfm_jax.sfm.errors import require_pycolmap
from topicfm_jax.sfm.io.images import list_images
from topicfm_jax.sfm.keypoints.merge import scene_keypoints
from topicfm_jax.sfm.localization.absolute_pose import QueryRefiner, localize
from topicfm_jax.sfm.mapping import colmap
from topicfm_jax.sfm.mapping.colmap import model_stats, read_model, subset_model, world_to_camera
from topicfm_jax.sfm.matching.pair_matching import match_pairs
from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs
from topicfm_jax.sfm.pipeline import SfmOptions, load_raw, map_scene
from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol
from topicfm_jax.sfm.refinement.keypoint_adjustment import follow_keypoints
from topicfm_jax.sfm.refinement.options import DEFAULT_QUERY_MODE
from topicfm_jax.utils.strict_json import write_json

log = logging.getLogger(__name__)

AUC_THRESHOLDS_DEG = (1, 2, 5, 10, 20)
LOC_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # (metres, degrees)
DESCRIPTION = (
    "- multiview (the manifest's `scenes`, only with --kinds multiview: photos + a COLMAP model of ground-truth\n"
    "  cameras): every pair matched once at the images' own size (TopicFM: the sfm protocol, longer side <= 1600,\n"
    "  never upscaled). SfM from scratch (COLMAP's incremental mapper): registered images, reprojection error,\n"
    "  relative-pose AUC@1/2/5/10/20 deg over all pairs (an unregistered image fails its pairs). Leave-one-out\n"
    "  localization (the others triangulated from their GT poses): recall at (0.25 m, 2 deg), (0.5 m, 5 deg),\n"
    "  (5 m, 10 deg) and median errors. SIFT is COLMAP's, through the same mapper and localizer. --refine\n"
    "  none,rba,ka+ba: TopicFM's track refinement (sfm.refinement), each mode a row from the same matches.")


def relative_pose_errors(est: dict, gt: dict) -> list[float]:
    """Errors (deg) over all pairs of the ground-truth images: max(rotation, translation direction)
    of the relative pose, np.inf when either image has no estimated pose."""
    names = sorted(gt)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if a not in est or b not in est:
                out.append(float("inf"))
                continue
            (Re, te), (Rg, tg) = (_relative(P, a, b) for P in (est, gt))
            n = np.linalg.norm(te) * np.linalg.norm(tg)
            et = float(np.rad2deg(np.arccos(np.clip(te @ tg / n, -1.0, 1.0)))) if n > 0 else float("inf")
            out.append(max(angle_error_rotation(Re, Rg), et))
    return out


def _relative(poses: dict, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    Ra, ta = poses[a]
    Rb, tb = poses[b]
    R = Rb @ Ra.T
    return R, tb - R @ ta


def localization_error(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in the model's units, rotation angle in degrees) of a world-to-camera pose."""
    c, c_gt = -R.T @ t, -R_gt.T @ t_gt
    return float(np.linalg.norm(c - c_gt)), angle_error_rotation(R, R_gt)


def localization_recall(errors: list[tuple[float, float]]) -> dict[str, float]:
    """Share of queries within each (metres, degrees) threshold of LOC_THRESHOLDS."""
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    return {f"{m:g}m_{d:g}deg": float(np.mean((e[:, 0] <= m) & (e[:, 1] <= d))) if len(e) else 0.0
            for m, d in LOC_THRESHOLDS}


def focal_length(camera) -> float:
    """The mean focal length of a pycolmap camera (its focal-length parameters)."""
    return float(np.mean([camera.params[i] for i in camera.focal_length_idxs()]))


def matched_keypoints(sk, name: str) -> int:
    """Keypoints of image `name` that take part in at least one match of the scene keypoints `sk`."""
    used = np.zeros(len(sk.keypoints.get(name, ())), bool)
    for (a, b), m in sk.matches.items():
        if a == name and len(m):
            used[m[:, 0]] = True
        elif b == name and len(m):
            used[m[:, 1]] = True
    return int(used.sum())


def align_to_gt(est: dict, gt: dict) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R [3, 3], t [3]) with X_gt = s R X_est + t, for {name: (R, t) world to camera} of the same images: R the
    rotation that best maps the estimated camera orientations onto the ground truth's (the chordal mean of
    R_est_i^T R_gt_i, well posed even when the cameras stand on a line, where their centres alone leave a
    rotation about that line free), then s and t by least squares on the camera centres."""
    names = sorted(est)
    M = sum(est[n][0].T @ gt[n][0] for n in names)
    U, _, Vt = np.linalg.svd(M)
    Rm = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt  # R_est^T R_gt ~ Rm for every image
    R = Rm.T  # X_gt = s R X_est + t: camera rotation R_gt = R_est R^T
    c_est = np.stack([-est[n][0].T @ est[n][1] for n in names]) @ R.T
    c_gt = np.stack([-gt[n][0].T @ gt[n][1] for n in names])
    a, b = c_est - c_est.mean(0), c_gt - c_gt.mean(0)
    s = float((a * b).sum() / max((a * a).sum(), 1e-30))
    return s, R, c_gt.mean(0) - s * c_est.mean(0)


def image_diagnostics(model, gt_model, names: list[str], before, after) -> list[dict]:
    """Per image of the scene, to trace a drop of the pose AUC to the images behind it: registered or not, the
    rotation error (deg) and the camera-centre error (the scene's units) after the model is aligned to the ground
    truth (`align_to_gt`, all registered images), the relative focal-length
    error (estimated / GT - 1), the keypoints in a match before (`before`: scene keypoints as merged) and after
    the refinement (`after`), and the image's observations in the model (points2D with a 3D point)."""
    gt = world_to_camera(gt_model)
    est = world_to_camera(model) if model is not None else {}
    common = [n for n in names if n in est and n in gt]
    align = None
    if len(common) >= 2:
        align = align_to_gt({n: est[n] for n in common}, {n: gt[n] for n in common})
    gt_images = {im.name: im for im in gt_model.images.values()}
    model_images = {im.name: im for im in model.images.values()} if model is not None else {}
    out = []
    for n in names:
        rec = {"name": n, "registered": n in est, "keypoints_matched_before": matched_keypoints(before, n),
               "keypoints_matched_after": matched_keypoints(after, n)}
        if n in est and n in gt:
            im = model_images[n]
            rec["observations"] = int(im.num_points3D)
            rec["focal_error"] = focal_length(model.cameras[im.camera_id]) / focal_length(
                gt_model.cameras[gt_images[n].camera_id]) - 1.0
            if align is not None:
                s, Ra, ta = align
                R, t = est[n]
                R_al, c_al = R @ Ra.T, s * Ra @ (-R.T @ t) + ta  # the aligned camera: rotation and centre
                R_gt, t_gt = gt[n]
                rec["rotation_error_deg"] = angle_error_rotation(R_al, R_gt)
                rec["centre_error"] = float(np.linalg.norm(c_al + R_gt.T @ t_gt))
        out.append(rec)
    return out


# ----------------------------------------------------------------------------- raw matches per method


def topicfm_raw_matches(matcher, image_dir: Path, names: list[str], work: Path, weights: str,
                        progress: bool) -> tuple[dict, dict]:
    """TopicFM matches of every pair (`sfm.matching.pair_matching`, resumable in work/raw_matches.h5) -> (raw, info)."""
    pairs = exhaustive_pairs(names)
    with MatchStore(work / MAIN_FILE, matcher_settings(matcher, weights)) as store:
        stats = match_pairs(matcher, image_dir, pairs, store, progress=progress, desc="TopicFM pairs")
        raw = load_raw(store, pairs)
    return raw, {"matching_s": stats.seconds, "extracted": stats.extracted, "pairs_matched": stats.pairs_matched,
                 "skipped_images": stats.skipped_images}


def sift_raw_matches(image_dir: Path, names: list[str], work: Path) -> tuple[dict, dict]:
    """COLMAP's SIFT (pycolmap extract_features + match_exhaustive, default options, CPU) -> (raw, info):
    every pair's (unverified) matches as coordinates in our pixel convention, scores 1."""
    pycolmap = require_pycolmap()
    t0 = time.perf_counter()
    db = colmap.new_database(work / "sift.db")
    with colmap.quiet_logs():
        pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=colmap.camera_mode("auto"),
                                  device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    raw = {}
    with pycolmap.Database.open(db) as d:
        ims = {im.image_id: im.name for im in d.read_all_images()}
        kps = {iid: np.asarray(d.read_keypoints(iid))[:, :2] - colmap.COLMAP_OFFSET for iid in ims}
        order = {n: i for i, n in enumerate(names)}
        for i, a in ims.items():
            for j, b in ims.items():
                if order[a] >= order[b] or not d.exists_matches(i, j):
                    continue
                m = np.asarray(d.read_matches(i, j), np.int64).reshape(-1, 2)
                raw[(a, b)] = (kps[i][m[:, 0]], kps[j][m[:, 1]], np.ones(len(m), np.float32))
    return raw, {"matching_s": time.perf_counter() - t0, "extracted": len(ims), "pairs_matched": len(raw)}


# ----------------------------------------------------------------------------- the two tasks


def scene_options(opts, refiner):
    """`opts` (SfmOptions) with the refinement of `refiner` ((DenseMaps, RefineOptions) or None: none)."""
    from topicfm_jax.sfm.refinement.options import RefineOptions

    return dataclasses.replace(opts, refine=RefineOptions(mode="none") if refiner is None else refiner[1])


def sfm_from_scratch(raw: dict, image_dir: Path, names: list[str], gt_model, work: Path, opts, refiner=None,
                     builder=None) -> dict:
    """Mapping from scratch on `raw` matches (refined with `refiner`: (DenseMaps, RefineOptions)), as `reconstruct`
    maps (`sfm.pipeline.map_scene`; `builder`: its mapping step) -> record (model stats, AUC, seconds, the
    refinement's summary, per-image diagnostics)."""
    t0 = time.perf_counter()
    sk = scene_keypoints(raw, opts.merge_radius, opts.merge_position, opts.min_score)
    scene = map_scene(image_dir, names, sk, work, scene_options(opts, refiner), refiner and refiner[0],
                      **({"builder": builder} if builder is not None else {}))
    model, refinement = scene.model, scene.refinement
    errs = relative_pose_errors(world_to_camera(model) if model is not None else {}, world_to_camera(gt_model))
    auc = error_auc(errs, AUC_THRESHOLDS_DEG)
    rec = {**model_stats(model, len(names)).to_dict(), **{f"pose_{k}": v for k, v in auc.items()},
           "median_pose_error_deg": float(np.median(errs)), "keypoints": sk.num_keypoints,
           "verified_pairs": scene.mapping.verified_pairs, "sfm_s": time.perf_counter() - t0,
           "images_detail": image_diagnostics(model, gt_model, names, sk, scene.keypoints)}
    if refinement["mode"] != "none":
        rec["refinement"] = refinement
        rec["refinement_s"] = refinement.get("seconds", 0.0) + refinement.get("model", {}).get("seconds", 0.0)
    return rec


def loo_folds(raw: dict, image_dir: Path, names: list[str], gt_model, work: Path, opts, refiner=None,
              queries: list[str] | None = None):
    """The folds of the leave-one-out localization: for each image q in turn (of `queries`, default every
    name), yield (q, the fold's model: the other images triangulated from their GT poses with the matches
    among them, refined with `refiner` ((DenseMaps, RefineOptions)) as in SfM, or None; q's matches {model
    image: (q's keypoints, the model image's keypoints, where the refinement moved them)}). A fold's files are
    removed when the next is made."""
    for q in names if queries is None else queries:
        others = [n for n in names if n != q]
        fold = {p: v for p, v in raw.items() if q not in p}
        merged = scene_keypoints(fold, opts.merge_radius, opts.merge_position, opts.min_score)
        fold_dir = work / "loo" / q.replace("/", "-")
        scene = map_scene(image_dir, others, merged, fold_dir, scene_options(opts, refiner), refiner and refiner[0],
                          reference=subset_model(gt_model, set(others)))
        model = scene.model
        moved = scene.keypoints.keypoints if model is not None and refiner is not None and refiner[1].enabled \
            else None
        matches = {}
        for (a, b), (k0, k1, s) in raw.items():
            if q in (a, b):
                sel = s >= opts.min_score
                other, (kq, kd) = (b, (k0[sel], k1[sel])) if a == q else (a, (k1[sel], k0[sel]))
                if moved is not None and other in moved:  # on the keypoints they matched, where they are now
                    kd = follow_keypoints(kd, merged.keypoints[other], moved[other], opts.merge_radius)
                matches[other] = (kq, kd)
        yield q, model, matches
        shutil.rmtree(fold_dir, ignore_errors=True)


def gt_cameras(gt_model) -> tuple[dict, dict]:
    """({name: camera}, {name: (R, t) world to camera}) of the ground-truth model's images, for `localize_query`."""
    return {im.name: gt_model.cameras[im.camera_id] for im in gt_model.images.values()}, world_to_camera(gt_model)


def localize_query(model, camera, gt_pose: tuple, q: str, matches: dict, opts, ransac_px: float,
                   query_refiner=None) -> dict:
    """One fold's query localized (`sfm.localization.localize` with its GT `camera`, `query_refiner` a QueryRefiner or
    None) -> its record (success, 2D-3D matches, inliers, position and rotation errors against `gt_pose`
    (R, t), reason, model points)."""
    res = localize(model, camera, q, matches, opts.merge_radius, ransac_px, query_refiner)
    err = (localization_error(res.rotation(), np.asarray(res.tvec), *gt_pose) if res.success
           else (float("inf"), float("inf")))
    return {"name": q, "success": res.success, "num_2d3d": res.num_2d3d, "num_inliers": res.num_inliers,
            "error_m": err[0], "error_deg": err[1], "reason": res.reason,
            "points3D": int(model.num_points3D()) if model is not None else 0}


def loo_summary(queries: list[dict]) -> dict:
    """Recall at LOC_THRESHOLDS and median errors of the queries' records."""
    errors = [(r["error_m"], r["error_deg"]) for r in queries]
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    return {**{f"recall_{k}": v for k, v in localization_recall(errors).items()},
            "median_error_m": float(np.median(e[:, 0])), "median_error_deg": float(np.median(e[:, 1]))}


def leave_one_out(raw: dict, image_dir: Path, names: list[str], gt_model, work: Path, opts,
                  ransac_px: float, refiner=None, query_mode: str = DEFAULT_QUERY_MODE) -> dict:
    """Each image localized against the others triangulated from their GT poses (`loo_folds`) -> record. With
    `refiner` ((DenseMaps, RefineOptions)) each fold's keypoints are refined as in SfM, and with `query_mode`
    "ka" (default: `localize`'s) each query's keypoints adjusted to the model's tracks."""
    t0 = time.perf_counter()
    cams, gt = gt_cameras(gt_model)
    queries = []
    for q, model, matches in loo_folds(raw, image_dir, names, gt_model, work, opts, refiner):
        query_refiner = None if refiner is None or not refiner[1].enabled or query_mode == "none" \
            else QueryRefiner(*refiner, q)
        queries.append(localize_query(model, cams[q], gt[q], q, matches, opts, ransac_px, query_refiner))
    return {**loo_summary(queries), "queries": queries, "loo_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- a run over scenes


@dataclasses.dataclass
class MultiviewMethod:
    """A method of the multiview kind: label, what it is, raw(image_dir, names, work) -> (raw, info), and
    the keypoint merge radius its matches need (0 for a detector: its keypoints are shared by every pair), and
    for TopicFM the dense maps of the track refinement."""
    label: str
    about: str
    raw_matches: object
    merge_radius: float
    maps: object = None  # (image_dir) -> refine.DenseMaps for the track refinement (TopicFM only), else None


def build_multiview_methods(args) -> tuple[list[MultiviewMethod], object, float, list[str]]:
    """(methods, SfmOptions, localization RANSAC px, notes) for eval.py's --methods on scenes.

    topicfm: the `sfm` protocol (`sfm.protocols`: longer side <= 1600, never upscaled); sift: COLMAP's;
    xfeat, xfeat_lg, xfeat_star: `evaluation.xfeat` at the images' own size (xfeat and xfeat_lg keep their
    per-image keypoints: merge radius 0; xfeat_star refines image0's side per pair, so it merges as topicfm);
    --max-size caps the matching size of topicfm and the xfeat methods (SIFT stays at its own);
    orb has no multi-view run (noted)."""
    from topicfm_jax.evaluation.methods import build_xfeat_method
    from topicfm_jax.evaluation.xfeat import XFEAT_METHODS

    proto = PROTOCOLS["sfm"]
    radius = proto.merge_radius if args.merge_radius is None else float(args.merge_radius)
    opts = SfmOptions(merge_radius=radius)
    methods, notes = [], []
    for name in [m.strip() for m in args.methods.split(",") if m.strip()]:
        if name == "topicfm":
            if args.random_weights:
                matcher = load_topicfm(random_preset=args.preset, seed=args.seed, precision=args.precision)
                label = f"topicfm[RANDOM-{args.preset}]"
                weights = f"random:{args.preset}:{args.seed}"
            elif args.weights:
                matcher = load_topicfm(weights=args.weights, precision=args.precision)
                label, weights = "topicfm", str(args.weights)
            else:
                raise SystemExit("method topicfm needs --weights DIR (or --random-weights --preset NAME)")
            side = proto.longer_side if args.max_size is None else min(args.max_size, proto.longer_side)
            matcher = apply_protocol(matcher, proto, resize=side)
            about = (f"TopicFM, weights {weights}, protocol {proto.name} (longer side <= {side}), "
                     f"merge radius {radius:g} px")

            def raw(image_dir, names, work, m=matcher, w=weights):
                return topicfm_raw_matches(m, image_dir, names, work, w, progress=not args.no_progress)

            def maps(image_dir, m=matcher):
                from topicfm_jax.sfm.refinement.dense_maps import DenseMaps

                return DenseMaps("fine", image_dir, m)

            methods.append(MultiviewMethod(label, about, raw, radius, maps))
        elif name == "sift":
            methods.append(MultiviewMethod("sift", "COLMAP SIFT (pycolmap extract_features + match_exhaustive, "
                                           "default options, CPU); its own keypoints (merge radius 0)",
                                           sift_raw_matches, 0.0))
        elif name in XFEAT_METHODS:
            from topicfm_jax.evaluation import xfeat

            _, desc = build_xfeat_method(name)  # without the baselines extra: one line naming it, exit 2
            r = radius if name == "xfeat_star" else 0.0
            size = "the images' own size" if args.max_size is None else f"longer side <= {args.max_size}"
            about = f"{desc}; at {size}, merge radius {r:g} px"

            def raw(image_dir, names, work, n=name):
                return xfeat.xfeat_raw_matches(n, image_dir, names, work, args.max_size,
                                               progress=not args.no_progress)

            methods.append(MultiviewMethod(name, about, raw, r))
        elif name == "orb":
            notes.append("orb has no multi-view run (scenes: topicfm, sift and the xfeat methods)")
        else:
            raise SystemExit(f"unknown method {name!r}; choose from topicfm, sift, orb, {', '.join(XFEAT_METHODS)}")
    return methods, opts, proto.ransac_px, notes


def evaluate_scene(scene, methods: list[MultiviewMethod], out: Path, opts, ransac_px: float,
                   refine_modes: tuple[str, ...] = ("none",), refine=None) -> list[dict]:
    """Both tasks for every method on one scene -> one record per method and refinement mode (`refine_modes`
    of `sfm.refinement.options.MODES`, for the methods that have dense maps; the others "none"). `refine`:
    the RefineOptions whose mode each row replaces (default: RefineOptions())."""
    from topicfm_jax.sfm.refinement.options import RefineOptions

    refine = RefineOptions() if refine is None else refine
    gt_model = read_model(scene.gt_model)
    names = [n for n in list_images(scene.images) if gt_model.find_image_with_name(n) is not None]
    records = []
    for method in methods:
        work = out / "multiview" / scene.id.replace("/", "-") / method.label
        work.mkdir(parents=True, exist_ok=True)
        raw, info = method.raw_matches(scene.images, names, work)
        rec = {"id": scene.id, "dataset": scene.dataset, "kind": "multiview", "method": method.label,
               "images": len(names), "merge_radius": method.merge_radius, **info}
        mopts = dataclasses.replace(opts, merge_radius=method.merge_radius)
        for mode in refine_modes if method.maps is not None else ("none",):
            refiner = None
            if mode != "none":  # fresh maps: each mode's SfM pays for its own, its folds reuse them
                refiner = (method.maps(scene.images), dataclasses.replace(refine, mode=mode))
            r = {**rec, "refine": mode}
            r["sfm"] = sfm_from_scratch(raw, scene.images, names, gt_model, work, mopts, refiner)
            r["localization"] = leave_one_out(raw, scene.images, names, gt_model, work, mopts, ransac_px, refiner)
            records.append(r)
            log.info("%s %s refine %s: %s", scene.id, method.label, mode, summary_line(r))
    return records


def summary_line(rec: dict) -> str:
    s, lo = rec["sfm"], rec["localization"]
    return (f"{s['registered']}/{rec['images']} registered, {s['points3D']} points, "
            f"track {s['mean_track_length']:.2f}, "
            f"reproj {s['mean_reprojection_error']:.3f} px, AUC@"
            + "/".join(f"{t:g}" for t in AUC_THRESHOLDS_DEG) + " "
            + "/".join(f"{100 * s[f'pose_auc@{t:g}']:.1f}" for t in AUC_THRESHOLDS_DEG)
            + (f", refinement {s['refinement_s']:.0f} s" if "refinement_s" in s else "") + "; LOO recall "
            + "/".join(f"{100 * lo[f'recall_{m:g}m_{d:g}deg']:.1f}" for m, d in LOC_THRESHOLDS)
            + f", median {lo['median_error_m']:.3f} m {lo['median_error_deg']:.3f} deg")


TABLE_COLUMNS = (
    ("registered", lambda r: f"{r['sfm']['registered']}/{r['images']}"),
    ("points", lambda r: f"{r['sfm']['points3D']}"),
    ("track", lambda r: f"{r['sfm']['mean_track_length']:.2f}"),
    ("reproj px", lambda r: f"{r['sfm']['mean_reprojection_error']:.3f}"),
    *((f"AUC@{t:g}", lambda r, k=f"pose_auc@{t:g}": f"{100 * r['sfm'][k]:.1f}") for t in AUC_THRESHOLDS_DEG),
    *((f"LOO {m:g}m,{d:g}deg", lambda r, k=f"recall_{m:g}m_{d:g}deg": f"{100 * r['localization'][k]:.1f}")
      for m, d in LOC_THRESHOLDS),
    ("median m", lambda r: f"{r['localization']['median_error_m']:.3f}"),
    ("median deg", lambda r: f"{r['localization']['median_error_deg']:.3f}"),
    ("match s", lambda r: f"{r['matching_s']:.0f}"),
    ("refine s", lambda r: f"{r['sfm']['refinement_s']:.0f}" if "refinement_s" in r["sfm"] else "-"),
)


def format_table(records: list[dict]) -> str:
    """A markdown table: one row per (scene, method, refinement)."""
    head = ["scene", "method", "refine", *(c for c, _ in TABLE_COLUMNS)]
    rows = [[r["id"], r["method"], r.get("refine", "none"), *(f(r) for _, f in TABLE_COLUMNS)] for r in records]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _cell(d: dict, key: str, fmt: str) -> str:
    return fmt.format(d[key]) if d.get(key) is not None else "-"


def format_image_table(records: list[dict]) -> str:
    """A markdown table of the per-image diagnostics (`image_diagnostics`): one row per (scene, method,
    refinement, image): rotation and camera-centre error after the alignment to the ground truth, focal-length
    error, keypoints in a match before and after the refinement, observations in the model."""
    head = ["scene", "method", "refine", "image", "rotation deg", "centre", "focal", "matched before",
            "matched after", "observations"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        for d in r["sfm"].get("images_detail", []):
            cells = [_cell(d, "rotation_error_deg", "{:.3f}"), _cell(d, "centre_error", "{:.4f}"),
                     _cell(d, "focal_error", "{:+.2%}"), str(d["keypoints_matched_before"]),
                     str(d["keypoints_matched_after"]), _cell(d, "observations", "{}")]
            lines.append("| " + " | ".join([r["id"], r["method"], r.get("refine", "none"), d["name"], *cells]) + " |")
    return "\n".join(lines)


def write_results(out: Path, records: list[dict], meta: dict) -> Path:
    """out/multiview.json: {"meta", "scenes": records}; infinite errors (failures) written as null."""
    path = out / "multiview.json"
    write_json(path, {"meta": meta, "scenes": records})
    return path


__all__ = ["AUC_THRESHOLDS_DEG", "LOC_THRESHOLDS", "DESCRIPTION", "relative_pose_errors", "localization_error",
           "localization_recall", "topicfm_raw_matches", "sift_raw_matches", "scene_options",
           "sfm_from_scratch", "loo_folds", "gt_cameras", "localize_query", "loo_summary", "leave_one_out",
           "MultiviewMethod", "evaluate_scene", "summary_line", "format_table", "format_image_table",
           "write_results", "focal_length",
           "matched_keypoints", "align_to_gt", "image_diagnostics"]
