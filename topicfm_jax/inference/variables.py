"""Model variables for inference: checked against the config, random, or with calibrated or pooled
BatchNorm statistics."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.config import ModelConfig, preset
from topicfm_jax.inference.preprocess import prepare_image
from topicfm_jax.models.topicfm import TopicFM, init_variables
from topicfm_jax.utils.images import InputError


def prepare_variables(cfg: ModelConfig, variables) -> dict:
    """{'params', 'batch_stats'} as float32 device arrays, checked against cfg (InputError names each misfit)."""
    from topicfm_jax.variable_shapes import shape_mismatches

    if not isinstance(variables, Mapping) or "params" not in variables:
        raise InputError(f"variables: expected a dict with 'params' and 'batch_stats', got {type(variables).__name__}")
    v = {k: _plain(variables[k]) for k in ("params", "batch_stats") if k in variables}
    bad = shape_mismatches(cfg, v)
    if bad:
        raise InputError(f"variables do not fit the config ({len(bad)} problems): " + "; ".join(bad[:8]))
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), v)


def _plain(tree):
    """Nested mappings (dict, FrozenDict) -> nested dicts."""
    return {k: _plain(v) for k, v in tree.items()} if isinstance(tree, Mapping) else tree


def random_variables(cfg: ModelConfig, seed: int = 0) -> dict:
    """`init_variables(cfg, PRNGKey(seed))` (its compiled initialiser is cached per config)."""
    return init_variables(cfg, jax.random.PRNGKey(seed))


_RANDOM_CACHE: dict[tuple[str, int], dict] = {}  # (preset, seed) -> random variables (immutable arrays)


def preset_random_variables(preset_name: str, seed: int = 0) -> dict:
    """`random_variables(preset(preset_name), seed)`, made once per process (the arrays are immutable)."""
    if (preset_name, seed) not in _RANDOM_CACHE:
        _RANDOM_CACHE[(preset_name, seed)] = random_variables(preset(preset_name), seed)
    return _RANDOM_CACHE[(preset_name, seed)]


def _batch_statistics(cfg: ModelConfig):
    """`(params, like, x0, x1) -> batch_stats` (jitted inside): the BatchNorm statistics (mean, biased
    variance) of one training-mode pass of the backbone over x0 and x1 [B, H, W, 1] (batched together
    when their shapes agree, as in training). `like` is a batch_stats tree of the model, for its
    structure only.

    It runs from running statistics 0 and 1: with n = m * old + (1 - m) * batch this gives the
    momentum m and the batch statistics exactly, whatever m is.
    """

    @jax.jit
    def run(params, stats, x0, x1):  # everything an argument: closed-over arrays would be constant-folded
        _, upd = TopicFM(cfg).apply(dict(params=params, batch_stats=stats), x0, x1, True,
                                    method=TopicFM.extract, mutable=["batch_stats"])
        return upd["batch_stats"]

    def stats_of(params, like, x0, x1):
        n0 = run(params, jax.tree.map(jnp.zeros_like, like), x0, x1)
        n1 = run(params, jax.tree.map(jnp.ones_like, like), x0, x1)
        return jax.tree.map(lambda a, b: a / jnp.maximum(1.0 - (b - a), 1e-6), n0, n1)

    return stats_of


def calibrate_batch_stats(cfg: ModelConfig, variables, images) -> dict:
    """Variables whose BatchNorm running statistics are those of `images` (any images, resized by cfg.resize).

    The images are cropped to their common size (multiples of 16) and run through the backbone in
    training mode (`_batch_statistics`). Params are unchanged.
    """
    gs = [prepare_image(im, cfg.resize, f"calibration image {k}")[0] for k, im in enumerate(images)]
    if not gs:
        raise InputError("calibrate_batch_stats: no images")
    h, w = min(g.shape[0] for g in gs), min(g.shape[1] for g in gs)
    x = jnp.asarray(np.stack([g[:h, :w] for g in gs])[..., None])
    v = prepare_variables(cfg, variables)
    stats = _batch_statistics(cfg)(v["params"], v["batch_stats"], x, x)
    return dict(params=v["params"], batch_stats=stats)


def pooled_batch_stats(cfg: ModelConfig, variables, batches: Iterable) -> dict:
    """Variables whose BatchNorm statistics are averaged over many training batches (precise
    BatchNorm): the running averages that training leaves (momentum 0.9, so the last ~10
    batches) are replaced by figures pooled over every batch given. Params are unchanged.

    batches: (image0, image1) pairs of [B, H, W] float32 arrays in [0, 1], the images of a training
    batch (B, H, W may differ between batches; each batch weighs the same). Per batch the backbone
    runs in training mode as a train step runs it (`_batch_statistics`); the mean and the variance are
    then the averages of the batch means and of the batch variances: what the running averages
    estimate, from many more batches. (Not the variance of all the images together, which adds the
    variance of the batch means: training normalises every batch by its own variance.)
    """
    v = prepare_variables(cfg, variables)
    stats_of = _batch_statistics(cfg)
    sums = None
    n = 0
    for k, (im0, im1) in enumerate(batches):
        im0, im1 = np.asarray(im0, np.float32), np.asarray(im1, np.float32)
        if im0.ndim != 3 or im1.ndim != 3 or len(im0) != len(im1):
            raise InputError(f"pooled_batch_stats: batch {k} must be two [B, H, W] arrays with the same B, "
                             f"got {im0.shape} and {im1.shape}")
        s = stats_of(v["params"], v["batch_stats"], jnp.asarray(im0[..., None]), jnp.asarray(im1[..., None]))
        s = jax.tree.map(lambda a: np.asarray(a, np.float64), s)
        sums = s if sums is None else jax.tree.map(np.add, sums, s)
        n += 1
    if not n:
        raise InputError("pooled_batch_stats: no batches")
    return dict(params=v["params"], batch_stats=jax.tree.map(lambda a: jnp.asarray(a / n, jnp.float32), sums))


__all__ = ["prepare_variables", "random_variables", "preset_random_variables", "calibrate_batch_stats",
           "pooled_batch_stats"]
