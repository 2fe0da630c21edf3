"""The files of a localization run: the query list (hloc's `queries_with_intrinsics.txt`: `name MODEL W H
params...` per line), the poses file (the visual-localization benchmark's `name qw qx qy qz tx ty tz`, world to
camera) and the JSON log of every query."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import SfmInputError, require_pycolmap
from topicfm_jax.sfm.localization.absolute_pose import QueryResult
from topicfm_jax.sfm.pairs.lists import text_lines, write_lines


@dataclasses.dataclass(frozen=True)
class Query:
    """One query image: name (relative to the query image folder) and its camera (a COLMAP model name,
    width, height and the model's parameters)."""

    name: str
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def camera(self):
        pycolmap = require_pycolmap()
        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=np.asarray(self.params, np.float64))


def read_queries(path: str | Path) -> list[Query]:
    """Queries of an hloc `queries_with_intrinsics.txt` file: `name MODEL W H params...` per line.

    Blank lines and '#' comments are skipped. A line that does not parse (too few fields, a size or
    parameter that is not a number, an unknown camera model or a wrong number of parameters) is an
    error naming the file and line. An empty file is an error.
    """
    pycolmap = require_pycolmap()
    out, seen = [], set()
    for n, parts in text_lines(path, "the query list"):
        line = " ".join(parts)
        where = f"{path}:{n}"
        if len(parts) < 5:
            raise SfmInputError(f"{where}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}")
        name, model, w, h, *params = parts
        try:
            w, h, params = int(w), int(h), tuple(float(p) for p in params)
        except ValueError:
            raise SfmInputError(f"{where}: width, height and parameters must be numbers, got {line!r}") from None
        try:
            cam = pycolmap.Camera(model=model, width=w, height=h, params=np.asarray(params, np.float64))
            ok = cam.verify_params()
        except Exception:  # noqa: BLE001 - pycolmap rejects unknown models with its own error types
            raise SfmInputError(f"{where}: unknown camera model {model!r} (COLMAP's names: SIMPLE_PINHOLE, "
                                "PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, ...)") from None
        if not ok:
            raise SfmInputError(f"{where}: {model} takes {len(cam.params_info.split(','))} parameters "
                                f"({cam.params_info}), got {len(params)}")
        if w <= 0 or h <= 0:
            raise SfmInputError(f"{where}: width and height must be positive, got {w}x{h}")
        if name in seen:
            raise SfmInputError(f"{where}: query {name!r} is listed twice")
        seen.add(name)
        out.append(Query(name, model, w, h, params))
    if not out:
        raise SfmInputError(f"the query list {path} holds no queries")
    return out


def write_poses(path: str | Path, results: list[QueryResult]) -> Path:
    """`name qw qx qy qz tx ty tz` per query, world to camera (a failed query gets the identity pose)."""
    return write_lines(path, (f"{r.name} {' '.join(f'{v:.10g}' for v in (*r.qvec, *r.tvec))}" for r in results))


def read_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (qvec [4] (w, x, y, z), tvec [3])} of a poses file."""
    out = {}
    for n, parts in text_lines(path, "the poses file"):
        line = " ".join(parts)
        if len(parts) != 8:
            raise SfmInputError(f"{path}:{n}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        out[parts[0]] = (np.asarray(parts[1:5], np.float64), np.asarray(parts[5:], np.float64))
    return out


def write_log(path: str | Path, results: list[QueryResult], meta: dict) -> Path:
    """The run's JSON log: every query's success, 2D-3D matches, inliers and, for a failure, the reason."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    failed = [dataclasses.asdict(r) for r in results if not r.success]
    path.write_text(json.dumps({**meta, "queries": len(results), "localized": len(results) - len(failed),
                                "failed": failed, "results": [dataclasses.asdict(r) for r in results]}, indent=1))
    return path


__all__ = ["Query", "read_queries", "write_poses", "read_poses", "write_log"]
