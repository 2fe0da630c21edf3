"""Configuration: frozen dataclasses and named presets.

Every default lives here, once. `preset(name)` returns a `ModelConfig`; `dataclasses.replace`
makes variants. `from_reference_config(d)` reads the reference's lowered yacs `model` dict, of
either generation.

Two generations of the architecture share the modules (`ModelConfig.generation`):
- 'aaai23': TopicFM (AAAI-23, the reference's `aaai23_ver` branch);
- 'plus': TopicFM+ (the reference's `main` branch, models `fast` and `plus`): BatchNorm eps 1e-6,
  a GELU stem, LayerNorms on the backbone outputs, topic logits scaled by 1/sqrt(C), the seeds
  augmenting the features (`feat_aug`) when no topic is sampled, no topic mask in the coarse
  matching, an MLP-mixer fine network with a detector on window 0, both keypoints refined and the
  final confidence = fine x coarse (see shared/parity/v2/README.md).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

COARSE_STRIDE = 8  # coarse map is 1/8 of the input
FINE_STRIDE = 2  # fine map is 1/2 of the input
NETWORK_MULTIPLE = 16  # the FPN needs H and W divisible by 16 (1/16 stage upsampled onto 1/8)


GENERATIONS = ("aaai23", "plus")
# TopicFM+ training-only regularisation (the fixtures run in eval mode and do not pin these): whole seed
# tokens dropped with this rate, and the full-attention weights.
PLUS_SEED_DROPOUT = 0.1
PLUS_ATTENTION_DROPOUT = 0.1


class ConfigError(ValueError):
    """A configuration that cannot describe a valid TopicFM model."""


@dataclass(frozen=True)
class BackboneConfig:
    initial_dim: int = 128
    block_dims: tuple[int, int, int, int] = (128, 192, 256, 384)
    # How the convolutions' kernel gradients are computed in training (topicfm_jax.models.conv):
    # 'gemm' (one GEMM per kernel tap), 'xla' (the library's own), None = by backend, library and
    # shape ('gemm' on CPU where it measured faster; 'xla' elsewhere). Speed only: the gradients
    # agree to float32 rounding.
    conv_weight_grad: Literal["xla", "gemm"] | None = None
    # Which library XLA:CPU runs the convolutions with, set through the jit's compiler options
    # (utils.conv_library.compiler_options): 'eigen' or 'ynn' (YNNPACK, XLA's default); None = 'eigen' on CPU,
    # where it measured 1.2x faster forward and 2.6-3.3x faster kernel gradients. No effect elsewhere.
    conv_library: Literal["eigen", "ynn"] | None = None


@dataclass(frozen=True)
class CoarseConfig:
    d_model: int = 256
    nhead: int = 8
    n_seed_layers: int = 5  # the reference's layer_names, all 'seed'
    n_topics: int = 100
    n_samples: int = 10  # K_co, covisible topics used at inference
    n_topic_transformers: int = 1
    attention: Literal["linear", "full"] = "linear"
    # Training only (TopicFM+; 0 = none): rate of whole seed tokens dropped before the seed layers,
    # and of dropout on the full-attention weights (linear attention has no weights to drop).
    seed_dropout: float = 0.0
    attention_dropout: float = 0.0


@dataclass(frozen=True)
class MatchConfig:
    thr: float = 0.2
    border_rm: int = 2
    # Size of the static match buffer per pair. None: min(L, S), which holds every mutual NN.
    max_matches: int | None = None
    # Inference: run the fine stage only on the leading slots that hold matches (in bucket sizes
    # 256, 512, ..., M; see TopicFM.fine_on_valid). False: always on all M slots (worst case).
    fine_on_valid_only: bool = True
    # Training only (reference names): share of fine slots filled by predicted matches,
    # and the minimum number of ground-truth pads.
    train_coarse_percent: float = 0.2
    train_pad_num_gt_min: int = 200


@dataclass(frozen=True)
class FineConfig:
    window: int = 5
    d_model: int = 128
    nhead: int = 4  # aaai23 only (the fine transformer); TopicFM+'s MLP-mixer has no heads
    attention: Literal["linear", "full"] = "linear"  # aaai23 only
    n_mixer_blocks: int = 2  # plus only: MLP-mixer blocks over the two concatenated windows
    # Slots per pass of the fine transformer at inference (0 = all at once). None = by backend: 128
    # (cache-sized) on CPU, 0 on GPU/TPU (see `chunks.resolve_execution`). Speed only. Training takes
    # its few slots (match.train_coarse_percent of the cells) in one pass on every backend.
    chunk: int | None = None


@dataclass(frozen=True)
class ExecutionConfig:
    """How inference splits the TopicFormer and coarse matching into passes. Speed and memory only:
    results do not depend on it. None = by the backend the network is lowered for
    (`chunks.resolve_execution`): the CPU value in parentheses, one pass (0) on GPU/TPU."""

    token_chunk: int | None = None  # tokens per step of the segmented topic attention (512; 0 = one pass)
    coarse_rows: int | None = None  # similarity rows per block of coarse matching (256; 0 = all rows)
    coarse_col_tile: int | None = None  # most similarity columns per tile (8192; 0 = all columns)
    # the first pass keeps the similarity for the second up to this size, else computes it again (256 MB; 0 = always)
    coarse_keep_bytes: int | None = None


@dataclass(frozen=True)
class ResizeConfig:
    """How `Matcher` resizes user images before matching (the reference's test-time rule)."""

    mode: Literal["none", "longer", "shorter"] = "longer"
    size: int = 640
    only_downscale: bool = False


LOSS_BALANCES = ("match", "pair")  # LossConfig.balance: how the pairs of a batch weigh in the losses


@dataclass(frozen=True)
class LossConfig:
    coarse_weight: float = 1.0
    focal_alpha: float = 0.25
    topic_weight: float = 1.0
    n_negatives: int = 10  # sampled non-matches per positive for the topic loss
    fine_weight: float = 1.0
    # Slots of the fine loss: those whose image0 cell's true point lies within image1's window,
    # ||GT offset||_inf < fine_correct_thr in window radii (both fine types).
    fine_correct_thr: float = 1.0
    elbo_samples: int = 0  # >0: the paper's ELBO variant with that many Monte-Carlo topic samples
    # Fine loss: 'l2_with_std' (AAAI-23: window 1's expectation against the GT offset, weighted by its
    # inverse std) or 'sym_epi' (TopicFM+: symmetric epipolar distance of both refined keypoints under the
    # GT fundamental matrix; homography pairs: symmetric transfer error). None: by generation
    # (`losses.fine_type_of`: aaai23 -> 'l2_with_std', plus -> 'sym_epi').
    fine_type: Literal["l2_with_std", "sym_epi"] | None = None
    # sym_epi: the per-slot error e = sqrt(d0^2 + d1^2) (input pixels) is clamped at this value (two coarse
    # cells: a correct coarse match with a random-weight detector starts near 7 px, and rarely beyond it).
    sym_epi_clamp_px: float = 16.0
    # TopicFM+ training: the detector softmax temperature goes from detector_temperature_start to the
    # test-time 0.1 (`models.fine.DETECTOR_TEMPERATURE`) over detector_temperature_steps optimiser steps,
    # 'linear' or 'exponential' (geometric) in the step, then stays at 0.1. The reference states only the
    # test-time value; the default (start 0.1) keeps it constant in training too.
    detector_temperature_start: float = 0.1
    detector_temperature_steps: int = 0
    detector_temperature_decay: Literal["linear", "exponential"] = "exponential"
    # How the pairs of a batch weigh in the coarse and topic terms (`losses.balanced_mean`): 'match', every
    # GT match the same (the reference: a pair weighs as much as it overlaps), or 'pair', every pair the
    # same (its own mean first), so that low-overlap pairs (strong zoom) are not drowned out by mild ones.
    # The fine term always averages its slots.
    balance: Literal["match", "pair"] = "match"  # one of LOSS_BALANCES

    def __post_init__(self):
        if self.balance not in LOSS_BALANCES:
            raise ConfigError(f"loss.balance must be 'match' (each GT match weighs the same) or 'pair' (each pair "
                              f"weighs the same), got {self.balance!r}")
        if self.fine_type not in (None, "l2_with_std", "sym_epi"):
            raise ConfigError(f"loss.fine_type must be 'l2_with_std', 'sym_epi' or None (by generation), "
                              f"got {self.fine_type!r}")
        if not self.sym_epi_clamp_px > 0:
            raise ConfigError(f"loss.sym_epi_clamp_px must be > 0 (pixels), got {self.sym_epi_clamp_px}")
        if not self.detector_temperature_start > 0:
            raise ConfigError(f"loss.detector_temperature_start must be > 0, got {self.detector_temperature_start}")
        if not isinstance(self.detector_temperature_steps, int) or self.detector_temperature_steps < 0:
            raise ConfigError(f"loss.detector_temperature_steps must be an integer >= 0, "
                              f"got {self.detector_temperature_steps!r}")
        if self.detector_temperature_decay not in ("linear", "exponential"):
            raise ConfigError(f"loss.detector_temperature_decay must be 'linear' or 'exponential', "
                              f"got {self.detector_temperature_decay!r}")


@dataclass(frozen=True)
class ModelConfig:
    # 'aaai23' (TopicFM) or 'plus' (TopicFM+: the `fast` and `plus` models), see the module doc
    generation: Literal["aaai23", "plus"] = "aaai23"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    fine: FineConfig = field(default_factory=FineConfig)
    resize: ResizeConfig = field(default_factory=ResizeConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    # Opt-in fix of the reference quirk that zeroes the features of a selected topic present
    # in one image only. False reproduces the reference exactly.
    fix_zeroed_topic_features: bool = False
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    # Inference: pairs per pass of the whole network (lax.map over the batch). None = auto: 1 on
    # CPU, where bigger batches run memory-bound and cost more per pair; the whole batch at once on
    # other backends. 0 = the whole batch. Speed only: results do not depend on it.
    pairs_per_pass: int | None = None
    # Work split of the inference passes (speed only; None fields = by backend), see ExecutionConfig.
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    # 'exact': every dot and convolution at Precision.HIGHEST, the coarse similarity in float32 (what
    # parity uses, on any backend). 'fast': the backend's default precision (TF32 on recent NVIDIA
    # GPUs), bf16 products with float32 accumulation where measured safe, the similarity in the compute
    # dtype. See topicfm_jax/precision.py.
    precision: Literal["exact", "fast"] = "exact"
    # 'fast' on a CPU: the backbone's convolutions as bfloat16 GEMMs (precision.CPU_BF16_PRODUCTS). None:
    # where the CPU has bf16 units (avx512_bf16 / amx_bf16; TOPICFM_CPU_BF16=0/1 overrides); True / False
    # force it. No effect under 'exact'. See topicfm_jax/precision.py.
    cpu_bf16: bool | None = None

    def __post_init__(self):
        validate(self)

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)

    @property
    def plus(self) -> bool:
        """Whether this is the TopicFM+ architecture (generation 'plus')."""
        return self.generation == "plus"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ModelConfig:
        sub = {
            "backbone": BackboneConfig,
            "coarse": CoarseConfig,
            "match": MatchConfig,
            "fine": FineConfig,
            "resize": ResizeConfig,
            "loss": LossConfig,
            "execution": ExecutionConfig,
        }
        kw = {}
        for k, v in d.items():
            if k in sub:
                cls = sub[k]
                names = {f.name for f in dataclasses.fields(cls)}
                unknown = set(v) - names
                if unknown:
                    raise ConfigError(f"unknown keys in config section '{k}': {sorted(unknown)}")
                v = dict(v)
                if "block_dims" in v:
                    v["block_dims"] = tuple(v["block_dims"])
                if k == "fine" and v.get("chunk") == 128:  # the fixed default before it became backend-aware
                    v["chunk"] = None
                kw[k] = cls(**v)
            else:
                kw[k] = v
        return ModelConfig(**kw)

    @staticmethod
    def from_json(s: str) -> ModelConfig:
        return ModelConfig.from_dict(json.loads(s))


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser, schedule and run settings (reference TopicFM/LoFTR trainer defaults).

    The learning rate is `canonical_lr * batch_size / canonical_bs` unless `lr` is given. The
    schedule warms up linearly from `warmup_ratio * lr` over `warmup_steps`, then multiplies by
    `gamma` at each milestone (in steps). `fine_lr_scale` multiplies the learning rate (and so the
    decoupled weight decay) of the fine stage's own parameters (`training.step.FINE_STAGE`): the
    optimiser is AdamW after a global-norm clip, so loss weights alone do not change their step size.
    """

    batch_size: int = 2
    canonical_lr: float = 1e-2
    canonical_bs: int = 64
    lr: float | None = None
    weight_decay: float = 0.1
    warmup_ratio: float = 0.1
    warmup_steps: int = 1875
    milestones: tuple[int, ...] = (30_000, 60_000, 90_000, 120_000)
    gamma: float = 0.5
    grad_clip: float = 0.5
    fine_lr_scale: float = 1.0
    image_hw: tuple[int, int] = (240, 320)
    seed: int = 0

    @property
    def base_lr(self) -> float:
        return self.lr if self.lr is not None else self.canonical_lr * self.batch_size / self.canonical_bs


def validate(cfg: ModelConfig) -> None:
    b, c, f = cfg.backbone, cfg.coarse, cfg.fine
    if cfg.generation not in GENERATIONS:
        raise ConfigError(f"generation must be one of {GENERATIONS}, got {cfg.generation!r}")
    if len(b.block_dims) != 4:
        raise ConfigError(f"backbone.block_dims must have 4 entries, got {b.block_dims}")
    if c.d_model != b.block_dims[2]:
        raise ConfigError(
            f"coarse.d_model ({c.d_model}) must equal backbone.block_dims[2] ({b.block_dims[2]}), "
            "the channel count of the 1/8 feature map"
        )
    if f.d_model != b.block_dims[0]:
        raise ConfigError(
            f"fine.d_model ({f.d_model}) must equal backbone.block_dims[0] ({b.block_dims[0]}), "
            "the channel count of the 1/2 feature map"
        )
    if c.d_model % c.nhead:
        raise ConfigError(f"coarse.d_model ({c.d_model}) must be divisible by coarse.nhead ({c.nhead})")
    if f.d_model % f.nhead:
        raise ConfigError(f"fine.d_model ({f.d_model}) must be divisible by fine.nhead ({f.nhead})")
    if not 0 <= c.n_samples <= c.n_topics:
        raise ConfigError(f"coarse.n_samples ({c.n_samples}) must lie in [0, n_topics={c.n_topics}]")
    if f.window % 2 != 1:
        raise ConfigError(f"fine.window must be odd, got {f.window}")
    if c.attention not in ("linear", "full") or f.attention not in ("linear", "full"):
        raise ConfigError("attention must be 'linear' or 'full'")
    if cfg.resize.mode not in ("none", "longer", "shorter"):
        raise ConfigError(f"resize.mode must be 'none', 'longer' or 'shorter', got {cfg.resize.mode!r}")
    if b.conv_weight_grad not in (None, "xla", "gemm"):
        raise ConfigError(f"backbone.conv_weight_grad must be 'xla', 'gemm' or None, got {b.conv_weight_grad!r}")
    if b.conv_library not in (None, "eigen", "ynn"):
        raise ConfigError(f"backbone.conv_library must be 'eigen', 'ynn' or None, got {b.conv_library!r}")
    if cfg.compute_dtype not in ("float32", "bfloat16"):
        raise ConfigError(f"compute_dtype must be 'float32' or 'bfloat16', got {cfg.compute_dtype!r}")
    if cfg.precision not in ("exact", "fast"):
        raise ConfigError(f"precision must be 'exact' or 'fast', got {cfg.precision!r}")
    if cfg.cpu_bf16 not in (None, True, False):
        raise ConfigError(f"cpu_bf16 must be None (detect the CPU's bf16 units), True or False, got {cfg.cpu_bf16!r}")
    ex = cfg.execution
    for name, value in (("fine.chunk", f.chunk), ("pairs_per_pass", cfg.pairs_per_pass),
                        *((f"execution.{k}", getattr(ex, k)) for k in ExecutionConfig.__dataclass_fields__)):
        if value is not None and value < 0:
            raise ConfigError(f"{name} must be >= 0 (0 = one pass) or None (by backend), got {value}")
    if cfg.match.max_matches is not None and cfg.match.max_matches < 1:
        raise ConfigError(f"match.max_matches must be >= 1 or None, got {cfg.match.max_matches}")
    for name in ("seed_dropout", "attention_dropout"):
        rate = getattr(c, name)
        if not 0.0 <= rate < 1.0:
            raise ConfigError(f"coarse.{name} must lie in [0, 1), got {rate}")
        if rate and not cfg.plus:
            raise ConfigError(f"coarse.{name} is a TopicFM+ setting (generation 'plus'); the aaai23 model has none")
    if f.n_mixer_blocks < 1:
        raise ConfigError(f"fine.n_mixer_blocks must be >= 1, got {f.n_mixer_blocks}")


def _outdoor() -> ModelConfig:
    return ModelConfig(
        coarse=CoarseConfig(n_samples=10), match=MatchConfig(thr=0.2), resize=ResizeConfig("longer", 1200)
    )


def _indoor() -> ModelConfig:
    return ModelConfig(
        coarse=CoarseConfig(n_samples=5), match=MatchConfig(thr=0.3), resize=ResizeConfig("longer", 640)
    )


def _hpatches() -> ModelConfig:
    return ModelConfig(
        coarse=CoarseConfig(n_samples=7),
        match=MatchConfig(thr=0.2),
        resize=ResizeConfig("shorter", 480, only_downscale=True),
    )


def _small() -> ModelConfig:
    """Tiny model for fast tests (the parity fixture `outdoor_small` dims)."""
    return ModelConfig(
        backbone=BackboneConfig(initial_dim=32, block_dims=(32, 48, 64, 96)),
        coarse=CoarseConfig(d_model=64, nhead=4, n_topics=16, n_samples=4),
        match=MatchConfig(thr=0.2, train_pad_num_gt_min=32),
        fine=FineConfig(d_model=32, nhead=2),
        resize=ResizeConfig("longer", 320),
    )


def _lite() -> ModelConfig:
    """A CPU-trainable variant: same architecture, smaller dims and fewer topics."""
    return ModelConfig(
        backbone=BackboneConfig(initial_dim=64, block_dims=(64, 96, 128, 192)),
        coarse=CoarseConfig(d_model=128, nhead=4, n_topics=32, n_samples=6),
        match=MatchConfig(thr=0.2, train_pad_num_gt_min=64),
        fine=FineConfig(d_model=64, nhead=2),
        resize=ResizeConfig("longer", 640),
    )


def _fast() -> ModelConfig:
    """TopicFM-fast (TopicFM+ repo, `megadepth_test_topicfmfast.py`): full attention with 2 heads, no
    topic sampling (the features cross-attend to the seeds), MegaDepth test settings."""
    return ModelConfig(
        generation="plus",
        coarse=CoarseConfig(nhead=2, attention="full", n_samples=0, n_topic_transformers=1,
                            seed_dropout=PLUS_SEED_DROPOUT, attention_dropout=PLUS_ATTENTION_DROPOUT),
        match=MatchConfig(thr=0.2),
        resize=ResizeConfig("longer", 1200),
    )


def _plus() -> ModelConfig:
    """TopicFM+ (linear attention, 8 heads, 8 sampled topics, 2 topic transformers), MegaDepth test settings."""
    return ModelConfig(
        generation="plus",
        coarse=CoarseConfig(nhead=8, attention="linear", n_samples=8, n_topic_transformers=2,
                            seed_dropout=PLUS_SEED_DROPOUT, attention_dropout=PLUS_ATTENTION_DROPOUT),
        match=MatchConfig(thr=0.2),
        resize=ResizeConfig("longer", 1200),
    )


def _indoor_of(cfg: ModelConfig, n_samples: int | None = None) -> ModelConfig:
    """ScanNet test settings of a MegaDepth preset: 640 px longer side, thr 0.3 (as `indoor`), and
    `n_samples` covisible topics when given."""
    coarse = cfg.coarse if n_samples is None else dataclasses.replace(cfg.coarse, n_samples=n_samples)
    return cfg.replace(coarse=coarse, match=dataclasses.replace(cfg.match, thr=0.3), resize=ResizeConfig("longer", 640))


def _plus_small() -> ModelConfig:
    """Tiny TopicFM+ for fast tests (the parity fixture `v2/plus_small` dims)."""
    return ModelConfig(
        generation="plus",
        backbone=BackboneConfig(initial_dim=32, block_dims=(32, 48, 64, 96)),
        coarse=CoarseConfig(d_model=64, nhead=4, n_topics=16, n_samples=4, n_topic_transformers=2,
                            seed_dropout=PLUS_SEED_DROPOUT, attention_dropout=PLUS_ATTENTION_DROPOUT),
        match=MatchConfig(thr=0.2, train_pad_num_gt_min=32),
        fine=FineConfig(d_model=32, nhead=2),
        resize=ResizeConfig("longer", 320),
    )


PRESETS = {
    "outdoor": _outdoor,
    "indoor": _indoor,
    "hpatches": _hpatches,
    "small": _small,
    "lite": _lite,
    "fast": _fast,
    "fast_indoor": lambda: _indoor_of(_fast()),
    "plus": _plus,
    "plus_indoor": lambda: _indoor_of(_plus(), n_samples=5),
    "plus_small": _plus_small,
}


def preset(name: str) -> ModelConfig:
    """Named preset: TopicFM (AAAI-23) outdoor, indoor, hpatches, small, lite; TopicFM+ fast, fast_indoor,
    plus, plus_indoor (MegaDepth / ScanNet test settings), plus_small (tests)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


def _reference_generation(d: dict[str, Any]) -> str:
    """'plus' for a lowered config of the TopicFM+ branch, else 'aaai23'.

    TopicFM+ configs carry `fine.n_mlp_mixer_blocks` / `fine.n_feats`, and their `loss.fine_type`
    'sym_epi' is what makes the reference build the fine detector; the AAAI-23 branch trains the fine
    stage with 'l2_with_std' (or 'l2').
    """
    fi, loss = d.get("fine", {}), d.get("loss", {})
    mixer = "n_mlp_mixer_blocks" in fi or "n_feats" in fi
    fine_type = loss.get("fine_type")
    if mixer or fine_type == "sym_epi":
        if fine_type is not None and fine_type != "sym_epi":
            raise ConfigError(f"loss.fine_type {fine_type!r} is not supported for a TopicFM+ config (fine.n_mlp_mixer_"
                              "blocks given): only 'sym_epi', with which the reference builds the fine detector "
                              "that its DynamicFineMatching needs")
        return "plus"
    return "aaai23"


def from_reference_config(d: dict[str, Any]) -> ModelConfig:
    """Build a ModelConfig from the reference's lowered yacs `model` dict, of either generation.

    The generation (see the module doc) comes from the config's keys: `fine.n_mlp_mixer_blocks` /
    `fine.n_feats` or `loss.fine_type` 'sym_epi' -> TopicFM+ ('plus'), else AAAI-23. Keys the reference
    ignores in eval (resolution, d_ffn, dsmax_temperature, fine.layer_names, the TopicFM+ fine.nhead and
    fine.attention, the unused `convnext` section, ...) are accepted and ignored. Unsupported values raise
    a ConfigError naming the key. TopicFM+ configs get the training-only dropouts PLUS_SEED_DROPOUT and
    PLUS_ATTENTION_DROPOUT, which the lowered config does not hold.
    """
    if "model_config_lowered" in d:
        d = d["model_config_lowered"]
    try:
        fpn, co, mc, fi = d["fpn"], d["coarse"], d["match_coarse"], d["fine"]
    except KeyError as e:
        raise ConfigError(f"reference config lacks section {e}; expected fpn, coarse, match_coarse, fine") from None
    gen = _reference_generation(d)
    plus = gen == "plus"
    if str(d.get("backbone_type", "FPN")).lower() != "fpn":
        raise ConfigError(f"backbone_type {d['backbone_type']!r} is not supported (only 'FPN')")
    if mc.get("match_type", "dual_softmax") != "dual_softmax":
        raise ConfigError(f"match_coarse.match_type {mc['match_type']!r} is not supported (only 'dual_softmax')")
    if mc.get("num_coarse_matches") is not None:
        raise ConfigError(f"match_coarse.num_coarse_matches={mc['num_coarse_matches']!r} is not supported (only null: "
                          "every mutual nearest neighbour above thr); cap the matches with match.max_matches")
    if d.get("fine_concat_coarse_feat", False):
        raise ConfigError("fine_concat_coarse_feat=True is not supported (the reference default is False)")
    names = list(co.get("layer_names", ["seed"] * 5))
    if any(n != "seed" for n in names):
        raise ConfigError(f"coarse.layer_names must all be 'seed' (got {names}); 'feat' layers are not supported")
    for key, sect in (("coarse.attention", co), ("fine.attention", fi)):
        att = sect.get("attention", "linear")
        if att not in ("linear", "full"):
            raise ConfigError(f"{key} {att!r} is not supported (only 'linear' or 'full')")
    window = int(d.get("fine_window_size", 5))
    if plus and int(fi.get("n_feats", window * window)) != window * window:
        raise ConfigError(f"fine.n_feats ({fi['n_feats']}) must equal fine_window_size**2 ({window * window}): "
                          "the tokens of one window")
    loss = d.get("loss", {})
    dropout = dict(seed_dropout=PLUS_SEED_DROPOUT, attention_dropout=PLUS_ATTENTION_DROPOUT) if plus else {}
    fine_extra = dict(n_mixer_blocks=int(fi.get("n_mlp_mixer_blocks", FineConfig.n_mixer_blocks))) if plus else {}
    return ModelConfig(
        generation=gen,
        backbone=BackboneConfig(
            initial_dim=int(fpn["initial_dim"]), block_dims=tuple(int(x) for x in fpn["block_dims"])
        ),
        coarse=CoarseConfig(
            d_model=int(co["d_model"]),
            nhead=int(co["nhead"]),
            n_seed_layers=len(names),
            n_topics=int(co["n_topics"]),
            n_samples=int(co["n_samples"]),
            n_topic_transformers=int(co.get("n_topic_transformers", 1)),
            attention=co.get("attention", "linear"),
            **dropout,
        ),
        match=MatchConfig(
            thr=float(mc["thr"]),
            border_rm=int(mc["border_rm"]),
            train_coarse_percent=float(mc.get("train_coarse_percent", 0.2)),
            train_pad_num_gt_min=int(mc.get("train_pad_num_gt_min", 200)),
        ),
        fine=FineConfig(
            window=window,
            d_model=int(fi["d_model"]),
            nhead=int(fi["nhead"]),
            attention=fi.get("attention", "linear"),
            **fine_extra,
        ),
        loss=LossConfig(
            coarse_weight=float(loss.get("coarse_weight", 1.0)),
            focal_alpha=float(loss.get("focal_alpha", 0.25)),
            fine_weight=float(loss.get("fine_weight", 1.0)),
            fine_correct_thr=float(loss.get("fine_correct_thr", 1.0)),
        ),
        resize=ResizeConfig("none", 0),
    )
