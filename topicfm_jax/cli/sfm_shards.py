"""The share of the pairs one process matches, for `match-pairs`, `reconstruct` and `localize` (`--shard I/N | auto`):
the options, matching the share into its shard file, and, when every share is a process of one JAX
runtime, waiting for all and merging the shards (process 0)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_shard_options(p: argparse.ArgumentParser, default: str | None) -> None:
    """--shard I/N | auto, and the flags that join JAX's distributed runtime by hand (as train.py's)."""
    p.add_argument("--shard", default=default, metavar="I/N|auto",
                   help="match the I-th (from 0) of N disjoint shares of the pairs; auto: I and N from JAX's "
                        "distributed runtime (srun, mpirun, or the three flags below), else from a SLURM job array")
    p.add_argument("--coordinator", help="--shard auto without a launcher: HOST:PORT where process 0 listens "
                   "(default: $JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=int, help="--shard auto without a launcher: the number of processes")
    p.add_argument("--process-id", type=int, help="--shard auto without a launcher: this process's rank, 0 .. N-1")


def resolve_share(args):
    """This process's share of the pairs (`sfm.pairs.shards.resolve_shard`: --shard I/N or auto); before any other
    JAX call, since it may join JAX's distributed runtime."""
    from topicfm_jax.sfm.pairs.shards import resolve_shard

    return resolve_shard(args.shard, coordinator=args.coordinator, num_processes=args.num_processes,
                         process_id=args.process_id)


def match_share(args, names, pairs, share, matcher, what, folder=None):
    """Match this process's share of `pairs` into FOLDER/raw_matches.shard-I-of-N.h5 (FOLDER: args.out unless
    given; localize's: its work folder). -> (the line to print, path)."""
    from topicfm_jax.sfm.matching.pair_matching import match_pairs
    from topicfm_jax.sfm.matching.store import MatchStore, matcher_settings, shard_path
    from topicfm_jax.sfm.pairs.lists import shard_pairs
    from topicfm_jax.sfm.pairs.order import cache_order

    index, count = share.index, share.count
    # every shard orders the same list the same way, then takes its block: disjoint, together complete
    mine = shard_pairs(cache_order(pairs, len(names) + 1), index, count)
    path = shard_path(args.out if folder is None else folder, index, count)
    with MatchStore(path, matcher_settings(matcher, what)) as store:
        store.file.attrs["shard"] = json.dumps({"index": index, "count": count, "pairs": len(mine),
                                                "all_pairs": len(pairs)})
        stats = match_pairs(matcher, Path(args.images), mine, store, cache_mb=args.cache_mb, batch=args.batch,
                            progress=not args.no_progress, desc=f"shard {index}/{count}")
    source = "" if share.source == "--shard" else f" (from {share.source})"
    return (f"shard {index}/{count}{source}: {stats.pairs_matched} pairs matched, {stats.pairs_done_before} already "
            f"done, {stats.pairs_skipped} skipped, {stats.extracted} backbone passes ({stats.seconds:.0f} s) -> "
            f"{path}"), path


def finish_shares(share, out, command: str) -> str:
    """After this process's share: with every share in one JAX runtime, wait for all, and process 0 merges the
    shards into OUT/raw_matches.h5; then leave the runtime. -> what to add to the line."""
    from topicfm_jax.sfm.matching.store import merge_shards
    from topicfm_jax.sfm.pairs.shards import leave, wait_for_all

    note = ""
    if share.together:
        wait_for_all(f"topicfm-jax {command}: every shard matched")
        if share.index == 0:
            path, copied = merge_shards(out, share.count)
            note = f"; all {share.count} shards done, {copied} pairs merged into {path}"
        else:
            then = {"reconstruct": " and builds the model", "localize": " and localizes the queries"}
            note = "; process 0 merges the shards" + then.get(command, "")
    if share.joined:
        leave()
    return note


__all__ = ["add_shard_options", "resolve_share", "match_share", "finish_shares"]
