"""Retrieval benchmark: how well TopicFM's global descriptors find the covisible images of a mixed folder, what
the ranking costs at 10,000 images, and SfM of Herz-Jesus-P25 from retrieval pairs against every pair.

    python -m benchmarks.retrieval                       # the mixed folder and the P25 runs (shipped lite)
    python -m benchmarks.retrieval --no-sfm --json r.json
    python -m benchmarks.retrieval --smoke               # a few images, no SfM (the test)

The mixed folder: the three multi-view dev scenes (`manifest.json`, `manifest_p25.json`: 44 images) with the
316 training photos as distractors. Every image gets its descriptors from one backbone pass at the `sfm`
protocol's size (the three kinds of `sfm.retrieval.descriptors` from the same features). A pair of one scene's
images is covisible when their views overlap: a 10 x 10 grid of each camera's rays, cut at the scene's depth
(the point nearest to every optical axis), lands inside the other camera's image for at least `OVERLAP` of
both. Per kind and K (5, 10, 20): precision (the share of a scene image's K retrieved that are covisible) and
recall (the share of its covisible images among them), averaged over the scene images. The ranking of 10,000
random descriptors of the same size is timed. Then `reconstruct` of P25 alone with `--retrieval 5/10/20` and
exhaustively (the default refinement; the raw matches of the exhaustive run are reused, each retrieval run's
matching time is its pairs' share of the measured exhaustive matching): pose AUC@1/2/5 and seconds (matching,
the stages after it, and the rest of the run: the network's loading and the retrieval's backbone passes).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SCENES = (("manifest.json", "strecha/fountain_p11"), ("manifest.json", "strecha/herz_jesu_p8"),
          ("manifest_p25.json", "strecha/herzjesu_p25"))
KS = (5, 10, 20)
OVERLAP = 0.3


def scenes():
    from topicfm_jax.data.manifest import read_scenes

    out = []
    for manifest, sid in SCENES:
        out += [s for s in read_scenes(DATA / manifest)[0] if s.id == sid]
    return out


def axes_point(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every line centre_i + s axis_i."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, a in zip(centres, axes):
        P = np.eye(3) - np.outer(a, a)
        A += P
        b += P @ c
    return np.linalg.solve(A, b)


def covisible(gt_model) -> dict[str, set[str]]:
    """{image: the images whose views overlap it} from a ground-truth COLMAP model (module doc)."""
    ims = {im.name: im for im in gt_model.images.values()}
    cams = {n: gt_model.cameras[im.camera_id] for n, im in ims.items()}
    poses = {n: (np.asarray(im.cam_from_world().rotation.matrix()), np.asarray(im.cam_from_world().translation))
             for n, im in ims.items()}
    centres = {n: -R.T @ t for n, (R, t) in poses.items()}
    target = axes_point(np.stack(list(centres.values())), np.stack([R[2] for R, _ in poses.values()]))
    grid = {}
    for n, cam in cams.items():
        R, t = poses[n]
        u, v = np.meshgrid(np.linspace(0.05, 0.95, 10) * cam.width, np.linspace(0.05, 0.95, 10) * cam.height)
        rays = np.asarray(cam.cam_from_img(np.stack([u.ravel(), v.ravel()], 1)))
        rays = np.c_[rays, np.ones(len(rays))] @ R  # world directions
        depth = np.linalg.norm(target - centres[n])
        grid[n] = centres[n] + rays / np.linalg.norm(rays, axis=1, keepdims=True) * depth

    def inside(points, n):
        R, t = poses[n]
        c = points @ R.T + t
        xy = np.asarray(cams[n].img_from_cam(c))
        w, h = cams[n].width, cams[n].height
        ok = (c[:, 2] > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        return ok.mean()

    out = {n: set() for n in ims}
    for a in ims:
        for b in ims:
            if a < b and min(inside(grid[a], b), inside(grid[b], a)) >= OVERLAP:
                out[a].add(b)
                out[b].add(a)
    return out


def mixed_folder(root: Path, distractors: int | None) -> tuple[list[str], dict[str, set[str]]]:
    """Symlinks of the scenes' images (scene/<id>/...) and the training photos (distractors/...) in `root` ->
    (names, {scene image: covisible scene images})."""
    from topicfm_jax.sfm.io.images import list_images
    from topicfm_jax.sfm.mapping.colmap import read_model

    truth = {}
    for s in scenes():
        sub = root / "scene" / s.id.split("/")[-1]
        sub.mkdir(parents=True, exist_ok=True)
        co = covisible(read_model(s.gt_model))
        for n in co:
            if not (sub / n).is_symlink():  # a rerun in the same --work
                (sub / n).symlink_to(Path(s.images).resolve() / n)
        prefix = f"scene/{s.id.split('/')[-1]}/"
        truth.update({prefix + n: {prefix + m for m in others} for n, others in co.items()})
    photos = [n for n in list_images(DATA / "train_photos")][:distractors]
    for n in photos:
        (root / "distractors" / n).parent.mkdir(parents=True, exist_ok=True)
        if not (root / "distractors" / n).is_symlink():
            (root / "distractors" / n).symlink_to((DATA / "train_photos" / n).resolve())
    return list_images(root), truth


def scene_of(name: str) -> str:
    """'scene/herz_jesu_p8/0001.jpg' -> 'herz_jesu_p8'; a distractor -> 'distractors'."""
    parts = name.split("/")
    return parts[1] if parts[0] == "scene" else parts[0]


def ranking_scores(names: list[str], desc: np.ndarray, truth: dict[str, set[str]], k: int) -> dict:
    """Each scene image's K nearest (centred descriptors, itself excluded) scored against `truth`, averaged
    over the scene images: precision (covisible among the K), recall (of its covisible images), same_scene
    (of its scene, covisible or not), best_precision (min(K, covisible) / K: what a perfect ranking gets),
    and the precision per scene."""
    from topicfm_jax.sfm.retrieval.ranking import centred, top_k

    x = centred(desc)
    idx, _ = top_k(x, x, k, exclude_self=True)
    rows = []
    for i, n in enumerate(names):
        if n not in truth:  # a distractor: no covisible images to find
            continue
        got = {names[j] for j in idx[i]}
        hit = len(got & truth[n])
        rows.append((scene_of(n), hit / k, hit / max(1, len(truth[n])),
                     sum(scene_of(m) == scene_of(n) for m in got) / k, min(k, len(truth[n])) / k))
    scenes = sorted({r[0] for r in rows})
    mean = np.mean([r[1:] for r in rows], axis=0)
    return {"precision": float(mean[0]), "recall": float(mean[1]), "same_scene": float(mean[2]),
            "best_precision": float(mean[3]),
            "per_scene": {s: float(np.mean([r[1] for r in rows if r[0] == s])) for s in scenes}}


def ranking_seconds(n: int, d: int, k: int = 20) -> float:
    from topicfm_jax.sfm.retrieval.ranking import centred, top_k

    x = centred(np.random.default_rng(0).normal(size=(n, d)).astype(np.float32))
    t = time.perf_counter()
    top_k(x, x, k, exclude_self=True)
    return time.perf_counter() - t


def retrieval_study(matcher, root: Path, distractors: int | None) -> dict:
    from topicfm_jax.sfm.io.images import read_gray
    from topicfm_jax.sfm.retrieval.descriptors import KINDS, global_descriptor, topic_tokens

    names, truth = mixed_folder(root / "mixed", distractors)
    saved = root / "descriptors.npz"  # a rerun in the same --work scores them again without the network
    if saved.exists() and list(np.load(saved)["names"]) == names:
        with np.load(saved) as f:
            desc, extract_s = {k: list(f[k]) for k in KINDS}, float(f["extract_s"])
    else:
        seeds, scaled = topic_tokens(matcher)
        desc = {k: [] for k in KINDS}
        t = time.perf_counter()
        for n in names:
            feats = matcher.extract(read_gray(root / "mixed", n), n)
            for k in KINDS:
                desc[k].append(global_descriptor(feats, seeds, scaled, k))
        extract_s = time.perf_counter() - t
        np.savez(saved, names=np.asarray(names), extract_s=extract_s, **{k: np.stack(v) for k, v in desc.items()})
    rows = []
    for kind in KINDS:
        d = np.stack(desc[kind])
        for k in KS:
            rows.append({"descriptor": kind, "k": k, **ranking_scores(names, d, truth, k)})
    dim = len(desc["mean+topics"][0])
    return {"images": len(names), "scene_images": len(truth), "covisible_pairs": sum(map(len, truth.values())) // 2,
            "descriptor_s_per_image": extract_s / len(names), "rows": rows,
            "ranking_10000_s": ranking_seconds(10000, dim), "descriptor_dims": {k: len(desc[k][0]) for k in KINDS}}


def seed_store(raw: Path, out: Path, argv: list[str]) -> None:
    """out/raw_matches.h5: a copy of `raw` (every pair of the scene, made with the shipped weights under another
    label, e.g. the evaluation's) labelled with the settings `topicfm-jax <argv>` stores, so that it finds them."""
    import h5py

    from topicfm_jax.cli.main import build_parser
    from topicfm_jax.cli.sfm import build_sfm_matcher
    from topicfm_jax.sfm.matching.store import matcher_settings

    want = matcher_settings(*build_sfm_matcher(build_parser().parse_args(argv))[:2])
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(raw, out / "raw_matches.h5")
    with h5py.File(out / "raw_matches.h5", "a") as f:
        have = json.loads(f.attrs["settings"])
        if {k: v for k, v in have.items() if k != "weights"} != {k: v for k, v in want.items() if k != "weights"}:
            raise SystemExit(f"{raw} holds matches made with other settings than {argv}")
        f.attrs["settings"] = json.dumps(want, sort_keys=True)


def sfm_runs(root: Path, progress: bool, raw: Path | None = None, resize: int | None = None) -> list[dict]:
    """reconstruct of P25 exhaustively, then with --retrieval 5/10/20 on its raw matches (module doc); `raw`: a
    store of the exhaustive pairs to start from (its matching time is then the store's own, not measured);
    `resize`: reconstruct's --resize (the longer side matched; default the sfm protocol's, the images' own)."""
    import contextlib
    import io

    from topicfm_jax.cli.main import main as cli
    from topicfm_jax.evaluation.metrics import error_auc
    from topicfm_jax.evaluation.multiview import relative_pose_errors
    from topicfm_jax.sfm.mapping.colmap import read_model, world_to_camera

    scene = scenes()[-1]
    gt = world_to_camera(read_model(scene.gt_model))
    runs, base = [], None
    for k in (None, *KS):
        out = root / f"p25_{k or 'exhaustive'}"
        if base is not None:
            out.mkdir(parents=True, exist_ok=True)
            shutil.copy(base / "raw_matches.h5", out / "raw_matches.h5")
        argv = ["reconstruct", str(scene.images), str(out)] + (["--retrieval", str(k)] if k else [])
        argv += ([] if progress else ["--no-progress"]) + (["--resize", str(resize)] if resize else [])
        if k is None and raw is not None:
            seed_store(raw, out, argv)
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            cli(argv)
        wall = time.perf_counter() - t
        summary = json.loads((out / "summary.json").read_text())
        model = read_model(out / "model") if (out / "model").exists() else None
        errs = relative_pose_errors(world_to_camera(model) if model is not None else {}, gt)
        auc = error_auc(errs, (1, 2, 5))
        sec = summary["seconds"]
        row = {"pairs": "exhaustive" if k is None else f"retrieval {k}", "num_pairs": summary["pairs"],
               "registered": summary["registered"], **{a: 100 * v for a, v in auc.items()},
               "mapping_s": sec["total"] - sec["matching"],  # merge, refinement, database, verification, mapper
               "other_s": wall - sec["total"]}  # loading the network, and the retrieval's backbone passes
        if base is None:
            base, per_pair = out, sec["matching"] / max(1, summary["pairs"])
            row["matching_s"] = sec["matching"]
        else:
            row["matching_s"] = per_pair * summary["pairs"]  # its pairs at the exhaustive run's seconds a pair
        runs.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return runs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", help="work folder (default: a temporary one)")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--no-sfm", action="store_true", help="only the retrieval on the mixed folder")
    ap.add_argument("--smoke", action="store_true", help="10 distractors, a 320 px matcher, no SfM (the test)")
    ap.add_argument("--raw-matches", help="P25's exhaustive raw_matches.h5 made with the shipped lite weights "
                                          "(e.g. by eval.py's multiview kind): reused, its matching time not measured")
    ap.add_argument("--matching-s-per-pair", type=float, help="with --raw-matches: the seconds a pair took")
    ap.add_argument("--resize", type=int, help="the SfM runs' longer side (default: the images' own, 1536)")
    args = ap.parse_args(argv)
    from topicfm_jax import Matcher
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="retrieval_"))
    matcher = apply_protocol(Matcher.default(), PROTOCOLS["sfm"], 320 if args.smoke else None)
    out = {"retrieval": retrieval_study(matcher, work, 10 if args.smoke else None)}
    r = out["retrieval"]
    print(f"{r['images']} images ({r['scene_images']} of the scenes, {r['covisible_pairs']} covisible pairs), "
          f"descriptors {r['descriptor_s_per_image']:.2f} s an image, ranking 10,000: {r['ranking_10000_s']:.2f} s")
    print("| descriptor | " + " | ".join(f"P@{k} / R@{k}" for k in KS) + " |")
    print("|---|" + "---|" * len(KS))
    for kind in r["descriptor_dims"]:
        cells = [f"{row['precision']:.3f} / {row['recall']:.3f}" for row in r["rows"] if row["descriptor"] == kind]
        print(f"| {kind} ({r['descriptor_dims'][kind]}) | " + " | ".join(cells) + " |")
    best = [f"{row['best_precision']:.3f}" for row in r["rows"] if row["descriptor"] == "mean"]
    print("| a perfect ranking | " + " | ".join(f"{b} / 1" for b in best) + " |")
    scenes = sorted(r["rows"][0]["per_scene"])
    print("\n| descriptor, K | same scene | " + " | ".join(f"P ({s})" for s in scenes) + " |")
    print("|---|---|" + "---|" * len(scenes))
    for row in r["rows"]:
        print(f"| {row['descriptor']}, {row['k']} | {row['same_scene']:.3f} | "
              + " | ".join(f"{row['per_scene'][s]:.3f}" for s in scenes) + " |")
    if not (args.no_sfm or args.smoke):
        out["sfm"] = sfm_runs(work, progress=False, raw=Path(args.raw_matches) if args.raw_matches else None,
                              resize=args.resize)
        if args.matching_s_per_pair:
            for row in out["sfm"]:
                row["matching_s"] = args.matching_s_per_pair * row["num_pairs"]
        print("| P25 pairs | pairs | registered | AUC@1 / 2 / 5 | matching s | after matching s | other s |")
        print("|---|---|---|---|---|---|---|")
        for row in out["sfm"]:
            print(f"| {row['pairs']} | {row['num_pairs']} | {row['registered']}/25 | {row['auc@1']:.2f} / "
                  f"{row['auc@2']:.2f} / {row['auc@5']:.2f} | {row['matching_s']:.0f} | {row['mapping_s']:.0f} | "
                  f"{row['other_s']:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
