"""GPU benchmark: inference in both precision policies, training throughput at the largest batch that
fits, and the `exact` policy's parity on one fixture, in one budgeted run that writes JSON.

    PYTHONPATH=. python -m benchmarks.gpu --json $OUT/gpu.json            # on the GPU machine (< 8 min)
    PYTHONPATH=. python -m benchmarks.gpu --quick --json /tmp/gpu.json    # CPU smoke test (small preset)

Sections (each item checks the time left against --budget before it starts, and the JSON is
rewritten after every item, so a run cut short keeps what it measured); they run in priority order:
environment, parity, inference at the first size, training, inference at the other sizes, the
`fine=valid` rows:
  1. environment: device kind and memory, jax version, the work split the backend resolves to;
  2. parity: `topicfm_jax.reference.parity.run_parity` on --parity (default ../shared/parity/outdoor_full, or
     outdoor_small) under the default `exact` policy: every stage against its tolerance;
  3. inference: the outdoor matcher (random weights) as `Matcher` compiles it, sizes --sizes (W x H),
     batches --batches, policies --policies; the match buffer full and the fine stage on every slot
     (`fine=all`, the worst case: random weights find few matches, so `fine=valid` would time an
     almost empty fine stage), plus `fine=valid` at the first size and the last batch (not with
     --quick). Per row:
     compile s, ms per pair (median, p90 over --runs after --warmup), XLA's memory estimate;
  4. training: `benchmarks/train_throughput.measure` for --train-presets at --train-size (H x W),
     the batch doubled from --train-batch until a step fails (out of memory) or the budget runs
     out, then one try between the largest that fitted and the first that failed; the largest
     batch that fitted is reported with its pairs/s.
Runs on the CPU too (`--quick`: small preset, one small size, batch 1, a small training batch
search, parity skipped unless --parity names a fixture).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from topicfm_jax.utils.host_memory import keep_freed_memory  # noqa: E402

KEPT = keep_freed_memory()  # before the first JAX computation (applies on CPU only)
# before JAX starts: most of the GPU for the batch search, and compilations kept for a rerun
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.90")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", "/tmp/topicfm_jax_cache")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import images, parse_sizes, stats, timed, xla_bytes  # noqa: E402
from topicfm_jax.config import preset  # noqa: E402
from topicfm_jax.inference.network import compiled_network  # noqa: E402
from topicfm_jax.inference.network import variable_avals as _avals_key  # noqa: E402
from topicfm_jax.inference.variables import prepare_variables, random_variables  # noqa: E402
from topicfm_jax.utils.chunks import execution_settings  # noqa: E402


class Budget:
    def __init__(self, seconds: float):
        self.start, self.seconds = time.perf_counter(), seconds

    def left(self) -> float:
        return self.seconds - (time.perf_counter() - self.start)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


class Report:
    """The JSON document, written again after every item."""

    def __init__(self, path: str | None):
        self.path, self.doc = path, {}

    def put(self, section: str, value) -> None:
        self.doc[section] = value
        self.write()

    def add(self, section: str, row: dict) -> None:
        self.doc.setdefault(section, []).append(row)
        self.write()

    def write(self) -> None:
        if self.path:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            Path(self.path).write_text(json.dumps(self.doc, indent=1, default=str))


def environment(quick: bool, kept: bool) -> dict:
    d = jax.devices()[0]
    try:
        mem = {k: v for k, v in (d.memory_stats() or {}).items() if k in ("bytes_limit", "bytes_in_use")}
    except Exception:  # noqa: BLE001 - the CPU has no memory stats
        mem = {}
    return dict(device=f"{d.platform}: {d.device_kind}", device_count=jax.device_count(), jax=jax.__version__,
                python=platform.python_version(), cpu_count=os.cpu_count(), quick=quick, keep_host_memory=kept,
                memory=mem, execution=execution_settings(preset("outdoor")),
                xla_flags=os.environ.get("XLA_FLAGS", ""),
                mem_fraction=os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"))


def default_parity_fixture() -> Path | None:
    for base in (ROOT.parent / "shared" / "parity", ROOT / "shared" / "parity"):
        for name in ("outdoor_full", "outdoor_small"):
            if (base / name / "config.json").exists():
                return base / name
    return None


def parity(folder: Path) -> dict:
    from topicfm_jax.reference.parity import run_parity

    t = time.perf_counter()
    rows = run_parity(folder)
    return dict(fixture=str(folder), policy="exact", seconds=time.perf_counter() - t, ok=all(r.ok for r in rows),
                rows=[dataclasses.asdict(r) for r in rows])


def inference_row(cfg, v, w: int, h: int, batch: int, warmup: int, runs: int) -> dict:
    im0, im1, m0, m1 = images(batch, h, w)
    exe, compile_s = compiled_network(cfg, v, batch, (h, w), (h, w), _avals_key(v))
    out = exe(v, im0, im1, m0, m1)
    ts = timed(exe, (v, im0, im1, m0, m1), warmup, runs)
    return dict(size=f"{w}x{h}", batch=batch, policy=cfg.precision, dtype=cfg.compute_dtype,
                fine="valid" if cfg.match.fine_on_valid_only else "all", compile_s=compile_s, **stats(ts, batch),
                valid_matches=int(np.asarray(out.valid).sum()), buffer_slots=int(out.valid.shape[1]),
                xla_mb=(xla_bytes(exe) or 0) / 2**20)


def inference(a, report: Report, budget: Budget, sizes, on_valid_rows: bool = False) -> None:
    """Rows for `sizes` x batches x policies (full buffer); `on_valid_rows`: instead, the fine stage on
    the matches only, at the first size and the last batch."""
    base = preset(a.preset)
    v = prepare_variables(base, random_variables(base, 0))
    batches, policies = [int(b) for b in a.batches.split(",")], a.policies.split(",")
    if on_valid_rows:
        items = [(pol, sizes[0], batches[-1], True) for pol in policies]
    else:
        items = [(pol, s, b, False) for s in sizes for pol in policies for b in batches]
    for pol, (w, h), b, on_valid in items:
        tag = f"{pol} {w}x{h} batch {b} fine={'valid' if on_valid else 'all'}"
        if budget.left() < a.min_item_s:
            report.add("inference", dict(size=f"{w}x{h}", batch=b, policy=pol, skipped="budget"))
            print(f"  inference {tag}: skipped ({budget.left():.0f} s left)", flush=True)
            continue
        cfg = base.replace(precision=pol, match=dataclasses.replace(base.match, fine_on_valid_only=on_valid))
        try:
            row = inference_row(cfg, v, w, h, b, a.warmup, a.runs)
            print(f"  inference {tag}: {row['median_ms']:.2f} ms/pair (p90 {row['p90_ms']:.2f}, compile "
                  f"{row['compile_s']:.1f} s)", flush=True)
        except Exception as e:  # noqa: BLE001 - e.g. out of memory: record it and go on
            row = dict(size=f"{w}x{h}", batch=b, policy=pol, error=f"{type(e).__name__}: {str(e)[:500]}")
            print(f"  inference {tag}: FAILED {row['error'][:200]}", flush=True)
        gc.collect()
        report.add("inference", row)


def _out_of_memory(e: Exception) -> bool:
    s = f"{type(e).__name__} {e}".lower()
    return any(k in s for k in ("resource_exhausted", "out of memory", "oom", "resource exhausted", "memoryerror"))


def train_search(name: str, size, start: int, steps: int, max_tries: int, budget: Budget, min_item_s: float) -> dict:
    """Largest batch (doubling from `start`, then one try between the last fit and the first failure)
    whose training step runs; pairs/s there. Every try is kept in `tries`."""
    from benchmarks.train_throughput import measure

    paths = ("gemm",) if jax.default_backend() == "cpu" else ("xla",)
    tries, best, failed = [], None, None

    def attempt(batch: int) -> bool:
        nonlocal best, failed
        t = time.perf_counter()
        try:
            r = measure(name, size, batch, steps, paths)[paths[0]]
            tries.append(dict(batch=batch, seconds=time.perf_counter() - t, **r))
            print(f"  train {name} {size[0]}x{size[1]} batch {batch}: {r['pairs_per_s']:.2f} pairs/s "
                  f"(step {r['step_s']:.3f} s, compile {r['compile_s']:.1f} s)", flush=True)
            if best is None or batch > best["batch"]:
                best = tries[-1]
            return True
        except Exception as e:  # noqa: BLE001 - out of memory is the expected failure
            oom = _out_of_memory(e)
            tries.append(dict(batch=batch, seconds=time.perf_counter() - t, out_of_memory=oom,
                              error=f"{type(e).__name__}: {str(e)[:400]}"))
            print(f"  train {name} batch {batch}: {'out of memory' if oom else 'FAILED'} "
                  f"({type(e).__name__})", flush=True)
            if not oom:
                traceback.print_exc()
            failed = batch if failed is None else min(failed, batch)
        gc.collect()  # after the except block: its traceback no longer holds the failed try's buffers
        return False

    batch = start
    while len(tries) < max_tries and budget.left() >= min_item_s and attempt(batch):
        batch *= 2
    if best is not None and failed is not None and failed - best["batch"] > 1 and len(tries) < max_tries \
            and budget.left() >= min_item_s:
        attempt((best["batch"] + failed) // 2)
    stopped = "out of memory" if failed is not None else ("tries" if len(tries) >= max_tries else "budget")
    return dict(preset=name, size=list(size), paths=list(paths), policy="exact", largest_batch=best and best["batch"],
                pairs_per_s=best and best["pairs_per_s"], step_s=best and best["step_s"], first_failed=failed,
                stopped_by=stopped, tries=tries)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", default="gpu_benchmark.json")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: small preset and sizes, no parity")
    p.add_argument("--budget", type=float, default=420.0, help="seconds for the whole run (items past it are skipped)")
    p.add_argument("--preset", default="outdoor")
    p.add_argument("--sizes", default="640x480,1200x896", help="inference sizes, W x H")
    p.add_argument("--batches", default="1,4")
    p.add_argument("--policies", default="fast,exact")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--train-presets", default="lite,outdoor")
    p.add_argument("--train-size", default="480x640", help="H x W")
    p.add_argument("--train-batch", type=int, default=8, help="first batch of the search (doubled)")
    p.add_argument("--train-steps", type=int, default=3)
    p.add_argument("--train-tries", type=int, default=4, help="most batches tried per preset")
    p.add_argument("--parity", default="auto", help="fixture folder, 'auto' (shared/parity/outdoor_full) or 'none'")
    p.add_argument("--sections", default="parity,inference,train")
    p.add_argument("--min-item-s", type=float, default=25.0, help="do not start an item with less time left")
    a = p.parse_args(argv)
    if a.quick:
        a.preset, a.sizes, a.batches, a.runs, a.warmup = "small", "160x128", "1", 2, 1
        a.train_presets, a.train_size, a.train_batch, a.train_steps, a.train_tries = "small", "64x96", 1, 1, 2
        a.min_item_s = min(a.min_item_s, 2.0)
        if a.parity == "auto":
            a.parity = "none"
    budget, report = Budget(a.budget), Report(a.json)
    env = environment(a.quick, KEPT)
    report.put("env", env)
    report.put("args", vars(a))
    print(f"GPU benchmark on {env['device']} (jax {env['jax']}), budget {a.budget:.0f} s; "
          f"work split {env['execution']}", flush=True)
    sections = a.sections.split(",")

    if "parity" in sections and a.parity != "none":
        folder = default_parity_fixture() if a.parity == "auto" else Path(a.parity)
        if folder is None or not (folder / "config.json").exists():
            report.put("parity", dict(skipped=f"no fixture at {a.parity}"))
            print(f"parity: no fixture ({a.parity})", flush=True)
        else:
            try:
                r = parity(folder)
                bad = [row["quantity"] for row in r["rows"] if not row["ok"]]
                print(f"parity {folder.name} (exact): {'all within tolerance' if r['ok'] else 'FAILED: ' + str(bad)} "
                      f"({r['seconds']:.0f} s)", flush=True)
            except Exception as e:  # noqa: BLE001
                r = dict(fixture=str(folder), error=f"{type(e).__name__}: {str(e)[:500]}")
                print(f"parity: ERROR {r['error'][:200]}", flush=True)
            report.put("parity", r)
    sizes = parse_sizes(a.sizes)
    if "inference" in sections:  # the first size first: the target is at 640x480
        inference(a, report, budget, sizes[:1])
    if "train" in sections:
        size = tuple(int(x) for x in a.train_size.lower().split("x"))
        for name in a.train_presets.split(","):
            if budget.left() < a.min_item_s:
                report.add("train", dict(preset=name, skipped="budget"))
                print(f"  train {name}: skipped ({budget.left():.0f} s left)", flush=True)
                continue
            report.add("train", train_search(name, size, a.train_batch, a.train_steps, a.train_tries, budget,
                                             a.min_item_s))
    if "inference" in sections:
        inference(a, report, budget, sizes[1:])
        if not a.quick:
            inference(a, report, budget, sizes, on_valid_rows=True)
    report.put("elapsed_s", budget.elapsed())
    print(f"done in {budget.elapsed():.0f} s; wrote {a.json}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
