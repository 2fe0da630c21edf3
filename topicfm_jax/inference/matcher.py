"""The user-facing `Matcher`: any images in, `MatchResult`s in the original image coordinates out.

`Matcher` takes any image (numpy/jax, uint8/float, gray/RGB, any size), prepares it
(`preprocess.prepare_image`: gray, resized by the preset rule), pads the batch to a size bucket
with masks, runs the network AOT-compiled for that bucket (`network.compiled_network`), and
returns keypoints in the original image coordinates, optionally with a geometric check
(`ransac_check`, `MatchResult.checked`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from topicfm_jax.config import COARSE_STRIDE, NETWORK_MULTIPLE, ModelConfig, ResizeConfig, preset
from topicfm_jax.geometry import CHECK_PX, check_matches, ransac_check
from topicfm_jax.inference import scale_search, staged
from topicfm_jax.inference.network import MatchOutput, compiled_network, variable_avals
from topicfm_jax.inference.preprocess import common_bucket, pad_stack, prepare_image
from topicfm_jax.inference.staged import ImageFeatures
from topicfm_jax.inference.variables import calibrate_batch_stats, prepare_variables, preset_random_variables
from topicfm_jax.utils.images import InputError


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """Matches of one pair, in the ORIGINAL image coordinates. N valid matches.

    keypoints0, keypoints1 [N, 2] (x, y) float32; confidence [N] descending (TopicFM+: the final
    confidence fine x coarse, which the network's slots, in the reference's coarse-confidence order, do
    not follow: the matches are sorted by it here, ties kept in slot order; `match_batch_raw` and
    `network.match` keep the reference's order); topic_map0/1 [h, w]
    int32 (hard topic per 8x8 cell of the RESIZED image, padding cropped: h = H_resized / 8);
    covisible_topics [K_co] int32 and covisible_probs [K_co] (descending); scale0/1 (sx, sy)
    from the resized image to the original (x_orig = x_resized * sx).

    Geometric check (`Matcher(..., ransac="F"|"H")` or `result.checked(...)`; None when none ran):
    inliers [N] bool; ransac "F" | "H"; ransac_px, the threshold used (original pixels);
    ransac_model, the [3, 3] F or H found (None when too few matches or no model: all outliers).

    Scale search (`Matcher.match_scales`; None otherwise): scale_factor, the relative factor whose
    matches these are; scale_inliers, {factor: inlier count} of every factor tried, in order.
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
    scale_factor: float | None = None
    scale_inliers: dict[float, int] | None = None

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
        self._avals = variable_avals(self.variables)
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
        m = cls(preset(preset_name), preset_random_variables(preset_name, seed), **kw)
        m.random_weights = True
        return m if calibrate_on is None else m.calibrated(calibrate_on)

    @classmethod
    def default(cls, preset_name: str | None = None, **kw) -> Matcher:
        """The weights shipped inside the package (`topicfm_jax/weights/<preset>/`).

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
        hb0 = common_bucket([p[0][0].shape for p in prepped], self.bucket)
        hb1 = common_bucket([p[1][0].shape for p in prepped], self.bucket)
        im0, m0 = pad_stack([p[0][0] for p in prepped], hb0)
        im1, m1 = pad_stack([p[1][0] for p in prepped], hb1)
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
        results = [_result(out, k, *inf, by_confidence=self.cfg.plus) for k, inf in enumerate(info)]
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

    # -- features once per image, matching per pair (inference.staged) ----------------------
    def extract(self, image, name: str = "image") -> ImageFeatures:
        """Any image -> its backbone features (`staged.ImageFeatures`, on the device), prepared and padded
        as `__call__` does; match two with `match_features`. Times in `self.last_timing`."""
        return self.extract_batch([image], [name])[0]

    def extract_batch(self, images, names=None) -> list[ImageFeatures]:
        """`extract` for several images in one backbone call (padded to their common bucket)."""
        t0 = time.perf_counter()
        images = list(images)
        if not images:
            raise InputError("extract_batch: no images")
        names = names or [f"image {i}" for i in range(len(images))]
        prepped = [self.prepare(im, n) for im, n in zip(images, names)]
        hb = common_bucket([g.shape for g, _ in prepped], self.bucket)
        ims, masks = pad_stack([g for g, _ in prepped], hb)
        t1 = time.perf_counter()
        exe, compile_s = staged.compiled_extract(self.cfg, self.variables, len(prepped), hb, self._avals)
        t2 = time.perf_counter()
        feat_c, feat_f = exe(self.variables, ims, masks)
        jax.block_until_ready(feat_f)
        self.last_timing = dict(prepare_s=t1 - t0, compile_s=compile_s, run_s=time.perf_counter() - t2)
        return [staged.ImageFeatures(feat_c[k:k + 1], feat_f[k:k + 1], masks[k], g.shape, s)
                for k, (g, s) in enumerate(prepped)]

    def match_features(self, feats0: ImageFeatures, feats1: ImageFeatures, **kw) -> MatchResult:
        """Match the features of two images (`extract`): the same result as `self(image0, image1, **kw)`."""
        return self.match_features_batch([(feats0, feats1)], **kw)[0]

    def match_features_batch(self, pairs, *, ransac: str | None = None,
                             ransac_px: float | None = None) -> list[MatchResult]:
        """Match B pairs of features in one call of the pair stage. Every image0 must share one bucket,
        and every image1 another (group pairs by `ImageFeatures.bucket`). ransac as in `match_batch`."""
        t0 = time.perf_counter()
        kind = ransac_check(ransac)
        pairs = list(pairs)
        if not pairs:
            return []
        c0, f0, m0 = staged.stack_features([p[0] for p in pairs], "image0")
        c1, f1, m1 = staged.stack_features([p[1] for p in pairs], "image1")
        exe, compile_s = staged.compiled_pair_stage(self.cfg, self.variables, len(pairs), pairs[0][0].bucket,
                                                    pairs[0][1].bucket, self._avals)
        t1 = time.perf_counter()
        out = jax.device_get(exe(self.variables, c0, f0, c1, f1, m0, m1))
        self.last_timing = dict(compile_s=compile_s, run_s=time.perf_counter() - t1)
        results = [_result(out, k, a.hw, b.hw, a.scale, b.scale, by_confidence=self.cfg.plus)
                   for k, (a, b) in enumerate(pairs)]
        if kind is not None:
            results = [r.checked(kind, ransac_px) for r in results]
        self.last_timing["total_s"] = time.perf_counter() - t0
        return results

    def match_scales(self, image0, image1, factors=scale_search.DEFAULT_FACTORS, *, ransac: str | None = "F",
                     ransac_px: float | None = None) -> MatchResult:
        """Match one pair at several relative scales and keep the one with the most inliers (for pairs
        whose scales differ by 2x or more; see `inference.scale_search`). factors: relative zooms of
        image1 against image0 (default (1, 0.5, 2)); each costs at most one plain match."""
        return scale_search.match_scales(self, image0, image1, factors, ransac=ransac, ransac_px=ransac_px)


def _result(out: MatchOutput, k: int, hw0, hw1, s0, s1, by_confidence: bool = False) -> MatchResult:
    """Pair k of a host MatchOutput -> MatchResult: valid slots only, keypoints scaled to the original.
    by_confidence (TopicFM+): the matches sorted by confidence, descending (a stable sort: ties keep
    their slot order); else in slot order (AAAI-23: the slots already are in confidence order)."""
    v = np.flatnonzero(np.asarray(out.valid[k], bool))
    if by_confidence:
        v = v[np.argsort(-np.asarray(out.confidence[k])[v], kind="stable")]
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


__all__ = ["MatchResult", "Matcher", "ransac_check"]
