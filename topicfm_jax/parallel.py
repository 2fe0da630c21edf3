"""Device mesh, shardings, global batch assembly (data parallel over one `'data'` axis), multi-process setup.

The mesh lists every device of every process, ordered by (process_index, id), so that the
devices of one process hold one contiguous block of the batch axis: process p's rows are
`process_slice(global_batch_size)`, which is what each process's loader reads.

Several processes (one per host, or several on one machine) use JAX's multi-controller runtime:
`init_distributed` (before any other JAX call) joins them; afterwards `jax.devices()` lists every
process's devices, `make_mesh()` spans them all, and jitted steps run as one program on all.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def init_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """Join JAX's distributed runtime as process `process_id` of `num_processes`.

    coordinator: "HOST:PORT" of process 0 (it listens there); None reads JAX_COORDINATOR_ADDRESS.
    Must run before anything touches a JAX device. On CPU the processes talk through gloo.
    """
    import os

    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    missing = [name for name, v in (("--coordinator (or JAX_COORDINATOR_ADDRESS)", coordinator),
                                    ("--num-processes", num_processes), ("--process-id", process_id)) if v is None]
    if missing:
        raise ValueError(f"a multi-process run needs {', '.join(missing)} as well")
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id {process_id} must be in [0, --num-processes {num_processes})")
    if ":" not in coordinator:
        raise ValueError(f"--coordinator {coordinator!r} must be HOST:PORT")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh with axis 'data' over all devices (or the first `num_devices` of them)."""
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    if num_devices is not None:
        if not 1 <= num_devices <= len(devices):
            raise ValueError(f"num_devices={num_devices}, but {len(devices)} devices are available")
        devices = devices[:num_devices]
    return Mesh(np.array(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over 'data', other axes whole."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device (parameters, optimizer state)."""
    return NamedSharding(mesh, P())


def replicate(tree, mesh: Mesh):
    """Host values (numpy or local jax arrays, the same on every process) -> global arrays copied to every device.

    Each process fills its own devices from its own copy; nothing crosses processes.
    """
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def local_replica(tree):
    """Replicated arrays -> this process's copy on one device, to run single-device code on (validation).

    No communication; works for global arrays that span other processes' devices too.
    """

    def local(x):
        if not isinstance(x, jax.Array) or len(x.sharding.device_set) == 1:
            return x
        if not x.is_fully_replicated:
            raise ValueError(f"local_replica needs replicated arrays, got one sharded as {x.sharding}")
        return x.addressable_data(0)

    return jax.tree.map(local, tree)


def process_slice(
    global_batch_size: int, process_index: int | None = None, process_count: int | None = None
) -> slice:
    """This process's contiguous share `[p * B/n, (p + 1) * B/n)` of a global batch of B."""
    p = jax.process_index() if process_index is None else process_index
    n = jax.process_count() if process_count is None else process_count
    if not 0 <= p < n:
        raise ValueError(f"process_index={p} is outside [0, process_count={n})")
    if global_batch_size % n:
        raise ValueError(f"global batch size {global_batch_size} is not divisible by {n} processes")
    per = global_batch_size // n
    return slice(p * per, (p + 1) * per)


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's part of a batch ([B/n, ...] per key) -> global arrays [B, ...] sharded on 'data'.

    Single process: `batch` is the whole batch. The global batch must divide by the mesh size.
    """
    sharding = batch_sharding(mesh)
    n_proc = jax.process_count()
    out = {}
    for key, value in batch.items():
        value = np.asarray(value)
        if value.ndim == 0:
            raise ValueError(f"batch['{key}'] is a scalar; every entry needs a leading batch axis")
        global_shape = (value.shape[0] * n_proc, *value.shape[1:])
        if global_shape[0] % mesh.size:
            raise ValueError(
                f"batch['{key}']: global batch {global_shape[0]} is not divisible by the {mesh.size} "
                f"devices of the mesh"
            )
        out[key] = jax.make_array_from_process_local_data(sharding, value, global_shape)
    return out
