"""A COLMAP binary model read in parts: what localization needs of a model too large to load whole.

pycolmap loads every image's keypoints (points2D, 24 bytes each) and every 3D point with its track; for
a TopicFM model at Aachen's scale (6,697 images of ~23,000 keypoints) that is some 9 GB. `BinaryModel`
passes once over the headers of `images.bin`, then reads an image's keypoints from the file when that
image is asked for (`points2D`), and reads `points3D.bin` once, in chunks, for the 3D points' ids and
positions (32 bytes a point), not their tracks. Nothing is memory-mapped: the pages of a mapped file stay
in the process's resident memory once touched, and a localization that visits every image of a 3.7 GB
images.bin would hold all of it.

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
NO_POINT = np.uint64(2**64 - 1)  # a point2D without a 3D point, in images.bin
IMAGE_HEAD = struct.Struct("<I7dI")  # image_id, qvec, tvec, camera_id
POINT3D = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("length", "<u8")])
TRACK_ELEMENT = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])  # a point's track, after its POINT3D
READ_CHUNK = 1 << 24  # bytes of points3D.bin read at once
NAME_MAX = 4096  # bytes of an image name, at most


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
        self.images_path = self.folder / "images.bin"
        self.images: dict[str, ImageEntry] = {}
        self._ids = self._xyz = None
        try:
            with open(self.images_path, "rb") as f:
                self._scan_images(f, self.images_path.stat().st_size)
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            raise SfmInputError(f"cannot read {self.images_path}: {e} (not a COLMAP binary model, or cut "
                                "short)") from None

    def _scan_images(self, f, size: int) -> None:
        if size == 0:
            return
        (count,) = struct.unpack("<Q", f.read(8))
        off = 8
        for _ in range(count):
            f.seek(off)
            head = f.read(IMAGE_HEAD.size + NAME_MAX + 8)
            iid, *pose, cid = IMAGE_HEAD.unpack_from(head, 0)
            end = head.index(b"\0", IMAGE_HEAD.size)
            name = head[IMAGE_HEAD.size:end].decode()
            (n,) = struct.unpack_from("<Q", head, end + 1)
            off += end + 1 + 8
            self.images[name] = ImageEntry(int(iid), int(cid), tuple(pose[:4]), tuple(pose[4:]), off, int(n))
            off += POINT2D.itemsize * n
        if off != size:
            raise ValueError(f"{size - off} bytes left after {count} images")

    def names(self) -> list[str]:
        """The registered images' names, in image-id order."""
        return [n for n, _ in sorted(self.images.items(), key=lambda kv: kv[1].image_id)]

    def points2D(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(xy [M, 2] float64 in COLMAP's pixel convention, point3D ids [M] int64, -1 for none) of an image."""
        e = self.images[name]
        p = np.fromfile(self.images_path, POINT2D, e.num_points2D, offset=e.offset)
        if len(p) != e.num_points2D:
            raise SfmInputError(f"{self.images_path} is cut short in the keypoints of {name}")
        return np.stack([p["x"], p["y"]], -1), p["point3D_id"].astype(np.int64)

    def _read_points(self) -> None:
        path = self.folder / "points3D.bin"
        with open(path, "rb") as f:
            head = f.read(8)
            count = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
            ids = np.empty(count, np.int64)
            xyz = np.empty((count, 3), np.float64)
            k, buf, length = 0, b"", struct.Struct("<Q")
            while k < count:  # a chunk of the file at a time; a record cut by the chunk's end waits for the next
                more = f.read(READ_CHUNK)
                if not more:
                    raise SfmInputError(f"{path} is cut short after {k} of {count} 3D points")
                buf += more
                starts, off = [], 0
                while k + len(starts) < count and off + POINT3D.itemsize <= len(buf):
                    n = length.unpack_from(buf, off + POINT3D.fields["length"][1])[0]
                    end = off + POINT3D.itemsize + TRACK_ELEMENT.itemsize * n
                    if end > len(buf):
                        break
                    starts.append(off)
                    off = end
                if starts:  # the fixed fields of the chunk's whole records, gathered at once
                    raw = np.frombuffer(buf, np.uint8)[np.asarray(starts)[:, None] + np.arange(POINT3D.itemsize)]
                    rec = raw.view(POINT3D)[:, 0]
                    ids[k:k + len(starts)] = rec["id"].astype(np.int64)
                    xyz[k:k + len(starts)] = rec["xyz"]
                    k += len(starts)
                buf = buf[off:]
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


__all__ = ["POINT2D", "NO_POINT", "IMAGE_HEAD", "POINT3D", "TRACK_ELEMENT", "ImageEntry", "is_binary_model",
           "BinaryModel"]
