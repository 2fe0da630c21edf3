"""What the maintained benchmarks share: size parsing, timing (alternated, so that variants see the same load),
XLA's memory estimate, peak memory, latency statistics and random input images. Run the benchmarks as modules
from the checkout: `python -m benchmarks.inference`."""

from __future__ import annotations

import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def parse_sizes(s: str) -> list[tuple[int, int]]:
    """'640x480,896x672' -> [(W, H), ...] (multiples of 16)."""
    out = []
    for tok in s.split(","):
        w, h = (int(x) for x in tok.lower().split("x"))
        if w % 16 or h % 16:
            raise SystemExit(f"--sizes: {tok} is not a multiple of 16 on both sides (the FPN needs it)")
        out.append((w, h))
    return out


def timed(fn, args, warmup: int, runs: int) -> list[float]:
    """Seconds per call of fn(*args), after warmup calls, each blocked until ready."""
    return timed_alternately([(fn, args)], warmup, runs)[0]


def timed_alternately(calls, warmup: int, runs: int) -> list[list[float]]:
    """`timed` for several (fn, args), taking turns in each run, so that all see the same machine
    load (ratios between them are then steadier than from separate loops)."""
    for _ in range(warmup):
        for fn, args in calls:
            jax.block_until_ready(fn(*args))
    out = [[] for _ in calls]
    for _ in range(runs):
        for (fn, args), ts in zip(calls, out):
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t)
    return out


def compile_timed(fn, *args, compiler_options: dict | None = None):
    """(compiled executable, compile seconds) of jax.jit(fn) for these arguments. `compiler_options`: XLA's,
    e.g. `utils.conv_library.compiler_options(...)`, which every jit that runs the model passes (the library
    that runs its convolutions on CPU)."""
    t = time.perf_counter()
    exe = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    return exe, time.perf_counter() - t


def xla_bytes(exe) -> int | None:
    try:
        m = exe.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                   - m.alias_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def host_peak_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 if sys.platform != "darwin" else r / 2**20  # KiB on Linux, bytes on macOS


def device_peak_mb() -> float | None:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return None
    try:
        return d.memory_stats()["peak_bytes_in_use"] / 2**20
    except Exception:  # noqa: BLE001
        return None


def stats(ts: list[float], batch: int) -> dict:
    a = np.asarray(ts) / batch
    return dict(median_ms=float(np.median(a) * 1e3), p90_ms=float(np.percentile(a, 90) * 1e3))


def images(batch: int, h: int, w: int, seed: int = 0) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Two textured [B, H, W] float32 batches (smooth noise) and all-real [B, H/8, W/8] masks."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(size=(2 * batch, h // 8 + 1, w // 8 + 1)).astype(np.float32)
    big = np.repeat(np.repeat(small, 8, axis=1), 8, axis=2)[:, :h, :w]
    big = 0.7 * big + 0.3 * rng.uniform(size=big.shape).astype(np.float32)
    mask = jnp.ones((batch, h // 8, w // 8), bool)
    return jnp.asarray(big[:batch]), jnp.asarray(big[batch:]), mask, mask


def sfm_matcher(args):
    """The matcher of an SfM benchmark's flags (--preset, --random-weights, --resize) under the `sfm` protocol."""
    from topicfm_jax import Matcher
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol

    m = Matcher.random(args.preset or "small") if args.random_weights else Matcher.default(args.preset)
    return apply_protocol(m, PROTOCOLS["sfm"], args.resize)


__all__ = ["parse_sizes", "timed", "timed_alternately", "compile_timed", "xla_bytes", "host_peak_mb",
           "device_peak_mb", "stats", "images", "sfm_matcher"]

