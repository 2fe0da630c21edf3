"""The evaluation run behind eval.py: collect and check pairs, run every method on every pair with the
protocol of the pair's benchmark kind, keep results.json up to date, and write the report.

`main(argv)` is the CLI (`python eval.py --help`); `evaluate(pairs, methods, opts)` is the loop
without the CLI (records, example pairs, skipped pairs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from topicfm_jax import geometry as geo
from topicfm_jax.data.manifest import (
    ManifestError,
    PosePair,
    pose_pair_from_dict,
    read_manifest,
    validate_pairs,
)
from topicfm_jax.evaluation import registry, report
from topicfm_jax.evaluation.base import EvalOptions
from topicfm_jax.evaluation.methods import build_methods
from topicfm_jax.utils import images
from topicfm_jax.utils.host_memory import keep_freed_memory

USAGE = """\
Evaluate TopicFM beside SIFT, ORB and XFeat on homography, relative-pose and correspondence-GT pairs
and on multi-view scenes.

    python eval.py --weights DIR --manifest ../shared/data/manifest.json --out runs/eval
    python eval.py --random-weights --preset small --manifest ../shared/data/manifest.json --limit 4
    python eval.py --methods sift,orb --manifest ../shared/data/manifest.json --hpatches /data/hpatches
    python eval.py --weights DIR --scene-info indices/scannet_test_1500/test.npz --data-root /data/scannet
    python eval.py --weights DIR --manifest ../shared/data/manifest.json --kinds multiview --out runs/mv
    python eval.py --weights DIR --manifest ../shared/data/manifest.json --methods topicfm,sift,xfeat,xfeat_lg

Methods: topicfm (--weights), OpenCV sift (ratio 0.8) and orb (mutual NN), and XFeat (CVPR 2024, MegaDepth
weights; the baselines extra, pip install 'topicfm-jax[baselines]'): xfeat (4096 keypoints, mutual NN),
xfeat_lg (the same keypoints + LighterGlue), xfeat_star (dense at two scales + refinement). On scenes the
xfeat methods go through the same keypoint, database, mapper and localizer code as SIFT.

Every method sees the same protocol-resized images and goes through the same solvers:
"""

OUTPUTS = """\
Outputs in --out: results.json (per-pair results and summaries), curves_<kind>.png, match_grid.png,
and the tables on stdout; for --kinds multiview also multiview.json, multiview.md and each scene's
models and matches under multiview/ (a rerun reuses the matches). JSON writes infinite errors as null.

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


def description() -> str:
    """eval.py --help: usage, each benchmark kind's protocol, outputs and error handling."""
    from topicfm_jax.evaluation.multiview import DESCRIPTION

    return USAGE + "".join(b.description + "\n" for b in registry.BENCHMARKS.values()) + DESCRIPTION + "\n" + OUTPUTS


# ----------------------------------------------------------------------------- inputs


def collect_pairs(args, allow_empty: bool = False) -> tuple[list, list[tuple[str, str]]]:
    """Pairs from the manifest, an HPatches folder and a scene-info index, filtered by --select / --limit.

    Returns (good pairs, problems): problems are (pair id, message) for the manifest entries that do
    not parse and the pairs that fail `validate_pairs` (images decoded once here); those pairs are
    left out of the list. Raises SystemExit when no pair is selected at all (unless `allow_empty`: the
    run has scenes).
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
    if not pairs and not bad and not allow_empty:
        raise SystemExit("no pairs to evaluate: give --manifest, --hpatches or --scene-info "
                         "(check --select / --kinds)")
    problems = [(b.id or "?", b.message) for b in bad]
    found = validate_pairs(pairs)
    for p in pairs:
        problems += [(p.id, msg) for msg in found.get(p.id, [])]
    return [p for p in pairs if p.id not in found], problems


def collect_scenes(args) -> tuple[list, list[tuple[str, str]]]:
    """The manifest's multi-view scenes (`data.manifest.read_scenes`) when --kinds names multiview (they are
    opt-in: each takes minutes), filtered by --select, and the problems of the entries that do not parse,
    as (scene id, message)."""
    from topicfm_jax.data.manifest import read_scenes

    if not args.manifest or not args.kinds or "multiview" not in args.kinds.split(","):
        return [], []  # opt-in: a scene takes minutes (--kinds multiview)
    try:
        scenes, bad = read_scenes(args.manifest)
    except ManifestError as e:
        raise SystemExit(f"error: {e}") from None
    if args.select:
        rx = re.compile(args.select)
        scenes = [s for s in scenes if rx.search(s.id)]
        bad = [b for b in bad if b.id is None or rx.search(b.id)]
    return scenes, [(b.id or "?", b.message) for b in bad]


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


def read_pair_image(path: Path, declared: tuple[int, int] | None, where: str) -> np.ndarray:
    """Image file -> RGB uint8 [H, W, 3] (`utils.images.read_image`); ManifestError when the declared
    (w, h) is given (and non-zero) and differs from the file's."""
    img = images.read_image(path, where)
    h, w = img.shape[:2]
    if declared and all(declared) and tuple(declared) != (w, h):
        raise ManifestError(f"{where}: image {path} is {w}x{h}, the pair says {declared[0]}x{declared[1]}")
    return img


def prepare(pair, opts: EvalOptions):
    """Load both images and apply the protocol resize of the pair's kind (`geometry.protocol_resize`).

    Returns (img0, img1, Resize0, Resize1, Protocol)."""
    proto = registry.get(pair.kind).protocol(pair)
    (img0, rs0), (img1, rs1) = (
        geo.protocol_resize(read_pair_image(path, declared, pair.id), proto.rule, proto.size, opts.multiple,
                            opts.max_size)
        for path, declared in ((pair.image0, pair.size0), (pair.image1, pair.size1)))
    return img0, img1, rs0, rs1, proto


# ----------------------------------------------------------------------------- the loop


def evaluate(pairs: list, methods: dict, opts: EvalOptions, progress: bool = True, done: dict | None = None,
             on_pair=None):
    """Run every method on every pair. Returns (records, examples, skipped).

    records: one dict per (pair, method), in pair order. examples: the pairs chosen by
    `report.pick_examples` (among those computed now), with their resized images and each method's
    matches. skipped: one {"id", "stage": "run", "reason"} per pair whose evaluation raised (its records
    are dropped, so every method is summarized on the same pairs). done: {pair id: records} from an
    earlier run, reused as they are. on_pair(records, skipped) is called after each pair (`main` writes
    results.json there).
    """
    done = done or {}
    records, examples, skipped = [], [], []
    example_ids = report.pick_examples([p for p in pairs if p.id not in done], opts.n_examples)
    bar = tqdm(pairs, desc="pairs", unit="pair", disable=not progress, file=sys.stderr)
    for pair in bar:
        bar.set_postfix_str(pair.id[-40:])
        if pair.id in done:
            records += done[pair.id]
            continue
        try:
            recs, ex = evaluate_pair(pair, methods, opts, keep=pair.id in example_ids)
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


def evaluate_pair(pair, methods: dict, opts: EvalOptions, keep: bool):
    """All methods on one pair -> (records, example or None)."""
    bench = registry.get(pair.kind)
    records = []
    img0, img1, rs0, rs1, proto = prepare(pair, opts)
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
        rec.update(bench.score(pair, rs0, rs1, proto, m, opts))
        records.append(rec)
        if ex is not None:
            ex["matches"][name] = m
            ex["scores"][name] = rec
    return records, ex


# ----------------------------------------------------------------------------- continuing a run


def run_settings(args, names: list[str]) -> dict:
    """What must agree for an earlier results.json in --out to be continued."""
    settings = {"methods": names, "weights": args.weights, "random_weights": bool(args.random_weights),
                "preset": args.preset if args.random_weights else None, "seed": args.seed,
                "f_method": args.f_method, "multiple": args.multiple, "max_size": args.max_size}
    if getattr(args, "precision", None) not in (None, "exact"):  # runs written before the flag continue
        settings["precision"] = args.precision
    return settings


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
        done[r["id"]].append(report.restore_failures(r))
    names = set(settings["methods"])
    return {pid: rs for pid, rs in done.items() if {r["method"] for r in rs} == names}


# ----------------------------------------------------------------------------- CLI


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=description(), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", help="TopicFM checkpoint folder (Matcher.from_checkpoint)")
    ap.add_argument("--random-weights", action="store_true", help="TopicFM with random weights (smoke test)")
    ap.add_argument("--preset", default="small", help="preset for --random-weights (default small)")
    ap.add_argument("--manifest", help="dev-set manifest.json")
    ap.add_argument("--hpatches", help="HPatches full-sequences root (v_*/i_* folders)")
    ap.add_argument("--scene-info", help="LoFTR scene-info index (MegaDepth npz/txt, ScanNet test.npz)")
    ap.add_argument("--scene-info-dataset", default="auto", choices=["auto", "megadepth", "scannet"])
    ap.add_argument("--data-root", help="image root for --scene-info")
    ap.add_argument("--out", default="runs/eval", help="output folder (default runs/eval)")
    ap.add_argument("--methods", default="topicfm,sift,orb",
                    help="comma list of topicfm, sift, orb, xfeat, xfeat_lg, xfeat_star (default topicfm,sift,orb; "
                         "the xfeat ones need the baselines extra: pip install 'topicfm-jax[baselines]')")
    ap.add_argument("--scale-search", metavar="FACTORS",
                    help="TopicFM matches each pair at these relative scales (comma list, e.g. 1,0.5,2) "
                         "and keeps the one with the most F inliers (Matcher.match_scales); default: off")
    ap.add_argument("--precision", choices=["exact", "fast"], default=None,
                    help="TopicFM's precision policy on the pair kinds (default: the model's, exact); fast: bfloat16 "
                         "products, on a CPU with bf16 units also the backbone's convolutions (docs/matching.md)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N pairs (after --select)")
    ap.add_argument("--select", help="regex on pair ids, e.g. 'hpatches|wxbs'")
    ap.add_argument("--kinds", help=f"comma list of {', '.join(registry.KINDS)}, multiview (default: the pair kinds; "
                    "the manifest's multi-view scenes run only when named here)")
    ap.add_argument("--multiple", type=int, default=16,
                    help="floor resized sides to this multiple (default 16, the FPN multiple)")
    ap.add_argument("--max-size", type=int, default=None,
                    help="cap the longer side after the protocol resize; on scenes the matching size of topicfm "
                         "and the xfeat methods (quick runs; NOT the protocol)")
    ap.add_argument("--f-method", default="magsac", choices=sorted(geo.F_METHODS), help="F estimator (WxBS)")
    ap.add_argument("--seed", type=int, default=0, help="cv2.setRNGSeed before every solver call")
    ap.add_argument("--n-examples", type=int, default=6, help="example pairs in match_grid.png")
    ap.add_argument("--merge-radius", type=float, default=None,
                    help="multiview scenes: keypoint merge radius in px (default: the sfm protocol's)")
    ap.add_argument("--refine", default=None, metavar="MODES",
                    help="multiview scenes: comma list of TopicFM's track refinements, each a row from the same "
                         "matches (none, rba, ka, ka+ba, ...; default: reconstruct's default, rba)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--strict", action="store_true",
                    help="refuse to run (exit 2) when any pair has a problem, instead of skipping it")
    ap.add_argument("--restart", action="store_true",
                    help="ignore an earlier results.json in --out (default: continue it, same settings)")
    return ap.parse_args(argv)


def refine_modes(text: str | None) -> tuple[str, ...]:
    """--refine -> the modes in their order (None: the default mode); an unknown one -> SystemExit(2)."""
    from topicfm_jax.sfm.refinement.options import DEFAULT_MODE, MODES

    if text is None:
        return (DEFAULT_MODE,)
    modes = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        print(f"error: --refine takes a comma list of {', '.join(MODES)}, got {text!r}", file=sys.stderr)
        raise SystemExit(2)
    return modes


def scale_factors(text: str | None) -> tuple[float, ...] | None:
    """--scale-search -> factors or None; a bad list -> SystemExit(2) with the reason."""
    from topicfm_jax.inference.scale_search import parse_factors
    from topicfm_jax.utils.images import InputError

    try:
        return parse_factors(text)
    except InputError as e:
        print(f"error: --scale-search: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def options_from_args(args) -> EvalOptions:
    return EvalOptions(multiple=args.multiple, max_size=args.max_size, seed=args.seed, f_method=args.f_method,
                       n_examples=args.n_examples)


def main(argv=None, extra_methods: dict | None = None) -> dict:
    """CLI entry; extra_methods ({label: method}) lets tests add methods. Returns the JSON document. The
    library's messages (the multi-view kind's lines) show on stderr while it runs (`utils.log`)."""
    from topicfm_jax.utils.log import terminal_messages

    with terminal_messages(info_stream="stderr"):
        return _main(argv, extra_methods)


def _main(argv=None, extra_methods: dict | None = None) -> dict:
    args = parse_args(argv)
    keep_freed_memory()  # before the first JAX computation, see topicfm_jax.utils.host_memory
    scenes, scene_problems = collect_scenes(args)
    pairs, problems = collect_pairs(args, allow_empty=bool(scenes))
    problems += scene_problems
    if problems:
        print(f"{len(problems)} input problem(s); "
              f"{'refusing (--strict)' if args.strict else 'these pairs and scenes are skipped'}:", file=sys.stderr)
        for pid, msg in problems:
            print(f"  skip {pid}: {msg}", file=sys.stderr)
        if args.strict:
            raise SystemExit(2)
    if not pairs and not scenes:
        print("error: no valid pair left to evaluate" + (" (and no scene)" if args.kinds and "multiview" in args.kinds
                                                           else ""), file=sys.stderr)
        raise SystemExit(2)
    doc = evaluate_pairs_run(args, argv, pairs, problems, extra_methods) if pairs else {}
    if scenes:
        doc["multiview"] = evaluate_scenes_run(args, argv, scenes)
    return doc


def evaluate_scenes_run(args, argv, scenes) -> list[dict]:
    """The multiview kind over `scenes` (`evaluation.multiview`): TopicFM, COLMAP's SIFT and XFeat, a table on
    stdout and in multiview.md, records in multiview.json."""
    from topicfm_jax.evaluation import multiview

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    methods, opts, ransac_px, notes = multiview.build_multiview_methods(args)
    records = []
    modes = refine_modes(args.refine)
    for scene in scenes:
        records += multiview.evaluate_scene(scene, methods, out, opts, ransac_px, modes)
    table = multiview.format_table(records)
    print("\nMulti-view scenes (SfM from scratch; leave-one-out localization recall in %):\n" + table
          + "".join(f"\nNOTE: {n}" for n in notes))
    (out / "multiview.md").write_text(table + "\n\nPer image (rotation and centre errors after aligning the model to "
                                      "the ground truth):\n\n" + multiview.format_image_table(records) + "\n")
    path = multiview.write_results(out, records, {"argv": sys.argv if argv is None else list(argv), "notes": notes,
                                                  "methods": {m.label: m.about for m in methods},
                                                  "options": dataclasses.asdict(opts), "ransac_px": ransac_px,
                                                  "refine": list(modes)})
    print(f"wrote {path}, {out / 'multiview.md'}", file=sys.stderr)
    return records


def evaluate_pairs_run(args, argv, pairs, problems, extra_methods) -> dict:
    """The pair kinds (homography, pose, correspondences): every method on every pair, results.json, tables
    and pictures in --out."""
    if getattr(args, "precision", None) == "fast":
        from topicfm_jax.utils.cpu_features import CpuFeatureError, env_override

        try:  # a bad TOPICFM_CPU_BF16 is refused before the first pair
            env_override()
        except CpuFeatureError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
    methods, about = build_methods(args.methods, weights=args.weights,
                                   random_preset=args.preset if args.random_weights else None, seed=args.seed,
                                   scale_factors=scale_factors(args.scale_search),
                                   precision=getattr(args, "precision", None))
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
        report.write_json_atomic(results, {"meta": {**meta, "complete": summ is not None}, "summary": summ or {},
                                           "pairs": records, "skipped": skipped + run_skipped})

    records, examples, run_skipped = evaluate(pairs, methods, options_from_args(args),
                                              progress=not args.no_progress, done=done, on_pair=save)
    summ = report.summaries(records)
    n_skip = len(skipped) + len(run_skipped)
    header = "\n".join([f"TopicFM evaluation: {len(pairs) - len(run_skipped)} pairs"
                        + (f" ({n_skip} skipped, see results.json)" if n_skip else "")
                        + f", methods: {', '.join(names)}"] + [f"NOTE: {n}" for n in notes])
    table = report.format_tables(summ, names, header)
    print(table)
    save(records, run_skipped, summ)
    doc = {"meta": {**meta, "complete": True}, "summary": summ, "pairs": records,
           "skipped": skipped + run_skipped}
    (out / "tables.txt").write_text(table + "\n")
    report.write_plots(records, out, names)
    report.write_examples(examples, out, names)
    print(f"\nwrote {out}/results.json, tables.txt, curves_*.png, match_grid.png", file=sys.stderr)
    return doc
