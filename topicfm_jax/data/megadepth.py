"""MegaDepth pairs in the LoFTR/TopicFM index format.

A scene info file (`<scene>_<min>_<max>.npz`, really a pickled dict that `np.load(...,
allow_pickle=True)` returns) holds, per image of the scene:

- `image_paths` [N] object: `Undistorted_SfM/<scene>/images/<name>.jpg` or None
- `depth_paths` [N] object: `phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<name>.h5` or None
- `intrinsics` [N] object: 3x3 K at the native image size, or None
- `poses` [N] object: 4x4 world-to-camera, or None
- `pair_infos`: list of `((idx0, idx1), overlap_score, central_matches)`

Paths are relative to the MegaDepth data root. The test set (MegaDepth-1500) is an index list
(`megadepth_test_1500.txt`, one scene info stem per line) beside five scene info files.

Geometry conventions of the returned samples:
- `scale = (w / w_new, h / h_new)`: a pixel `p` of the resized image is `p * scale` in the original.
- `K0`, `K1` are scaled to the resized image: `K_resized = diag(1/sx, 1/sy, 1) @ K_native`
  (the same no-half-pixel convention as `p * scale`).
- `depth0`, `depth1` stay at the native resolution (bottom-right zero-padded to `depth_pad`);
  the depth of resized pixel `p` is `depth[(p * scale)]`.
- `T_0to1 = T1 @ inv(T0)` maps camera-0 points to camera 1 (`X1 = R X0 + t`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import h5py
import numpy as np

COARSE_STRIDE = 8

LAYOUT = (
    "expected MegaDepth layout under data_root: Undistorted_SfM/<scene>/images/<name>.jpg and "
    "phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<name>.h5, as named by the scene info "
    "'image_paths' / 'depth_paths'"
)

# Per-mode defaults of the reference (TopicFM: 840 for training, 1200 for the test set).
MODE_DEFAULTS = {
    "train": dict(img_resize=840, depth_pad=2000, load_depth=True),
    "val": dict(img_resize=840, depth_pad=2000, load_depth=True),
    "test": dict(img_resize=1200, depth_pad=None, load_depth=False),
}


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"MegaDepth {what} not found: {path}\n{LAYOUT}")
    return path


def read_scene_info(path: str | Path) -> dict:
    """Loads one scene info file (pickled dict or real npz) and checks its keys and lengths."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MegaDepth scene info not found: {path}")
    raw = np.load(path, allow_pickle=True)
    if isinstance(raw, np.ndarray) and raw.dtype == object and raw.shape == ():
        raw = raw.item()  # np.save of a dict
    info = dict(raw.items()) if hasattr(raw, "items") else None
    if info is None:
        raise ValueError(f"{path}: expected a dict of arrays, got {type(raw).__name__}")
    need = ("image_paths", "depth_paths", "intrinsics", "poses", "pair_infos")
    missing = [k for k in need if k not in info]
    if missing:
        raise KeyError(f"{path}: missing keys {missing}; has {sorted(info)}, expected {list(need)}")
    n = len(info["image_paths"])
    for k in ("depth_paths", "intrinsics", "poses"):
        if len(info[k]) != n:
            raise ValueError(f"{path}: '{k}' has {len(info[k])} entries, 'image_paths' has {n}")
    return info


def scene_info_paths(index: str | Path) -> list[Path]:
    """Resolves an index to scene info files.

    `index` is one scene info `.npz`, a `.txt` list of scene info stems (resolved in the same
    folder, `.npz` appended), or a folder (all `*.npz` in it, sorted).
    """
    index = Path(index)
    if index.is_dir():
        paths = sorted(index.glob("*.npz"))
        if not paths:
            raise FileNotFoundError(f"no scene info *.npz in {index}")
        return paths
    if index.suffix == ".txt":
        if not index.is_file():
            raise FileNotFoundError(f"MegaDepth index list not found: {index}")
        stems = [s.strip() for s in index.read_text().split() if s.strip()]
        paths = [index.parent / (s if s.endswith(".npz") else s + ".npz") for s in stems]
        for p in paths:
            if not p.is_file():
                raise FileNotFoundError(f"{index} names {p.name}, which is not in {index.parent}")
        return paths
    if not index.is_file():
        raise FileNotFoundError(f"MegaDepth scene info not found: {index}")
    return [index]


def relative_pose(pose0: np.ndarray, pose1: np.ndarray) -> np.ndarray:
    """World-to-camera poses [4,4] -> T_0to1 = T1 @ inv(T0) [4,4] float64."""
    return np.asarray(pose1, np.float64) @ np.linalg.inv(np.asarray(pose0, np.float64))


def resized_size(w: int, h: int, img_resize: int | None, df: int) -> tuple[int, int]:
    """Longer side to `img_resize` (rounded), then both sides floored to a multiple of `df`."""
    if img_resize is not None:
        s = img_resize / max(h, w)
        w, h = int(round(w * s)), int(round(h * s))
    return w // df * df, h // df * df


def read_gray_resized(
    path: str | Path, img_resize: int | None, df: int = 8, padding: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reads an image as grayscale, resizes it and pads it bottom-right to a square.

    Returns image [S, S] (or [h_new, w_new] unpadded) float32 in [0, 1], the coarse mask
    [S/8, S/8] bool (True on real pixels) and scale [2] float32 = (w / w_new, h / h_new).
    """
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise OSError(f"cannot decode image {path}")
    h, w = image.shape
    w_new, h_new = resized_size(w, h, img_resize, df)
    if (w_new, h_new) != (w, h):
        image = cv2.resize(image, (w_new, h_new))
    size = (max(h_new, w_new),) * 2 if padding else (h_new, w_new)
    out = np.zeros(size, np.float32)
    out[:h_new, :w_new] = image.astype(np.float32) / 255.0
    mask = np.zeros(size, bool)
    mask[:h_new, :w_new] = True
    scale = np.array([w / w_new, h / h_new], np.float32)
    return out, mask[::COARSE_STRIDE, ::COARSE_STRIDE].copy(), scale


def read_depth(path: str | Path, pad_to: int | None) -> np.ndarray:
    """Depth [h, w] float32 from an h5 file's `depth` dataset, zero-padded to [pad_to, pad_to]."""
    with h5py.File(path, "r") as f:
        if "depth" not in f:
            raise KeyError(f"{path}: no 'depth' dataset (has {list(f.keys())})")
        depth = np.asarray(f["depth"], np.float32)
    if pad_to is None:
        return depth
    h, w = depth.shape
    if h > pad_to or w > pad_to:
        raise ValueError(f"{path}: depth {h}x{w} is larger than depth_pad={pad_to}")
    out = np.zeros((pad_to, pad_to), np.float32)
    out[:h, :w] = depth
    return out


def _scene_pairs(info: dict, min_overlap: float, max_overlap: float) -> list[tuple[int, int]]:
    pairs = []
    for (i0, i1), score, _ in info["pair_infos"]:
        if min_overlap < score <= max_overlap:
            pairs.append((int(i0), int(i1)))
    return pairs


class MegaDepthDataset:
    """MegaDepth image pairs, one sample per kept pair of the given scene info files.

    Args:
      data_root: MegaDepth root (holding `Undistorted_SfM/` and `phoenix/`).
      index: scene info `.npz`, `.txt` list, folder, or a sequence of `.npz` paths.
      mode: 'train' | 'val' | 'test'; sets the defaults of the next three arguments.
      img_resize: longer side after resizing (None: keep); default 840 (train/val), 1200 (test).
      depth_pad: depth zero-padded to [depth_pad, depth_pad]; default 2000 (train/val), None (test).
      load_depth: read depth h5 files; default False in test mode (depth0/1 are then [0, 0]).
      min_overlap, max_overlap: keep pairs with `min_overlap < score <= max_overlap`.
      df: resized sides are floored to a multiple of df.
      img_padding: pad images bottom-right to a square of the longer side.

    A sample: image0/1 [S, S] float32 in [0, 1], mask0/1 [S/8, S/8] bool, depth0/1 [D, D]
    float32 (native resolution, padded), K0/1 [3, 3] float32 (resized image), T_0to1/T_1to0
    [4, 4] float32, scale0/1 [2] float32, pair_id str.
    """

    def __init__(
        self,
        data_root: str | Path,
        index: str | Path | Sequence[str | Path],
        mode: str = "train",
        *,
        img_resize: int | None | str = "default",
        depth_pad: int | None | str = "default",
        load_depth: bool | None = None,
        min_overlap: float = 0.0,
        max_overlap: float = 1.0,
        df: int = 8,
        img_padding: bool = True,
    ):
        if mode not in MODE_DEFAULTS:
            raise ValueError(f"mode must be one of {list(MODE_DEFAULTS)}, got {mode!r}")
        d = MODE_DEFAULTS[mode]
        self.data_root = Path(data_root)
        self.mode = mode
        self.img_resize = d["img_resize"] if img_resize == "default" else img_resize
        self.depth_pad = d["depth_pad"] if depth_pad == "default" else depth_pad
        self.load_depth = d["load_depth"] if load_depth is None else load_depth
        self.df, self.img_padding = df, img_padding
        if isinstance(index, str | Path):
            paths = scene_info_paths(index)
        else:
            paths = [p for i in index for p in scene_info_paths(i)]
        self.scenes: list[tuple[str, dict]] = [(p.stem, read_scene_info(p)) for p in paths]
        self.pairs: list[tuple[int, int, int]] = [
            (s, i0, i1)
            for s, (_, info) in enumerate(self.scenes)
            for i0, i1 in _scene_pairs(info, min_overlap, max_overlap)
        ]
        if self.pairs:  # a wrong data_root fails here, naming the first missing file
            for p in self._files(0):
                _require(p, "file of pair 0")

    def __len__(self) -> int:
        return len(self.pairs)

    def _files(self, i: int) -> list[Path]:
        s, i0, i1 = self.pairs[i]
        info = self.scenes[s][1]
        files = [self.data_root / info["image_paths"][i0], self.data_root / info["image_paths"][i1]]
        if self.load_depth:
            files += [self.data_root / info["depth_paths"][i0], self.data_root / info["depth_paths"][i1]]
        return files

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(f"pair index {i} out of range [0, {len(self)})")
        s, i0, i1 = self.pairs[i]
        name, info = self.scenes[s]
        out: dict = {}
        for k, idx in (("0", i0), ("1", i1)):
            img_path = _require(self.data_root / info["image_paths"][idx], "image")
            image, mask, scale = read_gray_resized(img_path, self.img_resize, self.df, self.img_padding)
            if self.load_depth:
                depth_path = _require(self.data_root / info["depth_paths"][idx], "depth")
                depth = read_depth(depth_path, self.depth_pad)
            else:
                depth = np.zeros((0, 0), np.float32)
            K = np.asarray(info["intrinsics"][idx], np.float64).reshape(3, 3)
            K = np.diag([1.0 / scale[0], 1.0 / scale[1], 1.0]) @ K
            out.update({f"image{k}": image, f"mask{k}": mask, f"depth{k}": depth,
                        f"K{k}": K.astype(np.float32), f"scale{k}": scale})
        T_0to1 = relative_pose(info["poses"][i0], info["poses"][i1])
        out["T_0to1"] = T_0to1.astype(np.float32)
        out["T_1to0"] = np.linalg.inv(T_0to1).astype(np.float32)
        stem0 = Path(info["image_paths"][i0]).stem
        stem1 = Path(info["image_paths"][i1]).stem
        out["pair_id"] = f"{name}/{stem0}-{stem1}"
        return out


def load_test_pairs(
    index_path: str | Path, data_root: str | Path, *, check_files: bool = True
) -> list[dict]:
    """Evaluation pairs: image0/1 absolute paths, K0/K1 [3, 3] at the native size, T_0to1 [4, 4].

    `index_path` is `megadepth_test_1500.txt` (scene info stems beside it), one scene info
    `.npz` or a folder of them. All pairs of every listed scene are kept (MegaDepth-1500:
    5 scenes x 300). With `check_files`, a missing image raises naming it.
    """
    data_root = Path(data_root).resolve()
    pairs = []
    for path in scene_info_paths(index_path):
        info = read_scene_info(path)
        for (i0, i1), _, _ in info["pair_infos"]:
            p0, p1 = data_root / info["image_paths"][i0], data_root / info["image_paths"][i1]
            if check_files:
                _require(p0, "image")
                _require(p1, "image")
            pairs.append({
                "image0": str(p0),
                "image1": str(p1),
                "K0": np.asarray(info["intrinsics"][i0], np.float64).reshape(3, 3),
                "K1": np.asarray(info["intrinsics"][i1], np.float64).reshape(3, 3),
                "T_0to1": relative_pose(info["poses"][i0], info["poses"][i1]),
                "dataset": "megadepth",
                "pair_id": f"{path.stem}/{Path(p0).stem}-{Path(p1).stem}",
            })
    return pairs
