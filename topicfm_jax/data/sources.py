"""Training sources: the readers adapted to the training batch layout of `topicfm_jax.training.step`.

- synthetic: `SyntheticPairs` over a folder of photos (default: the photos bundled with
  scikit-image). Its cell masks say which image1 cells came from inside the source photo: they
  restrict the ground truth only (`gt_mask0/1`), the model sees the whole images.
- megadepth / scannet: the real readers; their masks are padding masks (`mask0/1`) and depth is
  brought into the resized image frame (nearest), so the GT warp uses the scaled intrinsics.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

KINDS = ("synthetic", "megadepth", "scannet")


def depth_in_image_frame(depth: np.ndarray, scale, hw: tuple[int, int]) -> np.ndarray:
    """Native (padded) depth [Hd, Wd] -> [h, w] depth of the resized image: depth[round(p * scale)]."""
    h, w = hw
    sx, sy = float(scale[0]), float(scale[1])
    ys = np.clip(np.round(np.arange(h) * sy).astype(int), 0, depth.shape[0] - 1)
    xs = np.clip(np.round(np.arange(w) * sx).astype(int), 0, depth.shape[1] - 1)
    return depth[ys[:, None], xs[None, :]].astype(np.float32)


class TrainSource:
    """Wraps a reader: `__len__`, `__getitem__(i)` -> dict in the training batch layout."""

    def __init__(self, reader, kind: str):
        self.reader, self.kind = reader, kind

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> Mapping[str, Any]:
        s = dict(self.reader[i])
        s = {k: v for k, v in s.items() if not isinstance(v, str | bytes)}
        if self.kind == "synthetic":
            s["gt_mask0"], s["gt_mask1"] = s.pop("mask0"), s.pop("mask1")
            return s
        for k in ("0", "1"):
            img = s[f"image{k}"]
            d = s.get(f"depth{k}")
            if d is not None and d.size and d.shape != img.shape:
                s[f"depth{k}"] = depth_in_image_frame(d, s[f"scale{k}"], img.shape)
        return s


def photo_sources(data_dir):
    """Photo folders for synthetic pairs: None (scikit-image's photos), a folder, a comma-separated
    list of folders and the word `skimage`, or a list of such entries (each entry is taken whole,
    commas included) -> the `source` argument of SyntheticPairs."""
    if data_dir is None:
        return None
    if isinstance(data_dir, list | tuple):
        parts = [str(p) for p in data_dir]
    elif Path(data_dir).is_dir():
        parts = [str(data_dir)]
    else:
        parts = [p.strip() for p in str(data_dir).split(",") if p.strip()]
    from topicfm_jax.data.synthetic import available_skimage_photos, list_images, load_skimage_photo

    items: list = []
    for p in parts:
        if p == "skimage":
            items += [load_skimage_photo(n) for n in available_skimage_photos()]
        elif Path(p).is_dir():
            items += list_images(p)
        else:
            raise FileNotFoundError(f"photo source {p!r} is not a directory of photos (jpg/png, searched "
                                    "recursively) nor 'skimage'")
    return items if len(parts) > 1 or parts == ["skimage"] else str(parts[0])


def make_source(kind: str, data_dir: str | Path | None = None, index: str | Path | None = None,
                size: tuple[int, int] = (240, 320), seed: int = 0, intrinsics: str | Path | None = None,
                length: int | None = None, geometry=None, photometric=None) -> TrainSource:
    """Build a training source. Errors name the missing directory or file and the expected layout.

    geometry: a `synthetic.HomographyConfig` for the synthetic warps (default: its defaults).
    photometric: a `augment.PhotometricConfig` for the synthetic pairs (default: its defaults).
    """
    if kind == "synthetic":
        from topicfm_jax.data.synthetic import SyntheticPairs

        kw = {} if length is None else {"length": length}
        if geometry is not None:
            kw["geometry"] = geometry
        if photometric is not None:
            kw["photometric"] = photometric
        return TrainSource(SyntheticPairs(source=photo_sources(data_dir), size=size, seed=seed, **kw), kind)
    if isinstance(data_dir, list | tuple):
        raise ValueError(f"{kind} data takes one data_dir, the dataset root (got {len(data_dir)})")
    if data_dir is None:
        raise FileNotFoundError(f"{kind} data needs data_dir, the dataset root")
    if not Path(data_dir).is_dir():
        raise FileNotFoundError(f"{kind} data: the dataset root {str(data_dir)!r} (data_dir) is not a folder")
    if index is None:
        raise FileNotFoundError(f"{kind} data needs an index: the scene-info npz / index list of the split")
    if kind == "megadepth":
        from topicfm_jax.data.megadepth import MegaDepthDataset

        return TrainSource(MegaDepthDataset(data_root=data_dir, index=index, mode="train"), kind)
    if kind == "scannet":
        from topicfm_jax.data.scannet import ScanNetDataset

        return TrainSource(ScanNetDataset(data_root=data_dir, index=index, intrinsics_path=intrinsics,
                                          mode="train"), kind)
    raise ValueError(f"unknown data kind {kind!r}; choose one of {KINDS}")
