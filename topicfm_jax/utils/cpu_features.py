"""Whether the host CPU has bfloat16 matrix units: what the `fast` precision policy asks before it moves the
backbone's convolutions to bfloat16 GEMMs (`topicfm_jax.precision`).

x86 CPUs say so in the `flags` line of /proc/cpuinfo: `avx512_bf16` (AVX512-BF16: AMD Zen 4 and later,
Intel Cooper Lake, Sapphire Rapids) or `amx_bf16` (AMX tiles: Intel Sapphire Rapids and later). XLA:CPU
runs bf16 x bf16 -> f32 GEMMs on them 2-3x faster than float32 GEMMs. Elsewhere (no /proc/cpuinfo:
macOS, Windows; other architectures) the answer is no: bf16 GEMMs would be emulated there, slower than
float32.

`TOPICFM_CPU_BF16=1` (or `on`, `true`, `yes`) forces yes, `=0` (`off`, `false`, `no`) forces no, unset or
empty detects. It is read once per process, at the first question (`cpu_bf16`); a program that wants to
choose per model sets `ModelConfig.cpu_bf16` instead. Needs nothing but the standard library.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping

ENV = "TOPICFM_CPU_BF16"
CPUINFO = "/proc/cpuinfo"
BF16_FLAGS = ("avx512_bf16", "amx_bf16")  # either one gives bf16 dot products in hardware
_YES = ("1", "on", "true", "yes")
_NO = ("0", "off", "false", "no")


class CpuFeatureError(ValueError):
    """A TOPICFM_CPU_BF16 value that is neither on nor off."""


@dataclasses.dataclass(frozen=True)
class Bf16Support:
    """The answer and where it came from.

    available: whether the bf16 GEMM path is used; flags: the BF16_FLAGS the CPU lists (empty when none
    or unknown); source: 'cpuinfo' (detected), 'env' (TOPICFM_CPU_BF16 forced it) or 'none' (no
    /proc/cpuinfo to read: not Linux)."""

    available: bool
    flags: tuple[str, ...]
    source: str

    def describe(self) -> str:
        """One line for logs and benchmarks, e.g. 'yes (avx512_bf16, from /proc/cpuinfo)'."""
        what = ", ".join(self.flags) if self.flags else "no bf16 flags"
        how = {"cpuinfo": f"from {CPUINFO}", "env": f"forced by {ENV}", "none": f"no {CPUINFO}"}[self.source]
        return f"{'yes' if self.available else 'no'} ({what}, {how})"


def parse_flags(cpuinfo: str) -> frozenset[str]:
    """Every CPU feature flag named in /proc/cpuinfo text (the `flags` lines of x86, `Features` of ARM),
    lower case. Unknown text gives an empty set."""
    out: set[str] = set()
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip().lower() in ("flags", "features"):
            out.update(value.lower().split())
    return frozenset(out)


def bf16_flags(flags) -> tuple[str, ...]:
    """The bf16 matrix-unit flags among `flags`, in BF16_FLAGS order."""
    return tuple(f for f in BF16_FLAGS if f in flags)


def env_override(environ: Mapping[str, str] | None = None) -> bool | None:
    """TOPICFM_CPU_BF16 as True / False, or None when unset or empty (detect). CpuFeatureError otherwise."""
    raw = (os.environ if environ is None else environ).get(ENV, "").strip().lower()
    if not raw:
        return None
    if raw in _YES:
        return True
    if raw in _NO:
        return False
    raise CpuFeatureError(f"{ENV}={raw!r}: use 1 to force the bfloat16 GEMM path on, 0 to force it off, or leave it "
                          "unset to detect it from the CPU")


def detect_bf16(cpuinfo_path: str = CPUINFO, environ: Mapping[str, str] | None = None) -> Bf16Support:
    """Bf16Support from TOPICFM_CPU_BF16 if set, else from the CPU's flags in `cpuinfo_path`."""
    try:
        with open(cpuinfo_path, encoding="utf-8", errors="replace") as f:
            flags, source = bf16_flags(parse_flags(f.read())), "cpuinfo"
    except OSError:
        flags, source = (), "none"
    forced = env_override(environ)
    if forced is not None:
        return Bf16Support(forced, flags, "env")
    return Bf16Support(bool(flags), flags, source)


@functools.cache
def bf16_support() -> Bf16Support:
    """`detect_bf16()` for this process, computed once."""
    return detect_bf16()


def cpu_bf16() -> bool:
    """Whether this process's CPU multiplies in bfloat16 in hardware (or TOPICFM_CPU_BF16 says so)."""
    return bf16_support().available


__all__ = ["ENV", "BF16_FLAGS", "Bf16Support", "CpuFeatureError", "parse_flags", "bf16_flags", "env_override",
           "detect_bf16", "bf16_support", "cpu_bf16"]
