"""Camera and pose math — the one place for it in fastunc.

Conventions (see ``fastunc/__init__.py`` and ``docs/DESIGN.md``):

* ``c2w`` is a 4x4 camera-to-world matrix, OpenCV camera axes (x right, y down, z forward), metres.
  A camera-frame point ``p_c`` maps to the world as ``p_w = R p_c + t`` with ``R = c2w[:3, :3]``,
  ``t = c2w[:3, 3]`` (the camera centre).
* ``K`` is the 3x3 pinhole intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in *continuous* pixel
  coordinates where pixel ``(u, v)`` (column, row) covers ``[u, u+1) x [v, v+1)``; its centre is
  ``(u + 0.5, v + 0.5)``.  So ``cx = W / 2`` is the exact image centre, and downscaling by ``D``
  divides ``fx, fy, cx, cy`` by ``D`` with no half-pixel shift (:func:`scale_intrinsics`).
* depth is z-depth (along the optical axis), 0 where invalid; a ray parameter ``t`` is distance
  along a unit direction, so ``z = t * dz`` with ``dz`` the direction's camera-frame z-component.
* quaternions are in TUM order ``(qx, qy, qz, qw)``, Hamilton convention, unit norm.

Everything here is numpy (float64 for poses, float32 for per-pixel arrays) except
:func:`pixel_rays_torch`, which builds rays directly as torch tensors (any device, differentiable
in ``c2w``) for the training and rendering loops.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ROTATION_TOL",
    "check_intrinsics",
    "check_pose",
    "pixel_rays",
    "pixel_rays_torch",
    "backproject",
    "project",
    "transform_points",
    "invert_pose",
    "depth_residuals",
    "rigid_fit",
    "rigid_fit_batched",
    "scale_intrinsics",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "orthonormality_error",
    "orthonormalize_rotation",
    "opengl_to_opencv",
    "opencv_to_opengl",
    "look_at",
    "rotation_error_deg",
    "translation_error",
    "pose_errors",
    "scene_up",
]

# Default tolerance on ||R^T R - I||_F for accepting (and re-orthonormalising) a rotation.
# Real 7-Scenes poses are orthonormal only to ~1e-4; 1e-2 leaves margin but refuses e.g. a scaled
# or sheared matrix, or a typo in one entry.
ROTATION_TOL = 1e-2


# ----------------------------------------------------------------------------------------------
# validation


def check_intrinsics(K, *, what: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 [3, 3] array after checking it is a finite pinhole matrix.

    Raises ValueError (naming ``what``, e.g. a file path) on a wrong shape, NaN/inf, a non-positive
    focal length, or a last row other than ``(0, 0, 1)``.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{what}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{what}: intrinsics contain NaN or inf: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{what}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{what}: last row of intrinsics must be (0, 0, 1), got {K[2].tolist()}")
    return K


def check_pose(c2w, *, what: str = "pose", tol: float = ROTATION_TOL) -> np.ndarray:
    """Return a validated float64 [4, 4] camera-to-world pose with an exactly orthonormal rotation.

    Checks shape, finiteness and the last row ``(0, 0, 0, 1)``, then re-orthonormalises the rotation
    with :func:`orthonormalize_rotation` (ValueError beyond ``tol``).  ``what`` names the source
    (file and line) in error messages.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
    if c2w.shape != (4, 4):
        raise ValueError(f"{what}: pose must be 4x4 (or 3x4), got shape {c2w.shape}")
    if not np.all(np.isfinite(c2w)):
        raise ValueError(f"{what}: pose contains NaN or inf")
    if not np.allclose(c2w[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{what}: last row of a pose must be (0, 0, 0, 1), got {c2w[3].tolist()}")
    out = c2w.copy()
    out[:3, :3] = orthonormalize_rotation(c2w[:3, :3], tol=tol, what=what)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


# ----------------------------------------------------------------------------------------------
# rays, back-projection, projection


def _pixel_grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(u + 0.5, v + 0.5)`` as float64 [H, W] arrays (row-major)."""
    v, u = np.meshgrid(np.arange(H, dtype=np.float64) + 0.5, np.arange(W, dtype=np.float64) + 0.5,
                       indexing="ij")
    return u, v


def pixel_rays(K, c2w, H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays through every pixel centre of an ``H x W`` image, in row-major pixel order.

    Args:
        K: [3, 3] intrinsics.
        c2w: [4, 4] camera-to-world pose (OpenCV axes).
        H, W: image size in pixels.

    Returns:
        origins: [H*W, 3] float32, the camera centre repeated.
        dirs:    [H*W, 3] float32 unit directions in the world frame.
        dz:      [H*W] float32, z-component of each unit direction in the *camera* frame, so that a
                 sample at distance ``t`` along the ray has z-depth ``t * dz`` (and a pixel with
                 z-depth ``z`` is hit at ``t = z / dz``).

    Pixel ``i`` is ``(v, u) = divmod(i, W)``.
    """
    K = np.asarray(K, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    u, v = _pixel_grid(H, W)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_cam = d_cam.reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    dirs = np.einsum("ij,nj->ni", c2w[:3, :3], d_cam)  # no BLAS threads for a [N,3]x[3,3] product
    origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
    return (origins.astype(np.float32), dirs.astype(np.float32), d_cam[:, 2].astype(np.float32))


def pixel_rays_torch(K, c2w, H: int, W: int, *, device=None, dtype=None):
    """Torch twin of :func:`pixel_rays`: same outputs as tensors, built on ``device``.

    ``K`` and ``c2w`` may be numpy arrays or tensors; ``c2w`` may be batched ``[B, 4, 4]`` (outputs
    then gain a leading ``B``).  Gradients flow into ``c2w`` when it is a tensor requiring grad.

    Returns:
        origins [..., H*W, 3], dirs [..., H*W, 3] (unit), dz [H*W]  (dz does not depend on the pose).
    """
    import torch

    dtype = dtype or torch.float32
    K = torch.as_tensor(K, dtype=dtype, device=device)
    c2w = torch.as_tensor(c2w, dtype=dtype, device=device)
    device = c2w.device
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device) + 0.5,
                          torch.arange(W, dtype=dtype, device=device) + 0.5, indexing="ij")
    d_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    d_cam = d_cam.reshape(-1, 3)
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    dirs = d_cam @ R.transpose(-1, -2)
    origins = t.unsqueeze(-2).expand_as(dirs)
    return origins, dirs, d_cam[:, 2]


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 rigid transform to points ``[..., 3]`` (float64 math, input dtype kept if float)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points)
    # einsum, not matmul: a [N,3]x[3,3] product gains nothing from (contended) BLAS threads
    out = np.einsum("ij,...j->...i", T[:3, :3], p.astype(np.float64)) + T[:3, 3]
    return out.astype(p.dtype) if np.issubdtype(p.dtype, np.floating) else out


def backproject(depth, K, c2w=None) -> np.ndarray:
    """Back-project a z-depth image to 3-D points.

    Args:
        depth: [H, W] z-depth in metres; ``<= 0`` or non-finite marks invalid pixels.
        K: [3, 3] intrinsics of the depth image.
        c2w: [4, 4] camera-to-world pose; ``None`` returns camera-frame points.

    Returns:
        [H, W, 3] float32 points (world frame, or camera frame if ``c2w`` is None); NaN at invalid
        pixels.  Uses pixel centres ``(u + 0.5, v + 0.5)``.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"backproject: depth must be [H, W], got shape {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    H, W = depth.shape
    z = depth.astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.nan)
    u, v = _pixel_grid(H, W)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    if c2w is not None:
        pts = transform_points(c2w, pts)
    return pts.astype(np.float32)


def project(points, K, c2w=None) -> tuple[np.ndarray, np.ndarray]:
    """Project 3-D points into a camera.

    Args:
        points: [..., 3] points (world frame, or camera frame if ``c2w`` is None).
        K: [3, 3] intrinsics.
        c2w: [4, 4] camera-to-world pose of the camera to project into, or None.

    Returns:
        uv: [..., 2] float64 continuous pixel coordinates (pixel index = ``floor(uv)``; centres at
            ``+0.5``).  Points with ``z <= 0`` get NaN.
        z:  [...] float64 z-depth in that camera (may be <= 0: behind the camera).
    """
    K = np.asarray(K, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if c2w is not None:
        p = transform_points(invert_pose(c2w), p)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan)
        uv = np.stack([K[0, 0] * p[..., 0] / zs + K[0, 2], K[1, 1] * p[..., 1] / zs + K[1, 2]], -1)
    return uv, z


def invert_pose(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses ``R^T``; ``T`` must be rigid), float64."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def depth_residuals(depth_a, K_a, c2w_a, depth_b, K_b, c2w_b, *, max_px: float = 1.5,
                    max_abs: float = 0.2) -> np.ndarray:
    """Cross-view depth agreement: frame A's depth points, projected into frame B, minus B's own depth.

    Every valid pixel ``p`` of A is back-projected with ``K_a`` / ``c2w_a`` and projected into B's
    nearest pixel ``q``; the residual is A's z-depth in B's camera minus B's measured z-depth at ``q``.
    It is kept only where both frames see the same surface: B's point at ``q``, projected back into A,
    lands within ``max_px`` pixels of ``p`` (a forward-backward check: a point of A hidden behind
    another surface in B fails it), and ``|residual| <= max_abs`` (m).  With exact poses and depths the
    residuals are 0 up to the pixel quantisation; pose and depth errors show as their spread (and, along
    B's optical axis, as a signed offset).

    Args:
        depth_a, depth_b: [H, W] z-depth (m), ``<= 0`` invalid.
        K_a, K_b: [3, 3] intrinsics; c2w_a, c2w_b: [4, 4] camera-to-world (OpenCV axes).

    Returns:
        [N] float64 signed residuals (m), N = the pixels of A seen on B's same surface.
    """
    depth_b = np.asarray(depth_b)
    Ha, Wa = np.asarray(depth_a).shape
    H, W = depth_b.shape
    pts = backproject(depth_a, K_a, c2w_a).reshape(-1, 3).astype(np.float64)
    src = np.flatnonzero(np.isfinite(pts[:, 2]))
    uv, z = project(pts[src], K_b, c2w_b)
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    u = np.floor(np.where(ok, uv[:, 0], -1)).astype(np.int64)
    v = np.floor(np.where(ok, uv[:, 1], -1)).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    src, z, u, v = src[ok], z[ok], u[ok], v[ok]
    zb = depth_b[v, u].astype(np.float64)
    seen = zb > 0
    src, z, u, v, zb = src[seen], z[seen], u[seen], v[seen], zb[seen]
    # B's own point at q, back into A: where does it land?
    back, _ = project(backproject(depth_b, K_b, c2w_b)[v, u].astype(np.float64), K_a, c2w_a)
    pa = np.stack([src % Wa + 0.5, src // Wa + 0.5], -1)
    r = z - zb
    keep = np.isfinite(back).all(axis=1) & (np.linalg.norm(np.nan_to_num(back, nan=1e9) - pa, axis=1) <= max_px)
    keep &= np.abs(r) <= max_abs
    return r[keep]


def color_agreement(rgb, depth, K, c2w, others, *, tol: float = 0.1, max_depth_diff: float = 0.05,
                    blur_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Does a (rendered) view's colour agree with real frames that see the same surface?

    Every pixel of the view with ``depth > 0`` is back-projected with ``K`` / ``c2w`` and projected
    into each frame of ``others`` (nearest pixel). The frame *sees* it where its own depth there is
    valid and within ``max_depth_diff`` (m) of the point's z-depth in that frame (an occlusion check).
    Where seen, the view's colour is compared with the frame's, blurred by a Gaussian of ``blur_px``
    (pixels; renders are smoother than captures, 0 = off) and shifted by the per-channel median
    difference over the pixels that frame sees (exposure and white balance differ per frame): the
    pixel *agrees* with that frame where the mean absolute difference over the channels is ``<= tol``.

    Args:
        rgb: [H, W, 3] colour of the view, uint8 (0..255) or float in [0, 1].
        depth: [H, W] z-depth (m) of the view, ``<= 0`` or non-finite = no surface.
        K: [3, 3] intrinsics; c2w: [4, 4] camera-to-world (OpenCV axes).
        others: iterable of ``(rgb [h, w, 3], depth [h, w], K [3, 3], c2w [4, 4])`` real frames, same
            conventions (any size).
        tol: colour tolerance, fraction of the full range.

    Returns:
        ``seen`` [H, W] bool: some frame sees the pixel; ``agree`` [H, W] bool: some frame that sees it
        agrees with its colour (``agree`` implies ``seen``).
    """
    import cv2

    def _unit(im):
        im = np.asarray(im)
        return im.astype(np.float32) / 255.0 if im.dtype == np.uint8 else im.astype(np.float32)

    img = _unit(rgb)
    depth = np.asarray(depth, np.float64)
    H, W = depth.shape
    seen = np.zeros(H * W, bool)
    agree = np.zeros(H * W, bool)
    valid = np.isfinite(depth) & (depth > 0)
    pts = backproject(np.where(valid, depth, 0.0), K, c2w).reshape(-1, 3).astype(np.float64)
    src = np.flatnonzero(valid.ravel())
    col = img.reshape(-1, 3)[src]
    for o_rgb, o_depth, o_K, o_c2w in others:
        o_img = _unit(o_rgb)
        if blur_px > 0:
            o_img = cv2.GaussianBlur(o_img, (0, 0), blur_px)
        o_depth = np.asarray(o_depth)
        h, w = o_depth.shape
        uv, z = project(pts[src], o_K, o_c2w)
        ok = np.isfinite(uv).all(axis=1) & (z > 0)
        u = np.floor(np.where(ok, uv[:, 0], -1)).astype(np.int64)
        v = np.floor(np.where(ok, uv[:, 1], -1)).astype(np.int64)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        zo = np.where(ok, o_depth[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)], 0.0)
        ok &= (zo > 0) & (np.abs(z - zo) <= max_depth_diff)
        if not ok.any():
            continue
        diff = col[ok] - o_img[v[ok], u[ok]]
        diff -= np.median(diff, axis=0)
        seen[src[ok]] = True
        agree[src[ok][np.abs(diff).mean(axis=1) <= tol]] = True
    return seen.reshape(H, W), agree.reshape(H, W)


def rigid_fit_batched(src_BN3, dst_BN3, weights_BN=None, *, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transforms (Kabsch/Umeyama without scale), many problems at once.

    For each batch entry, ``T = [[R, t], [0, 1]]`` minimises ``sum_n w_n ||R src_n + t - dst_n||^2``
    over proper rotations (``det R = +1``, the reflection case corrected as in Umeyama 1991):
    ``H = sum_n w_n (src_n - mu_src)(dst_n - mu_dst)^T = U S V^T``, ``R = V diag(1, 1, d) U^T`` with
    ``d = sign(det(V U^T))``, ``t = mu_dst - R mu_src`` (weighted means).  No validation: this is the
    inner loop of RANSAC (:func:`fastunc.localize.ransac_kabsch`); :func:`rigid_fit` is the checked
    single-problem front end.

    Args:
        src_BN3: [..., N, 3] source points (e.g. camera frame).
        dst_BN3: [..., N, 3] destination points (e.g. world frame), same shape.
        weights_BN: [..., N] non-negative weights, or ``None`` (all 1).
        tol: a problem is degenerate when the second singular value of ``H`` is at most ``tol``
            times ``sqrt(var_src * var_dst)`` (weighted point spreads): (nearly) collinear or
            coincident points on either side leave the rotation about their line undetermined.

    Returns:
        T: [..., 4, 4] float64 transforms mapping src to dst (garbage where not ``ok``).
        ok: [...] bool, ``False`` for degenerate problems (or zero total weight).
    """
    src = np.asarray(src_BN3, dtype=np.float64)
    dst = np.asarray(dst_BN3, dtype=np.float64)
    w = np.ones(src.shape[:-1]) if weights_BN is None else np.asarray(weights_BN, dtype=np.float64)
    wsum = w.sum(-1)
    wn = w / np.where(wsum > 0, wsum, 1.0)[..., None]
    mu_s = np.einsum("...n,...nk->...k", wn, src)
    mu_d = np.einsum("...n,...nk->...k", wn, dst)
    cs, cd = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    Hm = np.einsum("...n,...ni,...nj->...ij", wn, cs, cd)
    U, S, Vt = np.linalg.svd(Hm)
    d = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    V = np.swapaxes(Vt, -1, -2)
    V[..., :, 2] *= d[..., None]
    R = V @ np.swapaxes(U, -1, -2)
    T = np.zeros(src.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = mu_d - np.einsum("...ij,...j->...i", R, mu_s)
    T[..., 3, 3] = 1.0
    var_s = np.einsum("...n,...nk,...nk->...", wn, cs, cs)
    var_d = np.einsum("...n,...nk,...nk->...", wn, cd, cd)
    # an absolute floor on the spreads (relative to the coordinates' magnitude) catches coincident
    # points, whose centred coordinates are pure rounding noise
    extent = 1.0 + np.maximum(np.abs(src).max((-2, -1)), np.abs(dst).max((-2, -1)))
    spread = np.sqrt(var_s * var_d)
    ok = (wsum > 0) & (spread > (1e-9 * extent) ** 2) & (S[..., 1] > tol * spread) & np.isfinite(T).all((-2, -1))
    return T, ok


def rigid_fit(src_N3, dst_N3, weights=None, *, tol: float = 1e-6) -> np.ndarray:
    """Rigid transform (rotation + translation, no scale) best mapping ``src_N3`` onto ``dst_N3``.

    Minimises ``sum_n w_n ||R src_n + t - dst_n||^2`` over proper rotations (``det R = +1``; a
    mirrored point set gets the best rotation, never a reflection): the math of
    :func:`rigid_fit_batched`.  E.g. camera-frame points to their world positions give the
    camera-to-world pose.

    Args:
        src_N3: [N, 3] source points, N >= 3.
        dst_N3: [N, 3] destination points (same N).
        weights: [N] non-negative finite weights with a positive sum, or ``None`` (all 1).
        tol: degeneracy tolerance (see :func:`rigid_fit_batched`).

    Returns:
        [4, 4] float64 ``T`` with ``dst ~ T[:3, :3] @ src + T[:3, 3]``.

    Raises:
        ValueError: wrong shapes, fewer than 3 points, non-finite values, bad weights, or
            degenerate input ((nearly) collinear or coincident points).
    """
    src = np.asarray(src_N3, dtype=np.float64)
    dst = np.asarray(dst_N3, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"rigid_fit: src_N3 must be [N, 3], got shape {src.shape}")
    if dst.shape != src.shape:
        raise ValueError(f"rigid_fit: dst_N3 must have the shape of src_N3 {src.shape}, got {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"rigid_fit: need at least 3 point pairs, got {len(src)}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("rigid_fit: src_N3/dst_N3 contain NaN or inf")
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(src),):
            raise ValueError(f"rigid_fit: weights must be [{len(src)}], got shape {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError("rigid_fit: weights must be finite, non-negative, with a positive sum")
        w = w[None]
    T, ok = rigid_fit_batched(src[None], dst[None], w, tol=tol)
    if not ok[0]:
        raise ValueError("rigid_fit: degenerate input: the (weighted) points of src_N3 or dst_N3 are collinear "
                         "or coincident, so the rotation is not determined")
    return T[0]


def scale_intrinsics(K, factor: float) -> np.ndarray:
    """Intrinsics of an image resized by ``factor`` (0.5 = half size): ``fx, fy, cx, cy`` times factor.

    Exact for the pixel-centre-at-``u+0.5`` convention (a continuous coordinate ``u`` maps to
    ``u * factor``), e.g. downscaling 640x480 with ``cx = 320`` by 1/2 gives ``cx = 160``.
    """
    K = np.array(K, dtype=np.float64)
    K[:2] *= factor
    return K


# ----------------------------------------------------------------------------------------------
# rotations


def quat_to_rotmat(q) -> np.ndarray:
    """Rotation matrices from quaternions in TUM order ``(qx, qy, qz, qw)``.

    Args:
        q: [..., 4]; normalised here (ValueError if a norm is ~0 or non-finite).

    Returns:
        [..., 3, 3] float64 rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quat_to_rotmat: quaternions must be [..., 4], got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-8):
        raise ValueError("quat_to_rotmat: quaternion has zero or non-finite norm")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1)
    return R.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R) -> np.ndarray:
    """Quaternions ``(qx, qy, qz, qw)`` (TUM order, ``qw >= 0``) from rotation matrices [..., 3, 3].

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotmat_to_quat: rotations must be [..., 3, 3], got shape {R.shape}")
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = -q if q[3] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def orthonormality_error(R) -> float:
    """``||R^T R - I||_F`` of a 3x3 matrix (0 for an exact rotation or reflection)."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.linalg.norm(R.T @ R - np.eye(3)))


def orthonormalize_rotation(R, tol: float = ROTATION_TOL, *, what: str = "rotation") -> np.ndarray:
    """Nearest exact rotation (SVD, Frobenius sense) to ``R``, if ``R`` is close to one.

    Args:
        R: [3, 3] near-rotation (e.g. a pose file's upper-left block, orthonormal to ~1e-4).
        tol: accepted ``||R^T R - I||_F``; beyond it the matrix is refused.
        what: names the source (file, line) in the error message.

    Returns:
        [3, 3] float64 rotation with ``det = +1``.

    Raises:
        ValueError: non-finite entries, ``||R^T R - I||_F > tol`` (scaled, sheared, garbage), or
            ``det(R) < 0`` (a reflection, e.g. a handedness mix-up).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"{what}: rotation must be 3x3, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{what}: rotation contains NaN or inf")
    err = orthonormality_error(R)
    if err > tol:
        raise ValueError(f"{what}: not a rotation: ||R^T R - I||_F = {err:.3g} > tolerance {tol:g}")
    if np.linalg.det(R) <= 0:
        raise ValueError(f"{what}: not a rotation: det(R) = {np.linalg.det(R):.3g} (a reflection)")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def opengl_to_opencv(c2w) -> np.ndarray:
    """Convert a camera-to-world pose from OpenGL camera axes (x right, y up, z back) to OpenCV
    (x right, y down, z forward): flip the camera's y and z axes, i.e. negate columns 1 and 2 of
    the rotation.  Works on [..., 4, 4]; its own inverse (see :func:`opencv_to_opengl`)."""
    out = np.array(c2w, dtype=np.float64)
    out[..., :3, 1:3] *= -1.0
    return out


def opencv_to_opengl(c2w) -> np.ndarray:
    """Inverse of :func:`opengl_to_opencv` (the same column flip)."""
    return opengl_to_opencv(c2w)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world pose at ``eye`` looking at ``target``, with world ``up`` pointing up
    in the image (camera y = down is ``-up`` projected).  Float64 [4, 4]."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= n
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


# ----------------------------------------------------------------------------------------------
# pose errors (paper Sec. IV)


def rotation_error_deg(c2w_est, c2w_gt) -> np.ndarray:
    """Angle in degrees of ``R_est R_gt^T`` for poses [..., 4, 4] (or rotations [..., 3, 3])."""
    Re = np.asarray(c2w_est, dtype=np.float64)[..., :3, :3]
    Rg = np.asarray(c2w_gt, dtype=np.float64)[..., :3, :3]
    M = Re @ np.swapaxes(Rg, -1, -2)
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    # atan2 of (sin, cos) stays accurate for tiny angles, where arccos of ~1 loses precision
    sin = 0.5 * np.linalg.norm(np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                                         M[..., 1, 0] - M[..., 0, 1]], -1), axis=-1)
    return np.degrees(np.arctan2(sin, cos))


def translation_error(c2w_est, c2w_gt) -> np.ndarray:
    """Distance (metres) between camera centres of camera-to-world poses [..., 4, 4]."""
    te = np.asarray(c2w_est, dtype=np.float64)[..., :3, 3]
    tg = np.asarray(c2w_gt, dtype=np.float64)[..., :3, 3]
    return np.linalg.norm(te - tg, axis=-1)


def pose_errors(c2w_est, c2w_gt) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation error in degrees, translation error in metres)`` for poses [..., 4, 4]."""
    return rotation_error_deg(c2w_est, c2w_gt), translation_error(c2w_est, c2w_gt)


def scene_up(train_c2w: np.ndarray) -> np.ndarray:
    """[3] unit world "up" estimated from camera-to-world poses [N, 4, 4]: the mean of the cameras'
    ``-y`` axes (OpenCV y points down in the image; hand-held and robot cameras are mostly upright)."""
    up = -np.asarray(train_c2w, dtype=np.float64)[:, :3, 1].mean(0)
    n = np.linalg.norm(up)
    if n < 1e-6:
        raise ValueError("scene_up: the training cameras have no consistent up direction")
    return up / n
