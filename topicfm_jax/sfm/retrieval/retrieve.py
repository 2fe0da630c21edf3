"""The retrieval step: global descriptors of a folder's images (one backbone pass each, kept in
global-feats.h5 and shared with the matching through its feature cache) and each image's K most similar
images as the pairs to match (`retrieve`), as hloc's `extract_features` (global) + `pairs_from_retrieval`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.io.images import read_gray
from topicfm_jax.sfm.pairs.lists import Pair
from topicfm_jax.sfm.retrieval.descriptors import (
    DEFAULT_KIND,
    GLOBAL_FEATURES,
    DescriptorFile,
    global_descriptor,
    topic_tokens,
)
from topicfm_jax.sfm.retrieval.ranking import retrieval_pairs
from topicfm_jax.utils.images import ImageReadError, InputError

log = logging.getLogger(__name__)


def descriptor_settings(matcher, weights: str) -> dict:
    """What must agree for stored descriptors to be reused: the weights and the resize rule."""
    import dataclasses

    return {"weights": weights, "resize": json.dumps(dataclasses.asdict(matcher.cfg.resize), sort_keys=True)}


def describe_images(matcher, image_dir: str | Path, names: list[str], path: str | Path, weights: str = "",
                    kind: str = DEFAULT_KIND, cache=None, progress: bool = True) -> tuple[list[str], np.ndarray]:
    """(the names described, their descriptors [N, D]) of the images `names` of `image_dir`: read from `path`
    (global-feats.h5) where there, else one backbone pass each (`Matcher.extract`, the features put into
    `cache`, a `matching.FeatureCache`, for the matching that follows) and added to `path`. An image that
    cannot be read is left out with one warning."""
    seeds, scaled = topic_tokens(matcher)
    done, out = [], []
    with DescriptorFile(path, kind, descriptor_settings(matcher, weights)) as store:
        for n in tqdm(names, desc="descriptors", unit="image", disable=not progress):
            if n in store:
                d = store.read(n)
            else:
                try:
                    feats = matcher.extract(read_gray(Path(image_dir), n), n)
                except (ImageReadError, InputError) as e:
                    log.warning("skip image %s: %s", n, e)
                    continue
                d = global_descriptor(feats, seeds, scaled, kind)
                store.write(n, d)
                if cache is not None:
                    cache.put(n, feats)
            done.append(n)
            out.append(d)
    return done, (np.stack(out) if out else np.zeros((0, 0), np.float32))


def retrieve(matcher, image_dir: str | Path, names: list[str], k: int, path: str | Path, weights: str = "",
             kind: str = DEFAULT_KIND, cache=None, progress: bool = True) -> list[Pair]:
    """The pairs of `reconstruct --retrieval K`: each image with its k most similar others (`ranking`), the
    descriptors in `path` (hloc's global-feats.h5)."""
    if k < 1:
        raise SfmInputError(f"--retrieval must be >= 1, got {k}")
    done, desc = describe_images(matcher, image_dir, names, path, weights, kind, cache, progress)
    if len(done) < 2:
        raise SfmInputError(f"retrieval needs at least 2 readable images in {image_dir}, found {len(done)}")
    pairs = retrieval_pairs(done, desc, k)
    log.info("retrieval: %d images, %d pairs (each image with its %d most similar)", len(done), len(pairs), k)
    return pairs


__all__ = ["GLOBAL_FEATURES", "descriptor_settings", "describe_images", "retrieve"]
