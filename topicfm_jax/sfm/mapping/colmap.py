"""COLMAP through pycolmap: a database of our keypoints and matches, geometric verification, incremental
mapping, triangulation from known poses, reading models, and the statistics of a model.

Keypoints enter COLMAP with +0.5 (COLMAP puts the origin at the top-left corner of the top-left pixel;
ours, as hloc's, at its centre). pycolmap is imported lazily (`errors.require_pycolmap`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sqlite3
from pathlib import Path

import numpy as np

from topicfm_jax.sfm.errors import SfmInputError, require_pycolmap
from topicfm_jax.sfm.pairs.lists import Pair, write_pairs

COLMAP_OFFSET = 0.5  # our pixel coordinates + 0.5 = COLMAP's
CAMERA_MODES = ("auto", "single", "per_image")
SEED = 0  # pycolmap's RANSAC / mapper seed: runs repeat


@contextlib.contextmanager
def quiet_logs(level: int = 2):
    """COLMAP's own log lines (glog, on stderr) only from `level` up (2: errors) while inside."""
    pycolmap = require_pycolmap()
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def captured_stderr():
    """The process's stderr (file descriptor 2, where COLMAP's C++ code logs) into a temporary file while
    inside, replayed if the block raises. pycolmap's bundle adjustment logs at INFO whatever glog's
    minloglevel says."""
    import os
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        except BaseException:
            os.dup2(saved, 2)
            tmp.seek(0)
            sys.stderr.write(tmp.read().decode(errors="replace"))
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def camera_mode(name: str):
    pycolmap = require_pycolmap()
    if name not in CAMERA_MODES:
        raise SfmInputError(f"--camera-mode must be one of {', '.join(CAMERA_MODES)}, got {name!r}")
    return {"auto": pycolmap.CameraMode.AUTO, "single": pycolmap.CameraMode.SINGLE,
            "per_image": pycolmap.CameraMode.PER_IMAGE}[name]


def read_model(path: str | Path):
    """A COLMAP model folder (cameras, images, points3D; .txt or .bin) -> pycolmap.Reconstruction."""
    pycolmap = require_pycolmap()
    path = Path(path)
    if not path.is_dir():
        raise SfmInputError(f"model folder {path} not found")
    have = {p.name for p in path.iterdir()}
    if not any({f"cameras{e}", f"images{e}", f"points3D{e}"} <= have for e in (".bin", ".txt")):
        raise SfmInputError(f"{path} is not a COLMAP model: expected cameras, images and points3D (.bin or .txt)")
    try:
        return pycolmap.Reconstruction(path)
    except Exception as e:  # noqa: BLE001 - pycolmap raises its own types for damaged files
        raise SfmInputError(f"cannot read the COLMAP model in {path}: {e}") from None


def new_database(path: Path) -> Path:
    """An empty database file at `path` (an old one is replaced)."""
    pycolmap = require_pycolmap()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    with pycolmap.Database.open(path):
        pass
    return path


def import_images(db_path: Path, image_dir: Path, names: list[str], mode: str = "auto") -> dict[str, int]:
    """Add `names` of `image_dir` to the database, cameras from the files (EXIF, else a prior focal of
    1.2 x the longer side, COLMAP's rule). Returns {name: image_id}."""
    pycolmap = require_pycolmap()
    with quiet_logs():
        pycolmap.import_images(db_path, image_dir, camera_mode(mode), image_names=list(names))
    return image_ids(db_path)


def database_from_model(db_path: Path, model) -> dict[str, int]:
    """Cameras, rigs, frames and images of a reference model (ids kept) into an empty database; no poses.

    As hloc's triangulation: the images of the database are those of the model. Returns {name: image_id}."""
    pycolmap = require_pycolmap()
    with pycolmap.Database.open(db_path) as db:
        for cam in model.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for rig in model.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in model.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for iid, im in model.images.items():
            db.write_image(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid), use_image_id=True)
    return image_ids(db_path)


def image_ids(db_path: Path) -> dict[str, int]:
    pycolmap = require_pycolmap()
    with pycolmap.Database.open(db_path) as db:
        return {im.name: int(im.image_id) for im in db.read_all_images()}


class DatabaseWriter:
    """Keypoints (ours, +0.5) and index matches into a COLMAP database as they come: a sink of
    `keypoint_stream` (`image`, `pair`), or fed by `write_features_and_matches`. Images outside `ids`
    ({name: image_id}) and pairs with one of them or no match are left out; when the `with` block ends,
    every image of `ids` without keypoints gets an empty set. `matched`: the pairs written, as they came."""

    def __init__(self, db_path: Path, ids: dict[str, int]):
        self.db_path, self.ids = Path(db_path), ids
        self.with_keypoints: set[str] = set()
        self.matched: list[Pair] = []
        self.db = None

    def __enter__(self) -> DatabaseWriter:
        self.db = require_pycolmap().Database.open(self.db_path)
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            if exc_type is None:
                for name in self.ids:
                    if name not in self.with_keypoints:
                        self.image(name, np.zeros((0, 2), np.float32), None)
        finally:
            self.db.close()

    def image(self, name: str, keypoints: np.ndarray, scores=None) -> None:
        if name in self.ids:
            self.db.write_keypoints(self.ids[name], np.asarray(keypoints, np.float32).reshape(-1, 2) + COLMAP_OFFSET)
            self.with_keypoints.add(name)

    def pair(self, pair: Pair, matches: np.ndarray, scores=None) -> None:
        a, b = pair
        if a in self.ids and b in self.ids and len(matches):
            self.db.write_matches(self.ids[a], self.ids[b], np.asarray(matches, np.uint32).reshape(-1, 2))
            self.matched.append((a, b))


def write_features_and_matches(db_path: Path, ids: dict[str, int], keypoints: dict[str, np.ndarray],
                               matches: dict[Pair, np.ndarray]) -> list[Pair]:
    """Keypoints (ours, +0.5) of every image in `ids` (none: an empty set) and the index matches of each pair.
    Returns the pairs written (both images in `ids`, matches left), in the order of `matches`."""
    with DatabaseWriter(db_path, ids) as w:
        for name in ids:
            if name in keypoints:
                w.image(name, keypoints[name])
        for pair, m in matches.items():
            w.pair(pair, m)
    return w.matched


VERIFY_CHUNK = 2000  # pairs per call of COLMAP's verification (`verify_matches`)
# COLMAP's pair id is MAX_IMAGES * smaller image id + larger (pycolmap.image_pair_to_pair_id); SQL reads it back
MAX_IMAGES = 2147483647


def chunk_database(db_path: Path, out_path: Path, names: set[str], pair_ids: list[int]) -> None:
    """A database holding what COLMAP's verification of some pairs reads: every camera and rig, the images
    `names` with their frames and keypoints, and the matches of `pair_ids`."""
    new_database(out_path)
    with contextlib.closing(sqlite3.connect(out_path)) as con:
        con.execute("ATTACH DATABASE ? AS whole", (str(db_path),))
        con.execute("CREATE TEMP TABLE wanted (name TEXT PRIMARY KEY)")
        con.executemany("INSERT INTO wanted VALUES (?)", [(n,) for n in names])
        con.execute("CREATE TEMP TABLE ids AS SELECT image_id AS id FROM whole.images WHERE name IN "
                    "(SELECT name FROM wanted)")
        con.execute("CREATE TEMP TABLE pairs (id INTEGER PRIMARY KEY)")
        con.executemany("INSERT INTO pairs VALUES (?)", [(int(i),) for i in pair_ids])
        for table in ("cameras", "rigs", "rig_sensors"):
            con.execute(f"INSERT INTO {table} SELECT * FROM whole.{table}")
        con.execute("INSERT INTO images SELECT * FROM whole.images WHERE image_id IN (SELECT id FROM ids)")
        con.execute("CREATE TEMP TABLE fids AS SELECT DISTINCT frame_id AS id FROM whole.frame_data "
                    "WHERE data_id IN (SELECT id FROM ids) AND sensor_type = 0")  # 0: a camera's image
        con.execute("INSERT INTO frames SELECT * FROM whole.frames WHERE frame_id IN (SELECT id FROM fids)")
        con.execute("INSERT INTO frame_data SELECT * FROM whole.frame_data WHERE frame_id IN (SELECT id FROM fids)")
        con.execute("INSERT INTO keypoints SELECT * FROM whole.keypoints WHERE image_id IN (SELECT id FROM ids)")
        con.execute("INSERT INTO matches SELECT * FROM whole.matches WHERE pair_id IN (SELECT id FROM pairs)")
        con.commit()
        con.execute("DETACH DATABASE whole")


def copy_geometries(chunk_path: Path, db_path: Path) -> None:
    """The two-view geometries of a chunk's database into the whole database (image ids are the same)."""
    with contextlib.closing(sqlite3.connect(db_path)) as con:
        con.execute("ATTACH DATABASE ? AS chunk", (str(chunk_path),))
        con.execute("INSERT OR REPLACE INTO two_view_geometries SELECT * FROM chunk.two_view_geometries")
        con.commit()
        con.execute("DETACH DATABASE chunk")


def verify_matches(db_path: Path, pairs: list[Pair], work_dir: Path, max_error: float = 4.0) -> int:
    """COLMAP's two-view geometric verification of `pairs` (as hloc: RANSAC up to 20,000 trials, inlier
    ratio >= 0.1; `max_error` px). Returns the number of verified pairs.

    COLMAP's verification reads the keypoints of every image of the database it is given, whatever pairs
    it verifies (some 2.5 GB at 6,697 images of TopicFM's density: `benchmarks/sfm_scale.py`). Beyond
    VERIFY_CHUNK pairs, they go to it VERIFY_CHUNK at a time, in their order (the merge's: neighbours
    together), each chunk on a database of its own holding only its images and matches
    (`chunk_database`), its geometries copied back: memory is a chunk's, not the scene's. Each pair is
    verified on its own: the chunks give the same geometries as one call (`tests/sfm/test_sfm_blocks.py`)."""
    pycolmap = require_pycolmap()
    work_dir = Path(work_dir)
    pairs_file = write_pairs(work_dir / "verified_pairs.txt", pairs)
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_num_trials = 20000
    opts.ransac.min_inlier_ratio = 0.1
    opts.ransac.max_error = float(max_error)
    opts.ransac.random_seed = SEED
    if len(pairs) <= VERIFY_CHUNK:
        with quiet_logs():
            pycolmap.verify_matches(db_path, pairs_file, opts)
    else:
        ids = image_ids(db_path)
        chunk_file, chunk_db = work_dir / ".verify_chunk.txt", work_dir / ".verify_chunk.db"
        try:
            for k in range(0, len(pairs), VERIFY_CHUNK):
                chunk = pairs[k:k + VERIFY_CHUNK]
                pair_ids = [pycolmap.image_pair_to_pair_id(ids[a], ids[b]) for a, b in chunk]
                chunk_database(db_path, chunk_db, {n for p in chunk for n in p}, pair_ids)
                write_pairs(chunk_file, chunk)
                with quiet_logs():
                    pycolmap.verify_matches(chunk_db, chunk_file, opts)
                copy_geometries(chunk_db, db_path)
        finally:
            chunk_file.unlink(missing_ok=True)
            chunk_db.unlink(missing_ok=True)
    with pycolmap.Database.open(db_path) as db:
        return int(db.num_verified_image_pairs())


def verified_image_pairs(db_path: Path) -> list[Pair]:
    """The (name0, name1) pairs of the database that two-view verification kept (with inlier matches)."""
    pycolmap = require_pycolmap()
    with pycolmap.Database.open(db_path) as db:
        names = {int(im.image_id): im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    out = []
    for pid, g in zip(pair_ids, geometries):
        if len(g.inlier_matches):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            out.append((names[int(i)], names[int(j)]))
    return out


def mapper_options():
    """pycolmap's incremental-pipeline options, seeded (SEED) so that runs repeat."""
    pycolmap = require_pycolmap()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = SEED
    opts.mapper.random_seed = SEED
    opts.triangulation.random_seed = SEED
    return opts


def incremental_mapping(db_path: Path, image_dir: Path, out_dir: Path) -> list:
    """pycolmap's incremental mapper -> every reconstruction it made, the largest first (most registered images,
    then most points; an empty list when nothing registers). Several come out when the images hold places
    that no verified pair joins."""
    pycolmap = require_pycolmap()
    pycolmap.set_random_seed(SEED)
    out_dir.mkdir(parents=True, exist_ok=True)
    with quiet_logs():
        recs = pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=mapper_options())
    return sorted(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)


def triangulate(model, db_path: Path, image_dir: Path, out_dir: Path, bundle_adjust: bool = True):
    """3D points from the database's verified matches with the poses and intrinsics of `model` fixed.

    COLMAP's point triangulator then bundle-adjusts the points (poses fixed), merging and completing tracks,
    up to 5 rounds; bundle_adjust=False leaves the points as triangulated (at TopicFM's keypoint density
    that adjustment holds most of the triangulation's memory and time: `benchmarks/sfm_scale.py`)."""
    pycolmap = require_pycolmap()
    pycolmap.set_random_seed(SEED)
    out_dir.mkdir(parents=True, exist_ok=True)
    opts = mapper_options()
    if not bundle_adjust:
        opts.ba_global_max_refinements = 0
    with quiet_logs():
        return pycolmap.triangulate_points(model, db_path, image_dir, out_dir, clear_points=True,
                                           options=opts, refine_intrinsics=False)


def empty_copy(model):
    """A copy of `model` with every 3D point removed (cameras, poses and names kept)."""
    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction(model)
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    return rec


def subset_model(model, keep: set[str]):
    """A new model holding only the posed images of `model` named in `keep` (ids, cameras and poses kept),
    each with a trivial rig and frame, and no 3D points: a reference for `triangulate`."""
    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction()
    for im in sorted(model.images.values(), key=lambda im: im.image_id):
        if im.name not in keep or not im.has_pose:
            continue
        if not rec.exists_camera(im.camera_id):
            rec.add_camera_with_trivial_rig(model.cameras[im.camera_id])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                         im.cam_from_world())
    return rec


@dataclasses.dataclass
class ModelStats:
    registered: int
    images: int
    points3D: int
    observations: int
    mean_track_length: float
    mean_reprojection_error: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def model_stats(model, total_images: int | None = None) -> ModelStats:
    if model is None:
        return ModelStats(0, int(total_images or 0), 0, 0, 0.0, float("nan"))
    return ModelStats(
        registered=int(model.num_reg_images()),
        images=int(total_images if total_images is not None else model.num_images()),
        points3D=int(model.num_points3D()),
        observations=int(model.compute_num_observations()),
        mean_track_length=float(model.compute_mean_track_length()),
        mean_reprojection_error=float(model.compute_mean_reprojection_error()),
    )


def world_to_camera(model) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (R [3, 3], t [3])} of the registered images (X_cam = R X_world + t)."""
    out = {}
    for im in model.images.values():
        if im.has_pose:
            T = im.cam_from_world()
            out[im.name] = (np.asarray(T.rotation.matrix()), np.asarray(T.translation))
    return out


__all__ = ["COLMAP_OFFSET", "CAMERA_MODES", "SEED", "quiet_logs", "captured_stderr", "camera_mode", "read_model",
           "new_database",
           "import_images", "database_from_model", "image_ids", "DatabaseWriter", "write_features_and_matches",
           "verify_matches", "verified_image_pairs", "mapper_options", "incremental_mapping", "triangulate",
           "empty_copy", "subset_model", "ModelStats", "model_stats", "world_to_camera"]
