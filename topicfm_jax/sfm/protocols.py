"""Named settings of the SfM and localization commands (`--protocol NAME`).

- `sfm` (the default): match at the images' own resolution up to a longer side of 1600 px (never
  upscaled; keypoint precision grows with resolution, and COLMAP's SIFT, the usual baseline, extracts
  at up to 3200 px), the model's own K_co and threshold, a 1 px merge radius, and pycolmap's default
  absolute-pose RANSAC threshold (12 px).
- `aachen`: the paper's Aachen Day-Night v1.1 settings (TopicFM, AAAI-23, supplementary "Visual
  Localization Details"): longer side 1200, K_co 6, coarse threshold 0.2, keypoints merged within 2 px
  (after Patch2Pix), RANSAC threshold 25 px.
- `inloc`: the paper's InLoc settings (same section): longer side 1024, K_co 8, threshold 0.1, at most
  2048 matches per pair, RANSAC threshold 48 px; the merge radius is not stated there, 2 px as Aachen.
"""

from __future__ import annotations

import dataclasses

from topicfm_jax.sfm.errors import SfmInputError


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Matching, merging and localization settings. None keeps the model's own value."""

    name: str
    longer_side: int  # resize the longer image side to this (pixels)
    only_downscale: bool  # never upscale a smaller image
    n_samples: int | None  # K_co, covisible topics
    threshold: float | None  # coarse confidence threshold
    max_matches: int | None  # match buffer per pair (the most confident kept)
    merge_radius: float  # px, keypoints closer than this become one (`sfm.keypoints.merge`)
    ransac_px: float  # absolute-pose RANSAC threshold (px)
    source: str


PROTOCOLS: dict[str, Protocol] = {
    "sfm": Protocol("sfm", 1600, True, None, None, None, 1.0, 12.0,
                    "this package's default for reconstruction (see topicfm_jax/sfm/protocols.py)"),
    "aachen": Protocol("aachen", 1200, False, 6, 0.2, None, 2.0, 25.0,
                       "TopicFM (AAAI-23), supplementary, Visual Localization Details (Aachen Day-Night v1.1)"),
    "inloc": Protocol("inloc", 1024, False, 8, 0.1, 2048, 2.0, 48.0,
                      "TopicFM (AAAI-23), supplementary, Visual Localization Details (InLoc)"),
}
DEFAULT_PROTOCOL = "sfm"


def get_protocol(name: str) -> Protocol:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise SfmInputError(f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}") from None


def apply_protocol(matcher, protocol: Protocol, resize: int | None = None):
    """`matcher` with the protocol's resize rule, K_co, threshold and buffer (`resize` overrides the side)."""
    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.inference.matcher import Matcher

    cfg = matcher.cfg
    side = protocol.longer_side if resize is None else int(resize)
    cfg = dataclasses.replace(cfg, resize=ResizeConfig("longer", side, protocol.only_downscale))
    if protocol.n_samples is not None:
        if protocol.n_samples > cfg.coarse.n_topics:
            raise SfmInputError(f"protocol {protocol.name} selects K_co = {protocol.n_samples} covisible topics, but "
                                f"this model has only {cfg.coarse.n_topics} topics")
        cfg = dataclasses.replace(cfg, coarse=dataclasses.replace(cfg.coarse, n_samples=protocol.n_samples))
    m = Matcher(cfg, matcher.variables, bucket=matcher.bucket, threshold=protocol.threshold,
                max_matches=protocol.max_matches)
    m.random_weights = matcher.random_weights
    return m


__all__ = ["Protocol", "PROTOCOLS", "DEFAULT_PROTOCOL", "get_protocol", "apply_protocol"]
