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

import functools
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


# --- the TopicFormer's steps, in the order it takes them -------------------------------------------


def training_keys(rng, plus: bool):
    """The keys of one training call: rng -> (topic-sampling key, seed-dropout key, `drop_key(i)`).

    Only TopicFM+ regularises (whole seeds and full-attention weights dropped), with keys of its own split
    off `rng`; AAAI-23 keeps `rng` for the topic sampling. `drop_key(i)` is the attention-dropout key of
    the i-th layer call (seed layers first, then the augmenting layers), None when nothing drops (AAAI-23,
    or inference: rng None)."""
    r_seeds = r_attn = None
    if plus and rng is not None:
        rng, r_seeds, r_attn = jax.random.split(rng, 3)
    if r_attn is None:
        return rng, r_seeds, lambda i: None
    return rng, r_seeds, lambda i: jax.random.fold_in(r_attn, i)


def topic_distribution(feat, seeds, mask, scaled: bool, precision: str):
    """Each cell's distribution over the topics, from the backbone features (not the augmented ones).

    feat [B, N, C], seeds [B, K, C], mask [B, N] -> (prob [B, N, K] float32, zero on padded cells;
    assign [B, N] int32, the most likely topic). `scaled` (TopicFM+): the logits are divided by sqrt(C).
    """
    logits = jnp.einsum("bnc,bkc->bnk", feat, seeds, precision=dot_precision(precision))
    logits = logits.astype(jnp.float32)
    if scaled:
        logits = logits / jnp.sqrt(jnp.float32(feat.shape[-1]))
    prob = jax.nn.softmax(logits, axis=-1) * mask[..., None]
    return prob, jnp.argmax(logits, axis=-1).astype(jnp.int32)


def covisibility(prob0, prob1):
    """theta [B, K]: how much both images show each topic. prob0 [B, L, K], prob1 [B, S, K] -> the product
    of the two images' topic histograms (each L1-normalised), L1-normalised."""
    theta0 = l1_normalize(prob0.sum(axis=1))
    theta1 = l1_normalize(prob1.sum(axis=1))
    return l1_normalize(theta0 * theta1)


def covisible_topics(theta, k: int, rng=None):
    """The k covisible topics of each pair: theta [B, K] -> (ids [B, k] int32, their theta [B, k]).

    Inference (rng None): the top-k; training: k drawn without replacement from theta, per pair
    (Gumbel-top-k)."""
    if rng is None:
        probs, ids = jax.lax.top_k(theta, k)
    else:
        ids = jax.vmap(gumbel_top_k, in_axes=(0, 0, None))(jax.random.split(rng, theta.shape[0]), theta, k)
        probs = jnp.take_along_axis(theta, ids, axis=-1)
    return ids.astype(jnp.int32), probs


def topic_slots(assign, topk_ids, mask, dtype):
    """The one-hot slot matrix of `segmented_linear_attention`: assign [B, N] int32, topk_ids [B, Kco],
    mask [B, N] -> [B, N, Kco] of `dtype`, 1 where the token's topic is the k-th selected one (a token of
    an unselected topic, or a padded one: an all-zero row)."""
    return ((assign[..., None] == topk_ids[:, None, :]) & mask[..., None]).astype(dtype)


def shared_topics(slots0, slots1):
    """present [B, Kco] bool: the selected topics that hold tokens in both images. slots0 [B, L, Kco],
    slots1 [B, S, Kco]. Only these update features (the reference's rule)."""
    return (slots0.sum(axis=1) > 0) & (slots1.sum(axis=1) > 0)


def blend_augmented(feat, augmented, slots, present, fix_zeroed: bool):
    """The TopicFormer's output features of one image: feat [B, N, C] (backbone), augmented [B, N, C]
    (after the topic transformers), slots [B, N, Kco], present [B, Kco] -> [B, N, C].

    A token whose topic is selected and present in both images takes its augmented feature; a token of
    no selected topic keeps its backbone feature. A token of a selected topic absent from the other image
    gets zero, as in the reference (its pass-through term drops every selected-topic cell);
    `fix_zeroed` keeps its backbone feature instead.
    """
    p = present.astype(slots.dtype)[:, None, :]
    update = (slots * p).sum(-1, keepdims=True)  # [B, N, 1]: 1 where the token's topic is selected and present
    keep = 1.0 - update if fix_zeroed else 1.0 - slots.sum(-1, keepdims=True)
    return keep * feat + update * augmented


def each_image(fn, args0, args1, drop_key, i: int):
    """`fn(*args0, drop_key(i))` and `fn(*args1, drop_key(i + 1))` -> (out0, out1).

    When the two images' arguments have the same shapes (L == S), it is one call on both stacked along
    the batch ([B, ...] twice -> [2B, ...], the same math per pair) under the one key `drop_key(i)`."""
    if all(a.shape == b.shape for a, b in zip(args0, args1, strict=True)):
        both = fn(*(jnp.concatenate([a, b], axis=0) for a, b in zip(args0, args1, strict=True)), drop_key(i))
        return tuple(jnp.split(both, 2))
    return fn(*args0, drop_key(i)), fn(*args1, drop_key(i + 1))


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

    The steps (`__call__`): `refine_seeds` -> `topic_distribution` and `covisibility` -> with no sampled
    topics, `seed_augment` (TopicFM+) or nothing (AAAI-23); else `covisible_topics` -> `topic_slots` ->
    `augment_in_topics` -> `blend_augmented`.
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
        B, L, _ = feat0.shape
        mask0 = jnp.ones((B, L), bool) if mask0 is None else mask0
        mask1 = jnp.ones(feat1.shape[:2], bool) if mask1 is None else mask1
        feat = jnp.concatenate([feat0, feat1], axis=1)  # [B, L + S, C]: the seeds see both images
        mask = jnp.concatenate([mask0, mask1], axis=1)
        rng, r_seeds, drop_key = training_keys(rng, self.plus)

        seeds = self.refine_seeds(feat, mask, r_seeds, drop_key)
        prob, assign = topic_distribution(feat, seeds, mask, self.plus, self.precision)
        prob0, prob1 = prob[:, :L], prob[:, L:]
        theta = covisibility(prob0, prob1)
        out = dict(seeds=seeds, prob_topics0=prob0, prob_topics1=prob1, topic_assign0=assign[:, :L],
                   topic_assign1=assign[:, L:], theta=theta)
        if c.n_samples == 0:  # no topic is selected
            f0, f1 = self.seed_augment(feat0, feat1, seeds, mask0, mask1, drop_key) if self.plus else (feat0, feat1)
            return {**out, "feat0": f0, "feat1": f1}

        topk_ids, topk_probs = covisible_topics(theta, c.n_samples, rng)
        slots0 = topic_slots(out["topic_assign0"], topk_ids, mask0, feat0.dtype)
        slots1 = topic_slots(out["topic_assign1"], topk_ids, mask1, feat0.dtype)
        present = shared_topics(slots0, slots1)
        # inference: token chunks (on CPU); training: one pass (its backward is faster)
        f0, f1 = self.augment_in_topics(feat0, feat1, slots0, slots1, rng is None and self.token_chunk > 0, drop_key)
        fix = self.fix_zeroed_topic_features
        return {**out, "feat0": blend_augmented(feat0, f0, slots0, present, fix),
                "feat1": blend_augmented(feat1, f1, slots1, present, fix),
                "topk_ids": topk_ids, "topk_probs": topk_probs, "slots0": slots0, "slots1": slots1}

    def refine_seeds(self, feat, mask, r_seeds, drop_key):
        """The seed (topic) tokens refined by cross-attention to every backbone feature of the pair.

        feat [B, N, C] (both images), mask [B, N] -> seeds [B, K, C]. Linear attention takes the keys' sums
        of all seed layers at once (`seed_key_sums`, `seed_layer`); full attention runs the layers as they
        are. TopicFM+ training drops whole seeds first (`r_seeds`, `cfg.seed_dropout`) and attention
        weights in the full layers (`drop_key(i)` for seed layer i).
        """
        c = self.cfg
        seeds = jnp.broadcast_to(self.seed_tokens.astype(feat.dtype), (feat.shape[0], c.n_topics, feat.shape[-1]))
        if r_seeds is not None and c.seed_dropout > 0:
            seeds = drop_tokens(r_seeds, seeds, c.seed_dropout)
        if c.attention != "linear":
            for i, layer in enumerate(self.layers):
                seeds = layer(seeds, feat, None, mask, dropout_rng=drop_key(i))
            return seeds
        if self.is_initializing():  # create the key kernels that seed_key_sums reads
            for layer in self.layers:
                layer.k_proj(feat[:, :1])
        mt, ksum = seed_key_sums(self.layers, feat, mask)
        for i, layer in enumerate(self.layers):
            seeds = seed_layer(layer, seeds, mt[:, i], ksum[:, i])
        return seeds

    def augment_in_topics(self, feat0, feat1, slots0, slots1, chunked: bool, drop_key):
        """The topic transformers: self- then cross-attention, each token attending only to the tokens of
        its own selected topic (`topic_restricted_layer`).

        feat0 [B, L, C], feat1 [B, S, C], slots0 [B, L, Kco], slots1 [B, S, Kco] -> (f0 [B, L, C],
        f1 [B, S, C]), meaningful on the tokens of selected topics only (`blend_augmented` keeps those).
        `chunked`: the linear attention in token chunks (inference on CPU). Dropout keys: one per layer
        call, after the seed layers' (self-attention in one call when L == S, see `each_image`).
        """
        c = self.cfg

        def attend(layer, x, source, slots_x, slots_src, key):
            return topic_restricted_layer(layer, x, source, slots_x, slots_src, c.attention, chunked,
                                          self.token_chunk, key)

        def self_attend(layer, x, slots, key):
            return attend(layer, x, x, slots, slots, key)

        aug, n = self.augmenting_layers(), len(self.layers)
        f0, f1 = feat0, feat1
        for t in range(c.n_topic_transformers):
            self_layer, cross_layer, k = aug[2 * t], aug[2 * t + 1], n + 4 * t
            f0, f1 = each_image(functools.partial(self_attend, self_layer), (f0, slots0), (f1, slots1), drop_key, k)
            f0 = attend(cross_layer, f0, f1, slots0, slots1, drop_key(k + 2))
            f1 = attend(cross_layer, f1, f0, slots1, slots0, drop_key(k + 3))
        return f0, f1

    def seed_augment(self, feat0, feat1, seeds, mask0, mask1, drop_key):
        """TopicFM+ with no sampled topics: `feat = feat_aug[t](feat, seeds)` for every augmenting layer,
        each image alone (both in one call when their token counts agree: the same math).
        feat0 [B, L, C], feat1 [B, S, C], seeds [B, K, C] -> (feat0, feat1).

        (Not `each_image`: its halves come from a split, these from two slices, whose backward passes round
        the last layer's gradients differently; this keeps the numbers the slices always gave.)"""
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
