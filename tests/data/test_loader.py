"""Loader: determinism, resume, process split, epochs, held-out set (host batches, mesh=None)."""

import random
import threading
import time

import jax
import numpy as np
import pytest

from topicfm_jax import parallel
from topicfm_jax.data.loader import Loader, held_out, training_indices


class Source:
    """Sample i: x [3] = i, a string id; logs which indices were read."""

    def __init__(self, n: int, jitter: bool = False):
        self.n, self.jitter = n, jitter
        self.reads: list[int] = []
        self._lock = threading.Lock()

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.jitter:
            time.sleep(random.random() * 0.002)
        with self._lock:
            self.reads.append(i)
        return {"x": np.full((3,), i, np.float32), "pair_id": f"pair{i}"}


def take(loader: Loader, steps: int) -> list[np.ndarray]:
    with loader:
        return [next(loader)["index"] for _ in range(steps)]


def test_batch_content_and_string_keys_dropped():
    with Loader(Source(10), 4, seed=0, mesh=None) as loader:
        b = next(loader)
    assert set(b) == {"x", "index"}
    assert b["x"].shape == (4, 3) and b["x"].dtype == np.float32 and b["index"].dtype == np.int32
    np.testing.assert_array_equal(b["x"][:, 0], b["index"])


def test_same_seed_same_batches_different_seed_differs():
    a = take(Loader(Source(30), 4, seed=1, mesh=None), 14)  # crosses two epoch boundaries (7/epoch)
    b = take(Loader(Source(30), 4, seed=1, mesh=None), 14)
    c = take(Loader(Source(30), 4, seed=2, mesh=None), 14)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    # epochs are differently ordered
    assert not np.array_equal(np.concatenate(a[:7]), np.concatenate(a[7:14]))


def test_epoch_has_no_repeats():
    loader = Loader(Source(30), 4, seed=5, mesh=None)
    assert loader.steps_per_epoch == 7
    seen = np.concatenate(take(loader, 7))
    assert len(seen) == 28 and len(np.unique(seen)) == 28 and seen.max() < 30


def test_resume_equals_uninterrupted():
    full = take(Loader(Source(20), 6, seed=7, mesh=None), 8)  # 3 steps per epoch
    first = Loader(Source(20), 6, seed=7, mesh=None)
    part = [next(first)["index"] for _ in range(4)]
    state = first.state()
    first.close()
    assert state == {"epoch": 1, "step_in_epoch": 1}
    rest = take(Loader(Source(20), 6, seed=7, mesh=None, start=state), 4)
    assert all(np.array_equal(x, y) for x, y in zip(full, part + rest))
    at_end = Loader(Source(20), 6, seed=7, mesh=None, start={"epoch": 0, "step_in_epoch": 3})
    assert at_end.state() == {"epoch": 1, "step_in_epoch": 0}
    at_end.close()
    with pytest.raises(ValueError, match="outside"):
        Loader(Source(20), 6, seed=7, mesh=None, start={"epoch": 0, "step_in_epoch": 4})


def test_process_split_reads_only_own_share():
    whole = take(Loader(Source(40), 8, seed=3, mesh=None), 6)
    parts = []
    for p in (0, 1):
        src = Source(40)
        got = take(Loader(src, 8, seed=3, mesh=None, process_index=p, process_count=2, prefetch=1), 6)
        assert all(len(g) == 4 for g in got)
        parts.append(got)
        # prefetch reads at most one batch ahead; everything read belongs to this process's share
        own = np.concatenate([w[4 * p : 4 * p + 4] for w in take(Loader(Source(40), 8, 3, None), 7)])
        assert set(src.reads) <= set(own.tolist())
    for w, a, b in zip(whole, *parts):
        np.testing.assert_array_equal(np.concatenate([a, b]), w)
        assert not set(a.tolist()) & set(b.tolist())
    with pytest.raises(ValueError, match="not divisible by 2"):
        Loader(Source(40), 7, seed=0, mesh=None, process_index=0, process_count=2)


def test_order_preserved_with_threads():
    loader = Loader(Source(50, jitter=True), 10, seed=11, mesh=None, num_workers=4, prefetch=3)
    with loader:
        for step in range(5):
            b = next(loader)
            np.testing.assert_array_equal(b["index"], loader.global_rows(0, step)[0])
            np.testing.assert_array_equal(b["x"][:, 0], b["index"])


def test_drop_last_false_fills_and_marks():
    loader = Loader(Source(10), 4, seed=0, mesh=None, shuffle=False, drop_last=False, num_epochs=1)
    batches = list(loader)
    loader.close()
    assert len(batches) == 3 and all(b["index"].shape == (4,) for b in batches)
    np.testing.assert_array_equal(batches[-1]["valid"], [True, True, False, False])
    real = np.concatenate([b["index"][b["valid"]] for b in batches])
    np.testing.assert_array_equal(real, np.arange(10))


def test_held_out_is_fixed_and_disjoint():
    src = Source(100)
    held = held_out(src, 10)
    np.testing.assert_array_equal(held, np.arange(0, 100, 10))
    train = training_indices(src, held)
    assert len(train) == 90 and not set(train) & set(held)
    seen = np.concatenate(take(Loader(src, 9, seed=4, mesh=None, indices=train), 10))
    assert len(seen) == 90 and set(seen.tolist()) == set(train.tolist())
    np.testing.assert_array_equal(held_out(7, 7), np.arange(7))
    with pytest.raises(ValueError, match="n=11"):
        held_out(10, 11)


def test_errors_name_the_problem():
    class Ragged(Source):
        def __getitem__(self, i):
            return {"x": np.zeros((i % 2 + 1,), np.float32)}

    with Loader(Ragged(8), 4, seed=0, mesh=None, shuffle=False) as loader:
        with pytest.raises(ValueError, match=r"cannot batch 'x'.*\(1,\), \(2,\)"):
            next(loader)

    class Broken(Source):
        def __getitem__(self, i):
            raise FileNotFoundError(f"image {i} missing")

    with Loader(Broken(8), 4, seed=0, mesh=None, shuffle=False) as loader:
        with pytest.raises(FileNotFoundError, match="image 0 missing") as info:
            next(loader)
    assert any("source[0]" in n for n in info.value.__notes__)

    class Flaky(Source):  # fails once on index 5; a retry yields the same batch, position kept
        failed = False

        def __getitem__(self, i):
            if i == 5 and not self.failed:
                self.failed = True
                raise OSError("transient")
            return super().__getitem__(i)

    with Loader(Flaky(8), 4, seed=0, mesh=None, shuffle=False) as loader:
        np.testing.assert_array_equal(next(loader)["index"], [0, 1, 2, 3])
        with pytest.raises(OSError, match="transient"):
            next(loader)
        assert loader.state() == {"epoch": 0, "step_in_epoch": 1}
        np.testing.assert_array_equal(next(loader)["index"], [4, 5, 6, 7])
    with pytest.raises(ValueError, match="no batch"):
        Loader(Source(3), 4, seed=0, mesh=None)


def test_with_mesh_yields_sharded_jax_arrays():
    mesh = parallel.make_mesh()
    with Loader(Source(12), 4, seed=0, mesh=mesh) as loader:
        b = next(loader)
    assert isinstance(b["x"], jax.Array) and b["x"].sharding == parallel.batch_sharding(mesh)
    np.testing.assert_array_equal(np.asarray(b["x"])[:, 0], np.asarray(b["index"]))
    with pytest.raises(ValueError, match="mesh=None"):
        Loader(Source(12), 4, seed=0, mesh=mesh, process_index=1, process_count=2)
