"""Which image pairs to match: exhaustive, sequential, or a pairs file in hloc's format; shards of them.
(The order that keeps each image's features in a bounded cache while they are needed: `pair_order`.)

A pair is a tuple (name0, name1) of image names (paths relative to the image folder, '/' separated).
hloc's pairs file holds one pair per line, `name0 name1`, separated by white space.
"""

from __future__ import annotations

from pathlib import Path

from topicfm_jax.sfm.errors import SfmInputError

Pair = tuple[str, str]


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """Every unordered pair once: N (N - 1) / 2 pairs, each image first in about half of its pairs.

    For i < j the pair is (names[i], names[j]) when j - i is odd, else (names[j], names[i]). The order
    inside a pair matters for AAAI-23 TopicFM, which refines the keypoints of the second image only:
    the first image's keypoints are its coarse grid, the same in every pair, so every image gets
    keypoints shared by many pairs (long tracks, and exact assignment of a query's matches to them).
    """
    return [(a, b) if (j - i) % 2 else (b, a) for i, a in enumerate(names) for j, b in enumerate(names) if j > i]


def sequential_pairs(names: list[str], window: int) -> list[Pair]:
    """Each image with the next `window` images of the list (a video or a walk in capture order), ordered
    inside each pair as `exhaustive_pairs` does."""
    if window < 1:
        raise SfmInputError(f"--sequential needs a window of at least 1 image, got {window}")
    return [(a, names[j]) if (j - i) % 2 else (names[j], a)
            for i, a in enumerate(names) for j in range(i + 1, min(len(names), i + 1 + window))]


def text_lines(path: str | Path, what: str) -> list[tuple[int, list[str]]]:
    """(line number, white-space separated fields) of the lines of a text file that are not blank or '#'
    comments. SfmInputError naming `what` (e.g. "the pairs file") when the file cannot be read."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SfmInputError(f"cannot read {what} {path}: {e.strerror or e}") from None
    lines = ((n, line.strip()) for n, line in enumerate(text.splitlines(), 1))
    return [(n, line.split()) for n, line in lines if line and not line.startswith("#")]


def read_pairs(path: str | Path, known: set[str] | None = None) -> list[Pair]:
    """Pairs of an hloc pairs file (`name0 name1` per line; blank lines and '#' comments skipped).

    Duplicates (also reversed ones) and self-pairs are dropped, the first occurrence kept. With `known`,
    a name that is not in it is an error naming the line. An empty file is an error.
    """
    pairs, seen = [], set()
    for n, parts in text_lines(path, "the pairs file"):
        if len(parts) != 2:
            raise SfmInputError(f"{path}:{n}: expected 'name0 name1', got {' '.join(parts)!r}")
        a, b = parts
        for name in parts:
            if known is not None and name not in known:
                raise SfmInputError(f"{path}:{n}: image {name!r} is not in the image folder")
        key = frozenset(parts)
        if a == b or key in seen:
            continue
        seen.add(key)
        pairs.append((a, b))
    if not pairs:
        raise SfmInputError(f"the pairs file {path} holds no pairs (expected 'name0 name1' lines)")
    return pairs


def write_lines(path: str | Path, lines) -> Path:
    """A text file of `lines` (one per line), its folder made when missing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{line}\n" for line in lines))
    return path


def write_pairs(path: str | Path, pairs: list[Pair]) -> Path:
    """An hloc pairs file, one `name0 name1` line per pair."""
    return write_lines(path, (f"{a} {b}" for a, b in pairs))


def parse_shard(text: str) -> tuple[int, int]:
    """'I/N' -> (I, N) with 0 <= I < N (the I-th of N shards, counted from 0)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise SfmInputError(f"--shard expects I/N (e.g. 0/4: the first of 4 shards), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise SfmInputError(f"--shard I/N needs 0 <= I < N, got {text!r}")
    return i, n


def shard_pairs(pairs: list[Pair], index: int, count: int) -> list[Pair]:
    """The `index`-th of `count` disjoint shares of `pairs`, which together cover them.

    Contiguous blocks of the cache-friendly order (`pair_order.cache_order` of the whole list), so that each
    shard reads few images: shard k gets pairs [k P / count, (k + 1) P / count).
    """
    lo, hi = len(pairs) * index // count, len(pairs) * (index + 1) // count
    return pairs[lo:hi]


def pair_images(pairs: list[Pair]) -> list[str]:
    """The images the pairs use, in order of first use."""
    return list(dict.fromkeys(n for p in pairs for n in p))


__all__ = ["Pair", "exhaustive_pairs", "sequential_pairs", "text_lines", "write_lines", "read_pairs", "write_pairs",
           "parse_shard", "shard_pairs", "pair_images"]
