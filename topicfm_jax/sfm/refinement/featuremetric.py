"""Featuremetric alignment of points in one dense map: the numerical core of track refinement.

Each point p (x, y in map pixels) moves to minimise ||F(p) - f||^2, F the map sampled bilinearly and
L2-normalised, f the point's (normalised) target feature, within a disk of radius `bound` around its
start. Points are independent, so one image's points are solved together: Levenberg-Marquardt on each
point's 2 unknowns (jacobians by autodiff), all points vmapped, a fixed number of iterations (static
shapes: the points padded to a bucket size, a validity mask).

Maps are NHWC without the batch: [h, w, C]. `patch_map` turns an image [h, w] into such a map (the
intensities of a small grid around each pixel, so that F(p) is the patch at p).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

EPS = 1e-8


def bilinear(fmap: jax.Array, xy: jax.Array) -> jax.Array:
    """fmap [h, w, C], xy [..., 2] (x, y; clamped into the map) -> [..., C] bilinear samples."""
    h, w = fmap.shape[0], fmap.shape[1]
    x = jnp.clip(xy[..., 0], 0.0, w - 1.0)
    y = jnp.clip(xy[..., 1], 0.0, h - 1.0)
    x0 = jnp.clip(jnp.floor(x), 0, w - 2).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, h - 2).astype(jnp.int32)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    f00, f01 = fmap[y0, x0], fmap[y0, x0 + 1]
    f10, f11 = fmap[y0 + 1, x0], fmap[y0 + 1, x0 + 1]
    top = f00 + ax * (f01 - f00)
    bottom = f10 + ax * (f11 - f10)
    return (top + ay * (bottom - top)).astype(jnp.float32)


def normalized(f: jax.Array) -> jax.Array:
    """f [..., C] / ||f|| (zero stays zero; smooth there too, so that jacobians at a zero feature, such as a
    black or padded part of an image, are finite)."""
    return f * jax.lax.rsqrt(jnp.sum(f * f, axis=-1, keepdims=True) + EPS * EPS)


def sample(fmap: jax.Array, xy: jax.Array) -> jax.Array:
    """Normalised features of fmap [h, w, C] at xy [..., 2] -> [..., C]."""
    return normalized(bilinear(fmap, xy))


_sample_jit = jax.jit(sample)


def sample_points(fmap: jax.Array, xy: np.ndarray) -> np.ndarray:
    """`sample` at host points xy [n, 2] -> host [n, C], in `chunks`."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    out = [np.asarray(_sample_jit(fmap, jnp.asarray(c)))[:k] for c, k in chunks(xy)]
    return np.concatenate(out) if out else np.zeros((0, fmap.shape[-1]), np.float32)


def _project(xy: jax.Array, start: jax.Array, bound: float) -> jax.Array:
    """xy moved back onto the disk of radius `bound` around `start` (per point)."""
    d = xy - start
    n = jnp.linalg.norm(d, axis=-1, keepdims=True)
    return start + d * jnp.minimum(1.0, bound / jnp.maximum(n, EPS))


def _normal_matrix(J: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """J [N, C, 2] -> the entries (a, b, d) of J^T J = [[a, b], [b, d]], each [N]."""
    return jnp.sum(J[..., 0] ** 2, -1), jnp.sum(J[..., 0] * J[..., 1], -1), jnp.sum(J[..., 1] ** 2, -1)


@functools.partial(jax.jit, static_argnames=("iterations",))
def align(fmap: jax.Array, start: jax.Array, target: jax.Array, valid: jax.Array, bound: float,
          iterations: int = 15) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Move each point to its target feature (see the module doc).

    fmap [h, w, C]; start [N, 2] (x, y) map pixels; target [N, C] normalised; valid [N] bool (invalid
    points stay where they are); bound: the largest move, map pixels. -> (xy [N, 2], cost at the start
    [N], cost at the end [N], sigma [N]); cost = ||F(p) - f||^2 in [0, 4]; sigma the standard error of
    the end position along its worst direction (map pixels), from the Gauss-Newton covariance
    (cost / (C - 2)) (J^T J)^-1: large where the map is flat around the point or the fit is poor.
    """

    def residual(p, f):
        return sample(fmap, p) - f

    jac = jax.vmap(jax.jacfwd(residual))
    res = jax.vmap(residual)

    def cost_of(p):
        r = res(p, target)
        return jnp.sum(r * r, -1)

    def step(_, state):
        p, lam, cost = state
        r, J = res(p, target), jac(p, target)  # [N, C], [N, C, 2]
        a, b, d = _normal_matrix(J)
        g = jnp.einsum("nci,nc->ni", J, r)
        a, d = a * (1 + lam) + EPS, d * (1 + lam) + EPS
        det = a * d - b * b
        dx = -(d * g[:, 0] - b * g[:, 1]) / det
        dy = -(a * g[:, 1] - b * g[:, 0]) / det
        cand = _project(p + jnp.stack([dx, dy], -1), start, bound)
        c_new = cost_of(cand)
        better = (c_new < cost) & valid
        p = jnp.where(better[:, None], cand, p)
        cost = jnp.where(better, c_new, cost)
        lam = jnp.where(better, lam * 0.1, lam * 10.0)
        return p, jnp.clip(lam, 1e-6, 1e6), cost

    c0 = cost_of(start)
    p, _, c1 = jax.lax.fori_loop(0, iterations, step, (start, jnp.full(start.shape[:1], 1e-2), c0))
    a, b, d = _normal_matrix(jac(p, target))
    lam_min = 0.5 * (a + d) - jnp.sqrt(0.25 * (a - d) ** 2 + b * b)
    sigma = jnp.sqrt(c1 / max(target.shape[-1] - 2, 1) / jnp.maximum(lam_min, EPS))
    return p, c0, c1, jnp.where(jnp.isfinite(sigma), sigma, jnp.inf)  # no curvature known: as uncertain as can be


def patch_map(image: np.ndarray, radius: int = 2, spacing: int = 1) -> np.ndarray:
    """A gray image [h, w] -> [h, w, (2 radius + 1)^2]: per pixel the intensities of the grid of
    `spacing`-px steps around it (edge pixels repeated), each patch minus its mean (so that the
    normalised feature is the patch's zero-mean NCC vector)."""
    g = np.asarray(image, np.float32)
    pad = radius * spacing
    gp = np.pad(g, pad, mode="edge")
    h, w = g.shape
    taps = [gp[pad + dy * spacing: pad + dy * spacing + h, pad + dx * spacing: pad + dx * spacing + w]
            for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]
    m = np.stack(taps, -1)
    return m - m.mean(-1, keepdims=True)


CHUNK = 8192  # points per call of the jitted functions, at most
SMALLEST = 1024  # the smallest padded chunk


def chunks(*arrays: np.ndarray):
    """Yield ((each array's rows lo:lo + CHUNK, zero-padded to a power of two of SMALLEST to CHUNK rows),
    number of real rows) over the rows the arrays share: a few programs per map shape, whatever the count."""
    n = len(arrays[0])
    for lo in range(0, n, CHUNK):
        k = min(CHUNK, n - lo)
        size = min(CHUNK, max(SMALLEST, 1 << (k - 1).bit_length()))
        padded = []
        for a in arrays:
            p = np.zeros((size, *a.shape[1:]), a.dtype)
            p[:k] = a[lo:lo + k]
            padded.append(p)
        yield (*padded, k) if len(arrays) > 1 else (padded[0], k)


__all__ = ["bilinear", "normalized", "sample", "sample_points", "align", "patch_map", "CHUNK", "SMALLEST", "chunks"]
