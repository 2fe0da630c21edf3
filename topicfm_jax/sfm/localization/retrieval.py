"""Which model images a query is matched with, when not every one: `top_k_pairs` picks the most similar model
image by the global descriptor of `sfm.retrieval` (the anchor), then the anchor's most covisible images (most
shared 3D points)."""

from __future__ import annotations

import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.io.model_files import BinaryModel
from topicfm_jax.sfm.localization.queries import Query
from topicfm_jax.sfm.pairs.lists import Pair
from topicfm_jax.sfm.retrieval.descriptors import DEFAULT_KIND, GLOBAL_FEATURES
from topicfm_jax.sfm.retrieval.ranking import centred
from topicfm_jax.sfm.retrieval.retrieve import describe_images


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


def top_k_pairs(matcher, image_dir: Path, queries: list[Query], model, k: int, progress: bool = True,
                work_dir: str | Path | None = None, cache=None, weights: str = "",
                kind: str = DEFAULT_KIND) -> list[Pair]:
    """Each query with k model images: the most similar one by the global descriptor of `sfm.retrieval` (the
    anchor; the same descriptor as `reconstruct --retrieval`, centred on the model images' mean), then the
    anchor's most covisible images (most shared 3D points). Pairs are (model image, query).

    work_dir: descriptors are kept in work_dir/global-feats.h5 (hloc's layout) as they are made, and read from
    it by a rerun (no backbone pass); cache: a `matching.FeatureCache` the extracted features are put in, so
    that the matching that follows finds those it still holds."""
    names = model_image_names(model)
    co = covisibility(model)
    path = Path(work_dir if work_dir is not None else tempfile.mkdtemp()) / GLOBAL_FEATURES
    done, desc = describe_images(matcher, image_dir, names + [q.name for q in queries if q.name not in names], path,
                                 weights, kind, cache, progress)
    by_name = dict(zip(done, desc))
    db_names = [n for n in names if n in by_name]
    mean = np.stack([by_name[n] for n in db_names]).mean(axis=0)
    db = centred(np.stack([by_name[n] for n in db_names]), mean)
    pairs = []
    for q in queries:
        if q.name not in by_name:  # unreadable: the matching reports it
            continue
        others = [i for i, n in enumerate(db_names) if n != q.name]  # a query that is also a model image
        qd = centred(by_name[q.name][None], mean)[0]
        anchor = db_names[others[int(np.argmax(db[others] @ qd))]]
        chosen = [anchor] + [n for n, _ in co[anchor].most_common() if n != anchor]
        chosen += [n for n in names if n not in chosen]  # fewer covisible images than k: by model order
        pairs += [(n, q.name) for n in [n for n in chosen if n != q.name][:k]]
    return pairs


__all__ = ["model_image_names", "covisibility", "top_k_pairs"]
