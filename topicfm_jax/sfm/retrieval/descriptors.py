"""Global descriptors of images from TopicFM's own features, one backbone pass each (the matching's).

- "mean": the mean of the L2-normalised coarse features of the image's real cells, L2-normalised [C]: what
  the features look like on average;
- "topics": the image's histogram over TopicFM's topics: each cell's distribution over the learned topic
  tokens (`softmax(f . seed_k)`, the TopicFormer's own topic logits, before the seeds are refined by a pair:
  the same K topics for every image), averaged over the cells, square-rooted (Hellinger) and L2-normalised
  [K]: which kinds of structure the image holds, and how much of each;
- "mean+topics" (the default: benchmarks/retrieval.py measures the three): both, concatenated with weights
  1 and `TOPIC_WEIGHT` and L2-normalised, so that a dot product is a weighted sum of the two similarities.

`DescriptorFile` keeps them in hloc's global-feats.h5 layout (a group per image name, its descriptor under
"global_descriptor"), which hloc's `pairs_from_retrieval` reads; a rerun reads what is there instead of
running the backbone again.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io.settings_file import SettingsFile

KINDS = ("mean", "topics", "mean+topics")
DEFAULT_KIND = "mean+topics"
TOPIC_WEIGHT = 1.0  # the topic histogram's weight beside the mean feature in "mean+topics"
GLOBAL_FEATURES = "global-feats.h5"
DATASET = "global_descriptor"  # hloc's key


def _unit(x: np.ndarray) -> np.ndarray:
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-12)


def topic_tokens(matcher) -> tuple[np.ndarray, bool]:
    """(the learned topic tokens [K, C] of the matcher's TopicFormer, whether its logits are scaled by
    1/sqrt(C): TopicFM+)."""
    seeds = np.asarray(matcher.variables["params"]["loftr_coarse"]["seed_tokens"], np.float32)
    return seeds, matcher.cfg.generation == "plus"


def mean_feature(cells: np.ndarray) -> np.ndarray:
    """cells [N, C] -> [C]: the mean of the L2-normalised cell features, L2-normalised."""
    return _unit(_unit(cells).mean(axis=0))


def topic_histogram(cells: np.ndarray, seeds: np.ndarray, scaled: bool) -> np.ndarray:
    """cells [N, C], seeds [K, C] -> [K]: the mean topic distribution of the cells, square-rooted and
    L2-normalised."""
    logits = cells @ seeds.T
    if scaled:
        logits = logits / np.sqrt(cells.shape[-1])
    logits -= logits.max(axis=-1, keepdims=True)
    p = np.exp(logits)
    p /= p.sum(axis=-1, keepdims=True)
    return _unit(np.sqrt(p.mean(axis=0)))


def global_descriptor(feats, seeds: np.ndarray | None = None, scaled: bool = False,
                      kind: str = DEFAULT_KIND) -> np.ndarray:
    """The descriptor [D] float32 of an image's backbone features (`ImageFeatures`: its real cells only)."""
    if kind not in KINDS:
        raise SfmInputError(f"--descriptor must be one of {', '.join(KINDS)}, got {kind!r}")
    cells = np.asarray(feats.feat_c[0], np.float32)[np.asarray(feats.mask)]
    parts = []
    if kind in ("mean", "mean+topics"):
        parts.append(mean_feature(cells))
    if kind in ("topics", "mean+topics"):
        if seeds is None:
            raise ValueError("the topic histogram needs the matcher's topic tokens (topic_tokens)")
        hist = topic_histogram(cells, seeds, scaled)
        parts.append(TOPIC_WEIGHT * hist if kind == "mean+topics" else hist)
    return _unit(np.concatenate(parts)).astype(np.float32)


class DescriptorFile(SettingsFile):
    """Global descriptors in hloc's global-feats.h5 layout, opened for reading and adding (`with`). A file made
    with other settings (the descriptor kind, the weights, the resize rule) is refused: give another file or
    delete it."""

    what, kind, again = "descriptors", "global-feature", "describe the images again"

    def __init__(self, path: str | Path, kind: str, settings: dict | None = None):
        super().__init__(path, {"descriptor": kind, **(settings or {})})

    def __contains__(self, name: str) -> bool:
        return name in self.file and DATASET in self.file[name]

    def read(self, name: str) -> np.ndarray:
        return self.file[name][DATASET][()]

    def write(self, name: str, desc: np.ndarray) -> None:
        grp = self.file.require_group(name)
        if DATASET in grp:
            del grp[DATASET]
        grp.create_dataset(DATASET, data=np.asarray(desc, np.float32))
        self.file.flush()


def read_global_features(path: str | Path, names: list[str]) -> np.ndarray:
    """[N, D] the descriptors of `names` in a global-feats.h5 file (hloc's layout)."""
    with h5py.File(path, "r") as f:
        missing = [n for n in names if n not in f or DATASET not in f[n]]
        if missing:
            raise SfmInputError(f"{path} has no descriptor of {len(missing)} image(s): {', '.join(missing[:3])}")
        return np.stack([f[n][DATASET][()] for n in names])


__all__ = ["KINDS", "DEFAULT_KIND", "TOPIC_WEIGHT", "GLOBAL_FEATURES", "DATASET", "topic_tokens", "mean_feature",
           "topic_histogram", "global_descriptor", "DescriptorFile", "read_global_features"]
