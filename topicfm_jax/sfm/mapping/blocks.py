"""Triangulation against a reference model in blocks of images: memory bounded by a block, not the scene.

COLMAP's point triangulator loads the whole database (every image's keypoints, every verified pair's
inlier matches) and holds the whole model in memory: at TopicFM's keypoint density (some 23,000 keypoints
an image after the merge) that is about 2 GB per 500 images (`benchmarks/sfm_scale.py`), some 25 GB for
Aachen's 6,697. Here the images, in the merge's order (`keypoint_stream.merge_order`: reverse
Cuthill-McKee of the pair graph, so that the images of a block are neighbours), are cut into blocks of
`block_images`. Each block is triangulated by COLMAP on its own small database: the block's images with
their neighbours in the pair graph (the margin, so that a track is followed through the images beside the
block) and the verified matches among them. A block keeps what its own images see: a 3D point keeps its
observations in the block's images (those in the margin belong to the block they are in) and stays when
at least 2 remain; its error is the mean reprojection error of those observations. Each keypoint is so in
one block and on at most one 3D point, and a track that crosses a block's border becomes one point on
each side.

The model is written as the blocks come (`ModelWriter`: images.bin and points3D.bin appended, their counts
filled in at the end; cameras.bin, rigs.bin and frames.bin as COLMAP writes the reference's), so that
nothing holds more than one block. COLMAP's binary format is the one `model_files` reads.
"""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
import struct
import time
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import require_pycolmap
from topicfm_jax.sfm.io.model_files import IMAGE_HEAD, NO_POINT, POINT2D, POINT3D, TRACK_ELEMENT, BinaryModel
from topicfm_jax.sfm.keypoints.stream import merge_order
from topicfm_jax.sfm.mapping import colmap
from topicfm_jax.sfm.pairs.lists import Pair

DEFAULT_BLOCK_IMAGES = 500  # images of a block: about 2 GB at TopicFM's density (module doc)
SAMPLE_POINTS = 20_000  # 3D points the light model keeps (the top view's)


def blocks(order: list[str], block_images: int) -> list[list[str]]:
    """`order` cut into consecutive blocks of `block_images` (the last one the rest)."""
    if block_images < 1:
        raise ValueError(f"block_images must be >= 1, got {block_images}")
    return [order[k:k + block_images] for k in range(0, len(order), block_images)]


def block_database(db_path: Path, out_path: Path, sub_model) -> None:
    """A database for one block: the cameras, rigs, frames and images of `sub_model` (a reference restricted to
    the block and its margin), and from the database `db_path` their keypoints and the verified matches of
    the pairs among them (COLMAP's triangulation reads no raw matches)."""
    colmap.new_database(out_path)
    colmap.database_from_model(out_path, sub_model)
    ids = [int(i) for i in sub_model.images]
    with contextlib.closing(sqlite3.connect(out_path)) as con:
        con.execute("ATTACH DATABASE ? AS whole", (str(db_path),))
        con.execute("CREATE TEMP TABLE ids (id INTEGER PRIMARY KEY)")
        con.executemany("INSERT INTO ids VALUES (?)", [(i,) for i in ids])
        con.execute("INSERT INTO keypoints SELECT * FROM whole.keypoints WHERE image_id IN (SELECT id FROM ids)")
        con.execute(f"INSERT INTO two_view_geometries SELECT * FROM whole.two_view_geometries "
                    f"WHERE pair_id / {colmap.MAX_IMAGES} IN (SELECT id FROM ids) "
                    f"AND pair_id % {colmap.MAX_IMAGES} IN (SELECT id FROM ids)")
        con.commit()
        con.execute("DETACH DATABASE whole")


class ModelWriter:
    """A COLMAP binary model written as it comes: `image` appends one image with its points2D to images.bin,
    `points` appends 3D points with their tracks to points3D.bin; `close` fills in both counts. cameras.bin,
    rigs.bin and frames.bin are those COLMAP writes for `poses` (a model with the images' poses)."""

    def __init__(self, folder: Path, poses):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / ".poses"
        tmp.mkdir(exist_ok=True)
        colmap.subset_model(poses, {im.name for im in poses.images.values()}).write(tmp)
        for name in ("cameras.bin", "rigs.bin", "frames.bin"):
            shutil.move(tmp / name, self.folder / name)
        shutil.rmtree(tmp)
        self.images_file = open(self.folder / "images.bin", "wb")
        self.points_file = open(self.folder / "points3D.bin", "wb")
        for f in (self.images_file, self.points_file):
            f.write(struct.pack("<Q", 0))
        self.num_images = self.num_points = 0

    def image(self, image_id: int, qvec, tvec, camera_id: int, name: str, xy: np.ndarray, point_ids: np.ndarray):
        """One image: pose (qvec w, x, y, z; tvec: world to camera), xy [M, 2] in COLMAP's pixel convention,
        point_ids [M] (-1: none)."""
        rec = np.empty(len(xy), POINT2D)
        rec["x"], rec["y"] = xy[:, 0], xy[:, 1]
        rec["point3D_id"] = np.where(point_ids >= 0, point_ids, 0).astype(np.uint64)
        rec["point3D_id"][point_ids < 0] = NO_POINT
        f = self.images_file
        f.write(IMAGE_HEAD.pack(int(image_id), *map(float, qvec), *map(float, tvec), int(camera_id)))
        f.write(name.encode() + b"\0")
        f.write(struct.pack("<Q", len(rec)))
        f.write(rec.tobytes())
        self.num_images += 1

    def points(self, ids: np.ndarray, xyz: np.ndarray, error: np.ndarray, track: np.ndarray, lengths: np.ndarray):
        """3D points ids [P], xyz [P, 3], error [P] with their tracks: `track` [O] (TRACK_ELEMENT), point by
        point in the order of `ids`, `lengths` [P] elements each."""
        lengths = np.asarray(lengths, np.int64)
        if not len(ids):  # a block without points
            return
        head = np.zeros(len(ids), POINT3D)
        head["id"], head["xyz"], head["error"], head["length"] = ids, xyz, error, lengths
        size = POINT3D.itemsize + TRACK_ELEMENT.itemsize * lengths
        starts = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
        buf = np.empty(int(size.sum()), np.uint8)
        buf[starts[:, None] + np.arange(POINT3D.itemsize)] = head.view(np.uint8).reshape(len(ids), -1)
        within = np.arange(len(track)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        at = np.repeat(starts + POINT3D.itemsize, lengths) + TRACK_ELEMENT.itemsize * within
        buf[at[:, None] + np.arange(TRACK_ELEMENT.itemsize)] = track.view(np.uint8).reshape(len(track), -1)
        self.points_file.write(buf.tobytes())
        self.num_points += len(ids)

    def close(self) -> None:
        for f, n in ((self.images_file, self.num_images), (self.points_file, self.num_points)):
            f.seek(0)
            f.write(struct.pack("<Q", n))
            f.close()


def project_errors(model: BinaryModel, camera, name: str, xy: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Reprojection errors (px) [K] of the points xyz [K, 3] observed at xy [K, 2] in image `name`."""
    e = model.images[name]
    w, x, y, z = e.qvec
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    cam = xyz @ R.T + np.asarray(e.tvec)
    if not len(cam):
        return np.zeros(0)
    return np.linalg.norm(np.asarray(camera.img_from_cam(cam)) - xy, axis=1)


def keep_block(model: BinaryModel, core: list[str], cameras, next_id: int):
    """What one triangulated block keeps (module doc) -> (per core image (name, entry, xy, new point ids),
    points: (ids, xyz, error, track, lengths))."""
    names = [n for n in core if n in model.images]
    per_image = [(n, *model.points2D(n)) for n in names]
    obs_pid = np.concatenate([p for _, _, p in per_image]) if per_image else np.zeros(0, np.int64)
    obs_img = np.repeat(np.arange(len(per_image)), [len(p) for _, _, p in per_image])
    obs_idx = np.concatenate([np.arange(len(p)) for _, _, p in per_image]) if per_image else np.zeros(0, np.int64)
    seen = obs_pid >= 0
    uniq, inv, counts = np.unique(obs_pid[seen], return_inverse=True, return_counts=True)
    kept = counts >= 2
    new_ids = np.full(len(uniq), -1, np.int64)
    new_ids[kept] = next_id + np.arange(int(kept.sum()))
    obs_new = np.full(len(obs_pid), -1, np.int64)
    obs_new[seen] = new_ids[inv]
    xyz = model.xyz(uniq[kept]) if kept.any() else np.zeros((0, 3))
    # errors of the kept observations, image by image
    obs_err = np.zeros(len(obs_pid))
    slot = np.full(len(uniq), -1, np.int64)
    slot[kept] = np.arange(int(kept.sum()))
    obs_slot = np.full(len(obs_pid), -1, np.int64)
    obs_slot[seen] = slot[inv]
    bounds = np.concatenate([[0], np.cumsum([len(p) for _, _, p in per_image])])
    images = []
    for k, (n, xy, _) in enumerate(per_image):
        lo, hi = bounds[k], bounds[k + 1]
        s = obs_slot[lo:hi]
        on = s >= 0
        e = model.images[n]
        obs_err[lo:hi][on] = project_errors(model, cameras[e.camera_id], n, xy[on], xyz[s[on]])
        images.append((n, e, xy, obs_new[lo:hi]))
    on = obs_slot >= 0
    order = np.argsort(obs_slot[on], kind="stable")  # point by point, each image's observations in image order
    lengths = counts[kept].astype(np.int64)
    track = np.empty(int(on.sum()), TRACK_ELEMENT)
    track["image_id"] = np.array([e.image_id for _, e, _, _ in images], np.uint32)[obs_img[on][order]] \
        if len(images) else np.zeros(0, np.uint32)
    track["point2D_idx"] = obs_idx[on][order]
    error = np.bincount(obs_slot[on], obs_err[on], minlength=int(kept.sum())) / np.maximum(counts[kept], 1)
    return images, (new_ids[kept], xyz, error, track, lengths)


def light_model(reference, sample_xyz: list[np.ndarray]):
    """The reference's poses and a sample of the 3D points (sample_xyz: [K, 3] arrays), no keypoints: what
    the top view draws."""
    pycolmap = require_pycolmap()
    rec = colmap.subset_model(reference, {im.name for im in reference.images.values()})
    for X in sample_xyz:
        for x in X:
            rec.add_point3D(x, pycolmap.Track())
    return rec


def triangulate_in_blocks(reference, db_path: Path, image_dir: Path, work_dir: Path, model_dir: Path,
                          pairs: list[Pair], block_images: int = DEFAULT_BLOCK_IMAGES,
                          bundle_adjust: bool = True, seed: int = 0):
    """The 3D points of `reference`'s images from the verified matches of `db_path`, block by block (module
    doc), written into model_dir as a binary COLMAP model. `pairs`: the pair graph (its images' order and
    each block's margin). -> (light model: the poses and a sample of the points, stats dict: registered,
    points3D, observations, mean track length and reprojection error, blocks, largest block, seconds)."""
    t0 = time.perf_counter()
    posed = {im.name: im for im in reference.images.values() if im.has_pose}
    neighbours: dict[str, set[str]] = {}
    for a, b in pairs:
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    order = [n for n in merge_order(pairs) if n in posed]
    order += sorted(set(posed) - set(order))  # images in no pair: a block of their own at the end
    cameras = {int(k): v for k, v in reference.cameras.items()}
    writer = ModelWriter(model_dir, reference)
    rng = np.random.default_rng(seed)
    sample_xyz = []
    next_id, obs, err_sum, largest = 1, 0, 0.0, 0
    parts = blocks(order, block_images)
    try:
        for k, core in enumerate(parts):
            margin = {m for n in core for m in neighbours.get(n, ()) if m in posed} - set(core)
            sub = colmap.subset_model(reference, set(core) | margin)
            largest = max(largest, len(core) + len(margin))
            bdir = work_dir / f"block_{k:04d}"
            shutil.rmtree(bdir, ignore_errors=True)
            bdir.mkdir(parents=True)
            block_database(db_path, bdir / "database.db", sub)
            colmap.triangulate(sub, bdir / "database.db", image_dir, bdir / "model", bundle_adjust)
            del sub
            bm = BinaryModel(bdir / "model")
            images, (ids, xyz, error, track, lengths) = keep_block(bm, core, cameras, next_id)
            for n, e, xy, pids in images:
                writer.image(e.image_id, e.qvec, e.tvec, e.camera_id, n, xy, pids)
            for n in core:  # an image COLMAP left out of the block's model (none expected): without keypoints
                if n not in bm.images:
                    im = posed[n]
                    T = im.cam_from_world()
                    x, y, z, w = T.rotation.quat
                    writer.image(im.image_id, (w, x, y, z), T.translation, im.camera_id, n, np.zeros((0, 2)),
                                 np.zeros(0, np.int64))
            writer.points(ids, xyz, error, track, lengths)
            next_id += len(ids)
            obs += int(lengths.sum())
            err_sum += float(error.sum())
            take = rng.permutation(len(ids))[:max(1, SAMPLE_POINTS // len(parts))]
            sample_xyz.append(xyz[take])
            del bm, images
            shutil.rmtree(bdir)
    finally:
        writer.close()
    points = next_id - 1
    light = light_model(reference, sample_xyz)
    stats = {"registered": len(posed), "points3D": points, "observations": obs,
             "mean_track_length": obs / points if points else 0.0,
             "mean_reprojection_error": err_sum / points if points else float("nan"),  # over points, as COLMAP
             "blocks": len(parts), "block_images": block_images, "largest_block_with_margin": largest,
             "seconds": time.perf_counter() - t0}
    return light, stats


__all__ = ["DEFAULT_BLOCK_IMAGES", "blocks", "block_database", "ModelWriter", "keep_block", "triangulate_in_blocks"]
