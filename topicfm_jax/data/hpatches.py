"""Reader for the HPatches full-sequences layout.

    ROOT/v_<name>/{1..6}.ppm, H_1_2 .. H_1_6      viewpoint sequences
    ROOT/i_<name>/{1..6}.ppm, H_1_2 .. H_1_6      illumination sequences

Each sequence gives 5 pairs (1 -> k, k = 2..6) with H_1_k mapping pixels of image 1 to image k.
`.png` images are accepted where the `.ppm` is absent (the dev set stores lossless PNG copies).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from topicfm_jax.data.manifest import HomographyPair, ManifestError

CATEGORY = {"v": "viewpoint", "i": "illumination"}
IMAGE_EXTS = (".ppm", ".png", ".jpg")


def _image(seq: Path, k: int) -> Path:
    for ext in IMAGE_EXTS:
        p = seq / f"{k}{ext}"
        if p.is_file():
            return p
    raise ManifestError(f"HPatches sequence {seq}: image {k} not found (tried {', '.join(IMAGE_EXTS)})")


def _read_h(path: Path) -> np.ndarray:
    try:
        H = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ManifestError(f"cannot read homography {path}: {e}") from None
    if H.shape != (3, 3):
        raise ManifestError(f"{path}: expected a 3x3 homography, got shape {H.shape}")
    return H


def _size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ManifestError(f"cannot decode image {path}")
    return int(img.shape[1]), int(img.shape[0])


def list_sequences(root: str | Path) -> list[Path]:
    """Sorted `v_*` and `i_*` sequence folders under root (ValueError if there are none)."""
    root = Path(root)
    if not root.is_dir():
        raise ManifestError(f"HPatches root {root} is not a folder")
    seqs = sorted(p for p in root.iterdir() if p.is_dir() and p.name[:2] in ("v_", "i_"))
    if not seqs:
        raise ManifestError(f"HPatches root {root} holds no v_* or i_* sequence folders")
    return seqs


def load_hpatches(root: str | Path, read_sizes: bool = True) -> list[HomographyPair]:
    """All (1 -> k) pairs of every sequence: dataset 'hpatches', category viewpoint/illumination.

    read_sizes: decode the images to fill size0/size1 (w, h); otherwise sizes are (0, 0) and the
    caller must use the decoded images.
    """
    pairs = []
    for seq in list_sequences(root):
        im1 = _image(seq, 1)
        size1 = _size(im1) if read_sizes else (0, 0)
        for k in range(2, 7):
            hfile = seq / f"H_1_{k}"
            if not hfile.is_file():
                raise ManifestError(f"HPatches sequence {seq}: homography file {hfile.name} not found")
            imk = _image(seq, k)
            pairs.append(
                HomographyPair(
                    id=f"hpatches/{seq.name}/1-{k}",
                    dataset="hpatches",
                    kind="homography",
                    category=CATEGORY[seq.name[0]],
                    image0=im1,
                    image1=imk,
                    size0=size1,
                    size1=_size(imk) if read_sizes else (0, 0),
                    H_0to1=_read_h(hfile),
                )
            )
    return pairs
