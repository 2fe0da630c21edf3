"""Reader for the dev-set manifest (`shared/data/manifest.json`).

The manifest's "conventions" block (checked on load) says: paths are relative to the manifest's
folder; sizes are [width, height]; pixel coordinates are x = column, y = row from the top-left;
H_0to1 maps image0 pixels to image1 pixels; K0/K1 are valid at the stored (native) size and
T_0to1 = [R | t] with X_cam1 = R X_cam0 + t (metres); corrs files hold 'x0 y0 x1 y1' per line.

`load_manifest(path)` returns one frozen dataclass per pair: `HomographyPair`, `PosePair` or
`CorrespondencePair`. Errors (`ManifestError`) name the file, the pair and the key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REQUIRED_CONVENTIONS = ("paths", "size", "pixel_coords", "homography", "pose", "correspondences")


class ManifestError(ValueError):
    """A manifest that does not describe valid pairs (the message names the file and key)."""


@dataclass(frozen=True)
class PairBase:
    id: str
    dataset: str
    kind: str
    category: str
    image0: Path
    image1: Path
    size0: tuple[int, int]  # (w, h) native
    size1: tuple[int, int]


@dataclass(frozen=True)
class HomographyPair(PairBase):
    H_0to1: np.ndarray = field(default_factory=lambda: np.eye(3))  # [3, 3], image0 px -> image1 px


@dataclass(frozen=True)
class PosePair(PairBase):
    K0: np.ndarray = field(default_factory=lambda: np.eye(3))  # [3, 3] at native size
    K1: np.ndarray = field(default_factory=lambda: np.eye(3))
    T_0to1: np.ndarray = field(default_factory=lambda: np.eye(4))  # [4, 4]


@dataclass(frozen=True)
class CorrespondencePair(PairBase):
    corrs: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [N, 4] x0 y0 x1 y1 (native px)


Pair = HomographyPair | PosePair | CorrespondencePair


def _get(entry: dict, key: str, where: str):
    if key not in entry:
        raise ManifestError(f"{where}: missing key '{key}'")
    return entry[key]


def _matrix(entry: dict, key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    value = _get(entry, key, where)
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ManifestError(f"{where}: key '{key}' is not a numeric matrix") from None
    if m.shape != shape:
        raise ManifestError(f"{where}: key '{key}' has shape {m.shape}, expected {shape}")
    if not np.isfinite(m).all():
        raise ManifestError(f"{where}: key '{key}' has non-finite values")
    return m


def _size(entry: dict, key: str, where: str) -> tuple[int, int]:
    v = _get(entry, key, where)
    if not (isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v)):
        raise ManifestError(f"{where}: key '{key}' must be [width, height] positive ints, got {v!r}")
    return int(v[0]), int(v[1])


def _path(root: Path, entry: dict, key: str, where: str, check_exists: bool) -> Path:
    rel = _get(entry, key, where)
    if not isinstance(rel, str) or not rel:
        raise ManifestError(f"{where}: key '{key}' must be a relative path string, got {rel!r}")
    p = root / rel
    if check_exists and not p.is_file():
        raise ManifestError(f"{where}: key '{key}': file not found: {p}")
    return p


def load_corrs(path: Path, where: str = "") -> np.ndarray:
    """Read a corrs file ('x0 y0 x1 y1' per line) -> [N, 4] float64."""
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise ManifestError(f"{where}: cannot read correspondences {path}: {e}") from None
    if a.ndim != 2 or a.shape[1] != 4 or len(a) == 0:
        raise ManifestError(f"{where}: {path} must hold lines 'x0 y0 x1 y1', got array of shape {a.shape}")
    return a


def parse_pair(entry: dict, root: Path, where: str, check_exists: bool = True) -> Pair:
    """One manifest entry -> dataclass. `where` prefixes error messages (file and pair)."""
    if not isinstance(entry, dict):
        raise ManifestError(f"{where}: pair entry must be an object, got {type(entry).__name__}")
    kind = _get(entry, "kind", where)
    common = dict(
        id=str(_get(entry, "id", where)),
        dataset=str(_get(entry, "dataset", where)),
        kind=kind,
        category=str(entry.get("category", "all")),
        image0=_path(root, entry, "image0", where, check_exists),
        image1=_path(root, entry, "image1", where, check_exists),
        size0=_size(entry, "size0", where),
        size1=_size(entry, "size1", where),
    )
    if kind == "homography":
        return HomographyPair(**common, H_0to1=_matrix(entry, "H_0to1", (3, 3), where))
    if kind == "pose":
        return PosePair(
            **common,
            K0=_matrix(entry, "K0", (3, 3), where),
            K1=_matrix(entry, "K1", (3, 3), where),
            T_0to1=_matrix(entry, "T_0to1", (4, 4), where),
        )
    if kind == "correspondences":
        cpath = _path(root, entry, "corrs_file", where, check_exists=True)
        return CorrespondencePair(**common, corrs=load_corrs(cpath, where))
    raise ManifestError(f"{where}: key 'kind' is {kind!r}, expected homography, pose or correspondences")


def load_manifest(path: str | Path, check_exists: bool = True) -> list[Pair]:
    """Read manifest.json -> list of pair dataclasses (in file order).

    check_exists: verify that every image file is present (a missing one raises ManifestError).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ManifestError(f"manifest not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ManifestError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ManifestError(f"{path}: top level must be an object")
    conv = doc.get("conventions")
    if not isinstance(conv, dict):
        raise ManifestError(f"{path}: missing key 'conventions' (an object describing the paths/coords)")
    missing = [k for k in REQUIRED_CONVENTIONS if k not in conv]
    if missing:
        raise ManifestError(f"{path}: 'conventions' lacks keys {missing}")
    if "relative to the folder" not in str(conv["paths"]):
        raise ManifestError(f"{path}: conventions.paths is {conv['paths']!r}; this reader expects paths "
                            "relative to the manifest's folder")
    pairs = doc.get("pairs")
    if not isinstance(pairs, list):
        raise ManifestError(f"{path}: missing key 'pairs' (a list)")
    root = path.parent
    out = []
    seen = set()
    for i, entry in enumerate(pairs):
        pid = entry.get("id") if isinstance(entry, dict) else None
        where = f"{path}: pairs[{i}]" + (f" (id {pid!r})" if pid is not None else "")
        p = parse_pair(entry, root, where, check_exists)
        if p.id in seen:
            raise ManifestError(f"{where}: duplicate id {p.id!r}")
        seen.add(p.id)
        out.append(p)
    return out


def pose_pair_from_dict(d: dict, index: int = 0, source: str = "") -> PosePair:
    """A `load_test_pairs` dict (image0, image1, K0, K1 at native size, T_0to1, dataset, pair_id) -> PosePair.

    id = pair_id; category = the part of pair_id before the first '/' (scene), else 'all'.
    size0/size1 are None unless the dict has them: the caller takes them from the decoded images.
    """
    where = f"{source}: pair {index}"
    im0, im1 = Path(_get(d, "image0", where)), Path(_get(d, "image1", where))
    sizes = [(int(d[k][0]), int(d[k][1])) if k in d else None for k in ("size0", "size1")]
    pid = str(d.get("pair_id", d.get("id", f"{im0.stem}--{im1.stem}")))
    return PosePair(
        id=pid,
        dataset=str(_get(d, "dataset", where)),
        kind="pose",
        category=str(d.get("category", pid.split("/")[0] if "/" in pid else "all")),
        image0=im0,
        image1=im1,
        size0=sizes[0],
        size1=sizes[1],
        K0=np.asarray(_get(d, "K0", where), dtype=np.float64).reshape(3, 3),
        K1=np.asarray(_get(d, "K1", where), dtype=np.float64).reshape(3, 3),
        T_0to1=np.asarray(_get(d, "T_0to1", where), dtype=np.float64).reshape(4, 4),
    )
