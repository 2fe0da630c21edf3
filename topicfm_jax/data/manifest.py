"""Reader for the dev-set manifest (`shared/data/manifest.json`).

The manifest's "conventions" block (checked on load) says: paths are relative to the manifest's
folder; sizes are [width, height]; pixel coordinates are x = column, y = row from the top-left;
H_0to1 maps image0 pixels to image1 pixels; K0/K1 are valid at the stored (native) size and
T_0to1 = [R | t] with X_cam1 = R X_cam0 + t (metres); corrs files hold 'x0 y0 x1 y1' per line.

`load_manifest(path)` returns one frozen dataclass per pair: `HomographyPair`, `PosePair` or
`CorrespondencePair`. Errors (`ManifestError`) name the file, the pair and the key.

`read_manifest(path)` is the lenient form (pairs and problems of the entries that do not parse), and
`validate_pairs(pairs)` checks the parsed pairs beyond their shapes: image files exist and decode,
declared sizes agree with the files, H_0to1 is invertible, K is a pinhole matrix and T_0to1 is rigid.
eval.py uses both to report every problem at once and skip the bad pairs.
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
    Raises ManifestError on the first bad entry; `read_manifest` collects them instead.
    """
    pairs, problems = read_manifest(path, check_exists)
    if problems:
        raise ManifestError(problems[0].message)
    return pairs


@dataclass(frozen=True)
class EntryProblem:
    """A manifest entry that could not be parsed: its id and kind when known, and the message."""
    id: str | None
    kind: str | None
    message: str


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ManifestError(f"manifest not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ManifestError(f"{path}: invalid JSON: {e}") from None


def read_manifest(path: str | Path, check_exists: bool = True) -> tuple[list[Pair], list[EntryProblem]]:
    """Like `load_manifest`, but an entry that does not parse is returned as an `EntryProblem`
    (one per entry) instead of raising. Errors of the file as a whole still raise ManifestError."""
    path = Path(path)
    doc = _read_json(path)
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
    out, problems = [], []
    seen = set()
    for i, entry in enumerate(pairs):
        pid = entry.get("id") if isinstance(entry, dict) else None
        kind = entry.get("kind") if isinstance(entry, dict) else None
        where = f"{path}: pairs[{i}]" + (f" (id {pid!r})" if pid is not None else "")
        try:
            p = parse_pair(entry, root, where, check_exists)
            if p.id in seen:
                raise ManifestError(f"{where}: duplicate id {p.id!r}")
        except ManifestError as e:
            problems.append(EntryProblem(None if pid is None else str(pid),
                                         kind if isinstance(kind, str) else None, str(e)))
            continue
        seen.add(p.id)
        out.append(p)
    return out, problems


@dataclass(frozen=True)
class MultiviewScene:
    """A scene of the manifest's `scenes` list (kind "multiview"): a folder of photos and a COLMAP text
    model of their ground-truth cameras (intrinsics and world-to-camera poses, every image named as
    its file; COLMAP's pixel convention), positions in `units`."""

    id: str
    dataset: str
    images: Path
    gt_model: Path
    num_images: int
    size: tuple[int, int]  # (w, h)
    units: str = "metres"
    kind: str = "multiview"


def read_scenes(path: str | Path, check_exists: bool = True) -> tuple[list[MultiviewScene], list[EntryProblem]]:
    """The manifest's `scenes` (none when the key is absent) and the problems of entries that do not parse.

    check_exists: the image folder and the model's cameras.txt / images.txt must exist."""
    path = Path(path)
    doc = _read_json(path)
    entries = doc.get("scenes", []) if isinstance(doc, dict) else []
    if not isinstance(entries, list):
        raise ManifestError(f"{path}: 'scenes' must be a list")
    out, problems = [], []
    for i, e in enumerate(entries):
        sid = e.get("id") if isinstance(e, dict) else None
        where = f"{path}: scenes[{i}]" + (f" (id {sid!r})" if sid is not None else "")
        try:
            if not isinstance(e, dict):
                raise ManifestError(f"{where}: expected an object")
            if _get(e, "kind", where) != "multiview":
                raise ManifestError(f"{where}: kind {e['kind']!r} is not a scene kind (expected 'multiview')")
            images, gt = path.parent / str(_get(e, "images", where)), path.parent / str(_get(e, "gt_model", where))
            if check_exists:
                if not images.is_dir():
                    raise ManifestError(f"{where}: image folder {images} not found")
                for f in ("cameras.txt", "images.txt"):
                    if not (gt / f).is_file():
                        raise ManifestError(f"{where}: {gt / f} not found (gt_model must be a COLMAP text model)")
            out.append(MultiviewScene(str(_get(e, "id", where)), str(e.get("dataset", "")), images, gt,
                                      int(_get(e, "num_images", where)), _size(e, "size", where),
                                      str(e.get("units", "metres"))))
        except (ManifestError, TypeError, ValueError) as err:
            msg = str(err) if isinstance(err, ManifestError) else f"{where}: {err}"
            problems.append(EntryProblem(None if sid is None else str(sid), "multiview", msg))
    return out, problems


# ----------------------------------------------------------------------------- validation

H_MIN_SINGULAR_RATIO = 1e-8  # smallest / largest singular value of H_0to1 below this: singular
ROTATION_TOL = 1e-3  # max |R R^T - I| entry and |det R - 1| for T_0to1


def _check_image(path: Path, declared, key: str, decoded: dict) -> list[str]:
    import cv2  # lazily: the reader itself does not need OpenCV

    if not path.is_file():
        return [f"{key}: file not found: {path}"]
    if path not in decoded:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        decoded[path] = None if img is None or img.size == 0 else (img.shape[1], img.shape[0])
    wh = decoded[path]
    if wh is None:
        return [f"{key}: cannot decode image {path}"]
    if declared and all(declared) and tuple(declared) != wh:
        size_key = "size0" if key == "image0" else "size1"
        return [f"{size_key}: declared {declared[0]}x{declared[1]}, but {path} is {wh[0]}x{wh[1]}"]
    return []


def _check_H(H: np.ndarray) -> list[str]:
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.isfinite(H).all():
        return [f"H_0to1: must be a finite 3x3 matrix, got shape {H.shape}"]
    s = np.linalg.svd(H, compute_uv=False)
    if s[0] == 0:
        return ["H_0to1: is all zeros (not a homography)"]
    if s[-1] / s[0] < H_MIN_SINGULAR_RATIO:
        rank = int(np.sum(s / s[0] >= H_MIN_SINGULAR_RATIO))
        return [f"H_0to1: is singular (rank {rank}, singular values {np.array2string(s, precision=3)}); "
                "a homography must be invertible"]
    return []


def _check_K(K: np.ndarray, key: str) -> list[str]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return [f"{key}: must be a finite 3x3 matrix, got shape {K.shape}"]
    out = []
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        out.append(f"{key}: focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} must be positive")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6) or abs(K[1, 0]) > 1e-6:
        out.append(f"{key}: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: "
                   f"rows 2-3 are {K[1:].tolist()}")
    return out


def _check_T(T: np.ndarray) -> list[str]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return [f"T_0to1: must be a finite 4x4 matrix, got shape {T.shape}"]
    out = []
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        out.append(f"T_0to1: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > ROTATION_TOL or abs(det - 1) > ROTATION_TOL:
        out.append(f"T_0to1: rotation block is not a rotation (|R R^T - I| = {dev:.3g}, det R = {det:.3g})")
    if np.linalg.norm(T[:3, 3]) == 0:
        out.append("T_0to1: translation is zero (the translation direction error is undefined)")
    return out


def validate_pair(pair: Pair, decoded: dict | None = None) -> list[str]:
    """Problems of one parsed pair ('KEY: what is wrong'), empty when it is fine.

    Decodes both images (once per path across calls sharing `decoded`, a {path: (w, h) | None} cache).
    """
    decoded = {} if decoded is None else decoded
    out = []
    for key, path, declared in (("image0", pair.image0, pair.size0), ("image1", pair.image1, pair.size1)):
        out += _check_image(Path(path), declared, key, decoded)
    if isinstance(pair, HomographyPair):
        out += _check_H(pair.H_0to1)
    elif isinstance(pair, PosePair):
        out += _check_K(pair.K0, "K0") + _check_K(pair.K1, "K1") + _check_T(pair.T_0to1)
    elif isinstance(pair, CorrespondencePair):
        c = np.asarray(pair.corrs)
        if c.ndim != 2 or c.shape[1:] != (4,) or not len(c) or not np.isfinite(c).all():
            out.append(f"corrs: must be a non-empty finite [N, 4] array, got shape {c.shape}")
    return out


def validate_pairs(pairs: list[Pair]) -> dict[str, list[str]]:
    """{pair id: problems} for the pairs that have any (see `validate_pair`)."""
    decoded: dict = {}
    out = {}
    for p in pairs:
        problems = validate_pair(p, decoded)
        if problems:
            out[p.id] = problems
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
