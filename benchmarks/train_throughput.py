"""Training throughput (pairs/s) of the jitted train step, per preset, on whatever devices JAX sees.

    python -m benchmarks.train_throughput --presets small,lite,outdoor --size 240x320 --batch 2 --steps 5
    python -m benchmarks.train_throughput --presets lite --profile      # + the per-stage table

Each preset's step is built once per path of the backbone's convolutions (`topicfm_jax.models.conv`,
`PATHS`: conv_library, conv_weight_grad): `auto` (the default: on CPU Eigen's convolutions and the
GEMM kernel gradients where they measured faster), `xla` (the plain path: XLA's defaults, YNNPACK's
convolutions and their own kernel gradients) and, with --paths, `eigen` (Eigen's convolutions and
kernel gradients everywhere), `ynn` (YNNPACK with the GEMM kernel gradients where they paid there),
`gemm` (GEMMs everywhere) and `bound` (the default path with every conv kernel gradient replaced by
zeros: not a training path but the floor that no kernel-gradient implementation can go below, so it
shows what the rest of the step leaves). They are timed alternately in one process (one step of each in turn,
so all see the same machine load), and the ratio auto / xla is printed. The
steady-state rate is the median over --steps timed steps on a fixed synthetic batch (the fastest
step is reported too: on a shared machine it is the steadier figure); compile time is reported
separately. --profile also times the step's stages alone, forward and forward +
backward, for both paths. Prints tables and writes JSON (--json).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import timed_alternately
from topicfm_jax.config import ModelConfig, TrainConfig, preset  # noqa: E402
from topicfm_jax.data.sources import make_source  # noqa: E402
from topicfm_jax.data.synthetic import collate  # noqa: E402
from topicfm_jax.models import conv as conv_module  # noqa: E402
from topicfm_jax.models.topicfm import TopicFM  # noqa: E402
from topicfm_jax.parallel import make_mesh, replicate, shard_batch  # noqa: E402
from topicfm_jax.training.step import create_state, jit_train_step, loss_and_aux  # noqa: E402
from topicfm_jax.utils.conv_library import compiler_options  # noqa: E402
from topicfm_jax.utils.host_memory import keep_freed_memory  # noqa: E402

# path -> (BackboneConfig.conv_library, BackboneConfig.conv_weight_grad); None = the default choice
PATHS = {"auto": (None, None), "xla": ("ynn", "xla"), "eigen": ("eigen", "xla"), "ynn": ("ynn", None),
         "gemm": (None, "gemm"), "bound": (None, "gemm")}
BOUND = "bound"  # traced with `zero_kernel_grads`: every kernel gradient is zeros (a floor, not a path to train)
DEFAULT_PATHS = ("auto", "xla")


def parse_paths(parser: argparse.ArgumentParser, text: str, at_least: int = 1) -> tuple[str, ...]:
    """'auto,xla' -> ('auto', 'xla'); a name not in PATHS, or fewer than `at_least`, is a usage error."""
    paths = tuple(text.split(","))
    unknown = [x for x in paths if x not in PATHS]
    if unknown or len(paths) < at_least:
        count = {1: "one", 2: "two"}.get(at_least, str(at_least))
        parser.error(f"--paths: give {count} or more of {', '.join(PATHS)}"
                     + (f"; unknown: {', '.join(unknown)}" if unknown else f" (got {text})"))
    return paths


def with_path(cfg: ModelConfig, path: str) -> ModelConfig:
    """The preset with the convolution path `path` (a key of PATHS)."""
    import dataclasses

    library, wg = PATHS[path]
    return cfg.replace(backbone=dataclasses.replace(cfg.backbone, conv_library=library, conv_weight_grad=wg))


@contextlib.contextmanager
def zero_kernel_grads(active: bool = True):
    """While tracing inside this block (with `active`), the GEMM kernel gradient of every conv
    (`topicfm_jax.models.conv.kernel_grad_gemm`, which the `bound` path takes for all convs) returns
    zeros of its shape; the forward and the input gradients are unchanged."""
    if not active:
        yield
        return
    real = conv_module.kernel_grad_gemm

    def zeros(x, g, kernel_hw, stride, pad, precision=None):
        return jnp.zeros((*kernel_hw, x.shape[-1], g.shape[-1]), x.dtype)

    conv_module.kernel_grad_gemm = zeros
    try:
        yield
    finally:
        conv_module.kernel_grad_gemm = real


def host_batch(size, batch: int) -> dict:
    src = make_source("synthetic", size=size, seed=0, length=batch)
    return collate([src[i] for i in range(batch)])


def measure(name: str, size, batch: int, steps: int, paths=DEFAULT_PATHS) -> dict:
    """Steps of every path in `paths`, alternated. -> {path: {compile_s, step_s, pairs_per_s}, ...}."""
    tc = TrainConfig(batch_size=batch, lr=1e-3, warmup_steps=1)
    mesh = make_mesh()
    b = shard_batch(host_batch(size, batch), mesh)
    runs = {}
    for p in paths:
        with zero_kernel_grads(p == BOUND):  # step_call traces and runs the first step
            runs[p] = step_call(with_path(preset(name), p), tc, mesh, b)
    times = timed_alternately([(run, ()) for run, *_ in runs.values()], warmup=1, runs=steps)
    out = {"preset": name, "size": list(size), "batch": batch, "devices": mesh.size,
           "platform": jax.devices()[0].platform}
    for (p, (_, comp, _)), ts in zip(runs.items(), times):
        med = float(np.median(ts))
        out[p] = {"compile_s": comp, "step_s": med, "pairs_per_s": batch / med, "min_step_s": float(min(ts)),
                  "steps_s": [float(t) for t in ts]}
    if "auto" in out and "xla" in out:
        out["speedup"] = out["xla"]["step_s"] / out["auto"]["step_s"]
    return out


def stage_fns(cfg: ModelConfig, tc: TrainConfig, batch: dict):
    """Jitted functions of one stage each (forward, forward + backward) on the given batch, and the
    arguments to call them with: {stage: (fn, args)}. Compiled as the train step is (its
    convolution library)."""
    jit = functools.partial(jax.jit, compiler_options=compiler_options(cfg.backbone.conv_library))
    model = TopicFM(cfg)
    st = create_state(cfg, tc)
    params, bs = st.params, st.batch_stats
    rng = jax.random.PRNGKey(0)
    im0, im1 = jnp.asarray(batch["image0"])[..., None], jnp.asarray(batch["image1"])[..., None]
    b = {k: jnp.asarray(v) for k, v in batch.items()}

    def backbone(p):
        (c0, f0, c1, f1), _ = model.apply({"params": p, "batch_stats": bs}, im0, im1, True, method=TopicFM.extract,
                                          mutable=["batch_stats"])
        return c0, f0, c1, f1

    feats = jit(backbone)(params)
    cts = [jnp.asarray(np.random.default_rng(i).standard_normal(f.shape), f.dtype) for i, f in enumerate(feats)]

    def backbone_loss(p):
        return sum(jnp.vdot(f, c) for f, c in zip(backbone(p), cts))

    c0, _, c1, _ = feats

    def topicformer(p, c0, c1):
        out = model.apply({"params": p, "batch_stats": bs}, c0, c1, None, None, rng, topic_mask_conf=True,
                          method=TopicFM.coarse)
        return out["conf_matrix"]

    cm = jit(topicformer)(params, c0, c1)
    ct_cm = jnp.asarray(np.random.default_rng(9).standard_normal(cm.shape), cm.dtype)

    def topicformer_loss(p, c0, c1):
        return jnp.vdot(topicformer(p, c0, c1), ct_cm)

    def loss(p):
        return loss_and_aux(p, bs, b, rng, cfg)[0]

    return {
        "backbone fwd": (jit(backbone), (params,)),
        "backbone fwd+bwd": (jit(jax.grad(backbone_loss)), (params,)),
        "topicformer fwd": (jit(topicformer), (params, c0, c1)),
        "topicformer fwd+bwd": (jit(jax.grad(topicformer_loss, argnums=(0, 1, 2))), (params, c0, c1)),
        "whole loss fwd": (jit(loss), (params,)),
        "whole loss fwd+bwd": (jit(jax.grad(loss)), (params,)),
    }


def step_call(cfg: ModelConfig, tc: TrainConfig, mesh, batch):
    """(run, compile seconds, compiled): `run()` does one donated train step on `batch`, keeping the new
    state; `compiled` is the executable it runs (`jax.stages.Compiled`: its HLO names the ops of a
    profiler trace). The seconds cover tracing, compiling and the first step."""
    holder = {"state": replicate(create_state(cfg, tc), mesh)}
    t = time.perf_counter()
    compiled = jit_train_step(cfg, tc, mesh).lower(holder["state"], batch).compile()

    def run():
        holder["state"], m = compiled(holder["state"], batch)
        return m

    jax.block_until_ready(run())
    return run, time.perf_counter() - t, compiled


def profile(name: str, size, batch: int, runs: int, paths=DEFAULT_PATHS) -> dict:
    """Fastest ms of each stage and of the whole train step for each path, over `runs` calls taken in
    turn (the minimum: the differences below are then not swamped by load spikes); plus the derived
    rows: the rest of the loss (ground truth, coarse and topic losses, fine stage and loss) and the
    optimiser update with the step's own overhead."""
    tc = TrainConfig(batch_size=batch, lr=1e-3, warmup_steps=1)
    hb = host_batch(size, batch)
    mesh = make_mesh()
    b = shard_batch(hb, mesh)
    fns = {}
    for p in paths:
        cfg = with_path(preset(name), p)
        with zero_kernel_grads(p == BOUND):  # every stage traces (one call each) inside the block
            fns[p] = stage_fns(cfg, tc, hb)
            fns[p]["whole step"] = (step_call(cfg, tc, mesh, b)[0], ())
            for fn, args in fns[p].values():
                jax.block_until_ready(fn(*args))
    calls = [(p, s, fn, args) for p in paths for s, (fn, args) in fns[p].items()]
    times = timed_alternately([(fn, args) for *_, fn, args in calls], warmup=1, runs=runs)
    ms = {p: {} for p in paths}
    for (p, s, *_), ts in zip(calls, times):
        ms[p][s] = 1e3 * float(min(ts))
    whole = {"preset": name, "size": list(size), "batch": batch}
    for p in paths:
        m = ms[p]
        whole[p] = {"step_s": m["whole step"] / 1e3, "pairs_per_s": batch / (m["whole step"] / 1e3)}
        m["rest fwd (GT, losses, fine)"] = m["whole loss fwd"] - m["backbone fwd"] - m["topicformer fwd"]
        m["rest bwd"] = (m["whole loss fwd+bwd"] - m["whole loss fwd"]) - (
            m["backbone fwd+bwd"] - m["backbone fwd"]) - (m["topicformer fwd+bwd"] - m["topicformer fwd"])
        m["backbone bwd"] = m["backbone fwd+bwd"] - m["backbone fwd"]
        m["topicformer bwd"] = m["topicformer fwd+bwd"] - m["topicformer fwd"]
        m["optimiser + step overhead"] = m["whole step"] - m["whole loss fwd+bwd"]
    if "auto" in whole and "xla" in whole:
        whole["speedup"] = whole["xla"]["step_s"] / whole["auto"]["step_s"]
    return {"preset": name, "size": list(size), "batch": batch, "ms": ms, "fastest": whole}


ROWS = ("backbone fwd", "backbone bwd", "topicformer fwd", "topicformer bwd", "rest fwd (GT, losses, fine)",
        "rest bwd", "optimiser + step overhead", "whole step")


def fmt_profile(r: dict) -> str:
    paths = list(r["ms"])
    lines = [f"{r['preset']} {r['size'][0]}x{r['size'][1]} batch {r['batch']}: ms per step",
             f"{'stage':<40}" + "".join(f"{p:>9}" for p in paths)]
    for row in ROWS:
        lines.append(f"{row:<40}" + "".join(f"{r['ms'][p][row]:>9.0f}" for p in paths))
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="small,lite,outdoor")
    p.add_argument("--size", default="240x320")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--paths", default=",".join(DEFAULT_PATHS),
                   help=f"convolution paths to time, of {', '.join(PATHS)} (default %(default)s)")
    p.add_argument("--profile", action="store_true", help="also the per-stage table")
    p.add_argument("--json")
    a = p.parse_args(argv)
    keep_freed_memory()  # before the first JAX computation, as train.py
    size = tuple(int(x) for x in a.size.lower().split("x"))
    paths = parse_paths(p, a.paths)
    rows, profiles = [], []
    for n in a.presets.split(","):
        if a.profile:
            profiles.append(profile(n, size, a.batch, a.steps, paths))
            print(fmt_profile(profiles[-1]), flush=True)
            f = profiles[-1]["fastest"]
            if "speedup" in f:
                print(f"{n}: the default (auto) path is {f['speedup']:.2f}x as fast as the plain xla path "
                      "(fastest steps)")
        else:
            rows.append(measure(n, size, a.batch, a.steps, paths))
    if rows:
        print(f"{'preset':<9} {'size':>9} {'batch':>5} {'path':>5} {'compile s':>9} {'step s':>7} {'pairs/s':>8} "
              f"{'fastest s':>9}")
    for r in rows:
        for pth in paths:
            q = r[pth]
            print(f"{r['preset']:<9} {a.size:>9} {r['batch']:>5} {pth:>5} {q['compile_s']:>9.1f} {q['step_s']:>7.2f} "
                  f"{q['pairs_per_s']:>8.2f} {q['min_step_s']:>9.2f}")
        if "speedup" in r:
            print(f"{r['preset']}: the default (auto) path is {r['speedup']:.2f}x as fast as the plain xla path")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"throughput": rows, "profiles": profiles}, f, indent=1)


if __name__ == "__main__":
    main()
