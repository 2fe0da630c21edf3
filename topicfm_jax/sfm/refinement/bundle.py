"""Bundle adjustment in JAX, weighted and robust: poses, 3D points and intrinsics of a COLMAP model refined
under a per-observation cost, with each observation's own weight instead of a yes/no.

The problem (`Problem`, host arrays): cameras of one COLMAP model type (their parameters; focal lengths and
extra parameters free, principal points fixed, as COLMAP's bundle adjustment), image poses (world to camera:
R, t), 3D points, and observations (image, point, position in COLMAP's pixel convention, weight). The cost of
an observation is `loss(weight * ||r||^2)`, r the reprojection error in pixels (`geometric_residual`) or any
residual of the same arguments; `loss` is the identity, Huber's or Cauchy's (scale `loss_scale`).

The solver: Levenberg-Marquardt on the Schur complement of the points (each point's 3x3 block eliminated),
the reduced camera system solved matrix-free by conjugate gradients with a block-Jacobi preconditioner, so
that memory and time grow with the observations, not with the square of the images. The jacobians are
`jax.jacfwd`'s of one observation's residual, vmapped; every step is jitted over padded arrays (bucketed
sizes). The first image's pose is held fixed (the scale is left to the damping): the gauge of a model from
scratch, whose pose accuracy is measured up to a similarity anyway. `fixed_poses` holds every pose (a model
with known poses: only its points, and with `refine_intrinsics=False` nothing else).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

LOSSES = ("l2", "huber", "cauchy")
POSE = 6  # rotation (axis-angle, applied on the left) and translation


@dataclasses.dataclass(frozen=True)
class BundleOptions:
    """loss ("l2", "huber", "cauchy") on the weighted squared residual, with scale `loss_scale` (in the
    residual's units: pixels for the reprojection error at weight 1); iterations of Levenberg-Marquardt;
    refine_intrinsics (focal lengths and extra parameters; principal points stay); fixed_poses (every pose
    held); cg_iterations and cg_tolerance of the reduced camera system."""

    loss: str = "cauchy"
    loss_scale: float = 1.0
    iterations: int = 40
    refine_intrinsics: bool = True
    fixed_poses: bool = False
    cg_iterations: int = 200
    cg_tolerance: float = 1e-8

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if not self.loss_scale > 0:
            raise ValueError(f"loss_scale must be > 0, got {self.loss_scale}")


# ----------------------------------------------------------------------------- camera models (COLMAP's)

# model name -> (parameter count, indices of the focal lengths, of the principal point, of the extra parameters)
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (3, (0,), (1, 2), ()),
    "PINHOLE": (4, (0, 1), (2, 3), ()),
    "SIMPLE_RADIAL": (4, (0,), (1, 2), (3,)),
    "RADIAL": (5, (0,), (1, 2), (3, 4)),
    "OPENCV": (8, (0, 1), (2, 3), (4, 5, 6, 7)),
}


def distort(model: str, params: jax.Array, x: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normalised image coordinates (x, y) with the model's distortion (COLMAP's formulas)."""
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return x, y
    r2 = x * x + y * y
    if model == "SIMPLE_RADIAL":
        d = params[3] * r2
        return x + x * d, y + y * d
    if model == "RADIAL":
        d = params[3] * r2 + params[4] * r2 * r2
        return x + x * d, y + y * d
    k1, k2, p1, p2 = params[4], params[5], params[6], params[7]  # OPENCV
    d = k1 * r2 + k2 * r2 * r2
    dx = x * d + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * d + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return x + dx, y + dy


def project(model: str, params: jax.Array, X_cam: jax.Array) -> jax.Array:
    """Pixel (COLMAP's convention) of a point in camera coordinates [3] through a camera of `model`."""
    _, focal, pp, _ = CAMERA_MODELS[model]
    z = X_cam[2]
    x, y = distort(model, params, X_cam[0] / z, X_cam[1] / z)
    fx = params[focal[0]]
    fy = params[focal[-1]]
    return jnp.stack([fx * x + params[pp[0]], fy * y + params[pp[1]]])


def rotation_update(w: jax.Array) -> jax.Array:
    """exp([w]_x) [3, 3] (Rodrigues), smooth at w = 0 (the jacobians are taken there)."""
    theta2 = jnp.sum(w * w)
    K = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], w.dtype)
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2))
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


# ----------------------------------------------------------------------------- the problem


@dataclasses.dataclass
class Problem:
    """cam_params [K, M] (every camera of `model`), image_camera [N], R [N, 3, 3], t [N, 3] (world to camera),
    X [P, 3]; observations: obs_image [O], obs_point [O], obs_xy [O, 2] (COLMAP's pixels), obs_weight [O]."""

    model: str
    cam_params: np.ndarray
    image_camera: np.ndarray
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    obs_image: np.ndarray
    obs_point: np.ndarray
    obs_xy: np.ndarray
    obs_weight: np.ndarray

    @property
    def num_images(self) -> int:
        return len(self.R)

    @property
    def num_observations(self) -> int:
        return len(self.obs_image)


def free_intrinsics(model: str) -> tuple[int, ...]:
    """The parameters a bundle adjustment refines: focal lengths and extra parameters (not the principal point)."""
    _, focal, _, extra = CAMERA_MODELS[model]
    return tuple(focal) + tuple(extra)


def geometric_residual(model: str, params, R, t, X, xy):
    """The reprojection error [2] (pixels) of one observation."""
    return project(model, params, R @ X + t) - xy


def _bucket(n: int, smallest: int = 1024) -> int:
    return max(smallest, 1 << max(0, (n - 1)).bit_length())


@functools.partial(jax.jit, static_argnames=("model", "free", "loss"))
def _linearize(model, free, loss, loss_scale, cam_params, cam_of, R, t, X, img, pt, xy, weight, valid):
    """Per observation (padded, `valid`): the robust cost and the blocks of the normal equations, jacobians at
    zero update: A_cc [O, 6 + m, 6 + m], A_cp [O, 6 + m, 3], A_pp [O, 3, 3], b_c [O, 6 + m], b_p [O, 3]."""
    free = jnp.asarray(free, jnp.int32)

    def residual(dw, dt, dk, dX, o_params, o_R, o_t, o_X, o_xy):
        params = o_params.at[free].add(dk)
        return geometric_residual(model, params, rotation_update(dw) @ o_R, o_t + dt, o_X + dX, o_xy)

    o_params, o_R, o_t, o_X = cam_params[cam_of[img]], R[img], t[img], X[pt]
    zeros = (jnp.zeros((len(img), 3)), jnp.zeros((len(img), 3)), jnp.zeros((len(img), len(free))),
             jnp.zeros((len(img), 3)))
    args = (*zeros, o_params, o_R, o_t, o_X, xy)
    r = jax.vmap(residual)(*args)
    Jw, Jt, Jk, JX = jax.vmap(jax.jacfwd(residual, argnums=(0, 1, 2, 3)))(*args)
    Jc = jnp.concatenate([Jw, Jt, Jk], -1)  # [O, d, 6 + m]
    s = weight * jnp.sum(r * r, -1)
    cost, rho1 = robust(loss, s, loss_scale)
    w = jnp.where(valid, weight * rho1, 0.0)[:, None, None]
    A_cc = jnp.einsum("odi,odj->oij", Jc, Jc * w)
    A_cp = jnp.einsum("odi,odj->oij", Jc, JX * w)
    A_pp = jnp.einsum("odi,odj->oij", JX, JX * w)
    b_c = jnp.einsum("odi,od->oi", Jc * w, r)
    b_p = jnp.einsum("odi,od->oi", JX * w, r)
    return jnp.sum(jnp.where(valid, cost, 0.0)), A_cc, A_cp, A_pp, b_c, b_p


def robust(loss: str, s: jax.Array, c: float) -> tuple[jax.Array, jax.Array]:
    """(rho(s), rho'(s)) of the squared residual s [O] for the loss with scale c."""
    c2 = c * c
    if loss == "l2":
        return s, jnp.ones_like(s)
    if loss == "huber":
        big = s > c2
        root = jnp.sqrt(jnp.maximum(s, 1e-30))
        return jnp.where(big, 2 * c * root - c2, s), jnp.where(big, c / root, 1.0)
    return c2 * jnp.log1p(s / c2), 1.0 / (1.0 + s / c2)  # cauchy


@functools.partial(jax.jit, static_argnames=("model", "free", "loss"))
def _cost(model, free, loss, loss_scale, cam_params, cam_of, R, t, X, img, pt, xy, weight, valid):
    r = jax.vmap(lambda p, Ri, ti, Xi, x: geometric_residual(model, p, Ri, ti, Xi, x))(
        cam_params[cam_of[img]], R[img], t[img], X[pt], xy)
    cost, _ = robust(loss, weight * jnp.sum(r * r, -1), loss_scale)
    return jnp.sum(jnp.where(valid, cost, 0.0))


@dataclasses.dataclass(frozen=True)
class Segments:
    """Sums over the observations of each image, camera or point without a scatter (XLA:CPU's scatter-add is
    slow): the observations in an order that makes each group contiguous (`order` [O]), and each group's
    first and last + 1 position in it (`starts`, `ends` [G]); a group's sum is a difference of cumulative sums."""

    order: jax.Array
    starts: jax.Array
    ends: jax.Array

    @staticmethod
    def of(groups: np.ndarray, n_groups: int) -> Segments:
        order = np.argsort(groups, kind="stable")
        bounds = np.searchsorted(groups[order], np.arange(n_groups + 1))
        return Segments(jnp.asarray(order, jnp.int32), jnp.asarray(bounds[:-1], jnp.int32),
                        jnp.asarray(bounds[1:], jnp.int32))

    def sum(self, values: jax.Array) -> jax.Array:
        """values [O, ...] -> [G, ...]: the sum over each group's observations."""
        c = jnp.cumsum(values[self.order], axis=0)
        c = jnp.concatenate([jnp.zeros_like(c[:1]), c], 0)
        return c[self.ends] - c[self.starts]


jax.tree_util.register_dataclass(Segments, data_fields=["order", "starts", "ends"], meta_fields=[])


def _to_cams(val, by_image: Segments, by_camera: Segments):
    """Per-observation camera rows [O, 6 + m] summed into the camera vector [6 N + m K]."""
    return jnp.concatenate([by_image.sum(val[:, :POSE]).ravel(), by_camera.sum(val[:, POSE:]).ravel()])


@functools.partial(jax.jit, static_argnames=("n_images", "n_cameras", "m", "cg_iterations"))
def _solve(A_cc, A_cp, A_pp, b_c, b_p, img, cam, pt, by_image, by_camera, by_point, lam, held, n_images, n_cameras, m,
           cg_iterations, cg_tolerance):
    """One damped Gauss-Newton step: the points eliminated (Schur), the reduced camera system by preconditioned
    conjugate gradients. img, cam, pt [O]: each observation's image, camera and point; by_image, by_camera, by_point:
    the `Segments` of the observations; held [6 N + m K] bool: camera parameters held fixed. -> (camera step
    [6 N + m K], point steps [P, 3])."""
    keep = (~held).astype(A_cc.dtype)

    def gather(v):  # camera vector -> [O, 6 + m]
        poses = v[: POSE * n_images].reshape(n_images, POSE)[img]
        intr = v[POSE * n_images:].reshape(n_cameras, m)[cam]
        return jnp.concatenate([poses, intr], 1)

    def scatter(val):  # [O, 6 + m] -> camera vector
        return _to_cams(val, by_image, by_camera)

    V = by_point.sum(A_pp)
    V = V + lam * jnp.eye(3) * jnp.diagonal(V, axis1=1, axis2=2)[:, :, None] + 1e-9 * jnp.eye(3)
    Vinv = jnp.linalg.inv(V)
    g_p = by_point.sum(b_p)
    damp = lam * scatter(jnp.diagonal(A_cc, axis1=1, axis2=2)) + 1e-9

    def U_times(v):  # the cameras' own block, damped, held parameters removed
        return (scatter(jnp.einsum("oij,oj->oi", A_cc, gather(v * keep))) + damp * v) * keep

    def W_times(y):  # per point [P, 3] -> camera vector
        return scatter(jnp.einsum("oij,oj->oi", A_cp, y[pt])) * keep

    def Wt_times(v):  # camera vector -> [P, 3]
        return by_point.sum(jnp.einsum("oji,oj->oi", A_cp, gather(v * keep)))

    def S_times(v):
        return U_times(v) - W_times(jnp.einsum("pij,pj->pi", Vinv, Wt_times(v))) + (1 - keep) * v

    rhs = -(scatter(b_c) - W_times(jnp.einsum("pij,pj->pi", Vinv, g_p))) * keep
    # Jacobi preconditioner: the diagonal of S (each observation's own camera block)
    Y = jnp.einsum("oij,ojk->oik", A_cp, Vinv[pt])  # [O, 6 + m, 3]
    own = jnp.diagonal(A_cc, axis1=1, axis2=2) - jnp.einsum("oik,oik->oi", Y, A_cp)
    pre = jnp.where(held, 1.0, 1.0 / jnp.maximum(scatter(own) + damp, 1e-12))
    dc, _ = jax.scipy.sparse.linalg.cg(S_times, rhs, tol=cg_tolerance, maxiter=cg_iterations, M=lambda v: pre * v)
    dc = dc * keep
    dp = -jnp.einsum("pij,pj->pi", Vinv, g_p + Wt_times(dc))
    return dc, dp


DENSE_MAX_CAMERA_PARAMS = 1200  # up to this many camera parameters the reduced system is built and solved dense
POINT_CHUNK = 4096  # points per product of the dense Schur complement


@functools.partial(jax.jit, static_argnames=("n_images", "n_cameras", "m"))
def _solve_dense(A_cc, A_cp, A_pp, b_c, b_p, img, table, by_slot, image_camera, by_image, by_camera, by_point, lam,
                 held, n_images, n_cameras, m):
    """The same step as `_solve`, the reduced camera system built dense and solved by Cholesky: for scenes of
    few images (at most DENSE_MAX_CAMERA_PARAMS camera parameters), where it is much faster than conjugate
    gradients. img [O]: each observation's image; table [P, N]: the slot of point p in image i (-1: none), a slot
    holding the observations of one point in one image (`by_slot`: their Segments; COLMAP lets a track see an
    image twice); image_camera [N]."""
    N, K = n_images, n_cameras
    nc = POSE * N + m * K
    P = table.shape[0]
    V = by_point.sum(A_pp)
    V = V + lam * jnp.eye(3) * jnp.diagonal(V, axis1=1, axis2=2)[:, :, None] + 1e-9 * jnp.eye(3)
    Vinv = jnp.linalg.inv(V)
    g_p = by_point.sum(b_p)
    # U: pose blocks per image, pose-intrinsics per image, intrinsics per camera
    Ui = by_image.sum(A_cc)  # [N, 6 + m, 6 + m]
    cam_onehot = jax.nn.one_hot(image_camera, K, dtype=A_cc.dtype)  # [N, K]
    U = jnp.zeros((nc, nc), A_cc.dtype)
    pose_rows = (POSE * jnp.arange(N))[:, None] + jnp.arange(POSE)  # [N, 6]
    intr_rows = (POSE * N + m * image_camera)[:, None] + jnp.arange(m)  # [N, m]
    U = U.at[pose_rows[:, :, None], pose_rows[:, None, :]].add(Ui[:, :POSE, :POSE])
    if m:
        U = U.at[pose_rows[:, :, None], intr_rows[:, None, :]].add(Ui[:, :POSE, POSE:])
        U = U.at[intr_rows[:, :, None], pose_rows[:, None, :]].add(Ui[:, POSE:, :POSE])
        U = U.at[intr_rows[:, :, None], intr_rows[:, None, :]].add(Ui[:, POSE:, POSE:])
    g_c = _to_cams(b_c, by_image, by_camera)

    A_slot = by_slot.sum(A_cp)  # [slots, 6 + m, 3]

    def point_rows(chunk):  # [Pc, nc, 3]: B_p, each point's rows of W, dense
        obs = table[chunk]  # [Pc, N]
        blk = jnp.where((obs >= 0)[:, :, None, None], A_slot[jnp.maximum(obs, 0)], 0.0)  # [Pc, N, 6 + m, 3]
        pose = blk[:, :, :POSE].reshape(len(chunk), POSE * N, 3)
        intr = jnp.einsum("pnij,nk->pkij", blk[:, :, POSE:], cam_onehot).reshape(len(chunk), m * K, 3)
        return jnp.concatenate([pose, intr], 1)

    n_chunks = -(-P // POINT_CHUNK)

    def body(k, acc):
        S, r = acc
        chunk = jnp.minimum(k * POINT_CHUNK + jnp.arange(POINT_CHUNK), P - 1)
        real = (k * POINT_CHUNK + jnp.arange(POINT_CHUNK)) < P
        B = point_rows(chunk) * real[:, None, None]
        BV = jnp.einsum("pai,pij->paj", B, Vinv[chunk])
        return S + jnp.einsum("paj,pbj->ab", BV, B), r + jnp.einsum("paj,pj->a", BV, g_p[chunk] * real[:, None])

    WVW, WVg = jax.lax.fori_loop(0, n_chunks, body, (jnp.zeros((nc, nc), A_cc.dtype), jnp.zeros(nc, A_cc.dtype)))
    S = U - WVW
    S = S + jnp.diag(lam * jnp.diagonal(U) + 1e-9)
    keep = ~held
    S = jnp.where(keep[:, None] & keep[None, :], S, 0.0) + jnp.diag(jnp.where(keep, 0.0, 1.0))
    rhs = jnp.where(keep, -(g_c - WVg), 0.0)
    dc = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S), rhs)
    dc = jnp.where(keep, dc, 0.0)
    # back-substitution: dp_j = -Vinv_j (g_j + B_j^T dc)
    obs_dc = jnp.concatenate([dc[: POSE * N].reshape(N, POSE), dc[POSE * N:].reshape(K, m)[image_camera]], 1)
    contrib = jnp.einsum("oji,oj->oi", A_cp, obs_dc[img])
    dp = -jnp.einsum("pij,pj->pi", Vinv, g_p + by_point.sum(contrib))
    return dc, dp


def _apply(model, free, cam_params, R, t, X, dc, dp, n_images):
    """The state after the step (dc over [poses 6 N | free intrinsics m K], dp [P, 3])."""
    poses = dc[: POSE * n_images].reshape(n_images, POSE)
    dk = dc[POSE * n_images:].reshape(len(cam_params), len(free))
    Rn = jnp.einsum("nij,njk->nik", jax.vmap(rotation_update)(poses[:, :3]), R)
    params = cam_params.at[:, jnp.asarray(free, jnp.int32)].add(dk)
    return params, Rn, t + poses[:, 3:], X + dp


_apply_jit = jax.jit(_apply, static_argnames=("model", "free", "n_images"))


@dataclasses.dataclass
class BundleSummary:
    """initial and final cost, iterations run and steps accepted, seconds, observations."""

    initial_cost: float
    final_cost: float
    iterations: int
    accepted: int
    seconds: float
    observations: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def bundle_adjust(problem: Problem, opts: BundleOptions = BundleOptions()) -> tuple[Problem, BundleSummary]:
    """Levenberg-Marquardt on `problem` (see the module doc), in float64 -> (the refined problem, its summary)."""
    with jax.enable_x64(True):
        return _bundle_adjust(problem, opts)


def _bundle_adjust(problem: Problem, opts: BundleOptions) -> tuple[Problem, BundleSummary]:
    t0 = time.perf_counter()
    model = problem.model
    free = free_intrinsics(model) if opts.refine_intrinsics else ()
    N, K, P, O = problem.num_images, len(problem.cam_params), len(problem.X), problem.num_observations
    nP = _bucket(P)
    nO = _bucket(O)

    def pad(a, n, fill=0):
        out = np.full((n, *a.shape[1:]), fill, a.dtype)
        out[: len(a)] = a
        return out

    img = jnp.asarray(pad(problem.obs_image.astype(np.int32), nO))
    pt = jnp.asarray(pad(problem.obs_point.astype(np.int32), nO, P if nP > P else 0))
    xy = jnp.asarray(pad(problem.obs_xy.astype(np.float64), nO))
    weight = jnp.asarray(pad(problem.obs_weight.astype(np.float64), nO))
    valid = jnp.asarray(np.arange(nO) < O)
    cam_of = jnp.asarray(problem.image_camera.astype(np.int32))
    m = len(free)
    n_cam_params = POSE * N + m * K
    img_np = pad(problem.obs_image.astype(np.int32), nO)
    cam_np = problem.image_camera.astype(np.int32)[img_np]
    pt_np = pad(problem.obs_point.astype(np.int32), nO, P if nP > P else 0)
    cam = jnp.asarray(cam_np)
    segments = (Segments.of(img_np, N), Segments.of(cam_np, K), Segments.of(pt_np, nP))
    table = by_slot = None
    if n_cam_params <= DENSE_MAX_CAMERA_PARAMS:  # slots: the observations of one point in one image
        key = pt_np.astype(np.int64) * N + img_np
        uniq, slot = np.unique(key, return_inverse=True)
        tab = np.full((nP, N), -1, np.int32)
        tab[uniq // N, uniq % N] = np.arange(len(uniq), dtype=np.int32)
        table, by_slot = jnp.asarray(tab), Segments.of(slot.astype(np.int64), len(uniq))
    image_camera = jnp.asarray(problem.image_camera.astype(np.int32))
    held = np.zeros(n_cam_params, bool)
    held[:POSE] = True  # the gauge: the first image's pose
    if opts.fixed_poses:
        held[: POSE * N] = True
    held = jnp.asarray(held)
    state = (jnp.asarray(problem.cam_params, jnp.float64), jnp.asarray(problem.R, jnp.float64),
             jnp.asarray(problem.t, jnp.float64), jnp.asarray(pad(problem.X.astype(np.float64), nP)))
    static = dict(model=model, free=free, loss=opts.loss)

    def cost_of(s):
        return float(_cost(**static, loss_scale=opts.loss_scale, cam_params=s[0], cam_of=cam_of, R=s[1], t=s[2],
                           X=s[3], img=img, pt=pt, xy=xy, weight=weight, valid=valid))

    cost = initial = cost_of(state)
    lam, accepted, it = 1e-4, 0, 0
    while it < opts.iterations:
        it += 1
        _, A_cc, A_cp, A_pp, b_c, b_p = _linearize(**static, loss_scale=opts.loss_scale, cam_params=state[0],
                                                   cam_of=cam_of, R=state[1], t=state[2], X=state[3], img=img,
                                                   pt=pt, xy=xy, weight=weight, valid=valid)
        if table is not None:
            dc, dp = _solve_dense(A_cc, A_cp, A_pp, b_c, b_p, img, table, by_slot, image_camera, *segments, lam, held,
                                  N, K, m)
        else:
            dc, dp = _solve(A_cc, A_cp, A_pp, b_c, b_p, img, cam, pt, *segments, lam, held, N, K, m,
                            opts.cg_iterations, opts.cg_tolerance)
        cand = _apply_jit(model, free, *state, dc, dp, N)
        new = cost_of(cand)
        if np.isfinite(new) and new < cost:
            rel = (cost - new) / max(cost, 1e-30)
            state, cost, lam, accepted = cand, new, max(lam / 10, 1e-10), accepted + 1
            if rel < 1e-6:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    cam_params, R, t, X = (np.asarray(a, np.float64) for a in state)
    out = dataclasses.replace(problem, cam_params=cam_params, R=R, t=t, X=X[:P])
    return out, BundleSummary(initial, cost, it, accepted, time.perf_counter() - t0, O)


# ----------------------------------------------------------------------------- pycolmap models


@dataclasses.dataclass
class ModelIds:
    """Which pycolmap ids the rows of a `Problem` are: camera_ids [K], image_ids [N], point3D_ids [P], and each
    observation's (image id, point2D index) [O, 2]."""

    camera_ids: list[int]
    image_ids: list[int]
    point3D_ids: np.ndarray
    observations: np.ndarray


def problem_from_model(model, weights: dict[tuple[int, int], float] | None = None) -> tuple[Problem, ModelIds]:
    """The registered images, their cameras, the 3D points and every observation of a pycolmap model (weights
    by (image id, point2D index); 1 where not given). All cameras must be of one model type."""
    images = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.image_id)
    cam_ids = sorted({im.camera_id for im in images})
    kinds = {model.cameras[c].model.name for c in cam_ids}
    if len(kinds) != 1 or next(iter(kinds)) not in CAMERA_MODELS:
        raise ValueError(f"the bundle adjustment takes one camera model of {sorted(CAMERA_MODELS)}; the model has "
                         f"{sorted(kinds)}")
    kind = next(iter(kinds))
    cam_row = {c: k for k, c in enumerate(cam_ids)}
    img_row = {im.image_id: k for k, im in enumerate(images)}
    pids = np.asarray(sorted(model.point3D_ids()), np.int64)
    X = np.array([model.points3D[int(p)].xyz for p in pids], np.float64).reshape(-1, 3)
    oi, op, oxy, ow, ids = [], [], [], [], []
    for k, pid in enumerate(pids):
        for e in model.points3D[int(pid)].track.elements:
            if e.image_id not in img_row:
                continue
            oi.append(img_row[e.image_id])
            op.append(k)
            oxy.append(model.images[e.image_id].points2D[e.point2D_idx].xy)
            ow.append(1.0 if weights is None else weights.get((int(e.image_id), int(e.point2D_idx)), 1.0))
            ids.append((e.image_id, e.point2D_idx))
    Rs = np.stack([np.asarray(im.cam_from_world().rotation.matrix()) for im in images])
    ts = np.stack([np.asarray(im.cam_from_world().translation) for im in images])
    problem = Problem(kind, np.stack([np.asarray(model.cameras[c].params, np.float64) for c in cam_ids]),
                      np.asarray([cam_row[im.camera_id] for im in images], np.int32), Rs, ts, X,
                      np.asarray(oi, np.int32), np.asarray(op, np.int64), np.asarray(oxy, np.float64).reshape(-1, 2),
                      np.asarray(ow, np.float64))
    return problem, ModelIds(cam_ids, [im.image_id for im in images], pids, np.asarray(ids, np.int64).reshape(-1, 2))


def write_to_model(model, problem: Problem, ids: ModelIds) -> None:
    """The problem's cameras, poses and points back into the pycolmap model (in place)."""
    import pycolmap

    for k, c in enumerate(ids.camera_ids):
        cam = model.cameras[c]
        cam.params = problem.cam_params[k]
        model.cameras[c] = cam
    for k, iid in enumerate(ids.image_ids):
        im = model.images[iid]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(problem.R[k]), problem.t[k])
        frame = model.frames[im.frame_id]
        frame.rig_from_world = pose  # a trivial rig: the camera's pose is the frame's
        model.frames[im.frame_id] = frame
    for k, pid in enumerate(ids.point3D_ids):
        model.points3D[int(pid)].xyz = problem.X[k]


__all__ = ["LOSSES", "POSE", "BundleOptions", "CAMERA_MODELS", "distort", "project", "rotation_update", "Problem",
           "free_intrinsics", "geometric_residual", "robust", "BundleSummary", "bundle_adjust", "ModelIds",
           "problem_from_model", "write_to_model"]
