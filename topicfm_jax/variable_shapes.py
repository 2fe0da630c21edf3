"""The flax variables a model config implies: their shapes, and how a given variables tree misfits them.

Shared by every place that takes weights: model folders (`checkpoint`), `inference.variables` and the
reference converter (`reference.convert`).
"""

from __future__ import annotations

import functools

import jax
import numpy as np
from flax import traverse_util

from topicfm_jax.config import ModelConfig


@functools.lru_cache(maxsize=16)
def expected_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Flat {(collection, *path): shape} of the flax variables for cfg (no compute; cached per cfg).

    Treat the result as read-only: it is shared between callers."""
    from topicfm_jax.models.topicfm import TopicFM

    x = jax.ShapeDtypeStruct((1, 64, 64, 1), np.float32)
    shapes = jax.eval_shape(lambda a, b: TopicFM(cfg).init(jax.random.PRNGKey(0), a, b), x, x)
    return {k: tuple(v.shape) for k, v in traverse_util.flatten_dict(shapes).items()}


def shape_mismatches(cfg: ModelConfig, variables, what: str = "variables") -> list[str]:
    """Every flax variable whose shape differs from what `cfg` expects, and every extra one."""
    want = expected_shapes(cfg)
    got = {k: tuple(np.shape(v)) for k, v in traverse_util.flatten_dict(variables).items()}
    bad = [f"{'/'.join(k)}: {what} {got.get(k)} vs config {s}" for k, s in want.items() if got.get(k) != s]
    return bad + [f"{'/'.join(k)}: not in the model" for k in got if k not in want]
