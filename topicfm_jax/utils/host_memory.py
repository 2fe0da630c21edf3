"""Keep freed host memory inside the process, so XLA:CPU's large buffers are not faulted in on every call.

XLA:CPU allocates each call's temporaries and outputs with malloc. glibc hands blocks over 32 MB to
fresh `mmap`s and gives them back with `munmap` on free, and its per-thread arenas give back whole
heaps, so every call page-faults its buffers in again: about 120k faults (~470 MB) per 640x480
pair for the backbone alone, 10% of its time on the dev CPU. `keep_freed_memory()` tells glibc to
serve every block from one heap that it never trims; once the heap has grown to the working size
(the first few calls), freed blocks are reused and nothing is faulted in.
The cost is that the process keeps its peak memory (about +0.5 GB resident at 640x480).

It only works before JAX starts its thread pool (the first computation): thread arenas made
before it keep their behaviour. The `topicfm-jax` command, `eval.py`, `train.py` and the
benchmarks call it first thing. In your own program call it before any JAX computation, or start
Python with the same settings in the environment:
`GLIBC_TUNABLES=glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647`.
`TOPICFM_KEEP_HOST_MEMORY=0` turns it off.

It is for XLA:CPU only: on GPUs and TPUs the host holds no per-call buffers of that size, and a
process that keeps its peak would only hold memory. So it applies only when JAX is going to compute
on the CPU (`expected_platform`), which it decides without starting a JAX backend (starting one early
would create the thread pool first, or claim GPU memory before the program has configured JAX):
backends already started are asked; otherwise JAX's configured platforms (`JAX_PLATFORMS`,
`jax.config.update("jax_platforms", ...)`) decide; with none configured, an installed accelerator
plugin (a `jax_plugins` package such as jax-cuda12-plugin, or libtpu) whose device is present
(/dev/nvidia0, /dev/kfd, /dev/accel0 or /dev/vfio) means an accelerator. `TOPICFM_KEEP_HOST_MEMORY=1`
applies it on any backend.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import importlib.metadata
import importlib.util
import os
import pkgutil
import sys

# mallopt parameter numbers (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1))

_applied = False


# an installed accelerator plugin -> device files that show its device is present
_DEVICE_FILES = {"cuda": ("/dev/nvidia[0-9]*",), "rocm": ("/dev/kfd",), "tpu": ("/dev/accel[0-9]*", "/dev/vfio/[0-9]*")}


def installed_accelerator_plugins() -> list[str]:
    """Names of the PJRT plugins JAX would load (the `jax_plugins` entry points and namespace
    package, and libtpu), found without importing them."""
    names = [ep.name for ep in importlib.metadata.entry_points(group="jax_plugins")]
    try:
        spec = importlib.util.find_spec("jax_plugins")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        names += [m.name for m in pkgutil.iter_modules(spec.submodule_search_locations)]
    if importlib.util.find_spec("libtpu") is not None:
        names.append("libtpu")
    return sorted(set(names))


def _plugin_kind(name: str) -> str | None:
    n = name.lower()
    return next((k for k in _DEVICE_FILES if k in n), None)


def expected_platform(environ=None, plugins=None, exists=None) -> str:
    """'cpu' or 'accelerator': where JAX is going to compute, decided without starting a backend.

    1. Backends already started: the default backend. 2. Platforms configured (`jax.config`'s
    jax_platforms if jax is imported, else JAX_PLATFORMS / JAX_PLATFORM_NAME): 'cpu' when the first
    is the CPU. 3. Otherwise 'accelerator' when an installed plugin's device is present (a plugin of
    unknown kind counts as present). `environ`, `plugins` and `exists` (a glob -> bool test) replace
    the process's for tests.
    """
    env = os.environ if environ is None else environ
    jax = sys.modules.get("jax") if environ is None else None
    configured = None
    if jax is not None:
        try:
            from jax._src import xla_bridge

            if xla_bridge._backends:  # started: asking costs nothing more
                return "cpu" if jax.default_backend() == "cpu" else "accelerator"
            configured = jax.config.jax_platforms or getattr(jax.config, "jax_platform_name", None)
        except Exception:  # noqa: BLE001 - private API moved: fall back to the environment
            configured = None
    configured = configured or env.get("JAX_PLATFORMS") or env.get("JAX_PLATFORM_NAME")
    if configured:
        first = configured.split(",")[0].strip().lower()
        return "cpu" if first in ("cpu", "host") else "accelerator"
    exists = exists or (lambda pattern: bool(glob.glob(pattern)))
    for name in installed_accelerator_plugins() if plugins is None else plugins:
        kind = _plugin_kind(name)
        if kind is None or any(exists(pattern) for pattern in _DEVICE_FILES[kind]):
            return "accelerator"
    return "cpu"


def keep_freed_memory() -> bool:
    """Switch glibc malloc to one never-trimmed heap, when JAX computes on the CPU. True when applied
    (now or before).

    False (and nothing changed) off Linux/glibc, with TOPICFM_KEEP_HOST_MEMORY=0, or when JAX is going
    to run on a GPU/TPU (`expected_platform`; TOPICFM_KEEP_HOST_MEMORY=1 applies it there too).
    """
    global _applied
    if _applied:
        return True
    setting = os.environ.get("TOPICFM_KEEP_HOST_MEMORY", "")
    if setting == "0" or not sys.platform.startswith("linux"):
        return False
    if setting != "1" and expected_platform() != "cpu":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        if not hasattr(libc, "gnu_get_libc_version"):  # musl and others have no mallopt semantics
            return False
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    _applied = all(mallopt(param, value) == 1 for param, value in _SETTINGS)
    return _applied
