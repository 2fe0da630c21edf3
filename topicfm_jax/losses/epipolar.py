"""Two-view geometry for the TopicFM+ fine loss, in jnp (traceable, batched, static shapes).

Every 3x3 product here is written as broadcast multiplies and sums rather than `@`/einsum: XLA then
computes it in plain float32 on every backend (a dot may run at TF32 on NVIDIA GPUs, 10 mantissa bits,
which is far too coarse for an epipolar residual of pixel coordinates in the hundreds).

- `fundamental_from_pose(K0, K1, T_0to1)`: F = K1^-T [t]_x R K0^-1 (x1^T F x0 = 0 in pixels).
- `symmetric_epipolar_sq(pts0, pts1, F)`: d(x1, F x0)^2 + d(x0, F^T x1)^2, squared point-to-epipolar-line
  distances in both images (Hartley & Zisserman's symmetric epipolar distance), in pixels^2.
- `symmetric_transfer_sq(pts0, pts1, H)`: ||x1 - H x0||^2 + ||x0 - H^-1 x1||^2, the symmetric transfer
  error of a homography (pixels^2): what a homography pair gets instead of an epipolar distance, since
  every F = [e']_x H is consistent with H there and none is unique.

Each returns (squared distance [...], defined [...] bool); where undefined (a degenerate F such as a
pure rotation's, a point at the epipole, a point on H's horizon) the distance is 0 and defined False,
with finite gradients everywhere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TINY = 1e-30  # squared line-normal lengths below this are degenerate (F is scaled to unit norm first)
_Z_MIN = 1e-12  # |third coordinate| below this: the point maps to infinity (H scaled to unit norm first)


def matmul3(a: jax.Array, b: jax.Array) -> jax.Array:
    """a [..., n, k] @ b [..., k, m] by broadcast multiply-sum (plain float32 on every backend)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def matvec3(m: jax.Array, v: jax.Array) -> jax.Array:
    """m [..., n, k] @ v [..., k] -> [..., n] by broadcast multiply-sum."""
    return (m * v[..., None, :]).sum(-1)


def adjugate3(m: jax.Array) -> jax.Array:
    """Adjugate of m [..., 3, 3] (= det(m) m^-1): the inverse up to scale, without a division."""
    c = lambda r0, r1, c0, c1: m[..., r0, c0] * m[..., r1, c1] - m[..., r0, c1] * m[..., r1, c0]  # noqa: E731
    cof = jnp.stack([
        jnp.stack([c(1, 2, 1, 2), -c(1, 2, 0, 2), c(1, 2, 0, 1)], -1),
        jnp.stack([-c(0, 2, 1, 2), c(0, 2, 0, 2), -c(0, 2, 0, 1)], -1),
        jnp.stack([c(0, 1, 1, 2), -c(0, 1, 0, 2), c(0, 1, 0, 1)], -1),
    ], -2)  # cof[i, j] = (-1)^(i+j) minor(i, j)
    return jnp.swapaxes(cof, -1, -2)


def skew(t: jax.Array) -> jax.Array:
    """[t]_x of t [..., 3] -> [..., 3, 3]."""
    x, y, z = t[..., 0], t[..., 1], t[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def _unit(m: jax.Array) -> jax.Array:
    """m [..., 3, 3] / its Frobenius norm (0 stays 0): the distances below do not depend on the scale."""
    n = jnp.sqrt((m * m).sum((-1, -2), keepdims=True))
    return m / jnp.where(n > 0, n, 1.0)


def fundamental_from_pose(K0: jax.Array, K1: jax.Array, T_0to1: jax.Array) -> jax.Array:
    """F [..., 3, 3] = K1^-T [t]_x R K0^-1 (up to scale) from K0, K1 [..., 3, 3] and T_0to1 [..., 4, 4]
    (X1 = R X0 + t), so that x1^T F x0 = 0 for corresponding pixels. K^-1 is taken as adj(K) (K^-1 up to
    the scale det K), which leaves the epipolar geometry unchanged; F is returned at unit Frobenius norm."""
    K0, K1, T = (jnp.asarray(a, jnp.float32) for a in (K0, K1, T_0to1))
    E = matmul3(skew(T[..., :3, 3]), T[..., :3, :3])
    return _unit(matmul3(matmul3(jnp.swapaxes(adjugate3(K1), -1, -2), E), adjugate3(K0)))


def _homogeneous(p: jax.Array) -> jax.Array:
    return jnp.concatenate([p, jnp.ones_like(p[..., :1])], -1)


def symmetric_epipolar_sq(pts0: jax.Array, pts1: jax.Array, F: jax.Array):
    """pts0, pts1 [..., N, 2] pixels, F [..., 3, 3] -> (d0^2 + d1^2 [..., N] pixels^2, defined [..., N]).

    d1 = |x1^T F x0| / ||(F x0)_{1,2}|| is x1's distance to its epipolar line F x0 in image1, d0 the
    same for x0 and F^T x1 in image0. Undefined (0, False) where a line is degenerate: F = 0 (no
    translation), or a point at its image's epipole.
    """
    F = _unit(jnp.asarray(F, jnp.float32))[..., None, :, :]  # [..., 1, 3, 3] against the N points
    x0, x1 = _homogeneous(jnp.asarray(pts0, jnp.float32)), _homogeneous(jnp.asarray(pts1, jnp.float32))
    l1 = matvec3(F, x0)  # epipolar lines in image1
    l0 = matvec3(jnp.swapaxes(F, -1, -2), x1)  # in image0
    r = (x1 * l1).sum(-1)
    n1, n0 = l1[..., 0] ** 2 + l1[..., 1] ** 2, l0[..., 0] ** 2 + l0[..., 1] ** 2
    ok = (n1 > _TINY) & (n0 > _TINY)
    d = r * r * (1.0 / jnp.where(ok, n1, 1.0) + 1.0 / jnp.where(ok, n0, 1.0))
    return jnp.where(ok, d, 0.0), ok


def _transfer(H: jax.Array, x: jax.Array):
    """H [..., 1, 3, 3] applied to homogeneous x [..., N, 3] -> (pixels [..., N, 2], finite [..., N])."""
    p = matvec3(H, x)
    z = p[..., 2]
    ok = jnp.abs(z) > _Z_MIN
    return p[..., :2] / jnp.where(ok, z, 1.0)[..., None], ok


def symmetric_transfer_sq(pts0: jax.Array, pts1: jax.Array, H: jax.Array):
    """pts0, pts1 [..., N, 2] pixels, H [..., 3, 3] (image0 -> image1) -> (||x1 - H x0||^2 + ||x0 - H^-1 x1||^2
    [..., N] pixels^2, defined [..., N]). H^-1 is taken as adj(H) (the inverse up to scale, the same map).
    Undefined (0, False) where a point maps to infinity."""
    H = _unit(jnp.asarray(H, jnp.float32))
    Hinv = _unit(adjugate3(H))
    p0, p1 = jnp.asarray(pts0, jnp.float32), jnp.asarray(pts1, jnp.float32)
    w0, ok0 = _transfer(H[..., None, :, :], _homogeneous(p0))
    w1, ok1 = _transfer(Hinv[..., None, :, :], _homogeneous(p1))
    ok = ok0 & ok1
    d = ((p1 - w0) ** 2).sum(-1) + ((p0 - w1) ** 2).sum(-1)
    return jnp.where(ok, d, 0.0), ok
