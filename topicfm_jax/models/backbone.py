"""FPN backbone (the reference `FPN_8_2`): coarse 1/8 and fine 1/2 feature maps, NHWC.

Reference semantics kept exactly: conv7x7/2 -> BN -> ReLU, four stages of two ConvBlocks
(conv3x3 -> BN -> exact-erf GELU), a top-down path with bilinear x2 upsampling in the
`align_corners=True` convention, BN eps 1e-5, symmetric (torch-style) conv padding.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

BN_EPS = 1e-5


def gelu(x):
    """Exact-erf GELU (torch's default), not the tanh approximation."""
    return jax.nn.gelu(x, approximate=False)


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


def upsample2x_align_corners(x: jax.Array) -> jax.Array:
    """Bilinear x2 upsampling, align_corners=True. [B, H, W, C] -> [B, 2H, 2W, C]."""
    _, h, w, _ = x.shape
    my = jnp.asarray(_interp_matrix(h, 2 * h), x.dtype)
    mx = jnp.asarray(_interp_matrix(w, 2 * w), x.dtype)
    hp = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,bhwc->bowc", my, x, precision=hp)
    return jnp.einsum("pw,bowc->bopc", mx, x, precision=hp)


def conv(features: int, kernel: int, stride: int = 1, name: str | None = None, dtype: Any = None) -> nn.Conv:
    pad = kernel // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=False,
        name=name,
        dtype=dtype,
    )


class ConvBlock(nn.Module):
    """conv3x3 -> BatchNorm -> GELU. [B, H, W, Cin] -> [B, H/stride, W/stride, features]."""

    features: int
    stride: int = 1
    dtype: Any = None

    @nn.compact
    def __call__(self, x, train: bool = False):
        x = conv(self.features, 3, self.stride, name="conv", dtype=self.dtype)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=BN_EPS, name="bn", dtype=self.dtype)(x)
        return gelu(x)


class OutConv2(nn.Module):
    """The reference `layerX_outconv2`: ConvBlock (index 0) then a plain conv3x3 (index 1)."""

    features: int
    dtype: Any = None

    @nn.compact
    def __call__(self, x, train: bool = False):
        x = ConvBlock(self.features, name="block", dtype=self.dtype)(x, train)
        return conv(self.features, 3, name="conv", dtype=self.dtype)(x)


class FPN(nn.Module):
    """FPN_8_2. Input [B, H, W, 1] (H, W multiples of 16) -> (coarse [B, H/8, W/8, d2], fine [B, H/2, W/2, d0])."""

    initial_dim: int
    block_dims: tuple[int, int, int, int]
    dtype: Any = None

    @nn.compact
    def __call__(self, x, train: bool = False):
        d0, d1, d2, d3 = self.block_dims
        dt = self.dtype
        x = conv(self.initial_dim, 7, 2, name="conv1", dtype=dt)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=BN_EPS, name="bn1", dtype=dt)(x)
        x0 = jax.nn.relu(x)

        def stage(h, dim, stride, name):
            h = ConvBlock(dim, stride, name=f"{name}_0", dtype=dt)(h, train)
            return ConvBlock(dim, 1, name=f"{name}_1", dtype=dt)(h, train)

        x1 = stage(x0, d0, 1, "layer1")  # 1/2
        x2 = stage(x1, d1, 2, "layer2")  # 1/4
        x3 = stage(x2, d2, 2, "layer3")  # 1/8
        x4 = stage(x3, d3, 2, "layer4")  # 1/16

        x3_out = conv(d3, 1, name="layer3_outconv", dtype=dt)(x3)
        x3_out = OutConv2(d2, name="layer3_outconv2", dtype=dt)(x3_out + upsample2x_align_corners(x4), train)

        x2_out = conv(d2, 1, name="layer2_outconv", dtype=dt)(x2)
        x2_out = OutConv2(d1, name="layer2_outconv2", dtype=dt)(x2_out + upsample2x_align_corners(x3_out), train)

        x1_out = conv(d1, 1, name="layer1_outconv", dtype=dt)(x1)
        x1_out = OutConv2(d0, name="layer1_outconv2", dtype=dt)(x1_out + upsample2x_align_corners(x2_out), train)
        return x3_out, x1_out
