"""The whole TopicFM model: backbone -> TopicFormer -> coarse matching -> fine refinement.

Images enter as [B, H, W, 1] (NHWC, H and W multiples of 16), padding masks at 1/8 as
[B, H/8, W/8] bool (True = real). Submodule names follow the reference state dict of the config's
generation (AAAI-23: `backbone`, `loftr_coarse`, `loftr_fine`; TopicFM+: `backbone`, `coarse_net`,
`fine_net`) so the converter is one table.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from einops import rearrange

from topicfm_jax.config import COARSE_STRIDE, ModelConfig
from topicfm_jax.models.backbone import FPN
from topicfm_jax.models.coarse import cell_to_pixel, coarse_matches, dual_softmax, match_buffer
from topicfm_jax.models.fine import (
    FineTransformer,
    MixerFineNet,
    dynamic_fine_matching,
    fine_expectation,
    gather_windows,
    pad_for_windows,
    refine_both,
    refine_keypoints,
)
from topicfm_jax.models.topic import TopicFormer
from topicfm_jax.precision import conv_precision, policy_method, uses_bf16
from topicfm_jax.utils.chunks import execution_settings, from_chunks, to_chunks


def _dtype(cfg: ModelConfig):
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


class TopicFM(nn.Module):
    """The model. Its entry points trace inside the precision policy's scope (`cfg.precision`,
    `topicfm_jax.precision`); the work split (`cfg.fine.chunk`, `cfg.execution`) left None is resolved
    for the default backend at trace time (`chunks.execution_settings`)."""

    cfg: ModelConfig

    def setup(self):
        cfg, dt = self.cfg, _dtype(self.cfg)
        ex, pol = execution_settings(cfg), cfg.precision
        self.backbone = FPN(cfg.backbone.initial_dim, tuple(cfg.backbone.block_dims), dtype=dt,
                            weight_grad=cfg.backbone.conv_weight_grad, precision=conv_precision(cfg), plus=cfg.plus,
                            conv_library=cfg.backbone.conv_library, bf16_gemm=uses_bf16(cfg, "conv"))
        topicformer = TopicFormer(cfg.coarse, cfg.fix_zeroed_topic_features, dtype=dt, precision=pol,
                                  token_chunk=ex["token_chunk"], plus=cfg.plus)
        if cfg.plus:
            self.coarse_net = topicformer
            self.fine_net = MixerFineNet(cfg.fine.window, cfg.fine.d_model, cfg.fine.n_mixer_blocks, dtype=dt,
                                         precision=pol)
        else:
            self.loftr_coarse = topicformer
            self.loftr_fine = FineTransformer(cfg.fine.d_model, cfg.fine.nhead, cfg.fine.attention, dtype=dt,
                                              precision=pol)

    def topicformer(self) -> TopicFormer:
        return self.coarse_net if self.cfg.plus else self.loftr_coarse

    def fine_network(self) -> nn.Module:
        """The fine network: f(win0, win1) -> (win0_out, win1_out) (AAAI-23), (..., score_map0) (TopicFM+)."""
        return self.fine_net if self.cfg.plus else self.loftr_fine

    # -- stages ---------------------------------------------------------------------------
    @policy_method
    def extract(self, image0, image1, train: bool = False, valid_hw0=None, valid_hw1=None):
        """Backbone on both images (batched together when shapes agree, as the reference).

        `valid_hw0/1` [B, 2]: real (rows, cols) of padded images, see `FPN`; None = reference.
        -> (feat_c0 [B, h0, w0, C], feat_f0 [B, 4h0, 4w0, Cf], feat_c1, feat_f1)
        """
        dt = _dtype(self.cfg)
        image0, image1 = image0.astype(dt), image1.astype(dt)
        if image0.shape == image1.shape and (valid_hw0 is None) == (valid_hw1 is None):
            vhw = None if valid_hw0 is None else jnp.concatenate([valid_hw0, valid_hw1], axis=0)
            c, f = self.backbone(jnp.concatenate([image0, image1], axis=0), train, vhw)
            b = image0.shape[0]
            return c[:b], f[:b], c[b:], f[b:]
        c0, f0 = self.backbone(image0, train, valid_hw0)
        c1, f1 = self.backbone(image1, train, valid_hw1)
        return c0, f0, c1, f1

    @policy_method
    def coarse(self, feat_c0, feat_c1, mask0=None, mask1=None, rng=None, topic_mask_conf: bool = False,
               conf_matrix: bool = True):
        """TopicFormer + dual softmax. Returns the TopicFormer dict plus `conf_matrix` [B, L, S]
        (left out with conf_matrix=False: `coarse_matches` then finds the matches without it).

        `topic_mask_conf` (AAAI-23 training): pairs of cells with different hard topics get -1e9 before
        the dual softmax, as the reference's training does (TopicFM+ has no topic mask).
        """
        f0 = rearrange(feat_c0, "b h w c -> b (h w) c")
        f1 = rearrange(feat_c1, "b h w c -> b (h w) c")
        m0 = None if mask0 is None else rearrange(mask0, "b h w -> b (h w)")
        m1 = None if mask1 is None else rearrange(mask1, "b h w -> b (h w)")
        out = self.topicformer()(f0, f1, m0, m1, rng=rng)
        pair = None
        if topic_mask_conf:
            pair = out["topic_assign0"][:, :, None] == out["topic_assign1"][:, None, :]
        if conf_matrix:
            out["conf_matrix"] = dual_softmax(out["feat0"], out["feat1"], m0, m1, pair, self.cfg.precision)
        return out

    @policy_method
    def fine_stage(self, feat_f0, feat_f1, i_ids, j_ids, hw0_c, hw1_c, chunk: int | None = None) -> dict:
        """Windows at the slots and the fine network. i_ids, j_ids [B, M]. `chunk`: rows per pass of the
        fine network (`in_chunks`; 0 = one pass; None = `cfg.fine.chunk` resolved for the backend).

        -> dict: win0, win1 [B, M, WW, Cf] (before), win0_out, win1_out (after), expec_f [B, M, 3];
        TopicFM+ also score_map0 [B, M, WW] (detector), logits1 [B, M, WW] (window 1 against the
        detected feature of window 0), coords0, coords1 [B, M, 2] (normalised window offsets of both
        images) and fine_conf [B, M] (max of window 1's heatmap): `fine.dynamic_fine_matching`.
        TopicFM+'s expec_f is (coords1, std of window 1's heatmap).
        """
        cfg = self.cfg
        w = cfg.fine.window
        s0, s1 = feat_f0.shape[1] // hw0_c[0], feat_f1.shape[1] // hw1_c[0]

        def windows(p0, p1, b, i, j):  # from the padded maps
            return (gather_windows(p0, i, hw0_c[1], s0, w, b, padded=True),
                    gather_windows(p1, j, hw1_c[1], s1, w, b, padded=True))

        B, M = i_ids.shape
        b_ids = jnp.broadcast_to(jnp.arange(B, dtype=i_ids.dtype)[:, None], (B, M))
        maps = (pad_for_windows(feat_f0, w), pad_for_windows(feat_f1, w))
        win0, win1 = windows(*maps, b_ids, i_ids, j_ids)  # returned; unused ones are dropped by XLA
        rows = (b_ids.reshape(-1), i_ids.reshape(-1), j_ids.reshape(-1))
        chunk = execution_settings(cfg)["fine_chunk"] if chunk is None else chunk
        outs = in_chunks(self.fine_network(), windows, maps, rows, chunk)
        o0, o1 = outs[0].reshape(win0.shape), outs[1].reshape(win1.shape)
        res = dict(win0=win0, win1=win1, win0_out=o0, win1_out=o1)
        if cfg.plus:
            res["score_map0"] = outs[2].reshape(win0.shape[:-1])
            res.update(dynamic_fine_matching(o0, o1, res["score_map0"], cfg.precision))
        else:
            res["expec_f"] = fine_expectation(o0, o1, cfg.precision)
        return res

    @policy_method
    def fine(self, feat_f0, feat_f1, i_ids, j_ids, hw0_c, hw1_c):
        """`fine_stage` as a tuple (win0, win1, win0_out, win1_out, expec_f) (see there)."""
        r = self.fine_stage(feat_f0, feat_f1, i_ids, j_ids, hw0_c, hw1_c)
        return r["win0"], r["win1"], r["win0_out"], r["win1_out"], r["expec_f"]

    @policy_method
    def fine_on_valid(self, feat_f0, feat_f1, cm, hw0_c, hw1_c) -> dict:
        """`fine_stage` on the leading slots of the buffer that hold matches.

        Valid slots come first (the buffer is sorted by confidence), so the fine stage runs on the
        first `size` slots, `size` the smallest of `fine_sizes(M)` that holds the batch's largest
        match count (`nn.switch`: one compiled branch per size, one executed). A full buffer runs on
        all M slots. Outputs are padded back to M with zeros.
        """
        M = cm.i_ids.shape[1]
        sizes = fine_sizes(M)

        def branch(size):
            def run(mdl, f0, f1, i_ids, j_ids):
                outs = mdl.fine_stage(f0, f1, i_ids[:, :size], j_ids[:, :size], hw0_c, hw1_c)
                return {k: jnp.pad(x, [(0, 0), (0, M - size)] + [(0, 0)] * (x.ndim - 2)) for k, x in outs.items()}

            return run

        n = cm.valid.sum(axis=1).max()
        idx = jnp.searchsorted(jnp.asarray(sizes), n, method="compare_all").astype(jnp.int32)  # loop-free
        return nn.switch(idx, [branch(sz) for sz in sizes], self, feat_f0, feat_f1, cm.i_ids, cm.j_ids)

    # -- training -------------------------------------------------------------------------
    @policy_method
    def forward_train(self, image0, image1, mask0, mask1, rng, gt):
        """Training forward (BatchNorm in training mode, Gumbel-top-k covisible topics per pair).

        image0/1 [B, H, W, 1]; mask0/1 [B, h, w] padding masks or None; gt a `CoarseGT`.
        Returns the outputs `losses.total_loss` reads: conf_matrix [B, L, S] (AAAI-23: masked to
        same-topic pairs; TopicFM+: no topic mask), prob_topics0/1, the fine slots (b_ids, i_ids, j_ids,
        fine_mask [B, M]) and, AAAI-23, their expec_f [B, M, 3]; with cfg.loss.elbo_samples = N also
        conf_matrix_samples [N, B, L, S].
        TopicFM+ instead returns what its (sym_epi) fine loss needs, per slot: mkpts0_c, mkpts1_c and
        the refined mkpts0_f, mkpts1_f [B, M, 2] (input pixels), coords0, coords1 [B, M, 2], score_map0
        (detector logits) and logits1 [B, M, WW] (window 1's logits), fine_conf [B, M]; no expec_f, so
        the AAAI-23 fine loss is not applied to it.
        """
        cfg = self.cfg
        r_topic, r_slots = jax.random.split(rng)
        c0, f0, c1, f1 = self.extract(image0, image1, train=True)
        hw0_c, hw1_c = c0.shape[1:3], c1.shape[1:3]
        n = cfg.loss.elbo_samples
        topic_mask = not cfg.plus
        if n > 0:
            samples = [self.coarse(c0, c1, mask0, mask1, r, topic_mask_conf=topic_mask)
                       for r in jax.random.split(r_topic, n)]
            out = dict(samples[0])
            out["conf_matrix_samples"] = jnp.stack([s["conf_matrix"] for s in samples])
        else:
            out = self.coarse(c0, c1, mask0, mask1, r_topic, topic_mask_conf=topic_mask)
        i_ids, j_ids, fmask = training_slots(r_slots, out["conf_matrix"], gt, hw0_c, hw1_c, cfg, mask0, mask1)
        # one pass: the training slots are few (train_coarse_percent of L per pair), and a chunked scan's
        # backward stacks its residuals and writes them back chunk by chunk (on CPU the lite step took
        # 2.02 s with 128-row chunks against 1.78 s in one pass, alternated)
        fo = self.fine_stage(f0, f1, i_ids, j_ids, hw0_c, hw1_c, chunk=0)
        B = i_ids.shape[0]
        res = dict(
            conf_matrix=out["conf_matrix"],
            prob_topics0=out["prob_topics0"],
            prob_topics1=out["prob_topics1"],
            topk_ids=out.get("topk_ids"),
            b_ids=jnp.broadcast_to(jnp.arange(B)[:, None], i_ids.shape),
            i_ids=i_ids,
            j_ids=j_ids,
            fine_mask=fmask,
            **({"conf_matrix_samples": out["conf_matrix_samples"]} if n > 0 else {}),
            **({"mask1": mask1} if mask1 is not None else {}),
        )
        if cfg.plus:
            scale_c = image0.shape[1] / hw0_c[0]
            mk0, mk1 = cell_to_pixel(i_ids, hw0_c[1], scale_c), cell_to_pixel(j_ids, hw1_c[1], scale_c)
            mk0_f, mk1_f, _ = refine_both(mk0, mk1, 1.0, fo, cfg.fine.window, image0.shape[1] / f0.shape[1])
            res.update(mkpts0_c=mk0, mkpts1_c=mk1, mkpts0_f=mk0_f, mkpts1_f=mk1_f,
                       **{k: fo[k] for k in ("coords0", "coords1", "score_map0", "logits1", "fine_conf")})
        else:
            res["expec_f"] = fo["expec_f"]
        return res

    # -- inference ------------------------------------------------------------------------
    @policy_method
    def features(self, image, valid_hw=None):
        """Backbone on one batch of images (inference): image [B, H, W, 1] -> (feat_c [B, H/8, W/8, C],
        feat_f [B, H/2, W/2, Cf]). `valid_hw` [B, 2]: real (rows, cols) of padded images (see `FPN`).

        What `__call__` computes per image, so that features made once per image can be matched
        against many others with `match_features` (`inference.staged`)."""
        return self.backbone(image.astype(_dtype(self.cfg)), False, valid_hw)

    @policy_method
    def __call__(self, image0, image1, mask0=None, mask1=None, max_matches=None, valid_hw0=None, valid_hw1=None,
                 conf_matrix: bool = True):
        """Inference forward. image0 [B, H0, W0, 1], image1 [B, H1, W1, 1] -> dict of arrays.

        mask0/1 [B, H/8, W/8] bool: padding masks as the reference takes them (TopicFormer and
        matching). valid_hw0/1 [B, 2]: also make the backbone ignore the padding (see `FPN`).
        The backbone (`extract`) followed by `match_features`; see there for the keys.
        """
        c0, f0, c1, f1 = self.extract(image0, image1, False, valid_hw0, valid_hw1)
        return self.match_features(c0, f0, c1, f1, mask0, mask1, max_matches, conf_matrix)

    @policy_method
    def match_features(self, c0, f0, c1, f1, mask0=None, mask1=None, max_matches=None, conf_matrix: bool = True):
        """Everything after the backbone: TopicFormer, coarse matching, fine refinement.

        c0/1 [B, h, w, C] coarse and f0/1 [B, 4h, 4w, Cf] fine backbone features (`extract` or
        `features`); masks as in `__call__`. Keypoints are in the pixels of the network input
        (8 per coarse cell).

        Keys: everything of `coarse` plus feat_c0/1, feat_f0/1 (NHWC), the CoarseMatches fields
        (i_ids, j_ids, valid, mkpts0_c, mkpts1_c, [B, M]; coarse_mconf their confidence), win0/1 and
        win0_out/win1_out [B, M, WW, Cf], expec_f [B, M, 3], mkpts0_f, mkpts1_f [B, M, 2] and mconf
        [B, M], the final confidence (AAAI-23: the coarse one; TopicFM+: fine x coarse). TopicFM+ also
        has the other `fine_stage` keys (score_map0, logits1, coords0/1, fine_conf). Slots are in
        coarse-confidence order (descending), the reference's order of the matches.
        """
        cfg = self.cfg
        hw0_c, hw1_c = c0.shape[1:3], c1.shape[1:3]
        out = self.coarse(c0, c1, mask0, mask1, conf_matrix=conf_matrix)
        scale_c = float(COARSE_STRIDE)
        mm = max_matches if max_matches is not None else cfg.match.max_matches
        if conf_matrix:
            cm = match_buffer(out["conf_matrix"], hw0_c, hw1_c, scale_c, cfg.match.thr, cfg.match.border_rm, mm,
                              mask0, mask1)
        else:
            ex = execution_settings(cfg)
            cm = coarse_matches(out["feat0"], out["feat1"], hw0_c, hw1_c, scale_c, cfg.match.thr,
                                cfg.match.border_rm, mm, mask0, mask1, rows_per_block=ex["coarse_rows"],
                                col_tile=ex["coarse_col_tile"], keep_bytes=ex["coarse_keep_bytes"],
                                policy=cfg.precision)
        if cfg.match.fine_on_valid_only:
            fo = self.fine_on_valid(f0, f1, cm, hw0_c, hw1_c)
        else:
            fo = self.fine_stage(f0, f1, cm.i_ids, cm.j_ids, hw0_c, hw1_c)
        scale_f = COARSE_STRIDE * hw0_c[0] / f0.shape[1]
        if cfg.plus:  # both keypoints refined, confidence = fine x coarse
            mk0_f, mk1_f, mconf = refine_both(cm.mkpts0_c, cm.mkpts1_c, cm.confidence, fo, cfg.fine.window, scale_f)
        else:  # the AAAI-23 reference does not refine image0's keypoints
            mk0_f, mconf = cm.mkpts0_c, cm.confidence
            mk1_f = refine_keypoints(cm.mkpts1_c, fo["expec_f"], cfg.fine.window, scale_f)
        out.update(fo)
        out.update(
            feat_c0=c0, feat_c1=c1, feat_f0=f0, feat_f1=f1,
            i_ids=cm.i_ids, j_ids=cm.j_ids, mconf=mconf, coarse_mconf=cm.confidence, valid=cm.valid,
            mkpts0_c=cm.mkpts0_c, mkpts1_c=cm.mkpts1_c, mkpts0_f=mk0_f, mkpts1_f=mk1_f,
        )
        return out


def in_chunks(module, windows, maps, rows, chunk: int):
    """module(*windows(*maps, *rows)) for rows = (b, i, j) [N], `chunk` rows at a time (0: all at once).

    `windows` gathers the [n, WW, Cf] windows of n rows from the fine maps; `module` is the fine
    network (its outputs: a tuple of [n, ...] arrays). On a full buffer the fine stage is memory-bound
    when done at once (every [N, 25, 128] activation is 61 MB at N = 4800), so the rows go through in
    cache-sized chunks (nn.scan, weights shared, gathering inside each chunk; on CPU:
    `chunks.CPU_EXECUTION`, GPUs and TPUs take them all at once). Rows are independent: the result is
    the same as one call. N is padded to a multiple of `chunk` with cell 0 (sliced off after).
    """
    N = rows[0].shape[0]
    if chunk <= 0 or N <= chunk:
        return module(*windows(*maps, *rows))
    scan = nn.scan(lambda mdl, m, r: (m, mdl(*windows(*m, *r))), variable_broadcast="params",
                   split_rngs={"params": False})
    _, outs = scan(module, maps, tuple(to_chunks(r, chunk) for r in rows))
    return tuple(from_chunks(o, N) for o in outs)


def fine_sizes(M: int, smallest: int = 256) -> list[int]:
    """Fine-stage slot counts compiled for a buffer of M slots: 256, 512, ... (< M), then M."""
    sizes, s = [], smallest
    while s < M:
        sizes.append(s)
        s *= 2
    return sizes + [M]


def num_train_slots(L: int, S: int, cfg: ModelConfig) -> tuple[int, int]:
    """(fine slots per pair, of which at least this many are ground-truth pads).

    The reference draws max(L, S) * train_coarse_percent slots per pair (over the batch), filling
    them with predicted coarse matches and padding with at least `train_pad_num_gt_min` GT matches.
    """
    m = max(1, int(math.ceil(max(L, S) * cfg.match.train_coarse_percent)))
    return m, min(cfg.match.train_pad_num_gt_min, m)


def training_slots(rng, conf, gt, hw0_c, hw1_c, cfg: ModelConfig, mask0=None, mask1=None):
    """Fine-level slots for training: predicted mutual-NN matches first, then sampled GT matches.

    conf [B, L, S]; gt a `CoarseGT`. Returns (i_ids, j_ids, mask) [B, M]. Slot k < M - n_pad holds
    the k-th most confident predicted match when there is one; every other slot holds a GT match
    drawn uniformly (with replacement, as the reference's randint). mask is False where a slot holds
    nothing (a pair without GT and without predictions).
    """
    B, L, S = conf.shape
    M, n_pad = num_train_slots(L, S, cfg)
    n_pred = M - n_pad
    k = jnp.arange(M)[None]
    if n_pred > 0:
        pred = match_buffer(jax.lax.stop_gradient(conf), hw0_c, hw1_c, 1.0, cfg.match.thr, cfg.match.border_rm,
                            n_pred, mask0, mask1)
        pad = lambda x: jnp.pad(x, ((0, 0), (0, n_pad)))  # noqa: E731
        p_i, p_j, p_v = pad(pred.i_ids), pad(pred.j_ids), pad(pred.valid)
    else:
        p_i = p_j = jnp.zeros((B, M), jnp.int32)
        p_v = jnp.zeros((B, M), bool)
    logits = jnp.where(gt.valid, 0.0, -jnp.inf)
    has_gt = gt.valid.any(axis=1, keepdims=True)
    g_i = jax.random.categorical(rng, jnp.where(has_gt, logits, 0.0), axis=-1, shape=(M, B)).T.astype(jnp.int32)
    g_j = jnp.take_along_axis(gt.j_ids, g_i, axis=1)
    use_pred = p_v & (k < n_pred)
    i_ids = jnp.where(use_pred, p_i, g_i)
    j_ids = jnp.where(use_pred, p_j, g_j)
    mask = use_pred | jnp.broadcast_to(has_gt, (B, M))
    return i_ids, j_ids, mask


@functools.lru_cache(maxsize=8)
def _compiled_init(cfg: ModelConfig, image_hw: tuple[int, int]):
    x = jax.ShapeDtypeStruct((1, *image_hw, 1), jnp.float32)
    lowered = jax.jit(TopicFM(cfg).init).lower(jax.ShapeDtypeStruct((2,), jnp.uint32), x, x)
    try:  # initialisation runs once: XLA optimisations would only cost compile time
        return lowered.compile({"xla_backend_optimization_level": 0})
    except Exception:  # noqa: BLE001 - a backend that rejects the option
        return lowered.compile()


def init_variables(cfg: ModelConfig, rng=None, image_hw=(64, 64)):
    """Random variables {'params', 'batch_stats'} for `cfg` (shapes do not depend on image_hw).

    The compiled initialiser is cached per (cfg, image_hw), so repeated calls are cheap.
    """
    rng = jax.random.PRNGKey(0) if rng is None else rng
    x = jnp.zeros((1, *image_hw, 1), jnp.float32)
    return _compiled_init(cfg, tuple(image_hw))(rng, x, x)
