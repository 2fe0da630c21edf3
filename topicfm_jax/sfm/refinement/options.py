"""What the track refinement does (`RefineOptions`), its modes and its defaults: one place for each.

Pixels are those of the image as it was matched (after the protocol's resize), so that the settings mean the
same at every matching size.
"""

from __future__ import annotations

import dataclasses

from topicfm_jax.sfm.errors import SfmInputError

MODES = ("none", "ka", "ka+ba", "ba", "ka+wba", "wba", "rba")
FEATURES = ("fine", "image")
UNCERTAIN = ("stay", "leave")  # what an observation with an uncertain aligned position does
DEFAULT_MODE = "rba"  # chosen leave-one-scene-out over the three dev scenes (docs/sfm-design.md)
DEFAULT_QUERY_MODE = "none"  # localize: "ka" lost at Herz-Jesu-P8's median position (docs/sfm-design.md)
DEFAULT_BOUND_PX = 4.0  # the fine window's reach: radius 2 fine pixels x stride 2
DEFAULT_MAX_COST = None  # 2 - 2 cos between an aligned observation and its target: no limit
DEFAULT_MAX_SIGMA_PX = 0.3  # standard error of an aligned position (docs/sfm.md: why 0.3)
DEFAULT_UNCERTAIN = "leave"
DEFAULT_ITERATIONS = 15
DEFAULT_CACHE_MB = 2048
DEFAULT_SIGMA_FLOOR_PX = 0.2  # the weighted bundle adjustment: a position this certain weighs 1/2
DEFAULT_LOSS = "cauchy"
DEFAULT_LOSS_SCALE_PX = 0.5  # px where the robust loss starts to discount (leave-one-scene-out: docs/sfm-design.md)


@dataclasses.dataclass(frozen=True)
class RefineOptions:
    """What `refine_keypoints` does (see the module doc).

    mode: "none" (nothing), "ka" (keypoint adjustment before mapping), "ka+ba" (and, after mapping, a
    second adjustment on the model's tracks with COLMAP's bundle adjustment: `model_adjustment`), "ba" (only
    the step after mapping: the mapper sees the keypoints as merged), "ka+wba" / "wba" (the same with the
    weighted, robust bundle adjustment of `bundle`, every observation kept), "rba" (after mapping, that robust
    bundle adjustment alone: no keypoint moves, no dense map);
    features: the dense map; bound_px: the largest move of an observation; max_sigma_px: an aligned
    position with a larger standard error is uncertain (None: no limit); uncertain: what such an
    observation does, "stay" (where it was matched, in its track) or "leave" (its track); max_cost:
    observations whose featuremetric cost ends above it leave their track (None: no limit); iterations:
    Levenberg-Marquardt steps. Pixels are those of the image as it was matched (after the protocol's
    resize), so that the settings mean the same at every matching size.
    """

    mode: str = DEFAULT_MODE
    features: str = "fine"
    bound_px: float = DEFAULT_BOUND_PX
    max_cost: float | None = DEFAULT_MAX_COST
    max_sigma_px: float | None = DEFAULT_MAX_SIGMA_PX
    uncertain: str = DEFAULT_UNCERTAIN
    iterations: int = DEFAULT_ITERATIONS
    sigma_floor_px: float = DEFAULT_SIGMA_FLOOR_PX
    loss: str = DEFAULT_LOSS
    loss_scale_px: float = DEFAULT_LOSS_SCALE_PX

    def __post_init__(self):
        check_options(self)

    @property
    def enabled(self) -> bool:
        return self.mode != "none"

    @property
    def before_mapping(self) -> bool:
        """Whether the scene's keypoints are adjusted before the mapping ("ka", "ka+ba")."""
        return self.mode.startswith("ka")

    @property
    def after_mapping(self) -> bool:
        """Whether the model is bundle-adjusted again after the mapping ("ka+ba", "ba", "ka+wba", "wba", "rba")."""
        return self.mode.endswith("ba")

    @property
    def adjusts_model_keypoints(self) -> bool:
        """Whether the step after mapping first moves the model's observations in the dense maps (not "rba")."""
        return self.after_mapping and self.mode != "rba"

    @property
    def needs_scene(self) -> bool:
        """Whether the scene's keypoints and matches are held in memory (a keypoint adjustment before or after
        mapping); "none" and "rba" stream them."""
        return self.before_mapping or self.adjusts_model_keypoints

    @property
    def keeps_uncertain(self) -> bool:
        """Whether an uncertain observation stays in its track, where it was matched: with uncertain "stay", and
        always in the weighted modes (its weight says how uncertain it is)."""
        return self.uncertain == "stay" or self.weighted

    @property
    def robust(self) -> bool:
        """Whether the bundle adjustment after mapping is `bundle`'s robust one ("ka+wba", "wba", "rba"), not
        COLMAP's on the observations that stay."""
        return self.mode.endswith("wba") or self.mode == "rba"

    @property
    def weighted(self) -> bool:
        """Whether the bundle adjustment after mapping is the weighted, robust one of `bundle` ("wba"), not
        COLMAP's on the observations that stay."""
        return self.mode.endswith("wba")


def check_options(opts: RefineOptions) -> None:
    """SfmInputError naming the flag of the first bad value."""
    if opts.mode not in MODES:
        raise SfmInputError(f"--refine must be one of {', '.join(MODES)}, got {opts.mode!r}")
    if opts.features not in FEATURES:
        raise SfmInputError(f"--refine-features must be one of {', '.join(FEATURES)}, got {opts.features!r}")
    if not opts.bound_px > 0:
        raise SfmInputError(f"--refine-bound must be > 0 px, got {opts.bound_px}")
    if opts.max_cost is not None and not opts.max_cost > 0:
        raise SfmInputError(f"--refine-max-cost must be > 0, got {opts.max_cost}")
    if opts.max_sigma_px is not None and not opts.max_sigma_px > 0:
        raise SfmInputError(f"--refine-max-sigma must be > 0 px, got {opts.max_sigma_px}")
    if opts.uncertain not in UNCERTAIN:
        raise SfmInputError(f"--refine-uncertain must be one of {', '.join(UNCERTAIN)}, got {opts.uncertain!r}")
    if not opts.sigma_floor_px > 0:
        raise SfmInputError(f"--refine-sigma-floor must be > 0 px, got {opts.sigma_floor_px}")
    if opts.loss not in ("l2", "huber", "cauchy"):
        raise SfmInputError(f"--refine-loss must be one of l2, huber, cauchy, got {opts.loss!r}")
    if not opts.loss_scale_px > 0:
        raise SfmInputError(f"--refine-loss-scale must be > 0 px, got {opts.loss_scale_px}")
    if opts.iterations < 1:
        raise SfmInputError(f"refine iterations must be >= 1, got {opts.iterations}")


__all__ = ["MODES", "FEATURES", "UNCERTAIN", "DEFAULT_MODE", "DEFAULT_QUERY_MODE", "DEFAULT_BOUND_PX",
           "DEFAULT_MAX_COST", "DEFAULT_MAX_SIGMA_PX", "DEFAULT_UNCERTAIN", "DEFAULT_ITERATIONS", "DEFAULT_CACHE_MB",
           "DEFAULT_SIGMA_FLOOR_PX", "DEFAULT_LOSS", "DEFAULT_LOSS_SCALE_PX", "RefineOptions", "check_options"]
