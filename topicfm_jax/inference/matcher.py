"""Matching API: the jitted `match` function (static shapes) and the user-facing `Matcher`.

`match` takes network-ready images ([B, H, W], [H, W] or the reference's [B, 1, H, W], float32
in [0, 1], H and W multiples of 16) and returns a `MatchOutput` pytree with a fixed-size
match buffer (the parity tests use it). `Matcher` takes any image (numpy/jax, uint8/float,
gray/RGB, any size), resizes it by the preset rule, pads it to a size bucket with masks, runs
`network_fn` (AOT-compiled once per (config, batch, bucket0, bucket1): `compiled_network`), and
returns keypoints in the original image coordinates. `export.py` serialises the same function.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from topicfm_jax.config import COARSE_STRIDE, NETWORK_MULTIPLE, LossConfig, ModelConfig, ResizeConfig, preset
from topicfm_jax.geometry import CHECK_MODELS, CHECK_PX, check_matches
from topicfm_jax.models.topicfm import TopicFM, init_variables
from topicfm_jax.utils.chunks import execution_settings, from_chunks, to_chunks
from topicfm_jax.utils.images import (
    INPUT_RANGES,
    InputError,
    InputWarning,
    input_scale,
    resize_image,
    resize_shape,
    to_gray_float,
)

MIN_SIZE = 64  # smallest side (after resize) that leaves cells inside the border removal


@struct.dataclass
class MatchOutput:
    """Static-shape result of `match`. M = match-buffer size, slots sorted by confidence.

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


def _valid_hw(mask_c):
    """[B, 2] real (rows, cols) in pixels from a 1/8 mask (padding at the bottom and right)."""
    rows = mask_c.sum(axis=1).max(axis=-1)
    cols = mask_c.sum(axis=2).max(axis=-1)
    return jnp.stack([rows, cols], axis=-1).astype(jnp.int32) * COARSE_STRIDE


def _forward_pass(variables, cfg: ModelConfig, image0, image1, mask0, mask1, intermediates: bool,
                  mask_backbone: bool):
    """One pass of the network over a batch, unjitted (see `_forward`)."""
    vhw0 = vhw1 = None
    if mask_backbone and mask0 is not None:
        vhw0, vhw1 = _valid_hw(mask0), _valid_hw(mask1)
    out = TopicFM(cfg).apply(variables, image0, image1, mask0, mask1, None, vhw0, vhw1, intermediates)
    h0, w0 = out["feat_c0"].shape[1:3]
    h1, w1 = out["feat_c1"].shape[1:3]
    b = image0.shape[0]
    k = cfg.coarse.n_samples
    res = MatchOutput(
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
    n, B = pairs_per_pass(cfg), image0.shape[0]
    if n <= 0 or B <= n:
        return _forward_pass(variables, cfg, image0, image1, mask0, mask1, intermediates, mask_backbone)

    def one(xs):
        return _forward_pass(variables, cfg, *xs, intermediates, mask_backbone)

    parts = jax.tree.map(lambda a: to_chunks(a, n, mode="edge"), (image0, image1, mask0, mask1))
    return jax.tree.map(lambda a: from_chunks(a, B), jax.lax.map(one, parts))


_match_core = jax.jit(_forward, static_argnames=("cfg", "intermediates", "mask_backbone"))


def match(variables, cfg: ModelConfig, image0, image1, mask0=None, mask1=None, return_intermediates=False,
          mask_backbone: bool = False):
    """Match network-ready images. Jit-compiled once per (cfg, shapes).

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
    res, out = _match_core(variables, cfg, im0, im1, m0, m1, bool(return_intermediates), bool(mask_backbone))
    if not return_intermediates:
        return res
    from topicfm_jax.reference.intermediates import reference_intermediates

    return res, reference_intermediates(out)


# --------------------------------------------------------------------------------------------
# The network for one size bucket: pure function, AOT compile cache
# --------------------------------------------------------------------------------------------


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


def _avals_key(variables) -> tuple:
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
    key = (cfg, int(batch), shape0, shape1, avals_key if avals_key is not None else _avals_key(variables))
    exe = _EXECUTABLES.get(key)
    if exe is not None:
        return exe, 0.0
    t = time.perf_counter()
    exe = jax.jit(network_fn(cfg)).lower(variables, *network_specs(batch, shape0, shape1)).compile()
    _EXECUTABLES[key] = exe
    _COMPILE_SECONDS[key] = time.perf_counter() - t
    return exe, _COMPILE_SECONDS[key]


def compile_count() -> int:
    """Compiled variants so far: `match`'s jit cache plus the Matcher's per-bucket executables."""
    return _match_core._cache_size() + len(_EXECUTABLES)


def clear_compile_cache() -> None:
    _EXECUTABLES.clear()
    _COMPILE_SECONDS.clear()
    _match_core.clear_cache()


# --------------------------------------------------------------------------------------------
# User-facing matcher
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """Matches of one pair, in the ORIGINAL image coordinates. N valid matches.

    keypoints0, keypoints1 [N, 2] (x, y) float32; confidence [N] descending; topic_map0/1 [h, w]
    int32 (hard topic per 8x8 cell of the RESIZED image, padding cropped: h = H_resized / 8);
    covisible_topics [K_co] int32 and covisible_probs [K_co] (descending); scale0/1 (sx, sy)
    from the resized image to the original (x_orig = x_resized * sx).

    Geometric check (`Matcher(..., ransac="F"|"H")` or `result.checked(...)`; None when none ran):
    inliers [N] bool; ransac "F" | "H"; ransac_px, the threshold used (original pixels);
    ransac_model, the [3, 3] F or H found (None when too few matches or no model: all outliers).
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    confidence: np.ndarray
    topic_map0: np.ndarray
    topic_map1: np.ndarray
    covisible_topics: np.ndarray
    covisible_probs: np.ndarray
    scale0: tuple[float, float]
    scale1: tuple[float, float]
    inliers: np.ndarray | None = None
    ransac: str | None = None
    ransac_px: float | None = None
    ransac_model: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.confidence)

    @property
    def num_inliers(self) -> int | None:
        """Matches that pass the geometric check (None when no check ran)."""
        return None if self.inliers is None else int(self.inliers.sum())

    def checked(self, ransac: str | None = "F", ransac_px: float | None = None) -> MatchResult:
        """This result with a geometric check (see `ransac_check`); ransac None / "none" removes it."""
        kind = ransac_check(ransac)
        if kind is None:
            return dataclasses.replace(self, inliers=None, ransac=None, ransac_px=None, ransac_model=None)
        if ransac_px is not None and not float(ransac_px) > 0:
            raise InputError(f"ransac_px must be > 0 (pixels), got {ransac_px}")
        px = CHECK_PX[kind] if ransac_px is None else float(ransac_px)
        M, inl = check_matches(self.keypoints0, self.keypoints1, kind, px)
        return dataclasses.replace(self, inliers=inl, ransac=kind, ransac_px=px, ransac_model=M)


def ransac_check(ransac: str | None) -> str | None:
    """None / "none" -> None (no check); "F" / "f" -> "F"; "H" / "h" -> "H". Raises InputError otherwise.

    F: fundamental matrix (any rigid scene), H: homography (a plane or a pure rotation); both with
    OpenCV's USAC_MAGSAC, threshold `geometry.CHECK_PX` (F 1.0 px, H 3.0 px in the original images),
    confidence 0.999, at most 10000 iterations, seed 0. Fewer than 8 (F) / 4 (H) matches: all outliers.
    """
    if ransac is None or (isinstance(ransac, str) and ransac.lower() == "none"):
        return None
    if isinstance(ransac, str) and ransac.upper() in CHECK_MODELS:
        return ransac.upper()
    raise InputError(f"ransac must be 'F', 'H', 'none' or None, got {ransac!r}")


def resized_shape(h: int, w: int, rule: ResizeConfig) -> tuple[int, int]:
    """(H, W) after the resize rule, floored to the network multiple (16).

    mode 'longer'/'shorter': that side becomes `size` (never larger with only_downscale); 'none'
    keeps the size. The other side keeps the aspect ratio (rounded), then both are floored to 16.
    """
    return resize_shape(h, w, rule.mode, rule.size, NETWORK_MULTIPLE, rule.only_downscale)


def bucket_shape(h: int, w: int, bucket: int) -> tuple[int, int]:
    """(H, W) rounded up to multiples of `bucket` pixels (the padded, compiled size)."""
    return int(math.ceil(h / bucket) * bucket), int(math.ceil(w / bucket) * bucket)


def prepare_image(image, rule: ResizeConfig, name: str = "image") -> tuple[np.ndarray, tuple[float, float]]:
    """Any image -> (gray float32 [H', W'] resized by `rule` (cv2 INTER_LINEAR), (sx, sy) = (W / W', H / H')).

    Raises InputError when a side is under 16 px, or under MIN_SIZE after resizing.
    """
    g = to_gray_float(image, name)
    h, w = g.shape
    if min(h, w) < NETWORK_MULTIPLE:
        raise InputError(f"{name} is too small: {w}x{h} (WxH); each side of the image must be at least "
                         f"{NETWORK_MULTIPLE} px (use a larger image)")
    nh, nw = resized_shape(h, w, rule)
    if min(nh, nw) < MIN_SIZE:
        how = "no resize" if rule.mode == "none" or rule.size <= 0 else f"{rule.mode} side resized to {rule.size}"
        raise InputError(
            f"{name} is too small: {w}x{h} (WxH) becomes {nw}x{nh} for the network ({how}, floored to "
            f"multiples of {NETWORK_MULTIPLE}); each side must be at least {MIN_SIZE} px there "
            "(use a larger image, or a larger resize size)"
        )
    return resize_image(g, (nh, nw), "linear"), (w / nw, h / nh)


def prepare_variables(cfg: ModelConfig, variables) -> dict:
    """{'params', 'batch_stats'} as float32 device arrays, checked against cfg (InputError names each misfit)."""
    from topicfm_jax.reference.convert import shape_mismatches

    if not isinstance(variables, Mapping) or "params" not in variables:
        raise InputError(f"variables: expected a dict with 'params' and 'batch_stats', got {type(variables).__name__}")
    v = {k: _plain(variables[k]) for k in ("params", "batch_stats") if k in variables}
    bad = shape_mismatches(cfg, v)
    if bad:
        raise InputError(f"variables do not fit the config ({len(bad)} problems): " + "; ".join(bad[:8]))
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), v)


_RANDOM_CACHE: dict[tuple[str, int], dict] = {}  # (preset, seed) -> random variables (immutable arrays)


def _plain(tree):
    """Nested mappings (dict, FrozenDict) -> nested dicts."""
    return {k: _plain(v) for k, v in tree.items()} if isinstance(tree, Mapping) else tree


class Matcher:
    """TopicFM for users: any images in, keypoints in original coordinates out.

    `Matcher(cfg, variables)`, `Matcher.from_checkpoint(dir)`, `Matcher.random(preset)`,
    `Matcher.default()`. Each image is made gray float32, resized by `cfg.resize` (cv2
    INTER_LINEAR, as the reference's loaders) with both sides floored to multiples of 16, then
    padded (bottom/right) to a `bucket`-pixel grid with masks; the backbone ignores the padding,
    so results do not depend on the bucket. One compilation per (batch, bucket0, bucket1), cached.

    threshold: coarse confidence threshold (default: the preset's); max_matches: size of the
    static match buffer per pair (default min(L, S), which holds every mutual nearest neighbour;
    the fine stage runs on every slot, so a smaller buffer is faster but keeps only the best).
    """

    def __init__(self, cfg: ModelConfig, variables, bucket: int = 64, threshold: float | None = None,
                 max_matches: int | None = None):
        if bucket <= 0 or bucket % NETWORK_MULTIPLE:
            raise InputError(f"bucket must be a positive multiple of {NETWORK_MULTIPLE}, got {bucket}")
        match_cfg = cfg.match
        if threshold is not None:
            match_cfg = dataclasses.replace(match_cfg, thr=float(threshold))
        if max_matches is not None:
            match_cfg = dataclasses.replace(match_cfg, max_matches=int(max_matches))
        self.cfg = dataclasses.replace(cfg, match=match_cfg)
        self.variables = prepare_variables(self.cfg, variables)
        self._avals = _avals_key(self.variables)
        self.bucket = bucket
        self.random_weights = False
        self.last_timing: dict[str, float] = {}

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, **kw) -> Matcher:
        """A model directory (config.json + variables/) as `topicfm-jax convert` or train.py write it."""
        from topicfm_jax.checkpoint import load_model

        cfg, variables = load_model(path)
        return cls(cfg, variables, **kw)

    @classmethod
    def random(cls, preset_name: str = "small", seed: int = 0, calibrate_on=None, **kw) -> Matcher:
        """Random weights (matches are meaningless; for tests, timing and plumbing).

        `calibrate_on`: images whose BatchNorm statistics replace the random ones (see
        `calibrate_batch_stats`); random features then vary across the image instead of being one
        shared vector, which gives many confident (still meaningless) matches to test and measure with.
        """
        cfg = preset(preset_name)
        if (preset_name, seed) not in _RANDOM_CACHE:
            _RANDOM_CACHE[(preset_name, seed)] = random_variables(cfg, seed)
        m = cls(cfg, _RANDOM_CACHE[(preset_name, seed)], **kw)
        m.random_weights = True
        return m if calibrate_on is None else m.calibrated(calibrate_on)

    @classmethod
    def default(cls, preset_name: str | None = None, **kw) -> Matcher:
        """The weights shipped inside the package (topicfm_jax/weights/<preset>/).

        Raises checkpoint.CheckpointError (saying how to convert or train weights) when none are installed.
        """
        from topicfm_jax.checkpoint import shipped_weights_dir

        return cls.from_checkpoint(shipped_weights_dir(preset_name), **kw)

    def _with_cfg(self, cfg: ModelConfig) -> Matcher:
        m = object.__new__(Matcher)
        m.__dict__.update(self.__dict__)
        m.cfg, m.last_timing = cfg, {}
        return m

    def with_resize(self, rule: ResizeConfig) -> Matcher:
        """The same weights with another resize rule."""
        return self._with_cfg(dataclasses.replace(self.cfg, resize=rule))

    def calibrated(self, images) -> Matcher:
        """The same params with the BatchNorm statistics of `images` (see `calibrate_batch_stats`)."""
        m = self._with_cfg(self.cfg)
        m.variables = prepare_variables(self.cfg, calibrate_batch_stats(self.cfg, self.variables, images))
        return m

    def with_dtype(self, dtype: str) -> Matcher:
        """The same weights computing in 'float32' or 'bfloat16' (weights stay float32)."""
        return self._with_cfg(dataclasses.replace(self.cfg, compute_dtype=dtype))

    def with_precision(self, policy: str) -> Matcher:
        """The same weights under the precision policy 'exact' or 'fast' (see topicfm_jax/precision.py)."""
        return self._with_cfg(dataclasses.replace(self.cfg, precision=policy))

    # -- matching -------------------------------------------------------------------------
    def prepare(self, image, name: str = "image") -> tuple[np.ndarray, tuple[float, float]]:
        """Any image -> (gray float32 [H', W'] resized by cfg.resize, (sx, sy) back to the original)."""
        return prepare_image(image, self.cfg.resize, name)

    def compile(self, batch: int, shape0: tuple[int, int], shape1: tuple[int, int]) -> float:
        """Compile one bucket ahead of time (padded (H, W) of image0 and image1). Returns seconds (0 if cached)."""
        return compiled_network(self.cfg, self.variables, batch, shape0, shape1, self._avals)[1]

    def match_batch_raw(self, pairs) -> tuple[MatchOutput, list[tuple]]:
        """B pairs -> (host MatchOutput of the padded batch, [(hw0, hw1, scale0, scale1)] per pair).

        The full static buffer (all slots, `valid` mask, network-pixel keypoints, cell ids): for
        measurements. hw = resized (H, W); scale = (sx, sy) back to the original image.
        """
        t0 = time.perf_counter()
        pairs = list(pairs)
        if not pairs:
            raise InputError("match_batch: no pairs")
        tag = (lambda i: "") if len(pairs) == 1 else (lambda i: f"pair {i} ")
        prepped = [(self.prepare(a, f"{tag(i)}image0"), self.prepare(b, f"{tag(i)}image1"))
                   for i, (a, b) in enumerate(pairs)]
        hb0 = _common_bucket([p[0][0].shape for p in prepped], self.bucket)
        hb1 = _common_bucket([p[1][0].shape for p in prepped], self.bucket)
        im0, m0 = _pad_stack([p[0][0] for p in prepped], hb0)
        im1, m1 = _pad_stack([p[1][0] for p in prepped], hb1)
        t1 = time.perf_counter()
        exe, compile_s = compiled_network(self.cfg, self.variables, len(prepped), hb0, hb1, self._avals)
        t2 = time.perf_counter()
        out = jax.device_get(exe(self.variables, im0, im1, m0, m1))
        t3 = time.perf_counter()
        self.last_timing = dict(prepare_s=t1 - t0, compile_s=compile_s, run_s=t3 - t2)
        return out, [(g0.shape, g1.shape, s0, s1) for (g0, s0), (g1, s1) in prepped]

    def match_batch(self, pairs, *, ransac: str | None = None, ransac_px: float | None = None) -> list[MatchResult]:
        """Match B pairs [(image0, image1), ...] in one call, padded to a common bucket.

        Equal, to float tolerance, to matching each pair alone. Times in `self.last_timing`.
        ransac: None / "none" (default: no check, `inliers` None), "F" or "H": a USAC_MAGSAC check per
        pair that fills `inliers` (see `ransac_check`); ransac_px: its threshold in original pixels.
        """
        t0 = time.perf_counter()
        kind = ransac_check(ransac)
        if ransac_px is not None and not float(ransac_px) > 0:
            raise InputError(f"ransac_px must be > 0 (pixels), got {ransac_px}")
        pairs = list(pairs)
        if not pairs:
            return []
        out, info = self.match_batch_raw(pairs)
        results = [_result(out, k, *inf) for k, inf in enumerate(info)]
        if kind is not None:
            t1 = time.perf_counter()
            results = [r.checked(kind, ransac_px) for r in results]
            self.last_timing["ransac_s"] = time.perf_counter() - t1
        self.last_timing["total_s"] = time.perf_counter() - t0
        return results

    def __call__(self, image0, image1, *, ransac: str | None = None, ransac_px: float | None = None) -> MatchResult:
        """Match one pair: numpy or jax images, uint8 or float, gray or RGB, any size.

        ransac "F" | "H" adds the geometric check (`result.inliers`); default None: none.
        """
        return self.match_batch([(image0, image1)], ransac=ransac, ransac_px=ransac_px)[0]


def random_variables(cfg: ModelConfig, seed: int = 0) -> dict:
    """`init_variables(cfg, PRNGKey(seed))` (its compiled initialiser is cached per config)."""
    return init_variables(cfg, jax.random.PRNGKey(seed))


def calibrate_batch_stats(cfg: ModelConfig, variables, images) -> dict:
    """Variables whose BatchNorm running statistics are those of `images` (any images, resized by cfg.resize).

    The images are cropped to their common size (multiples of 16) and run through the backbone in
    training mode twice, from running statistics 0 and 1: with n = m * old + (1 - m) * batch this gives
    the momentum m and the batch statistics exactly, whatever m is. Params are unchanged.
    """
    gs = [prepare_image(im, cfg.resize, f"calibration image {k}")[0] for k, im in enumerate(images)]
    if not gs:
        raise InputError("calibrate_batch_stats: no images")
    h, w = min(g.shape[0] for g in gs), min(g.shape[1] for g in gs)
    x = jnp.asarray(np.stack([g[:h, :w] for g in gs])[..., None])
    v = prepare_variables(cfg, variables)

    @jax.jit
    def run(params, stats, x):  # everything an argument: closed-over arrays would be constant-folded
        _, upd = TopicFM(cfg).apply(dict(params=params, batch_stats=stats), x, x, True,
                                    method=TopicFM.extract, mutable=["batch_stats"])
        return upd["batch_stats"]

    n0 = run(v["params"], jax.tree.map(jnp.zeros_like, v["batch_stats"]), x)
    n1 = run(v["params"], jax.tree.map(jnp.ones_like, v["batch_stats"]), x)
    stats = jax.tree.map(lambda a, b: a / jnp.maximum(1.0 - (b - a), 1e-6), n0, n1)
    return dict(params=v["params"], batch_stats=stats)


def _common_bucket(shapes, bucket: int) -> tuple[int, int]:
    bs = [bucket_shape(h, w, bucket) for h, w in shapes]
    return max(s[0] for s in bs), max(s[1] for s in bs)


def _pad_stack(images: list[np.ndarray], hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[H_k, W_k] images -> ([B, H, W] float32 zero-padded bottom/right, [B, H/8, W/8] bool real cells)."""
    ims = np.zeros((len(images), *hw), np.float32)
    masks = np.zeros((len(images), hw[0] // COARSE_STRIDE, hw[1] // COARSE_STRIDE), bool)
    for k, g in enumerate(images):
        ims[k, : g.shape[0], : g.shape[1]] = g
        masks[k, : g.shape[0] // COARSE_STRIDE, : g.shape[1] // COARSE_STRIDE] = True
    return ims, masks


def _result(out: MatchOutput, k: int, hw0, hw1, s0, s1) -> MatchResult:
    """Pair k of a host MatchOutput -> MatchResult: valid slots only, keypoints scaled to the original."""
    v = np.asarray(out.valid[k], bool)
    h0, w0 = hw0[0] // COARSE_STRIDE, hw0[1] // COARSE_STRIDE
    h1, w1 = hw1[0] // COARSE_STRIDE, hw1[1] // COARSE_STRIDE
    return MatchResult(
        keypoints0=(np.asarray(out.keypoints0[k])[v] * np.asarray(s0, np.float32)).astype(np.float32),
        keypoints1=(np.asarray(out.keypoints1[k])[v] * np.asarray(s1, np.float32)).astype(np.float32),
        confidence=np.asarray(out.confidence[k])[v].astype(np.float32),
        topic_map0=np.asarray(out.topic_map0[k][:h0, :w0], np.int32),
        topic_map1=np.asarray(out.topic_map1[k][:h1, :w1], np.int32),
        covisible_topics=np.asarray(out.covisible_topics[k], np.int32),
        covisible_probs=np.asarray(out.covisible_probs[k], np.float32),
        scale0=(float(s0[0]), float(s0[1])), scale1=(float(s1[0]), float(s1[1])),
    )


__all__ = [
    "MatchOutput", "MatchResult", "Matcher", "match", "InputError",
    "InputWarning", "INPUT_RANGES", "input_scale",
    "network_fn", "network_specs", "network_config", "compiled_network", "compile_count", "clear_compile_cache",
    "to_gray_float", "prepare_image", "resized_shape", "bucket_shape", "prepare_variables",
    "random_variables", "calibrate_batch_stats", "ransac_check",
]
