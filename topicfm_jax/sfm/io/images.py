"""The image folder of an SfM run: which files are images, that the images named elsewhere are there, an image
read as the network takes it (gray uint8, upright), and how it is stored (its EXIF orientation: every keypoint
the SfM steps write is in the stored frame, as COLMAP's and hloc's cameras are)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.utils.orientation import ImageFrame, image_frame

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")

def list_images(image_dir: str | Path) -> list[str]:
    """Image files under `image_dir` (recursively; by suffix), as '/'-separated relative names, sorted."""
    root = Path(image_dir)
    if not root.is_dir():
        raise SfmInputError(f"image folder {root} not found")
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise SfmInputError(f"no images in {root} (looked for {', '.join(IMAGE_SUFFIXES)})")
    return names


def check_images_exist(image_dir: Path, names: list[str], what: str) -> None:
    """SfmInputError naming the first missing images of `names` in `image_dir` (`what` says where they come from)."""
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise SfmInputError(f"{len(missing)} image(s) of {what} are not in {image_dir}: "
                            f"{', '.join(missing[:3])}{more}")


def frame_of(image_dir: Path, name: str) -> ImageFrame:
    """How the image `name` of `image_dir` is stored (`utils.orientation.ImageFrame`): the matcher sees it upright
    (`read_gray`), and its keypoints are written in the stored frame, the one COLMAP and hloc use."""
    return image_frame(Path(image_dir) / name)


def read_gray(image_dir: Path, name: str) -> np.ndarray:
    """The image `name` of `image_dir` as gray uint8 [H, W], upright (its EXIF orientation applied:
    utils.images.read_image; ImageReadError if not)."""
    from topicfm_jax.utils.images import read_image

    return read_image(image_dir / name, name, gray=True)



__all__ = ["IMAGE_SUFFIXES", "list_images", "check_images_exist", "frame_of", "read_gray"]
