"""Keypoint adjustment (KA): the observations of each track moved to agree in a dense feature map.

A detector-free matcher refines each pair on its own (AAAI-23 TopicFM: image1's keypoint against
image0's grid centre), so the observations of one 3D point gathered from several pairs disagree by a
fraction of a pixel to a pixel. Here every track (`tracks.Tracks`) gets one target feature, that of its
reference observation (the one of largest summed match confidence: usually a grid centre that several
pairs share), and every other observation moves, within `bound_px`, to where the image's dense map
matches that target best (`featuremetric.align`). The observations of one image are independent given
the targets, so the work goes image by image, in two passes over the images: the targets (each sampled
in its reference's image), then the moves. One image's map at a time is needed; `DenseMaps` keeps as
many as `cache_mb` allows, so that a scene that fits is read once.

An observation whose aligned position is uncertain is not trusted: the standard error of the position
(`featuremetric.align`'s sigma: the fit's residual over the map's curvature there) above `max_sigma_px`
means a flat neighbourhood or a poor fit, where the aligned position is a guess. With `uncertain="leave"`
(the default) it leaves its track; with "stay" it goes back to where it was matched and stays in the
track (docs/sfm.md measures both). An observation whose featuremetric cost (squared distance of
L2-normalised features, 2 - 2 cos) ends above `max_cost` (no limit by default) is taken for a wrong match
and leaves its track. Leaving means its matches are dropped before the geometric verification; the
reference and the keypoints themselves stay.

Dense maps: `dense_maps.DenseMaps`; settings: `options.RefineOptions`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from topicfm_jax.sfm.keypoints.merge import SceneKeypoints
from topicfm_jax.sfm.keypoints.tracks import Tracks
from topicfm_jax.sfm.refinement.dense_maps import DenseMaps
from topicfm_jax.sfm.refinement.options import RefineOptions


@dataclasses.dataclass
class Adjustment:
    """positions [O, 2] after the adjustment (image pixels), cost [O] (featuremetric cost at the end;
    0 for references), sigma [O] (standard error of the end position, pixels of the image as matched; 0
    for references),
    moved [O] bool (observations that were adjusted: not references), keep [O] bool (staying in their
    tracks: see `settle`), uncertain [O] bool (adjusted, sigma above max_sigma_px: back at their start with
    uncertain "stay")."""

    positions: np.ndarray
    cost: np.ndarray
    sigma: np.ndarray
    moved: np.ndarray
    keep: np.ndarray
    uncertain: np.ndarray


def features_at(maps: DenseMaps, name: str, points: np.ndarray) -> np.ndarray:
    """[n, C] float32: the normalised features of image `name` at points [n, 2] (image pixels)."""
    from topicfm_jax.sfm.refinement.featuremetric import sample_points

    fmap, frame, _ = maps.get(name)
    return sample_points(fmap, frame.to_map(np.asarray(points, np.float32).reshape(-1, 2)))


def align_in_image(maps: DenseMaps, name: str, points: np.ndarray, targets: np.ndarray,
                   opts: RefineOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points [n, 2] of image `name` (image pixels) moved toward targets [n, C] within opts.bound_px ->
    (positions [n, 2] image pixels, cost [n], sigma [n] in pixels of the image as matched)."""
    import jax.numpy as jnp

    from topicfm_jax.sfm.refinement.featuremetric import align, chunks

    points = np.asarray(points, np.float32).reshape(-1, 2)
    if len(points) == 0:
        return points.copy(), np.zeros(0, np.float32), np.zeros(0, np.float32)
    fmap, frame, stride = maps.get(name)
    out = []
    for start, target, k in chunks(frame.to_map(points), np.asarray(targets, np.float32)):
        valid = np.arange(len(start)) < k
        xy, _, cost, sigma = align(fmap, jnp.asarray(start), jnp.asarray(target), jnp.asarray(valid),
                                   float(opts.bound_px / stride), opts.iterations)
        out.append((frame.from_map(np.asarray(xy)[:k]), np.asarray(cost)[:k], np.asarray(sigma)[:k] * stride))
    return (np.concatenate([o[0] for o in out]).astype(np.float32), np.concatenate([o[1] for o in out]),
            np.concatenate([o[2] for o in out]))


def settle(start: np.ndarray, aligned: np.ndarray, cost: np.ndarray, sigma: np.ndarray,
           opts: RefineOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where aligned points end up by the limits of `opts` -> (positions [n, 2], keep [n] bool, uncertain
    [n] bool). Uncertain (sigma above max_sigma_px): back at `start` with uncertain "stay", else not kept;
    cost above max_cost: not kept (each limit when set)."""
    keep = np.ones(len(cost), bool) if opts.max_cost is None else cost <= opts.max_cost
    uncertain = np.zeros(len(cost), bool) if opts.max_sigma_px is None else sigma > opts.max_sigma_px
    positions = np.array(aligned, copy=True)
    if opts.keeps_uncertain:
        positions[uncertain] = np.asarray(start, positions.dtype)[uncertain]
    else:
        keep &= ~uncertain
    return positions, keep, uncertain


def target_features(tracks: Tracks, positions: np.ndarray, maps: DenseMaps, reference: np.ndarray) -> np.ndarray:
    """[T, C] float32: each track's target, the normalised feature at its reference observation."""
    out = None
    ref_image = tracks.image[reference]
    for i, name in enumerate(tracks.names):
        sel = np.flatnonzero(ref_image == i)
        if len(sel) == 0:
            continue
        f = features_at(maps, name, positions[reference[sel]])
        if out is None:
            out = np.zeros((tracks.num_tracks, f.shape[1]), np.float32)
        out[sel] = f
    return out if out is not None else np.zeros((tracks.num_tracks, 0), np.float32)


def adjust(tracks: Tracks, positions: np.ndarray, maps: DenseMaps, opts: RefineOptions) -> Adjustment:
    """Keypoint adjustment of every track's observations (see the module doc).

    positions [O, 2]: the observations' keypoints (image pixels). Images are visited in order for the
    targets and in reverse order for the moves (the maps cached last are used first)."""
    positions = np.asarray(positions, np.float32).reshape(-1, 2)
    O = tracks.num_observations
    new, cost, sigma = positions.copy(), np.zeros(O, np.float32), np.zeros(O, np.float32)
    moved = np.zeros(O, bool)
    if tracks.num_tracks == 0:
        return Adjustment(new, cost, sigma, moved, np.ones(O, bool), np.zeros(O, bool))
    reference = tracks.reference()
    moved[:] = True
    moved[reference] = False
    targets = target_features(tracks, positions, maps, reference)
    track_of = tracks.track_of
    for i in reversed(range(len(tracks.names))):
        obs = np.flatnonzero((tracks.image == i) & moved)
        if len(obs):
            new[obs], cost[obs], sigma[obs] = align_in_image(maps, tracks.names[i], positions[obs],
                                                             targets[track_of[obs]], opts)
    new, keep, uncertain = settle(positions, new, cost, sigma, opts)
    return Adjustment(new, cost, sigma, moved, keep, uncertain)


# ----------------------------------------------------------------------------- on scene keypoints


@dataclasses.dataclass
class RefineStats:
    """What the refinement did: seconds in all and for the dense maps, maps made, tracks, observations
    adjusted, how far they moved (px: median, 95th percentile, max; over the keypoints that moved: not the
    uncertain ones with "stay"), uncertain observations, observations that left their tracks."""

    seconds: float = 0.0
    map_seconds: float = 0.0
    maps_made: int = 0
    peak_map_mb: float = 0.0
    tracks: int = 0
    observations: int = 0
    adjusted: int = 0
    median_move_px: float = 0.0
    p95_move_px: float = 0.0
    max_move_px: float = 0.0
    uncertain: int = 0
    left_tracks: int = 0
    matches_dropped: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def observation_positions(tracks: Tracks, keypoints: dict[str, np.ndarray]) -> np.ndarray:
    """[O, 2] the keypoint of every observation."""
    out = np.zeros((tracks.num_observations, 2), np.float32)
    for i, name in enumerate(tracks.names):
        obs = np.flatnonzero(tracks.image == i)
        out[obs] = np.asarray(keypoints[name], np.float32)[tracks.keypoint[obs]]
    return out


def apply_adjustment(sk: SceneKeypoints, tracks: Tracks, adj: Adjustment) -> tuple[SceneKeypoints, int]:
    """A new SceneKeypoints with the adjusted keypoints, and without the matches of observations that left
    their tracks. -> (scene keypoints, matches dropped)."""
    keypoints = {n: np.array(k, np.float32, copy=True) for n, k in sk.keypoints.items()}
    leaving = {}
    for i, name in enumerate(tracks.names):
        obs = np.flatnonzero(tracks.image == i)
        keypoints[name][tracks.keypoint[obs]] = adj.positions[obs]
        out = np.zeros(len(keypoints[name]), bool)
        out[tracks.keypoint[obs[~adj.keep[obs]]]] = True
        leaving[name] = out
    matches, scores, dropped = {}, {}, 0
    for (a, b), m in sk.matches.items():
        keep = ~(leaving[a][m[:, 0]] | leaving[b][m[:, 1]]) if len(m) else np.zeros(0, bool)
        matches[(a, b)], scores[(a, b)] = m[keep], sk.match_scores[(a, b)][keep]
        dropped += int(len(m) - keep.sum())
    return SceneKeypoints(keypoints, dict(sk.scores), matches, scores, sk.raw_keypoints), dropped


def refine_keypoints(sk: SceneKeypoints, tracks: Tracks, maps: DenseMaps,
                     opts: RefineOptions) -> tuple[SceneKeypoints, Adjustment, RefineStats]:
    """Keypoint adjustment of scene keypoints along their tracks -> (refined scene keypoints, the
    adjustment, statistics). `tracks` must be those of `sk` (`tracks.scene_tracks(sk)`)."""
    t0 = time.perf_counter()
    m0, s0 = maps.made, maps.seconds
    start = observation_positions(tracks, sk.keypoints)
    adj = adjust(tracks, start, maps, opts)
    out, dropped = apply_adjustment(sk, tracks, adj)
    shifted = adj.moved & ~adj.uncertain if opts.keeps_uncertain else adj.moved  # leaving ones move too
    move = np.linalg.norm(adj.positions - start, axis=1)[shifted]
    stats = RefineStats(
        seconds=time.perf_counter() - t0, map_seconds=maps.seconds - s0, maps_made=maps.made - m0,
        peak_map_mb=maps.peak_bytes / 2**20, tracks=tracks.num_tracks, observations=tracks.num_observations,
        adjusted=int(adj.moved.sum()),
        median_move_px=float(np.median(move)) if len(move) else 0.0,
        p95_move_px=float(np.percentile(move, 95)) if len(move) else 0.0,
        max_move_px=float(move.max()) if len(move) else 0.0,
        uncertain=int(adj.uncertain.sum()), left_tracks=int((~adj.keep).sum()), matches_dropped=dropped)
    return out, adj, stats


def follow_keypoints(points: np.ndarray, before: np.ndarray, after: np.ndarray, radius: float) -> np.ndarray:
    """Points [n, 2] found at keypoints `before` [M, 2] (each the nearest within `radius` px, as
    localization assigns matches) moved as those keypoints were moved by the refinement (`after` [M, 2]);
    points near no keypoint stay. A query's matches with a model image were made where that image's
    keypoints were before the refinement; this keeps them on the same keypoints after it."""
    from topicfm_jax.sfm.keypoints.merge import assign_to_keypoints

    points = np.asarray(points, np.float32).reshape(-1, 2)
    idx = assign_to_keypoints(points, before, radius)
    out = points.copy()
    out[idx >= 0] = np.asarray(after, np.float32)[idx[idx >= 0]]
    return out


def refine_scene(sk: SceneKeypoints, maps: DenseMaps, opts: RefineOptions) -> tuple[SceneKeypoints, dict]:
    """Tracks of `sk` and `refine_keypoints` with the dense maps `maps`: the step between the keypoint merge
    and the database. -> (refined scene keypoints, a summary: the tracks' numbers and `RefineStats`,
    seconds including the tracks)."""
    from topicfm_jax.sfm.keypoints.tracks import scene_tracks

    t0 = time.perf_counter()
    tracks = scene_tracks(sk)
    out, _, stats = refine_keypoints(sk, tracks, maps, opts)
    summary = {"mode": opts.mode, "features": opts.features, **tracks.to_dict(), **stats.to_dict()}
    summary["seconds"] = time.perf_counter() - t0
    return out, summary


__all__ = ["Adjustment", "features_at", "align_in_image", "settle", "target_features", "adjust", "RefineStats",
           "observation_positions", "apply_adjustment", "refine_keypoints", "follow_keypoints", "refine_scene"]
