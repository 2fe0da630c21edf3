"""Which library XLA:CPU runs convolutions with: a compile option of each `jax.jit`.

XLA:CPU (jax 0.10) hands convolutions to YNNPACK by default; Eigen's are faster on the dev CPU for
every convolution of the backbone (measurements: `models.conv`). The choice is made per compiled
program through `jax.jit(..., compiler_options=compiler_options(library))`, so the train step, the
matcher and a loaded export each pass it. Needs only jax (an exported matcher loads without the
model code).
"""

from __future__ import annotations

import jax

CONV_LIBRARIES = ("eigen", "ynn")
# XLA:CPU's YNNPACK fusion types: jax 0.10.2's default list is these two plus INDIVIDUAL_CONVOLUTION, so
# this list leaves convolutions (only) to Eigen.
_YNN_FUSIONS_WITHOUT_CONV = "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"


def resolve_conv_library(library: str | None, backend: str | None = None) -> str | None:
    """The library XLA runs the convolutions with: None -> 'eigen' on CPU; None on other backends
    (whatever is asked: the choice exists on CPU only)."""
    if library is not None and library not in CONV_LIBRARIES:
        raise ValueError(f"conv_library must be one of {CONV_LIBRARIES} or None, got {library!r}")
    if (backend or jax.default_backend()) != "cpu":
        return None
    return library or "eigen"


def compiler_options(library: str | None, backend: str | None = None) -> dict[str, str] | None:
    """`jax.jit(..., compiler_options=...)` that make XLA run the convolutions with `library`
    (`resolve_conv_library`); None where nothing changes (YNNPACK on CPU, other backends)."""
    if resolve_conv_library(library, backend) == "eigen":
        return {"xla_cpu_experimental_ynn_fusion_type": _YNN_FUSIONS_WITHOUT_CONV}
    return None
