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
