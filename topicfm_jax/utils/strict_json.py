"""Strict JSON for result files: a number that is not finite (the reprojection error of an empty model, the
error of a failed query) is written as null, which every JSON reader accepts."""

from __future__ import annotations

import json
import math
from pathlib import Path


def finite(x):
    """A copy of a JSON-able value with every float that is NaN or infinite replaced by None (null); numpy
    floats count as floats."""
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def dumps(x, **kw) -> str:
    """`json.dumps` of `finite(x)`, refusing any NaN left (allow_nan=False)."""
    return json.dumps(finite(x), allow_nan=False, **kw)


def write_json(path: str | Path, x, indent: int | None = 1) -> Path:
    """`dumps(x)` into `path` (its folder made)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(x, indent=indent))
    return path


__all__ = ["finite", "dumps", "write_json"]
