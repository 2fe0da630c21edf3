"""Two-view geometry for evaluation: robust estimators (OpenCV) and their error measures.

Conventions: pixel coordinates are (x, y) = (column, row) with the origin at the top-left pixel,
as OpenCV uses them. Poses follow the manifest: X_cam1 = R @ X_cam0 + t with T_0to1 = [R | t].
Every solver call is preceded by `cv2.setRNGSeed(seed)` so that results are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topicfm_jax.utils import images

HOMOGRAPHY_RANSAC_PX = 3.0
HOMOGRAPHY_CONFIDENCE = 0.99999
HOMOGRAPHY_TOP_K = 1088
POSE_RANSAC_PX = 0.5
POSE_CONFIDENCE = 0.99999
F_RANSAC_PX = 1.0
F_CONFIDENCE = 0.9999
F_MAX_ITERS = 10000
F_METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.FM_RANSAC}


def _pts(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name}: expected shape [N, 2], got {x.shape}")
    return x


def to_homogeneous(x: np.ndarray) -> np.ndarray:
    """[N, 2] -> [N, 3] with a trailing 1."""
    return np.concatenate([x, np.ones((len(x), 1), dtype=x.dtype)], axis=1)


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Warp points [N, 2] by H [3, 3]: x' ~ H @ [x, y, 1]. Returns [N, 2] (inf where w = 0)."""
    pts = _pts(pts, "apply_homography pts")
    p = to_homogeneous(pts) @ np.asarray(H, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3]


def scale_matrix(sx: float, sy: float) -> np.ndarray:
    """diag(sx, sy, 1): maps pixel coords of an image to those of the image resized by (sx, sy)."""
    return np.diag([sx, sy, 1.0])


def rescale_homography(H: np.ndarray, scale0: tuple[float, float], scale1: tuple[float, float]) -> np.ndarray:
    """H in the resized frames: H' = S1 @ H @ S0^-1, with S = diag(sx, sy, 1) per image."""
    S0 = scale_matrix(*scale0)
    S1 = scale_matrix(*scale1)
    return S1 @ np.asarray(H, dtype=np.float64) @ np.linalg.inv(S0)


def image_corners(w: int, h: int) -> np.ndarray:
    """The 4 corners [4, 2] of a w x h image: (0,0), (w-1,0), (0,h-1), (w-1,h-1) (as SuperGlue/LoFTR)."""
    return np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)


def homography_corner_error(H_gt: np.ndarray, H_est: np.ndarray | None, size0: tuple[int, int]) -> float:
    """Mean distance over the 4 corners of image0 (size0 = (w, h)) warped by H_gt and by H_est.

    Returns np.inf when H_est is None or a corner maps to infinity.
    """
    if H_est is None:
        return float("inf")
    c = image_corners(*size0)
    d = np.linalg.norm(apply_homography(H_gt, c) - apply_homography(H_est, c), axis=1)
    err = float(np.mean(d))
    return err if np.isfinite(err) else float("inf")


def reprojection_errors(H: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray) -> np.ndarray:
    """||H(kpts0) - kpts1|| per match: [N, 2], [N, 2] -> [N] (pixels of image1)."""
    kpts0, kpts1 = _pts(kpts0, "kpts0"), _pts(kpts1, "kpts1")
    if len(kpts0) == 0:
        return np.zeros(0)
    d = np.linalg.norm(apply_homography(H, kpts0) - kpts1, axis=1)
    return np.where(np.isfinite(d), d, np.inf)


def top_k_by_confidence(kpts0, kpts1, confidence, k: int):
    """Keep the k matches of highest confidence (stable order). Returns (kpts0, kpts1, conf)."""
    confidence = np.asarray(confidence).reshape(-1)
    order = np.argsort(-confidence, kind="stable")[:k]
    return np.asarray(kpts0)[order], np.asarray(kpts1)[order], confidence[order]


def estimate_homography(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    confidence: np.ndarray,
    top_k: int = HOMOGRAPHY_TOP_K,
    ransac_px: float = HOMOGRAPHY_RANSAC_PX,
    conf: float = HOMOGRAPHY_CONFIDENCE,
    seed: int = 0,
) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC homography from the top-k matches by confidence. kpts [N, 2], confidence [N].

    Returns (H [3, 3] or None, inlier mask [N] over the input matches). None when fewer than 4
    matches or OpenCV finds no model.
    """
    kpts0, kpts1 = _pts(kpts0, "kpts0"), _pts(kpts1, "kpts1")
    n = len(kpts0)
    inliers = np.zeros(n, dtype=bool)
    if n < 4:
        return None, inliers
    order = np.argsort(-np.asarray(confidence).reshape(-1), kind="stable")[:top_k]
    cv2.setRNGSeed(seed)
    try:
        H, mask = cv2.findHomography(kpts0[order], kpts1[order], cv2.RANSAC, ransac_px, confidence=conf)
    except cv2.error:
        return None, inliers
    if H is None or H.shape != (3, 3) or not np.isfinite(H).all():
        return None, inliers
    inliers[order] = mask.reshape(-1) > 0
    return H, inliers


# --------------------------------------------------------------------------- relative pose


def normalize_keypoints(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel [N, 2] -> normalised camera coordinates [N, 2]: ((x - cx) / fx, (y - cy) / fy)."""
    K = np.asarray(K, dtype=np.float64)
    return (_pts(kpts, "kpts") - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def unique_matches_mask(kpts0: np.ndarray, kpts1: np.ndarray) -> np.ndarray:
    """[N] bool keeping the first match at each distinct keypoint of image0 and of image1.

    With matches sorted by confidence this keeps the most confident match per location."""
    keep = np.ones(len(kpts0), dtype=bool)
    for k in (kpts0, kpts1):
        first = np.zeros(len(k), dtype=bool)
        if len(k):
            first[np.unique(np.asarray(k), axis=0, return_index=True)[1]] = True
        keep &= first
    return keep


def _essential_and_pose(n0, n1, thr, conf, seed):
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.RANSAC, prob=conf, threshold=thr)
    if E is None or E.size == 0 or E.shape[0] % 3:
        return None
    best = None
    best_n = 0
    for E_i in np.split(E, E.shape[0] // 3):
        # distanceThresh 1e9 (as LoFTR): do not drop far points from the chirality count
        n, R, t, m, _ = cv2.recoverPose(E_i, n0, n1, np.eye(3), distanceThresh=1e9, mask=mask.copy())
        if n > best_n:
            best_n = n
            best = (R, t.reshape(3), m.reshape(-1) > 0)
    return best


def estimate_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    ransac_px: float = POSE_RANSAC_PX,
    conf: float = POSE_CONFIDENCE,
    seed: int = 0,
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Relative pose from matches [N, 2] (pixels) and intrinsics [3, 3] by an essential matrix.

    The keypoints are normalised by K, the RANSAC threshold is ransac_px divided by the mean focal
    length (fx0, fy0, fx1, fy1); cv2.findEssentialMat (RANSAC) may return several stacked 3x3
    candidates and each is passed to cv2.recoverPose (distanceThresh 1e9, as LoFTR); the one with
    most chirality inliers wins.

    OpenCV 5.1's five-point solver raises (solvePoly assertion) on minimal samples with repeated
    points, which ratio-test matching (many-to-one) produces. Then, and only then, the matches are
    de-duplicated (the first, i.e. most confident, match per keypoint location of either image is
    kept) and the solver is run again; `info["fallback"]` records it when a dict is passed.

    Returns (R [3, 3], t [3] unit norm, inlier mask [N]) or None (fewer than 5 matches, no E, or no
    candidate with inliers).
    """
    kpts0, kpts1 = _pts(kpts0, "kpts0"), _pts(kpts1, "kpts1")
    if len(kpts0) < 5:
        return None
    K0, K1 = np.asarray(K0, dtype=np.float64), np.asarray(K1, dtype=np.float64)
    n0, n1 = normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1)
    thr = ransac_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    try:
        return _essential_and_pose(n0, n1, thr, conf, seed)
    except cv2.error:
        keep = unique_matches_mask(kpts0, kpts1)
        if info is not None:
            n_rep = len(keep) - int(keep.sum())
            info["fallback"] = f"deduplicated {n_rep} repeated matches after a cv2 error"
        if keep.sum() < 5:
            return None
        try:
            res = _essential_and_pose(n0[keep], n1[keep], thr, conf, seed)
        except cv2.error:
            if info is not None:
                info["fallback"] += "; failed again"
            return None
        if res is None:
            return None
        inl = np.zeros(len(kpts0), dtype=bool)
        inl[np.flatnonzero(keep)] = res[2]
        return res[0], res[1], inl


def angle_error_rotation(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle (degrees) of M = R_est^T R_gt, as atan2(|axis part|, cos part): the arccos of the trace alone
    reads every angle below ~0.03 deg as 0 when a rotation is orthonormal only to 1e-6 (ground-truth models
    written with a few digits, e.g. the Strecha scenes'), while the antisymmetric part keeps small angles."""
    M = np.asarray(R_est, np.float64).T @ np.asarray(R_gt, np.float64)
    sin = np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]) / 2.0
    cos = (np.trace(M) - 1.0) / 2.0
    return float(np.rad2deg(np.arctan2(sin, cos)))


def similarity_transform(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R [3, 3], t [3]) minimising sum ||s R src_i + t - dst_i||^2 over points src, dst [N, 3], N >= 3
    (Umeyama 1991: the closed form, a proper rotation)."""
    src, dst = np.asarray(src, np.float64).reshape(-1, 3), np.asarray(dst, np.float64).reshape(-1, 3)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = (a * a).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def angle_error_translation(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle (degrees) between translation directions, folded by min(e, 180 - e) (sign ambiguity of E)."""
    t_est = np.asarray(t_est, dtype=np.float64).reshape(3)
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    n = np.linalg.norm(t_est) * np.linalg.norm(t_gt)
    if n == 0:
        return float("inf")
    e = float(np.rad2deg(np.arccos(np.clip(np.dot(t_est, t_gt) / n, -1.0, 1.0))))
    return min(e, 180.0 - e)


def relative_pose_error(
    T_0to1: np.ndarray, R: np.ndarray | None, t: np.ndarray | None
) -> tuple[float, float]:
    """(R error, t error) in degrees against T_0to1 [4, 4]; (inf, inf) for a failed estimate."""
    if R is None or t is None:
        return float("inf"), float("inf")
    T = np.asarray(T_0to1, dtype=np.float64)
    return angle_error_rotation(R, T[:3, :3]), angle_error_translation(t, T[:3, 3])


def pose_error(T_0to1: np.ndarray, R: np.ndarray | None, t: np.ndarray | None) -> float:
    """max(rotation error, translation error) in degrees (inf for a failed estimate)."""
    return max(relative_pose_error(T_0to1, R, t))


# --------------------------------------------------------------------------- epipolar geometry


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x for v [3]."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def essential_from_pose(T_0to1: np.ndarray) -> np.ndarray:
    """E = [t]_x R, so that x1^T E x0 = 0 for normalised coordinates."""
    T = np.asarray(T_0to1, dtype=np.float64)
    return skew(T[:3, 3]) @ T[:3, :3]


def fundamental_from_pose(T_0to1: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F = K1^-T E K0^-1."""
    K0_inv, K1_inv = np.linalg.inv(np.asarray(K0, float)), np.linalg.inv(np.asarray(K1, float))
    return K1_inv.T @ essential_from_pose(T_0to1) @ K0_inv


def symmetric_epipolar_distance_sq(pts0: np.ndarray, pts1: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Sum of squared point-to-epipolar-line distances in both images, [N, 2], [N, 2] -> [N].

    d = (x1^T M x0)^2 * (1 / ((M x0)_1^2 + (M x0)_2^2) + 1 / ((M^T x1)_1^2 + (M^T x1)_2^2)),
    with M = F on pixel coordinates or M = E on normalised ones (LoFTR's formula; no square root).
    """
    p0, p1 = to_homogeneous(_pts(pts0, "pts0")), to_homogeneous(_pts(pts1, "pts1"))
    M = np.asarray(M, dtype=np.float64)
    Mp0 = p0 @ M.T
    Mtp1 = p1 @ M
    num = np.sum(p1 * Mp0, axis=1) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num * (1.0 / (Mp0[:, 0] ** 2 + Mp0[:, 1] ** 2) + 1.0 / (Mtp1[:, 0] ** 2 + Mtp1[:, 1] ** 2))
    return np.where(np.isnan(d), np.inf, d)


def epipolar_errors_normalized(kpts0, kpts1, T_0to1, K0, K1) -> np.ndarray:
    """LoFTR's epipolar error of matches [N, 2] (pixels): squared symmetric distance under the GT E,
    on keypoints normalised by K (compare with 5e-4 on ScanNet, 1e-4 on MegaDepth). Returns [N]."""
    if len(kpts0) == 0:
        return np.zeros(0)
    return symmetric_epipolar_distance_sq(
        normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1), essential_from_pose(T_0to1)
    )


def symmetric_epipolar_distance_px(pts0: np.ndarray, pts1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """sqrt of `symmetric_epipolar_distance_sq` under F on pixel coordinates, in pixels: [N]."""
    return np.sqrt(symmetric_epipolar_distance_sq(pts0, pts1, F))


def estimate_fundamental(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    method: str = "magsac",
    ransac_px: float = F_RANSAC_PX,
    conf: float = F_CONFIDENCE,
    max_iters: int = F_MAX_ITERS,
    seed: int = 0,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust F from matches [N, 2] with cv2.findFundamentalMat (USAC_MAGSAC or FM_RANSAC).

    Returns (F [3, 3] or None, inlier mask [N]); None when fewer than 8 matches or no model.
    """
    kpts0, kpts1 = _pts(kpts0, "kpts0"), _pts(kpts1, "kpts1")
    inliers = np.zeros(len(kpts0), dtype=bool)
    if method not in F_METHODS:
        raise ValueError(f"estimate_fundamental: method must be one of {sorted(F_METHODS)}, got {method!r}")
    if len(kpts0) < 8:
        return None, inliers
    cv2.setRNGSeed(seed)
    try:
        F, mask = cv2.findFundamentalMat(kpts0, kpts1, F_METHODS[method], ransac_px, conf, max_iters)
    except cv2.error:
        return None, inliers
    if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
        return None, inliers
    return F, mask.reshape(-1) > 0


# --------------------------------------------------------------------------- geometric check of matches

# The check `Matcher(..., ransac=...)` and `topicfm-jax match --ransac` run after matching (USAC_MAGSAC).
# Thresholds are in the pixels of the images as given (the keypoints' frame): for F the distance of a
# point to its epipolar line, for H the transfer error in image1. OpenCV's MAGSAC marks a match an
# inlier when its residual under the final model is below the threshold.
CHECK_MODELS = ("F", "H")
CHECK_PX = {"F": 1.0, "H": 3.0}
CHECK_CONFIDENCE = 0.999
CHECK_MAX_ITERS = 10000
CHECK_MIN_MATCHES = {"F": 8, "H": 4}


def ransac_check(ransac: str | None) -> str | None:
    """None / "none" -> None (no check); "F" / "f" -> "F"; "H" / "h" -> "H". Raises InputError otherwise.

    F: fundamental matrix (any rigid scene), H: homography (a plane or a pure rotation); both with
    OpenCV's USAC_MAGSAC, threshold `CHECK_PX` (F 1.0 px, H 3.0 px in the original images),
    confidence 0.999, at most 10000 iterations, seed 0. Fewer than 8 (F) / 4 (H) matches: all outliers.
    """
    if ransac is None or (isinstance(ransac, str) and ransac.lower() == "none"):
        return None
    if isinstance(ransac, str) and ransac.upper() in CHECK_MODELS:
        return ransac.upper()
    raise images.InputError(f"ransac must be 'F', 'H', 'none' or None, got {ransac!r}")


def check_matches(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    model: str = "F",
    ransac_px: float | None = None,
    conf: float = CHECK_CONFIDENCE,
    max_iters: int = CHECK_MAX_ITERS,
    seed: int = 0,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Geometric check of matches [N, 2] (x, y): USAC_MAGSAC fundamental matrix ("F") or homography ("H").

    ransac_px: inlier threshold in pixels (default CHECK_PX[model]: 1.0 for F, 3.0 for H).
    Returns (F or H [3, 3], or None; inlier mask [N] bool). With fewer than 8 (F) / 4 (H) matches,
    or when OpenCV finds no model, there is no matrix and every match is an outlier.
    """
    if model not in CHECK_MODELS:
        raise ValueError(f"check_matches: model must be 'F' or 'H', got {model!r}")
    px = CHECK_PX[model] if ransac_px is None else float(ransac_px)
    if not px > 0:
        raise ValueError(f"check_matches: ransac_px must be > 0, got {ransac_px}")
    kpts0, kpts1 = _pts(kpts0, "kpts0"), _pts(kpts1, "kpts1")
    if len(kpts0) != len(kpts1):
        raise ValueError(f"check_matches: {len(kpts0)} kpts0 and {len(kpts1)} kpts1 differ")
    inliers = np.zeros(len(kpts0), dtype=bool)
    if len(kpts0) < CHECK_MIN_MATCHES[model]:
        return None, inliers
    cv2.setRNGSeed(seed)
    try:
        if model == "F":
            M, mask = cv2.findFundamentalMat(kpts0, kpts1, cv2.USAC_MAGSAC, px, conf, max_iters)
        else:
            M, mask = cv2.findHomography(kpts0, kpts1, cv2.USAC_MAGSAC, px, confidence=conf, maxIters=max_iters)
    except cv2.error:
        return None, inliers
    if M is None or mask is None or M.shape != (3, 3) or not np.isfinite(M).all():
        return None, inliers
    return M, mask.reshape(-1) > 0


# --------------------------------------------------------------------------- protocol resizing


@dataclass(frozen=True)
class Resize:
    """A protocol resize of one image: native (w, h) -> new (w, h), with per-axis scales new/native.

    Sizes are (w, h) here, as OpenCV's dsize and `image_corners`; they pair with (x, y) keypoints.
    """

    native: tuple[int, int]
    new: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        return self.new[0] / self.native[0], self.new[1] / self.native[1]

    def to_native(self, kpts: np.ndarray) -> np.ndarray:
        """Keypoints [N, 2] in the resized frame -> native frame."""
        return np.asarray(kpts, dtype=np.float64) / np.array(self.scale)[None]

    def to_new(self, kpts: np.ndarray) -> np.ndarray:
        """Keypoints [N, 2] in the native frame -> resized frame."""
        return np.asarray(kpts, dtype=np.float64) * np.array(self.scale)[None]

    def scale_K(self, K: np.ndarray) -> np.ndarray:
        """Intrinsics valid in the resized frame: S @ K."""
        return scale_matrix(*self.scale) @ np.asarray(K, dtype=np.float64)


def protocol_resize(
    image: np.ndarray, rule: str, size: int = 0, multiple: int = 8, max_size: int | None = None
) -> tuple[np.ndarray, Resize]:
    """An evaluation protocol's resize of one image [H, W(, C)] -> (resized image, its `Resize`).

    The rule is `utils.images.resize_shape` ((H, W) order; rules 'shorter_down' (HPatches), 'longer'
    (MegaDepth), 'fixed' (ScanNet 640x480 for size 640), 'none'; sides floored to `multiple`, longer side
    capped at max_size); `utils.images.resize_image` 'auto': INTER_AREA when shrinking, else INTER_LINEAR.
    """
    h, w = image.shape[:2]
    nh, nw = images.resize_shape(h, w, rule, size, multiple, max_size=max_size)
    return images.resize_image(image, (nh, nw), "auto"), Resize((w, h), (nw, nh))
