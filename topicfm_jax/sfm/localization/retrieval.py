"""Which model images a query is matched with, when not every one: `top_k_pairs` picks the most similar model
image by a global descriptor of TopicFM's coarse features (the anchor), then the anchor's most covisible
images (most shared 3D points)."""

from __future__ import annotations

import contextlib
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from topicfm_jax.sfm.io.images import read_gray
from topicfm_jax.sfm.io.model_files import BinaryModel
from topicfm_jax.sfm.localization.queries import Query
from topicfm_jax.sfm.pairs.lists import Pair

DESCRIPTORS_FILE = "descriptors.h5"  # retrieval descriptors of a localize run's work folder (`top_k_pairs`)


def model_image_names(model) -> list[str]:
    """Names of the model's registered images (a pycolmap.Reconstruction or a `model_files.BinaryModel`), in
    image-id order."""
    if isinstance(model, BinaryModel):
        return model.names()
    return [im.name for im in sorted(model.images.values(), key=lambda im: im.image_id) if im.has_pose]


def covisibility(model) -> dict[str, Counter]:
    """{image name: Counter(other image name -> 3D points both see)} over the model's registered images."""
    names = {im.image_id: im.name for im in model.images.values()}
    co: dict[str, Counter] = {n: Counter() for n in model_image_names(model)}
    for p in model.points3D.values():
        ids = sorted({names[e.image_id] for e in p.track.elements})
        for a in ids:
            co[a].update(b for b in ids if b != a)
    return co


def global_descriptor(feats) -> np.ndarray:
    """A retrieval descriptor of an image from its coarse backbone features (`ImageFeatures`): the mean of
    the L2-normalised features of its real cells, L2-normalised [C]."""
    f = np.asarray(feats.feat_c[0], np.float32)[feats.mask]
    f /= np.linalg.norm(f, axis=-1, keepdims=True) + 1e-8
    d = f.mean(axis=0)
    return d / (np.linalg.norm(d) + 1e-8)


def top_k_pairs(matcher, image_dir: Path, queries: list[Query], model, k: int, progress: bool = True,
                work_dir: str | Path | None = None, cache=None) -> list[Pair]:
    """Each query with k model images: the most similar one by `global_descriptor` (the anchor), then the
    anchor's most covisible images (most shared 3D points). Pairs are (model image, query).

    work_dir: descriptors are kept in work_dir/DESCRIPTORS_FILE as they are made, and read from it by a
    rerun (no backbone pass); cache: a `matching.FeatureCache` the extracted features are put in, so that
    the matching that follows finds those it still holds."""
    names = model_image_names(model)
    co = covisibility(model)
    desc = {}
    with contextlib.ExitStack() as stack:
        known = None
        if work_dir is not None:
            Path(work_dir).mkdir(parents=True, exist_ok=True)
            known = stack.enter_context(h5py.File(Path(work_dir) / DESCRIPTORS_FILE, "a"))
        bar = tqdm(names + [q.name for q in queries], desc="retrieval", unit="image", disable=not progress)
        for n in bar:
            if known is not None and n in known:
                desc[n] = known[n][()]
                continue
            feats = matcher.extract(read_gray(image_dir, n), n)
            desc[n] = global_descriptor(feats)
            if cache is not None:
                cache.put(n, feats)
            if known is not None:
                known.create_dataset(n, data=desc[n])
                known.flush()
    db = np.stack([desc[n] for n in names])
    pairs = []
    for q in queries:
        others = [k for k, n in enumerate(names) if n != q.name]  # a query that is also a model image
        anchor = names[others[int(np.argmax(db[others] @ desc[q.name]))]]
        chosen = [anchor] + [n for n, _ in co[anchor].most_common() if n != anchor]
        chosen += [n for n in names if n not in chosen]  # fewer covisible images than k: by model order
        pairs += [(n, q.name) for n in [n for n in chosen if n != q.name][:k]]
    return pairs


__all__ = ["DESCRIPTORS_FILE", "model_image_names", "covisibility", "global_descriptor", "top_k_pairs"]
