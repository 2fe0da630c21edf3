"""Study: which track refinement, with which constants, holds pose accuracy on scenes it was not chosen on?

Question (issue 46): the refinement's constants were chosen on two dev scenes and it lost pose AUC on two
scenes we do not have. Every constant is chosen here leave-one-scene-out over the three dev scenes
(fountain-P11, Herz-Jesu-P8, Herz-Jesus-P25): chosen on two, reported on the third; pose AUC@1 / 2 / 5
decides, the reprojection error is reported, never optimised.
Answer: docs/sfm-design.md, "Leave one scene out" (the table this study prints).
Also (issue 49, --precision fast --compare): do `fast` matches map the scenes as well as `exact` ones? Answer:
docs/matching.md, "Precision and dtype" (within 0.5 AUC points on every scene).
Date: 2026-12-25. Feeds: docs/sfm-design.md ("Leave one scene out", "Camera sharing"), README's SfM table,
docs/matching.md (fast against exact on the scenes).

    python -m studies.refine_loso --out ../runs/loso                      # every setting of SETTINGS
    python -m studies.refine_loso --out ../runs/loso --settings none,ka+ba --scenes herz_jesu_p25
    python -m studies.refine_loso --out ../runs/loso --report             # the tables from the records
    python -m studies.refine_loso --out ../runs/loso_fast --precision fast --settings none,rba:scale0.5 --no-sift \
        --compare ../runs/loso                                            # `fast` matches against `exact` (issue 49)

Each scene's pairs are matched once (`sfm.matching`, resumable in OUT/<scene>/topicfm/raw_matches.h5) and every setting
maps the same matches from scratch (`evaluation.multiview.sfm_from_scratch`: the refinement, COLMAP's verification and
incremental mapper), one record per (scene, setting) in OUT/<scene>/<setting>.json (a rerun skips the records it has).
The mapper is seeded and repeats itself: settings that hand it the same keypoints (no adjustment before mapping, or the
same one, and the same cameras) share one mapping (`CachedMapping`), and differ only in the step after it. COLMAP SIFT
goes through the same mapper (`sift`). The selection rule (`choose`): among the settings that stay within 0.3 AUC of
`none` at 1, 2 and 5 deg on every scene it is chosen on, the one with the largest smallest gain at AUC@1 over those
scenes; `none` when no setting qualifies.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SCENES = {  # short name -> (manifest, scene id)
    "fountain_p11": ("manifest.json", "strecha/fountain_p11"),
    "herz_jesu_p8": ("manifest.json", "strecha/herz_jesu_p8"),
    "herz_jesu_p25": ("manifest_p25.json", "strecha/herzjesu_p25"),
}
THRESHOLDS = (1, 2, 5)
MAX_LOSS = 0.3  # AUC points (x100) a setting may lose against none at any threshold (issue 46's rule)


@dataclasses.dataclass(frozen=True)
class Setting:
    """A setting of the study: the RefineOptions fields that differ from the default, and the camera mode."""

    name: str
    refine: dict
    camera_mode: str = "auto"


SETTINGS = [  # in the order they run
    Setting("none", {"mode": "none"}),
    Setting("ka+ba", {"mode": "ka+ba"}),
    Setting("wba", {"mode": "wba", "loss_scale_px": 1.0}),
    Setting("ka+wba", {"mode": "ka+wba", "loss_scale_px": 1.0}),
    Setting("ba", {"mode": "ba"}),
    Setting("wba:floor0.1", {"mode": "wba", "sigma_floor_px": 0.1, "loss_scale_px": 1.0}),
    Setting("wba:floor0.4", {"mode": "wba", "sigma_floor_px": 0.4, "loss_scale_px": 1.0}),
    Setting("wba:scale0.5", {"mode": "wba", "loss_scale_px": 0.5}),
    Setting("wba:scale2", {"mode": "wba", "loss_scale_px": 2.0}),
    # every observation weighs about the same:
    Setting("wba:floor10", {"mode": "wba", "sigma_floor_px": 10.0, "loss_scale_px": 1.0}),
    Setting("wba:l2", {"mode": "wba", "loss": "l2", "loss_scale_px": 1.0}),
    # the robust adjustment alone, at each loss scale (0.5 px, chosen here, is `rba`'s default)
    Setting("rba:scale0.5", {"mode": "rba", "loss_scale_px": 0.5}),
    Setting("rba:scale0.25", {"mode": "rba", "loss_scale_px": 0.25}),
    Setting("rba:scale1", {"mode": "rba", "loss_scale_px": 1.0}),
    Setting("rba:scale2", {"mode": "rba", "loss_scale_px": 2.0}),
    Setting("rba:huber", {"mode": "rba", "loss": "huber", "loss_scale_px": 1.0}),
    Setting("wba:floor1", {"mode": "wba", "sigma_floor_px": 1.0, "loss_scale_px": 1.0}),
    Setting("wba:floor10:scale2", {"mode": "wba", "sigma_floor_px": 10.0, "loss_scale_px": 2.0}),
    Setting("wba:floor10:scale0.5", {"mode": "wba", "sigma_floor_px": 10.0, "loss_scale_px": 0.5}),
    Setting("ka+wba:floor10", {"mode": "ka+wba", "sigma_floor_px": 10.0, "loss_scale_px": 1.0}),
    Setting("none:single", {"mode": "none"}, "single"),
    Setting("wba:single", {"mode": "wba", "loss_scale_px": 1.0}, "single"),
    Setting("rba:scale1:single", {"mode": "rba", "loss_scale_px": 1.0}, "single"),
    Setting("ka+ba:single", {"mode": "ka+ba"}, "single"),
    Setting("ka", {"mode": "ka"}),
    Setting("ka+ba:sigma0.2", {"mode": "ka+ba", "max_sigma_px": 0.2}),
    Setting("ka+ba:sigma0.4", {"mode": "ka+ba", "max_sigma_px": 0.4}),
    Setting("ka+ba:stay", {"mode": "ka+ba", "uncertain": "stay"}),
    Setting("ba:stay", {"mode": "ba", "uncertain": "stay"}),
]


def mapping_key(s: Setting) -> str:
    """What the mapper's input depends on: the keypoint adjustment before mapping (if any) and the cameras.
    Settings with the same key map the same keypoints, so the (seeded, repeatable) mapper runs once for them."""
    from topicfm_jax.sfm.refinement.options import RefineOptions

    r = RefineOptions(**s.refine)
    before = "none"
    if r.before_mapping:
        before = json.dumps({"features": r.features, "bound": r.bound_px, "max_cost": r.max_cost,
                             "max_sigma": r.max_sigma_px, "keeps_uncertain": r.keeps_uncertain,
                             "iterations": r.iterations}, sort_keys=True)
    return f"{before}|{s.camera_mode}"


class CachedMapping:
    """The mapping step of `map_scene` (`mapping.build.build_model`'s arguments and result), run once per
    `mapping_key` and its model kept in folder/<n>/ for the settings after it."""

    def __init__(self, folder: Path, key: str):
        self.folder, self.key = Path(folder), key

    def __call__(self, image_dir, names, sk, work_dir, mopts, reference=None):
        import hashlib
        import shutil

        from topicfm_jax.sfm.mapping.build import MappingResult, build_model
        from topicfm_jax.sfm.mapping.colmap import read_model

        d = self.folder / hashlib.sha1(self.key.encode()).hexdigest()[:12]
        if (d / "mapping.json").exists():
            info = json.loads((d / "mapping.json").read_text())
            return MappingResult(read_model(d / "model"), info["verified_pairs"], info["database_s"],
                                 info["verification_s"], info["mapping_s"])
        out = build_model(image_dir, names, sk, work_dir, mopts, reference)
        if out.model is not None:
            shutil.rmtree(d, ignore_errors=True)
            shutil.copytree(Path(work_dir) / "model", d / "model")
            (d / "mapping.json").write_text(json.dumps({"key": self.key, "verified_pairs": out.verified_pairs,
                                                        "database_s": out.database_s,
                                                        "verification_s": out.verification_s,
                                                        "mapping_s": out.mapping_s}))
        return out


def settings_by_name(extra: list[Setting] | None = None) -> dict[str, Setting]:
    return {s.name: s for s in SETTINGS + (extra or [])}


def scene_files(short: str):
    """(scene record of the manifest, image names in the GT model, GT model)."""
    from topicfm_jax.data.manifest import read_scenes
    from topicfm_jax.sfm.io.images import list_images
    from topicfm_jax.sfm.mapping.colmap import read_model

    manifest, sid = SCENES[short]
    scene = next(s for s in read_scenes(DATA / manifest)[0] if s.id == sid)
    gt = read_model(scene.gt_model)
    names = [n for n in list_images(scene.images) if gt.find_image_with_name(n) is not None]
    return scene, names, gt


def run_scene(short: str, settings: list[Setting], out: Path, weights: str, sift: bool,
              precision: str | None = None) -> None:
    """Every setting of `settings` not yet recorded for the scene `short` (and COLMAP SIFT with `sift`);
    TopicFM under the precision policy `precision` (None: the model's own, exact)."""
    from topicfm_jax.evaluation.methods import load_topicfm
    from topicfm_jax.evaluation.multiview import sfm_from_scratch, sift_raw_matches, topicfm_raw_matches
    from topicfm_jax.sfm.pipeline import SfmOptions
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol
    from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
    from topicfm_jax.sfm.refinement.options import RefineOptions
    from topicfm_jax.utils.strict_json import write_json

    scene, names, gt = scene_files(short)
    todo = [s for s in settings if not (out / short / f"{s.name}.json").exists()]
    if sift and not (out / short / "sift.json").exists():
        work = out / short / "sift"
        work.mkdir(parents=True, exist_ok=True)
        raw, info = sift_raw_matches(scene.images, names, work)
        rec = sfm_from_scratch(raw, scene.images, names, gt, work / "sfm", SfmOptions(merge_radius=0.0))
        write_json(out / short / "sift.json", {"scene": short, "setting": "sift", "matching": info, "sfm": rec})
        print(f"{short} sift: {line(rec)}", file=sys.stderr, flush=True)
    if not todo:
        return
    proto = PROTOCOLS["sfm"]
    matcher = apply_protocol(load_topicfm(weights=weights, precision=precision), proto, resize=proto.longer_side)
    work = out / short / "topicfm"
    work.mkdir(parents=True, exist_ok=True)
    raw, info = topicfm_raw_matches(matcher, scene.images, names, work, weights, progress=False)
    maps = DenseMaps("fine", scene.images, matcher, cache_mb=8192)  # every map of the scene, made once
    for s in todo:
        t0 = time.perf_counter()
        refine = RefineOptions(**s.refine)
        opts = SfmOptions(merge_radius=proto.merge_radius, camera_mode=s.camera_mode, refine=refine)
        refiner = (maps, refine) if refine.enabled else None
        builder = CachedMapping(work / "mapped", mapping_key(s))
        rec = sfm_from_scratch(raw, scene.images, names, gt, work / "sfm" / s.name, opts, refiner, builder)
        write_json(out / short / f"{s.name}.json", {"scene": short, "setting": s.name, "refine": s.refine,
                                                   "precision": matcher.cfg.precision,
                                                   "camera_mode": s.camera_mode, "matching": info, "sfm": rec,
                                                   "seconds": time.perf_counter() - t0})
        print(f"{short} {s.name}: {line(rec)} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)


def line(rec: dict) -> str:
    auc = " / ".join(f"{100 * rec[f'pose_auc@{t}']:.2f}" for t in (1, 2, 5, 10))
    return (f"{rec['registered']}/{rec['images']} registered, {rec['points3D']} points, reprojection "
            f"{rec['mean_reprojection_error']:.3f} px, AUC@1/2/5/10 {auc}")


# ----------------------------------------------------------------------------- the selection


def load_records(out: Path) -> dict[str, dict[str, dict]]:
    """{scene: {setting: record}} of every record in `out`."""
    recs: dict[str, dict[str, dict]] = {}
    for f in sorted(out.glob("*/*.json")):
        d = json.loads(f.read_text())
        recs.setdefault(d["scene"], {})[d["setting"]] = d
    return recs


def aucs(rec: dict) -> np.ndarray:
    """[3] AUC@1/2/5 (x100) of a record."""
    return np.array([100 * rec["sfm"][f"pose_auc@{t}"] for t in THRESHOLDS])


def gains(recs: dict, scene: str, setting: str) -> np.ndarray:
    """[3] AUC@1/2/5 of `setting` minus those of `none` on `scene`."""
    return aucs(recs[scene][setting]) - aucs(recs[scene]["none"])


def choose(recs: dict, scenes: list[str], candidates: list[str]) -> str:
    """The selection rule (module doc) over `scenes`: `none` when no candidate qualifies."""
    best, best_key = "none", None
    for s in candidates:
        if s == "none" or not all(s in recs[sc] for sc in scenes):
            continue
        g = np.stack([gains(recs, sc, s) for sc in scenes])
        if (g < -MAX_LOSS).any():
            continue
        key = (g[:, 0].min(), g.mean())
        if best_key is None or key > best_key:
            best, best_key = s, key
    return best


def loso_table(recs: dict, candidates: list[str]) -> list[dict]:
    """For each scene held out: the setting chosen on the other two, and its AUC@1/2/5 against none's there."""
    rows = []
    scenes = [s for s in SCENES if s in recs]
    for held in scenes:
        chosen = choose(recs, [s for s in scenes if s != held], candidates)
        rows.append({"held_out": held, "chosen": chosen, "auc": aucs(recs[held][chosen]).tolist(),
                     "none": aucs(recs[held]["none"]).tolist(), "gain": gains(recs, held, chosen).tolist()})
    return rows


def report(out: Path, candidates: list[str] | None = None) -> str:
    recs = load_records(out)
    names = candidates or sorted({k for r in recs.values() for k in r if k != "sift"})
    lines = ["| setting | " + " | ".join(f"{s}: AUC@1 / 2 / 5, reprojection px" for s in SCENES if s in recs) + " |",
             "|---|" + "---|" * len(recs)]
    for name in ["sift"] + names:
        cells = []
        for sc in SCENES:
            if sc not in recs:
                continue
            r = recs[sc].get(name)
            cells.append("-" if r is None else " / ".join(f"{a:.2f}" for a in aucs(r))
                         + f", {r['sfm']['mean_reprojection_error']:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if len(recs) < 2:  # nothing to hold out
        return "\n".join(lines)
    lines += ["", "| held out | chosen on the other two | its AUC@1 / 2 / 5 | none | gain |", "|---|---|---|---|---|"]
    for row in loso_table(recs, [n for n in names if all(n in recs[s] for s in recs)]):
        lines.append(f"| {row['held_out']} | {row['chosen']} | " + " / ".join(f"{a:.2f}" for a in row["auc"])
                     + " | " + " / ".join(f"{a:.2f}" for a in row["none"]) + " | "
                     + " / ".join(f"{g:+.2f}" for g in row["gain"]) + " |")
    every = [s for s in SCENES if s in recs]
    lines += ["", f"chosen on all {len(every)} scenes: {choose(recs, every, names)}"]
    return "\n".join(lines)


def compare(out: Path, base: Path) -> str:
    """Per scene and setting recorded in both folders: AUC@1 / 2 / 5 of `out` minus those of `base` (points),
    e.g. `fast` matches against `exact` ones (issue 49: within 0.5)."""
    a, b = load_records(out), load_records(base)
    lines = [f"AUC@1 / 2 / 5 of {out} minus {base} (points):"]
    worst = 0.0
    for scene in sorted(set(a) & set(b)):
        for setting in sorted(set(a[scene]) & set(b[scene])):
            if setting == "sift":
                continue
            d = aucs(a[scene][setting]) - aucs(b[scene][setting])
            worst = max(worst, float(np.abs(d).max()))
            lines.append(f"  {scene:14s} {setting:14s} " + " / ".join(f"{x:+.2f}" for x in d)
                         + "   (" + " / ".join(f"{x:.2f}" for x in aucs(a[scene][setting])) + " against "
                         + " / ".join(f"{x:.2f}" for x in aucs(b[scene][setting])) + ")")
    lines.append(f"largest difference: {worst:.2f} points")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="records folder (one JSON per scene and setting)")
    ap.add_argument("--weights", default=str(ROOT / "topicfm_jax" / "weights" / "lite"))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--settings", default=",".join(s.name for s in SETTINGS))
    ap.add_argument("--no-sift", action="store_true")
    ap.add_argument("--report", action="store_true", help="only print the tables of the records in --out")
    ap.add_argument("--precision", choices=("exact", "fast"), default=None,
                    help="TopicFM's precision policy (default: the model's, exact); give fast its own --out")
    ap.add_argument("--compare", default=None, metavar="DIR",
                    help="also print the AUC differences against the records in DIR (e.g. --precision fast "
                         "against exact)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not args.report:
        by_name = settings_by_name()
        chosen = [by_name[n] for n in args.settings.split(",")]
        for short in args.scenes.split(","):
            run_scene(short, chosen, out, args.weights, not args.no_sift, args.precision)
    print(report(out))
    if args.compare:
        print(compare(out, Path(args.compare)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
