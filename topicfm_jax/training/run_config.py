"""Run settings: what a training run does besides the model and the optimiser, as data.

`RunConfig` holds how long the run goes, how often it validates and saves, which data it reads and
how the synthetic pairs are warped and augmented, and what it does at the start and the end
(resume, init, export). Every default is defined here once: train.py's flags take theirs from it.
The model is a `config.ModelConfig`; the optimiser, schedule, global batch, image size and seed are
a `config.TrainConfig`. A run records all three in its `config.json` (`RUN_KEY` holds this one);
runs written before the key existed still load and resume (`recorded_run_config` gives None).

The field names are the flag names (`save_every` is `--save-every`), so an invalid value is
reported under its flag by train.py and under its field otherwise (`RunConfigError.field`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from topicfm_jax.data.augment import PHOTOMETRIC_PRESETS, PhotometricConfig
from topicfm_jax.data.sources import KINDS
from topicfm_jax.data.synthetic import HomographyConfig

RUN_KEY = "run"  # the key of config.json that holds the RunConfig


class SetupError(Exception):
    """A setting, input or run folder that stops a run before it trains (train.py: one line, exit 2)."""


class RunConfigError(SetupError, ValueError):
    """An invalid RunConfig value. `field` names it ('warp_*' for the warp settings together)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


@dataclass(frozen=True)
class RunConfig:
    steps: int  # total optimiser steps; a resumed run stops there too
    preset: str = "small"  # the name of the model preset (messages and the record; the ModelConfig is what runs)
    # data
    data: str = "synthetic"  # one of data.sources.KINDS
    data_dir: tuple[str, ...] = ()  # photo folders (synthetic; () = scikit-image's photos) or the dataset root
    index: str | None = None  # megadepth/scannet: scene-info npz, index list or folder
    intrinsics: str | None = None  # scannet: intrinsics npz
    epoch_length: int | None = None  # synthetic: pairs per epoch (None: SyntheticPairs' default)
    warp_rotation: float = HomographyConfig.max_rotation_deg  # synthetic: max rotation, degrees
    warp_scale: tuple[float, float] = HomographyConfig.scale_range  # synthetic: zoom range (low, high)
    warp_perspective: float = HomographyConfig.max_perspective  # synthetic: max corner shift, fraction of the size
    warp_mild_fraction: float = HomographyConfig.mild_fraction  # synthetic: share of pairs with the mild warps
    photometric: str = "default"  # synthetic: a name of data.augment.PHOTOMETRIC_PRESETS
    workers: int = 4  # reader threads
    # validation and checkpoints
    val_pairs: int = 8  # held-out pairs for validation (0: none)
    val_every: int = 200
    save_every: int = 200
    keep: int = 3  # the last N checkpoints are kept (plus the best)
    # start and end
    resume: bool = False  # continue from the latest checkpoint of the run folder
    init: str | None = None  # start from the weights of this model folder (fresh optimiser and schedule)
    export: str | None = None  # also write the final model folder here
    force: bool = False  # the export may replace a non-empty folder
    progress: bool = True  # the progress bar (process 0)

    def __post_init__(self):
        positive = ("steps", "workers", "val_every", "save_every", "keep")
        for name in positive:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise RunConfigError(name, f"{v!r} is not a positive integer")
        if not isinstance(self.val_pairs, int) or self.val_pairs < 0:
            raise RunConfigError("val_pairs", f"{self.val_pairs!r} is not an integer >= 0")
        if self.epoch_length is not None and (not isinstance(self.epoch_length, int) or self.epoch_length <= 0):
            raise RunConfigError("epoch_length", f"{self.epoch_length!r} is not a positive integer")
        if self.data not in KINDS:
            raise RunConfigError("data", f"{self.data!r} is not one of {', '.join(KINDS)}")
        if self.photometric not in PHOTOMETRIC_PRESETS:
            raise RunConfigError("photometric", f"{self.photometric!r} is not one of {', '.join(PHOTOMETRIC_PRESETS)}")
        if isinstance(self.data_dir, str):
            raise RunConfigError("data_dir", "give a tuple of folders, e.g. (path,)")
        object.__setattr__(self, "data_dir", tuple(str(d) for d in self.data_dir))
        object.__setattr__(self, "warp_scale", tuple(float(x) for x in self.warp_scale))
        self.geometry()  # the warp settings make a valid HomographyConfig

    def geometry(self) -> HomographyConfig:
        """The synthetic warps' HomographyConfig (its other ranges at their defaults)."""
        try:
            return HomographyConfig(max_rotation_deg=float(self.warp_rotation), scale_range=self.warp_scale,
                                    max_perspective=float(self.warp_perspective),
                                    mild_fraction=float(self.warp_mild_fraction))
        except (TypeError, ValueError) as e:
            raise RunConfigError("warp_*", str(e)) from None

    def photometric_config(self) -> PhotometricConfig:
        return PHOTOMETRIC_PRESETS[self.photometric]

    def source_dir(self):
        """`data_dir` as `data.sources.make_source` takes it: None, one path, or a list of paths."""
        if not self.data_dir:
            return None
        return self.data_dir[0] if len(self.data_dir) == 1 else list(self.data_dir)

    def replace(self, **kw) -> RunConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> RunConfig:
        """The inverse of `to_dict`. Fields it lacks take their defaults (records of older versions);
        unknown keys are refused."""
        names = {f.name for f in dataclasses.fields(RunConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise RunConfigError(unknown[0], f"unknown run setting(s) {unknown} (written by another version?)")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return RunConfig(**kw)


def recorded_run_config(meta: dict | None) -> RunConfig | None:
    """The RunConfig a run folder's config.json records, or None (none given, or written before RUN_KEY)."""
    if not meta or RUN_KEY not in meta:
        return None
    return RunConfig.from_dict(meta[RUN_KEY])


def default(name: str):
    """The default of RunConfig field `name` (train.py's flags take theirs from here)."""
    f = {f.name: f for f in dataclasses.fields(RunConfig)}[name]
    if f.default is dataclasses.MISSING:
        raise KeyError(f"RunConfig.{name} has no default")
    return f.default
