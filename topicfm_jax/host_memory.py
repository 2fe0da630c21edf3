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
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# mallopt parameter numbers (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, 2**31 - 1))

_applied = False


def keep_freed_memory() -> bool:
    """Switch glibc malloc to one never-trimmed heap. True when applied (now or before).

    False (and nothing changed) off Linux/glibc or with TOPICFM_KEEP_HOST_MEMORY=0.
    """
    global _applied
    if _applied:
        return True
    if os.environ.get("TOPICFM_KEEP_HOST_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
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
