"""Topic loss: GT matches should share topics, sampled non-matches should not.

For a GT match (i, j) with per-cell topic distributions thetaA_i, thetaB_j ([K] each), the probability
that both cells draw the same topic is p_ij = sum_k thetaA_ik thetaB_jk. The loss is

    alpha * ( mean_pos[-log(p_ij + 1e-6)] + mean_neg[-log(1 - p_in + 1e-6)] ),

each mean taken over its own set (0 when empty). Negatives: for each positive (i, j), the image1 cells
n_d = (j + 3 d + 1) mod S for d = 1 .. n_negatives (offsets 4, 7, ..., 31 for the default 10). Offsets
are static; any that is a multiple of S (it would give n = j) or that repeats another modulo S is
dropped at trace time, and negatives on padded image1 cells are masked out when mask1 is given.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .coarse import balanced_mean

TOPIC_EPS = 1e-6


def negative_offsets(n_cells1: int, n_negatives: int) -> tuple[int, ...]:
    """Static offsets (3 d + 1) mod S for d = 1..n_negatives, without 0 and without repeats."""
    out: list[int] = []
    for d in range(1, n_negatives + 1):
        o = (3 * d + 1) % n_cells1
        if o != 0 and o not in out:
            out.append(o)
    return tuple(out)


def _flat_mask1(mask1, B: int, S: int):
    if mask1 is None:
        return None
    mask1 = jnp.asarray(mask1).astype(bool)
    if mask1.shape[0] != B or mask1.size != B * S:
        raise ValueError(f"mask1 must be [B, h1, w1] or [B, S] with B={B}, S={S}, got {mask1.shape}")
    return mask1.reshape(B, S)


def topic_terms(prob_topics0, prob_topics1, j_ids, valid, n_negatives: int = 10, mask1=None):
    """Per-pair terms of the topic loss, before alpha and the means.

    prob_topics0: [B, L, K], prob_topics1: [B, S, K]; j_ids, valid: [B, L] (CoarseGT).
    Returns (pos_nll [B, L], pos_mask [B, L], neg_nll [B, L, D], neg_mask [B, L, D]), where
    pos_nll = -log(p_ij + 1e-6) and neg_nll = -log(1 - p_in + 1e-6).
    """
    t0, t1 = jnp.asarray(prob_topics0), jnp.asarray(prob_topics1)
    if t0.ndim != 3 or t1.ndim != 3 or t0.shape[0] != t1.shape[0] or t0.shape[2] != t1.shape[2]:
        raise ValueError(f"prob_topics0/1 must be [B, L, K] / [B, S, K], got {t0.shape} and {t1.shape}")
    B, L, _ = t0.shape
    S = t1.shape[1]
    j_ids, valid = jnp.asarray(j_ids).astype(jnp.int32), jnp.asarray(valid).astype(bool)
    if j_ids.shape != (B, L) or valid.shape != (B, L):
        raise ValueError(f"j_ids and valid must be [B, L] = {(B, L)}, got {j_ids.shape} and {valid.shape}")

    take = jax.vmap(lambda t, idx: jnp.take(t, idx, axis=0))  # t [S, K], idx [...] -> [..., K]
    p_pos = jnp.einsum("blk,blk->bl", t0, take(t1, j_ids))
    pos_nll = -jnp.log(jnp.maximum(p_pos, 0.0) + TOPIC_EPS)

    offs = negative_offsets(S, n_negatives)
    if not offs:
        empty = jnp.zeros((B, L, 0), t0.dtype)
        return pos_nll, valid, empty, empty.astype(bool)
    n_ids = (j_ids[..., None] + jnp.asarray(offs, jnp.int32)) % S  # [B, L, D]
    p_neg = jnp.einsum("blk,bldk->bld", t0, take(t1, n_ids))
    neg_nll = -jnp.log(jnp.maximum(1.0 - p_neg, 0.0) + TOPIC_EPS)
    neg_mask = jnp.broadcast_to(valid[..., None], n_ids.shape)
    m1 = _flat_mask1(mask1, B, S)
    if m1 is not None:
        neg_mask = neg_mask & take(m1, n_ids)
    return pos_nll, valid, neg_nll, neg_mask


@partial(jax.jit, static_argnames=("n_negatives", "balance"))
def topic_loss(
    prob_topics0, prob_topics1, j_ids, valid, alpha: float = 0.25, n_negatives: int = 10, mask1=None,
    balance: str = "match",
) -> jax.Array:
    """Scalar topic loss (see the module doc). Shapes as in `topic_terms`; 0 when there is no GT match.
    balance: how the pairs of the batch weigh, 'match' or 'pair' (`coarse.balanced_mean`)."""
    pos, pm, neg, nm = topic_terms(prob_topics0, prob_topics1, j_ids, valid, n_negatives, mask1)
    return alpha * (balanced_mean(pos, pm, balance) + balanced_mean(neg, nm, balance))


# ---------------------------------------------------------------------------------------------------
# ELBO variant


@partial(jax.jit, static_argnames=("n_samples", "temperature", "hard"))
def sample_topics(key, prob_topics, n_samples: int, temperature: float = 1.0, hard: bool = False):
    """Monte-Carlo topic assignments z^(n) ~ Cat(theta) per cell, reparameterised (Gumbel-softmax).

    key: a jax PRNG key. prob_topics: [B, L, K] distributions theta. Returns [N, B, L, K]:
    relaxed one-hot samples softmax((log theta + g) / temperature), g ~ Gumbel(0, 1); with hard=True,
    exact one-hot samples (argmax) carrying the relaxed sample's gradient (straight-through).
    The argmax of log theta + g is an exact draw from Cat(theta) whatever the temperature.
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    prob_topics = jnp.asarray(prob_topics)
    logits = jnp.log(jnp.maximum(prob_topics, 1e-30))
    g = jax.random.gumbel(key, (n_samples, *prob_topics.shape), prob_topics.dtype)
    soft = jax.nn.softmax((logits + g) / temperature, axis=-1)
    if not hard:
        return soft
    onehot = jax.nn.one_hot(jnp.argmax(logits + g, -1), prob_topics.shape[-1], dtype=soft.dtype)
    return onehot + soft - jax.lax.stop_gradient(soft)


@partial(jax.jit, static_argnames=("n_negatives", "balance"))
def elbo_topic_loss(
    topic_samples0, topic_samples1, j_ids, valid, alpha: float = 0.25, n_negatives: int = 10, mask1=None,
    balance: str = "match",
) -> jax.Array:
    """Monte-Carlo topic term of the ELBO: the topic loss evaluated on N sampled topic assignments.

    topic_samples0: [N, B, L, K], topic_samples1: [N, B, S, K] (e.g. from `sample_topics`, sample n of
    both images drawn jointly). Returns (1/N) sum_n topic_loss(samples0[n], samples1[n], ...). With
    N = 1 and the distributions themselves as the "sample" it equals `topic_loss`. With hard one-hot
    samples each term is -log(1[z_i = z_j] + 1e-6), finite thanks to the 1e-6.
    """
    s0, s1 = jnp.asarray(topic_samples0), jnp.asarray(topic_samples1)
    if s0.ndim != 4 or s1.ndim != 4 or s0.shape[0] != s1.shape[0]:
        raise ValueError(
            f"topic_samples0/1 must be [N, B, L, K] / [N, B, S, K] with one N, got {s0.shape}, {s1.shape}"
        )
    per = jax.vmap(lambda a, b: topic_loss(a, b, j_ids, valid, alpha, n_negatives, mask1, balance))(s0, s1)
    return per.mean()
