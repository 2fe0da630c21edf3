"""A top view of a COLMAP model: its 3D points and camera centres seen from above (`OUT/model.png`).

"Above" is the mean of the registered cameras' up directions (minus their image y axis in world
coordinates); the picture's axes are the two main directions of the camera centres and points in the
plane orthogonal to it, so a street or a facade lies flat in the picture.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_POINTS = 50_000  # points drawn (a random subset beyond this)


def view_axes(centres: np.ndarray, ups: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[2, 3]: the picture's x and y axes in world coordinates (orthogonal to the mean up direction)."""
    up = ups.mean(axis=0)
    up = up / (np.linalg.norm(up) or 1.0)
    spread = np.concatenate([centres, points]) if len(points) else centres
    spread = spread - spread.mean(axis=0)
    flat = spread - np.outer(spread @ up, up)
    if len(flat) >= 2 and np.linalg.norm(flat) > 0:
        x = np.linalg.svd(flat, full_matrices=False)[2][0]
    else:
        x = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    x = x - (x @ up) * up
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(up, x)])


def draw_top_view(model, path: str | Path, title: str = "", seed: int = 0) -> Path:
    """Save the top view of `model` (a pycolmap.Reconstruction) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ims = [im for im in model.images.values() if im.has_pose]
    centres = np.array([im.projection_center() for im in ims]).reshape(-1, 3)
    ups = np.array([-im.cam_from_world().rotation.matrix()[1] for im in ims]).reshape(-1, 3)
    looks = np.array([im.viewing_direction() for im in ims]).reshape(-1, 3)
    if model.num_points3D() > MAX_POINTS:  # the subset first: a large model's points are never all copied out
        ids = np.fromiter(model.points3D.keys(), np.int64, model.num_points3D())  # the order of .values()
        ids = ids[np.random.default_rng(seed).choice(len(ids), MAX_POINTS, replace=False)]
        pts = np.array([model.points3D[int(i)].xyz for i in ids]).reshape(-1, 3)
    else:
        pts = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    if len(ims):
        axes = view_axes(centres, ups, pts)
        if len(pts):  # the points within the 1st-99th percentile box (no far outliers)
            p2 = pts @ axes.T
            lo, hi = np.percentile(p2, 1, axis=0), np.percentile(p2, 99, axis=0)
            keep = np.all((p2 >= lo) & (p2 <= hi), axis=1)
            ax.scatter(p2[keep, 0], p2[keep, 1], s=0.3, c="0.35", alpha=0.5, linewidths=0, label="3D points")
        c2, d2 = centres @ axes.T, looks @ axes.T
        scale = 0.05 * (np.ptp(c2, axis=0).max() if len(c2) > 1 else 1.0) or 0.05
        ax.scatter(c2[:, 0], c2[:, 1], s=18, c="tab:red", zorder=3, label="cameras")
        ax.quiver(c2[:, 0], c2[:, 1], d2[:, 0], d2[:, 1], color="tab:red", angles="xy", scale_units="xy",
                  scale=1.0 / scale, width=0.003, zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or "top view", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    ax.set_xticks([])
    ax.set_yticks([])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


__all__ = ["MAX_POINTS", "view_axes", "draw_top_view"]
