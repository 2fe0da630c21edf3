"""Pictures for evaluation: match figures, topic maps, AUC/MMA curves, grids of examples.

Images are drawn with OpenCV into RGB uint8 arrays (returned); curves use matplotlib's Agg
backend. Writing a PNG happens only when a path is given.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from topicfm_jax.utils.images import to_rgb_uint8  # noqa: E402

COARSE_STRIDE = 8
GAP = 10  # pixels between the two images of a pair picture


def side_by_side(image0: np.ndarray, image1: np.ndarray, gap: int = GAP) -> tuple[np.ndarray, int]:
    """Both images on one white canvas, tops aligned.

    Returns (canvas [max(H0, H1), W0 + gap + W1, 3] uint8, x offset of image1)."""
    a, b = to_rgb_uint8(image0), to_rgb_uint8(image1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.full((h, a.shape[1] + gap + b.shape[1], 3), 255, np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    off = a.shape[1] + gap
    canvas[: b.shape[0], off:] = b
    return canvas, off


def confidence_colors(confidence: np.ndarray, cmap: str = "jet") -> np.ndarray:
    """Confidence [N] in [0, 1] -> RGB uint8 [N, 3] (the paper's figures use jet: blue low, red high)."""
    c = np.clip(np.asarray(confidence, dtype=np.float64).reshape(-1), 0.0, 1.0)
    return (matplotlib.colormaps[cmap](c)[:, :3] * 255).round().astype(np.uint8)


def annotate(canvas: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """Write text lines (white on a black outline) into the top-left of an RGB image, in place."""
    scale = float(np.clip(canvas.shape[1] / 1100, 0.4, 1.2))
    th = int(round(28 * scale))
    for i, line in enumerate(lines):
        org = (6, th * (i + 1))
        # Outline by offset copies at the same thickness: OpenCV 5 renders thicker text wider, so a
        # thick black pass would not line up with the white one.
        for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1), (0, 2), (2, 0), (0, -2), (-2, 0)):
            cv2.putText(canvas, line, (org[0] + dx, org[1] + dy), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.7, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.putText(canvas, line, org, cv2.FONT_HERSHEY_SIMPLEX, scale * 0.7, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def save_png(image_rgb: np.ndarray, path: str | Path) -> Path:
    """Write an RGB uint8 image as PNG (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(to_rgb_uint8(image_rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write PNG {path}")
    return path


INLIER_RGB = (40, 230, 60)  # geometric-check inliers: green, solid, thick, endpoint dots
OUTLIER_RGB = (240, 40, 40)  # outliers: red, dashed, thin, translucent, drawn underneath


def dashed_line(img: np.ndarray, p0, p1, color, thickness: int = 1, dash: int = 7, gap: int = 5) -> None:
    """A dashed line p0 -> p1 (integer pixel points) drawn in place: `dash` px on, `gap` px off."""
    a, b = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    length = float(np.hypot(*(b - a)))
    if length < 1e-9:
        return
    u = (b - a) / length
    for s in np.arange(0.0, length, dash + gap):
        q0, q1 = a + u * s, a + u * min(s + dash, length)
        cv2.line(img, (int(round(q0[0])), int(round(q0[1]))), (int(round(q1[0])), int(round(q1[1]))), color,
                 thickness, cv2.LINE_AA)


def draw_legend(canvas: np.ndarray, entries: Sequence[tuple[str, tuple[int, int, int], bool]]) -> np.ndarray:
    """A legend box in the bottom-left corner, in place: one row per (label, RGB, dashed) with a line sample."""
    scale = float(np.clip(canvas.shape[1] / 1100, 0.4, 1.2))
    fs, row = scale * 0.7, int(round(28 * scale))
    sample = int(round(40 * scale))
    widths = [cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)[0][0] for label, _, _ in entries]
    w = min(canvas.shape[1], sample + max(widths, default=0) + 24)
    h = min(canvas.shape[0], row * len(entries) + 10)
    y0 = canvas.shape[0] - h
    box = canvas[y0:, :w]
    box[:] = (box.astype(np.float32) * 0.35).astype(np.uint8)  # darkened background for the text
    thick = max(2, int(round(3 * scale)))
    for i, (label, color, dashed) in enumerate(entries):
        yc = y0 + 5 + row * i + row // 2
        p0, p1 = (6, yc), (6 + sample, yc)
        if dashed:
            dashed_line(canvas, p0, p1, color, max(1, thick - 1), dash=max(3, sample // 5), gap=max(2, sample // 8))
        else:
            cv2.line(canvas, p0, p1, color, thick, cv2.LINE_AA)
        cv2.putText(canvas, label, (12 + sample, yc + int(round(8 * scale))), cv2.FONT_HERSHEY_SIMPLEX, fs,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    confidence: np.ndarray,
    path: str | Path | None = None,
    title: str | Sequence[str] | None = None,
    max_lines: int = 2000,
    line_alpha: float = 0.8,
    inliers: np.ndarray | None = None,
    legend: bool = True,
) -> np.ndarray:
    """Side-by-side picture with a line per match.

    kpts0, kpts1: [N, 2] (x, y) pixels of image0 / image1; confidence [N] (values outside [0, 1]
    are clipped). At most max_lines matches (highest confidence) are drawn. Without `inliers` each
    line is coloured by confidence (jet) and blended with line_alpha. With `inliers` [N] bool (a
    geometric check), inliers are solid green lines with endpoint dots drawn on top (line_alpha),
    outliers thin dashed red lines underneath at 3/4 of that opacity, and (legend=True) a legend in the
    bottom-left corner gives both counts over all N matches. Returns RGB uint8
    [max(H0, H1), W0 + GAP + W1, 3]; writes a PNG when path is given.
    """
    k0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    k1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    if not (len(k0) == len(k1) == len(conf)):
        raise ValueError(f"draw_matches: {len(k0)} kpts0, {len(k1)} kpts1 and {len(conf)} confidences differ")
    inl = None if inliers is None else np.asarray(inliers, dtype=bool).reshape(-1)
    if inl is not None and len(inl) != len(conf):
        raise ValueError(f"draw_matches: {len(inl)} inlier flags for {len(conf)} matches")
    canvas, off = side_by_side(image0, image1)
    order = np.argsort(conf, kind="stable")[len(conf) - min(len(conf), max_lines) :]  # low first, high on top
    thick = max(1, int(round(canvas.shape[0] / 600)))

    def ends(i):
        return (int(round(k0[i, 0])), int(round(k0[i, 1]))), (int(round(k1[i, 0])) + off, int(round(k1[i, 1])))

    if inl is None:
        lines = canvas.copy()
        for i, c in zip(order, confidence_colors(conf[order])):
            p0, p1 = ends(i)
            col = tuple(int(v) for v in c)
            cv2.line(lines, p0, p1, col, thick, cv2.LINE_AA)
            cv2.circle(lines, p0, thick + 1, col, -1, cv2.LINE_AA)
            cv2.circle(lines, p1, thick + 1, col, -1, cv2.LINE_AA)
        canvas = cv2.addWeighted(lines, line_alpha, canvas, 1.0 - line_alpha, 0.0)
    else:
        out_layer = canvas.copy()
        for i in order[~inl[order]]:
            p0, p1 = ends(i)
            dashed_line(out_layer, p0, p1, OUTLIER_RGB, 1, dash=6 * thick + 2, gap=4 * thick + 2)
        a_out = 0.75 * line_alpha
        canvas = cv2.addWeighted(out_layer, a_out, canvas, 1.0 - a_out, 0.0)
        in_layer = canvas.copy()
        for i in order[inl[order]]:
            p0, p1 = ends(i)
            cv2.line(in_layer, p0, p1, INLIER_RGB, thick + 1, cv2.LINE_AA)
            cv2.circle(in_layer, p0, thick + 2, INLIER_RGB, -1, cv2.LINE_AA)
            cv2.circle(in_layer, p1, thick + 2, INLIER_RGB, -1, cv2.LINE_AA)
        canvas = cv2.addWeighted(in_layer, line_alpha, canvas, 1.0 - line_alpha, 0.0)
        if legend:
            n, k = len(inl), int(inl.sum())
            share = f" ({100.0 * k / n:.0f}%)" if n else ""
            draw_legend(canvas, [(f"{k} inliers{share}", INLIER_RGB, False),
                                 (f"{n - k} outliers", OUTLIER_RGB, True)])
    if title:
        annotate(canvas, [title] if isinstance(title, str) else list(title))
    if path is not None:
        save_png(canvas, path)
    return canvas


def topic_colors(n: int) -> np.ndarray:
    """n distinct RGB uint8 colours [n, 3] (tab20, then hsv beyond 20)."""
    if n <= 20:
        return (matplotlib.colormaps["tab20"](np.arange(n))[:, :3] * 255).round().astype(np.uint8)
    c = matplotlib.colormaps["hsv"](np.linspace(0, 1, n, endpoint=False))[:, :3]
    return (c * 255).round().astype(np.uint8)


def paint_topics(
    image: np.ndarray, topic_map: np.ndarray, covisible_ids: Sequence[int], alpha: float = 0.55,
    stride: int = COARSE_STRIDE,
) -> np.ndarray:
    """One image with its coarse cells coloured by topic.

    topic_map [h, w] int: hard topic per 1/stride cell, cell (i, j) covering pixels
    [stride*i, stride*(i+1)) x [stride*j, stride*(j+1)); it may be smaller than image/stride
    (padding crops), uncovered pixels are greyed. Cells of a covisible topic get that topic's colour
    (index in covisible_ids) blended with alpha; the rest is shown as dimmed grey.
    """
    rgb = to_rgb_uint8(image)
    tm = np.asarray(topic_map)
    if tm.ndim != 2:
        raise ValueError(f"topic_map: expected [h, w] ints, got shape {tm.shape}")
    H, W = rgb.shape[:2]
    if tm.shape[0] * stride > H + stride - 1 or tm.shape[1] * stride > W + stride - 1:
        raise ValueError(f"topic_map {tm.shape} at stride {stride} is larger than the image {W}x{H}")
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * 0.6 + 40
    out = np.repeat(gray[..., None], 3, axis=2)
    ids = [int(t) for t in covisible_ids]
    colors = topic_colors(max(len(ids), 1)).astype(np.float32)
    # per-pixel topic from the cell map (nearest upsampling), -1 outside the map
    full = np.full((H, W), -1, dtype=np.int64)
    up = np.repeat(np.repeat(tm, stride, axis=0), stride, axis=1)[:H, :W]
    full[: up.shape[0], : up.shape[1]] = up
    base = rgb.astype(np.float32)
    for k, t in enumerate(ids):
        m = full == t
        out[m] = (1 - alpha) * base[m] + alpha * colors[k]
    return np.clip(out.round(), 0, 255).astype(np.uint8)


def stretch_topic_map(topic_map: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[h, w] cell map -> [H, W] per pixel, nearest neighbour: pixel (y, x) takes cell (y * h // H, x * w // W).

    For a map that covers a whole image of another size (e.g. cells of the resized image drawn on the original).
    """
    H, W = hw
    h, w = topic_map.shape
    return topic_map[(np.arange(H) * h) // H][:, (np.arange(W) * w) // W]


def draw_topics(
    image0: np.ndarray,
    image1: np.ndarray,
    topic_map0: np.ndarray,
    topic_map1: np.ndarray,
    covisible_ids: Sequence[int],
    path: str | Path | None = None,
    title: str | None = None,
    stride: int | None = COARSE_STRIDE,
) -> np.ndarray:
    """Both images with the cells of each covisible topic in a per-topic colour (same colour in both
    images), other cells greyed. topic_map0/1 [h, w] int: cells of `stride` pixels of the image (1/8
    by default), or with stride None cells covering the whole image, stretched to it
    (`stretch_topic_map`: a map of the resized image on the original). Returns RGB uint8."""
    if stride is None:
        topic_map0 = stretch_topic_map(np.asarray(topic_map0), np.shape(image0)[:2])
        topic_map1 = stretch_topic_map(np.asarray(topic_map1), np.shape(image1)[:2])
        stride = 1
    a = paint_topics(image0, topic_map0, covisible_ids, stride=stride)
    b = paint_topics(image1, topic_map1, covisible_ids, stride=stride)
    canvas, _ = side_by_side(a, b)
    if title:
        annotate(canvas, [title])
    if path is not None:
        save_png(canvas, path)
    return canvas


def match_grid(
    pictures: Sequence[Sequence[np.ndarray | None]],
    captions: Sequence[Sequence[str | Sequence[str] | None]] | None = None,
    cell_height: int = 300,
    path: str | Path | None = None,
) -> np.ndarray:
    """Grid of pictures: `pictures[row][col]` RGB arrays (None leaves a blank cell), each resized to
    cell_height (aspect kept) and padded to the widest cell. `captions[row][col]` (a line or a list of
    lines) are written into the resized cells. Returns RGB uint8; writes a PNG when path is given."""
    rows = [list(r) for r in pictures]
    if not rows or not any(p is not None for r in rows for p in r):
        raise ValueError("match_grid: no pictures")
    ncol = max(len(r) for r in rows)

    def fit(p):
        p = to_rgb_uint8(p)
        s = cell_height / p.shape[0]
        return cv2.resize(p, (max(1, int(round(p.shape[1] * s))), cell_height), interpolation=cv2.INTER_AREA)

    cells = [[fit(p) if p is not None else None for p in r] + [None] * (ncol - len(r)) for r in rows]
    cw = max(c.shape[1] for r in cells for c in r if c is not None)
    pad = 6
    grid = np.full((len(cells) * (cell_height + pad) + pad, ncol * (cw + pad) + pad, 3), 255, np.uint8)
    for i, r in enumerate(cells):
        for j, c in enumerate(r):
            if c is None:
                continue
            y, x = pad + i * (cell_height + pad), pad + j * (cw + pad)
            grid[y : y + cell_height, x : x + c.shape[1]] = c
            has_cap = captions is not None and i < len(captions) and j < len(captions[i])
            cap = captions[i][j] if has_cap else None
            if cap:
                sub = grid[y : y + cell_height, x : x + c.shape[1]]  # a view: text lands in the grid
                annotate(sub, [cap] if isinstance(cap, str) else list(cap))
    if path is not None:
        save_png(grid, path)
    return grid


def plot_curves(
    curves: Mapping[str, Mapping[str, tuple[Sequence[float], Sequence[float]]]],
    path: str | Path | None = None,
    title: str | None = None,
    ncols: int = 4,
) -> plt.Figure:
    """One subplot per panel (ncols per row), one line per method.

    curves: {panel title: {method: (x [T], y [T])}}, e.g. {"MMA (hpatches)": {"sift": (px, mma)},
    "corner error CDF": {...}}. Saves a PNG when path is given; returns the figure (closed when saved).
    """
    n = len(curves)
    if n == 0:
        raise ValueError("plot_curves: no panels")
    ncols = min(n, ncols)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (panel, per_method) in zip(axes.flat, curves.items()):
        for method, (x, y) in per_method.items():
            ax.plot(np.asarray(x), np.asarray(y), marker="o", ms=3, label=method)
        ax.set_title(panel, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def cumulative_curve(errors: Sequence[float], thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of pairs with error <= t for each t: the curve whose normalised area is the AUC."""
    e = np.asarray(list(errors), dtype=np.float64)
    t = np.asarray(thresholds, dtype=np.float64)
    y = np.array([np.mean(e <= x) if len(e) else 0.0 for x in t])
    return t, y
