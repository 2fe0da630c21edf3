"""Raw matches without the network, for tests of what `reconstruct` does after matching: a scene's
points projected into its cameras (`sfm_scene.py`), written into OUT/raw_matches.h5 with the settings
the CLI would use, so that `reconstruct` finds every pair done and goes straight to keypoints, files,
database and mapping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sfm_scene import DEPTH, HALF_H, HALF_W, SLOPE

from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs


def cli_settings(argv: list[str]) -> dict:
    """The raw-match settings `topicfm-jax <argv>` (reconstruct or match-pairs) would store."""
    from topicfm_jax.cli.main import build_parser
    from topicfm_jax.cli.sfm import build_sfm_matcher

    matcher, what, _ = build_sfm_matcher(build_parser().parse_args(argv))
    return matcher_settings(matcher, what)


def wall_points(n: int, rng) -> np.ndarray:
    """n points on the scene's two walls [n, 3]."""
    x = rng.uniform(-HALF_W, HALF_W, n)
    y = rng.uniform(-HALF_H, HALF_H, n)
    return np.stack([x, y, DEPTH - SLOPE * np.abs(x)], -1)


def project(X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, hw) -> tuple[np.ndarray, np.ndarray]:
    """(pixels [n, 2] with the origin at the top-left pixel's centre, visible [n] bool)."""
    c = X @ R.T + t
    uv = c @ K.T
    xy = uv[:, :2] / uv[:, 2:3]
    h, w = hw
    ok = (c[:, 2] > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    return xy.astype(np.float32), ok


def write_scene_matches(scene: dict, out: Path, settings: dict, points: int = 600, seed: int = 0,
                        per_pair: int | None = None) -> list[tuple[str, str]]:
    """OUT/raw_matches.h5 holding every exhaustive pair of the scene: the points both cameras see (at most
    `per_pair` of them). Returns the pairs."""
    rng = np.random.default_rng(seed)
    X = wall_points(points, rng)
    proj = {n: project(X, scene["K"], R, t, scene["hw"]) for n, (R, t) in zip(scene["names"], scene["poses"])}
    pairs = exhaustive_pairs(scene["names"])
    with MatchStore(Path(out) / MAIN_FILE, settings) as store:
        for a, b in pairs:
            both = np.flatnonzero(proj[a][1] & proj[b][1])[:per_pair]
            store.write(a, b, proj[a][0][both], proj[b][0][both], np.full(len(both), 0.9, np.float32))
    return pairs
