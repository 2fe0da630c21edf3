"""The shipped model's learning curve: dev-set homography AUC@5 against synthetic pairs seen.

    python -m benchmarks.learning_curve topicfm_jax/weights/lite/history.json \
        --metrics docs/lite_v2/metrics.jsonl --offset 2000 --out topicfm_jax/weights/lite/learning_curve.png

history.json (kept beside the weights, one entry per evaluated phase or checkpoint):
    {"sift_auc5": 52.2, "orb_auc5": 46.9,
     "phases": [{"name": "...", "pairs_seen": 2000, "dev_auc5": 45.4, ...}, ...]}
The left panel plots each phase's dev AUC@5 (all homography pairs), one line and colour per training
run (the first word of the phase's name, e.g. "v8"; hollow: weights that were never shipped,
`"shipped": false`; the shipped ones, filled, are labelled) with SIFT's and ORB's as lines. `--fit-from
PAIRS` adds the least-squares line through every evaluation from PAIRS pairs on (phases with
`"fit": false` left out), drawn on to `--extend-to` pairs: the read-off of what more of the same
training would give;
the right one, when --metrics is given, the periodic validation AUC@5 of training runs on their own
held-out synthetic pairs (`val_auc5` in metrics.jsonl; pairs seen = pairs before the run + step x
batch). `--metrics PATH` repeats, one line per run, named after the file's folder and drawn in that
run's colour from the left panel when the folder names it ('lite_v8' -> v8); `--offset N` gives
each run's pairs before it, in the same order (0 where left out). `--mark STEP:TEXT` draws a dotted
line at a training step of the first run on that panel (e.g. where the data mix, and with it the
held-out pairs, changed). Runs validate on different held-out pairs, so compare each line with itself.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def validation_points(metrics: Path, batch: int, offset: int) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for line in metrics.read_text().splitlines():
        m = json.loads(line)
        if "val_auc5" in m:
            xs.append(offset + m["step"] * batch)
            ys.append(100 * m["val_auc5"])
    return xs, ys


def parse_mark(text: str) -> tuple[int, str]:
    """'STEP:TEXT' -> (STEP, TEXT)."""
    step, _, label = text.partition(":")
    try:
        return int(step), label
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not STEP:TEXT, e.g. 2250:mild warps mixed in") from None


def pair_runs(metrics: list[str], offsets: list[int]) -> tuple[tuple[Path, int], ...]:
    """The --metrics files with their --offset values, in order; runs without one start at 0 pairs."""
    if len(offsets) > len(metrics):
        raise ValueError(f"{len(offsets)} --offset values for {len(metrics)} --metrics files: give one offset per run")
    return tuple((Path(m), o) for m, o in zip(metrics, offsets + [0] * (len(metrics) - len(offsets))))


def run_of(phase: dict) -> str:
    """The training run a phase belongs to: the first word of its name ('v8 step 2000' -> 'v8')."""
    return phase["name"].split()[0]


def run_of_folder(folder: str, runs: list[str]) -> str | None:
    """The run a training folder holds ('lite_v8' or 'v8' -> 'v8'), so that its validation line takes the
    run's colour from the dev panel; None when no run matches (matplotlib then picks the colour)."""
    return next((r for r in runs if folder == r or folder.endswith("_" + r)), None)


def trend(phases: list[dict], from_pairs: int) -> dict:
    """The dev AUC@5 of the phases from `from_pairs` pairs on (`"fit": false` ones left out) ->
    {from_pairs, n, mean, std, slope_per_1000, intercept}: the least-squares line AUC = intercept + slope x pairs."""
    pts = [(p["pairs_seen"], p["dev_auc5"]) for p in phases if p["pairs_seen"] >= from_pairs and p.get("fit", True)]
    if len(pts) < 2:
        raise ValueError(f"a trend needs two evaluations from {from_pairs} pairs on, found {len(pts)}")
    x, y = np.array(pts, dtype=np.float64).T
    slope, intercept = np.polyfit(x, y, 1)
    return {"from_pairs": from_pairs, "n": len(pts), "mean": float(y.mean()), "std": float(y.std()),
            "slope_per_1000": float(1e3 * slope), "intercept": float(intercept)}


def plot(history: dict, out: Path, metrics: tuple[tuple[Path, int], ...] = (), batch: int = 2,
         marks: tuple[tuple[int, str], ...] = (), fit: dict | None = None,
         extend_to: int | None = None) -> Path:
    """`metrics`: (metrics.jsonl, pairs before the run) per run for the validation panel (none: no panel);
    `marks` are steps of the first. `fit`: a `trend` to draw as a line from its first pair count on to
    `extend_to` (or the last phase)."""
    phases = history["phases"]
    fig, axes = plt.subplots(1, 2 if metrics else 1, figsize=(12 if metrics else 7, 4.5), squeeze=False, sharex=True,
                             width_ratios=[1.4, 1] if metrics else None)
    ax = axes[0, 0]
    runs = list(dict.fromkeys(run_of(p) for p in phases))  # in order of first appearance
    colours = plt.get_cmap("tab10")
    colour_of = {run: colours(r % 10) for r, run in enumerate(runs)}
    for run, c in colour_of.items():
        pts = sorted((p["pairs_seen"], p["dev_auc5"], p.get("shipped", True), p["name"])
                     for p in phases if run_of(p) == run)
        ax.plot([q[0] for q in pts], [q[1] for q in pts], "-", color=c, lw=1, label=run)
        for x, y, shipped, name in pts:
            ax.plot([x], [y], "o", ms=5, color=c, mfc=c if shipped else "white")
            if shipped:
                ax.annotate(name, (x, y), textcoords="offset points", xytext=(0, 7),
                            fontsize=7, ha="center", va="bottom")
    ax.plot([], [], "o", color="grey", mfc="white", label="never shipped (hollow)")
    if fit is not None:
        x_end = max([extend_to or 0] + [p["pairs_seen"] for p in phases])
        xf = np.array([fit["from_pairs"], x_end], dtype=np.float64)
        ax.plot(xf, fit["intercept"] + fit["slope_per_1000"] * xf / 1e3, "-", color="black", lw=2, alpha=0.6,
                label=f"fit from {fit['from_pairs']:,} pairs ({fit['n']} evals): "
                      f"{fit['slope_per_1000']:+.3f} per 1,000")
    if extend_to is not None:
        ax.axvline(extend_to, color="grey", ls=":")
    for key, name, colour in (("sift_auc5", "SIFT", "tab:red"), ("orb_auc5", "ORB", "tab:green")):
        if key in history:
            ax.axhline(history[key], color=colour, ls="--", label=f"{name} ({history[key]:.1f})")
    ax.set_xlabel("synthetic pairs seen")
    ax.set_ylabel("dev homography AUC@5 px (30 pairs)")
    ax.set_title("dev set (eval.py)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    if metrics:
        ax2 = axes[0, 1]
        for path, offset in metrics:
            vx, vy = validation_points(path, batch, offset)
            ax2.plot(vx, vy, ".-", color=colour_of.get(run_of_folder(path.parent.name, runs)), label=path.parent.name)
        first_offset = metrics[0][1]
        for step, label in marks:
            x = first_offset + step * batch
            ax2.axvline(x, color="grey", ls=":")
            ax2.annotate(label, (x, 0.02), xycoords=("data", "axes fraction"), fontsize=8, rotation=90,
                         xytext=(3, 0), textcoords="offset points", va="bottom")
        ax2.set_xlabel("synthetic pairs seen")
        ax2.set_ylabel("validation AUC@5 px (held-out synthetic)")
        ax2.set_title("training runs (each on its own held-out pairs)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("history")
    p.add_argument("--metrics", action="append", default=[],
                   help="a training run's metrics.jsonl for the validation panel (repeatable: one line per run)")
    p.add_argument("--batch", type=int, default=2, help="the runs' batch size (pairs per step)")
    p.add_argument("--offset", type=int, action="append", default=[],
                   help="pairs seen before the run started, one per --metrics in order (default 0)")
    p.add_argument("--mark", type=parse_mark, action="append", default=[],
                   help="STEP:TEXT, a dotted line at that step of the first run on the validation panel (repeatable)")
    p.add_argument("--fit-from", type=int, help="draw the least-squares line through the evaluations from PAIRS on")
    p.add_argument("--extend-to", type=int, help="draw that line on to PAIRS pairs (a dotted line marks it)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    try:
        runs = pair_runs(a.metrics, a.offset)
    except ValueError as e:
        p.error(str(e))
    history = json.loads(Path(a.history).read_text())
    fit = None
    if a.fit_from is not None:
        try:
            fit = trend(history["phases"], a.fit_from)
        except ValueError as e:
            p.error(str(e))
        print(f"fit from {a.fit_from} pairs: {fit['n']} evaluations, mean {fit['mean']:.1f}, std {fit['std']:.1f}, "
              f"slope {fit['slope_per_1000']:+.3f} per 1,000 pairs")
    out = plot(history, Path(a.out), runs, a.batch, tuple(a.mark), fit, a.extend_to)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
