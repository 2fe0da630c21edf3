"""Outputs of an evaluation run: summaries per group, text tables, results.json, curves, example grids.

Records are the per-(pair, method) dicts of `evaluation.runner`; everything kind-specific comes from
the record's benchmark (`evaluation.registry`).
"""

from __future__ import annotations

import json
import os
import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from topicfm_jax import viz
from topicfm_jax.evaluation import registry

EXAMPLE_LINES = 300  # match lines drawn per example picture (highest confidence)
COMMON_ROWS = (("matches", "matches", 1), ("failures", "failures", 1), ("time s/pair", "time_s", 1))

# ----------------------------------------------------------------------------- aggregation


def summarize(records: Sequence[dict]) -> dict:
    """Aggregate records of one method and one group (all of the same kind): pairs, mean matches and
    time, then the kind's summary."""
    out = {"pairs": len(records), "matches": float(np.mean([r["n_matches"] for r in records])),
           "time_s": float(np.mean([r["time_s"] for r in records]))}
    out.update(registry.get(records[0]["kind"]).summarize(records))
    return out


def group_records(records: Sequence[dict]) -> dict:
    """{(kind, dataset, category): {method: [records]}} plus 'all' categories where a dataset has several
    and an 'all' dataset per kind where there are several datasets."""
    groups = defaultdict(lambda: defaultdict(list))
    for r in records:
        groups[(r["kind"], r["dataset"], r["category"])][r["method"]].append(r)
    for kind in sorted({k[0] for k in groups}):
        datasets = sorted({k[1] for k in groups if k[0] == kind})
        for ds in datasets:
            cats = [k for k in groups if k[0] == kind and k[1] == ds]
            if len(cats) > 1:
                for r in records:
                    if r["kind"] == kind and r["dataset"] == ds:
                        groups[(kind, ds, "all")][r["method"]].append(r)
        if len(datasets) > 1:
            for r in records:
                if r["kind"] == kind:
                    groups[(kind, "all", "all")][r["method"]].append(r)
    return groups


def summaries(records: Sequence[dict]) -> dict:
    """{"kind/dataset/category": {method: summary}}."""
    groups = group_records(records)
    return {"/".join(k): {m: summarize(rs) for m, rs in per.items()} for k, per in groups.items()}


# ----------------------------------------------------------------------------- tables


def _cell(v, key: str, scale: float, w: int) -> str:
    if v is None:
        return f"{'-':>{w}}"
    if key == "failures":
        return f"{int(v):>{w}d}"
    if not np.isfinite(v):
        return f"{'inf':>{w}}"
    prec = 3 if key == "time_s" else (1 if scale == 100 or key == "matches" else 2)
    return f"{v * scale:>{w}.{prec}f}"


def format_tables(summ: dict, method_names: Sequence[str], header: str) -> str:
    """Text tables, one block per kind/dataset/category, methods side by side (percent where scaled)."""
    lines = [header]
    w = max(12, *(len(m) + 2 for m in method_names))
    for key in sorted(summ, key=lambda k: (k.split("/")[0], k.split("/")[1] == "all", k)):
        rows = registry.get(key.split("/")[0]).table_rows + COMMON_ROWS
        per = summ[key]
        n = max(s["pairs"] for s in per.values())
        lines.append("")
        lines.append(f"== {key}  ({n} pairs; AUC/MMA/precision/success in %) ==")
        lines.append(f"{'metric':<16}" + "".join(f"{m:>{w}}" for m in method_names))
        for label, k, scale in rows:
            lines.append(f"{label:<16}" + "".join(_cell(per.get(m, {}).get(k), k, scale, w) for m in method_names))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- results.json


def json_safe(x):
    """x with numpy scalars as Python numbers, tuples as lists and non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write doc as JSON through a temporary sibling and os.replace: a reader (or a crash) never sees
    half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(doc), indent=1))
    os.replace(tmp, path)


def restore_failures(record: dict) -> dict:
    """A record read back from results.json, with the null errors of failed estimates as inf again."""
    r = dict(record)
    for k in registry.error_keys():
        if k in r and r[k] is None:
            r[k] = float("inf")
    return r


# ----------------------------------------------------------------------------- pictures


def write_plots(records: Sequence[dict], out: Path, method_names: Sequence[str]) -> list[Path]:
    """curves_<kind>.png per kind present: per dataset, the panels of the kind's `curves`."""
    paths = []
    by_kind = defaultdict(list)
    for r in records:
        by_kind[r["kind"]].append(r)
    for kind, recs in sorted(by_kind.items()):
        bench = registry.get(kind)
        panels = {}
        for ds in sorted({r["dataset"] for r in recs}):
            panels.update(bench.curves(ds, [r for r in recs if r["dataset"] == ds], method_names))
        p = out / f"curves_{kind}.png"
        viz.plot_curves(panels, p, title=f"{kind} ({len(recs) // max(1, len(method_names))} pairs)",
                        ncols=bench.curve_ncols)
        paths.append(p)
    return paths


def example_caption(name: str, record: dict) -> list[str]:
    """The two caption lines of an example picture: the pair id, and the method's matches and score."""
    score = registry.get(record["kind"]).caption(record)
    return [record["id"], f"{name}: {record['n_matches']} matches, {score}"]


def write_examples(examples: Sequence[dict], out: Path, method_names: Sequence[str]) -> Path | None:
    """match_grid.png: rows = example pairs, columns = methods; each picture also in matches/ (and the
    covisible topics of methods that return topic maps in topics/)."""
    if not examples:
        return None
    rows, caps = [], []
    for ex in examples:
        row, cap = [], []
        for name in method_names:
            m, rec = ex["matches"][name], ex["scores"][name]
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{ex['pair'].id}__{name}")
            text = example_caption(name, rec)
            pic = viz.draw_matches(*ex["images"], m["keypoints0"], m["keypoints1"], m["confidence"],
                                   max_lines=EXAMPLE_LINES)
            viz.save_png(viz.annotate(pic.copy(), text), out / "matches" / f"{safe}.png")
            if "topic_map0" in m:  # TopicFM: the covisible topics of the pair
                viz.draw_topics(*ex["images"], m["topic_map0"], m["topic_map1"], m["covisible_topics"],
                                path=out / "topics" / f"{safe}.png", title=f"{name}: covisible topics")
            row.append(pic)
            cap.append(text)
        rows.append(row)
        caps.append(cap)
    return viz.match_grid(rows, captions=caps, path=out / "match_grid.png")


def pick_examples(pairs: Sequence, n: int) -> set[str]:
    """Ids of up to n example pairs: the first pair of each (kind, dataset, category) group, taken
    round-robin over the kinds so that every kind present is shown."""
    firsts = defaultdict(list)
    seen = set()
    for p in pairs:
        g = (p.kind, p.dataset, p.category)
        if g not in seen:
            seen.add(g)
            firsts[p.kind].append(p.id)
    chosen, queues = [], [list(v) for _, v in sorted(firsts.items())]
    while len(chosen) < n and any(queues):
        for q in queues:
            if q and len(chosen) < n:
                chosen.append(q.pop(0))
    return set(chosen)
