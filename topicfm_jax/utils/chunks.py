"""Splitting an axis into equal chunks for lax.scan / lax.map, joining the results back, and the chunk
sizes per backend (`resolve_execution`).

`to_chunks(x, size, axis)` pads the axis to a multiple of `size` and moves the chunk index to the
front: [..., N, ...] -> [k, ..., size, ...] with k = ceil(N / size). `from_chunks(y, n, axis)` is
the inverse for a scan's stacked outputs, cutting the padding off again.
"""

from __future__ import annotations

import jax.numpy as jnp


def num_chunks(n: int, size: int) -> int:
    return -(-n // size)


def even_chunk_size(n: int, target: int) -> int:
    """The length of equal chunks of at most `target` covering n (4800, 512 -> 10 x 480)."""
    return -(-n // num_chunks(n, target))


def to_chunks(x, size: int, axis: int = 0, mode: str = "constant"):
    """[..., N, ...] (N on `axis`) -> [k, ..., size, ...], N padded at the end (`jnp.pad` mode)."""
    n = x.shape[axis]
    k = num_chunks(n, size)
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, k * size - n)
    x = jnp.pad(x, pad, mode=mode)
    x = x.reshape(*x.shape[:axis], k, size, *x.shape[axis + 1:])
    return jnp.moveaxis(x, axis, 0)


def from_chunks(y, n: int, axis: int = 0):
    """[k, ..., size, ...] -> [..., n, ...]: the chunks joined along `axis`, padding cut off."""
    y = jnp.moveaxis(y, 0, axis)
    y = y.reshape(*y.shape[:axis], y.shape[axis] * y.shape[axis + 1], *y.shape[axis + 2:])
    return y[(slice(None),) * axis + (slice(0, n),)]


# --------------------------------------------------------------------------------------------
# Backend-aware work split (ModelConfig.fine.chunk, .pairs_per_pass, .execution: None = by backend)
# --------------------------------------------------------------------------------------------

# On CPU: cache-sized passes, one pair at a time (bigger batches run memory-bound there).
CPU_EXECUTION = dict(fine_chunk=128, token_chunk=512, coarse_rows=256, coarse_col_tile=8192,
                     coarse_keep_bytes=1 << 28, pairs_per_pass=1)
# On GPU/TPU: everything in one pass (each serial step would be a launch-bound small GEMM there).
ACCELERATOR_EXECUTION = dict(fine_chunk=0, token_chunk=0, coarse_rows=0, coarse_col_tile=0,
                             coarse_keep_bytes=0, pairs_per_pass=0)


def platform_kind(platform: str | None = None) -> str:
    """'cpu' or 'accelerator' for a JAX backend or lowering platform name ('cpu', 'gpu', 'cuda', 'rocm',
    'tpu', ...); None: the default backend (initialises JAX's backends)."""
    if platform is None:
        import jax

        platform = jax.default_backend()
    return "cpu" if platform.lower() in ("cpu", "host") else "accelerator"


def execution_settings(cfg, platform: str | None = None) -> dict:
    """The work split `cfg` runs with on `platform` (None: the default backend): its explicit settings,
    the backend's defaults (CPU_EXECUTION / ACCELERATOR_EXECUTION) for those left None."""
    auto = CPU_EXECUTION if platform_kind(platform) == "cpu" else ACCELERATOR_EXECUTION
    ex = cfg.execution
    given = dict(fine_chunk=cfg.fine.chunk, token_chunk=ex.token_chunk, coarse_rows=ex.coarse_rows,
                 coarse_col_tile=ex.coarse_col_tile, coarse_keep_bytes=ex.coarse_keep_bytes,
                 pairs_per_pass=cfg.pairs_per_pass)
    return {k: auto[k] if v is None else int(v) for k, v in given.items()}


def resolve_execution(cfg, platform: str | None = None):
    """`cfg` with every backend-dependent setting (None) filled in for `platform` (None: the default
    backend). The model resolves what is left None itself, at trace time, for the default backend; pass
    a resolved config to lower for another platform (as `export.export_matcher` does)."""
    import dataclasses

    s = execution_settings(cfg, platform)
    ex = dataclasses.replace(cfg.execution, token_chunk=s["token_chunk"], coarse_rows=s["coarse_rows"],
                             coarse_col_tile=s["coarse_col_tile"], coarse_keep_bytes=s["coarse_keep_bytes"])
    return dataclasses.replace(cfg, fine=dataclasses.replace(cfg.fine, chunk=s["fine_chunk"]), execution=ex,
                               pairs_per_pass=s["pairs_per_pass"])
