"""The raw matches of many pairs in one HDF5 file, written pair by pair so that a rerun skips what is done.

One group per pair (named as hloc names pairs, `hloc_files.names_to_pair`) with `keypoints0`,
`keypoints1` [N, 2] float32 (x, y in pixels of the original images, origin at the centre of the
top-left pixel) and `scores` [N] float32. A group counts as done once its `done` attribute is set,
which happens last, after a flush: a run killed mid-write leaves at most one unfinished group,
which the next run computes again. The file's `settings` attribute (JSON: model, resize, threshold,
...) must equal the run's, so that matches made with other settings are never mixed in.

`keypoints0` and `scores` are stored compressed (gzip level 1 after the byte shuffle, one chunk per
dataset), `keypoints1` as they are: measured on the dev scenes' real matches (`studies/sfm_store.py`),
image0's keypoints (its coarse grid, AAAI-23 TopicFM) shrink 2.5x and the scores 1.5x, image1's refined
keypoints by 8% only; the file is about 37% smaller, for 2-4 ms more a pair to write and 0.3-0.5 ms
to read (a pair takes 0.4-6 s to match on the CPU). Files written without compression read the same.

Shards: `shard_path(folder, i, n)` names shard i of n; `merge_shards` joins complete shards into
the folder's main file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io.hloc_files import names_to_pair
from topicfm_jax.sfm.io.settings_file import SettingsFile

MAIN_FILE = "raw_matches.h5"
COMPRESSED = ("keypoints0", "scores")  # gzip 1 + shuffle (module doc); keypoints1 stays contiguous
COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


def write_dataset(group, name: str, data: np.ndarray, compress: bool):
    """One dataset of `group`: compressed in one chunk when `compress` and not empty, else contiguous."""
    if compress and data.size:
        return group.create_dataset(name, data=data, chunks=data.shape, **COMPRESSION)
    return group.create_dataset(name, data=data)


def shard_path(folder: str | Path, index: int, count: int) -> Path:
    """The raw-match file of shard `index` of `count` in `folder` (the main file when count == 1)."""
    if count == 1:
        return Path(folder) / MAIN_FILE
    return Path(folder) / f"raw_matches.shard-{index}-of-{count}.h5"


def matcher_settings(matcher, weights: str) -> dict:
    """What must agree for stored raw matches to be reused: weights, resize rule, match settings, K_co, the
    precision policy (and, under `fast`, whether the convolutions were bfloat16 GEMMs: a CPU with bf16 units)."""
    from topicfm_jax.precision import uses_bf16

    cfg = matcher.cfg
    out = {"weights": weights, "resize": dataclasses.asdict(cfg.resize), "match": dataclasses.asdict(cfg.match),
           "n_samples": cfg.coarse.n_samples, "compute_dtype": cfg.compute_dtype, "precision": cfg.precision}
    if uses_bf16(cfg, "conv"):  # only then: stores of exact matches keep their settings
        out["bf16_convolutions"] = True
    return out


class MatchStore(SettingsFile):
    """Raw matches of pairs in an HDF5 file (see the module doc). Use as a context manager.

    settings: the run's settings (a JSON-able dict); a file written with other settings is refused
    with a message naming the keys that differ. compress: store new pairs' `COMPRESSED` datasets
    compressed (the default; False writes them contiguous, as files of earlier versions).
    """

    what, kind, again = "matches", "raw-match", "match again"

    def __init__(self, path: str | Path, settings: dict, mode: str = "a", compress: bool = True):
        self.compress = compress  # COMPRESSED datasets of new pairs gzip-compressed (module doc)
        super().__init__(path, settings, mode)

    @staticmethod
    def key(name0: str, name1: str) -> str:
        return names_to_pair(name0, name1)

    def has(self, name0: str, name1: str) -> bool:
        """True when the pair (in either order) is done."""
        for k in (self.key(name0, name1), self.key(name1, name0)):
            if k in self.file and self.file[k].attrs.get("done", False):
                return True
        return False

    def write(self, name0: str, name1: str, keypoints0, keypoints1, scores) -> None:
        """Store one pair's matches (replacing an unfinished group) and flush."""
        k = self.key(name0, name1)
        if k in self.file:
            del self.file[k]
        g = self.file.create_group(k)
        data = {"keypoints0": np.asarray(keypoints0, np.float32).reshape(-1, 2),
                "keypoints1": np.asarray(keypoints1, np.float32).reshape(-1, 2),
                "scores": np.asarray(scores, np.float32).reshape(-1)}
        for name, d in data.items():
            write_dataset(g, name, d, self.compress and name in COMPRESSED)
        g.attrs["names"] = json.dumps([name0, name1])
        self.file.flush()
        g.attrs["done"] = True
        self.file.flush()

    def group(self, name0: str, name1: str) -> tuple[h5py.Group, bool]:
        """(the group of a done pair, whether it is stored as (name1, name0))."""
        for k, rev in ((self.key(name0, name1), False), (self.key(name1, name0), True)):
            if k in self.file and self.file[k].attrs.get("done", False):
                return self.file[k], rev
        raise SfmInputError(f"{self.path}: no matches for the pair ({name0}, {name1})")

    def read(self, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keypoints in name0 [N, 2], keypoints in name1 [N, 2], scores [N]) of a done pair."""
        g, rev = self.group(name0, name1)
        k0, k1, s = (np.asarray(g[d]) for d in ("keypoints0", "keypoints1", "scores"))
        return (k1, k0, s) if rev else (k0, k1, s)

    def read_side(self, name0: str, name1: str, side: int) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints [N, 2] of the pair's image `side` (0: name0, 1: name1), scores [N]) of a done pair:
        what the keypoint merge of one image reads."""
        g, rev = self.group(name0, name1)
        return np.asarray(g[f"keypoints{side ^ int(rev)}"]), np.asarray(g["scores"])

    def pairs(self) -> list[tuple[str, str]]:
        """The done pairs, as (name0, name1), grouped by name0."""
        out = []
        for first in self.file.values():  # a pair's group is first/second (names_to_pair)
            for g in first.values():
                if isinstance(g, h5py.Group) and g.attrs.get("done", False):
                    out.append(tuple(json.loads(g.attrs["names"])))
        return out


def merge_shards(folder: str | Path, count: int | None = None) -> tuple[Path, int]:
    """Join the shard files of `folder` (`raw_matches.shard-I-of-N.h5`) into its `raw_matches.h5`.

    Every shard 0..N-1 must be there, complete (all the pairs `match-pairs` gave it), with the same settings;
    pairs already in the main file are kept.
    Returns (main file, pairs copied). The shard files are left in place (delete them once merged).
    """
    folder = Path(folder)
    found = sorted(folder.glob("raw_matches.shard-*-of-*.h5"))
    counts = {int(p.stem.rsplit("-of-", 1)[1]) for p in found}
    if count is None:
        if len(counts) != 1:
            raise SfmInputError(f"{folder}: expected the shards of one run (raw_matches.shard-I-of-N.h5), found "
                                f"{[p.name for p in found] or 'none'}")
        count = counts.pop()
    missing = [i for i in range(count) if not shard_path(folder, i, count).exists()]
    if missing:
        raise SfmInputError(f"{folder}: shards {missing} of {count} are missing; run them (--shard I/{count}) "
                            "before merging")
    copied, settings = 0, None
    for i in range(count):
        with MatchStore(shard_path(folder, i, count), {}, mode="r") as shard:
            want = json.loads(shard.file.attrs.get("shard", "{}")).get("pairs")
            have = len(shard.pairs())
            if want is not None and have < want:
                raise SfmInputError(f"{shard.path} holds {have} of its {want} pairs; rerun that shard (it continues "
                                    "where it stopped) before merging")
            if settings is None:
                settings = shard.settings
            elif shard.settings != settings:
                raise SfmInputError(f"{shard.path} was made with other settings than shard 0")
            with MatchStore(folder / MAIN_FILE, settings) as main:
                for a, b in shard.pairs():
                    if not main.has(a, b):
                        main.write(a, b, *shard.read(a, b))
                        copied += 1
    return folder / MAIN_FILE, copied


__all__ = ["MAIN_FILE", "COMPRESSED", "COMPRESSION", "write_dataset", "shard_path", "matcher_settings", "MatchStore",
           "merge_shards"]
