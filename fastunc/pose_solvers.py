"""Pose solvers for 2D–3D and 3D–3D correspondences, and the covariance of what they return.

* :func:`ransac_pnp` (RGB queries, the paper's): OpenCV ``solvePnPRansac`` with AP3P minimal
  hypotheses, then Levenberg–Marquardt refinement (``solvePnPRefineLM``) on the inliers, re-scored and
  refined once more.
* :func:`ransac_kabsch` (RGB-D queries; beyond the paper): RANSAC over 3-point rigid fits
  (:func:`fastunc.geometry.rigid_fit_batched`) between the query's back-projected depth and the predicted
  world coordinates, then Kabsch on all inliers, re-scored and refitted once more.
* :func:`select_correspondences`: the ``confident`` / ``all`` / ``uncertain`` subsets (paper, Sec. IV).

Pose covariance (Gauss–Newton at the estimate, on the inliers).  The pose is perturbed as

    PnP:     X_cam = exp([δ]×) R_w2c (X − (C + dC))      residual  π(K X_cam) − x        (2 per point, px)
    Kabsch:  X_w   = exp([δ]×) R_c2w p_cam + C + dC       residual  X_w − X̂              (3 per point, m)

with θ = (δ, dC): δ a small rotation (rad; its norm is the rotation error angle whichever frame it is
taken in) and dC the camera centre's offset in world metres.  With per-point noise σ_i and
Jacobians J_i = ∂r_i/∂θ, ``H = Σ J_iᵀ J_i / σ_i²`` and the covariance is ``s² H⁻¹``, where
``s² = Σ |r_i|² / σ_i² / (m − 6)`` (m residuals) is the a-posteriori variance factor: the residuals'
own scale where the σ_i are only relative weights.  The 6×6 matrix is ordered (δx, δy, δz, Cx, Cy, Cz).
Correspondence errors of a CNN are correlated (neighbouring cells share receptive fields), so this
covariance is too small in absolute terms; :mod:`fastunc.pose_calibration` scales it on posed images
that were never queried.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import invert_pose, rigid_fit_batched

__all__ = ["MODES", "SOLVERS", "PnPResult", "select_correspondences", "ransac_pnp", "ransac_kabsch",
           "pnp_covariance", "kabsch_covariance", "error_radii", "prob_within"]

MODES = ("confident", "all", "uncertain")
#: Pose solvers: RANSAC-PnP on RGB queries, RANSAC-Kabsch on RGB-D queries.
SOLVERS = ("pnp", "kabsch")


@dataclass
class PnPResult:
    """RANSAC pose outcome (either solver). ``c2w`` [4, 4] (identity if not ``ok``), ``inliers`` [N] bool."""

    ok: bool
    c2w: np.ndarray
    inliers: np.ndarray
    seconds: float


def select_correspondences(unc_N: np.ndarray | None, keep: float, mode: str) -> np.ndarray:
    """Indices of the correspondences used by ``mode`` (see module docstring).

    Args:
        unc_N: [N] uncertainty per correspondence (lower = more confident); ``None`` only for ``all``.
        keep: fraction for ``confident`` (``uncertain`` takes the complement).
        mode: ``confident`` | ``all`` | ``uncertain``.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if mode == "all":
        return np.arange(len(unc_N)) if unc_N is not None else slice(None)
    if unc_N is None:
        raise ValueError(f"mode {mode!r} needs uncertainties: the checkpoint has no evidential head (use mode 'all')")
    order = np.argsort(unc_N, kind="stable")
    k = int(math.ceil(keep * len(order)))
    return order[:k] if mode == "confident" else order[k:]


def ransac_pnp(pts2d_N2: np.ndarray, pts3d_N3: np.ndarray, K: np.ndarray, *, reproj_px: float = 5.0,
               iterations: int = 1000, confidence: float = 0.999, min_inliers: int = 10,
               seed: int = 0) -> PnPResult:
    """Camera-to-world pose from 2D–3D correspondences: AP3P RANSAC + LM refinement on inliers.

    Args:
        pts2d_N2: [N, 2] pixel positions (x, y), pixel centres at ``u + 0.5``.
        pts3d_N3: [N, 3] world points (m).
        K: [3, 3] intrinsics of the image the pixels refer to.
        reproj_px: inlier threshold (pixels).
        iterations, confidence: RANSAC limits.
        min_inliers: fewer inliers → ``ok = False``.
        seed: OpenCV RNG seed.

    Returns:
        :class:`PnPResult`.
    """
    # The pixels and K share one convention (centres at u + 0.5), so they go to OpenCV unchanged.
    p2 = np.ascontiguousarray(pts2d_N2, np.float64).reshape(-1, 2)
    Kcv = np.asarray(K, np.float64)
    p3 = np.ascontiguousarray(pts3d_N3, np.float64).reshape(-1, 3)
    if len(p2) != len(p3):
        raise ValueError(f"ransac_pnp: {len(p2)} pixels but {len(p3)} points")
    none = PnPResult(False, np.eye(4), np.zeros(len(p2), bool), 0.0)
    finite = np.isfinite(p3).all(1) & np.isfinite(p2).all(1)
    if finite.sum() < max(4, min_inliers):
        return none
    idx = np.flatnonzero(finite)
    t0 = time.perf_counter()
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(p3[idx], p2[idx], Kcv, None, iterationsCount=int(iterations),
                                             reprojectionError=float(reproj_px), confidence=float(confidence),
                                             flags=cv2.SOLVEPNP_AP3P)
    inliers = np.zeros(len(p2), bool)
    if not ok or inl is None or len(inl) < min_inliers:
        none.seconds = time.perf_counter() - t0
        return none
    sel = idx[inl.ravel()]
    for _ in range(2):  # refine on the inliers, re-score, refine again
        rvec, tvec = cv2.solvePnPRefineLM(p3[sel], p2[sel], Kcv, None, rvec, tvec)
        proj, _ = cv2.projectPoints(p3[idx], rvec, tvec, Kcv, None)
        good = np.linalg.norm(proj.reshape(-1, 2) - p2[idx], axis=1) < reproj_px
        if good.sum() < min_inliers:
            break
        sel = idx[good]
    seconds = time.perf_counter() - t0
    inliers[sel] = True
    w2c = np.eye(4)
    w2c[:3, :3] = cv2.Rodrigues(rvec)[0]
    w2c[:3, 3] = tvec.ravel()
    return PnPResult(bool(inliers.sum() >= min_inliers), invert_pose(w2c), inliers, seconds)


def _distinct_triplets(rng: np.random.Generator, n: int, b: int) -> np.ndarray:
    """[b, 3] int: ``b`` uniformly drawn triplets of distinct indices in ``[0, n)``, ``n >= 3``."""
    i = rng.integers(0, n, b)
    j = rng.integers(0, n - 1, b)
    j += j >= i
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    k = rng.integers(0, n - 2, b)
    k += k >= lo
    k += k >= hi
    return np.stack([i, j, k], 1)


def _ransac_iterations(inlier_frac: float, confidence: float, sample: int, cap: int) -> int:
    """Hypotheses needed to draw one all-inlier ``sample`` with probability ``confidence``."""
    p_good = inlier_frac ** sample
    if p_good >= 1.0:
        return 1
    if p_good <= 0.0:
        return cap
    return min(cap, int(math.ceil(math.log(1.0 - confidence) / math.log(1.0 - p_good))))


def ransac_kabsch(cam_N3: np.ndarray, world_N3: np.ndarray, *, inlier_m: float = 0.05, iterations: int = 1000,
                  confidence: float = 0.999, min_inliers: int = 10, seed: int = 0, batch: int = 64) -> PnPResult:
    """Camera-to-world pose from 3D–3D correspondences: 3-point rigid-fit RANSAC + Kabsch refinement.

    Hypotheses are drawn ``batch`` at a time (vectorised fits and scoring) until the best one's
    inlier fraction ``w`` says enough were drawn (``log(1 − confidence) / log(1 − w³)``, at most
    ``iterations``). The best hypothesis's inliers (``||R p_cam + t − p_world|| < inlier_m``) are
    refitted with Kabsch, re-scored and refitted once more.

    Args:
        cam_N3: [N, 3] camera-frame points (OpenCV axes, m), e.g. the query's back-projected depth
            (:func:`fastunc.geometry.backproject`); NaN rows (invalid depth) are ignored.
        world_N3: [N, 3] world points (m) of the same cells, e.g. predicted scene coordinates.
        inlier_m: inlier threshold (3-D distance, m).
        iterations, confidence: RANSAC limits.
        min_inliers: fewer inliers → ``ok = False``.
        seed: seed of the hypothesis sampler (numpy).
        batch: hypotheses fitted and scored at once.

    Returns:
        :class:`PnPResult` (``c2w`` maps ``cam_N3`` onto ``world_N3``).
    """
    pc = np.asarray(cam_N3, np.float64).reshape(-1, 3)
    pw = np.asarray(world_N3, np.float64).reshape(-1, 3)
    if len(pc) != len(pw):
        raise ValueError(f"ransac_kabsch: {len(pc)} camera points (cam_N3) but {len(pw)} world points (world_N3)")
    if inlier_m <= 0 or iterations < 1 or batch < 1:
        raise ValueError(f"ransac_kabsch: inlier_m/iterations/batch must be positive, got {inlier_m}/{iterations}/{batch}")
    t0 = time.perf_counter()
    none = PnPResult(False, np.eye(4), np.zeros(len(pc), bool), 0.0)
    idx = np.flatnonzero(np.isfinite(pc).all(1) & np.isfinite(pw).all(1))
    n = len(idx)
    if n < max(3, min_inliers):
        none.seconds = time.perf_counter() - t0
        return none
    c, w = pc[idx], pw[idx]
    thr2 = float(inlier_m) ** 2

    def inliers_of(T_B44):  # [B, n] bool
        res = c @ np.swapaxes(T_B44[:, :3, :3], -1, -2) + T_B44[:, None, :3, 3] - w
        return np.einsum("bnk,bnk->bn", res, res) < thr2

    rng = np.random.default_rng(seed)
    best_T, best_n, drawn, needed = None, 0, 0, int(iterations)
    while drawn < needed:
        b = min(batch, needed - drawn)
        tri = _distinct_triplets(rng, n, b)
        T, ok = rigid_fit_batched(c[tri], w[tri])
        counts = np.where(ok, inliers_of(T).sum(1), -1)
        j = int(np.argmax(counts))
        if counts[j] > best_n:
            best_T, best_n = T[j], int(counts[j])
            needed = _ransac_iterations(best_n / n, confidence, 3, int(iterations))
        drawn += b
    if best_T is None or best_n < max(3, min_inliers):
        none.seconds = time.perf_counter() - t0
        return none
    T, good = best_T, inliers_of(best_T[None])[0]
    for _ in range(2):  # refit on the inliers, re-score, refit again
        T_new, ok = rigid_fit_batched(c[good][None], w[good][None])
        if not ok[0]:
            break
        good_new = inliers_of(T_new)[0]
        if good_new.sum() < min_inliers:
            break
        T, good = T_new[0], good_new
    inliers = np.zeros(len(pc), bool)
    inliers[idx[good]] = True
    return PnPResult(bool(good.sum() >= min_inliers), T, inliers, time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------
# covariance of a pose


def _skew(v_N3: np.ndarray) -> np.ndarray:
    """[N, 3, 3] cross-product matrices: ``_skew(v) @ u == v × u``."""
    S = np.zeros(v_N3.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v_N3[..., 2], v_N3[..., 1], -v_N3[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v_N3[..., 2], -v_N3[..., 1], v_N3[..., 0]
    return S


def _gauss_newton_cov(J_NR6: np.ndarray, r_NR: np.ndarray, sigma_N: np.ndarray) -> tuple[np.ndarray, float]:
    """``(s² H⁻¹, s²)`` from per-point Jacobians [N, R, 6], residuals [N, R] and noise σ [N] (module doc).
    A singular ``H`` (degenerate geometry) or fewer than 7 residuals gives an all-``inf`` matrix."""
    n_res = r_NR.size
    w_N = 1.0 / np.maximum(np.asarray(sigma_N, np.float64), 1e-12) ** 2
    H = np.einsum("n,nri,nrj->ij", w_N, J_NR6, J_NR6)
    chi2 = float(np.einsum("n,nr,nr->", w_N, r_NR, r_NR))
    if n_res <= 6 or not np.all(np.isfinite(H)):
        return np.full((6, 6), np.inf), math.inf
    s2 = chi2 / (n_res - 6)
    # a relative condition number this large means some direction is not constrained at all
    ev = np.linalg.eigvalsh(H)
    if ev[0] <= ev[-1] * 1e-12:
        return np.full((6, 6), np.inf), s2
    cov = s2 * np.linalg.inv(H)
    return 0.5 * (cov + cov.T), s2


def pnp_covariance(pts2d_N2: np.ndarray, pts3d_N3: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                   sigma_px_N: np.ndarray) -> tuple[np.ndarray, float]:
    """Covariance of a PnP pose from its inlier correspondences (module docstring).

    Args:
        pts2d_N2: [N, 2] pixels (x, y) of the inliers, centres at ``u + 0.5`` (the ``K`` convention).
        pts3d_N3: [N, 3] their world points (m).
        K: [3, 3] intrinsics of the image the pixels refer to.
        c2w: [4, 4] the estimated camera-to-world pose.
        sigma_px_N: [N] each correspondence's noise (px, standard deviation), relative weights.

    Returns:
        ``(cov_66, s2)``: covariance of (δ rad, C m), ordered (δx, δy, δz, Cx, Cy, Cz), scaled by the
        variance factor ``s2``; ``inf`` everywhere when the geometry does not fix the pose.
    """
    K = np.asarray(K, np.float64)
    X = np.asarray(pts3d_N3, np.float64).reshape(-1, 3)
    p = np.asarray(pts2d_N2, np.float64).reshape(-1, 2)
    w2c = invert_pose(np.asarray(c2w, np.float64))
    R = w2c[:3, :3]
    Xc = X @ R.T + w2c[:3, 3]
    z = np.maximum(Xc[:, 2], 1e-9)
    a = Xc @ K[0] - K[0, 2] * Xc[:, 2]  # K00 x + K01 y
    b = Xc @ K[1] - K[1, 2] * Xc[:, 2]  # K11 y
    P = np.zeros((len(X), 2, 3))
    P[:, 0, 0], P[:, 0, 1], P[:, 0, 2] = K[0, 0] / z, K[0, 1] / z, -a / z ** 2
    P[:, 1, 1], P[:, 1, 2] = K[1, 1] / z, -b / z ** 2
    A = np.concatenate([-_skew(Xc), np.broadcast_to(-R, (len(X), 3, 3))], axis=2)  # ∂X_cam/∂(δ, dC)
    r = np.stack([a / z + K[0, 2], b / z + K[1, 2]], 1) - p
    return _gauss_newton_cov(P @ A, r, sigma_px_N)


def kabsch_covariance(cam_N3: np.ndarray, world_N3: np.ndarray, c2w: np.ndarray,
                      sigma_m_N: np.ndarray) -> tuple[np.ndarray, float]:
    """Covariance of a rigid (RGB-D) pose from its inlier 3D–3D pairs (module docstring).

    Args:
        cam_N3: [N, 3] camera-frame points (OpenCV axes, m) of the inliers.
        world_N3: [N, 3] their world points (m).
        c2w: [4, 4] the estimated camera-to-world pose.
        sigma_m_N: [N] each pair's noise (m, standard deviation per axis), relative weights.

    Returns:
        ``(cov_66, s2)`` as :func:`pnp_covariance`.
    """
    T = np.asarray(c2w, np.float64)
    q = np.asarray(cam_N3, np.float64).reshape(-1, 3) @ T[:3, :3].T  # R p_cam
    r = q + T[:3, 3] - np.asarray(world_N3, np.float64).reshape(-1, 3)
    J = np.concatenate([-_skew(q), np.broadcast_to(np.eye(3), (len(q), 3, 3))], axis=2)
    return _gauss_newton_cov(J, r, sigma_m_N)


_NORMAL_SAMPLES = 8192
_normal_cache: list[np.ndarray] = []


def _std_normal() -> np.ndarray:
    """[8192, 3] fixed standard-normal draws (seed 0): radii are deterministic and cheap."""
    if not _normal_cache:
        _normal_cache.append(np.random.default_rng(0).standard_normal((_NORMAL_SAMPLES, 3)) ** 2)
    return _normal_cache[0]


def _norm_samples(cov_33: np.ndarray) -> np.ndarray:
    cov = np.asarray(cov_33, np.float64)
    if not np.all(np.isfinite(cov)):
        return np.full(_NORMAL_SAMPLES, np.inf)
    ev = np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 0.0, None)
    return np.sqrt(_std_normal() @ ev)


def error_radii(cov_33: np.ndarray, probs) -> np.ndarray:
    """Radii that hold the fractions ``probs`` of ``‖e‖`` for ``e ~ N(0, cov_33)`` (3-D), from fixed
    draws (error under 1 % of the radius); ``inf`` for a non-finite covariance."""
    probs = np.asarray(probs, np.float64)
    if not np.all(np.isfinite(cov_33)):
        return np.full(probs.shape, np.inf)
    return np.quantile(_norm_samples(cov_33), probs)


def prob_within(cov_33: np.ndarray, radius: float) -> float:
    """``P(‖e‖ < radius)`` for ``e ~ N(0, cov_33)`` (3-D), from the same fixed draws."""
    return float(np.mean(_norm_samples(cov_33) < radius))
