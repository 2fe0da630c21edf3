"""Study. Question: Do the training step's convolution paths (auto, xla, eigen) train the same model? Answer: Yes: the
default path drifts from the plain one no faster than another summation order does (300 steps of lite: last-50 mean loss
2.422 / 2.444 / 2.425), 1.28x faster. Date: 2026-11. Feeds: docs/benchmarks.md, "The faster path trains the same model".

The first N training steps on each convolution path, in lockstep: do the loss curves agree?

    python -m studies.loss_curve_paths --preset lite --steps 300 --batch-size 2 --seed 0 \
        --data-dir ../shared/data/train_photos,skimage --paths auto,xla,eigen --json /tmp/paths.json

Every train.py flag passes through (`--ckpt-dir` is not needed: nothing is saved). The run is the
one train.py would make with those flags: the same fresh state from --seed, the same training
batches in the same order (the loader of `training.loop`), the same jitted step (`training.step`);
only the backbone's convolution path differs (`train_throughput.PATHS`: `auto` is the default, `xla`
the plain path). Each batch goes through every path's step in turn (the order alternates), so the
step times compare too.

The paths differ only in float32 summation order, and training amplifies any difference step by
step, so the curves part slowly. A third path (`eigen`: Eigen's convolutions with their own kernel
gradients) shows how far two orders drift apart; `auto` against `xla` should drift no further.
Prints the relative loss difference of each pair of paths over windows of steps, the means of the
last 50 losses and the median step times; --json keeps every step's loss, --plot draws the curves
(`--replot JSON --plot PNG` draws them again from a saved JSON, without training).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks.train_throughput import PATHS, parse_paths, with_path
from topicfm_jax.data.loader import Loader  # noqa: E402
from topicfm_jax.parallel import make_mesh, replicate, shard_batch  # noqa: E402
from topicfm_jax.training import flags  # noqa: E402
from topicfm_jax.training.loop import build_data  # noqa: E402
from topicfm_jax.training.step import create_state, jit_train_step  # noqa: E402
from topicfm_jax.utils.host_memory import keep_freed_memory  # noqa: E402

WINDOWS = ((1, 1), (2, 10), (11, 50), (51, 100), (101, 200), (201, 300))  # inclusive step ranges


def run(train_argv: list[str], paths: tuple[str, ...]) -> dict:
    """Lockstep training on each path. -> {"loss": {path: [per step]}, "step_s": {path: [per step]}, ...}."""
    # train.py's flags as given (its held-out pairs stay out of training, unscored); nothing is saved,
    # so --ckpt-dir is only a placeholder the parser asks for
    args = flags.parse_args([*train_argv, "--ckpt-dir", "unused"])
    model_cfg, train_cfg, run_cfg = flags.configs(args)
    data = build_data(train_cfg, run_cfg)
    mesh = make_mesh()
    cfgs = {p: with_path(model_cfg, p) for p in paths}
    states = {p: replicate(create_state(cfgs[p], train_cfg), mesh) for p in paths}
    fns = {p: jit_train_step(cfgs[p], train_cfg, mesh) for p in paths}
    first = [np.asarray(x) for x in jax.tree.leaves(states[paths[0]].params)]
    for p in paths[1:]:  # the paths change no parameter: the same start everywhere
        assert all(np.array_equal(a, np.asarray(b)) for a, b in zip(first, jax.tree.leaves(states[p].params))), p
    loss = {p: [] for p in paths}
    step_s = {p: [] for p in paths}
    with Loader(data.source, train_cfg.batch_size, train_cfg.seed, mesh=None, indices=data.train_idx,
                num_workers=run_cfg.workers) as loader:
        for i in range(run_cfg.steps):
            batch = shard_batch(next(loader), mesh)
            for p in (paths if i % 2 == 0 else paths[::-1]):
                t = time.perf_counter()
                states[p], m = fns[p](states[p], batch)
                loss[p].append(float(jax.device_get(m["loss"])))
                step_s[p].append(time.perf_counter() - t)
            if (i + 1) % 10 == 0 or i == 0:
                print(f"step {i + 1}: " + ", ".join(f"{p} {loss[p][-1]:.4f}" for p in paths), flush=True)
    return {"preset": run_cfg.preset, "argv": train_argv, "paths": list(paths), "loss": loss, "step_s": step_s}


def compare(res: dict) -> dict:
    """Per pair of paths and window of steps: the median and largest |a - b| / mean(a, b) of the loss."""
    out = {}
    n = len(next(iter(res["loss"].values())))
    for a, b in itertools.combinations(res["paths"], 2):
        la, lb = np.asarray(res["loss"][a]), np.asarray(res["loss"][b])
        rel = np.abs(la - lb) / np.maximum(np.abs(la + lb) / 2, 1e-12)
        rows = {}
        last = WINDOWS[-1][1]
        for lo, hi in (*WINDOWS, (last + 1, n)):  # and one window for any steps past the last
            if lo > n:
                break
            w = rel[lo - 1:min(hi, n)]
            rows[f"{lo}-{min(hi, n)}"] = {"median": float(np.median(w)), "max": float(w.max())}
        tail = slice(max(0, n - 50), n)
        rows["last50_mean"] = {a: float(la[tail].mean()), b: float(lb[tail].mean())}
        out[f"{a} vs {b}"] = rows
    return out


def report(res: dict, cmp: dict) -> str:
    lines = [f"{res['preset']}: relative loss difference |a - b| / mean, median (max) over steps"]
    for pair, rows in cmp.items():
        cells = [f"{k}: {v['median']:.1e} ({v['max']:.1e})" for k, v in rows.items() if k != "last50_mean"]
        means = ", ".join(f"{p} {m:.4f}" for p, m in rows["last50_mean"].items())
        lines.append(f"  {pair:<14} " + "; ".join(cells) + f"; mean of the last 50 losses: {means}")
    med = ", ".join(f"{p} {np.median(s[1:]) if len(s) > 1 else s[0]:.2f} s" for p, s in res["step_s"].items())
    lines.append(f"  median step time (first step, with compilation, left out): {med}")
    return "\n".join(lines)


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(2, 1))
    ref_path = "xla" if "xla" in res["paths"] else res["paths"][-1]  # against the plain path where it ran
    ref = np.asarray(res["loss"][ref_path])
    for p in res["paths"]:
        la = np.asarray(res["loss"][p])
        steps = np.arange(1, len(la) + 1)
        top.plot(steps, la, lw=0.8, label=p)
        if p != ref_path:
            bottom.semilogy(steps, np.abs(la - ref) / np.abs(ref) + 1e-9, lw=0.8, label=f"{p} vs {ref_path}")
    top.set_ylabel("training loss")
    top.legend()
    bottom.set_xlabel("step")
    bottom.set_ylabel("relative difference")
    bottom.legend()
    fig.suptitle(f"{res['preset']}: the same steps on each convolution path")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paths", default="auto,xla,eigen", help=f"of {', '.join(PATHS)} (default %(default)s)")
    p.add_argument("--json")
    p.add_argument("--plot")
    p.add_argument("--replot", metavar="JSON", help="draw --plot from this saved --json; no training")
    a, train_argv = p.parse_known_args(argv)
    if a.replot:
        if not a.plot:
            p.error("--replot needs --plot PNG")
        plot(json.loads(Path(a.replot).read_text()), a.plot)
        return
    paths = parse_paths(p, a.paths, at_least=2)
    keep_freed_memory()  # before the first JAX computation, as train.py
    res = run(train_argv, paths)
    cmp = compare(res)
    print(report(res, cmp))
    if a.json:
        Path(a.json).write_text(json.dumps({**res, "compare": cmp}, indent=1))
    if a.plot:
        plot(res, a.plot)


if __name__ == "__main__":
    main()
