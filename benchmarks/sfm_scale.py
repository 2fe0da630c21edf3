"""SfM and localization at Aachen Day-Night v1.1's scale, after the network: a synthetic street, raw matches
in TopicFM's pattern written into the match stores as if matched, then the real pipeline (issue 42, item 6).

    python -m benchmarks.sfm_scale                     # N = 500, 2,000 and 6,697 images, each in a fresh process
    python -m benchmarks.sfm_scale --images 500        # one size, in this process
    python -m benchmarks.sfm_scale --images 50 --queries 20 --json out.json --work DIR

The scene: N cameras along a street 16 m wide between two facades 15 m high with a relief (a smooth depth
variation of up to 0.4 m, so that no pair is planar), 0.3 m apart along it, each at 1.4-1.8 m height and
-3..3 m across, looking at one facade 35-75 degrees off the street's axis (forward or backward) and 5-20
degrees up; PINHOLE cameras of 1200x900 px (the `aachen` protocol's longer side), focal 1000 px. The 3D
points are the facade points seen at the coarse grid positions of the cameras (every 8 px: the points
TopicFM's image0 keypoints sit on); a point is seen by another camera when it projects into its image,
in front of it, less than 80 degrees off the facade's normal. Pairs: each image with its 20 most covisible
images (shared facade cells of 1 m), as hloc's `pairs-db-covis20.txt` comes from the reference model; the
order inside a pair makes every image first in about half of its pairs. Queries: cameras drawn the same
way anywhere along the street, each paired with its 50 most covisible database images (as
`pairs-query-netvlad50.txt`), the database image first.

Raw matches per pair in TopicFM's pattern (AAAI-23: image0's keypoints are its coarse grid, image1's are
refined): about 1,500 (1,350-1,650, fewer where the overlap holds fewer grid points), image0 at grid
points 8 px apart, image1 at the point's projection with 0.5 px Gaussian noise per axis; 10-20% of them
(per pair) outliers, image1 anywhere in the image; scores uniform in 0.2-1 (outliers 0.2-0.7). They are
written into OUT/raw_matches.h5 and the localization's work store with the settings the commands would
use (the shipped weights, `aachen` protocol), so `reconstruct` and `localize` find every pair matched.

Then, timed stage by stage in this process: `reconstruct` with the known poses as reference model (the
`--reference-model` route): the merge (streamed, `--refine none`), features.h5 / matches.h5, the
database, COLMAP's two-view verification and COLMAP's triangulation; then `localize` of the queries against
the model (their matches streamed query by query, hloc's files beside the poses). Printed per stage:
seconds and the process's peak resident memory within the stage (Linux: the high-water mark reset at the
start of each stage through /proc/self/clear_refs; elsewhere a 20 ms sampler), COLMAP's own stages apart.

Targets (issue 42): every image triangulated (registered and with at least 100 triangulated observations)
and >= 99% of the queries within 0.25 m and 2 degrees; the exit status is 1 when a size misses one. For the
largest size, peak memory <= 4 GB and at most 2x that of N = 500, stage times linear in pairs (the ratios
are printed; they are targets to read, not exit conditions).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIZES = (500, 2000, 6697)
LARGEST_QUERIES = 1000  # queries of the largest size; smaller sizes get the same share per image

WIDTH, HEIGHT, FOCAL = 1200, 900, 1000.0
CX, CY = (WIDTH - 1) / 2, (HEIGHT - 1) / 2  # our pixel convention (origin at the top-left pixel's centre)
CELL = 8  # px between image0's keypoints (TopicFM's coarse grid)
HALF_WIDTH, FACADE_HEIGHT, SPACING = 8.0, 15.0, 0.3  # m
MATCHES, NOISE_PX, MAX_VIEW_DEG = 1500, 0.5, 80.0
PAIRS_PER_IMAGE, PAIRS_PER_QUERY = 20, 50
MIN_TRIANGULATED = 100  # observations of 3D points an image needs to count as triangulated
TARGET_M, TARGET_DEG, TARGET_RECALL = 0.25, 2.0, 0.99


# ----------------------------------------------------------------------------- the scene


def relief(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The facades' depth variation (m) at height y and position z along the street."""
    return 0.25 * np.sin(2 * np.pi * z / 5.3) * np.cos(2 * np.pi * y / 4.1) + 0.15 * np.sin(2 * np.pi * z / 2.3 + 1.0)


def draw_cameras(n: int, rng, length: float) -> tuple[np.ndarray, np.ndarray]:
    """n cameras anywhere along a street of `length` m -> (world-to-camera R [n, 3, 3], centres [n, 3]);
    world: x across the street, y up, z along it."""
    z = rng.uniform(0, length, n) if n else np.zeros(0)
    return cameras_at(z, rng)


def cameras_at(z: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    n = len(z)
    centres = np.stack([rng.uniform(-3, 3, n), rng.uniform(1.4, 1.8, n), z], -1)
    side = rng.choice([-1.0, 1.0], n)
    along = np.deg2rad(rng.uniform(35, 75, n)) * 1.0
    forward = rng.choice([-1.0, 1.0], n)
    up = np.deg2rad(rng.uniform(5, 20, n))
    look = np.stack([side * np.sin(along) * np.cos(up), np.sin(up), forward * np.cos(along) * np.cos(up)], -1)
    zc = look / np.linalg.norm(look, axis=1, keepdims=True)
    world_up = np.array([0.0, 1.0, 0.0])
    yc = -(world_up - (zc @ world_up)[:, None] * zc)
    yc /= np.linalg.norm(yc, axis=1, keepdims=True)
    xc = np.cross(yc, zc)
    return np.stack([xc, yc, zc], 1), centres


def grid_points() -> np.ndarray:
    """[G, 2] image0's keypoints: every CELL px (what the matcher writes at the matching size)."""
    u, v = np.meshgrid(np.arange(0, WIDTH, CELL, dtype=np.float64), np.arange(0, HEIGHT, CELL, dtype=np.float64))
    return np.stack([u.ravel(), v.ravel()], -1)


def back_project(R: np.ndarray, c: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The facade points seen at pixels uv [K, 2] by the camera (R, c) -> (points [K, 3], hit [K] bool)."""
    rays = np.stack([(uv[:, 0] - CX) / FOCAL, (uv[:, 1] - CY) / FOCAL, np.ones(len(uv))], -1) @ R  # world dirs
    side = np.sign(rays[:, 0])
    ok = np.abs(rays[:, 0]) > 1e-6
    rx = np.where(ok, rays[:, 0], 1.0)
    t = (side * HALF_WIDTH - c[0]) / rx
    for _ in range(4):  # the relief: a fixed point along the ray
        X = c + t[:, None] * rays
        t = (side * (HALF_WIDTH + relief(X[:, 1], X[:, 2])) - c[0]) / rx
    X = c + t[:, None] * rays
    ok &= (t > 0) & (t < 60) & (X[:, 1] >= 0) & (X[:, 1] <= FACADE_HEIGHT)
    return X, ok


def project(R: np.ndarray, c: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [K, 2] of points X [K, 3] in the camera (R, c), and whether each is seen (module doc)."""
    p = (X - c) @ R.T
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    uv = np.stack([FOCAL * p[:, 0] / z + CX, FOCAL * p[:, 1] / z + CY], -1)
    normal = np.stack([-np.sign(X[:, 0]), np.zeros(len(X)), np.zeros(len(X))], -1)  # facades face the street
    to_cam = c - X
    cos = np.sum(to_cam * normal, 1) / np.linalg.norm(to_cam, axis=1)
    ok = (p[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] <= WIDTH - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= HEIGHT - 1)
    return uv, ok & (cos > np.cos(np.deg2rad(MAX_VIEW_DEG)))


def facade_cells(R: np.ndarray, c: np.ndarray, probe: np.ndarray) -> np.ndarray:
    """Ids of the 1 m facade cells the camera sees (at the probe pixels): side, height and position."""
    X, ok = back_project(R, c, probe)
    X = X[ok]
    side = (X[:, 0] > 0).astype(np.int64)
    return np.unique((np.floor(X[:, 2]).astype(np.int64) * 16 + np.floor(X[:, 1]).astype(np.int64)) * 2 + side)


def covisible_pairs(cells_a: list[np.ndarray], cells_b: list[np.ndarray], k: int, same: bool) -> list[list[int]]:
    """For each camera of a, the k cameras of b sharing the most facade cells (none of zero; itself left out
    when `same`), most first."""
    from scipy.sparse import csr_matrix

    def incidence(cells):
        rows = np.repeat(np.arange(len(cells)), [len(x) for x in cells])
        cols = np.concatenate(cells) if cells else np.zeros(0, np.int64)
        return rows, cols

    ra, ca = incidence(cells_a)
    rb, cb = incidence(cells_b)
    uniq, inv = np.unique(np.concatenate([ca, cb]), return_inverse=True)
    A = csr_matrix((np.ones(len(ra), np.float32), (ra, inv[:len(ca)])), shape=(len(cells_a), len(uniq)))
    B = csr_matrix((np.ones(len(rb), np.float32), (rb, inv[len(ca):])), shape=(len(cells_b), len(uniq)))
    shared = (A @ B.T).tocsr()
    out = []
    for i in range(len(cells_a)):
        cols = shared.indices[shared.indptr[i]:shared.indptr[i + 1]]
        vals = shared.data[shared.indptr[i]:shared.indptr[i + 1]]
        if same:
            vals, cols = vals[cols != i], cols[cols != i]
        best = np.lexsort((cols, -vals))[:k]
        out.append(cols[best].tolist())
    return out


class Street:
    """The synthetic scene (module doc): database cameras, queries, pairs and ground truth."""

    def __init__(self, images: int, queries: int, seed: int = 0, pairs_per_image: int = PAIRS_PER_IMAGE,
                 pairs_per_query: int = PAIRS_PER_QUERY):
        rng = np.random.default_rng(seed)
        length = max(images * SPACING, 1.0)
        z = np.arange(images) * SPACING + rng.uniform(-0.1, 0.1, images)
        self.R, self.C = cameras_at(z, rng)
        self.qR, self.qC = draw_cameras(queries, rng, length)
        self.names = [f"db/{k:05d}.jpg" for k in range(images)]
        self.query_names = [f"query/{k:04d}.jpg" for k in range(queries)]
        self.grid = grid_points()
        probe = self.grid[::37]
        cells = [facade_cells(R, c, probe) for R, c in zip(self.R, self.C)]
        qcells = [facade_cells(R, c, probe) for R, c in zip(self.qR, self.qC)]
        seen, pairs = set(), []
        for i, near in enumerate(covisible_pairs(cells, cells, pairs_per_image, True)):
            for j in near:
                if frozenset((i, j)) not in seen:
                    seen.add(frozenset((i, j)))
                    a, b = min(i, j), max(i, j)
                    pairs.append((a, b) if (b - a) % 2 else (b, a))  # each image first in about half its pairs
        self.pairs = [(self.names[a], self.names[b]) for a, b in pairs]
        self.query_pairs = [(self.names[j], self.query_names[i])
                            for i, near in enumerate(covisible_pairs(qcells, cells, pairs_per_query, False))
                            for j in near]
        self.seed = seed

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, centre) of a database image or query."""
        if name.startswith("query/"):
            k = int(name[6:10])
            return self.qR[k], self.qC[k]
        k = int(name[3:8])
        return self.R[k], self.C[k]

    def pair_matches(self, a: str, b: str, rng, seen_by_a=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw matches of the pair (a = image0, b = image1) in TopicFM's pattern (module doc); seen_by_a:
        `back_project` of a's grid, when known."""
        Rb, cb = self.pose(b)
        X, hit = back_project(*self.pose(a), self.grid) if seen_by_a is None else seen_by_a
        uv, seen = project(Rb, cb, X)
        idx = np.flatnonzero(hit & seen)
        want = int(rng.integers(MATCHES - 150, MATCHES + 151))
        idx = rng.permutation(idx)[:want]
        n = len(idx)
        k0 = self.grid[idx]
        k1 = uv[idx] + rng.normal(0, NOISE_PX, (n, 2))
        scores = rng.uniform(0.2, 1.0, n)
        bad = rng.random(n) < rng.uniform(0.10, 0.20)
        k1[bad] = rng.uniform([0, 0], [WIDTH - 1, HEIGHT - 1], (int(bad.sum()), 2))
        scores[bad] = rng.uniform(0.2, 0.7, int(bad.sum()))
        return k0.astype(np.float32), k1.astype(np.float32), scores.astype(np.float32)

    def write_matches(self, store, pairs, seed: int) -> int:
        """Every pair's raw matches into the store (`store.MatchStore`) -> matches written. Pairs of one image0
        in a row share its back-projection."""
        rng = np.random.default_rng(seed)
        total, last = 0, None
        for a, b in sorted(pairs):
            if store.has(a, b):
                continue
            if last is None or last[0] != a:
                last = (a, back_project(*self.pose(a), self.grid))
            k0, k1, s = self.pair_matches(a, b, rng, last[1])
            store.write(a, b, k0, k1, s)
            total += len(s)
        return total

    def reference_model(self):
        """The database cameras as a COLMAP model (one PINHOLE camera, poses, no points)."""
        import pycolmap

        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT,
                              params=[FOCAL, FOCAL, CX + 0.5, CY + 0.5], camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        for k, (name, R, c) in enumerate(zip(self.names, self.R, self.C), 1):
            T = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c)
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=k), T)
        return rec

    def queries(self):
        """`localize.Query` of every query (its intrinsics as COLMAP's PINHOLE)."""
        from topicfm_jax.sfm.localization.queries import Query

        return [Query(n, "PINHOLE", WIDTH, HEIGHT, (FOCAL, FOCAL, CX + 0.5, CY + 0.5)) for n in self.query_names]


# ----------------------------------------------------------------------------- measuring


def rss_mb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def release_freed_memory() -> None:
    """Give the memory the process has freed back to the system (glibc's malloc_trim), so that a stage's peak
    is its own and not what an earlier stage left in the allocator."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class StopAfter(Exception):
    """Raised by the stage wrappers of `watch_reconstruct` to end the run after a stage (--stop-after)."""


class Stages:
    """Seconds and peak resident memory (MB) per stage of this process (module doc)."""

    def __init__(self):
        self.rows: dict[str, dict] = {}
        self.clear_refs = Path("/proc/self/clear_refs")
        try:
            self.clear_refs.write_text("5")
            self.sampler = None
        except OSError:
            self.sampler = threading.Event()
            self.sampled = 0.0
            threading.Thread(target=self._sample, daemon=True).start()
        self.current = None

    def _sample(self):
        import resource

        while True:
            time.sleep(0.02)
            try:
                self.sampled = max(self.sampled, rss_mb("VmRSS"))
            except OSError:
                self.sampled = max(self.sampled, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)

    def start(self, name: str) -> None:
        self.stop()
        release_freed_memory()
        if self.sampler is None:
            self.clear_refs.write_text("5")
        else:
            self.sampled = rss_mb("VmRSS")
        self.current = (name, time.perf_counter(), time.process_time())

    def stop(self) -> None:
        if self.current is None:
            return
        name, t, cpu = self.current
        peak = rss_mb("VmHWM") if self.sampler is None else self.sampled
        row = self.rows.setdefault(name, {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0})
        row["seconds"] += time.perf_counter() - t
        row["cpu_seconds"] += time.process_time() - cpu  # all the process's threads: less sensitive to other jobs
        row["peak_rss_mb"] = max(row["peak_rss_mb"], peak)
        self.current = None
        # a long run's numbers survive its being cut off
        print(f"  stage {name}: {row['seconds']:.1f} s, {row['cpu_seconds']:.1f} CPU s, "
              f"peak {row['peak_rss_mb']:,.0f} MB (so far)", file=sys.stderr, flush=True)


def watch_reconstruct(stages: Stages, stop_after: str | None = None):
    """Mark the stages inside `reconstruct` (the streamed merge, COLMAP's verification and triangulation) by
    wrapping the functions it calls; returns a function that undoes it. stop_after "verification": the run
    ends there (`StopAfter`), the database complete and verified."""
    from topicfm_jax.sfm.keypoints.stream import StreamedMerge
    from topicfm_jax.sfm.mapping import build, colmap

    real = {"verify": colmap.verify_matches, "triangulate": colmap.triangulate,
            "blocks": build.triangulate_in_blocks, "merge": StreamedMerge.__call__}
    stage = "triangulation (COLMAP)"  # in blocks: COLMAP's block by block and the model written as they come

    def verify(*a, **k):
        stages.start("verification (COLMAP)")
        out = real["verify"](*a, **k)
        stages.start("reconstruct: rest")
        return out

    def triangulating(which):
        def run(*a, **k):
            if stages.current is not None and stages.current[0] == stage:  # a block of triangulate_in_blocks
                return real[which](*a, **k)
            if stop_after == "verification":
                raise StopAfter(stop_after)
            stages.start(stage)
            out = real[which](*a, **k)
            stages.start("reconstruct: rest")
            return out

        return run

    def merge(self, sinks):
        stages.start("merge + files + database")
        out = real["merge"](self, sinks)
        stages.start("reconstruct: rest")
        return out

    colmap.verify_matches, colmap.triangulate = verify, triangulating("triangulate")
    build.triangulate_in_blocks, StreamedMerge.__call__ = triangulating("blocks"), merge

    def undo():
        colmap.verify_matches, colmap.triangulate = real["verify"], real["triangulate"]
        build.triangulate_in_blocks, StreamedMerge.__call__ = real["blocks"], real["merge"]

    return undo


# ----------------------------------------------------------------------------- one size


def run_size(images: int, queries: int, work: Path, seed: int = 0, progress: bool = False,
             triangulation_ba: bool = False, stop_after: str | None = None, triangulation_block: int | None = None
             ) -> dict:
    """The whole run of one size in this process -> its numbers (module doc). stop_after "verification": no
    triangulation and no localization. triangulation_block: images per block of the triangulation (None:
    reconstruct's default; 0: the whole model at once, COLMAP's memory growing with the scene)."""
    stages = Stages()
    stages.start("setup (imports, matcher)")
    from topicfm_jax import Matcher
    from topicfm_jax.sfm.io.model_files import BinaryModel
    from topicfm_jax.sfm.mapping.blocks import DEFAULT_BLOCK_IMAGES
    from topicfm_jax.sfm.matching.store import MAIN_FILE, MatchStore, matcher_settings
    from topicfm_jax.sfm.pipeline import SfmOptions, reconstruct
    from topicfm_jax.sfm.protocols import PROTOCOLS, apply_protocol
    from topicfm_jax.sfm.refinement.options import RefineOptions

    proto = PROTOCOLS["aachen"]
    matcher = apply_protocol(Matcher.default(), proto)  # never run: it names the settings of the stores
    settings = matcher_settings(matcher, "shipped")
    stages.start("scene (cameras, pairs)")
    scene = Street(images, queries, seed)
    out, loc = work / "sfm", work / "loc"
    stages.start("raw matches into the stores")
    with MatchStore(out / MAIN_FILE, settings) as store:
        db_matches = scene.write_matches(store, scene.pairs, seed + 1)
    with MatchStore(loc / "poses_work" / MAIN_FILE, settings) as store:
        q_matches = scene.write_matches(store, scene.query_pairs, seed + 2)
    image_dir = work / "images"  # the images are never read after the matching
    image_dir.mkdir(parents=True, exist_ok=True)

    stages.start("reconstruct: rest")
    undo = watch_reconstruct(stages, stop_after)
    block = DEFAULT_BLOCK_IMAGES if triangulation_block is None else triangulation_block
    opts = SfmOptions(merge_radius=proto.merge_radius, batch=1, refine=RefineOptions(mode="none"),
                      triangulation_ba=triangulation_ba, triangulation_block=block)
    try:
        summary = reconstruct(matcher, image_dir, out, scene.pairs, scene.names, weights="shipped", opts=opts,
                              reference=scene.reference_model(), progress=progress)
    except StopAfter:
        stages.stop()
        return stopped_early(scene, stages, db_matches, q_matches, out, triangulation_ba)
    finally:
        undo()
    stages.start("localization")
    loc_summary = localize_scene(scene, matcher, out / "model", image_dir, loc, proto, progress)
    stages.stop()

    model = BinaryModel(out / "model")  # in parts: a model of this size does not fit in memory whole
    seen = {n: model.points2D(n)[1] for n in scene.names if n in model.images}
    triangulated = sum(int((ids >= 0).sum()) >= MIN_TRIANGULATED for ids in seen.values())
    errors = loc_summary.pop("errors")
    within = [e is not None and e[0] <= TARGET_M and e[1] <= TARGET_DEG for e in errors]
    point_err = facade_error(model, np.unique(np.concatenate([ids[ids >= 0] for ids in seen.values()] or [[]])))
    del seen
    rows = stages.rows
    return {
        "triangulation_ba": triangulation_ba, "triangulation_blocks": summary["triangulation_blocks"],
        "images": images, "pairs": len(scene.pairs), "queries": queries, "query_pairs": len(scene.query_pairs),
        "raw_matches": db_matches, "query_raw_matches": q_matches,
        "registered": summary["registered"], "triangulated_images": int(triangulated),
        "points3D": summary["points3D"], "observations": summary["observations"],
        "mean_reprojection_error": summary["mean_reprojection_error"],
        "median_point_error_m": point_err,
        "keypoints": summary["keypoints"], "reconstruct_seconds": summary["seconds"],
        "verified_pairs": summary["verified_pairs"],
        "localized": int(sum(within)), "localization": loc_summary,
        "median_query_error": [float(np.median([e[0] for e in errors if e is not None] or [np.nan])),
                               float(np.median([e[1] for e in errors if e is not None] or [np.nan]))],
        "stages": rows, "peak_rss_mb": max(r["peak_rss_mb"] for r in rows.values()),
        "colmap_peak_rss_mb": max((r["peak_rss_mb"] for k, r in rows.items() if "COLMAP" in k), default=0.0),
        "registration_ok": bool(summary["registered"] == images and triangulated == images),
        "localization_ok": bool(queries == 0 or np.mean(within) >= TARGET_RECALL),
    }


def stopped_early(scene: Street, stages: Stages, db_matches: int, q_matches: int, out: Path,
                  triangulation_ba: bool) -> dict:
    """The numbers of a run that ended after the verification (no model: targets not judged)."""
    import pycolmap

    with pycolmap.Database.open(out / ".database.db.partial" if (out / ".database.db.partial").exists()
                                else out / "database.db") as db:
        verified, keypoints = int(db.num_verified_image_pairs()), int(db.num_keypoints())
    rows = stages.rows
    return {"triangulation_ba": triangulation_ba, "images": len(scene.names), "pairs": len(scene.pairs),
            "queries": len(scene.query_names), "query_pairs": len(scene.query_pairs), "raw_matches": db_matches,
            "query_raw_matches": q_matches, "stopped_after": "verification", "verified_pairs": verified,
            "keypoints": {"merged": keypoints}, "stages": rows,
            "peak_rss_mb": max(r["peak_rss_mb"] for r in rows.values()),
            "colmap_peak_rss_mb": max((r["peak_rss_mb"] for k, r in rows.items() if "COLMAP" in k), default=0.0),
            "registration_ok": None, "localization_ok": None}


def facade_error(model, ids: np.ndarray, sample: int = 100_000) -> float:
    """Median distance (m, across the street) of the 3D points `ids` of the model (`model_files.BinaryModel`; a
    random `sample` of them) from the facade they lie on."""
    ids = np.random.default_rng(0).permutation(np.asarray(ids, np.int64))[:sample]
    xyz = model.xyz(ids).reshape(-1, 3)
    if not len(xyz):
        return float("nan")
    return float(np.median(np.abs(np.abs(xyz[:, 0]) - (HALF_WIDTH + relief(xyz[:, 1], xyz[:, 2])))))


def localize_scene(scene: Street, matcher, model_dir: Path, image_dir: Path, loc: Path, proto, progress: bool) -> dict:
    """`localize` of the scene's queries with their pairs (matches already in the work store) -> numbers,
    with each query's (position error m, rotation error deg) under "errors" (None: not localized)."""
    from topicfm_jax.sfm.io.model_files import BinaryModel
    from topicfm_jax.sfm.localization.localize import localize_queries

    model = BinaryModel(model_dir)  # as `localize` reads a binary model: in parts
    results, stats = localize_queries(matcher, model, image_dir, scene.queries(), scene.query_pairs,
                                      loc / "poses_work", "shipped", proto.merge_radius, proto.ransac_px,
                                      cache_mb=2048, batch=1, progress=progress, poses=loc / "poses.txt")
    errors = []
    for r in results:
        if not r.success:
            errors.append(None)
            continue
        R_gt, c_gt = scene.pose(r.name)
        R = r.rotation()
        c = -R.T @ np.asarray(r.tvec)
        cos = (np.trace(R @ R_gt.T) - 1) / 2
        errors.append((float(np.linalg.norm(c - c_gt)), float(np.degrees(np.arccos(np.clip(cos, -1, 1))))))
    return {"errors": errors, "succeeded": int(sum(r.success for r in results)),
            "matching": {k: stats[k] for k in ("pairs_total", "pairs_done_before", "pairs_matched")},
            "localization": stats["localization"]}


# ----------------------------------------------------------------------------- the report


STAGE_ORDER = ("setup (imports, matcher)", "scene (cameras, pairs)", "raw matches into the stores",
               "merge + files + database", "verification (COLMAP)", "triangulation (COLMAP)", "reconstruct: rest",
               "localization")


def table(results: list[dict]) -> str:
    lines = ["| N | pairs | queries (pairs) | peak RSS MB (COLMAP's stages) | " +
             " | ".join(f"{s} s" for s in STAGE_ORDER) + " |",
             "| " + " | ".join(["---"] * (4 + len(STAGE_ORDER))) + " |"]
    for r in results:
        st = r["stages"]
        lines.append(f"| {r['images']:,} | {r['pairs']:,} | {r['queries']:,} ({r['query_pairs']:,}) | "
                     f"{r['peak_rss_mb']:,.0f} ({r['colmap_peak_rss_mb']:,.0f}) | " +
                     " | ".join(f"{st[s]['seconds']:.1f}" if s in st else "-" for s in STAGE_ORDER) + " |")
    lines.append("")
    lines.append("| N | " + " | ".join(f"{s} CPU s" for s in STAGE_ORDER) + " |")
    lines.append("| " + " | ".join(["---"] * (1 + len(STAGE_ORDER))) + " |")
    for r in results:
        st = r["stages"]
        cpu = [f"{st[s]['cpu_seconds']:.1f}" if "cpu_seconds" in st.get(s, {}) else "-" for s in STAGE_ORDER]
        lines.append(f"| {r['images']:,} | " + " | ".join(cpu) + " |")
    lines.append("")
    lines.append("| N | " + " | ".join(f"{s} MB" for s in STAGE_ORDER) + " |")
    lines.append("| " + " | ".join(["---"] * (1 + len(STAGE_ORDER))) + " |")
    for r in results:
        st = r["stages"]
        lines.append(f"| {r['images']:,} | " + " | ".join(f"{st[s]['peak_rss_mb']:,.0f}" if s in st else "-"
                                                         for s in STAGE_ORDER) + " |")
    return "\n".join(lines)


def ratios(results: list[dict]) -> str:
    by = {r["images"]: r for r in results}
    out = []
    sizes = sorted(by)
    for small, large in zip(sizes, sizes[1:]):  # each size against the next smaller one run
        a, b = by[small], by[large]
        pr = b["pairs"] / a["pairs"]
        for key in ("seconds", "cpu_seconds"):
            common = [s for s in STAGE_ORDER if key in a["stages"].get(s, {}) and key in b["stages"].get(s, {})]
            per = ", ".join(f"{s} {b['stages'][s][key] / max(a['stages'][s][key], 1e-9):.2f}" for s in common)
            out.append(f"{large}/{small}: pairs x{pr:.2f}; {key.replace('_', ' ')} x: {per}")
    if 500 in by and 6697 in by:
        out.append(f"peak RSS 6697 / 500: {by[6697]['peak_rss_mb'] / by[500]['peak_rss_mb']:.2f} (target <= 2); "
                   f"6697: {by[6697]['peak_rss_mb'] / 1000:.2f} GB (target <= 4)")
    return "\n".join(out)


def describe(r: dict) -> str:
    if r.get("stopped_after"):
        return (f"N={r['images']}: {r['pairs']} pairs, {r['raw_matches']:,} raw matches, "
                f"{r['keypoints']['merged']:,} keypoints, {r['verified_pairs']} verified pairs; stopped after the "
                f"{r['stopped_after']} (no triangulation, no localization); peak RSS {r['peak_rss_mb']:,.0f} MB")
    b = r.get("triangulation_blocks")
    how = (f"triangulated in {b['blocks']} blocks of {b['block_images']} images (<= {b['largest_block_with_margin']} "
           "with the margin)" if b else "triangulated whole")
    return (f"N={r['images']}: {r['pairs']} pairs, {r['raw_matches']:,} raw matches, {how}; "
            f"{r['registered']}/{r['images']} registered, {r['triangulated_images']} triangulated "
            f"(>= {MIN_TRIANGULATED} observations), {r['points3D']:,} points, "
            f"reprojection {r['mean_reprojection_error']:.3f} px, points {1000 * r['median_point_error_m']:.1f} mm "
            f"off the facade; {r['localized']}/{r['queries']} queries within {TARGET_M} m / {TARGET_DEG} deg "
            f"(median {100 * r['median_query_error'][0]:.2f} cm, {r['median_query_error'][1]:.3f} deg); "
            f"peak RSS {r['peak_rss_mb']:,.0f} MB")


def queries_for(images: int) -> int:
    return round(LARGEST_QUERIES * images / SIZES[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, help="one size, in this process (default: the sizes 500, 2000, 6697)")
    p.add_argument("--queries", type=int, help=f"queries (default: {LARGEST_QUERIES} x N / 6,697)")
    p.add_argument("--work", help="work folder (default: a temporary folder, deleted)")
    p.add_argument("--json", help="write the numbers here")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--triangulation-ba", choices=("on", "off"), default="off",
                   help="COLMAP's bundle adjustment of the triangulated points (reconstruct's default: on; "
                        "default here: off, see the module doc)")
    p.add_argument("--triangulation-block", type=int, metavar="N",
                   help="images per block of the triangulation (default: reconstruct's; 0: the whole model at once)")
    p.add_argument("--stop-after", choices=("verification",),
                   help="end a size after COLMAP's verification (no triangulation, no localization)")
    p.add_argument("--report", nargs="+", metavar="JSON", help="print the table of earlier runs' --json files")
    p.add_argument("--progress", action="store_true")
    args = p.parse_args(argv)
    if args.report:
        results = [r for f in args.report for r in json.loads(Path(f).read_text())["results"]]
        for r in results:
            print(describe(r))
        print()
        print(table(results))
        print()
        print(ratios(results))
        return 0
    if args.images is not None:
        if args.images < 2:
            print("sfm_scale.py: --images must be at least 2", file=sys.stderr)
            return 2
        q = queries_for(args.images) if args.queries is None else args.queries
        with tempfile.TemporaryDirectory(prefix="sfm_scale_") as tmp:
            work = Path(args.work) if args.work else Path(tmp)
            r = run_size(args.images, q, work, args.seed, args.progress, args.triangulation_ba == "on",
                         args.stop_after, args.triangulation_block)
        results = [r]
    else:
        results = []
        for n in SIZES:  # each size in a fresh process: its own peak memory
            with tempfile.TemporaryDirectory(prefix="sfm_scale_") as tmp:
                out = Path(tmp) / "r.json"
                cmd = [sys.executable, __file__, "--images", str(n), "--json", str(out), "--seed", str(args.seed),
                       "--triangulation-ba", args.triangulation_ba]
                if args.triangulation_block is not None:
                    cmd += ["--triangulation-block", str(args.triangulation_block)]
                if args.work:
                    cmd += ["--work", str(Path(args.work) / str(n))]
                proc = subprocess.run(cmd, env=dict(os.environ))
                if proc.returncode not in (0, 1):
                    print(f"sfm_scale.py: the run of N={n} failed ({proc.returncode})", file=sys.stderr)
                    return proc.returncode
                results.append(json.loads(out.read_text())["results"][0])
    for r in results:
        print(describe(r))
    print()
    print(table(results))
    if len(results) > 1:
        print()
        print(ratios(results))
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results}, indent=1))
    missed = [r["images"] for r in results if r["registration_ok"] is False or r["localization_ok"] is False]
    if missed:
        print(f"missed the registration or localization target: N = {missed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
