"""A COLMAP binary model read in parts: what localization needs of a model too large to load whole.

pycolmap loads every image's keypoints (points2D, 24 bytes each) and every 3D point with its track; for
a TopicFM model at Aachen's scale (6,697 images of ~23,000 keypoints) that is some 9 GB. `BinaryModel`
maps `images.bin` into memory (the pages an image's keypoints sit on are read when that image is asked
for: `points2D`) after one pass over its headers, and reads `points3D.bin` once for the 3D points'
ids and positions (32 bytes a point), not their tracks.

The files are COLMAP's binary model format (little-endian): images.bin holds the registered images, each
as image_id uint32, qvec (w, x, y, z) and tvec float64, camera_id uint32, a NUL-terminated name, the
number of points2D uint64 and the points2D (x, y float64 in COLMAP's pixel convention, point3D_id uint64,
2^64 - 1 for none); points3D.bin holds each point as id uint64, xyz float64, rgb uint8, error float64, the
track length uint64 and the track (image_id, point2D_idx uint32 pairs).
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import SfmInputError

POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
IMAGE_HEAD = struct.Struct("<I7dI")  # image_id, qvec, tvec, camera_id
POINT3D_HEAD = 51  # bytes before a point's track: id, xyz, rgb, error, track length
POINTS_CHUNK = 1 << 16  # records gathered at once (an index array of 32 bytes each: 16 MB)


@dataclasses.dataclass(frozen=True)
class ImageEntry:
    """One registered image of images.bin: ids, pose (world to camera) and where its points2D are."""

    image_id: int
    camera_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    offset: int
    num_points2D: int


def is_binary_model(folder: str | Path) -> bool:
    folder = Path(folder)
    return (folder / "images.bin").is_file() and (folder / "points3D.bin").is_file()


class BinaryModel:
    """The registered images and 3D points of a binary COLMAP model folder (module doc)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not is_binary_model(self.folder):
            raise SfmInputError(f"{self.folder} holds no binary COLMAP model (images.bin, points3D.bin)")
        path = self.folder / "images.bin"
        self.images_bin = np.memmap(path, np.uint8, mode="r") if path.stat().st_size else np.zeros(0, np.uint8)
        self.images: dict[str, ImageEntry] = {}
        self._ids = self._xyz = None
        try:
            self._scan_images()
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            raise SfmInputError(f"cannot read {path}: {e} (not a COLMAP binary model, or cut short)") from None

    def _scan_images(self) -> None:
        buf = memoryview(self.images_bin)
        (count,) = struct.unpack_from("<Q", buf, 0)
        off = 8
        for _ in range(count):
            iid, *pose, cid = IMAGE_HEAD.unpack_from(buf, off)
            off += IMAGE_HEAD.size
            end = bytes(buf[off:off + 4096]).index(b"\0")
            name = bytes(buf[off:off + end]).decode()
            off += end + 1
            (n,) = struct.unpack_from("<Q", buf, off)
            off += 8
            self.images[name] = ImageEntry(int(iid), int(cid), tuple(pose[:4]), tuple(pose[4:]), off, int(n))
            off += POINT2D.itemsize * n
        if off != len(self.images_bin):
            raise ValueError(f"{len(self.images_bin) - off} bytes left after {count} images")

    def names(self) -> list[str]:
        """The registered images' names, in image-id order."""
        return [n for n, _ in sorted(self.images.items(), key=lambda kv: kv[1].image_id)]

    def points2D(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(xy [M, 2] float64 in COLMAP's pixel convention, point3D ids [M] int64, -1 for none) of an image."""
        e = self.images[name]
        p = np.frombuffer(self.images_bin, POINT2D, e.num_points2D, e.offset)
        return np.stack([p["x"], p["y"]], -1), p["point3D_id"].astype(np.int64)

    def _read_points(self) -> None:
        path = self.folder / "points3D.bin"
        data = np.memmap(path, np.uint8, mode="r") if path.stat().st_size else np.zeros(8, np.uint8)
        buf = memoryview(data)
        (count,) = struct.unpack_from("<Q", buf, 0)
        starts = np.empty(count, np.int64)
        off, length = 8, struct.Struct("<Q")
        for k in range(count):  # the records' starts (each track's length says where the next one is)
            starts[k] = off
            off += POINT3D_HEAD + 8 * length.unpack_from(buf, off + POINT3D_HEAD - 8)[0]
        ids = np.empty(count, np.int64)
        xyz = np.empty((count, 3), np.float64)
        for lo in range(0, count, POINTS_CHUNK):  # gather the fixed fields of a chunk of records
            s = starts[lo:lo + POINTS_CHUNK]
            raw = np.asarray(data)[s[:, None] + np.arange(32)]
            ids[lo:lo + len(s)] = raw[:, :8].copy().view("<u8")[:, 0].astype(np.int64)
            xyz[lo:lo + len(s)] = raw[:, 8:32].copy().view("<f8")
        order = np.argsort(ids)
        self._ids, self._xyz = ids[order], xyz[order]

    @property
    def num_points3D(self) -> int:
        if self._ids is None:
            self._read_points()
        return len(self._ids)

    def xyz(self, ids: np.ndarray) -> np.ndarray:
        """[K, 3] positions of the 3D points `ids` (SfmInputError for an id the model does not hold)."""
        if self._ids is None:
            self._read_points()
        ids = np.asarray(ids, np.int64).reshape(-1)
        at = np.searchsorted(self._ids, ids)
        ok = (at < len(self._ids)) & (self._ids[np.minimum(at, len(self._ids) - 1)] == ids) if len(self._ids) else \
            np.zeros(len(ids), bool)
        if not ok.all():
            raise SfmInputError(f"{self.folder}: 3D point {int(ids[~ok][0])} is named in images.bin but not in "
                                "points3D.bin (a damaged model)")
        return self._xyz[at]


__all__ = ["POINT2D", "ImageEntry", "is_binary_model", "BinaryModel"]
