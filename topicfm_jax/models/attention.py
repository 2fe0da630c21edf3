"""Linear and full attention and the LoFTR-style encoder layer used everywhere in TopicFM.

Layouts: tokens [B, N, C]; per-head tensors [B, N, H, D] with D = C / H.

The encoder layer's attention is factored into projections (`EncoderLayer.project_*`), the
attention core, and the post-attention block (`EncoderLayer.finish`), so that the
TopicFormer can run the same layer with topic-restricted (segmented) key/value sums.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from topicfm_jax.models.backbone import gelu
from topicfm_jax.precision import dense_kwargs

LN_EPS = 1e-5
LINEAR_EPS = 1e-6


def elu_feature_map(x):
    """elu(x) + 1, written as x + 1 (x > 0) or exp(x) (x <= 0): the same values (within an ulp)
    with exp instead of expm1, which XLA:CPU vectorises better."""
    return jnp.where(x > 0, x + 1.0, jnp.exp(jnp.minimum(x, 0.0)))


def linear_attention(q, k, v, q_mask=None, kv_mask=None):
    """Linear attention of the reference. q [B, L, H, D], k/v [B, S, H, D] -> [B, L, H, D].

    Q = elu(q) + 1, K = elu(k) + 1; out = (Q . sum_s K_s V_s^T) / (Q . sum_s K_s + 1e-6).
    (The reference divides V by the key count and multiplies back: an exact no-op in real
    arithmetic, left out here.)

    For short sequences (the fine stage's 5x5 windows) the same quantity is computed as
    (Q K^T) V with the normaliser sum_s (Q K^T)_ls: that takes 2 L S D multiply-adds per head
    instead of D^2 (L + S), and its dots run faster on small windows than the [D, D] route.
    """
    Q, K = elu_feature_map(q), elu_feature_map(k)
    if q_mask is not None:
        Q = Q * q_mask[:, :, None, None]
    if kv_mask is not None:
        K = K * kv_mask[:, :, None, None]
        v = v * kv_mask[:, :, None, None]
    L, S, D = q.shape[1], k.shape[1], q.shape[-1]
    if 2 * L * S <= D * (L + S):
        a = jnp.einsum("blhd,bshd->bhls", Q, K)
        z = 1.0 / (a.sum(axis=-1) + LINEAR_EPS)
        return jnp.einsum("bhls,bshv,bhl->blhv", a, v, z)
    kv = jnp.einsum("bshd,bshv->bhdv", K, v)
    z = 1.0 / (jnp.einsum("blhd,bhd->blh", Q, K.sum(axis=1)) + LINEAR_EPS)
    return jnp.einsum("blhd,bhdv,blh->blhv", Q, kv, z)


def full_attention(q, k, v, q_mask=None, kv_mask=None, pair_mask=None, fill=None, dropout_rate: float = 0.0,
                   dropout_rng=None):
    """Softmax attention with temperature 1/sqrt(D). q [B, L, H, D], k/v [B, S, H, D] -> [B, L, H, D].

    `pair_mask` [B, L, S] restricts which keys each query sees. `fill` None: masked pairs are left out
    and queries with no visible key get a zero message (the AAAI-23 reference would produce NaN there).
    `fill` a float (TopicFM+: -1e9): masked logits are set to it before the softmax, as the reference's
    `masked_fill`, so a query with no visible key (a padded one) gets the uniform average of all values;
    for every other query the two agree exactly. `dropout_rate` with a `dropout_rng` (training): dropout
    on the attention weights, kept ones scaled by 1 / (1 - rate).
    """
    d = q.shape[-1]
    logits = jnp.einsum("blhd,bshd->blsh", q, k) / jnp.sqrt(jnp.asarray(d, q.dtype))
    m = jnp.ones(logits.shape[:3], bool)
    if kv_mask is not None:
        m = m & kv_mask[:, None, :].astype(bool)
    if q_mask is not None:
        m = m & q_mask[:, :, None].astype(bool)
    if pair_mask is not None:
        m = m & pair_mask
    if fill is None:
        logits = jnp.where(m[..., None], logits, -jnp.inf)
        any_key = m.any(axis=2)[:, :, None, None]
        a = jax.nn.softmax(jnp.where(any_key, logits, 0.0), axis=2)
        a = jnp.where(m[..., None], a, 0.0)
    else:
        a = jax.nn.softmax(jnp.where(m[..., None], logits, jnp.asarray(fill, logits.dtype)), axis=2)
    if dropout_rate > 0.0 and dropout_rng is not None:
        keep = jax.random.bernoulli(dropout_rng, 1.0 - dropout_rate, a.shape)
        a = jnp.where(keep, a / jnp.asarray(1.0 - dropout_rate, a.dtype), 0.0)
    return jnp.einsum("blsh,bshd->blhd", a, v)


class EncoderLayer(nn.Module):
    """LoFTR encoder layer: bias-free q/k/v/merge, LayerNorm, MLP on concat(x, msg), residual.

    x [B, L, C], source [B, S, C] -> [B, L, C]. `precision`: the policy of its dense layers
    (`topicfm_jax.precision.dense_kwargs`). `fill` and `dropout_rate`: how full attention masks and
    drops its weights (see `full_attention`; TopicFM+: -1e9 and its attention dropout, in training only:
    when the call gets a `dropout_rng`).
    """

    d_model: int
    nhead: int
    attention: str = "linear"
    dtype: Any = None
    precision: str = "exact"
    fill: float | None = None
    dropout_rate: float = 0.0

    def setup(self):
        c, dt, kw = self.d_model, self.dtype, dense_kwargs(self.precision)
        self.q_proj = nn.Dense(c, use_bias=False, dtype=dt, **kw)
        self.k_proj = nn.Dense(c, use_bias=False, dtype=dt, **kw)
        self.v_proj = nn.Dense(c, use_bias=False, dtype=dt, **kw)
        self.merge = nn.Dense(c, use_bias=False, dtype=dt, **kw)
        self.mlp_0 = nn.Dense(2 * c, use_bias=False, dtype=dt, **kw)
        self.mlp_2 = nn.Dense(c, use_bias=False, dtype=dt, **kw)
        self.norm1 = nn.LayerNorm(epsilon=LN_EPS, dtype=dt)
        self.norm2 = nn.LayerNorm(epsilon=LN_EPS, dtype=dt)

    def heads(self, x):
        return x.reshape(*x.shape[:-1], self.nhead, self.d_model // self.nhead)

    def project_q(self, x):
        return self.heads(self.q_proj(x))

    def project_kv(self, source):
        return self.heads(self.k_proj(source)), self.heads(self.v_proj(source))

    def finish(self, x, message):
        """message [B, L, H, D] (attention output) -> layer output [B, L, C]."""
        m = self.merge(message.reshape(*message.shape[:-2], self.d_model))
        m = self.norm1(m)
        m = self.mlp_2(gelu(self.mlp_0(jnp.concatenate([x, m.astype(x.dtype)], axis=-1))))
        m = self.norm2(m)
        return x + m

    def full(self, q, k, v, q_mask=None, kv_mask=None, pair_mask=None, dropout_rng=None):
        """This layer's full attention (its masking and, with a `dropout_rng`, its dropout)."""
        return full_attention(q, k, v, q_mask, kv_mask, pair_mask, self.fill, self.dropout_rate, dropout_rng)

    def __call__(self, x, source, x_mask=None, source_mask=None, dropout_rng=None):
        q = self.project_q(x)
        k, v = self.project_kv(source)
        if self.attention == "linear":
            msg = linear_attention(q, k, v, x_mask, source_mask)
        else:
            msg = self.full(q, k, v, x_mask, source_mask, dropout_rng=dropout_rng)
        return self.finish(x, msg)
