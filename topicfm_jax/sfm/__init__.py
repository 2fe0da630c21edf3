"""Structure from motion and visual localization on TopicFM matches (the paper's third application).

The pipeline, one sub-package a step (each step one entry over typed inputs, as hloc has one module a step):

    pairs/         which pairs: lists (exhaustive, sequential, hloc file), the cache order, shards
      -> matching/     every image through the backbone once, the pair stage per pair -> raw_matches.h5
      -> keypoints/    one keypoint set per image (the merge), index matches, tracks
      -> refinement/   (optional) the track refinement in TopicFM's dense features
      -> mapping/      COLMAP database, two-view verification, incremental mapping or triangulation
    localization/  queries against a model: retrieval, 2D-3D matches, absolute pose
    io/            the image folder, hloc's files, binary models read in parts, the top view

At the top: `reconstruct` (steps 1-5 as `topicfm-jax reconstruct`), `summary` (its summary.json),
`protocols` (named settings) and `errors`. The public names below load on first use; pycolmap is an
optional dependency (`pip install 'topicfm-jax[sfm]'`), imported where it is used.

    from topicfm_jax.sfm import reconstruct, SfmOptions, localize_sfm, LocalizePaths, LocalizeOptions
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from topicfm_jax.utils.lazy import lazy_exports

_EXPORTS = {  # public name -> the module it lives in
    "reconstruct": "topicfm_jax.sfm.pipeline",
    "SfmOptions": "topicfm_jax.sfm.pipeline",
    "map_scene": "topicfm_jax.sfm.pipeline",
    "localize_sfm": "topicfm_jax.sfm.localization.localize",
    "LocalizePaths": "topicfm_jax.sfm.localization.localize",
    "LocalizeOptions": "topicfm_jax.sfm.localization.localize",
    "LocalizeResult": "topicfm_jax.sfm.localization.localize",
    "match_pairs": "topicfm_jax.sfm.matching.pair_matching",
    "MatchStore": "topicfm_jax.sfm.matching.store",
    "merge_shards": "topicfm_jax.sfm.matching.store",
    "exhaustive_pairs": "topicfm_jax.sfm.pairs.lists",
    "sequential_pairs": "topicfm_jax.sfm.pairs.lists",
    "read_pairs": "topicfm_jax.sfm.pairs.lists",
    "write_pairs": "topicfm_jax.sfm.pairs.lists",
    "list_images": "topicfm_jax.sfm.io.images",
    "RefineOptions": "topicfm_jax.sfm.refinement.options",
    "MappingOptions": "topicfm_jax.sfm.mapping.build",
    "get_protocol": "topicfm_jax.sfm.protocols",
    "apply_protocol": "topicfm_jax.sfm.protocols",
    "SfmInputError": "topicfm_jax.sfm.errors",
    "MissingExtraError": "topicfm_jax.sfm.errors",
}

__all__ = [  # the keys of _EXPORTS, spelled out for static tools
    "LocalizeOptions", "LocalizePaths", "LocalizeResult", "MappingOptions", "MatchStore", "MissingExtraError",
    "RefineOptions", "SfmInputError", "SfmOptions", "apply_protocol", "exhaustive_pairs", "get_protocol",
    "list_images", "localize_sfm", "map_scene", "match_pairs", "merge_shards", "read_pairs", "reconstruct",
    "sequential_pairs", "write_pairs",
]

if TYPE_CHECKING:  # what static tools see; at run time `__getattr__` imports on first use
    from topicfm_jax.sfm.errors import MissingExtraError, SfmInputError
    from topicfm_jax.sfm.io.images import list_images
    from topicfm_jax.sfm.localization.localize import LocalizeOptions, LocalizePaths, LocalizeResult, localize_sfm
    from topicfm_jax.sfm.mapping.build import MappingOptions
    from topicfm_jax.sfm.matching.pair_matching import match_pairs
    from topicfm_jax.sfm.matching.store import MatchStore, merge_shards
    from topicfm_jax.sfm.pairs.lists import exhaustive_pairs, read_pairs, sequential_pairs, write_pairs
    from topicfm_jax.sfm.pipeline import SfmOptions, map_scene, reconstruct
    from topicfm_jax.sfm.protocols import apply_protocol, get_protocol
    from topicfm_jax.sfm.refinement.options import RefineOptions

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
