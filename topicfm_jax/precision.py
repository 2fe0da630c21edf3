"""The precision policy (`ModelConfig.precision`): how the network's products are computed.

exact (the default)
    Every dot and convolution at `Precision.HIGHEST`, the coarse similarity in float32. On GPUs and
    TPUs float32 products are otherwise rounded (TF32 on NVIDIA Ampere and later, one bfloat16 pass on
    TPU), which the parity tolerances do not allow; XLA:CPU computes float32 products exactly at any
    precision, so on a CPU `exact` costs nothing. What the parity fixtures and their tests use.
fast
    The backend's default precision for every dot and convolution; bfloat16 products with float32
    accumulation in the GEMMs where that was measured safe (`BF16_PRODUCTS`: the TopicFormer's and the
    fine transformer's dense layers, the seed layers' key GEMMs and the coarse similarity); the
    similarity's operands in the compute dtype (no float32 copy). Activations stay in the compute
    dtype (`ModelConfig.compute_dtype`), so `fast` with float32 keeps LayerNorm, softmax and the
    log-sum-exp in float32. What it changes on the shipped model: docs/matching.md, "Precision".

    On a CPU with bfloat16 units (`cpu_bf16`: AVX512-BF16 or AMX-BF16, `utils.cpu_features`) `fast`
    also computes the backbone's convolutions as bfloat16 GEMMs with float32 accumulation
    (`CPU_BF16_PRODUCTS`, `models.conv.conv2d_bf16`): XLA:CPU runs a bf16 convolution as a float32 one,
    but its bf16 dots on those units. Elsewhere (a CPU without them, GPUs, TPUs) `fast` is the above.
    `ModelConfig.cpu_bf16` (None: detect; True / False: force) and the environment variable
    TOPICFM_CPU_BF16=1/0 (read once per process, for the None case) override the detection.

The model applies the policy through `scope(cfg)`, a `jax.default_matmul_precision` context around
everything it traces (every dot and convolution without an explicit precision takes it),
`dot_precision` for the products that state theirs, `dense_kwargs` for its `nn.Dense` layers and
`product_operands` for the raw GEMMs. A backbone that sets its convolutions' precision itself takes
`conv_precision(cfg)`, and `uses_bf16(cfg, "conv")` says whether its convolutions are bf16 GEMMs.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from topicfm_jax.utils import cpu_features
from topicfm_jax.utils.chunks import platform_kind

POLICIES = ("exact", "fast")
# where `fast` multiplies in bfloat16 (float32 accumulation); measured on the shipped model (docs/matching.md)
BF16_PRODUCTS = frozenset({"dense", "seed_keys", "similarity"})
# where `fast` multiplies in bfloat16 only on a CPU with bf16 units (`cpu_bf16`)
CPU_BF16_PRODUCTS = frozenset({"conv"})
_SCOPE = {"exact": "highest", "fast": "default"}


def policy(cfg_or_policy) -> str:
    """'exact' or 'fast' from a ModelConfig (its `precision`) or a policy name."""
    p = cfg_or_policy if isinstance(cfg_or_policy, str) else cfg_or_policy.precision
    if p not in POLICIES:
        raise ValueError(f"precision policy must be one of {POLICIES}, got {p!r}")
    return p


def dot_precision(cfg_or_policy) -> jax.lax.Precision | None:
    """`precision=` for a dot: HIGHEST under 'exact', None (the backend's default) under 'fast'."""
    return jax.lax.Precision.HIGHEST if policy(cfg_or_policy) == "exact" else None


def conv_precision(cfg_or_policy) -> jax.lax.Precision | None:
    """`precision=` for the backbone's convolutions (`nn.Conv(..., precision=conv_precision(cfg))`).

    The same as `dot_precision`; `scope` already gives convolutions without an explicit precision this
    value, so passing it only makes it explicit."""
    return dot_precision(cfg_or_policy)


def scope(cfg_or_policy):
    """Context manager: dots and convolutions traced inside without an explicit precision take the
    policy's (HIGHEST / the backend's default). The model enters it in each of its entry points."""
    return jax.default_matmul_precision(_SCOPE[policy(cfg_or_policy)])


def bf16_products(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kw):
    """`lax.dot_general` on bfloat16 copies of the operands, accumulated in float32; the result in the
    operands' dtype (a float32 layer stays float32, a bfloat16 one bfloat16)."""
    out_dtype = jnp.result_type(lhs, rhs)
    out = jax.lax.dot_general(lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16), dimension_numbers,
                              preferred_element_type=jnp.float32, **kw)
    return out.astype(out_dtype)


def cpu_bf16(cfg_or_policy=None, platform: str | None = None) -> bool:
    """Whether the CPU_BF16_PRODUCTS are bfloat16 GEMMs for this config: its `cpu_bf16` when set (True /
    False force it, wherever the program runs), else whether `platform` (None: JAX's default backend)
    is a CPU with bf16 units (`utils.cpu_features.cpu_bf16`, TOPICFM_CPU_BF16). Says nothing of the
    policy (`uses_bf16` asks both); a policy name has no `cpu_bf16` of its own (None)."""
    forced = getattr(cfg_or_policy, "cpu_bf16", None)
    if forced is not None:
        return bool(forced)
    return platform_kind(platform) == "cpu" and cpu_features.cpu_bf16()


def resolve_cpu_bf16(cfg, platform: str | None = None):
    """`cfg` with `cpu_bf16` decided for a program lowered for `platform` (None: the default backend), which
    need not be the running one (`inference.export`): False for an accelerator whatever cfg says, else
    cfg's own value or, when None, this machine's CPU (`cpu_bf16`)."""
    value = cpu_bf16(cfg, platform) if platform_kind(platform) == "cpu" else False
    return dataclasses.replace(cfg, cpu_bf16=value)


def uses_bf16(cfg_or_policy, site: str) -> bool:
    """Whether `site` (a name of BF16_PRODUCTS or CPU_BF16_PRODUCTS) multiplies in bfloat16 under this
    policy (the CPU_BF16_PRODUCTS only where `cpu_bf16`)."""
    if policy(cfg_or_policy) != "fast":
        return False
    return site in BF16_PRODUCTS or (site in CPU_BF16_PRODUCTS and cpu_bf16(cfg_or_policy))


def dense_kwargs(cfg_or_policy) -> dict[str, Any]:
    """Keyword arguments for the transformers' `nn.Dense` layers under the policy."""
    if uses_bf16(cfg_or_policy, "dense"):
        return dict(dot_general=bf16_products)
    return dict(precision=dot_precision(cfg_or_policy))


def product_operands(cfg_or_policy, site: str, *xs, exact_dtype=None):
    """Operands for a raw GEMM at `site`: bfloat16 under 'fast' where measured safe, else cast to
    `exact_dtype` (None: unchanged). Use with `preferred_element_type=jnp.float32`."""
    if uses_bf16(cfg_or_policy, site):
        return tuple(x.astype(jnp.bfloat16) for x in xs)
    return xs if exact_dtype is None else tuple(x.astype(exact_dtype) for x in xs)


def policy_method(method):
    """Decorator for model methods: run the body inside `scope(self.cfg)`."""

    @functools.wraps(method)
    def wrapped(self, *args, **kw):
        with scope(self.cfg):
            return method(self, *args, **kw)

    return wrapped


__all__ = ["POLICIES", "BF16_PRODUCTS", "CPU_BF16_PRODUCTS", "policy", "dot_precision", "conv_precision", "scope",
           "bf16_products", "cpu_bf16", "resolve_cpu_bf16", "uses_bf16", "dense_kwargs", "product_operands",
           "policy_method"]
