"""The per-query results of a `localize` run on disk, so that a rerun goes on query by query, and hloc's
files of the queries, made from them.

`QueryRecord` (an HDF5 file in the run's work folder, `QUERIES_FILE`) holds one group per finished query,
under the query's name (a '/' in it makes nested groups, as in features.h5):
- attribute `result`: the `QueryResult` as JSON (pose, 2D-3D matches, inliers, reason of a failure, the
  model images used), `pairs`: the model images it was paired with (a rerun with other pairs localizes it
  again); `done` is set last, after a flush, so a run killed mid-write leaves at most one
  unfinished group, which the next run computes again;
- `keypoints` [K, 2] float32 and `scores` [K]: the query's keypoints: the query side of the raw matches of
  all its pairs, pooled in the pairs' order and merged within the radius (`keypoints.merge_points`), as
  `reconstruct` merges an image's keypoints;
- `matches` [L, 2] int32 (query keypoint, model keypoint), `match_scores` [L] float32 and `offsets`
  [P + 1] with the attribute `images` (JSON, the P model images): each (query, model image) pair's index
  matches, one-to-one, the model side being the model keypoint each match was assigned to (matches
  assigned to none left out).
The file's `settings` attribute (what the results depend on: the raw matches' settings, the radius, the
RANSAC threshold, the refinement, the model's size) must equal the run's; a file made with other settings
is started again (the raw matches, in the store, are kept).

`write_hloc_files` then writes hloc's layout beside the poses file, so that hloc's own `localize_sfm`
(covisibility clustering and all) runs on TopicFM's queries: PREFIX_features.h5 (the model images'
keypoints, which the model's points2D are, for the model images of the query pairs, and every query's),
PREFIX_matches.h5 (a group per pair named `names_to_pair(query, model image)`, matches0 over the query's
keypoints) and PREFIX_pairs.txt (`query model_image` lines, hloc's retrieval file).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.io.hloc_files import FeaturesWriter, MatchesWriter
from topicfm_jax.sfm.io.settings_file import SettingsFile
from topicfm_jax.sfm.keypoints.merge import merge_points, one_to_one
from topicfm_jax.sfm.localization.absolute_pose import QueryResult
from topicfm_jax.sfm.pairs.lists import write_lines
from topicfm_jax.utils.whole_files import written_whole

QUERIES_FILE = "queries.h5"


@dataclasses.dataclass
class QueryMatches:
    """A query's keypoints and its index matches with model images (the module doc's datasets)."""

    keypoints: np.ndarray
    scores: np.ndarray
    images: list[str]
    matches: np.ndarray
    match_scores: np.ndarray
    offsets: np.ndarray

    def pair(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(index matches [L, 2], scores [L]) of the k-th model image."""
        lo, hi = self.offsets[k], self.offsets[k + 1]
        return self.matches[lo:hi], self.match_scores[lo:hi]


def query_matches(raw: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], assigned: dict[str, np.ndarray],
                  radius: float) -> QueryMatches:
    """A query's keypoints and index matches (module doc) from its raw matches {model image: (query keypoints,
    model-image keypoints, scores)} and each model image's assignment of its side (`absolute_pose.assign_to_model`;
    a model image it lacks is left out)."""
    names = list(raw)
    pts = [np.asarray(raw[n][0], np.float64).reshape(-1, 2) for n in names]
    ws = [np.asarray(raw[n][2], np.float32).reshape(-1) for n in names]
    kp, w, a = merge_points(np.concatenate(pts) if pts else np.zeros((0, 2)),
                            np.concatenate(ws) if ws else np.zeros(0), radius)
    images, blocks, scores, offsets, lo = [], [], [], [0], 0
    for n, p, s in zip(names, pts, ws):
        iq, lo = a[lo:lo + len(p)], lo + len(p)
        if n not in assigned:
            continue
        idb = assigned[n]
        ok = idb >= 0
        keep = one_to_one(iq[ok], idb[ok], s[ok])
        images.append(n)
        blocks.append(np.stack([iq[ok][keep], idb[ok][keep]], -1).astype(np.int32).reshape(-1, 2))
        scores.append(s[ok][keep])
        offsets.append(offsets[-1] + len(keep))
    return QueryMatches(kp, w, images, np.concatenate(blocks) if blocks else np.zeros((0, 2), np.int32),
                        np.concatenate(scores) if scores else np.zeros(0, np.float32), np.asarray(offsets, np.int64))


class QueryRecord(SettingsFile):
    """The finished queries of a localization run (module doc). Use as a context manager."""

    what = "localized queries"

    def __init__(self, path: str | Path, settings: dict):
        super().__init__(path, settings, refuse=False, damaged="restart")  # other settings: localized again

    def has(self, name: str, pairs: list[str] | None = None) -> bool:
        """Whether the query is recorded (and, with `pairs`, was localized from the pairs with these model
        images: a query given other pairs is localized again)."""
        if name not in self.file or not self.file[name].attrs.get("done", False):
            return False
        return pairs is None or json.loads(self.file[name].attrs.get("pairs", "null")) == list(pairs)

    def result(self, name: str) -> QueryResult:
        d = json.loads(self.file[name].attrs["result"])
        d["qvec"], d["tvec"] = tuple(d["qvec"]), tuple(d["tvec"])
        return QueryResult(**d)

    def matches(self, name: str) -> QueryMatches:
        g = self.file[name]
        return QueryMatches(g["keypoints"][()], g["scores"][()], json.loads(g.attrs["images"]), g["matches"][()],
                            g["match_scores"][()], g["offsets"][()])

    def write(self, result: QueryResult, qm: QueryMatches, pairs: list[str]) -> None:
        """Record one query localized from its pairs with the model images `pairs` (replacing an unfinished
        or outdated group) and flush."""
        if result.name in self.file:
            del self.file[result.name]
        g = self.file.create_group(result.name)
        g.create_dataset("keypoints", data=np.asarray(qm.keypoints, np.float32).reshape(-1, 2))
        g.create_dataset("scores", data=np.asarray(qm.scores, np.float32))
        g.create_dataset("matches", data=np.asarray(qm.matches, np.int32).reshape(-1, 2))
        g.create_dataset("match_scores", data=np.asarray(qm.match_scores, np.float32))
        g.create_dataset("offsets", data=np.asarray(qm.offsets, np.int64))
        g.attrs["images"] = json.dumps(qm.images)
        g.attrs["pairs"] = json.dumps(list(pairs))
        g.attrs["result"] = json.dumps(dataclasses.asdict(result))
        self.file.flush()
        g.attrs["done"] = True
        self.file.flush()


def write_hloc_files(record: QueryRecord, index, queries: list[str], prefix: str | Path) -> tuple[Path, Path, Path]:
    """PREFIX_features.h5, PREFIX_matches.h5 and PREFIX_pairs.txt of the recorded queries (module doc), each
    written whole. index: the model's `absolute_pose.ModelIndex`. -> the three paths."""
    prefix = Path(prefix)
    feats = prefix.with_name(prefix.name + "_features.h5")
    matches = prefix.with_name(prefix.name + "_matches.h5")
    pairs_file = prefix.with_name(prefix.name + "_pairs.txt")
    done = [q for q in queries if record.has(q)]
    model_images = list(dict.fromkeys(n for q in done for n in json.loads(record.file[q].attrs["images"])))
    with FeaturesWriter(feats) as f:
        for n in model_images:
            f.add(n, np.asarray(index.image(n)[0], np.float32))
        for q in done:
            g = record.file[q]
            f.add(q, g["keypoints"][()], g["scores"][()])
    lines = []
    with MatchesWriter(matches) as m:
        for q in done:
            qm = record.matches(q)
            for k, n in enumerate(qm.images):
                idx, s = qm.pair(k)
                m.add(q, n, idx, s, len(qm.keypoints))
                lines.append(f"{q} {n}")
    with written_whole(pairs_file) as tmp:
        write_lines(tmp, lines)
    return feats, matches, pairs_file


__all__ = ["QUERIES_FILE", "QueryMatches", "query_matches", "QueryRecord", "write_hloc_files"]
