"""Synthetic homography training pairs from natural photos (numpy / OpenCV, on the host).

Each pair is made from one photo:

- image0 is an axis-aligned crop of the photo (random size and place, the caller's aspect ratio),
  resized to the output size (H, W). It lies wholly inside the photo, so mask0 is all True.
- Each image is rendered from the photo at its own resolution (`render`): an image that shows the
  photo smaller than 1:1 is made from an area-resized copy, so a zoomed-in image1 keeps the photo's
  detail instead of magnifying image0's pixels, and a zoomed-out one does not alias.
- A random homography H_0to1 (rotation, scale, translation and a bounded perturbation of each corner,
  in image0's pixel frame) is drawn, and image1 is the photo warped by H_0to1 @ A, where A maps photo
  pixels to image0 pixels. Hence image1(H_0to1 p) = image0(p) for every image0 pixel p, exactly up
  to interpolation. Image1 may show parts of the photo outside image0's crop; pixels whose source
  lies outside the photo are 0, and mask1 marks the 1/8 cells made only of in-photo pixels.

`SyntheticPairs(...)[index]` is deterministic in (seed, index), so a loader may shard indices across
processes freely. `synthetic_gt(batch)` turns a collated batch into the coarse GT (`CoarseGT`), with
image1 cells outside the photo excluded through mask1.

Pixel coordinates follow OpenCV: pixel (x, y) has its centre at integer (x, y).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import warnings
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..config import COARSE_STRIDE, NETWORK_MULTIPLE
from .augment import PhotometricConfig, photometric_augment

# Photos that ship inside scikit-image (no download). `motorcycle_left/right` are the two views of
# `skimage.data.stereo_motorcycle()`. Names missing from the installed version are skipped.
SKIMAGE_PHOTOS: tuple[str, ...] = (
    "astronaut",
    "camera",
    "coffee",
    "chelsea",
    "rocket",
    "coins",
    "moon",
    "clock",
    "brick",
    "grass",
    "gravel",
    "text",
    "page",
    "motorcycle_left",
    "motorcycle_right",
)
DEFAULT_PHOTOMETRIC = PhotometricConfig()
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


@dataclass(frozen=True)
class HomographyConfig:
    """Ranges of the random geometry. Fractions are of the output width / height."""

    max_rotation_deg: float = 25.0  # rotation about image0's centre, uniform in [-max, max]
    scale_range: tuple[float, float] = (0.8, 1.25)  # zoom of image1 vs image0, log-uniform
    max_translation: float = 0.1  # uniform in [-max, max] * (W, H)
    max_perspective: float = 0.1  # each corner moved by uniform [-max, max] * (W, H), independently
    crop_scale_range: tuple[float, float] = (0.5, 1.0)  # image0's crop / the largest crop of the photo
    min_valid_fraction: float = 0.3  # wanted share of image1 cells from inside the photo
    max_tries: int = 20  # draws of H before keeping the best one
    # share of pairs whose rotation, zoom and perspective are drawn from the default (mild) ranges above
    # instead of the configured ones: wide warps for robustness, mild ones so that near-identity pairs
    # (illumination changes, small viewpoint changes) stay in the mix. 0 draws no extra random number.
    mild_fraction: float = 0.0

    def __post_init__(self):
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must be (low, high) with 0 < low <= high, got {self.scale_range}")
        lo, hi = self.crop_scale_range
        if not 0 < lo <= hi <= 1:
            raise ValueError(
                f"crop_scale_range must satisfy 0 < low <= high <= 1, got {self.crop_scale_range}"
            )
        if not 0 <= self.max_perspective < 0.25:
            raise ValueError(f"max_perspective must lie in [0, 0.25), got {self.max_perspective}")
        if self.max_rotation_deg < 0 or self.max_translation < 0:
            raise ValueError("max_rotation_deg and max_translation must be >= 0")
        if self.max_tries < 1:
            raise ValueError(f"max_tries must be >= 1, got {self.max_tries}")
        if not 0 <= self.mild_fraction <= 1:
            raise ValueError(f"mild_fraction must lie in [0, 1], got {self.mild_fraction}")

    def mild(self) -> HomographyConfig:
        """This config with the default rotation, zoom and perspective ranges (and no further mixing)."""
        d = HomographyConfig
        return dataclasses.replace(self, max_rotation_deg=d.max_rotation_deg, scale_range=d.scale_range,
                                   max_perspective=d.max_perspective, mild_fraction=0.0)

    def draw(self, rng: np.random.Generator) -> HomographyConfig:
        """The ranges of one pair: `mild()` with probability `mild_fraction`, else this config."""
        if self.mild_fraction > 0 and rng.uniform() < self.mild_fraction:
            return self.mild()
        return self


# ---------------------------------------------------------------------------------------------------
# photos


def to_gray_float(image: np.ndarray) -> np.ndarray:
    """Any [H, W], [H, W, 3] or [H, W, 4] image (integer or float) -> [H, W] float32 in [0, 1]."""
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.astype(np.float32)
    elif np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    else:
        a = a.astype(np.float32)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"expected an image [H, W], [H, W, 3] or [H, W, 4], got shape {np.shape(image)}")
    if min(a.shape) < 8:
        raise ValueError(f"image too small to crop from: {a.shape}")
    return np.ascontiguousarray(np.clip(a, 0.0, 1.0))


_SKIMAGE_CACHE: dict[str, np.ndarray | None] = {}


def load_skimage_photo(name: str) -> np.ndarray | None:
    """A photo from `skimage.data` as gray float32, or None if this install lacks it (no download)."""
    if name not in _SKIMAGE_CACHE:
        import skimage.data

        try:
            if name in ("motorcycle_left", "motorcycle_right"):
                left, right, _ = skimage.data.stereo_motorcycle()
                img = left if name == "motorcycle_left" else right
            else:
                img = getattr(skimage.data, name)()
            _SKIMAGE_CACHE[name] = to_gray_float(img)
        except Exception:  # missing attribute, or a file that would need a download
            _SKIMAGE_CACHE[name] = None
    return _SKIMAGE_CACHE[name]


def available_skimage_photos(names: Sequence[str] = SKIMAGE_PHOTOS) -> list[str]:
    """The names among `names` that load offline here."""
    return [n for n in names if load_skimage_photo(n) is not None]


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files under `folder`, recursively, sorted (extensions IMAGE_EXTENSIONS, any case)."""
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder {str(root)!r} does not exist or is not a directory")
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise FileNotFoundError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) found under {str(root)!r}")
    return files


def read_gray(path: str | os.PathLike) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"OpenCV could not read image {str(path)!r}")
    return to_gray_float(img)


# ---------------------------------------------------------------------------------------------------
# geometry


def _convex(quad: np.ndarray) -> bool:
    d = np.roll(quad, -1, 0) - quad
    cross = d[:, 0] * np.roll(d, -1, 0)[:, 1] - d[:, 1] * np.roll(d, -1, 0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def random_homography(rng: np.random.Generator, size: tuple[int, int], cfg: HomographyConfig) -> np.ndarray:
    """A random homography [3, 3] float64 of image0's pixel frame (size = (H, W)), H[2, 2] = 1.

    The image corners are rotated and scaled about the centre, translated, and each moved by a bounded
    random offset; H maps the corners onto the result (a convex quadrilateral).
    """
    h, w = size
    ext = np.array([w, h], np.float64)
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    centre = (ext - 1) / 2
    while True:
        theta = np.deg2rad(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
        s = float(np.exp(rng.uniform(np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1]))))
        t = rng.uniform(-cfg.max_translation, cfg.max_translation, 2) * ext
        jitter = rng.uniform(-cfg.max_perspective, cfg.max_perspective, (4, 2)) * ext
        R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        dst = centre + s * (corners - centre) @ R.T + t + jitter
        if _convex(dst):
            break
    H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
    return H / H[2, 2]


def source_mask(M: np.ndarray, src_hw: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """[H, W] bool: output pixels p whose source M^-1 p lies in [0, w-1] x [0, h-1] of the source, so
    that every tap of the bilinear warp is inside it. M [3, 3] maps source pixels to output pixels."""
    h, w = size
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)], 0).astype(np.float64)
    src = np.linalg.inv(M) @ pts
    z = src[2]
    ok = z > 1e-12
    zs = np.where(ok, z, 1.0)
    sx, sy = src[0] / zs, src[1] / zs
    eps = 1e-6
    ok &= (sx >= -eps) & (sx <= src_hw[1] - 1 + eps) & (sy >= -eps) & (sy <= src_hw[0] - 1 + eps)
    return ok.reshape(h, w)


def cell_mask(mask: np.ndarray, stride: int = COARSE_STRIDE) -> np.ndarray:
    """[H, W] bool -> [H / stride, W / stride] bool: a cell is True when all its pixels are."""
    h, w = mask.shape
    return mask.reshape(h // stride, stride, w // stride, stride).all(axis=(1, 3))


def local_scale(M: np.ndarray, at: np.ndarray) -> float:
    """How many output pixels one source pixel spans (the square root of the Jacobian's area factor)
    where the homography M [3, 3] (source -> output pixels) maps onto the output point `at` [2]."""
    q = np.linalg.inv(M) @ np.array([at[0], at[1], 1.0])
    q = q / q[2]
    w = float(M[2] @ q)
    p = (M @ q) / w
    J = (M[:2, :2] - np.outer(p[:2], M[2, :2])) / w
    return float(np.sqrt(abs(np.linalg.det(J))))


def render(photo: np.ndarray, M: np.ndarray, size: tuple[int, int],
           border: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The photo [h, w] warped by M [3, 3] (photo -> output pixels) into size = (H, W), and, with
    border BORDER_CONSTANT, the [H, W] bool mask of output pixels whose source lies inside the photo
    (outside it the output is 0). With BORDER_REPLICATE the edge pixels fill the outside and the mask
    is None (not computed: it is the costliest step of a pair).

    Where M shrinks the photo (fewer than one output pixel per photo pixel at the output's centre),
    the photo is first resized by that factor with area interpolation, so that the warp itself runs
    near 1:1: no aliasing when zooming out, and all of the photo's detail when zooming in."""
    H, W = size
    g = local_scale(M, np.array([(W - 1) / 2, (H - 1) / 2]))
    if g < 1:
        ph, pw = photo.shape
        ws, hs = max(int(round(pw * g)), 2), max(int(round(ph * g)), 2)
        photo = cv2.resize(photo, (ws, hs), interpolation=cv2.INTER_AREA)
        rx, ry = ws / pw, hs / ph  # cv2.resize: pixel centres x -> (x + 0.5) r - 0.5
        D = np.array([[rx, 0.0, 0.5 * rx - 0.5], [0.0, ry, 0.5 * ry - 0.5], [0.0, 0.0, 1.0]])
        M = M @ np.linalg.inv(D)
    out = cv2.warpPerspective(photo, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=border, borderValue=0.0)
    mask = None
    if border == cv2.BORDER_CONSTANT:
        mask = source_mask(M, photo.shape, size)
        out = np.where(mask, out, 0.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32), mask


# ---------------------------------------------------------------------------------------------------
# the dataset


@dataclass
class _Source:
    arrays: list[np.ndarray] = field(default_factory=list)  # in-memory photos (gray float32)
    files: list[Path] = field(default_factory=list)
    names: list[str] = field(default_factory=list)  # skimage names

    def __len__(self) -> int:
        return len(self.arrays) + len(self.files) + len(self.names)


class SyntheticPairs:
    """Random-access synthetic homography pairs.

    source: None (the photos in `skimage.data` that exist offline, see SKIMAGE_PHOTOS), a folder
        (searched recursively for IMAGE_EXTENSIONS files), or a sequence of images (arrays, any of
        [H, W] / [H, W, 3] / [H, W, 4]) and/or image file paths.
    size: (H, W) of both output images, multiples of 16 (the network's requirement).
    seed: the dataset seed; item `index` is a pure function of (seed, index).
    length: nominal epoch length returned by len().
    geometry: HomographyConfig. photometric: PhotometricConfig, or None for no augmentation
        (applied independently to image0 and image1, after warping).
    cache_size: how many decoded files to keep in memory per instance.

    Item: dict of numpy arrays
        image0, image1: [H, W] float32 in [0, 1]; H_0to1: [3, 3] float32 (image0 px -> image1 px);
        mask0, mask1: [H/8, W/8] bool (True = cell made of in-photo pixels; mask0 is all True).
    """

    def __init__(
        self,
        source=None,
        size: tuple[int, int] = (240, 320),
        seed: int = 0,
        *,
        length: int = 10_000,
        geometry: HomographyConfig = HomographyConfig(),
        photometric: PhotometricConfig | None = DEFAULT_PHOTOMETRIC,
        cache_size: int = 32,
    ):
        h, w = (int(v) for v in size)
        if h <= 0 or w <= 0 or h % NETWORK_MULTIPLE or w % NETWORK_MULTIPLE:
            raise ValueError(f"size must be (H, W) with positive multiples of {NETWORK_MULTIPLE}, got {size}")
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.size = (h, w)
        self.seed = int(seed)
        self.length = int(length)
        self.geometry = geometry
        self.photometric = photometric
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        # photo files that failed to decode while reading items (path -> count); they are skipped
        self.read_failures: Counter[str] = Counter()
        self._src = self._resolve(source)
        self.skipped_files = self._drop_unreadable(self._src)

    @staticmethod
    def _drop_unreadable(src: _Source) -> list[Path]:
        """Check every photo file once (its signature, without decoding it all): unreadable ones are
        reported and left out; none left is an error."""
        bad = [f for f in src.files if not cv2.haveImageReader(str(f))]
        if not bad:
            return []
        src.files = [f for f in src.files if f not in set(bad)]
        names = ", ".join(str(f) for f in bad[:10]) + (f" and {len(bad) - 10} more" if len(bad) > 10 else "")
        if not len(src):
            raise FileNotFoundError(f"none of the photo files can be read as an image: {names}")
        warnings.warn(f"skipping {len(bad)} file(s) that are not readable images: {names}", stacklevel=3)
        return bad

    @staticmethod
    def _resolve(source) -> _Source:
        src = _Source()
        if source is None:
            src.names = available_skimage_photos()
            if not src.names:
                raise RuntimeError(f"none of the scikit-image photos {SKIMAGE_PHOTOS} can be loaded offline")
        elif isinstance(source, str | os.PathLike):
            src.files = list_images(source)
        elif isinstance(source, np.ndarray):
            raise TypeError(
                "source must be a folder, a sequence of images, or None; wrap one array in a list"
            )
        else:
            for k, item in enumerate(source):
                if isinstance(item, str | os.PathLike):
                    if not Path(item).is_file():
                        raise FileNotFoundError(f"source[{k}]: no such image file {str(item)!r}")
                    src.files.append(Path(item))
                else:
                    src.arrays.append(to_gray_float(item))
            if not len(src):
                raise ValueError("source is an empty sequence")
        return src

    @property
    def num_photos(self) -> int:
        return len(self._src)

    def __len__(self) -> int:
        return self.length

    def photo(self, k: int) -> np.ndarray:
        """Photo k of the source as [h, w] float32 (arrays first, then files, then skimage names)."""
        s = self._src
        if k < len(s.arrays):
            return s.arrays[k]
        if k - len(s.arrays) < len(s.files):
            if k in self._cache:
                self._cache.move_to_end(k)
                return self._cache[k]
            img = read_gray(s.files[k - len(s.arrays)])
            self._cache[k] = img
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
            return img
        img = load_skimage_photo(s.names[k - len(s.arrays) - len(s.files)])
        assert img is not None
        return img

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        index = int(index)
        if index < 0:
            index += self.length
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} pairs")
        rng = np.random.default_rng([self.seed, index])
        return self.make_pair(self._readable_photo(int(rng.integers(self.num_photos))), rng)

    def _readable_photo(self, k: int) -> np.ndarray:
        """Photo k, or when it fails to decode (counted in `read_failures`, and skipped from then on)
        the next one that does, so that an item depends only on (seed, index) and the bad files."""
        n = self.num_photos
        for j in range(n):
            kk = (k + j) % n
            f = self._file_of(kk)
            if f is not None and f in self.read_failures:
                continue
            try:
                return self.photo(kk)
            except (OSError, ValueError, cv2.error) as e:
                if f is None:
                    raise
                with self._lock:
                    if f not in self.read_failures:
                        warnings.warn(f"skipping photo {f}: {e}", stacklevel=2)
                    self.read_failures[f] += 1
        raise OSError(f"none of the {n} photos of this source can be read (failures: {dict(self.read_failures)})")

    def _file_of(self, k: int) -> str | None:
        i = k - len(self._src.arrays)
        return str(self._src.files[i]) if 0 <= i < len(self._src.files) else None

    def make_pair(self, photo: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One pair from a gray float32 photo, drawing from `rng` (see the class doc for the output)."""
        H, W = self.size
        cfg = self.geometry.draw(rng)
        # crop of the photo with the output aspect ratio, in the photo's own pixels
        ph, pw = photo.shape
        crop_w = rng.uniform(*cfg.crop_scale_range) * min(pw, ph * W / H)
        crop_w = min(crop_w, pw - 1.0, (ph - 1.0) * W / H)
        crop_h = crop_w * H / W
        x0 = rng.uniform(0.0, pw - 1.0 - crop_w)
        y0 = rng.uniform(0.0, ph - 1.0 - crop_h)
        sx = W / crop_w  # image0 pixel u <-> photo x0 + u / sx, inside [x0, x0 + crop_w)
        A = np.array([[sx, 0.0, -x0 * sx], [0.0, sx, -y0 * sx], [0.0, 0.0, 1.0]])

        best = None
        for _ in range(cfg.max_tries):
            Hm = random_homography(rng, (H, W), cfg)
            frac = float(cell_mask(source_mask(Hm @ A, (ph, pw), (H, W))).mean())
            if best is None or frac > best[0]:
                best = (frac, Hm)
            if frac >= cfg.min_valid_fraction:
                break
        Hm = best[1]
        image0, _ = render(photo, A, (H, W), border=cv2.BORDER_REPLICATE)
        image1, m1 = render(photo, Hm @ A, (H, W), border=cv2.BORDER_CONSTANT)
        c1 = cell_mask(m1)
        if self.photometric is not None:
            image0 = photometric_augment(image0, rng, self.photometric)
            image1 = photometric_augment(image1, rng, self.photometric)
        return {
            "image0": image0,
            "image1": image1,
            "H_0to1": Hm.astype(np.float32),
            "mask0": np.ones((H // COARSE_STRIDE, W // COARSE_STRIDE), bool),
            "mask1": c1,
        }


def collate(items: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack a list of items into a batch: every key gets a leading [B] axis."""
    if not items:
        raise ValueError("collate needs at least one item")
    return {k: np.stack([it[k] for it in items]) for k in items[0]}


def synthetic_gt(batch: dict[str, np.ndarray]):
    """Coarse GT (`supervision.CoarseGT`) of a collated batch, from H_0to1 [B, 3, 3] and the masks
    [B, h, w]; image1 cells that are not wholly from inside the photo get no GT."""
    from topicfm_jax.supervision import homography_gt

    hw0 = tuple(batch["mask0"].shape[1:])
    hw1 = tuple(batch["mask1"].shape[1:])
    return homography_gt(batch["H_0to1"], hw0, hw1, batch["mask0"], batch["mask1"])
