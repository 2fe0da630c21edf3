"""TFDS builders: array_record files written and read back without TensorFlow.

tensorflow-datasets and array-record are the optional `tfds` extra: without them these tests skip,
except in CI (CI=true), where `.[dev]` installs them and their absence fails the run."""

import os
import sys

import numpy as np
import pytest

try:
    import array_record  # noqa: F401
    import tensorflow_datasets as tfds
except ImportError as e:
    msg = f"tensorflow-datasets / array-record not installed ({e.name}): pip install -e '.[tfds]'"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{msg}; CI installs them with .[dev]", pytrace=False)
    pytest.skip(msg, allow_module_level=True)

from test_megadepth import make_scene as make_megadepth_scene
from test_scannet import make_scene as make_scannet_scene

from topicfm_jax.data import builders
from topicfm_jax.data.loader import Loader
from topicfm_jax.data.megadepth import MegaDepthDataset
from topicfm_jax.data.scannet import ScanNetDataset

tfds.disable_progress_bar()

try:
    from topicfm_jax.data.synthetic import SyntheticPairs
except ImportError:  # the synthetic module is written separately; a stand-in with its interface

    class SyntheticPairs:
        def __init__(self, source=None, size=(32, 48), seed=0, length=6):
            self.size, self.seed, self.length = size, seed, length

        def __len__(self):
            return self.length

        def __getitem__(self, index):
            rng = np.random.default_rng([self.seed, index])
            h, w = self.size
            H = np.eye(3, dtype=np.float32) + rng.normal(0, 0.01, (3, 3)).astype(np.float32)
            return {
                "image0": rng.random((h, w), np.float32),
                "image1": rng.random((h, w), np.float32),
                "H_0to1": H,
                "mask0": np.ones((h // 8, w // 8), bool),
                "mask1": rng.random((h // 8, w // 8)) > 0.3,
            }


def tf_modules() -> list[str]:
    return sorted(m for m in sys.modules if m == "tensorflow" or m.startswith("tensorflow."))


def assert_same(record: dict, sample: dict, keys) -> None:
    for k in keys:
        if isinstance(sample[k], str):
            assert record[k].decode() == sample[k], k
        else:
            assert record[k].dtype == sample[k].dtype, (k, record[k].dtype, sample[k].dtype)
            np.testing.assert_array_equal(record[k], sample[k], err_msg=k)


class Prefix:
    """The first n samples of a (possibly large) source, computed once."""

    def __init__(self, source, n):
        self.samples = [source[i] for i in range(min(len(source), n))]

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def test_synthetic_build_and_read_without_tensorflow(tmp_path):
    train = Prefix(SyntheticPairs(size=(32, 48), seed=0), 6)
    val = Prefix(SyntheticPairs(size=(32, 48), seed=1), 3)
    n_train = len(train)
    b = builders.SyntheticHomographyPairs(data_dir=str(tmp_path), sources={"train": train, "val": val})
    b.download_and_prepare()
    built = tmp_path / "synthetic_homography_pairs" / "1.0.0"
    assert sorted(p.name for p in built.glob("*array_record*")) == [
        "synthetic_homography_pairs-train.array_record-00000-of-00001",
        "synthetic_homography_pairs-val.array_record-00000-of-00001",
    ]
    # a builder without sources reads the built copy; record i is sample i
    records = builders.SyntheticHomographyPairs(data_dir=str(tmp_path)).as_data_source("train")
    assert len(records) == n_train
    for i in range(n_train):
        assert_same(records[i], train[i], builders.HOMOGRAPHY_PAIR_FEATURES)
    assert len(b.as_data_source("val")) == len(val)
    assert tf_modules() == [], tf_modules()


def test_megadepth_builder_records_equal_samples(tmp_path):
    root, npz = make_megadepth_scene(tmp_path)
    ds = MegaDepthDataset(root, npz, "train", img_resize=64, depth_pad=128)
    b = builders.MegaDepthPairs(data_dir=str(tmp_path / "tfds"), sources={"train": ds})
    b.download_and_prepare()
    records = b.as_data_source("train")
    assert len(records) == len(ds) == 3
    for i in range(3):
        assert_same(records[i], ds[i], builders.POSE_PAIR_FEATURES)
    # the loader reads the records with its thread pool; same batches as from the dataset itself
    with Loader(records, 2, seed=0, mesh=None) as a, Loader(ds, 2, seed=0, mesh=None) as c:
        x, y = next(a), next(c)
    assert set(x) == set(y)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    assert tf_modules() == []


def test_scannet_builder_variable_shapes(tmp_path):
    root, index = make_scannet_scene(tmp_path)
    ds = ScanNetDataset(root, index / "test.npz", mode="test")  # depth [0, 0]: no depth in test mode
    b = builders.ScanNetPairs(data_dir=str(tmp_path / "tfds"), sources={"test": ds})
    b.download_and_prepare()
    records = b.as_data_source("test")
    assert records[0]["depth0"].shape == (0, 0) and records[0]["image0"].shape == (480, 640)
    for i in range(len(ds)):
        assert_same(records[i], ds[i], builders.POSE_PAIR_FEATURES)


def test_builder_errors(tmp_path):
    with pytest.raises(ValueError, match="nothing to build"):
        builders.ScanNetPairs(data_dir=str(tmp_path)).download_and_prepare()

    class Wrong:
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return {"image0": np.zeros((8, 8), np.float32)}

    with pytest.raises(KeyError, match=r"lacks \['image1'"):
        builders.SyntheticHomographyPairs(
            data_dir=str(tmp_path / "w"), sources={"train": Wrong()}
        ).download_and_prepare()
