"""FPN backbone (the reference `FPN_8_2`): coarse 1/8 and fine 1/2 feature maps, NHWC.

Reference semantics kept exactly: conv7x7/2 -> BN -> ReLU, four stages of two ConvBlocks
(conv3x3 -> BN -> exact-erf GELU), a top-down path with bilinear x2 upsampling in the
`align_corners=True` convention, BN eps 1e-5, symmetric (torch-style) conv padding.

TopicFM+ (`plus=True`) changes three things and the names: every BatchNorm has eps 1e-6 and is named
`norm`; the stem is a ConvBlock `layer0` (conv7x7/2 -> BN -> GELU); the 1/8 and 1/2 outputs each pass
a LayerNorm over channels (eps 1e-6; `norm_outlayer3`, `norm_outlayer1`), after the top-down path.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.models.conv import Conv

BN_EPS = 1e-5
PLUS_NORM_EPS = 1e-6  # TopicFM+: every BatchNorm and the output LayerNorms


def gelu(x):
    """Exact-erf GELU (torch's default), not the tanh approximation: x/2 (1 + erf(x / sqrt 2)).

    Written with erf, the form torch's CPU kernel uses. jax.nn.gelu's erfc form keeps more relative
    accuracy far in the negative tail, where |gelu| < 1e-5 anyway, and is 2.3x slower on XLA:CPU;
    both are within 1.2e-6 of torch over [-12, 12].
    """
    half = jnp.asarray(0.5, x.dtype)
    return half * x * (1 + jax.lax.erf(x * jnp.asarray(0.5**0.5, x.dtype)))


def _interp_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] linear-interpolation weights with align_corners=True."""
    m = np.zeros((n_out, n_in), np.float32)
    if n_in == 1:
        m[:, 0] = 1.0
        return m
    src = np.arange(n_out, dtype=np.float64) * (n_in - 1) / (n_out - 1)
    i0 = np.clip(np.floor(src).astype(int), 0, n_in - 2)
    frac = (src - i0).astype(np.float32)
    m[np.arange(n_out), i0] = 1.0 - frac
    m[np.arange(n_out), i0 + 1] += frac
    return m


def _interp_matrix_dynamic(n_real, n_in: int, dtype) -> jax.Array:
    """[B, 2*n_in, n_in] align-corners x2 weights for a real extent n_real [B] inside n_in cells.

    Output rows past 2*n_real are zero, so the padded part of the map never leaks into the real part.
    """
    n = n_real.astype(jnp.float32)[:, None]
    o = jnp.arange(2 * n_in, dtype=jnp.float32)[None]
    src = o * (n - 1.0) / jnp.maximum(2.0 * n - 1.0, 1.0)
    i0 = jnp.clip(jnp.floor(src), 0.0, jnp.maximum(n - 2.0, 0.0))
    frac = jnp.where(n > 1, src - i0, 0.0)
    cols = jnp.arange(n_in, dtype=jnp.float32)[None, None]
    w = (1.0 - frac)[..., None] * (cols == i0[..., None]) + frac[..., None] * (cols == i0[..., None] + 1)
    return (w * (o < 2 * n)[..., None]).astype(dtype)


def upsample2x_align_corners(x: jax.Array, valid_hw=None) -> jax.Array:
    """Bilinear x2 upsampling, align_corners=True. [B, H, W, C] -> [B, 2H, 2W, C].

    With `valid_hw` [B, 2] (real rows, cols of this map), each image is upsampled as if it were
    its real size alone (the padding to the right and bottom is ignored).
    """
    _, h, w, _ = x.shape
    hp = jax.lax.Precision.HIGHEST
    if valid_hw is None:
        my = jnp.asarray(_interp_matrix(h, 2 * h), x.dtype)
        mx = jnp.asarray(_interp_matrix(w, 2 * w), x.dtype)
        x = jnp.einsum("oh,bhwc->bowc", my, x, precision=hp)
        return jnp.einsum("pw,bowc->bopc", mx, x, precision=hp)
    my = _interp_matrix_dynamic(valid_hw[:, 0], h, x.dtype)
    mx = _interp_matrix_dynamic(valid_hw[:, 1], w, x.dtype)
    x = jnp.einsum("boh,bhwc->bowc", my, x, precision=hp)
    return jnp.einsum("bpw,bowc->bopc", mx, x, precision=hp)


def _level_mask(valid_hw, shape, stride: int, dtype):
    """[B, h, w, 1] 1.0 inside the real part of a map at `stride`, 0.0 in the padding."""
    h, w = shape
    rh = valid_hw[:, 0] // stride
    rw = valid_hw[:, 1] // stride
    m = (jnp.arange(h)[None, :, None] < rh[:, None, None]) & (jnp.arange(w)[None, None, :] < rw[:, None, None])
    return m[..., None].astype(dtype)


class ConvBlock(nn.Module):
    """conv (kernel x kernel) -> BatchNorm -> GELU. [B, H, W, Cin] -> [B, H/stride, W/stride, features].

    `plus`: the TopicFM+ block (BatchNorm eps 1e-6, named `norm` instead of `bn`).
    """

    features: int
    stride: int = 1
    dtype: Any = None
    weight_grad: str | None = None
    precision: Any = None
    plus: bool = False
    kernel: int = 3
    conv_library: str | None = None
    bf16_gemm: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False):
        x = Conv(self.features, self.kernel, self.stride, name="conv", dtype=self.dtype, weight_grad=self.weight_grad,
                 precision=self.precision, library=self.conv_library, bf16_gemm=self.bf16_gemm)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=PLUS_NORM_EPS if self.plus else BN_EPS,
                         name="norm" if self.plus else "bn", dtype=self.dtype)(x)
        return gelu(x)


class OutConv2(nn.Module):
    """The reference `layerX_outconv2`: ConvBlock (index 0) then a plain conv3x3 (index 1)."""

    features: int
    dtype: Any = None
    weight_grad: str | None = None
    precision: Any = None
    plus: bool = False
    conv_library: str | None = None
    bf16_gemm: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False, cut=None, stride: int = 1):
        kw = dict(dtype=self.dtype, weight_grad=self.weight_grad, precision=self.precision, bf16_gemm=self.bf16_gemm)
        x = ConvBlock(self.features, name="block", plus=self.plus, conv_library=self.conv_library, **kw)(x, train)
        if cut is not None:
            x = cut(x, stride)
        return Conv(self.features, 3, name="conv", library=self.conv_library, **kw)(x)


class FPN(nn.Module):
    """FPN_8_2. Input [B, H, W, 1] (H, W multiples of 16) -> (coarse [B, H/8, W/8, d2], fine [B, H/2, W/2, d0]).

    `valid_hw` [B, 2] (optional, real image rows/cols, multiples of 16, padding at the bottom and
    right): the padded part is zeroed after every block and the upsampling uses the real extent,
    so each image's features equal those of the image alone, whatever the padding. Without it
    the network is the reference's, padding included.

    `weight_grad`: how the convolutions' kernel gradients are computed (`models.conv`; None = by
    backend, `conv_library` and shape). Training speed only. `conv_library`: the library the
    enclosing jit runs convolutions with (`utils.conv_library.compiler_options`; None = by backend).
    `precision`: the convolutions' `lax.Precision`, forward and backward (`precision.conv_precision`;
    None = the enclosing scope's). `bf16_gemm`: the convolutions as bfloat16 GEMMs instead
    (`models.conv.conv2d_bf16`; the `fast` policy on a CPU with bf16 units, `precision.uses_bf16(cfg, "conv")`).

    `plus`: the TopicFM+ backbone (see the module doc). With `valid_hw` its padding is zeroed after the
    output LayerNorms too (a LayerNorm of zeros is its bias), so the fine windows at the image border
    read zeros there, as the unfold of the image alone does.
    """

    initial_dim: int
    block_dims: tuple[int, int, int, int]
    dtype: Any = None
    weight_grad: str | None = None
    precision: Any = None
    plus: bool = False
    conv_library: str | None = None
    bf16_gemm: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False, valid_hw=None):
        d0, d1, d2, d3 = self.block_dims
        kw = dict(dtype=self.dtype, weight_grad=self.weight_grad, precision=self.precision, bf16_gemm=self.bf16_gemm)
        dt, lib = self.dtype, self.conv_library
        conv = functools.partial(Conv, library=lib, **kw)
        outconv2 = functools.partial(OutConv2, plus=self.plus, conv_library=lib, **kw)
        block = functools.partial(ConvBlock, plus=self.plus, conv_library=lib, **kw)

        def cut(h, stride):
            return h if valid_hw is None else h * _level_mask(valid_hw, h.shape[1:3], stride, h.dtype)

        def up(h, stride):
            return upsample2x_align_corners(h, None if valid_hw is None else valid_hw // stride)

        if self.plus:  # ConvBlock stem: conv7x7/2 -> BN -> GELU
            x0 = cut(block(self.initial_dim, 2, kernel=7, name="layer0")(x, train), 2)
        else:
            x = conv(self.initial_dim, 7, 2, name="conv1")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=BN_EPS, name="bn1", dtype=dt)(x)
            x0 = cut(jax.nn.relu(x), 2)

        def stage(h, dim, stride, name, out_stride):
            h = cut(block(dim, stride, name=f"{name}_0")(h, train), out_stride)
            return cut(block(dim, 1, name=f"{name}_1")(h, train), out_stride)

        x1 = stage(x0, d0, 1, "layer1", 2)  # 1/2
        x2 = stage(x1, d1, 2, "layer2", 4)  # 1/4
        x3 = stage(x2, d2, 2, "layer3", 8)  # 1/8
        x4 = stage(x3, d3, 2, "layer4", 16)  # 1/16

        x3_out = conv(d3, 1, name="layer3_outconv")(x3)
        x3_out = cut(outconv2(d2, name="layer3_outconv2")(x3_out + up(x4, 16), train, cut, 8), 8)

        x2_out = conv(d2, 1, name="layer2_outconv")(x2)
        x2_out = cut(outconv2(d1, name="layer2_outconv2")(x2_out + up(x3_out, 8), train, cut, 4), 4)

        x1_out = conv(d1, 1, name="layer1_outconv")(x1)
        x1_out = cut(outconv2(d0, name="layer1_outconv2")(x1_out + up(x2_out, 4), train, cut, 2), 2)
        if self.plus:  # per-position LayerNorms over channels on the two outputs
            x3_out = cut(channel_norm(x3_out, "norm_outlayer3", dt), 8)
            x1_out = cut(channel_norm(x1_out, "norm_outlayer1", dt), 2)
        return x3_out, x1_out


def channel_norm(x, name: str, dtype=None):
    """TopicFM+'s channels-first LayerNorm in NHWC: per position, over channels, eps 1e-6, then
    weight[c] * x + bias[c]. x [B, H, W, C] -> same. (Inside a compact module: `name` is the submodule.)"""
    return nn.LayerNorm(epsilon=PLUS_NORM_EPS, dtype=dtype, use_fast_variance=False, name=name)(x)
