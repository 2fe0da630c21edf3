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
    log-sum-exp in float32. What it changes on the shipped model: README, "Precision".

The model applies the policy through `scope(cfg)`, a `jax.default_matmul_precision` context around
everything it traces (every dot and convolution without an explicit precision takes it),
`dot_precision` for the products that state theirs, `dense_kwargs` for its `nn.Dense` layers and
`product_operands` for the raw GEMMs. A backbone that sets its convolutions' precision itself takes
`conv_precision(cfg)`.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

POLICIES = ("exact", "fast")
# where `fast` multiplies in bfloat16 (float32 accumulation); measured on the shipped model (README)
BF16_PRODUCTS = frozenset({"dense", "seed_keys", "similarity"})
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


def uses_bf16(cfg_or_policy, site: str) -> bool:
    """Whether `site` (one of BF16_PRODUCTS' names) multiplies in bfloat16 under this policy."""
    return policy(cfg_or_policy) == "fast" and site in BF16_PRODUCTS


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


__all__ = ["POLICIES", "BF16_PRODUCTS", "policy", "dot_precision", "conv_precision", "scope", "bf16_products",
           "uses_bf16", "dense_kwargs", "product_operands", "policy_method"]
