"""TopicFormer: topic inference, covisible-topic selection and topic-restricted attention.

Tokens are [B, L, C] (image0) and [B, S, C] (image1); K = n_topics, Kco = n_samples.

The reference gathers, for each selected topic, the features hard-assigned to it into a
variable-length set and runs self/cross attention on it. Here every selected topic is
handled in ONE pass over the full token set: each token belongs to at most one selected
topic (a one-hot "slot" matrix A [B, N, Kco]), and linear attention needs only per-topic
sums (sum phi(K) V^T and sum phi(K)), which are segment sums `A^T (phi(K) V)`. LayerNorm and
the MLP act per token, so this is algebraically the reference's gathered computation.

TopicFM+ (`plus`) uses the same modules: the topic logits are scaled by 1/sqrt(C); the augmenting
layers are named `feat_aug` (AAAI-23: `topic_transformers`); with n_samples = 0 the features
cross-attend to the seeds through them (`feat = feat_aug[t](feat, seeds)`); full attention masks
with -1e9 as the reference; in training, whole seed tokens and full-attention weights are dropped.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from topicfm_jax.config import CoarseConfig
from topicfm_jax.models.attention import LINEAR_EPS, EncoderLayer, elu_feature_map
from topicfm_jax.precision import dot_precision, product_operands
from topicfm_jax.utils.chunks import even_chunk_size, from_chunks, to_chunks


def l1_normalize(x, axis=-1, eps=1e-12):
    """torch.nn.functional.normalize(p=1)."""
    return x / jnp.maximum(jnp.sum(jnp.abs(x), axis=axis, keepdims=True), eps)


TOKEN_CHUNK = 512  # tokens per step of the segmented attention on CPU (cache-sized intermediates)


def _topic_sums(slots_kv, K, v1):
    """Per-topic [sum phi(K) V^T | sum phi(K)]: slots [B, S, Kco], K [B, S, H, D], v1 [B, S, H, E]
    -> [B, H, D, Kco, E]. Heads lead the batch dimensions so that each contraction is a plain GEMM."""
    sk = jnp.einsum("bsk,bshd->bhskd", slots_kv, K)  # phi(K) routed to its topic
    return jnp.einsum("bhskd,bshv->bhdkv", sk, v1)


def _against_topics(Q, kv):
    """Every query against every topic's sums: Q [B, l, H, D], kv [B, H, D, Kco, E] -> [B, H, l, Kco, E]
    (topics along the GEMM's columns)."""
    B, l, H, D = Q.shape
    n_slots, e = kv.shape[3:]
    o = jnp.einsum("bhld,bhdm->bhlm", Q.transpose(0, 2, 1, 3), kv.reshape(B, H, D, n_slots * e))
    return o.reshape(B, H, l, n_slots, e)


def segmented_linear_attention(q, k, v, slots_q, slots_kv, chunked: bool = True, chunk: int = TOKEN_CHUNK):
    """Linear attention restricted to tokens of the same slot (topic).

    q [B, L, H, D], k/v [B, S, H, D], slots_q [B, L, Kco], slots_kv [B, S, Kco] (one-hot rows,
    or all-zero rows for tokens in no slot) -> [B, L, H, D]. A query in slot t attends to the
    keys in slot t only; a query in no slot gets a zero message.

    The per-topic sums are one-hot GEMMs; their [tokens, Kco * D] operands are large, so keys and
    queries go through in chunks of ~`chunk` tokens (lax.scan) to keep them in cache (inference on
    CPU: 2.3x faster at 4800 tokens), each query reading its own topic by a gather. `chunked=False`
    (or chunk 0) does it in one pass; training uses that, as at its sizes the scan saves nothing and
    its backward only adds work, and so do GPUs and TPUs (`ExecutionConfig.token_chunk`).
    """
    B, L, H, D = q.shape
    Q, K = elu_feature_map(q), elu_feature_map(k)
    # V gets a ones column so that one contraction yields both sum phi(K) V^T and sum phi(K).
    v1 = jnp.concatenate([v, jnp.ones((*v.shape[:-1], 1), v.dtype)], axis=-1)  # [B, S, H, E = D+1]
    if not chunked or chunk <= 0:
        o = jnp.einsum("blk,bhlkv->blhv", slots_q, _against_topics(Q, _topic_sums(slots_kv, K, v1)))
        return o[..., :-1] / (o[..., -1:] + LINEAR_EPS)

    def add_keys(acc, xs):  # acc [B, H, D, Kco, E] += this chunk's per-topic sums
        return acc + _topic_sums(*xs), None

    cs = even_chunk_size(k.shape[1], chunk)
    kv, _ = jax.lax.scan(add_keys, jnp.zeros((B, H, D, slots_kv.shape[-1], D + 1), q.dtype),
                         tuple(to_chunks(x, cs, axis=1) for x in (slots_kv, K, v1)))
    slot = jnp.argmax(slots_q, axis=-1)  # [B, L] (0 for tokens in no slot: zeroed below)
    in_slot = slots_q.sum(axis=-1).astype(q.dtype)

    def queries(_, xs):  # every query against every topic's sums, then its own topic's
        i_c, w_c, q_c = xs
        o = jnp.take_along_axis(_against_topics(q_c, kv), i_c[:, None, :, None, None], axis=3)[:, :, :, 0]
        o = o.transpose(0, 2, 1, 3) * w_c[:, :, None, None]  # [B, c, H, E]
        return None, o[..., :-1] / (o[..., -1:] + LINEAR_EPS)

    cq = even_chunk_size(L, chunk)
    _, out = jax.lax.scan(queries, None, tuple(to_chunks(x, cq, axis=1) for x in (slot, in_slot, Q)))
    return from_chunks(out, L, axis=1)


def seed_key_sums(layers, feat, mask=None):
    """What every seed layer needs from the features, for all layers at once.

    The seed layers' keys come from the backbone features alone (only their queries see the
    seeds), so the n layers' key projections are one [C, n*C] GEMM and their sums one more:
    feat [B, N, C] -> (mt [B, n, H*D, C] = sum_s phi(K_s) f_s^T per layer, ksum [B, n, H, D] =
    sum_s phi(K_s)); padded tokens (mask False) are left out. Both GEMMs follow the layers' precision
    policy (site "seed_keys").
    """
    B, _, C = feat.shape
    n, H, pol = len(layers), layers[0].nhead, layers[0].precision
    kernel = jnp.concatenate([layer.k_proj.variables["params"]["kernel"] for layer in layers], axis=1)
    dt = layers[0].dtype or jnp.result_type(feat, kernel)
    f = feat.astype(dt)
    a, b = product_operands(pol, "seed_keys", f, kernel.astype(dt))
    K = elu_feature_map(jnp.matmul(a, b, preferred_element_type=dt))  # [B, N, n*C]
    w = jnp.ones(f.shape[:2], dt) if mask is None else mask.astype(dt)
    # padded tokens are left out through the [N, C] features and a [N] weight, not the [N, n*C] keys
    a, b = product_operands(pol, "seed_keys", f * w[:, :, None], K)
    mt = jnp.einsum("bnc,bnk->bkc", a, b, preferred_element_type=dt).reshape(B, n, C, C)
    return mt, jnp.einsum("bn,bnk->bk", w, K).reshape(B, n, H, C // H)


def seed_layer(layer: EncoderLayer, seeds, mt, ksum):
    """`layer(seeds, feat, None, mask)` for linear attention, from the layer's `seed_key_sums`.

    seeds [B, K, C] (few); mt [B, H*D, C], ksum [B, H, D] this layer's sums over the tokens.
    sum_s phi(K_s) V_s^T = (sum_s phi(K_s) f_s^T) W_v^T per head, so V is never formed: the
    [H*D, C] sums go through `v_proj` once and the diagonal head blocks are kept. The same sums
    as the reference, in another order; it saves the [N, C] value projection of every token.
    """
    B, C = mt.shape[0], mt.shape[-1]
    H = layer.nhead
    D = C // H
    vm = layer.v_proj(mt).reshape(B, H, D, H, D)
    kv = jnp.diagonal(vm, axis1=1, axis2=3).transpose(0, 3, 1, 2)  # [B, H, D, D]: own head's block
    Q = elu_feature_map(layer.project_q(seeds))
    num = jnp.einsum("blhd,bhdv->blhv", Q, kv)
    den = jnp.einsum("blhd,bhd->blh", Q, ksum)
    return layer.finish(seeds, num / (den[..., None] + LINEAR_EPS))


def topic_restricted_layer(layer: EncoderLayer, x, source, slots_x, slots_src, attention: str,
                           chunked: bool = True, chunk: int = TOKEN_CHUNK, dropout_rng=None):
    """Run `layer(x, source)` with each token of x attending only to source tokens of its topic.

    (Full attention: a query in no slot sees no key; its result is never used.)"""
    q = layer.project_q(x)
    k, v = layer.project_kv(source)
    if attention == "linear":
        msg = segmented_linear_attention(q, k, v, slots_x, slots_src, chunked, chunk)
    else:
        pair = jnp.einsum("blk,bsk->bls", slots_x, slots_src) > 0
        msg = layer.full(q, k, v, pair_mask=pair, dropout_rng=dropout_rng)
    return layer.finish(x, msg)


NEG_FILL = -1e9  # TopicFM+'s full attention: masked logits before the softmax


def drop_tokens(rng, x, rate: float):
    """Dropout of whole tokens (torch's Dropout1d on [B, K, C]): x [B, K, C], each [B, K] token zeroed
    with probability `rate`, the others scaled by 1 / (1 - rate)."""
    keep = jax.random.bernoulli(rng, 1.0 - rate, x.shape[:2])[..., None]
    return jnp.where(keep, x / jnp.asarray(1.0 - rate, x.dtype), jnp.zeros((), x.dtype))


def gumbel_top_k(rng, theta, k):
    """Sample k indices without replacement from categorical(theta) [K] (Gumbel-top-k)."""
    g = jax.random.gumbel(rng, theta.shape, theta.dtype)
    scores = jnp.where(theta > 0, jnp.log(jnp.maximum(theta, 1e-30)) + g, -jnp.inf)
    _, ids = jax.lax.top_k(scores, k)
    return ids


class TopicFormer(nn.Module):
    """feat0 [B, L, C], feat1 [B, S, C], masks [B, L] / [B, S] (True = real) -> dict of outputs.

    Outputs: feat0/feat1 (topic-augmented features), seeds [B, K, C], prob_topics0/1
    [B, L, K] / [B, S, K], topic_assign0/1 [B, L] / [B, S] int32, theta [B, K],
    topk_ids / topk_probs [B, Kco], slots0/slots1 [B, L, Kco] / [B, S, Kco] (the last four only
    with n_samples > 0).
    `precision`: the precision policy; `token_chunk`: tokens per step of the segmented attention at
    inference (0 = one pass). `plus`: TopicFM+ (see the module doc).

    `rng` (training): the covisible topics are sampled (Gumbel-top-k) instead of the top-k, and with
    `plus` the seed and attention dropouts act (`cfg.seed_dropout`, `cfg.attention_dropout`).
    """

    cfg: CoarseConfig
    fix_zeroed_topic_features: bool = False
    dtype: Any = None
    precision: str = "exact"
    token_chunk: int = TOKEN_CHUNK
    plus: bool = False

    def setup(self):
        c = self.cfg
        kw = dict(dtype=self.dtype, precision=self.precision)
        if self.plus:
            kw.update(fill=NEG_FILL, dropout_rate=c.attention_dropout)
        self.seed_tokens = self.param("seed_tokens", nn.initializers.normal(1.0), (c.n_topics, c.d_model))
        self.layers = [EncoderLayer(c.d_model, c.nhead, c.attention, **kw) for _ in range(c.n_seed_layers)]
        aug = [EncoderLayer(c.d_model, c.nhead, c.attention, **kw) for _ in range(2 * c.n_topic_transformers)]
        if self.plus:  # the reference's names: TopicFM+ `feat_aug`, AAAI-23 `topic_transformers`
            self.feat_aug = aug
        else:
            self.topic_transformers = aug

    def augmenting_layers(self) -> list[EncoderLayer]:
        """The 2 * n_topic_transformers layers after the seed layers (self, cross, self, cross, ...)."""
        return self.feat_aug if self.plus else self.topic_transformers

    def __call__(self, feat0, feat1, mask0=None, mask1=None, rng=None):
        c = self.cfg
        B, L, C = feat0.shape
        S = feat1.shape[1]
        if mask0 is None:
            mask0 = jnp.ones((B, L), bool)
        if mask1 is None:
            mask1 = jnp.ones((B, S), bool)
        feat = jnp.concatenate([feat0, feat1], axis=1)
        mask = jnp.concatenate([mask0, mask1], axis=1)
        # training regularisation of TopicFM+ (its own keys: the AAAI-23 topic sampling keeps `rng`)
        r_seeds = r_attn = None
        if self.plus and rng is not None:
            rng, r_seeds, r_attn = jax.random.split(rng, 3)
        drop_key = (lambda i: None) if r_attn is None else (lambda i: jax.random.fold_in(r_attn, i))  # noqa: E731

        # Seed (topic) tokens, refined by cross-attention to all backbone features.
        seeds = jnp.broadcast_to(self.seed_tokens.astype(feat.dtype), (B, c.n_topics, C))
        if r_seeds is not None and c.seed_dropout > 0:
            seeds = drop_tokens(r_seeds, seeds, c.seed_dropout)
        if c.attention == "linear":
            if self.is_initializing():  # create the key kernels that seed_key_sums reads
                for layer in self.layers:
                    layer.k_proj(feat[:, :1])
            mt, ksum = seed_key_sums(self.layers, feat, mask)
            for i, layer in enumerate(self.layers):
                seeds = seed_layer(layer, seeds, mt[:, i], ksum[:, i])
        else:
            for i, layer in enumerate(self.layers):
                seeds = layer(seeds, feat, None, mask, dropout_rng=drop_key(i))

        # Topic distribution per cell, from the backbone features (TopicFM+: scaled by 1/sqrt(C)).
        logits = jnp.einsum("bnc,bkc->bnk", feat, seeds, precision=dot_precision(self.precision))
        logits = logits.astype(jnp.float32)
        if self.plus:
            logits = logits / jnp.sqrt(jnp.float32(C))
        prob = jax.nn.softmax(logits, axis=-1) * mask[..., None]
        assign = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        prob0, prob1 = prob[:, :L], prob[:, L:]
        theta0 = l1_normalize(prob0.sum(axis=1))
        theta1 = l1_normalize(prob1.sum(axis=1))
        theta = l1_normalize(theta0 * theta1)

        out = dict(
            seeds=seeds,
            prob_topics0=prob0,
            prob_topics1=prob1,
            topic_assign0=assign[:, :L],
            topic_assign1=assign[:, L:],
            theta=theta,
        )
        if c.n_samples == 0:
            if self.plus:  # the features cross-attend to the seeds
                f0, f1 = self.seed_augment(feat0, feat1, seeds, mask0, mask1, drop_key)
                out.update(feat0=f0, feat1=f1)
            else:
                out.update(feat0=feat0, feat1=feat1)
            return out

        # Covisible topics: top-k at inference, Gumbel-top-k sampling (per pair) in training.
        if rng is None:
            topk_probs, topk_ids = jax.lax.top_k(theta, c.n_samples)
        else:
            topk_ids = jax.vmap(gumbel_top_k, in_axes=(0, 0, None))(jax.random.split(rng, B), theta, c.n_samples)
            topk_probs = jnp.take_along_axis(theta, topk_ids, axis=-1)
        topk_ids = topk_ids.astype(jnp.int32)

        dt = feat0.dtype
        slots0 = ((out["topic_assign0"][..., None] == topk_ids[:, None, :]) & mask0[..., None]).astype(dt)
        slots1 = ((out["topic_assign1"][..., None] == topk_ids[:, None, :]) & mask1[..., None]).astype(dt)
        # A selected topic updates features only if present in both images (reference rule).
        present = (slots0.sum(axis=1) > 0) & (slots1.sum(axis=1) > 0)  # [B, Kco]

        f0, f1 = feat0, feat1
        # inference: token chunks (on CPU); training: one pass (its backward is faster)
        chunked, tc = rng is None and self.token_chunk > 0, self.token_chunk
        aug = self.augmenting_layers()
        n = len(self.layers)  # dropout keys: one per layer call
        for t in range(c.n_topic_transformers):
            self_layer, cross_layer = aug[2 * t], aug[2 * t + 1]
            k = n + 4 * t
            if L == S:  # one call over both images (the batch doubles), the same math
                f01 = jnp.concatenate([f0, f1], axis=0)
                s01 = jnp.concatenate([slots0, slots1], axis=0)
                f0, f1 = jnp.split(topic_restricted_layer(self_layer, f01, f01, s01, s01, c.attention, chunked, tc,
                                                          drop_key(k)), 2)
            else:
                f0 = topic_restricted_layer(self_layer, f0, f0, slots0, slots0, c.attention, chunked, tc, drop_key(k))
                f1 = topic_restricted_layer(self_layer, f1, f1, slots1, slots1, c.attention, chunked, tc,
                                            drop_key(k + 1))
            f0 = topic_restricted_layer(cross_layer, f0, f1, slots0, slots1, c.attention, chunked, tc, drop_key(k + 2))
            f1 = topic_restricted_layer(cross_layer, f1, f0, slots1, slots0, c.attention, chunked, tc, drop_key(k + 3))

        p = present.astype(dt)[:, None, :]
        upd0 = (slots0 * p).sum(-1, keepdims=True)  # token's topic is selected and present in both
        upd1 = (slots1 * p).sum(-1, keepdims=True)
        if self.fix_zeroed_topic_features:
            keep0, keep1 = 1.0 - upd0, 1.0 - upd1
        else:  # reference: selected-topic cells are always removed from the pass-through term
            keep0 = 1.0 - slots0.sum(-1, keepdims=True)
            keep1 = 1.0 - slots1.sum(-1, keepdims=True)
        out.update(
            feat0=keep0 * feat0 + upd0 * f0,
            feat1=keep1 * feat1 + upd1 * f1,
            topk_ids=topk_ids,
            topk_probs=topk_probs,
            slots0=slots0,
            slots1=slots1,
        )
        return out

    def seed_augment(self, feat0, feat1, seeds, mask0, mask1, drop_key):
        """TopicFM+ with no sampled topics: `feat = feat_aug[t](feat, seeds)` for every augmenting layer,
        each image alone (both in one call when their token counts agree: the same math).
        feat0 [B, L, C], feat1 [B, S, C], seeds [B, K, C] -> (feat0, feat1)."""
        B, L = feat0.shape[:2]
        n = len(self.layers)
        f0, f1 = feat0, feat1
        for t, layer in enumerate(self.augmenting_layers()):
            if L == feat1.shape[1]:
                f01 = layer(jnp.concatenate([f0, f1], axis=0), jnp.concatenate([seeds, seeds], axis=0),
                            jnp.concatenate([mask0, mask1], axis=0), None, dropout_rng=drop_key(n + 2 * t))
                f0, f1 = f01[:B], f01[B:]
            else:
                f0 = layer(f0, seeds, mask0, None, dropout_rng=drop_key(n + 2 * t))
                f1 = layer(f1, seeds, mask1, None, dropout_rng=drop_key(n + 2 * t + 1))
        return f0, f1
