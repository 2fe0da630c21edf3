"""TFDS builders that write pair sources to array_record files, without TensorFlow.

A builder takes `sources={split: dataset}` (any object with `len` and `[i] -> dict`, e.g.
`MegaDepthDataset`, `ScanNetDataset`, `SyntheticPairs`) and writes each split with
`download_and_prepare()`. Record i of a split is sample i of its source (shuffling is disabled;
the loader shuffles). Read back with `builder.as_data_source(split)`, whose items are dicts of
numpy arrays (strings come back as bytes); a builder made without sources reads a built copy.

    b = MegaDepthPairs(data_dir="/data/tfds", sources={"train": MegaDepthDataset(root, index)})
    b.download_and_prepare()
    records = MegaDepthPairs(data_dir="/data/tfds").as_data_source("train")

TensorFlow-free: only `tfds.features.Tensor` (numpy arrays; `encoding="zlib"` for the
variable-size ones, which TFDS requires for more than one unknown dimension) and `Text` are used.
`tfds.features.Image` is avoided: its encoder for numpy images runs `tf.image.encode_png`.
Arrays are stored exactly as the source returns them (float32 images, so records equal samples).
The builders are not put in the TFDS registry (`tfds.builder(name)` does not know them).

tensorflow-datasets and array-record are an optional extra (`pip install "topicfm-jax[tfds]"`):
this module imports without them, and its builders (`PairsBuilder`, `MegaDepthPairs`, `ScanNetPairs`,
`SyntheticHomographyPairs`, `features_dict`) import them on first use, naming the extra when they are
missing.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any

import numpy as np

INSTALL_HINT = 'pip install "topicfm-jax[tfds]"  (or: pip install tensorflow-datasets array-record)'
_LAZY = ("PairsBuilder", "MegaDepthPairs", "ScanNetPairs", "SyntheticHomographyPairs", "features_dict")

ANY2 = (None, None)

# key -> (shape, dtype); None dims vary between samples. str dtype: a Text feature.
POSE_PAIR_FEATURES: dict[str, tuple[tuple | None, Any]] = {
    "image0": (ANY2, np.float32),
    "image1": (ANY2, np.float32),
    "mask0": (ANY2, np.bool_),
    "mask1": (ANY2, np.bool_),
    "depth0": (ANY2, np.float32),
    "depth1": (ANY2, np.float32),
    "K0": ((3, 3), np.float32),
    "K1": ((3, 3), np.float32),
    "T_0to1": ((4, 4), np.float32),
    "T_1to0": ((4, 4), np.float32),
    "scale0": ((2,), np.float32),
    "scale1": ((2,), np.float32),
    "pair_id": (None, str),
}

HOMOGRAPHY_PAIR_FEATURES: dict[str, tuple[tuple | None, Any]] = {
    "image0": (ANY2, np.float32),
    "image1": (ANY2, np.float32),
    "mask0": (ANY2, np.bool_),
    "mask1": (ANY2, np.bool_),
    "H_0to1": ((3, 3), np.float32),
}


def _as_stored(value, shape, dtype, key: str):
    if dtype is str:
        return str(value)
    arr = np.asarray(value)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise ValueError(f"'{key}' has shape {arr.shape}, expected {shape} (None: any)")
    return arr.astype(dtype, copy=False)


def require_tfds():
    """(tensorflow_datasets, etils.epath, tfds.core.utils), or ImportError naming the `tfds` extra."""
    try:
        for name in ("tensorflow_datasets", "array_record"):
            importlib.import_module(name)
        import tensorflow_datasets as tfds
        from etils import epath
        from tensorflow_datasets.core import utils as tfds_utils
    except ImportError as e:
        raise ImportError(f"topicfm_jax.data.builders needs tensorflow-datasets and array-record, which are "
                          f"not installed ({e.name or e}): {INSTALL_HINT}") from e
    return tfds, epath, tfds_utils


def _define() -> dict[str, Any]:
    """The TFDS-dependent part of this module (run once, on first use)."""
    tfds, epath, tfds_utils = require_tfds()

    def features_dict(spec: Mapping[str, tuple[tuple | None, Any]]) -> tfds.features.FeaturesDict:
        """A FeaturesDict of numpy Tensor / Text features from a {key: (shape, dtype)} spec."""
        feats = {}
        for key, (shape, dtype) in spec.items():
            if dtype is str:
                feats[key] = tfds.features.Text()
            else:
                variable = sum(d is None for d in shape) > 1
                feats[key] = tfds.features.Tensor(
                    shape=shape, dtype=dtype, encoding="zlib" if variable else "none"
                )
        return tfds.features.FeaturesDict(feats)

    class PairsBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        """Writes `sources[split][i]` for every split and i; subclasses set FEATURES."""

        VERSION = tfds.core.Version("1.0.0")
        RELEASE_NOTES = {"1.0.0": "First version."}
        FEATURES: Mapping[str, tuple[tuple | None, Any]] = {}

        @tfds_utils.classproperty
        @classmethod
        def code_path(cls) -> epath.Path:
            # TFDS 4.9.10 imports `importlib_resources` here for builders defined in a package, but
            # lists it as a dependency only for Python < 3.9; this is the path it would return.
            return epath.Path(inspect.getfile(cls))

        def __init__(self, *, data_dir: str, sources: Mapping[str, Any] | None = None, **kwargs):
            self._sources = dict(sources or {})
            kwargs.setdefault("file_format", "array_record")
            super().__init__(data_dir=data_dir, **kwargs)

        def _info(self) -> tfds.core.DatasetInfo:
            return tfds.core.DatasetInfo(
                builder=self,
                description=self.__doc__,
                features=features_dict(self.FEATURES),
                disable_shuffling=True,  # record i == source[i]
            )

        def _split_generators(self, dl_manager):
            if not self._sources:
                raise ValueError(
                    f"{type(self).__name__}: nothing to build; pass sources={{'train': dataset, ...}}"
                )
            return {split: self._generate_examples(split, src) for split, src in self._sources.items()}

        def _generate_examples(self, split: str, source):
            for i in range(len(source)):
                sample = source[i]
                missing = [k for k in self.FEATURES if k not in sample]
                if missing:
                    raise KeyError(
                        f"{type(self).__name__} split {split!r}: source[{i}] lacks {missing} "
                        f"(has {sorted(sample)}); stored keys are {list(self.FEATURES)}"
                    )
                yield i, {k: _as_stored(sample[k], *self.FEATURES[k], key=k) for k in self.FEATURES}

    class MegaDepthPairs(PairsBuilder, skip_registration=True):
        """MegaDepth pairs (`topicfm_jax.data.megadepth.MegaDepthDataset` samples)."""

        name = "megadepth_pairs"
        FEATURES = POSE_PAIR_FEATURES

    class ScanNetPairs(PairsBuilder, skip_registration=True):
        """ScanNet pairs (`topicfm_jax.data.scannet.ScanNetDataset` samples)."""

        name = "scannet_pairs"
        FEATURES = POSE_PAIR_FEATURES

    class SyntheticHomographyPairs(PairsBuilder, skip_registration=True):
        """Synthetic homography pairs (`topicfm_jax.data.synthetic.SyntheticPairs` samples)."""

        name = "synthetic_homography_pairs"
        FEATURES = HOMOGRAPHY_PAIR_FEATURES

    defined = locals()
    for name in _LAZY:
        defined[name].__qualname__ = name
    return {name: defined[name] for name in _LAZY}


def __getattr__(name: str):
    if name in _LAZY:
        globals().update(_define())
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
