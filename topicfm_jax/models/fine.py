"""Fine stage: 5x5 windows at the match-buffer slots, the fine network, the refinement.

Windows are gathered directly at the slots (no full unfold): coarse cell (y, x) is centred on
fine pixel (stride*y, stride*x), stride = H_f / H_c (4), zero padding outside the map, taps in
row-major (ky, kx) order. M slots per pair, W*W = WW taps, Cf channels.

AAAI-23: two fine cross layers, then the expectation + std of window 1's heatmap against window 0's
centre (`fine_expectation`); image0's keypoints are not refined.
TopicFM+: an MLP-mixer over the two concatenated windows and a detector on window 0
(`MixerFineNet`), then `dynamic_fine_matching`: both keypoints refined, confidence = fine x coarse.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.models.attention import LN_EPS, EncoderLayer
from topicfm_jax.models.backbone import gelu
from topicfm_jax.precision import dense_kwargs, dot_precision

DETECTOR_TEMPERATURE = 0.1  # TopicFM+: softmax(score_map0 / 0.1) over window 0


def pad_for_windows(feat_f, window: int):
    """[B, Hf, Wf, Cf] -> [B, Hf + 2r, Wf + 2r, Cf], zero border r = window // 2 (for `gather_windows`)."""
    r = window // 2
    return jnp.pad(feat_f, ((0, 0), (r, r), (r, r), (0, 0)))


def gather_windows(feat_f, ids, w_c: int, stride: int, window: int, b_ids=None, padded: bool = False):
    """feat_f [B, Hf, Wf, Cf], ids [B, M] (coarse cell) -> [B, M, window*window, Cf].

    With `b_ids` (same shape as ids: the image of each id) ids may have any shape [...] and the
    result is [..., window*window, Cf]. `padded=True`: feat_f is already `pad_for_windows`'d.
    """
    fp = feat_f if padded else pad_for_windows(feat_f, window)
    cy = (ids // w_c) * stride  # in padded coordinates this is the window's top-left row
    cx = (ids % w_c) * stride
    d = jnp.arange(window)
    ys = cy[..., None, None] + d[:, None]
    xs = cx[..., None, None] + d[None, :]
    if b_ids is None:
        b_ids = jnp.broadcast_to(jnp.arange(feat_f.shape[0])[:, None], ids.shape)
    win = fp[b_ids[..., None, None], ys, xs]  # [..., W, W, Cf]
    return win.reshape(*ids.shape, window * window, feat_f.shape[-1])


class FineTransformer(nn.Module):
    """Always two cross layers (the reference ignores fine.layer_names): f0 = L0(f0, f1); f1 = L1(f1, f0).

    f0, f1 [N, WW, Cf] -> same.
    """

    d_model: int
    nhead: int
    attention: str = "linear"
    dtype: Any = None
    precision: str = "exact"

    def setup(self):
        kw = dict(dtype=self.dtype, precision=self.precision)
        self.layers = [EncoderLayer(self.d_model, self.nhead, self.attention, **kw) for _ in range(2)]

    def __call__(self, f0, f1):
        f0 = self.layers[0](f0, f1)
        f1 = self.layers[1](f1, f0)
        return f0, f1


def _grid(window: int) -> np.ndarray:
    """[WW, 2] (x, y) align-corners grid in [-1, 1], row-major taps."""
    lin = np.linspace(-1.0, 1.0, window, dtype=np.float32)
    gy, gx = np.meshgrid(lin, lin, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)


def fine_expectation(f0, f1, policy: str = "exact"):
    """f0, f1 [..., WW, Cf] (after the fine transformer) -> expec_f [..., 3] = (x, y, std).

    Heatmap = softmax(f0[centre] . f1 / sqrt(Cf)) over the WW taps; (x, y) its expectation on the
    align-corners grid; std = sum over x, y of sqrt(clamp(E[g^2] - E[g]^2, 1e-10)). `policy`: the
    precision policy of the products (`topicfm_jax.precision`).
    """
    ww, c = f0.shape[-2], f0.shape[-1]
    window = int(round(ww**0.5))
    centre = f0[..., ww // 2, :]
    hp = dot_precision(policy)
    sim = jnp.einsum("...c,...rc->...r", centre, f1, precision=hp, preferred_element_type=jnp.float32)
    heat = jax.nn.softmax(sim / jnp.sqrt(jnp.float32(c)), axis=-1)
    mean, std = _spatial_expectation(heat, window, hp)
    return jnp.concatenate([mean, std[..., None]], axis=-1)


def refine_keypoints(mkpts1_c, expec_f, window: int, scale_f: float):
    """mkpts1_f = mkpts1_c + (x, y) * (W // 2) * scale_f, with scale_f = H_i / H_f (image0's, as the reference)."""
    return mkpts1_c + expec_f[..., :2] * (window // 2) * scale_f


class MixerBlock(nn.Module):
    """MLP-mixer block of TopicFM+: x = x + LN1(token_mlp(x^T)^T); x = x + LN2(channel_mlp(x)).

    Each MLP is Linear-GELU-Linear with biases at its input width (token MLP over the T tokens,
    channel MLP over C); LayerNorm eps 1e-5. x [N, T, C] -> [N, T, C].
    """

    n_tokens: int
    d_model: int
    dtype: Any = None
    precision: str = "exact"

    def setup(self):
        t, c, dt, kw = self.n_tokens, self.d_model, self.dtype, dense_kwargs(self.precision)
        self.mlp1_0, self.mlp1_2 = nn.Dense(t, dtype=dt, **kw), nn.Dense(t, dtype=dt, **kw)
        self.mlp2_0, self.mlp2_2 = nn.Dense(c, dtype=dt, **kw), nn.Dense(c, dtype=dt, **kw)
        self.norm1 = nn.LayerNorm(epsilon=LN_EPS, dtype=dt)
        self.norm2 = nn.LayerNorm(epsilon=LN_EPS, dtype=dt)

    def __call__(self, x):
        tokens = jnp.swapaxes(x, -1, -2)  # [N, C, T]
        x = x + self.norm1(jnp.swapaxes(self.mlp1_2(gelu(self.mlp1_0(tokens))), -1, -2))
        return x + self.norm2(self.mlp2_2(gelu(self.mlp2_0(x))))


class MixerFineNet(nn.Module):
    """The TopicFM+ fine network (reference `fine_net`): `n_blocks` MLP-mixer blocks over the two
    windows concatenated along the tokens, then the detector (a mixer block over window 0's tokens and
    Linear(C, 1)).

    f0, f1 [N, WW, Cf] -> (f0_out, f1_out [N, WW, Cf], score_map0 [N, WW]).
    """

    window: int
    d_model: int
    n_blocks: int = 2
    dtype: Any = None
    precision: str = "exact"

    def setup(self):
        ww, c, kw = self.window**2, self.d_model, dict(dtype=self.dtype, precision=self.precision)
        self.encoder_layers = [MixerBlock(2 * ww, c, **kw) for _ in range(self.n_blocks)]
        self.detector = [MixerBlock(ww, c, **kw), nn.Dense(1, dtype=self.dtype, **dense_kwargs(self.precision))]

    def __call__(self, f0, f1):
        ww = f0.shape[-2]
        x = jnp.concatenate([f0, f1], axis=-2)
        for block in self.encoder_layers:
            x = block(x)
        o0, o1 = x[..., :ww, :], x[..., ww:, :]
        score = self.detector[1](self.detector[0](o0))[..., 0]
        return o0, o1, score


def _spatial_expectation(heat, window: int, precision):
    """heat [..., WW] (sums to 1) -> (mean [..., 2] = E[(x, y)] on the align-corners grid in [-1, 1],
    std [...] = sum over x, y of sqrt(clamp(Var, 1e-10)))."""
    g = jnp.asarray(_grid(window))
    mean = jnp.einsum("...r,rd->...d", heat, g, precision=precision)
    var = jnp.einsum("...r,rd->...d", heat, g**2, precision=precision) - mean**2
    return mean, jnp.sqrt(jnp.maximum(var, 1e-10)).sum(-1)


def dynamic_fine_matching(o0, o1, score_map0, policy: str = "exact") -> dict:
    """TopicFM+'s `DynamicFineMatching` at test time, per slot.

    o0, o1 [..., WW, Cf] (fine network outputs), score_map0 [..., WW] (detector scores) ->
    heat0 = softmax(score_map0 / 0.1); f0 = sum heat0 * o0; logits1 = f0 . o1 / sqrt(Cf); heat1 its
    softmax. Returns coords0, coords1 [..., 2] (spatial expectations of heat0 / heat1 in normalised
    window coordinates, kornia's `spatial_expectation2d(..., True)`), fine_conf [...] = max(heat1),
    logits1 [..., WW] and expec_f [..., 3] = (coords1, std of heat1) (the AAAI-23 layout; TopicFM+
    itself uses no std).
    """
    ww, c = o0.shape[-2], o0.shape[-1]
    window = int(round(ww**0.5))
    hp = dot_precision(policy)
    heat0 = jax.nn.softmax(score_map0.astype(jnp.float32) / DETECTOR_TEMPERATURE, axis=-1)
    f0 = jnp.einsum("...r,...rc->...c", heat0.astype(o0.dtype), o0, precision=hp)
    logits1 = jnp.einsum("...c,...rc->...r", f0, o1, precision=hp, preferred_element_type=jnp.float32)
    logits1 = logits1 / jnp.sqrt(jnp.float32(c))
    heat1 = jax.nn.softmax(logits1, axis=-1)
    coords0, _ = _spatial_expectation(heat0, window, hp)
    coords1, std1 = _spatial_expectation(heat1, window, hp)
    return dict(coords0=coords0, coords1=coords1, fine_conf=heat1.max(axis=-1), logits1=logits1,
                expec_f=jnp.concatenate([coords1, std1[..., None]], axis=-1))


def refine_both(mkpts0_c, mkpts1_c, coarse_conf, fm: dict, window: int, scale_f: float):
    """TopicFM+: both keypoints refined, mkpts{0,1}_f = mkpts{0,1}_c + coords{0,1} * (W // 2) * scale_f
    (scale_f = H_i / H_f of image0, as the reference), and mconf = fine_conf x coarse confidence.
    fm: `dynamic_fine_matching`'s dict. -> (mkpts0_f, mkpts1_f [..., 2], mconf [...])."""
    r = (window // 2) * scale_f
    return mkpts0_c + fm["coords0"] * r, mkpts1_c + fm["coords1"] * r, fm["fine_conf"] * coarse_conf
