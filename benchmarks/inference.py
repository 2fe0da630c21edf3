"""Inference benchmark: compile time, steady-state latency per pair, memory, stage profile, FPN ratio.

    python -m benchmarks.inference                                  # outdoor, 3 sizes, batch 1 and 4
    python -m benchmarks.inference --sizes 640x480 --batches 1,4 --runs 5 --json bench.json
    python -m benchmarks.inference --preset small --quick           # smoke test
    python -m benchmarks.inference --sizes 640x480 --precision fast   # the 'fast' precision policy

Sizes are network input sizes W x H (multiples of 16), both images of a pair the same size, no
padding (masks all real). Random weights (timing does not depend on them). The match buffer has
min(L, S) slots. Each (size, batch) is timed twice: `fine=valid`, the default, runs the fine stage
on the leading slots that hold matches (bucketed: 256, 512, ..., M), and `fine=all` runs it on every
slot (`match.fine_on_valid_only=False`: the cost of a full buffer, the worst case). Per row:
  - compile: seconds to lower + compile the whole matcher (as `Matcher` does per bucket);
  - latency per pair: median and p90 over --runs calls after --warmup calls, divided by the batch;
  - memory: XLA's estimate for the executable (arguments + outputs + temporaries, from
    memory_analysis()), host peak RSS so far (resource), device peak bytes (memory_stats(), GPU);
  - stages, each jitted alone on the previous stage's outputs: backbone (TopicFM.extract, with
    the padding masks as the matcher runs it), topicformer (TopicFM.coarse without the
    confidence matrix), coarse_matching (`coarse_matches`: dual softmax + mutual NN into the
    fixed buffer, as the matcher runs it), fine (TopicFM.fine on the full buffer);
  - a bare float32 FPN of the same dims on the same 2B images, timed alternately with the matcher
    (so both see the same machine load), and the ratio matcher / FPN;
  - work: each stage's multiply-adds per pair (XLA's cost analysis of loop-free forms of the same
    computation, fine stage on the full buffer), the rate each stage reached, and two floors for
    the full-buffer ratio: the ratio if every stage after the backbone ran at the backbone's rate,
    and if it ran at this machine's large-GEMM rate (`gemm_rate`, measured at start).
Runs unchanged on CPU and GPU. Prints tables and writes JSON (--json).

    python -m benchmarks.inference --matchers --manifest ../shared/data/manifest.json --json cmp.json

--matchers times whole matchers instead, on the same real pairs resized to each of --sizes (default here
640x480): TopicFM with the shipped `lite` weights, TopicFM `outdoor` (random weights: its time only, its
matches mean nothing), XFeat (4096 keypoints, mutual NN), XFeat + LighterGlue and XFeat* (`evaluation.xfeat`,
the `.[baselines]` extra). A pair's time is one call of the evaluation's method (both images in, matches out:
TopicFM's padding and transfer, XFeat's feature extraction of both images and its matching). Each run times
every pair with each matcher in turn (so that all see the same machine load), after --warmup runs (TopicFM
compiles there). Per matcher: median and p90 ms per pair, mean matches per pair and matches per second
(mean matches / median time). The pairs: the two photos of topicfm_jax/assets and, with --manifest, its
homography pairs whose id matches --select (default the five `1-2` pairs of Oxford and HPatches).

    python -m benchmarks.inference --cpu-bf16 --json bf16.json        # the `fast` policy on a bf16 CPU

--cpu-bf16 times the `fast` precision policy against `exact` where the CPU has bfloat16 units (issue 49):
it prints the CPU's bf16 support (`utils.cpu_features`) and the machine load, then, alternated in every
run (each variant once per run, medians over --runs after --warmup), the shipped `lite` matcher on the two
photos of topicfm_jax/assets resized to 640x480 (--sizes; --quick: 320x240, one warm-up, one run), one
whole call each (preparation, the network, the results; bucket 16, so the network sees that size),
under `exact`, `fast` and `fast` without the bf16
convolutions (cfg.cpu_bf16=False, what `fast` was before), and the anchor: a PyTorch FPN with the lite
dims and the shipped backbone's weights (checked against ours), both images in one call, in float32 and
under torch.autocast("cpu", dtype=torch.bfloat16) (oneDNN), and our backbone alone (TopicFM.extract on both
images) under `exact` and `fast`. Then SfM-size matching: two fountain-P11 images of the dev data at 1536x1024
through Matcher.extract (each image), and match_features on their features, each part timed, `exact` and
`fast` alternated. Per variant the median and the CPU seconds per call (all threads), the matches and,
for `fast`, the agreement with `exact` (shared cell pairs, keypoint shift in original pixels). Then the
bound on `fast` at each size: the backbone's convolutions at the bf16 GEMM rate of their im2col shapes
(`conv_gemm_floor`: compute only, no data movement, no epilogues; float32 beside it) plus the rest of `fast` as
measured (at 640x480 the matcher minus its backbone, at SfM size match_features), against `exact`. Prints
whether each target holds: lite `fast` <= 0.5x `exact` and <= 0.6x the PyTorch float32 FPN, SfM-size
`fast` <= 0.6x `exact` (and the moonshot: the matcher no slower than PyTorch's bf16 FPN). Exit 0 either
way (a benchmark, not a test); the results go to --json.

    python -m benchmarks.inference --cpu-bf16 --accuracy ../shared/data/manifest.json --json acc.json

--accuracy compares the matches instead, on the manifest's homography pairs at eval.py's protocol size:
per pair the cell pairs both policies keep and the shift of their keypoints (protocol pixels), and the
corner errors and AUC@3/5/10 as eval.py computes them (RANSAC on the top 1088 matches by confidence).
OpenCV's RANSAC draws from a fixed seed in input order, so a few changed matches among thousands can
move a pair's estimate by pixels either way; the same match sets are therefore also scored in --orders
random orders, whose mean AUC separates what the policy changes from which samples RANSAC happened to draw.

The CLI's host-memory setting (`topicfm_jax.utils.host_memory`) is applied first; --no-keep-memory
leaves glibc malloc as it is.

Measured on the 2-core dev CPU (shared: absolute times drift by 20% or more between runs),
outdoor, float32, 640x480: batch 1 2.3-2.6 s/pair, matcher / FPN 1.25-1.32 (fine=valid) and
1.53-1.59 (fine=all); batch 4 per pair 0.97-1.06x of batch 1 when the two are timed alternately.
Stages per pair (batch 1): backbone 1.8-2.0 s, TopicFormer 0.31-0.34, coarse matching 0.13-0.14,
fine (4800 slots) 0.64-0.72. Work after the backbone with a full buffer: 70.6 G multiply-adds, 36%
of the backbone's 196.5 (floor 1.36, at GEMM 1.24-1.25). The table in README.md has one full run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import (
    compile_timed,
    device_peak_mb,
    host_peak_mb,
    images,
    parse_sizes,
    stats,
    timed,
    timed_alternately,
    xla_bytes,
)
from topicfm_jax.config import preset  # noqa: E402
from topicfm_jax.inference.network import compiled_network  # noqa: E402
from topicfm_jax.inference.network import variable_avals as _avals_key  # noqa: E402
from topicfm_jax.inference.variables import prepare_variables, random_variables  # noqa: E402
from topicfm_jax.models.backbone import FPN  # noqa: E402
from topicfm_jax.models.coarse import coarse_matches  # noqa: E402
from topicfm_jax.models.topicfm import TopicFM  # noqa: E402
from topicfm_jax.utils.conv_library import compiler_options  # noqa: E402
from topicfm_jax.utils.host_memory import keep_freed_memory  # noqa: E402

FPN_TARGET = 1.15


def bench_one(cfg, v, w: int, h: int, batch: int, warmup: int, runs: int, stages: bool) -> dict:
    """All measurements for one (size, batch)."""
    im0, im1, m0, m1 = images(batch, h, w)
    row: dict = dict(size=f"{w}x{h}", batch=batch, fine="valid" if cfg.match.fine_on_valid_only else "all")

    exe, row["compile_s"] = compiled_network(cfg, v, batch, (h, w), (h, w), _avals_key(v))
    out = exe(v, im0, im1, m0, m1)
    L = (h // 8) * (w // 8)
    slots = int(out.keypoints0.shape[1])
    assert slots == L, f"match buffer has {slots} slots, expected min(L, S) = {L} (full buffer)"
    row["buffer_slots"] = slots
    row["valid_matches"] = int(np.asarray(out.valid).sum())
    row["xla_mb"] = (xla_bytes(exe) or 0) / 2**20

    # bare float32 FPN, same dims and generation (TopicFM+: its GELU stem and output LayerNorms), the 2B
    # images in one batch (as the matcher's backbone runs them), timed alternately with the matcher
    bb = dict(params=v["params"]["backbone"], batch_stats=v["batch_stats"]["backbone"])
    fpn = FPN(cfg.backbone.initial_dim, tuple(cfg.backbone.block_dims), plus=cfg.plus)
    x = jnp.concatenate([im0, im1], axis=0)[..., None]
    fexe, _ = compile_timed(lambda p, x: fpn.apply(p, x), bb, x, compiler_options=_options(cfg))
    tm, tf = timed_alternately([(exe, (v, im0, im1, m0, m1)), (fexe, (bb, x))], warmup, runs)
    row.update(stats(tm, batch))
    f = stats(tf, batch)
    row["fpn_median_ms"], row["fpn_p90_ms"] = f["median_ms"], f["p90_ms"]
    row["ratio_matcher_fpn"] = row["median_ms"] / f["median_ms"]

    if stages:
        row["stages"] = stage_profile(cfg, v, im0, im1, m0, m1, warmup, runs, batch)
    row["host_peak_rss_mb"] = host_peak_mb()
    row["device_peak_mb"] = device_peak_mb()
    return row


def stage_profile(cfg, v, im0, im1, m0, m1, warmup, runs, batch) -> dict:
    """Median ms per pair of each stage jitted alone, fed with the previous stage's outputs."""
    model = TopicFM(cfg)
    h8, w8 = m0.shape[1:]
    vhw = jnp.tile(jnp.asarray([[h8 * 8, w8 * 8]], jnp.int32), (im0.shape[0], 1))
    res: dict = {}
    exes: dict = {}

    def run(name, fn, *args):
        exes[name], _ = compile_timed(fn, *args, compiler_options=_options(cfg))
        res[name] = stats(timed(exes[name], args, warmup, runs), batch)["median_ms"]
        return exes[name](*args)

    c0, f0, c1, f1 = run("backbone", lambda v, a, b, p, q: model.apply(v, a, b, False, p, q, method=TopicFM.extract),
                         v, im0[..., None], im1[..., None], vhw, vhw)
    co = run("topicformer", lambda v, a, b, p, q: _pick(model.apply(v, a, b, p, q, conf_matrix=False,
                                                                    method=TopicFM.coarse)),
             v, c0, c1, m0, m1)
    hw = (int(h8), int(w8))
    cm = run("coarse_matching", lambda a, b, p, q: coarse_matches(a, b, hw, hw, 8.0, cfg.match.thr, cfg.match.border_rm,
                                                                  cfg.match.max_matches, p, q, policy=cfg.precision),
             co["feat0"], co["feat1"], m0, m1)
    run("fine", lambda v, a, b, i, j: model.apply(v, a, b, i, j, hw, hw, method=TopicFM.fine)[-1],
        v, f0, f1, cm.i_ids, cm.j_ids)
    res["sum"] = res["backbone"] + res["topicformer"] + res["coarse_matching"] + res["fine"]
    res["work_gmac"] = stage_work(cfg, v, hw, exes["backbone"], c0, c1, m0, m1, co, f0, f1, cm)
    return res


def _options(cfg):
    """The compile options the matcher's own jit passes (the conv library on CPU), so that a stage timed alone
    runs the convolutions as the matcher does."""
    return compiler_options(cfg.backbone.conv_library)


def gmac(exe) -> float:
    """Multiply-adds of a compiled executable in billions: XLA's cost analysis (flops / 2; a dot's
    multiply-add is two flops, elementwise ops add their one flop each). XLA counts a loop's body
    once, so the computation must be loop-free (or run its loops once) for this to be the whole work."""
    cost = exe.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"]) / 2e9


def stage_work(cfg, v, hw, backbone_exe, c0, c1, m0, m1, co, f0, f1, cm) -> dict:
    """G multiply-adds per pair of each stage, for the full buffer, from loop-free forms of the same
    computation: the fine stage in one pass (fine.chunk = 0), coarse matching in one row block with
    the similarity GEMM once (above KEEP_BYTES the matcher runs it twice), the TopicFormer's
    segmented attention in one pass (the training form; inference runs the same sums in token
    chunks). The backbone is loop-free as it is: its compiled stage is counted. Divided by the batch."""
    model = TopicFM(cfg)
    one_pass = TopicFM(dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine, chunk=0)))
    key = jax.random.PRNGKey(0)
    L = hw[0] * hw[1]

    def compiled(fn, *args):
        return compile_timed(fn, *args, compiler_options=_options(cfg))[0]

    work = dict(
        backbone=gmac(backbone_exe),
        topicformer=gmac(compiled(lambda v, a, b, p, q: _pick(model.apply(v, a, b, p, q, rng=key, conf_matrix=False,
                                                                          method=TopicFM.coarse)), v, c0, c1, m0, m1)),
        coarse_matching=gmac(compiled(lambda a, b, p, q: coarse_matches(a, b, hw, hw, 8.0, cfg.match.thr,
                                                                        cfg.match.border_rm, cfg.match.max_matches, p,
                                                                        q, rows_per_block=L, keep_sim=True,
                                                                        policy=cfg.precision),
                                      co["feat0"], co["feat1"], m0, m1)),
        fine=gmac(compiled(lambda v, a, b, i, j: one_pass.apply(v, a, b, i, j, hw, hw, method=TopicFM.fine)[-1],
                           v, f0, f1, cm.i_ids, cm.j_ids)),
    )
    return {k: x / m0.shape[0] for k, x in work.items()}


def _pick(out: dict) -> dict:
    """What the rest of the matcher uses from TopicFM.coarse (so unused outputs are not materialised)."""
    keep = ("feat0", "feat1", "topic_assign0", "topic_assign1", "topk_ids", "topk_probs")
    return {k: out[k] for k in keep if k in out}


def fmt_table(rows: list[dict]) -> str:
    head = (f"{'size':>9} {'B':>2} {'fine':>5} {'compile s':>9} {'ms/pair med':>11} {'p90':>8} {'FPN ms/pair':>11} "
            f"{'ratio':>6} {'XLA MB':>8} {'RSS MB':>8} {'dev MB':>7} {'matches':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        dev = "-" if r["device_peak_mb"] is None else f"{r['device_peak_mb']:.0f}"
        lines.append(f"{r['size']:>9} {r['batch']:>2} {r['fine']:>5} {r['compile_s']:>9.1f} {r['median_ms']:>11.1f} "
                     f"{r['p90_ms']:>8.1f} {r['fpn_median_ms']:>11.1f} {r['ratio_matcher_fpn']:>6.2f} "
                     f"{r['xla_mb']:>8.0f} {r['host_peak_rss_mb']:>8.0f} {dev:>7} {r['valid_matches']:>7}")
    return "\n".join(lines)


def fmt_stages(rows: list[dict]) -> str:
    names = ("backbone", "topicformer", "coarse_matching", "fine", "sum")
    head = f"{'size':>9} {'B':>2} " + " ".join(f"{n:>12}" for n in names) + f" {'whole':>8}   (ms per pair)"
    lines = [head, "-" * len(head)]
    for r in rows:
        if "stages" in r:
            s = r["stages"]
            lines.append(f"{r['size']:>9} {r['batch']:>2} " + " ".join(f"{s[n]:>12.1f}" for n in names)
                         + f" {r['median_ms']:>8.1f}")
    return "\n".join(lines)


def gemm_rate(dtype, warmup: int, runs: int, m: int = 4096, k: int = 512, n: int = 512) -> float:
    """G multiply-adds per second of one [m, k] x [k, n] GEMM (a shape at which this machine's large
    GEMMs run at their best), from its fastest of at least 20 runs: the most any stage can hope for.
    float32 at HIGHEST; bfloat16 operands accumulate in float32 (as the model's bf16 products do: XLA:CPU's
    bf16 x bf16 -> bf16 dot is a slower kernel, at about half the rate on the dev CPU)."""
    a = jnp.ones((m, k), dtype)
    b = jnp.ones((k, n), dtype)
    exe, _ = compile_timed(_gemm(dtype), a, b)
    return m * k * n / 1e9 / min(timed(exe, (a, b), max(warmup, 3), max(runs, 20)))


def _gemm(dtype):
    """a @ b as the model multiplies in `dtype`: bfloat16 operands accumulated in float32, float32 at HIGHEST."""
    if jnp.dtype(dtype) == jnp.bfloat16:
        return lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32)
    return lambda a, b: jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST)


def add_work_floors(row: dict, gemm_gmac_s: float) -> None:
    """The matcher / FPN ratio that the stages' work allows, with the fine stage on the full buffer:
    `work_floor` if every stage after the backbone ran at the backbone's multiply-add rate,
    `work_floor_at_gemm_rate` if they all ran at `gemm_rate` (the FPN as measured)."""
    w = row["stages"]["work_gmac"]
    after = w["topicformer"] + w["coarse_matching"] + w["fine"]
    row["work_floor"] = 1.0 + after / w["backbone"]
    row["work_floor_at_gemm_rate"] = 1.0 + after / (gemm_gmac_s * row["fpn_median_ms"] / 1e3)


def fmt_work(rows: list[dict]) -> str:
    names = ("backbone", "topicformer", "coarse_matching", "fine")
    head = (f"{'size':>9} {'B':>2} " + " ".join(f"{n:>15}" for n in names)
            + f" {'floor':>6} {'at GEMM':>7}   (G multiply-adds per pair | G/s in the stage profile)")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "stages" in r:
            s, w = r["stages"], r["stages"]["work_gmac"]
            cells = [f"{w[n]:>6.1f} | {w[n] / s[n] * 1e3:>6.0f}" for n in names]
            lines.append(f"{r['size']:>9} {r['batch']:>2} " + " ".join(f"{c:>15}" for c in cells)
                         + f" {r['work_floor']:>6.2f} {r['work_floor_at_gemm_rate']:>7.2f}")
    return "\n".join(lines)


def batch_scaling(rows: list[dict]) -> list[str]:
    """Per size: per-pair cost of each batch relative to batch 1 (should be <= 1)."""
    out = []
    for size in dict.fromkeys(r["size"] for r in rows):
        per = {r["batch"]: r["median_ms"] for r in rows if r["size"] == size}
        if 1 in per:
            for b, ms in sorted(per.items()):
                if b != 1:
                    verdict = "ok" if ms <= per[1] * 1.02 else "MORE per pair than batch 1"
                    out.append(f"{size}: batch {b} / batch 1 per pair = {ms / per[1]:.2f} ({verdict})")
    return out


MATCHERS = ("topicfm_lite", "topicfm_outdoor", "xfeat", "xfeat_lg", "xfeat_star")


def matcher_pairs(manifest: str | None, select: str, size: tuple[int, int]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(id, image0, image1) RGB uint8 at size (W, H): the asset photos and the manifest's selected homography pairs."""
    import re

    import cv2

    from topicfm_jax.utils.images import read_image

    assets = Path(__file__).resolve().parents[1] / "topicfm_jax" / "assets"
    paths = [("assets/san_marco", assets / "san_marco_0.jpg", assets / "san_marco_1.jpg")]
    if manifest:
        from topicfm_jax.data.manifest import read_manifest

        rx = re.compile(select)
        paths += [(q.id, q.image0, q.image1) for q in read_manifest(manifest)[0]
                  if q.kind == "homography" and rx.search(q.id)]
    return [(pid, *(cv2.resize(read_image(f), size, interpolation=cv2.INTER_AREA) for f in (a, b)))
            for pid, a, b in paths]


def build_matchers(names: list[str]) -> dict:
    """{name: method(image0, image1) -> dict} (the evaluation's methods; TopicFM at the size given)."""
    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.evaluation.methods import topicfm_method
    from topicfm_jax.inference.matcher import Matcher

    out = {}
    for name in names:
        if name == "topicfm_lite":
            out[name] = topicfm_method(Matcher.default("lite").with_resize(ResizeConfig("none", 0)))
        elif name == "topicfm_outdoor":
            out[name] = topicfm_method(Matcher.random("outdoor").with_resize(ResizeConfig("none", 0)))
        elif name.startswith("xfeat"):
            from topicfm_jax.evaluation.xfeat import xfeat_method

            out[name] = xfeat_method(name)
        else:
            raise SystemExit(f"--matcher-list: unknown matcher {name!r}; choose from {', '.join(MATCHERS)}")
    return out


def compare_matchers(matchers: dict, pairs: list, warmup: int, runs: int) -> dict:
    """{name: {median_ms, p90_ms, matches, matches_per_s}}: every pair with each matcher in turn, per run."""
    times = {n: [] for n in matchers}
    counts = {n: [] for n in matchers}
    for r in range(warmup + runs):
        for name, m in matchers.items():
            for _, im0, im1 in pairs:
                t = time.perf_counter()
                res = m(im0, im1)
                dt = time.perf_counter() - t
                if r >= warmup:
                    times[name].append(dt)
                    counts[name].append(len(res["confidence"]))
    out = {}
    for name in matchers:
        st = stats(times[name], 1)
        n = float(np.mean(counts[name]))
        out[name] = {**st, "matches": n, "matches_per_s": n / (st["median_ms"] / 1e3)}
    return out


def fmt_matchers(size: str, res: dict) -> str:
    head = f"{'matcher':>16} {'size':>9} {'ms/pair med':>11} {'p90':>8} {'matches/pair':>12} {'matches/s':>10}"
    lines = [head, "-" * len(head)]
    for name, r in res.items():
        rate = "(random)" if name == "topicfm_outdoor" else f"{r['matches_per_s']:.0f}"
        lines.append(f"{name:>16} {size:>9} {r['median_ms']:>11.1f} {r['p90_ms']:>8.1f} {r['matches']:>12.0f} "
                     f"{rate:>10}")
    return "\n".join(lines)


def main_matchers(a, kept: bool) -> int:
    """--matchers: whole matchers on the same real pairs (see the module doc)."""
    names = [n.strip() for n in a.matcher_list.split(",") if n.strip()]
    matchers = build_matchers(names)
    dev = jax.devices()[0]
    env = dict(device=f"{dev.platform}: {dev.device_kind}", jax=jax.__version__, cpu_count=os.cpu_count(),
               machine=platform.machine(), runs=a.runs, warmup=a.warmup, keep_host_memory=kept)
    if any(n.startswith("xfeat") for n in names):
        from topicfm_jax.evaluation.xfeat import models, versions

        env.update(versions(), torch_threads=models()["torch"].get_num_threads())
    rows = {}
    for w, h in parse_sizes(a.sizes):
        pairs = matcher_pairs(a.manifest, a.select, (w, h))
        print(f"matchers at {w}x{h}: {len(pairs)} pairs ({', '.join(pid for pid, _, _ in pairs)}), {a.runs} runs "
              f"after {a.warmup} warm-up, {env['device']}, {os.cpu_count()} CPUs", flush=True)
        res = compare_matchers(matchers, pairs, a.warmup, a.runs)
        rows[f"{w}x{h}"] = {"pairs": [pid for pid, _, _ in pairs], "matchers": res}
        print(fmt_matchers(f"{w}x{h}", res))
        print("topicfm_outdoor has random weights: its time only (its matches mean nothing)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(env=env, matchers=rows), indent=1))
        print(f"wrote {a.json}")
    return 0


# --------------------------------------------------------------------------------------------
# --cpu-bf16: the `fast` policy on a CPU with bf16 units (issue 49)
# --------------------------------------------------------------------------------------------

BF16_TARGETS = dict(lite_fast_vs_exact=0.5, lite_fast_vs_torch_fp32=0.6, sfm_fast_vs_exact=0.6)


def torch_fpn(cfg, variables):
    """A PyTorch FPN_8_2 (the reference's backbone layout) with cfg's dims and `variables`' backbone weights,
    in eval mode. AAAI-23 generation only (the lite preset's)."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    if cfg.plus:
        raise SystemExit("--cpu-bf16: the PyTorch anchor is the AAAI-23 FPN; use an AAAI-23 preset")
    p, bs = variables["params"]["backbone"], variables["batch_stats"]["backbone"]

    def conv(path, stride=1):
        k = np.asarray(path["kernel"], np.float32)  # HWIO
        m = nn.Conv2d(k.shape[2], k.shape[3], k.shape[0], stride, k.shape[0] // 2, bias=False)
        m.weight.data = torch.from_numpy(np.ascontiguousarray(k.transpose(3, 2, 0, 1)))
        return m

    def bn(pp, ss):
        m = nn.BatchNorm2d(len(pp["scale"]), eps=1e-5)
        for name, v in (("weight", pp["scale"]), ("bias", pp["bias"]), ("running_mean", ss["mean"]),
                        ("running_var", ss["var"])):
            getattr(m, name).data = torch.from_numpy(np.asarray(v, np.float32).copy())
        return m

    class Block(nn.Module):  # conv3x3 -> BN -> GELU (exact erf, torch's default)
        def __init__(self, name, stride=1, parent=None):
            super().__init__()
            pp, ss = (p, bs) if parent is None else (p[parent], bs[parent])
            self.conv, self.bn = conv(pp[name]["conv"], stride), bn(pp[name]["bn"], ss[name]["bn"])

        def forward(self, x):
            return F.gelu(self.bn(self.conv(x)))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1, self.bn1 = conv(p["conv1"], 2), bn(p["bn1"], bs["bn1"])
            self.layers = nn.ModuleList([nn.Sequential(Block(f"layer{i}_0", 1 if i == 1 else 2), Block(f"layer{i}_1"))
                                         for i in (1, 2, 3, 4)])
            self.outconv = nn.ModuleList([conv(p[f"layer{i}_outconv"]) for i in (3, 2, 1)])
            self.outconv2 = nn.ModuleList([nn.Sequential(Block("block", parent=f"layer{i}_outconv2"),
                                                         conv(p[f"layer{i}_outconv2"]["conv"])) for i in (3, 2, 1)])

        def forward(self, x):
            x0 = F.relu(self.bn1(self.conv1(x)))
            x1 = self.layers[0](x0)
            x2 = self.layers[1](x1)
            x3 = self.layers[2](x2)
            x4 = self.layers[3](x3)
            up = lambda t: F.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=True)  # noqa: E731
            y3 = self.outconv2[0](self.outconv[0](x3) + up(x4))
            y2 = self.outconv2[1](self.outconv[1](x2) + up(y3))
            y1 = self.outconv2[2](self.outconv[2](x1) + up(y2))
            return y3, y1

    return Net().eval()


def check_torch_fpn(net, cfg, variables, x: np.ndarray) -> float:
    """Largest |PyTorch FPN - ours| over both outputs, relative to their scale (images x [B, H, W] float32)."""
    import torch

    bb = dict(params=variables["params"]["backbone"], batch_stats=variables["batch_stats"]["backbone"])
    ours = FPN(cfg.backbone.initial_dim, tuple(cfg.backbone.block_dims)).apply(bb, jnp.asarray(x)[..., None])
    with torch.inference_mode():
        theirs = net(torch.from_numpy(x)[:, None])
    err = 0.0
    for a, b in zip(ours, theirs):
        b = b.permute(0, 2, 3, 1).numpy()
        err = max(err, float(np.abs(np.asarray(a) - b).max() / np.abs(b).max()))
    return err


def agreement(a, b, info) -> dict:
    """`fast` (b) against `exact` (a), one pair of `match_batch_raw` outputs: the cell pairs (i, j) both keep
    over all, and the shift of their image-1 keypoints in original pixels (median, max)."""
    (_, _, _, s1), = info
    sa = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(a.i_ids[0], a.j_ids[0])) if a.valid[0, k]}
    sb = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(b.i_ids[0], b.j_ids[0])) if b.valid[0, k]}
    common = sorted(sa.keys() & sb.keys())
    shift = np.array([np.abs((a.keypoints1[0, sa[c]] - b.keypoints1[0, sb[c]]) * s1).max() for c in common])
    return dict(matches_exact=len(sa), matches_fast=len(sb), jaccard=len(common) / max(len(sa.keys() | sb.keys()), 1),
                shift_median_px=float(np.median(shift)) if len(shift) else None,
                shift_max_px=float(shift.max()) if len(shift) else None)


def time_turns(calls: dict, warmup: int, runs: int) -> dict:
    """{name: {median_ms, p90_ms, cpu_ms}}: every call once per run, in turn (all see the same load)."""
    wall = {n: [] for n in calls}
    cpu = {n: [] for n in calls}
    for r in range(warmup + runs):
        for name, fn in calls.items():
            c, t = time.process_time(), time.perf_counter()
            jax.block_until_ready(fn())
            if r >= warmup:
                wall[name].append(time.perf_counter() - t)
                cpu[name].append(time.process_time() - c)
    return {n: dict(**stats(wall[n], 1), cpu_ms=float(np.median(cpu[n]) * 1e3)) for n in calls}


def fmt_turns(title: str, res: dict) -> str:
    head = f"{title:>34} {'ms med':>9} {'p90':>8} {'CPU ms':>8}"
    lines = [head, "-" * len(head)]
    for name, r in res.items():
        lines.append(f"{name:>34} {r['median_ms']:>9.1f} {r['p90_ms']:>8.1f} {r['cpu_ms']:>8.1f}")
    return "\n".join(lines)


FLOOR_ROWS = 16384  # `conv_gemm_floor` times each conv's GEMM over blocks of this many output pixels


def conv_gemm_floor(cfg, hw: tuple[int, int], images: int, warmup: int, runs: int) -> dict:
    """The compute floor of the backbone's convolutions at input size hw (`models.conv.conv_shapes`, `images`
    images): each conv's multiply-adds at the rate this CPU's GEMM reaches on the conv's own im2col shape,
    [rows, k * k * Cin] x [k * k * Cin, Cout], timed on FLOOR_ROWS-row blocks of a given im2col matrix (so
    building it, or a direct convolution's data movement, costs nothing here) and scaled to the conv's
    images * Ho * Wo rows; no epilogue. ms per call summed over the convs, with bfloat16 operands (float32
    accumulation) and in float32 (HIGHEST), each GEMM's fastest of `runs`. The first is what the backbone
    costs under `fast` if every convolution ran as fast as the CPU's bf16 GEMM and all else were free; the
    7x7 stem on the gray image counts at the float32 rate (it stays a float32 convolution:
    `models.conv.MIN_GEMM_CIN`)."""
    from topicfm_jax.models.conv import MIN_GEMM_CIN, conv_shapes

    rates: dict = {}

    def ms_per_row(dtype, k_dim: int, n: int) -> float:
        if (dtype, k_dim, n) not in rates:
            a, b = jnp.ones((FLOOR_ROWS, k_dim), dtype), jnp.ones((k_dim, n), dtype)
            exe = compile_timed(_gemm(dtype), a, b)[0]
            rates[(dtype, k_dim, n)] = 1e3 * min(timed(exe, (a, b), warmup, runs)) / FLOOR_ROWS
        return rates[(dtype, k_dim, n)]

    out = dict(bf16_ms=0.0, f32_ms=0.0, gmac=0.0)
    for _, (h, w, cin), k, stride, cout in conv_shapes(cfg.backbone.initial_dim, tuple(cfg.backbone.block_dims), hw):
        m = images * (h // stride) * (w // stride)
        t32 = m * ms_per_row(jnp.float32, k * k * cin, cout)
        out["f32_ms"] += t32
        out["bf16_ms"] += m * ms_per_row(jnp.bfloat16, k * k * cin, cout) if cin >= MIN_GEMM_CIN else t32
        out["gmac"] += m * cin * k * k * cout / 1e9
    return out


def verdict(name: str, ratio: float, target: float) -> str:
    return f"  {name}: {ratio:.2f} (target <= {target:g}): {'MET' if ratio <= target else 'NOT met'}"


def main_cpu_bf16(a, kept: bool) -> int:
    """--cpu-bf16 (see the module doc)."""
    import cv2
    import torch

    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.inference.matcher import Matcher
    from topicfm_jax.precision import uses_bf16
    from topicfm_jax.utils.cpu_features import bf16_support
    from topicfm_jax.utils.images import read_image

    support = bf16_support()
    dev = jax.devices()[0]
    torch.set_num_threads(os.cpu_count() or 1)
    env = dict(device=f"{dev.platform}: {dev.device_kind}", jax=jax.__version__, torch=torch.__version__,
               cpu_count=os.cpu_count(), machine=platform.machine(), cpu_bf16=support.describe(),
               runs=a.runs, warmup=a.warmup, keep_host_memory=kept, load_start=os.getloadavg())
    print(f"CPU bf16 units: {support.describe()}; {env['device']}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads); load average {_load()}", flush=True)
    base = Matcher.default("lite")
    if not uses_bf16(base.cfg.replace(precision="fast"), "conv"):
        print("NOTE: `fast` runs without the bf16 convolutions here (no bf16 units, or TOPICFM_CPU_BF16=0): "
              "the numbers below measure the old `fast`, not the bf16 GEMM path", flush=True)

    def variant(**changes):
        return Matcher(base.cfg.replace(**changes), base.variables, bucket=16).with_resize(ResizeConfig("none", 0))

    lite = {"exact": variant(), "fast": variant(precision="fast"),
            "fast, no bf16 convs": variant(precision="fast", cpu_bf16=False)}
    assets = Path(__file__).resolve().parents[1] / "topicfm_jax" / "assets"
    ((w, h),) = parse_sizes(a.sizes or ("320x240" if a.quick else "640x480"))[:1]
    ims = [cv2.resize(read_image(assets / f"san_marco_{k}.jpg", gray=True), (w, h), interpolation=cv2.INTER_AREA)
           for k in (0, 1)]
    x = np.stack(ims).astype(np.float32) / 255.0
    net = torch_fpn(base.cfg, base.variables)
    env["torch_fpn_vs_ours"] = check_torch_fpn(net, base.cfg, base.variables, x)
    tx = torch.from_numpy(x)[:, None]

    def torch_call(bf16: bool):
        def run():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return [t.float().numpy() for t in net(tx)]
        return run

    calls = {name: (lambda m=m: m(*ims)) for name, m in lite.items()}
    calls["PyTorch FPN alone, float32"] = torch_call(False)
    calls["PyTorch FPN alone, bf16 autocast"] = torch_call(True)
    # our backbone alone (TopicFM.extract on both images, the matcher's compile options), under both policies
    xj = jnp.asarray(x)[..., None]
    for name in ("exact", "fast"):
        cfg = lite[name].cfg
        exe, _ = compile_timed(lambda v, a, b, cfg=cfg: TopicFM(cfg).apply(v, a, b, method=TopicFM.extract),
                               lite[name].variables, xj[:1], xj[1:], compiler_options=_options(cfg))
        calls[f"backbone alone, {name}"] = lambda exe=exe, v=lite[name].variables: exe(v, xj[:1], xj[1:])
    print(f"\nlite at {w}x{h}: the asset photos, {a.runs} runs after {a.warmup} warm-up, variants in turn", flush=True)
    res = time_turns(calls, a.warmup, a.runs)
    load_lite = _load()
    out_exact, info = lite["exact"].match_batch_raw([tuple(ims)])
    out_fast, _ = lite["fast"].match_batch_raw([tuple(ims)])
    agree = agreement(jax.device_get(out_exact), jax.device_get(out_fast), info)
    print(fmt_turns(f"lite {w}x{h}, per pair", res))
    print(f"PyTorch FPN = ours within {env['torch_fpn_vs_ours']:.1e} (relative); fast vs exact: {agree}; "
          f"load average {load_lite}")
    rows = {"lite": dict(size=f"{w}x{h}", times=res, agreement=agree, load=load_lite)}
    floor = conv_gemm_floor(base.cfg, (h, w), 2, max(a.warmup, 2), max(a.runs, 5))
    t = {k: r["median_ms"] for k, r in res.items()}
    rest_fast = t["fast"] - t["backbone alone, fast"]
    bound = floor["bf16_ms"] + rest_fast
    rows["lite"]["bound"] = dict(conv_gemms=floor, rest_of_fast_ms=rest_fast, fast_floor_ms=bound,
                                 floor_vs_exact=bound / t["exact"],
                                 floor_vs_torch_fp32=bound / t["PyTorch FPN alone, float32"])
    print(f"What bounds `fast` here: the backbone's convolutions ({floor['gmac']:.1f} G multiply-adds for the two "
          f"images) at this CPU's GEMM rate for their shapes take {floor['bf16_ms']:.0f} ms with bf16 operands and "
          f"{floor['f32_ms']:.0f} ms in float32 (compute only: no data movement, no epilogues); our backbone alone "
          f"takes {t['backbone alone, exact']:.0f} ms under exact, {t['backbone alone, fast']:.0f} ms under fast; the "
          f"rest of the fast matcher {rest_fast:.0f} ms. Even with every convolution at the bf16 GEMM rate and nothing "
          f"else changed, fast >= {bound:.0f} ms = {bound / t['exact']:.2f}x exact and "
          f"{bound / t['PyTorch FPN alone, float32']:.2f}x the PyTorch float32 FPN.", flush=True)

    if not a.no_sfm:
        scene = Path(a.sfm_images)
        files = sorted(scene.glob("*.jpg"))[:2]
        if len(files) < 2:
            raise SystemExit(f"--sfm-images: fewer than two .jpg in {scene}")
        big = [read_image(f, gray=True) for f in files]
        side = max(big[0].shape)
        sfm = {"exact": base.with_resize(ResizeConfig("longer", side)),
               "fast": base.with_precision("fast").with_resize(ResizeConfig("longer", side))}

        feats = {n: (m.extract(big[0]), m.extract(big[1])) for n, m in sfm.items()}

        def extract_both(m):
            def run():
                f0, f1 = m.extract(big[0]), m.extract(big[1])
                return f0.feat_f, f1.feat_f
            return run

        def match(m, f):
            return lambda: m.match_features(*f).keypoints0

        print(f"\nSfM-size matching: {files[0].name}, {files[1].name} of {scene} at "
              f"{big[0].shape[1]}x{big[0].shape[0]} (extract both, then match_features on their features), "
              f"{a.sfm_runs} runs after 1 warm-up", flush=True)
        calls = {}
        for n, m in sfm.items():
            calls[f"{n}: extract both"] = extract_both(m)
            calls[f"{n}: match_features"] = match(m, feats[n])
        res_sfm = time_turns(calls, 1, a.sfm_runs)
        for n in sfm:  # a pair's time: both parts (their medians)
            res_sfm[n] = {k: res_sfm[f"{n}: extract both"][k] + res_sfm[f"{n}: match_features"][k]
                          for k in ("median_ms", "p90_ms", "cpu_ms")}
        load_sfm = _load()
        print(fmt_turns("SfM pair, extract + match", res_sfm) + f"\nload average {load_sfm}")
        floor = conv_gemm_floor(base.cfg, big[0].shape[:2], 2, 1, max(a.sfm_runs, 3))
        bound = floor["bf16_ms"] + res_sfm["fast: match_features"]["median_ms"]
        exact_ms = res_sfm["exact"]["median_ms"]
        rows["sfm"] = dict(images=[str(f) for f in files], times=res_sfm, load=load_sfm,
                           bound=dict(conv_gemms=floor, fast_floor_ms=bound, floor_vs_exact=bound / exact_ms))
        print(f"What bounds `fast` here: the convolutions of both images ({floor['gmac']:.0f} G multiply-adds) at the "
              f"bf16 GEMM rate take {floor['bf16_ms']:.0f} ms ({floor['f32_ms']:.0f} ms in float32); with fast's "
              f"match_features as measured, fast >= {bound:.0f} ms = {bound / exact_ms:.2f}x exact.",
              flush=True)

    ratios = dict(lite_fast_vs_exact=t["fast"] / t["exact"],
                  lite_fast_vs_torch_fp32=t["fast"] / t["PyTorch FPN alone, float32"],
                  lite_fast_vs_torch_bf16=t["fast"] / t["PyTorch FPN alone, bf16 autocast"],
                  lite_fast_vs_old_fast=t["fast"] / t["fast, no bf16 convs"])
    if "sfm" in rows:
        st = rows["sfm"]["times"]
        ratios["sfm_fast_vs_exact"] = st["fast"]["median_ms"] / st["exact"]["median_ms"]
    print(f"\nTargets (medians; load average at the start {env['load_start'][0]:.1f}, now {_load()}: "
          f"{os.cpu_count()} CPUs{', shared' if max(os.getloadavg()[0], env['load_start'][0]) > 1.0 else ''}):")
    for name, target in BF16_TARGETS.items():
        if name in ratios:
            print(verdict(name, ratios[name], target))
    print(verdict("moonshot, lite fast vs PyTorch bf16 FPN", ratios["lite_fast_vs_torch_bf16"], 1.0))
    print(f"  lite fast vs fast without the bf16 convolutions: {ratios['lite_fast_vs_old_fast']:.2f}")
    busy = max(env["load_start"][0], os.getloadavg()[0])
    if busy > (os.cpu_count() or 1):
        t32, t16 = t["PyTorch FPN alone, float32"], t["PyTorch FPN alone, bf16 autocast"]
        print(f"  CAUTION: the machine was oversubscribed (load {busy:.1f} on {os.cpu_count()} CPUs). PyTorch's OpenMP "
              f"threads lose more than XLA's under contention (its bf16 FPN ran {t32 / t16:.2f}x its float32 one "
              "here), so the ratios against PyTorch flatter `fast`; rerun on a quiet machine for those two.")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(env=env, results=rows, ratios=ratios, targets=BF16_TARGETS), indent=1))
        print(f"wrote {a.json}")
    return 0


def main_bf16_accuracy(a) -> int:
    """--cpu-bf16 --accuracy MANIFEST: `fast` against `exact` on the manifest's homography pairs, as eval.py
    scores them (see the module doc)."""
    import cv2

    from topicfm_jax import geometry as geo
    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.data.manifest import read_manifest
    from topicfm_jax.evaluation import metrics
    from topicfm_jax.evaluation.base import EvalOptions
    from topicfm_jax.evaluation.runner import prepare
    from topicfm_jax.inference.matcher import Matcher
    from topicfm_jax.utils.cpu_features import bf16_support

    print(f"CPU bf16 units: {bf16_support().describe()}; load average {_load()}", flush=True)
    base = Matcher.default("lite").with_resize(ResizeConfig("none", 0))
    ms = {"exact": base, "fast": base.with_precision("fast")}
    pairs = [q for q in read_manifest(a.accuracy)[0] if q.kind == "homography"]
    opts = EvalOptions()
    rng = np.random.default_rng(0)
    thresholds = metrics.HOMOGRAPHY_AUC_THRESHOLDS_PX
    errs = {n: [] for n in ms}  # eval.py's order (top-k by confidence)
    shuffled = {n: [[] for _ in range(a.orders)] for n in ms}  # the same matches in a.orders random orders
    rows = []
    for q in pairs:
        img0, img1, rs0, rs1, _ = prepare(q, opts)
        h_gt = geo.rescale_homography(q.H_0to1, rs0.scale, rs1.scale)
        raw = {}
        for n, m in ms.items():
            out, info = m.match_batch_raw([(img0, img1)])
            raw[n] = jax.device_get(out)
            v = raw[n].valid[0]
            (_, _, s0, s1), = info
            k0, k1 = raw[n].keypoints0[0][v] * s0, raw[n].keypoints1[0][v] * s1
            c = raw[n].confidence[0][v]
            errs[n].append(geo.homography_corner_error(h_gt, geo.estimate_homography(k0, k1, c)[0], rs0.new))
            top = np.argsort(-c, kind="stable")[:geo.HOMOGRAPHY_TOP_K]
            for r in range(a.orders):
                o = rng.permutation(top)
                H = None
                if len(o) >= 4:
                    H, _ = cv2.findHomography(k0[o], k1[o], cv2.RANSAC, geo.HOMOGRAPHY_RANSAC_PX,
                                              confidence=geo.HOMOGRAPHY_CONFIDENCE)
                ok = H is not None and H.shape == (3, 3) and np.isfinite(H).all()
                shuffled[n][r].append(geo.homography_corner_error(h_gt, H if ok else None, rs0.new))
        ag = agreement(raw["exact"], raw["fast"], info)
        rows.append(dict(id=q.id, **ag, corner_error={n: errs[n][-1] for n in ms}))
        print(f"  {q.id:28s} matches {ag['matches_exact']:5d} / {ag['matches_fast']:5d}, Jaccard {ag['jaccard']:.3f}, "
              f"shift median {ag['shift_median_px']:.4f} px, max {ag['shift_max_px']:.3f} px; corner error "
              f"{errs['exact'][-1]:.2f} / {errs['fast'][-1]:.2f} px", flush=True)
    summary = {}
    for n in ms:
        auc = metrics.error_auc(errs[n], thresholds)
        per_order = [metrics.error_auc(e, thresholds) for e in shuffled[n]]
        summary[n] = dict(eval_order={k: 100 * v for k, v in auc.items()},
                          shuffled_mean={k: 100 * float(np.mean([d[k] for d in per_order])) for k in auc},
                          shuffled_sd={k: 100 * float(np.std([d[k] for d in per_order])) for k in auc})
    shifts = np.array([r["shift_median_px"] for r in rows])
    print(f"\n{len(pairs)} homography pairs; AUC@3/5/10 px (eval.py's order | mean (sd) over {a.orders} random orders "
          "of the same matches):")
    for n, sm in summary.items():
        e, mu, sd = sm["eval_order"], sm["shuffled_mean"], sm["shuffled_sd"]
        print(f"  {n:5s} " + " / ".join(f"{e[k]:.2f}" for k in e) + " | "
              + " / ".join(f"{mu[k]:.2f} ({sd[k]:.2f})" for k in mu))
    d5 = {k: summary["fast"][k]["auc@5"] - summary["exact"][k]["auc@5"] for k in ("eval_order", "shuffled_mean")}
    print(f"  fast - exact, AUC@5: {d5['eval_order']:+.2f} (eval.py's order), {d5['shuffled_mean']:+.2f} (mean over "
          f"orders; target within 0.5); per-pair shift medians: median {np.median(shifts):.4f} px, largest "
          f"{shifts.max():.4f} px (target <= 0.15); load average {_load()}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(cpu_bf16=bf16_support().describe(), pairs=rows, summary=summary,
                                                orders=a.orders), indent=1))
        print(f"wrote {a.json}")
    return 0


def _load() -> str:
    return " / ".join(f"{x:.1f}" for x in os.getloadavg()) + " (1 / 5 / 15 min)"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="outdoor")
    p.add_argument("--sizes", default=None,
                   help="W x H network sizes, comma separated (default 640x480,896x672,1200x896; --matchers 640x480; "
                        "--cpu-bf16: the first, default 640x480)")
    p.add_argument("--batches", default="1,4")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--precision", default="exact", choices=("exact", "fast"), help="precision policy (cfg.precision)")
    p.add_argument("--no-stages", action="store_true", help="skip the per-stage profile")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: one small size, batch 1, 2 runs (--matchers: 320x240, 1 run)")
    p.add_argument("--no-keep-memory", action="store_true",
                   help="leave glibc malloc as it is (see topicfm_jax.utils.host_memory; the CLI keeps freed memory)")
    p.add_argument("--matchers", action="store_true",
                   help="time whole matchers (TopicFM lite and outdoor, XFeat, XFeat + LighterGlue, XFeat*) on the "
                        "same real pairs instead (see above; XFeat needs the baselines extra)")
    p.add_argument("--matcher-list", default=",".join(MATCHERS),
                   help=f"--matchers: which (default {','.join(MATCHERS)})")
    p.add_argument("--manifest", help="--matchers: also the homography pairs of this manifest matching --select")
    p.add_argument("--select", default=r"^(oxford/\w+|hpatches/\w+)/1-2$", help="--matchers: regex on pair ids")
    p.add_argument("--cpu-bf16", action="store_true",
                   help="time `fast` against `exact` on a CPU with bf16 units, beside the PyTorch FPN (see above)")
    p.add_argument("--sfm-images", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "multiview"
                                               / "fountain_p11" / "images"),
                   help="--cpu-bf16: folder whose first two .jpg are the SfM-size pair (default: fountain-P11)")
    p.add_argument("--sfm-runs", type=int, default=3, help="--cpu-bf16: runs of the SfM-size pair (default 3)")
    p.add_argument("--no-sfm", action="store_true", help="--cpu-bf16: skip the SfM-size pair")
    p.add_argument("--accuracy", metavar="MANIFEST",
                   help="--cpu-bf16: instead of timing, `fast` against `exact` on this manifest's homography pairs "
                        "(matches, keypoint shifts, AUC as eval.py and over --orders random match orders)")
    p.add_argument("--orders", type=int, default=20, help="--accuracy: random orders of each match set (default 20)")
    a = p.parse_args(argv)
    kept = False if a.no_keep_memory else keep_freed_memory()  # before the first JAX computation
    if a.cpu_bf16:
        if "--runs" not in (argv if argv is not None else sys.argv[1:]):
            a.runs = 5
        if a.quick:  # the lite matcher at 320x240 unless --sizes says otherwise
            a.runs, a.warmup, a.sfm_runs = 1, 1, 1
        return main_bf16_accuracy(a) if a.accuracy else main_cpu_bf16(a, kept)
    if a.matchers:
        a.sizes = a.sizes or ("320x240" if a.quick else "640x480")
        if a.quick:
            a.runs, a.warmup = 1, 1
        return main_matchers(a, kept)
    a.sizes = a.sizes or "640x480,896x672,1200x896"
    if a.quick:
        a.sizes, a.runs, a.warmup = "160x128", 2, 1
        if "--batches" not in (argv if argv is not None else sys.argv[1:]):
            a.batches = "1"
    sizes = parse_sizes(a.sizes)
    batches = [int(b) for b in a.batches.split(",")]

    cfg = dataclasses.replace(preset(a.preset), compute_dtype=a.dtype, precision=a.precision)
    t = time.perf_counter()
    v = prepare_variables(cfg, random_variables(cfg, 0))
    dev = jax.devices()[0]
    env = dict(preset=a.preset, dtype=a.dtype, precision=a.precision,
               device=f"{dev.platform}: {dev.device_kind}", jax=jax.__version__,
               cpu_count=os.cpu_count(), machine=platform.machine(), runs=a.runs, warmup=a.warmup,
               init_s=time.perf_counter() - t, xla_flags=os.environ.get("XLA_FLAGS", ""), keep_host_memory=kept)
    env["gemm_gmac_s"] = gemm_rate(jnp.dtype(a.dtype), a.warmup, a.runs)
    print(f"TopicFM inference benchmark: preset {a.preset}, {a.dtype}, {env['device']}, jax {jax.__version__}, "
          f"{os.cpu_count()} CPUs, {a.runs} runs after {a.warmup} warm-up, freed host memory "
          f"{'kept' if kept else 'returned to the OS'}", flush=True)
    rows = []
    all_slots = dataclasses.replace(cfg, match=dataclasses.replace(cfg.match, fine_on_valid_only=False))
    for w, h in sizes:
        for b in batches:
            for c in (cfg, all_slots):
                r = bench_one(c, v, w, h, b, a.warmup, a.runs, not a.no_stages and c is cfg)
                if "stages" in r:
                    add_work_floors(r, env["gemm_gmac_s"])
                rows.append(r)
                print(f"  {r['size']} batch {b} fine={r['fine']}: {r['median_ms']:.1f} ms/pair (compile "
                      f"{r['compile_s']:.1f} s, matcher/FPN {r['ratio_matcher_fpn']:.2f})", flush=True)
    print()
    print(fmt_table(rows))
    if any("stages" in r for r in rows):
        print()
        print(fmt_stages(rows))
        print()
        print(fmt_work(rows))
        print(f"work with the fine stage on the full buffer. floor: the matcher / FPN ratio if every stage after "
              f"the backbone ran at the backbone's multiply-add rate; at GEMM: if they ran at {env['gemm_gmac_s']:.0f} "
              f"G/s, this machine's large-GEMM rate in {a.dtype}")
    print()
    for mode in ("valid", "all"):
        sub = [r for r in rows if r["fine"] == mode]
        for line in batch_scaling(sub):
            print(f"fine={mode}: {line}")
        worst = max(r["ratio_matcher_fpn"] for r in sub)
        print(f"fine={mode}: matcher / bare FPN max {worst:.2f} (target <= {FPN_TARGET}; the PyTorch reference ~1.28 "
              "with zero matches)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(env=env, results=rows), indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
