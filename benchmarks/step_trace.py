"""Where the train step's time goes, op by op: a JAX profiler trace of a few steps, summed per XLA op.

    python -m benchmarks.step_trace --preset lite --size 240x320 --batch 2 --steps 3 --top 25

Runs `train_throughput.step_call` (the compiled, donated train step on a fixed synthetic batch), warms
it up, records --steps steps with `jax.profiler` (a Perfetto trace, no TensorBoard needed) and sums
the trace's op events (XLA thunks: fusions, dots, copies, convolutions) per op name. Each op is
labelled from the compiled HLO's metadata with the model scope it came from (`TopicFM.extract`,
`TopicFM.coarse`, `TopicFM.fine_stage`, ...) and whether it is forward or backward (`transpose(jvp(`
in its op name), and the times are also summed per (scope, direction) and per kind of op (the name
without its number: `copy_bitcast_fusion`, `transpose_copy_fusion`, `dot`, ...).

Read the figures as executor-thread time, not wall time: XLA:CPU runs independent ops on several
threads at once, and Eigen's convolutions run on their own thread pool, so their events cover only
the hand-off (their time shows as the gap between the summed ops and the step's wall time).
Prints tables; --json writes them.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time
from pathlib import Path

import jax

from benchmarks import train_throughput as tt
from topicfm_jax.config import TrainConfig, preset  # noqa: E402
from topicfm_jax.parallel import make_mesh, shard_batch  # noqa: E402
from topicfm_jax.utils.host_memory import keep_freed_memory  # noqa: E402

# trace events that are not XLA ops (the runtime's own spans, Python frames)
_NOT_OPS = ("ThunkExecutor", "$", "PjitFunction", "SlinkyThreadPool", "CommonPjRt", "PjRt", "Thunk",
            "ParseArguments")
# model scope -> stage name; the innermost scope named in an op's path wins, so inner ones come first
_SCOPES = {"TopicFM.extract": "backbone", "TopicFM.coarse": "TopicFormer + dual softmax",
           "TopicFM.fine_stage": "fine stage", "TopicFM.forward_train": "slots, rest of the forward"}


def op_labels(hlo_text: str) -> dict[str, str]:
    """instruction name -> its `op_name` metadata (the jax scope path), from compiled HLO text."""
    out = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?op_name="([^"]*)"', hlo_text, re.M):
        out.setdefault(m.group(1), m.group(2))
    return out


def stage_of(op_name: str) -> str:
    """'backbone bwd', 'coarse fwd', ... from an op_name path; 'other' outside the model (optimiser,
    ground truth, losses)."""
    direction = "bwd" if "transpose(jvp(" in op_name else "fwd"
    for scope, stage in _SCOPES.items():
        if scope in op_name:
            return f"{stage} {direction}"
    return f"other {direction}" if op_name else "unlabelled"


def op_times(trace_file: str | Path) -> dict[str, tuple[float, int]]:
    """Perfetto trace (.json.gz) -> {op name: (total microseconds, number of events)}."""
    with gzip.open(trace_file, "rt") as f:
        d = json.load(f)
    events = d["traceEvents"] if isinstance(d, dict) else d
    tot, cnt = collections.defaultdict(float), collections.Counter()
    for e in events:
        if e.get("ph") != "X" or e["name"].startswith(_NOT_OPS) or "Execute" in e["name"]:
            continue
        tot[e["name"]] += float(e.get("dur", 0))
        cnt[e["name"]] += 1
    return {k: (tot[k], cnt[k]) for k in tot}


def summarise(times: dict, labels: dict, steps: int, top: int) -> dict:
    """Per op, per stage and per kind of op, ms per step (largest first)."""
    per_stage, per_kind = collections.defaultdict(float), collections.defaultdict(float)
    ops = []
    for name, (us, n) in times.items():
        ms = us / 1e3 / steps
        label = labels.get(name, "")
        stage = stage_of(label)
        per_stage[stage] += ms
        per_kind[re.sub(r"\.\d+$", "", name)] += ms
        ops.append({"op": name, "ms": ms, "calls": n // steps, "stage": stage, "op_name": label})
    ops.sort(key=lambda r: -r["ms"])

    def ranked(d):
        return dict(sorted(d.items(), key=lambda kv: -kv[1]))

    return {"ops": ops[:top], "stages": ranked(per_stage), "kinds": ranked(per_kind),
            "total_ms": sum(r["ms"] for r in ops)}


def trace_step(name: str, size, batch: int, steps: int, path: str = "auto", top: int = 25,
               trace_dir: str | None = None) -> dict:
    tc = TrainConfig(batch_size=batch, lr=1e-3, warmup_steps=1)
    mesh = make_mesh()
    cfg = tt.with_path(preset(name), path)
    b = shard_batch(tt.host_batch(size, batch), mesh)
    with tt.zero_kernel_grads(path == tt.BOUND):
        run, _, compiled = tt.step_call(cfg, tc, mesh, b)  # compiles and runs the first step
    jax.block_until_ready(run())
    out_dir = trace_dir or tempfile.mkdtemp(prefix="step_trace_")
    t = time.perf_counter()
    jax.profiler.start_trace(out_dir, create_perfetto_trace=True)
    for _ in range(steps):
        jax.block_until_ready(run())
    jax.profiler.stop_trace()
    wall = (time.perf_counter() - t) / steps
    files = sorted(glob.glob(str(Path(out_dir) / "plugins" / "profile" / "*" / "perfetto_trace.json.gz")))
    if not files:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {out_dir}")
    res = summarise(op_times(files[-1]), op_labels(compiled.as_text()), steps, top)
    res.update(preset=name, size=list(size), batch=batch, steps=steps, path=path, wall_ms=1e3 * wall,
               trace=files[-1])
    return res


def fmt(res: dict) -> str:
    h, w = res["size"]
    lines = [f"{res['preset']} {h}x{w} batch {res['batch']}, path {res['path']}: {res['wall_ms']:.0f} ms per traced "
             f"step (wall, with the profiler on); {res['total_ms']:.0f} ms of op events per step, all threads",
             "", f"{'stage':<36}{'ms/step':>9}"]
    lines += [f"{k:<36}{v:>9.1f}" for k, v in res["stages"].items()]
    lines += ["", f"{'kind of op':<36}{'ms/step':>9}"]
    lines += [f"{k:<36}{v:>9.1f}" for k, v in list(res["kinds"].items())[:12]]
    lines += ["", f"{'op':<30}{'ms/step':>9}{'calls':>6}  stage / scope"]
    for r in res["ops"]:
        scope = r["op_name"].split("/")[-1][:60] if r["op_name"] else ""
        lines.append(f"{r['op']:<30}{r['ms']:>9.1f}{r['calls']:>6}  {r['stage']}: {scope}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="lite")
    p.add_argument("--size", default="240x320")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=3, help="traced steps (after one warm-up)")
    p.add_argument("--path", default="auto", help=f"convolution path, of {', '.join(tt.PATHS)}")
    p.add_argument("--top", type=int, default=25, help="ops to list")
    p.add_argument("--trace-dir", help="keep the trace here (default: a temporary folder)")
    p.add_argument("--json")
    a = p.parse_args(argv)
    (path,) = tt.parse_paths(p, a.path)
    if a.steps < 1:
        p.error("--steps must be >= 1")
    keep_freed_memory()
    size = tuple(int(x) for x in a.size.lower().split("x"))
    res = trace_step(a.preset, size, a.batch, a.steps, path, a.top, a.trace_dir)
    print(fmt(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
