"""Deterministic, resumable global batches, read by a host thread pool and sharded onto a mesh.

Order: epoch e visits `indices[perm_e]`, `perm_e = np.random.default_rng([seed, e]).permutation(n)`
(identity without shuffling). Global batch s of epoch e is `perm_e[s*B:(s+1)*B]`; process p reads
only its contiguous share `parallel.process_slice(B)` of it, so the processes together read each
index of an epoch once. The position (epoch, step_in_epoch) of the next batch is the whole state:
a loader started at a saved `state()` yields the same batches as one that never stopped.
The position counts global batches, so it does not depend on the process count: a run saved on N
processes and resumed on M (same seed, global batch size and indices) reads on with the same global
batches, each process taking its share `process_slice(B)` of them.

Batches are dicts of [B, ...] arrays (global `jax.Array`s sharded on 'data' with a mesh, this
process's numpy share without one), plus `index` [B] int32, the source index of each row.
String entries (such as `pair_id`) are dropped: look them up with `source[index]`.
With `drop_last=False` the last batch of an epoch is filled up with the epoch's first indices
and a `valid` [B] bool entry marks the real rows (present in every batch then).
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import jax
import numpy as np

from topicfm_jax import parallel


class Source(Protocol):
    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Mapping[str, Any]: ...


def held_out(source: Source | int, n: int) -> np.ndarray:
    """A fixed validation set of n indices, evenly spaced over the source: `arange(n) * N // n`.

    Spread over the whole source (all scenes of an index ordered by scene), independent of any
    seed. Train on `training_indices(source, held)`, its complement.
    """
    total = source if isinstance(source, int) else len(source)
    if not 0 <= n <= total:
        raise ValueError(f"held_out: n={n} must be in [0, {total}] (the source size)")
    return (np.arange(n, dtype=np.int64) * total) // max(n, 1)


def training_indices(source: Source | int, held: np.ndarray) -> np.ndarray:
    """All indices of the source not in `held`, sorted."""
    total = source if isinstance(source, int) else len(source)
    return np.setdiff1d(np.arange(total, dtype=np.int64), np.asarray(held, np.int64))


def stack_examples(examples: Sequence[Mapping[str, Any]], rows: np.ndarray) -> dict[str, np.ndarray]:
    """One batch from source examples: each array entry stacked on a new leading axis (string entries
    dropped), plus `index` [B] int32 = rows, the source indices. Errors name a key whose shapes differ."""
    out = {}
    for key, first in examples[0].items():
        if isinstance(first, str | bytes):
            continue
        values = [np.asarray(e[key]) for e in examples]
        shapes = {v.shape for v in values}
        if len(shapes) > 1:
            raise ValueError(
                f"cannot batch '{key}': shapes differ across samples {sorted(shapes)} "
                f"(source indices {rows.tolist()}); pad or resize to one shape"
            )
        out[key] = np.stack(values)
    if "index" in out:
        raise ValueError("the source has its own 'index' entry, which the loader reserves")
    out["index"] = rows.astype(np.int32)
    return out


class Loader:
    """Iterates global batches of `source` (see the module docstring for the order).

    Args:
      source: `len(source)` and `source[i] -> dict` of numpy arrays (and strings).
      global_batch_size: B, summed over processes; divisible by the process count and the mesh size.
      seed: permutation seed (non-negative).
      mesh: a `parallel.make_mesh()` mesh, or None for this process's numpy share.
      shuffle, drop_last: as usual (see module docstring for drop_last=False).
      start: a `state()` dict to resume from; default epoch 0, step 0.
      indices: the source indices to draw from (e.g. `training_indices`); default all.
      num_epochs: stop after this epoch count (counted from epoch 0); default never stop.
      num_workers: reader threads; prefetch: batches read ahead.
      process_index, process_count: default jax's; set them to simulate another process.
    """

    def __init__(
        self,
        source: Source,
        global_batch_size: int,
        seed: int,
        mesh=None,
        shuffle: bool = True,
        drop_last: bool = True,
        *,
        start: Mapping[str, int] | None = None,
        indices: Sequence[int] | np.ndarray | None = None,
        num_epochs: int | None = None,
        num_workers: int = 4,
        prefetch: int = 2,
        process_index: int | None = None,
        process_count: int | None = None,
    ):
        self.source, self.batch_size, self.seed, self.mesh = source, global_batch_size, seed, mesh
        self.shuffle, self.drop_last, self.num_epochs = shuffle, drop_last, num_epochs
        self.indices = np.arange(len(source), dtype=np.int64) if indices is None else np.asarray(indices)
        if self.indices.ndim != 1 or (len(self.indices) and not (
            0 <= self.indices.min() and self.indices.max() < len(source))):
            raise ValueError(f"indices must be a 1-D array of source indices in [0, {len(source)})")
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        pc = jax.process_count() if process_count is None else process_count
        pi = jax.process_index() if process_index is None else process_index
        if mesh is not None and (pc, pi) != (jax.process_count(), jax.process_index()):
            raise ValueError("process_index/process_count overrides need mesh=None (host batches)")
        if mesh is not None and global_batch_size % mesh.size:
            raise ValueError(f"global batch {global_batch_size} is not divisible by {mesh.size} devices")
        self._share = parallel.process_slice(global_batch_size, pi, pc)
        n = len(self.indices)
        self.steps_per_epoch = n // global_batch_size if drop_last else math.ceil(n / global_batch_size)
        if self.steps_per_epoch == 0:
            raise ValueError(f"{n} samples make no batch of {global_batch_size} (drop_last={drop_last})")
        start = start or {"epoch": 0, "step_in_epoch": 0}
        try:
            epoch, step = int(start["epoch"]), int(start["step_in_epoch"])
        except KeyError as e:
            raise KeyError(f"start must have 'epoch' and 'step_in_epoch', got {dict(start)}") from e
        if epoch < 0 or not 0 <= step <= self.steps_per_epoch:
            raise ValueError(f"start {dict(start)} is outside [0, {self.steps_per_epoch}] steps per epoch")
        self._pos = self._normalize(epoch, step)
        self._pool = cf.ThreadPoolExecutor(max_workers=num_workers, thread_name_prefix="loader")
        self._prefetch = max(prefetch, 1)
        self._pending: collections.deque = collections.deque()  # (pos, rows, valid, futures)
        self._orders: dict[int, np.ndarray] = {}  # epoch -> order, the current and the next

    # -- order --------------------------------------------------------------------------------
    def _normalize(self, epoch: int, step: int) -> tuple[int, int]:
        return (epoch + 1, 0) if step >= self.steps_per_epoch else (epoch, step)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Source indices in the order of epoch `epoch` [n]."""
        if epoch not in self._orders:
            n = len(self.indices)
            perm = np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle else np.arange(n)
            self._orders = {e: o for e, o in self._orders.items() if e >= epoch - 1}
            self._orders[epoch] = self.indices[perm]
        return self._orders[epoch]

    def global_rows(self, epoch: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Source indices [B] of a global batch and their validity [B] (False on fill-up rows)."""
        order = self.epoch_order(epoch)
        rows = order[step * self.batch_size : (step + 1) * self.batch_size]
        valid = np.ones(self.batch_size, bool)
        if len(rows) < self.batch_size:  # drop_last=False, last batch
            valid[len(rows) :] = False
            rows = np.concatenate([rows, np.resize(order, self.batch_size - len(rows))])
        return rows, valid

    # -- iteration ----------------------------------------------------------------------------
    def state(self) -> dict[str, int]:
        """Position of the next batch: {'epoch': e, 'step_in_epoch': s}."""
        return {"epoch": self._pos[0], "step_in_epoch": self._pos[1]}

    def _done(self, pos: tuple[int, int]) -> bool:
        return self.num_epochs is not None and pos[0] >= self.num_epochs

    def _read(self, i: int) -> Mapping[str, Any]:
        try:
            return self.source[i]
        except Exception as e:
            e.add_note(f"(while the loader read source[{i}])")
            raise

    def _fill(self) -> None:
        pos = self._pending[-1][0] if self._pending else None
        pos = self._pos if pos is None else self._normalize(pos[0], pos[1] + 1)
        while len(self._pending) < self._prefetch and not self._done(pos):
            rows, valid = self.global_rows(*pos)
            rows, valid = rows[self._share], valid[self._share]
            futures = [self._pool.submit(self._read, int(i)) for i in rows]
            self._pending.append((pos, rows, valid, futures))
            pos = self._normalize(pos[0], pos[1] + 1)

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if self._done(self._pos):
            raise StopIteration
        self._fill()
        pos, rows, valid, futures = self._pending[0]
        try:
            batch = stack_examples([f.result() for f in futures], rows)
        except BaseException:
            self._cancel()  # the position stays; a retry reads this batch again
            raise
        self._pending.popleft()
        if not self.drop_last:
            batch["valid"] = valid
        self._pos = self._normalize(pos[0], pos[1] + 1)
        self._fill()  # start reading the next batches while this one is used
        if self.mesh is not None:
            batch = parallel.shard_batch(batch, self.mesh)
        return batch

    def _cancel(self) -> None:
        for *_, futures in self._pending:
            for f in futures:
                f.cancel()
        self._pending.clear()

    def close(self) -> None:
        self._cancel()
        self._pool.shutdown(wait=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
