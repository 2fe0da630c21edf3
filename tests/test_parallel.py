"""Mesh, shardings and global batches; the multi-device part runs on 8 simulated CPU devices."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import xla_flags

from topicfm_jax import parallel

REPO = Path(__file__).resolve().parents[1]

EIGHT_DEVICES = textwrap.dedent(
    """
    import jax, numpy as np
    from topicfm_jax import parallel
    from topicfm_jax.data.loader import Loader

    assert jax.device_count() == 8, jax.devices()
    mesh = parallel.make_mesh()
    assert mesh.axis_names == ("data",) and mesh.devices.shape == (8,)
    assert parallel.make_mesh(4).devices.shape == (4,)

    x = np.arange(8 * 3 * 2, dtype=np.float32).reshape(8, 3, 2)
    m = np.arange(8 * 4).reshape(8, 4) % 3 == 0
    batch = parallel.shard_batch({"x": x, "m": m}, mesh)
    for key, ref in (("x", x), ("m", m)):
        arr = batch[key]
        assert arr.shape == ref.shape and arr.dtype == ref.dtype, (key, arr.shape, arr.dtype)
        assert arr.sharding == parallel.batch_sharding(mesh), arr.sharding
        shards = sorted(arr.addressable_shards, key=lambda s: s.index[0].start)
        assert len(shards) == 8
        assert {s.device for s in shards} == set(mesh.devices.flat)
        for i, s in enumerate(shards):
            assert s.data.shape == (1, *ref.shape[1:]), s.data.shape
            np.testing.assert_array_equal(np.asarray(s.data), ref[i : i + 1])
    # device i of the mesh holds row i
    for dev, row in zip(mesh.devices.flat, range(8)):
        (s,) = [s for s in batch["x"].addressable_shards if s.device == dev]
        assert s.index[0] == slice(row, row + 1), (dev, s.index)

    total = jax.jit(lambda b: b["x"].sum())(batch)
    assert float(total) == float(x.sum())
    w = jax.device_put(np.ones(3, np.float32), parallel.replicated(mesh))
    assert all(s.data.shape == (3,) for s in w.addressable_shards) and len(w.addressable_shards) == 8

    try:
        parallel.shard_batch({"x": x[:6]}, mesh)
        raise SystemExit("a batch of 6 on 8 devices should fail")
    except ValueError as e:
        assert "not divisible by the 8 devices" in str(e), e

    class Src:
        def __len__(self):
            return 40
        def __getitem__(self, i):
            return {"v": np.full((2,), i, np.float32), "pair_id": f"p{i}"}

    with Loader(Src(), 16, seed=3, mesh=mesh) as loader:
        b = next(loader)
        assert set(b) == {"v", "index"}
        assert b["v"].sharding == parallel.batch_sharding(mesh) and b["v"].shape == (16, 2)
        assert all(s.data.shape == (2, 2) for s in b["v"].addressable_shards)
        np.testing.assert_array_equal(np.asarray(b["v"])[:, 0], np.asarray(b["index"]))
    print("OK")
    """
)


def test_mesh_on_eight_simulated_devices():
    env = dict(os.environ)
    env.update(XLA_FLAGS=xla_flags("--xla_force_host_platform_device_count=8"), JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    r = subprocess.run(
        [sys.executable, "-c", EIGHT_DEVICES], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stdout + r.stderr


def test_process_slice():
    assert parallel.process_slice(8, 0, 2) == slice(0, 4)
    assert parallel.process_slice(8, 1, 2) == slice(4, 8)
    assert parallel.process_slice(6, 2, 3) == slice(4, 6)
    assert parallel.process_slice(5) == slice(0, 5)  # this (single) process: the whole batch
    with pytest.raises(ValueError, match="not divisible by 2"):
        parallel.process_slice(7, 0, 2)
    with pytest.raises(ValueError, match="outside"):
        parallel.process_slice(8, 2, 2)


def test_single_device_shard_batch():
    mesh = parallel.make_mesh()
    x = np.arange(12, dtype=np.int32).reshape(4, 3)
    out = parallel.shard_batch({"x": x}, mesh)
    np.testing.assert_array_equal(np.asarray(out["x"]), x)
    assert out["x"].sharding == parallel.batch_sharding(mesh)
    with pytest.raises(ValueError, match="scalar"):
        parallel.shard_batch({"s": np.float32(1)}, mesh)
    with pytest.raises(ValueError, match="num_devices"):
        parallel.make_mesh(len(mesh.devices.flat) + 1)
