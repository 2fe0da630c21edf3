"""hloc's file layout for local features and matches (h5py), so that hloc's triangulation, reconstruction
and localize_sfm read what this package writes, unchanged.

- `features.h5`: one group per image, named by the image's path relative to the image folder (a '/'
  in the name makes nested groups), with `keypoints` [N, 2] float32 (x, y) in pixels of the original
  image, origin at the centre of the top-left pixel (hloc adds 0.5 when it writes COLMAP's
  coordinates), `scores` [N] float32 and `image_size` [2] (width, height).
- `matches.h5`: one group per pair, named `names_to_pair(name0, name1)` (each name with '/' made '-',
  joined by '/'), with `matches0` [N0] int32 (for each keypoint of image0 the index of its match in
  image1, -1 for none) and `matching_scores0` [N0] float32 (0 where there is no match). Both are stored
  compressed (gzip level 1 after the byte shuffle; h5py and hloc read them as any dataset): a pair has as
  many entries as image0 has keypoints, most of them -1 and 0 (measured: `studies/sfm_store.py`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import h5py
import numpy as np

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.utils.whole_files import written_whole

MATCHES_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's group name of a pair: both names with '/' replaced by '-', joined by `separator`."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """The group name older hloc versions wrote ('_' between the names); read as a fallback."""
    return names_to_pair(name0, name1, separator="_")


class WholeH5:
    """An HDF5 file written group by group and put in place whole when the `with` block ends without an
    error (`utils.whole_files`; after an error, or a kill, the target stays as it was). Flushed every
    `flush_every` groups, so that what is written leaves memory as it comes."""

    def __init__(self, path: str | Path, flush_every: int = 256):
        self.path = Path(path)
        self.flush_every = int(flush_every)
        self.count = 0
        self._stack = contextlib.ExitStack()
        self.file = None

    def __enter__(self):
        tmp = self._stack.enter_context(written_whole(self.path))
        self.file = self._stack.enter_context(h5py.File(tmp, "w"))
        return self

    def __exit__(self, *exc):
        return self._stack.__exit__(*exc)

    def written(self) -> None:
        self.count += 1
        if self.count % self.flush_every == 0:
            self.file.flush()


class FeaturesWriter(WholeH5):
    """features.h5 written image by image (`add`), hloc's layout (module doc)."""

    def add(self, name: str, keypoints: np.ndarray, scores: np.ndarray | None = None,
            size: tuple[int, int] | None = None) -> None:
        g = self.file.create_group(name)
        g.create_dataset("keypoints", data=np.asarray(keypoints, np.float32).reshape(-1, 2))
        if scores is not None:
            g.create_dataset("scores", data=np.asarray(scores, np.float32).reshape(-1))
        if size is not None:
            g.create_dataset("image_size", data=np.asarray(size, np.int32))
        self.written()


class MatchesWriter(WholeH5):
    """matches.h5 written pair by pair (`add`), hloc's layout (module doc)."""

    def add(self, name0: str, name1: str, matches: np.ndarray, scores: np.ndarray, num_keypoints0: int) -> None:
        """Index matches [L, 2] into the keypoints of (name0, name1) with their scores [L]; each keypoint of
        name0 has at most one match (the caller makes matches one-to-one)."""
        m = np.asarray(matches, np.int64).reshape(-1, 2)
        m0 = np.full(int(num_keypoints0), -1, np.int32)
        s0 = np.zeros(int(num_keypoints0), np.float32)
        m0[m[:, 0]] = m[:, 1]
        s0[m[:, 0]] = np.asarray(scores, np.float32).reshape(-1)
        g = self.file.create_group(names_to_pair(name0, name1))
        for name, data in (("matches0", m0), ("matching_scores0", s0)):
            if len(data):  # compressed: mostly -1 and 0 (module doc)
                g.create_dataset(name, data=data, chunks=data.shape, **MATCHES_COMPRESSION)
            else:
                g.create_dataset(name, data=data)
        self.written()


class SceneFiles:
    """features.h5 and matches.h5 of a folder written together as the keypoints come out: a sink of
    `keypoint_stream` (`image`, then the pairs of images already given: `pair`); each file whole once the
    `with` block ends (`WholeH5`)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.counts: dict[str, int] = {}
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> SceneFiles:
        self.features = self._stack.enter_context(FeaturesWriter(self.folder / "features.h5"))
        self.matches = self._stack.enter_context(MatchesWriter(self.folder / "matches.h5"))
        return self

    def __exit__(self, *exc):
        return self._stack.__exit__(*exc)

    def image(self, name: str, keypoints: np.ndarray, scores: np.ndarray | None = None,
              size: tuple[int, int] | None = None) -> None:
        self.features.add(name, keypoints, scores, size)
        self.counts[name] = len(keypoints)

    def pair(self, pair: tuple[str, str], matches: np.ndarray, scores: np.ndarray) -> None:
        self.matches.add(pair[0], pair[1], matches, scores, self.counts[pair[0]])


def write_features(path: str | Path, keypoints: dict[str, np.ndarray], scores: dict[str, np.ndarray] | None = None,
                   sizes: dict[str, tuple[int, int]] | None = None) -> Path:
    """features.h5: {name: keypoints [N, 2]} (+ scores [N], image sizes (W, H)); replaces the file once it
    is complete (`utils.whole_files`)."""
    with FeaturesWriter(path) as w:
        for name, kp in keypoints.items():
            w.add(name, kp, None if scores is None else scores[name], None if sizes is None else sizes[name])
    return Path(path)


def read_keypoints(path: str | Path, name: str) -> np.ndarray:
    """keypoints [N, 2] float32 of one image of a features.h5."""
    with h5py.File(path, "r") as f:
        if name not in f:
            raise SfmInputError(f"{path}: no keypoints for image {name!r}")
        return np.asarray(f[name]["keypoints"], np.float32)


def list_images(path: str | Path) -> list[str]:
    """The image names of a features.h5 (groups that hold `keypoints`, nested names joined by '/')."""
    names = []
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, obj: names.append(n.rsplit("/", 1)[0]) if n.endswith("/keypoints") or
                     n == "keypoints" else None)
    return sorted(names)


def write_matches(path: str | Path, matches: dict[tuple[str, str], np.ndarray],
                  scores: dict[tuple[str, str], np.ndarray], num_keypoints: dict[str, int]) -> Path:
    """matches.h5 from index matches {(name0, name1): [L, 2] int} and their scores [L]; replaces the file.

    Each keypoint of image0 has at most one match (the caller makes matches one-to-one). The file is
    replaced once complete (`utils.whole_files`)."""
    with MatchesWriter(path) as w:
        for (a, b), m in matches.items():
            w.add(a, b, m, scores[(a, b)], num_keypoints[a])
    return Path(path)


def find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """(group name, reversed) of a pair in an open matches.h5, as hloc looks it up (both orders, old names)."""
    for key, rev in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
                     (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True)):
        if key in f:
            return key, rev
    raise SfmInputError(f"{f.filename}: no matches for the pair ({name0}, {name1}); was it in the pairs list?")


def read_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(index matches [L, 2] into the keypoints of (name0, name1), scores [L]) of a matches.h5."""
    with h5py.File(path, "r") as f:
        key, rev = find_pair(f, name0, name1)
        m0 = np.asarray(f[key]["matches0"])
        s0 = np.asarray(f[key]["matching_scores0"], np.float32)
    idx = np.flatnonzero(m0 >= 0)
    m = np.stack([idx, m0[idx]], -1)
    return (m[:, ::-1] if rev else m), s0[idx]


__all__ = ["MATCHES_COMPRESSION", "names_to_pair", "names_to_pair_old", "WholeH5", "FeaturesWriter", "MatchesWriter",
           "SceneFiles", "write_features", "read_keypoints", "list_images", "write_matches", "find_pair",
           "read_matches"]
