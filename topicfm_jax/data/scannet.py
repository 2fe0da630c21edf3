"""ScanNet pairs in the LoFTR/TopicFM index format.

Index npz: `name` [N, 4] int (scene_id, sub_scene_id, stem0, stem1), optional `score` [N]
(overlap, training indices), optional `rel_pose` [N, 12] (T_0to1[:3, :4] row-major, test index).
Intrinsics npz: one [3, 3] K per scene, keyed `scene{scene:04d}_{sub:02d}`, valid at 640x480.

Layout under the data root, per scene `scene{scene:04d}_{sub:02d}/`:
`color/{stem}.jpg`, `depth/{stem}.png` (uint16 millimetres), `pose/{stem}.txt` (4x4 camera-to-world).

Conventions of the returned samples: images resized to 640x480 (no padding, masks all True),
`K0`/`K1` valid at 640x480 (the intrinsics file, unchanged), depth at its stored size (640x480 in
the LoFTR export), `scale = (w / 640, h / 480)`, and `T_0to1 = inv(c2w1) @ c2w0` (`X1 = R X0 + t`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

COARSE_STRIDE = 8
IMAGE_SIZE = (640, 480)  # (W, H) the ScanNet protocol resizes to; the intrinsics file's K is for it

LAYOUT = (
    "expected ScanNet layout under data_root: scene{scene:04d}_{sub:02d}/color/{stem}.jpg, "
    ".../depth/{stem}.png (millimetres), .../pose/{stem}.txt (4x4 camera-to-world)"
)


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"ScanNet {what} not found: {path}\n{LAYOUT}")
    return path


def scene_name(scene: int, sub: int) -> str:
    return f"scene{int(scene):04d}_{int(sub):02d}"


def index_paths(index: str | Path) -> list[Path]:
    """An index `.npz`, or a `.txt` list of npz names (resolved beside the list)."""
    index = Path(index)
    if index.suffix == ".txt":
        if not index.is_file():
            raise FileNotFoundError(f"ScanNet index list not found: {index}")
        names = [s.strip() for s in index.read_text().split() if s.strip()]
        paths = [index.parent / (n if n.endswith(".npz") else n + ".npz") for n in names]
    else:
        paths = [index]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"ScanNet index npz not found: {p}")
    return paths


def read_index(path: str | Path) -> dict[str, np.ndarray]:
    """Loads an index npz and checks `name` [N, 4] (and `score` [N], `rel_pose` [N, 12] if present)."""
    path = Path(path)
    with np.load(path, allow_pickle=True) as f:
        data = {k: f[k] for k in f.files}
    if "name" not in data:
        raise KeyError(f"{path}: no 'name' array (has {sorted(data)}), expected name [N, 4]")
    names = data["name"]
    if names.ndim != 2 or names.shape[1] != 4:
        raise ValueError(f"{path}: 'name' has shape {names.shape}, expected [N, 4]")
    for k, tail in (("score", ()), ("rel_pose", (12,))):
        if k in data and data[k].shape != (len(names), *tail):
            raise ValueError(f"{path}: '{k}' has shape {data[k].shape}, expected {(len(names), *tail)}")
    return data


def read_intrinsics(path: str | Path) -> dict[str, np.ndarray]:
    """Scene name -> K [3, 3] float64 (valid at 640x480)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ScanNet intrinsics npz not found: {path}")
    with np.load(path) as f:
        return {k: np.asarray(f[k], np.float64).reshape(3, 3) for k in f.files}


def read_pose(path: Path) -> np.ndarray:
    """Camera-to-world [4, 4] float64 from a pose txt."""
    pose = np.loadtxt(path)
    if pose.shape != (4, 4):
        raise ValueError(f"{path}: pose has shape {pose.shape}, expected [4, 4]")
    return pose


def relative_pose(c2w0: np.ndarray, c2w1: np.ndarray) -> np.ndarray:
    """Camera-to-world poses -> T_0to1 = inv(c2w1) @ c2w0 [4, 4] float64."""
    return np.linalg.inv(c2w1) @ c2w0


def read_gray(path: Path, size: tuple[int, int] = IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Image [H, W] float32 in [0, 1] resized to `size` = (W, H), and scale [2] = (w / W, h / H)."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise OSError(f"cannot decode image {path}")
    h, w = image.shape
    if (w, h) != size:
        image = cv2.resize(image, size)
    return image.astype(np.float32) / 255.0, np.array([w / size[0], h / size[1]], np.float32)


def read_depth(path: Path) -> np.ndarray:
    """Depth png (uint16 millimetres) -> [h, w] float32 metres."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise OSError(f"cannot decode depth {path}")
    return depth.astype(np.float32) / 1000.0


class ScanNetDataset:
    """ScanNet image pairs.

    Args:
      data_root: folder holding `scene*_*/{color,depth,pose}/`.
      index: an index `.npz`, a `.txt` list of them, or a sequence of either.
      intrinsics_path: intrinsics npz; default `intrinsics.npz` beside the (first) index.
      mode: 'train' | 'val' | 'test'; only 'train' filters by `score`, depth is skipped in 'test'.
      min_overlap: training pairs keep `score > min_overlap` (the reference's 0.4).
      load_depth: override whether depth is read (depth0/1 are [0, 0] when not).
      pose_root: where `scene*/pose/` lives; default data_root.

    A sample: image0/1 [480, 640] float32 in [0, 1], mask0/1 [60, 80] bool (all True),
    depth0/1 [480, 640] float32 metres, K0/1 [3, 3], T_0to1/T_1to0 [4, 4], scale0/1 [2]
    (all float32), pair_id `scene0707_00/15-585`.
    """

    def __init__(
        self,
        data_root: str | Path,
        index: str | Path | Sequence[str | Path],
        intrinsics_path: str | Path | None = None,
        mode: str = "train",
        *,
        min_overlap: float = 0.4,
        load_depth: bool | None = None,
        pose_root: str | Path | None = None,
    ):
        if mode not in ("train", "val", "test"):
            raise ValueError(f"mode must be 'train', 'val' or 'test', got {mode!r}")
        self.data_root = Path(data_root)
        self.pose_root = Path(pose_root) if pose_root is not None else self.data_root
        self.load_depth = mode != "test" if load_depth is None else load_depth
        indices = [index] if isinstance(index, str | Path) else list(index)
        paths = [p for i in indices for p in index_paths(i)]
        names = []
        for p in paths:
            data = read_index(p)
            n = data["name"]
            if mode == "train" and "score" in data:
                n = n[data["score"] > min_overlap]
            names.append(n.astype(np.int64))
        self.names = np.concatenate(names) if names else np.zeros((0, 4), np.int64)
        self.intrinsics = read_intrinsics(intrinsics_path or paths[0].parent / "intrinsics.npz")
        missing = sorted({scene_name(a, b) for a, b, _, _ in self.names} - set(self.intrinsics))
        if missing:
            raise KeyError(f"intrinsics file has no K for {len(missing)} scenes, first {missing[0]!r}")
        if len(self):  # a wrong data_root fails here, naming the first missing file
            for p in self._files(0):
                _require(p, "file of pair 0")

    def __len__(self) -> int:
        return len(self.names)

    def _paths(self, scene: str, stem: int) -> tuple[Path, Path, Path]:
        root = self.data_root / scene
        return root / "color" / f"{stem}.jpg", root / "depth" / f"{stem}.png", (
            self.pose_root / scene / "pose" / f"{stem}.txt"
        )

    def _files(self, i: int) -> list[Path]:
        a, b, s0, s1 = self.names[i]
        files = []
        for stem in (s0, s1):
            color, depth, pose = self._paths(scene_name(a, b), stem)
            files += [color, pose] + ([depth] if self.load_depth else [])
        return files

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(f"pair index {i} out of range [0, {len(self)})")
        a, b, s0, s1 = self.names[i]
        scene = scene_name(a, b)
        K = self.intrinsics[scene].astype(np.float32)
        out: dict = {}
        poses = []
        for k, stem in (("0", s0), ("1", s1)):
            color, depth_path, pose = self._paths(scene, stem)
            image, scale = read_gray(_require(color, "image"))
            if self.load_depth:
                depth = read_depth(_require(depth_path, "depth"))
            else:
                depth = np.zeros((0, 0), np.float32)
            poses.append(read_pose(_require(pose, "pose")))
            mask = np.ones((image.shape[0] // COARSE_STRIDE, image.shape[1] // COARSE_STRIDE), bool)
            out.update({f"image{k}": image, f"mask{k}": mask, f"depth{k}": depth,
                        f"K{k}": K.copy(), f"scale{k}": scale})
        T_0to1 = relative_pose(poses[0], poses[1])
        out["T_0to1"] = T_0to1.astype(np.float32)
        out["T_1to0"] = np.linalg.inv(T_0to1).astype(np.float32)
        out["pair_id"] = f"{scene}/{s0}-{s1}"
        return out


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image  # header only; pillow comes with matplotlib

    with Image.open(path) as im:
        return im.size


def load_test_pairs(
    index_path: str | Path,
    data_root: str | Path,
    intrinsics_path: str | Path | None = None,
    *,
    check_files: bool = True,
) -> list[dict]:
    """Evaluation pairs: image0/1 absolute paths, K0/K1 [3, 3], T_0to1 [4, 4] (float64).

    `index_path` is `test.npz` or `scannet_test.txt` (naming it). T_0to1 comes from the index's
    `rel_pose` when present (as in ScanNet-1500), else from the pose files. K is the intrinsics
    file's 640x480 K, scaled to the image's own size when the image file exists (native K, e.g.
    1296x968 frames); without the image (`check_files=False`) it stays at 640x480.
    """
    data_root = Path(data_root).resolve()
    paths = index_paths(index_path)
    intr = read_intrinsics(intrinsics_path or paths[0].parent / "intrinsics.npz")
    pairs = []
    for path in paths:
        data = read_index(path)
        for j, (a, b, s0, s1) in enumerate(data["name"].astype(np.int64)):
            scene = scene_name(a, b)
            if scene not in intr:
                raise KeyError(f"{path}: pair {j} is in {scene}, which the intrinsics file lacks")
            imgs = [data_root / scene / "color" / f"{s}.jpg" for s in (s0, s1)]
            Ks = []
            for p in imgs:
                if check_files:
                    _require(p, "image")
                K = intr[scene].copy()
                if p.is_file():
                    w, h = _image_size(p)
                    K = np.diag([w / IMAGE_SIZE[0], h / IMAGE_SIZE[1], 1.0]) @ K
                Ks.append(K)
            if "rel_pose" in data:
                T = np.eye(4)
                T[:3, :4] = np.asarray(data["rel_pose"][j], np.float64).reshape(3, 4)
            else:
                c2w = [read_pose(_require(data_root / scene / "pose" / f"{s}.txt", "pose")) for s in (s0, s1)]
                T = relative_pose(*c2w)
            pairs.append({
                "image0": str(imgs[0]),
                "image1": str(imgs[1]),
                "K0": Ks[0],
                "K1": Ks[1],
                "T_0to1": T,
                "dataset": "scannet",
                "pair_id": f"{scene}/{s0}-{s1}",
            })
    return pairs
