"""The network on network-ready arrays: the jitted `match`, the pure `network_fn`, and its compile cache.

`match` takes network-ready images ([B, H, W], [H, W] or the reference's [B, 1, H, W], float32
in [0, 1], H and W multiples of 16) and returns a `MatchOutput` pytree with a fixed-size match
buffer (the parity tests use it; `return_intermediates=True` adds the reference's intermediates,
see `inference/intermediates.py`). `network_fn(cfg)` is the same network as a pure function of one
size bucket with padding masks; `compiled_network` AOT-compiles it once per (config, batch, bucket0,
bucket1, variable avals) and keeps the most recently used (`BoundedCache`). `Matcher` runs it and
`export.py` serialises it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from topicfm_jax.config import COARSE_STRIDE, NETWORK_MULTIPLE, LossConfig, ModelConfig, ResizeConfig
from topicfm_jax.models.topicfm import TopicFM
from topicfm_jax.utils.chunks import execution_settings, from_chunks, to_chunks
from topicfm_jax.utils.conv_library import compiler_options, resolve_conv_library
from topicfm_jax.utils.images import InputError


@struct.dataclass
class MatchOutput:
    """Static-shape result of `match`. M = match-buffer size, slots sorted by confidence (TopicFM+: by the
    coarse confidence, the reference's order; `Matcher` results are sorted by the final confidence).

    keypoints0/1 [B, M, 2] (x, y) in the network input's pixels; confidence, valid [B, M];
    i_ids, j_ids [B, M] coarse cells; expec_f [B, M, 3]; topic_map0/1 [B, h, w] hard topic per
    coarse cell; covisible_topics, covisible_probs [B, K_co].
    """

    keypoints0: jax.Array
    keypoints1: jax.Array
    confidence: jax.Array
    valid: jax.Array
    i_ids: jax.Array
    j_ids: jax.Array
    expec_f: jax.Array
    topic_map0: jax.Array
    topic_map1: jax.Array
    covisible_topics: jax.Array
    covisible_probs: jax.Array


def _as_nhwc(x, name: str) -> jax.Array:
    x = jnp.asarray(x, jnp.float32)
    if x.ndim == 2:
        x = x[None]
    elif x.ndim == 4:
        if x.shape[1] != 1:
            raise InputError(f"{name}: a 4-D image must be [B, 1, H, W] (gray), got {tuple(x.shape)}")
        x = x[:, 0]
    elif x.ndim != 3:
        raise InputError(f"{name}: expected [H, W], [B, H, W] or [B, 1, H, W], got {tuple(x.shape)}")
    h, w = x.shape[1:]
    if h % NETWORK_MULTIPLE or w % NETWORK_MULTIPLE:
        raise InputError(
            f"{name}: H and W must be multiples of {NETWORK_MULTIPLE} for the FPN, got {h}x{w}; "
            "use Matcher, which resizes and pads any image"
        )
    return x[..., None]


def _as_coarse_mask(m, image, name: str):
    if m is None:
        return None
    m = jnp.asarray(m).astype(bool)
    if m.ndim == 2:
        m = m[None]
    if m.ndim == 4 and m.shape[1] == 1:
        m = m[:, 0]
    h, w = image.shape[1] // COARSE_STRIDE, image.shape[2] // COARSE_STRIDE
    if m.shape[1:] == (image.shape[1], image.shape[2]):  # full resolution: nearest, as [::8, ::8]
        m = m[:, ::COARSE_STRIDE, ::COARSE_STRIDE]
    if m.shape[1:] != (h, w) or m.shape[0] != image.shape[0]:
        raise InputError(
            f"{name}: expected a padding mask [B, {h}, {w}] (1/8) or [B, {image.shape[1]}, {image.shape[2]}], "
            f"got {tuple(m.shape)}"
        )
    return m


def valid_hw(mask_c):
    """[B, 2] real (rows, cols) in pixels from a 1/8 mask (padding at the bottom and right)."""
    rows = mask_c.sum(axis=1).max(axis=-1)
    cols = mask_c.sum(axis=2).max(axis=-1)
    return jnp.stack([rows, cols], axis=-1).astype(jnp.int32) * COARSE_STRIDE


def match_output(cfg: ModelConfig, out: dict) -> MatchOutput:
    """The model's inference dict (`TopicFM.match_features`) -> MatchOutput."""
    h0, w0 = out["feat_c0"].shape[1:3]
    h1, w1 = out["feat_c1"].shape[1:3]
    b = out["feat_c0"].shape[0]
    k = cfg.coarse.n_samples
    return MatchOutput(
        keypoints0=out["mkpts0_f"],
        keypoints1=out["mkpts1_f"],
        confidence=out["mconf"],
        valid=out["valid"],
        i_ids=out["i_ids"],
        j_ids=out["j_ids"],
        expec_f=out["expec_f"],
        topic_map0=out["topic_assign0"].reshape(b, h0, w0),
        topic_map1=out["topic_assign1"].reshape(b, h1, w1),
        covisible_topics=out.get("topk_ids", jnp.zeros((b, k), jnp.int32)),
        covisible_probs=out.get("topk_probs", jnp.zeros((b, k), jnp.float32)),
    )


def _forward_pass(variables, cfg: ModelConfig, image0, image1, mask0, mask1, intermediates: bool,
                  mask_backbone: bool):
    """One pass of the network over a batch, unjitted (see `_forward`)."""
    vhw0 = vhw1 = None
    if mask_backbone and mask0 is not None:
        vhw0, vhw1 = valid_hw(mask0), valid_hw(mask1)
    out = TopicFM(cfg).apply(variables, image0, image1, mask0, mask1, None, vhw0, vhw1, intermediates)
    res = match_output(cfg, out)
    return (res, out) if intermediates else (res, None)


def pairs_per_pass(cfg: ModelConfig) -> int:
    """cfg.pairs_per_pass with None resolved for the running backend (1 on CPU, 0 = all elsewhere)."""
    return execution_settings(cfg)["pairs_per_pass"]


def _forward(variables, cfg: ModelConfig, image0, image1, mask0, mask1, intermediates: bool, mask_backbone: bool):
    """The whole network, unjitted. image0/1 [B, H, W, 1], masks [B, H/8, W/8] bool or None.

    With `pairs_per_pass(cfg)` = n < B the batch goes through n pairs at a time (lax.map; padded
    with copies of the last pair, sliced off after). Pairs are independent, so the outputs are
    those of one pass.
    """
    def one(*xs):
        return _forward_pass(variables, cfg, *xs, intermediates, mask_backbone)

    return in_passes(one, (image0, image1, mask0, mask1), pairs_per_pass(cfg))


def in_passes(fn, args: tuple, n: int):
    """fn(*args) with the leading (batch) axis of every array in `args` taken n items at a time.

    n <= 0 or n >= B: one call. Else lax.map over chunks of n (the last padded with copies of the
    last item, sliced off after). Items must be independent (pairs, images), so the outputs are
    those of one call. None entries of `args` pass through.
    """
    B = jax.tree.leaves(args)[0].shape[0]
    if n <= 0 or B <= n:
        return fn(*args)
    parts = jax.tree.map(lambda a: to_chunks(a, n, mode="edge"), args)
    return jax.tree.map(lambda a: from_chunks(a, B), jax.lax.map(lambda xs: fn(*xs), parts))


_MATCH_CORES: dict = {}  # conv library (utils.conv_library.resolve_conv_library) -> `_forward` jitted with its options


def _match_core(cfg: ModelConfig):
    """`_forward` jitted (cfg and the flags static) with the compile options of cfg's conv library."""
    lib = resolve_conv_library(cfg.backbone.conv_library)
    fn = _MATCH_CORES.get(lib)
    if fn is None:
        fn = _MATCH_CORES[lib] = jax.jit(_forward, static_argnames=("cfg", "intermediates", "mask_backbone"),
                                         compiler_options=compiler_options(lib))
    return fn


def match(variables, cfg: ModelConfig, image0, image1, mask0=None, mask1=None, return_intermediates=False,
          mask_backbone: bool = False):
    """Match network-ready images. Jit-compiled once per (cfg, shapes), the convolutions with cfg's
    library (`utils.conv_library.compiler_options`: Eigen on CPU).

    image0 [B, H0, W0] | [H0, W0] | [B, 1, H0, W0] float32 in [0, 1] (H, W multiples of 16).
    mask0/1: padding masks (True = real), [B, H/8, W/8] or full resolution. The reference applies
    them in the TopicFormer and matching; `mask_backbone=True` also keeps the padding out of the
    backbone, so a padded image gives the features of the image alone.
    Returns MatchOutput, or (MatchOutput, intermediates) with the reference's key names and
    layouts (see `reference_intermediates`).
    """
    im0, im1 = _as_nhwc(image0, "image0"), _as_nhwc(image1, "image1")
    if im0.shape[0] != im1.shape[0]:
        raise InputError(f"image0 and image1 batch sizes differ: {im0.shape[0]} vs {im1.shape[0]}")
    m0, m1 = _as_coarse_mask(mask0, im0, "mask0"), _as_coarse_mask(mask1, im1, "mask1")
    if (m0 is None) != (m1 is None):
        raise InputError("give both mask0 and mask1, or neither")
    res, out = _match_core(cfg)(variables, cfg, im0, im1, m0, m1, bool(return_intermediates), bool(mask_backbone))
    if not return_intermediates:
        return res
    from topicfm_jax.inference.intermediates import reference_intermediates

    return res, reference_intermediates(out)


def network_fn(cfg: ModelConfig):
    """-> f(variables, image0, image1, mask0, mask1) -> MatchOutput, pure and jittable.

    image0 [B, H0, W0], image1 [B, H1, W1] float32 in [0, 1] (H, W multiples of 16); mask0
    [B, H0/8, W0/8], mask1 [B, H1/8, W1/8] bool (True = real, padding at the bottom/right).
    The backbone ignores the padding (`mask_backbone=True`), so a padded image gives the result
    of the image alone. This is what `Matcher` compiles per bucket and `export` serialises.
    """

    def f(variables, image0, image1, mask0, mask1):
        return _forward(variables, cfg, image0[..., None], image1[..., None], mask0, mask1, False, True)[0]

    return f


def network_specs(batch: int, shape0: tuple[int, int], shape1: tuple[int, int]) -> tuple[jax.ShapeDtypeStruct, ...]:
    """Abstract (image0, image1, mask0, mask1) of one bucket, for lowering and export."""
    for name, (h, w) in (("shape0", shape0), ("shape1", shape1)):
        if h % NETWORK_MULTIPLE or w % NETWORK_MULTIPLE or h <= 0 or w <= 0:
            raise InputError(f"{name}: bucket (H, W) must be positive multiples of {NETWORK_MULTIPLE}, got {h}x{w}")
    f32, b = jnp.float32, int(batch)
    return (
        jax.ShapeDtypeStruct((b, *shape0), f32),
        jax.ShapeDtypeStruct((b, *shape1), f32),
        jax.ShapeDtypeStruct((b, shape0[0] // COARSE_STRIDE, shape0[1] // COARSE_STRIDE), jnp.bool_),
        jax.ShapeDtypeStruct((b, shape1[0] // COARSE_STRIDE, shape1[1] // COARSE_STRIDE), jnp.bool_),
    )


def variable_avals(variables) -> tuple:
    """(path, shape, dtype) of every leaf of `variables`: the part of the compile-cache key they give."""
    leaves = jax.tree_util.tree_flatten_with_path(variables)[0]
    return tuple((jax.tree_util.keystr(k), tuple(np.shape(v)), str(jnp.result_type(v))) for k, v in leaves)


class BoundedCache(OrderedDict):
    """A dict that keeps its `limit` most recently used entries (get / set mark an entry used)."""

    def __init__(self, limit: int):
        super().__init__()
        self.limit = int(limit)

    def get(self, key, default=None):
        if key in self:
            self.move_to_end(key)
            return self[key]
        return default

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.limit:
            self.popitem(last=False)


# Compiled buckets kept per process (each holds its own XLA program, tens of MB for the large
# presets): every new aspect ratio compiles one, the least recently used beyond this are dropped.
MAX_COMPILED_BUCKETS = int(os.environ.get("TOPICFM_MAX_COMPILED_BUCKETS", "16"))
_EXECUTABLES: BoundedCache = BoundedCache(MAX_COMPILED_BUCKETS)
_COMPILE_SECONDS: BoundedCache = BoundedCache(MAX_COMPILED_BUCKETS)


def network_config(cfg: ModelConfig) -> ModelConfig:
    """cfg without the parts the network does not use (resize rule, losses): the compile-cache key."""
    return dataclasses.replace(cfg, resize=ResizeConfig("none", 0), loss=LossConfig())


def compiled_network(cfg: ModelConfig, variables, batch: int, shape0, shape1, avals_key: tuple | None = None):
    """AOT-compiled `network_fn(cfg)` for one bucket; cached on (cfg, batch, shape0, shape1, variable avals).

    Returns (executable, seconds spent compiling now: 0.0 on a cache hit).
    """
    shape0, shape1 = tuple(int(x) for x in shape0), tuple(int(x) for x in shape1)
    cfg = network_config(cfg)
    key = (cfg, int(batch), shape0, shape1, avals_key if avals_key is not None else variable_avals(variables))
    return cached_executable(key, cfg, network_fn(cfg), variables, lambda: network_specs(batch, shape0, shape1))


def cached_executable(key: tuple, cfg: ModelConfig, fn, variables, specs):
    """`fn(variables, *specs())` jitted with cfg's compile options and AOT-compiled, kept in the bounded
    executable cache under `key`. Returns (executable, seconds spent compiling now: 0.0 on a cache hit).
    `specs` is called only on a miss (abstract arguments can cost a trace)."""
    exe = _EXECUTABLES.get(key)
    if exe is not None:
        return exe, 0.0
    t = time.perf_counter()
    jitted = jax.jit(fn, compiler_options=compiler_options(cfg.backbone.conv_library))
    exe = jitted.lower(variables, *specs()).compile()
    _EXECUTABLES[key] = exe
    _COMPILE_SECONDS[key] = time.perf_counter() - t
    return exe, _COMPILE_SECONDS[key]


def compile_count() -> int:
    """Compiled variants so far: `match`'s jit cache plus the Matcher's per-bucket executables."""
    return sum(fn._cache_size() for fn in _MATCH_CORES.values()) + len(_EXECUTABLES)


def clear_compile_cache() -> None:
    """Drop every compiled bucket and `match`'s jit cache (the next call compiles again)."""
    _EXECUTABLES.clear()
    _COMPILE_SECONDS.clear()
    for fn in _MATCH_CORES.values():
        fn.clear_cache()


__all__ = [
    "MatchOutput", "match", "match_output", "in_passes", "pairs_per_pass",
    "network_fn", "network_specs", "network_config", "variable_avals",
    "BoundedCache", "MAX_COMPILED_BUCKETS", "compiled_network",
    "cached_executable", "valid_hw", "compile_count", "clear_compile_cache",
]
