"""A small synthetic multi-view scene for the SfM tests: two textured walls forming an open book (a concave
V, spine away from the cameras, so nothing is occluded), photographed by pinhole cameras on an arc.

Textures are scikit-image's photos. Images are rendered by ray casting (pixel centres at integer
coordinates), and the ground truth is written as a COLMAP text model (PINHOLE cameras, principal point
+0.5 for COLMAP's convention, world-to-camera poses; empty points3D.txt), like the dev scenes' `gt/`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

DEPTH = 5.0  # distance of the spine from the cameras' line
SLOPE = np.tan(np.deg2rad(35.0))  # walls: z = DEPTH - SLOPE * |x|
HALF_W, HALF_H = 4.0, 3.0  # wall extent (world units)
JITTER = 1.0  # px per coordinate: the keypoint noise of `scene_keypoints_of`


def _textures() -> tuple[np.ndarray, np.ndarray]:
    from skimage import data

    return data.astronaut(), data.coffee()


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at `centre` looking at `target` (y down, x right)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def camera_poses(n: int, radius: float = 1.4) -> list[tuple[np.ndarray, np.ndarray]]:
    """n world-to-camera (R, t) on an arc in front of the walls, each looking near the spine."""
    poses = []
    for k, a in enumerate(np.linspace(-0.5, 0.5, n)):
        c = np.array([radius * np.sin(a), 0.25 * np.cos(3 * a) - 0.1, -radius * (1 - np.cos(a))])
        target = np.array([0.3 * np.sin(2 * a + k), 0.1 * np.cos(k), DEPTH])
        R = look_at(c, target)
        poses.append((R, -R @ c))
    return poses


def render(K: np.ndarray, R: np.ndarray, t: np.ndarray, hw: tuple[int, int], textures) -> np.ndarray:
    """RGB uint8 [H, W, 3] of the walls seen by the camera (K, R, t); black where a ray misses them."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions [H, W, 3]
    c = -R.T @ t
    out = np.zeros((h, w, 3), np.uint8)
    for side, tex in zip((-1.0, 1.0), textures):
        # wall: z = DEPTH + SLOPE * side * x ... for x on that side: z = DEPTH - SLOPE * |x|
        # plane: SLOPE * s * x + z = DEPTH with s = side (x = s |x|)
        n = np.array([SLOPE * side, 0.0, 1.0])
        denom = rays @ n
        lam = (DEPTH - c @ n) / np.where(np.abs(denom) < 1e-12, 1e-12, denom)
        X = c + lam[..., None] * rays
        ok = (lam > 0) & (X[..., 0] * side >= 0) & (np.abs(X[..., 0]) <= HALF_W) & (np.abs(X[..., 1]) <= HALF_H)
        along = np.abs(X[..., 0]) * np.sqrt(1 + SLOPE**2)  # distance from the spine on the wall
        th, tw = tex.shape[:2]
        mx = (along / (HALF_W * np.sqrt(1 + SLOPE**2)) * (tw - 1)).astype(np.float32)
        my = ((X[..., 1] + HALF_H) / (2 * HALF_H) * (th - 1)).astype(np.float32)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        out[ok] = img[ok]
    return out


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def write_gt_model(folder: Path, names: list[str], K: np.ndarray, hw: tuple[int, int], poses) -> Path:
    """COLMAP text model: one PINHOLE camera per image (principal point + 0.5), world-to-camera poses."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = hw
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    cams = [f"{i + 1} PINHOLE {w} {h} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f}\n" for i in range(len(names))]
    ims = []
    for i, (name, (R, t)) in enumerate(zip(names, poses)):
        q = quat_wxyz(R)
        ims.append(f"{i + 1} {' '.join(f'{v:.12f}' for v in (*q, *t))} {i + 1} {name}\n\n")
    (folder / "cameras.txt").write_text("# Camera list\n" + "".join(cams))
    (folder / "images.txt").write_text("# Image list\n" + "".join(ims))
    (folder / "points3D.txt").write_text("# 3D point list\n")
    return folder


def make_scene(folder: Path, n: int = 5, hw: tuple[int, int] = (240, 320), focal: float = 300.0) -> dict:
    """Render the scene into folder/images/view_k.png and its ground truth into folder/gt/.

    Returns {"images": folder, "gt": folder, "names": [...], "K": K, "poses": [(R, t)], "hw": hw}."""
    h, w = hw
    K = np.array([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]])
    textures = _textures()
    poses = camera_poses(n)
    img_dir = folder / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for k, (R, t) in enumerate(poses):
        name = f"view_{k}.png"
        cv2.imwrite(str(img_dir / name), cv2.cvtColor(render(K, R, t, hw, textures), cv2.COLOR_RGB2BGR))
        names.append(name)
    gt = write_gt_model(folder / "gt", names, K, hw, poses)
    return {"images": img_dir, "gt": gt, "names": names, "K": K, "poses": poses, "hw": hw}


def scene_keypoints_of(scene, points: int = 400, seed: int = 0, jitter: float = JITTER, outliers: float = 0.0,
                       outlier_px: tuple[float, float] = (2.0, 3.5)):
    """(SceneKeypoints, true positions {name: [M, 2]}, reference mask {name: [M] bool}).

    Every point seen by view_0 and another camera is a track; view_0's observation is its reference (the matches with
    view_0 weigh most) and exact, every other observation jittered by `jitter` px per coordinate. Each image also holds
    one keypoint without any match."""
    from sfm_raw_matches import project, wall_points

    from topicfm_jax.sfm.keypoints.merge import SceneKeypoints

    rng = np.random.default_rng(seed)
    X = wall_points(points, rng)
    names = scene["names"]
    proj = {n: project(X, scene["K"], R, t, scene["hw"]) for n, (R, t) in zip(names, scene["poses"])}
    border = 6.0  # keep the points (and their jitter) inside the images
    h, w = scene["hw"]
    for n in names:
        xy, ok = proj[n]
        proj[n] = (xy, ok & (xy[:, 0] > border) & (xy[:, 0] < w - 1 - border) & (xy[:, 1] > border)
                   & (xy[:, 1] < h - 1 - border))
    seen = sum(proj[n][1].astype(int) for n in names) * proj[names[0]][1]  # tracks through view_0
    index, keypoints, truth, is_ref = {}, {}, {}, {}
    for n in names:
        ids = np.flatnonzero(proj[n][1] & (seen >= 2))
        index[n] = {int(p): k for k, p in enumerate(ids)}
        true = np.concatenate([proj[n][0][ids], [[w / 2, h / 2]]]).astype(np.float32)  # + one unmatched
        noisy = (true + (0.0 if n == names[0] else rng.normal(0, jitter, true.shape))).astype(np.float32)
        if n != names[0] and outliers:  # bad observations that a geometric check at 4 px still lets through
            bad = rng.random(len(true)) < outliers
            angle = rng.uniform(0, 2 * np.pi, bad.sum())
            r = rng.uniform(*outlier_px, bad.sum())
            noisy[bad] += np.stack([r * np.cos(angle), r * np.sin(angle)], 1).astype(np.float32)
        noisy[-1] = true[-1]
        keypoints[n], truth[n] = noisy, true
        ref = np.zeros(len(true), bool)
        ref[: len(ids)] = n == names[0]
        is_ref[n] = ref
    matches, scores = {}, {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = sorted(set(index[a]) & set(index[b]))
            m = np.asarray([[index[a][p], index[b][p]] for p in common], np.int64).reshape(-1, 2)
            matches[(a, b)] = m
            scores[(a, b)] = np.full(len(m), 0.9 if a == names[0] else 0.5, np.float32)
    sk = SceneKeypoints(keypoints, {n: np.ones(len(k), np.float32) for n, k in keypoints.items()}, matches, scores)
    return sk, truth, is_ref


def reconstruct_argv(scene, out, *extra) -> list[str]:
    """`topicfm-jax reconstruct` of a `make_scene` scene into `out` (one camera, no progress bars), then `extra`."""
    return ["reconstruct", str(scene["images"]), str(out), "--no-progress", "--camera-mode", "single", *extra]
