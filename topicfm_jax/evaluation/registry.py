"""The benchmark kinds by the manifest's "kind": {kind: Benchmark instance}."""

from __future__ import annotations

from topicfm_jax.evaluation import correspondences, homography, pose
from topicfm_jax.evaluation.base import Benchmark

BENCHMARKS: dict[str, Benchmark] = {b.kind: b for b in (homography.BENCHMARK, pose.BENCHMARK,
                                                        correspondences.BENCHMARK)}
KINDS = tuple(BENCHMARKS)


def get(kind: str) -> Benchmark:
    """The benchmark of a kind (a pair's or a record's "kind"); ValueError naming the known kinds."""
    try:
        return BENCHMARKS[kind]
    except KeyError:
        raise ValueError(f"unknown benchmark kind {kind!r}; expected one of {', '.join(KINDS)}") from None


def error_keys() -> tuple[str, ...]:
    """Every record field that holds inf for a failed estimate (written as null in results.json)."""
    return tuple(k for b in BENCHMARKS.values() for k in b.error_keys)
