"""Model variables for inference: checked against the config, random, or with calibrated BatchNorm statistics."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from topicfm_jax.config import ModelConfig, preset
from topicfm_jax.inference.preprocess import prepare_image
from topicfm_jax.models.topicfm import TopicFM, init_variables
from topicfm_jax.utils.images import InputError


def prepare_variables(cfg: ModelConfig, variables) -> dict:
    """{'params', 'batch_stats'} as float32 device arrays, checked against cfg (InputError names each misfit)."""
    from topicfm_jax.reference.convert import shape_mismatches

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


def calibrate_batch_stats(cfg: ModelConfig, variables, images) -> dict:
    """Variables whose BatchNorm running statistics are those of `images` (any images, resized by cfg.resize).

    The images are cropped to their common size (multiples of 16) and run through the backbone in
    training mode twice, from running statistics 0 and 1: with n = m * old + (1 - m) * batch this gives
    the momentum m and the batch statistics exactly, whatever m is. Params are unchanged.
    """
    gs = [prepare_image(im, cfg.resize, f"calibration image {k}")[0] for k, im in enumerate(images)]
    if not gs:
        raise InputError("calibrate_batch_stats: no images")
    h, w = min(g.shape[0] for g in gs), min(g.shape[1] for g in gs)
    x = jnp.asarray(np.stack([g[:h, :w] for g in gs])[..., None])
    v = prepare_variables(cfg, variables)

    @jax.jit
    def run(params, stats, x):  # everything an argument: closed-over arrays would be constant-folded
        _, upd = TopicFM(cfg).apply(dict(params=params, batch_stats=stats), x, x, True,
                                    method=TopicFM.extract, mutable=["batch_stats"])
        return upd["batch_stats"]

    n0 = run(v["params"], jax.tree.map(jnp.zeros_like, v["batch_stats"]), x)
    n1 = run(v["params"], jax.tree.map(jnp.ones_like, v["batch_stats"]), x)
    stats = jax.tree.map(lambda a, b: a / jnp.maximum(1.0 - (b - a), 1e-6), n0, n1)
    return dict(params=v["params"], batch_stats=stats)


__all__ = ["prepare_variables", "random_variables", "preset_random_variables", "calibrate_batch_stats"]
