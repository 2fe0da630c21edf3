"""Weights after training: the average of several checkpoints of a run, and BatchNorm statistics pooled
over the run's own training pairs (`topicfm-jax pack --average ... --bn-pairs N`).

Averaging the weights of checkpoints a few hundred steps apart, late in a run at a constant learning
rate, evens out the noise of small-batch steps (stochastic weight averaging). The BatchNorm running
statistics that training leaves are an exponential average of the last ~10 batches (momentum 0.9), so
at batch 2 they are those of about 20 pairs and move from checkpoint to checkpoint; and an average of
weights needs statistics of its own. `pooled_batch_stats` recomputes them over as many pairs as asked,
drawn as the run draws its training pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import jax
import numpy as np

from topicfm_jax.config import TrainConfig


class AveragingError(ValueError):
    """Variables that cannot be averaged, or a run folder whose pairs cannot be drawn again."""


def average_variables(trees: Sequence[dict]) -> dict:
    """The element-wise mean of {'params', 'batch_stats'} trees of one model (float64 sums, float32 out).

    Raises AveragingError when the trees differ in structure or in any array's shape.
    """
    if not trees:
        raise AveragingError("average_variables: no variables given")
    picked = [{k: t[k] for k in ("params", "batch_stats")} for t in trees]
    first = picked[0]
    ref = jax.tree_util.tree_structure(first)
    for k, other in enumerate(picked[1:], 1):
        if jax.tree_util.tree_structure(other) != ref:
            raise AveragingError(f"average_variables: variables {k} have other parameters than variables 0")
        pairs = zip(jax.tree_util.tree_flatten_with_path(first)[0], jax.tree.leaves(other))
        bad = [(jax.tree_util.keystr(p), np.shape(a), np.shape(b)) for (p, a), b in pairs if np.shape(a) != np.shape(b)]
        if bad:
            path, want, got = bad[0]
            raise AveragingError(f"average_variables: {path} is {got} in variables {k}, {want} in variables 0")

    def mean(*xs):
        return (sum(np.asarray(x, np.float64) for x in xs) / len(xs)).astype(np.float32)

    return jax.tree.map(mean, *picked)


def run_batches(meta: dict, n_pairs: int, seed: int = 0, batch_size: int | None = None
                ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(image0, image1) batches [B, H, W] of `n_pairs` training pairs of the run whose config.json is `meta`.

    The pairs come from the run's own training source (its data, image size, dataset seed, warps and
    photometric changes, from the 'train' and 'run' keys) and its training indices: never its held-out
    pairs. `seed` picks which pairs; B is `batch_size` (default the run's global batch), the last batch
    may be smaller.
    """
    from topicfm_jax.data.loader import stack_examples
    from topicfm_jax.training.loop import build_data
    from topicfm_jax.training.run_config import recorded_run_config

    run = recorded_run_config(meta)
    if run is None or "train" not in meta:
        raise AveragingError("the folder's config.json has no 'run' and 'train' keys (written by train.py), "
                             "so its training pairs cannot be drawn again")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    train = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["train"].items() if k in fields}
    train_cfg = TrainConfig(**train)
    data = build_data(train_cfg, run)
    if n_pairs < 1 or n_pairs > len(data.train_idx):
        raise AveragingError(f"n_pairs must be in [1, {len(data.train_idx)}] (the run's training pairs), got {n_pairs}")
    b = batch_size or train_cfg.batch_size
    picks = np.random.default_rng(seed).choice(data.train_idx, size=n_pairs, replace=False)
    for start in range(0, n_pairs, b):
        rows = picks[start:start + b]
        batch = stack_examples([data.source[int(i)] for i in rows], rows)  # the loader's batching and its checks
        yield batch["image0"], batch["image1"]
