"""2-D convolution, NHWC x HWIO: which library runs it on CPU, and how its kernel gradient is computed.

The library (`BackboneConfig.conv_library`, `utils.conv_library.compiler_options`): XLA:CPU (jax 0.10) hands
convolutions to YNNPACK by default. On the 2-core dev CPU (Sapphire Rapids, AVX-512) Eigen's
convolutions are faster for every conv of the backbone, above all the kernel gradients: at batch 4
images of 240x320 the lite backbone's kernel gradients take 1314 ms with YNNPACK and 504 ms with Eigen,
outdoor's 4563 and 1362; the forward 294 -> 212 (lite) and 961 -> 809 ms (outdoor); the input
gradient 286 -> 237 and 989 -> 852 ms. `conv_library=None` picks Eigen on CPU; the choice is a
compile option, so every `jax.jit` that runs the model passes `compiler_options(...)`. On other
backends it is no option at all.

The kernel gradient (`BackboneConfig.conv_weight_grad`):

- `xla`: the library's own (a convolution of the input with the output gradient);
- `gemm`: one matrix product per kernel tap, `dK[i, j] = X_ij^T G`, where `X_ij` [B*Ho*Wo, Cin]
  is the (strided) view of the zero-padded input seen by tap (i, j) and `G` [B*Ho*Wo, Cout] the
  output gradient. A 1x1 kernel is a single product; a kernel with few input taps (the 7x7 stem
  on a gray image: 49) is one product of the stacked views (im2col) instead.

Both give the same gradient up to float32 summation order. `weight_grad=None` picks by backend,
library and shape (`gemm_pays`): on CPU `gemm` where it measured faster than the library's own,
`xla` elsewhere and on other backends. With Eigen that is the 1x1 convs and the stem (outdoor's
1x1 kernel gradients 29 -> 13 ms, 65 -> 29 ms; Eigen's own wins every 3x3 conv); with YNNPACK also
the strided convs and the 3x3 convs with at least 96 x 96 channels.

bfloat16 GEMMs (`conv2d(..., bf16_gemm=True)`, `conv2d_bf16`; the `fast` precision policy on a CPU with
bf16 units, `topicfm_jax.precision`): XLA:CPU computes a bfloat16 convolution as a float32 one (it
converts the operands first), but it hands bf16 x bf16 -> f32 dots to YNNPACK, which runs them on the
CPU's bf16 units (AVX512-BF16, AMX) at 2-3x its float32 GEMM rate. So the convolution is written as
dots, with float32 accumulation:

- a stride-1 k x k conv is ONE GEMM over the zero-padded input flattened to rows (`_shifted_taps`):
  Z = X [B * Hp * Wp, Cin] x [Cin, k * k * Cout], then out = sum over the taps (i, j) of Z's block of
  tap (i, j) read i * Wp + j rows further on (a shifted slice, fused with the sum, BatchNorm and GELU
  that follow). Each output row computes Wp - Wo extra columns, cut off (0.6% at 320 px wide);
- a stride-s conv is s^2 such convs, one per phase (p, q) of the input (rows p::s, cols q::s) with the
  kernel's taps (p::s, q::s), summed: no multiply-add is wasted;
- a 1x1 conv is one GEMM; a conv with fewer than `MIN_GEMM_CIN` input channels (the 7x7 stem on a gray
  image) stays an XLA convolution in float32, as GEMMs with K = Cin would gain nothing.

Measured on the dev CPU (2-core EPYC, avx512_bf16, shared: load 8), each conv of the lite backbone at
640x480 with the GELU after, one image, alternated: 621 ms in all as float32 convolutions, 432 ms as
these GEMMs (the 1/2-resolution 3x3 convs 69-108 -> 44-64 ms, the strided ones 0.5-0.9x); the whole
backbone of a 512x640 image 444 -> 364 ms of CPU time: the shifted sums read a product nine times the
output (its temporaries double: 84 -> 185 MB).

Tried for the stride-1 convs and measured slower (lite, 2 x 240x320x64 -> 64, with the GELU after):
im2col (one GEMM with K = 9 Cin over the stacked tap views, 1.0-1.2x the float32 convolution: XLA:CPU
concatenates slowly, and converts bf16 copies to float32 and back; as uint16 bit patterns faster, still
not enough), per-tap GEMMs with K = Cin accumulated (2-3x slower: nine skinny GEMMs and nine float32
outputs), Z in bfloat16 (2x slower: XLA rounds a float32 result), blocks of 8-24 rows in a `lax.map`
(1.1-1.8x slower than the whole map), the horizontal taps stacked as channels and only the vertical
ones shifted (about the same) and XNNPACK, oneDNN or Eigen for the dots (no bf16 kernels there: float32
speed). Their gradients are JAX's own (the shifted sums' transposes and float32 GEMMs): a training step
through them took 2.9x the float32 step, so training keeps `exact`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from topicfm_jax.utils.conv_library import resolve_conv_library

WeightGrad = Literal["xla", "gemm"]
WEIGHT_GRADS = ("xla", "gemm")
_DN = ("NHWC", "HWIO", "NHWC")
_IM2COL_TAPS = 64  # at most this many input taps (kh * kw * Cin): one product of the stacked views
MIN_GEMM_CIN = 8  # `conv2d_bf16`: convs with fewer input channels stay XLA convolutions (the gray stem)


def gemm_pays(kernel: int, stride: int, cin: int, cout: int, library: str = "eigen") -> bool:
    """Whether the GEMM kernel gradient measured faster than the library's own on CPU for this conv.
    Eigen: 1x1 convs and the stem. YNNPACK: also the strided convs and the 3x3 convs with at least
    96 x 96 channels (with 64 channels per side the tap products are too skinny for the CPU's GEMM)."""
    if kernel == 1 or cin * kernel * kernel <= _IM2COL_TAPS:
        return True
    return library == "ynn" and (stride > 1 or cin * cout >= 96 * 96)


def resolve_weight_grad(weight_grad: str | None, kernel: int = 3, stride: int = 1, cin: int = 96,
                        cout: int = 96, library: str | None = None) -> str:
    """None -> by backend, library and shape ('gemm' on CPU where `gemm_pays`, else 'xla'); an
    explicit choice is checked and kept."""
    if weight_grad is None:
        lib = resolve_conv_library(library)
        return "gemm" if lib is not None and gemm_pays(kernel, stride, cin, cout, lib) else "xla"
    if weight_grad not in WEIGHT_GRADS:
        raise ValueError(f"conv weight_grad must be one of {WEIGHT_GRADS} or None, got {weight_grad!r}")
    return weight_grad


def _conv(x, kernel, stride: int, pad: int, precision=None):
    return lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=_DN,
                                    precision=precision)


def kernel_grad_gemm(x, g, kernel_hw: tuple[int, int], stride: int, pad: int, precision=None):
    """Kernel gradient of `_conv` as one GEMM per tap (products at `precision`).

    x [B, H, W, Cin] (the conv input), g [B, Ho, Wo, Cout] (the output gradient)
    -> [kh, kw, Cin, Cout].
    """
    kh, kw = kernel_hw
    b, ho, wo, co = g.shape
    ci = x.shape[-1]
    gf = g.reshape(-1, co)
    contract = (((0,), (0,)), ((), ()))
    if (kh, kw) == (1, 1) and pad == 0:
        xs = x[:, : stride * (ho - 1) + 1 : stride, : stride * (wo - 1) + 1 : stride]
        return lax.dot_general(xs.reshape(-1, ci), gf, contract, precision=precision).reshape(1, 1, ci, co)
    xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    views = [lax.slice(xp, (0, i, j, 0), (b, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, ci),
                       (1, stride, stride, 1)) for i in range(kh) for j in range(kw)]
    if kh * kw * ci <= _IM2COL_TAPS:
        patches = jnp.stack(views, axis=3).reshape(-1, kh * kw * ci)
        return lax.dot_general(patches, gf, contract, precision=precision).reshape(kh, kw, ci, co)
    taps = [lax.dot_general(v.reshape(-1, ci), gf, contract, precision=precision) for v in views]
    return jnp.stack(taps).reshape(kh, kw, ci, co)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_gemm_grad(x, kernel, stride: int, pad: int, precision):
    return _conv(x, kernel, stride, pad, precision)


def _fwd(x, kernel, stride, pad, precision):
    return _conv(x, kernel, stride, pad, precision), (x, kernel)


def _bwd(stride, pad, precision, res, g):
    # traced outside the caller's precision scope: every product takes `precision` explicitly
    x, kernel = res
    (dx,) = jax.linear_transpose(lambda t: _conv(t, kernel, stride, pad, precision), x)(g)
    dk = kernel_grad_gemm(x, g, kernel.shape[:2], stride, pad, precision).astype(kernel.dtype)
    return dx, dk


_conv_gemm_grad.defvjp(_fwd, _bwd)


def _bf16_dot(a, b):
    """a [..., K] x b [K, N] -> [..., N] in float32, bfloat16 operands."""
    return lax.dot_general(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), (((a.ndim - 1,), (0,)), ((), ())),
                           preferred_element_type=jnp.float32)


def _shifted_taps(xp, kernel, ho: int, wo: int):
    """Valid stride-1 convolution as one GEMM and shifted sums (see the module doc).

    xp [B, Hp, Wp, Cin] (already padded; Hp >= ho + kh: one spare row, Wp >= wo + kw - 1), kernel
    [kh, kw, Cin, Cout] -> float32 [B, ho, wo, Cout]: out[y, x] = sum_ij xp[y + i, x + j] kernel[i, j].
    """
    kh, kw, ci, co = kernel.shape
    b, hp, wp, _ = xp.shape
    taps = kernel.transpose(2, 0, 1, 3).reshape(ci, kh * kw * co)
    z = _bf16_dot(xp.reshape(b, hp * wp, ci), taps).reshape(b, hp * wp, kh * kw, co)
    n = ho * wp  # output rows of width wp; the last wp - wo columns of each wrap into the next row
    parts = [lax.slice_in_dim(z[:, :, i * kw + j], i * wp + j, i * wp + j + n, axis=1)
             for i in range(kh) for j in range(kw)]
    return functools.reduce(jnp.add, parts).reshape(b, ho, wp, co)[:, :, :wo]


def conv2d_bf16(x, kernel, stride: int = 1, pad: int = 0):
    """`conv2d`'s value from bfloat16 GEMMs with float32 accumulation (see the module doc).

    x [B, H, W, Cin], kernel [kh, kw, Cin, Cout] -> [B, Ho, Wo, Cout] in the operands' dtype (float32
    stays float32). Within bf16 rounding of the float32 convolution: the operands are rounded to 8-bit
    mantissas, the sums are float32. Differentiable (JAX differentiates the dots and slices).
    """
    kh, kw, ci, co = kernel.shape
    out_dtype = jnp.result_type(x, kernel)
    if ci < MIN_GEMM_CIN:
        return _conv(x, kernel, stride, pad)
    b, h, w, _ = x.shape
    s = stride
    ho, wo = (h + 2 * pad - kh) // s + 1, (w + 2 * pad - kw) // s + 1
    if kh == kw == 1 and pad == 0:
        xs = x[:, : s * (ho - 1) + 1 : s, : s * (wo - 1) + 1 : s] if s > 1 else x
        return _bf16_dot(xs, kernel[0, 0]).astype(out_dtype)
    # phase (p, q): rows p + s r, cols q + s c of the padded input, with the taps kernel[p::s, q::s];
    # it needs ho + A rows (one spare, see `_shifted_taps`) and wo + B - 1 columns for A x B taps
    phases = [(p, q, len(range(p, kh, s)), len(range(q, kw, s))) for p in range(s) for q in range(s)]
    phases = [ph for ph in phases if ph[2] and ph[3]]
    rows = max(p + s * (ho + a - 1) + 1 for p, _, a, _ in phases)
    cols = max(q + s * (wo + c - 2) + 1 for _, q, _, c in phases)
    xp = jnp.pad(x.astype(jnp.bfloat16), ((0, 0), (pad, max(rows - h - pad, 0)), (pad, max(cols - w - pad, 0)), (0, 0)))
    parts = [_shifted_taps(xp[:, p::s, q::s][:, : ho + a, : wo + c - 1], kernel[p::s, q::s], ho, wo)
             for p, q, a, c in phases]
    return functools.reduce(jnp.add, parts).astype(out_dtype)


def conv2d(x, kernel, stride: int = 1, pad: int = 0, weight_grad: str | None = None, precision=None,
           library: str | None = None, bf16_gemm: bool = False):
    """Convolution with symmetric zero padding. x [B, H, W, Cin], kernel [kh, kw, Cin, Cout]
    -> [B, (H + 2 pad - kh) // stride + 1, (W + 2 pad - kw) // stride + 1, Cout].

    `weight_grad` ('xla', 'gemm', None = by backend, library and shape) only changes how the kernel
    gradient is computed (see the module doc); the value and the input gradient are the same.
    `library`: the one the enclosing jit runs convolutions with (None = by backend), which the
    choice of `weight_grad=None` depends on; it does not set it (`compiler_options` does).
    `precision`: a `lax.Precision` for the forward and every backward product (None: the scope's).
    `bf16_gemm`: compute it as bfloat16 GEMMs instead (`conv2d_bf16`; `weight_grad` and `precision`
    then do not apply).
    """
    if bf16_gemm:
        return conv2d_bf16(x, kernel, stride, pad)
    kh, _, ci, co = kernel.shape
    if resolve_weight_grad(weight_grad, kh, stride, ci, co, library) == "gemm":
        return _conv_gemm_grad(x, kernel, stride, pad, precision)
    return _conv(x, kernel, stride, pad, precision)


class Conv(nn.Module):
    """Bias-free square convolution with torch-style symmetric padding `kernel // 2`.

    The parameter (`kernel` [k, k, Cin, features], LeCun-normal, float32) is the one `nn.Conv`
    makes, under the same name and with the same initial values, so checkpoints are unchanged.
    Inputs and kernel are cast to `dtype` when given (as `nn.Conv` does). `bf16_gemm`: computed as
    bfloat16 GEMMs (`conv2d_bf16`).
    """

    features: int
    kernel: int
    stride: int = 1
    dtype: Any = None
    weight_grad: str | None = None
    precision: Any = None
    library: str | None = None
    bf16_gemm: bool = False

    @nn.compact
    def __call__(self, x):
        k = self.param("kernel", nn.initializers.lecun_normal(),
                       (self.kernel, self.kernel, x.shape[-1], self.features), jnp.float32)
        x, k = nn.dtypes.promote_dtype(x, k, dtype=self.dtype)
        return conv2d(x, k, self.stride, self.kernel // 2, self.weight_grad, self.precision, self.library,
                      self.bf16_gemm)


def conv_shapes(initial_dim: int, block_dims: Sequence[int], hw: tuple[int, int]) -> list[tuple]:
    """The backbone's convolutions at input size hw: (name, (H, W, Cin), kernel, stride, Cout), for
    tests and benchmarks."""
    d0, d1, d2, d3 = block_dims
    h, w = hw
    out = [("conv1", (h, w, 1), 7, 2, initial_dim)]
    cin, s = initial_dim, 2
    for name, dim, stride in (("layer1", d0, 1), ("layer2", d1, 2), ("layer3", d2, 2), ("layer4", d3, 2)):
        out.append((f"{name}_0", (h // s, w // s, cin), 3, stride, dim))
        s *= stride
        out.append((f"{name}_1", (h // s, w // s, dim), 3, 1, dim))
        cin = dim
    for name, cin_, cmid, s in (("layer3", d2, d3, 8), ("layer2", d1, d2, 4), ("layer1", d0, d1, 2)):
        cout = {8: d2, 4: d1, 2: d0}[s]
        out.append((f"{name}_outconv", (h // s, w // s, cin_), 1, 1, cmid))
        out.append((f"{name}_outconv2.block", (h // s, w // s, cmid), 3, 1, cout))
        out.append((f"{name}_outconv2.conv", (h // s, w // s, cout), 3, 1, cout))
    return out
