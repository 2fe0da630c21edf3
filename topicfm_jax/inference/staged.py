"""The network in two stages, for matching many pairs among few images: the backbone once per image,
then the pair stage (TopicFormer, coarse and fine matching) once per pair.

`Matcher.extract(image)` returns `ImageFeatures` (the backbone's coarse and fine maps of the image
padded to its size bucket, kept on the device, with the 1/8 mask of its real cells);
`Matcher.match_features(feats0, feats1)` matches two of them. The result equals `Matcher(image0,
image1)` (same preprocessing, same padding, the backbone masked to the real image in both routes),
at the cost of one backbone pass per image instead of two per pair: an exhaustive N-image scene costs
N backbone passes instead of N (N - 1).

Both stages are pure functions AOT-compiled per (config, batch, bucket shapes, variable avals) and
kept in `network`'s bounded executable cache.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from topicfm_jax.config import COARSE_STRIDE, ModelConfig
from topicfm_jax.inference.network import (
    cached_executable,
    in_passes,
    match_output,
    network_config,
    network_specs,
    pairs_per_pass,
    valid_hw,
)
from topicfm_jax.models.topicfm import TopicFM
from topicfm_jax.utils.images import InputError


@dataclasses.dataclass(frozen=True)
class ImageFeatures:
    """Backbone features of one prepared image (`Matcher.extract`).

    feat_c [1, Hb/8, Wb/8, C] and feat_f [1, Hb/2, Wb/2, Cf] (device arrays, NHWC) of the image padded
    to its bucket (Hb, Wb); mask [Hb/8, Wb/8] bool, True on the cells of the real image; hw the
    resized (H, W) before padding; scale (sx, sy) from the resized image back to the original.
    """

    feat_c: jax.Array
    feat_f: jax.Array
    mask: np.ndarray
    hw: tuple[int, int]
    scale: tuple[float, float]

    @property
    def bucket(self) -> tuple[int, int]:
        """The padded (H, W) the features were computed at."""
        return self.mask.shape[0] * COARSE_STRIDE, self.mask.shape[1] * COARSE_STRIDE

    @property
    def nbytes(self) -> int:
        """Bytes the two feature maps hold (what a feature cache counts)."""
        return int(self.feat_c.nbytes + self.feat_f.nbytes)


def extract_fn(cfg: ModelConfig):
    """-> f(variables, images [B, H, W] float32 in [0, 1], masks [B, H/8, W/8] bool) -> (feat_c, feat_f).

    The backbone of `TopicFM.features`, ignoring the padding outside each mask (as `network_fn`)."""

    def f(variables, images, masks):
        return TopicFM(cfg).apply(variables, images[..., None], valid_hw(masks), method=TopicFM.features)

    return f


def pair_fn(cfg: ModelConfig):
    """-> f(variables, c0, f0, c1, f1, mask0, mask1) -> MatchOutput, the pair stage on backbone features.

    c0/1 [B, h, w, C], f0/1 [B, 4h, 4w, Cf], masks [B, h, w] bool. `pairs_per_pass(cfg)` pairs at a
    time, as `network_fn`."""

    def one(variables, c0, f0, c1, f1, m0, m1):
        out = TopicFM(cfg).apply(variables, c0, f0, c1, f1, m0, m1, None, False, method=TopicFM.match_features)
        return match_output(cfg, out)

    def f(variables, c0, f0, c1, f1, mask0, mask1):
        return in_passes(lambda *xs: one(variables, *xs), (c0, f0, c1, f1, mask0, mask1), pairs_per_pass(cfg))

    return f


def compiled_extract(cfg: ModelConfig, variables, batch: int, bucket, avals_key: tuple):
    """AOT-compiled `extract_fn(cfg)` for `batch` images of one bucket (H, W). -> (executable, compile s)."""
    cfg = network_config(cfg)
    bucket = tuple(int(x) for x in bucket)
    key = ("extract", cfg, int(batch), bucket, avals_key)
    return cached_executable(key, cfg, extract_fn(cfg), variables,
                             lambda: network_specs(batch, bucket, bucket)[0::2])


def feature_specs(cfg: ModelConfig, variables, batch: int, bucket) -> tuple:
    """Abstract (feat_c, feat_f) of `batch` images of one bucket (for lowering the pair stage)."""
    specs = network_specs(batch, bucket, bucket)
    return jax.eval_shape(extract_fn(network_config(cfg)), variables, specs[0], specs[2])


def compiled_pair_stage(cfg: ModelConfig, variables, batch: int, bucket0, bucket1, avals_key: tuple):
    """AOT-compiled `pair_fn(cfg)` for `batch` pairs of buckets (bucket0, bucket1). -> (executable, compile s)."""
    cfg = network_config(cfg)
    bucket0, bucket1 = tuple(int(x) for x in bucket0), tuple(int(x) for x in bucket1)

    def specs():
        c0, f0 = feature_specs(cfg, variables, batch, bucket0)
        c1, f1 = feature_specs(cfg, variables, batch, bucket1)
        return (c0, f0, c1, f1, *network_specs(batch, bucket0, bucket1)[2:])

    return cached_executable(("pair", cfg, int(batch), bucket0, bucket1, avals_key), cfg, pair_fn(cfg), variables,
                             specs)


def stack_features(feats: list[ImageFeatures], name: str) -> tuple:
    """[ImageFeatures] of one bucket -> (feat_c [B, ...], feat_f [B, ...], masks [B, h, w])."""
    buckets = {f.bucket for f in feats}
    if len(buckets) != 1:
        raise InputError(f"{name}: features of one batch must share a bucket, got {sorted(buckets)}")
    if len(feats) == 1:
        f = feats[0]
        return f.feat_c, f.feat_f, f.mask[None]
    import jax.numpy as jnp

    return (jnp.concatenate([f.feat_c for f in feats]), jnp.concatenate([f.feat_f for f in feats]),
            np.stack([f.mask for f in feats]))


__all__ = ["ImageFeatures", "extract_fn", "pair_fn", "compiled_extract", "compiled_pair_stage", "feature_specs",
           "stack_features"]
