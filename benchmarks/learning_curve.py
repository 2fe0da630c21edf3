"""The shipped model's learning curve: dev-set homography AUC@5 against synthetic pairs seen.

    python benchmarks/learning_curve.py topicfm_jax/weights/lite/history.json \
        --metrics docs/lite_v2/metrics.jsonl --out topicfm_jax/weights/lite/learning_curve.png

history.json (kept beside the weights, one entry per shipped phase):
    {"sift_auc5": 52.2, "orb_auc5": 46.9,
     "phases": [{"name": "...", "pairs_seen": 2000, "dev_auc5": 45.4, ...}, ...]}
The left panel plots each phase's dev AUC@5 (all homography pairs; hollow: a phase whose weights
were not shipped, `"shipped": false`) with SIFT's and ORB's as lines;
the right one, when --metrics is given, the periodic validation AUC@5 of a training run on its own
held-out synthetic pairs (`val_auc5` in metrics.jsonl; pairs seen = pairs before the run + step x
batch). `--mark STEP:TEXT` draws a dotted line at a training step of the run on that panel (e.g. where
the data mix, and with it the held-out pairs, changed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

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


def plot(history: dict, out: Path, metrics: Path | None = None, batch: int = 2, offset: int = 0,
         marks: tuple[tuple[int, str], ...] = ()) -> Path:
    phases = history["phases"]
    fig, axes = plt.subplots(1, 2 if metrics else 1, figsize=(11 if metrics else 6, 4), squeeze=False)
    ax = axes[0, 0]
    xs = [p["pairs_seen"] for p in phases]
    ax.plot(xs, [p["dev_auc5"] for p in phases], "-", color="tab:blue", label="TopicFM lite, per phase")
    for k, (x, p) in enumerate(zip(xs, phases)):
        shipped = p.get("shipped", True)
        ax.plot([x], [p["dev_auc5"]], "o", color="tab:blue", mfc="tab:blue" if shipped else "white")
        label = p["name"].replace(" (not shipped)", "")  # hollow markers say it
        ax.annotate(label, (x, p["dev_auc5"]), textcoords="offset points", xytext=(4, 6 if k % 2 else -8),
                    fontsize=7, ha="left", va="bottom" if k % 2 else "top", rotation=30,
                    rotation_mode="anchor")  # slanted: neighbouring phases' labels do not run into each other
    ax.plot([], [], "o", color="tab:blue", mfc="white", label="not shipped (hollow)")
    for key, name, colour in (("sift_auc5", "SIFT", "tab:red"), ("orb_auc5", "ORB", "tab:green")):
        if key in history:
            ax.axhline(history[key], color=colour, ls="--", label=f"{name} ({history[key]:.1f})")
    ax.set_xlabel("synthetic pairs seen")
    ax.set_ylabel("dev homography AUC@5 px (30 pairs)")
    ax.set_title("dev set (eval.py)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    if metrics:
        vx, vy = validation_points(metrics, batch, offset)
        ax2 = axes[0, 1]
        ax2.plot(vx, vy, ".-", color="tab:purple")
        for step, label in marks:
            x = offset + step * batch
            ax2.axvline(x, color="grey", ls=":")
            ax2.annotate(label, (x, 0.02), xycoords=("data", "axes fraction"), fontsize=8, rotation=90,
                         xytext=(3, 0), textcoords="offset points", va="bottom")
        ax2.set_xlabel("synthetic pairs seen")
        ax2.set_ylabel("validation AUC@5 px (held-out synthetic)")
        ax2.set_title(f"training run: {metrics.parent.name}")
        ax2.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("history")
    p.add_argument("--metrics", help="a training run's metrics.jsonl for the validation panel")
    p.add_argument("--batch", type=int, default=2, help="the run's batch size (pairs per step)")
    p.add_argument("--offset", type=int, default=0, help="pairs seen before the run started")
    p.add_argument("--mark", type=parse_mark, action="append", default=[],
                   help="STEP:TEXT, a dotted line at that step of the run on the validation panel (repeatable)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    out = plot(json.loads(Path(a.history).read_text()), Path(a.out), Path(a.metrics) if a.metrics else None,
               a.batch, a.offset, tuple(a.mark))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
