"""Tests for fastunc.geometry: rays, (back-)projection, quaternions, rotations, pose errors."""

import numpy as np
import pytest

from fastunc import geometry as g

K = np.array([[50.0, 0.0, 16.0], [0.0, 55.0, 12.0], [0.0, 0.0, 1.0]])
H, W = 24, 32


def random_rotation(rng):
    q = rng.normal(size=4)
    return g.quat_to_rotmat(q / np.linalg.norm(q))


def random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.normal(size=3)
    return T


def test_pixel_rays_centre_pixel_and_units():
    c2w = np.eye(4)
    o, d, dz = g.pixel_rays(K, c2w, H, W)
    assert o.shape == d.shape == (H * W, 3) and dz.shape == (H * W,)
    assert o.dtype == d.dtype == dz.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    # pixel (v=0, u=0) has centre (0.5, 0.5): direction ((0.5-cx)/fx, (0.5-cy)/fy, 1) normalised
    e = np.array([(0.5 - 16) / 50, (0.5 - 12) / 55, 1.0])
    np.testing.assert_allclose(d[0], e / np.linalg.norm(e), atol=1e-6)
    np.testing.assert_allclose(dz, d[:, 2], atol=1e-7)  # identity pose: world z == camera z


def test_rays_hit_backprojected_points():
    rng = np.random.default_rng(0)
    c2w = random_pose(rng)
    depth = rng.uniform(0.5, 4.0, size=(H, W)).astype(np.float32)
    o, d, dz = g.pixel_rays(K, c2w, H, W)
    pts = g.backproject(depth, K, c2w).reshape(-1, 3)
    t = depth.reshape(-1) / dz
    np.testing.assert_allclose(o + t[:, None] * d, pts, atol=1e-4)
    # and projecting those points back gives pixel centres and the same depth
    uv, z = g.project(pts, K, c2w)
    v, u = np.divmod(np.arange(H * W), W)
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], -1), atol=1e-3)
    np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-5)


def test_pixel_rays_torch_matches_numpy():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    c2w = random_pose(rng)
    o, d, dz = g.pixel_rays(K, c2w, H, W)
    ot, dt, dzt = g.pixel_rays_torch(K, c2w, H, W)
    np.testing.assert_allclose(ot.numpy(), o, atol=1e-5)
    np.testing.assert_allclose(dt.numpy(), d, atol=1e-5)
    np.testing.assert_allclose(dzt.numpy(), dz, atol=1e-6)
    batched = torch.as_tensor(np.stack([c2w, np.eye(4)]), dtype=torch.float32)
    ob, db, _ = g.pixel_rays_torch(K, batched, H, W)
    assert ob.shape == db.shape == (2, H * W, 3)
    np.testing.assert_allclose(db[0].numpy(), d, atol=1e-5)


def test_backproject_invalid_is_nan_and_camera_frame():
    depth = np.ones((H, W), np.float32)
    depth[3, 4] = 0.0
    depth[5, 6] = np.nan
    pts = g.backproject(depth, K)
    assert pts.shape == (H, W, 3) and pts.dtype == np.float32
    assert np.isnan(pts[3, 4]).all() and np.isnan(pts[5, 6]).all()
    assert np.isfinite(pts[0, 0]).all()
    np.testing.assert_allclose(pts[..., 2][np.isfinite(pts[..., 2])], 1.0)
    with pytest.raises(ValueError, match="depth"):
        g.backproject(np.ones((2, 3, 4)), K)


def test_project_behind_camera_is_nan():
    uv, z = g.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]), K)
    assert np.isnan(uv[0]).all() and z[0] == -1.0
    np.testing.assert_allclose(uv[1], [16.0, 12.0])


def test_scale_intrinsics_pixel_centres():
    # a 640x480 image with cx=320 downscaled by 2 has cx=160: the image centre stays the centre
    K0 = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    K1 = g.scale_intrinsics(K0, 0.5)
    np.testing.assert_allclose(K1, [[292.5, 0, 160], [0, 292.5, 120], [0, 0, 1]])
    # a 2x2 block of fine pixels maps to one coarse pixel whose centre is the block's centre
    uv_coarse, _ = g.project(np.array([0.3, -0.2, 1.7]), K1)
    uv_fine, _ = g.project(np.array([0.3, -0.2, 1.7]), K0)
    np.testing.assert_allclose(uv_coarse * 2, uv_fine)


def test_quaternion_round_trip_and_known_values():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    R = g.quat_to_rotmat(q)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.rotmat_to_quat(R), q, atol=1e-10)
    # 90 degrees about z in TUM order (qx qy qz qw): x -> y
    Rz = g.quat_to_rotmat([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # 180-degree rotations (trace = -1) take the non-trace branches
    for axis in np.eye(3):
        R180 = g.quat_to_rotmat(np.append(axis, 0.0))
        np.testing.assert_allclose(g.quat_to_rotmat(g.rotmat_to_quat(R180)), R180, atol=1e-12)
    with pytest.raises(ValueError, match="norm"):
        g.quat_to_rotmat([0, 0, 0, 0])


def test_orthonormalize_rotation_tolerance():
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    noisy = R + 1e-4 * rng.normal(size=(3, 3))  # like real 7-Scenes poses
    Rn = g.orthonormalize_rotation(noisy)
    assert g.orthonormality_error(Rn) < 1e-12 and np.linalg.det(Rn) > 0
    assert np.abs(Rn - R).max() < 1e-3
    with pytest.raises(ValueError, match="not a rotation"):
        g.orthonormalize_rotation(1.1 * R)  # scaled
    with pytest.raises(ValueError, match="reflection"):
        g.orthonormalize_rotation(R @ np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="NaN"):
        g.orthonormalize_rotation(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="my.txt:3"):
        g.orthonormalize_rotation(2 * R, what="my.txt:3")


def test_check_pose_and_intrinsics():
    T = g.check_pose(np.eye(4)[:3])  # 3x4 accepted
    np.testing.assert_array_equal(T, np.eye(4))
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        g.check_pose(bad)
    bad = np.eye(4)
    bad[3, 0] = 1
    with pytest.raises(ValueError, match="last row"):
        g.check_pose(bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        g.check_intrinsics(np.where(np.eye(3) > 0, np.nan, 0))
    with pytest.raises(ValueError, match="positive"):
        g.check_intrinsics(np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="3x3"):
        g.check_intrinsics(np.eye(4))


def test_opengl_opencv_is_an_involution_and_flips_axes():
    rng = np.random.default_rng(4)
    T = random_pose(rng)
    np.testing.assert_allclose(g.opencv_to_opengl(g.opengl_to_opencv(T)), T)
    gl = g.opengl_to_opencv(T)
    # OpenCV "forward" (+z) is OpenGL "-z"; the camera centre is unchanged
    np.testing.assert_allclose(gl[:3, 2], -T[:3, 2])
    np.testing.assert_allclose(gl[:3, 3], T[:3, 3])
    assert np.linalg.det(gl[:3, :3]) > 0


def test_look_at():
    T = g.look_at([1.0, 2.0, 1.5], [1.0, 5.0, 1.5], up=(0, 0, 1))
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="parallel"):
        g.look_at([0, 0, 0], [0, 0, 1], up=(0, 0, 1))


def test_pose_errors():
    rng = np.random.default_rng(5)
    T = random_pose(rng)
    delta = np.eye(4)
    delta[:3, :3] = g.quat_to_rotmat([np.sin(np.radians(5) / 2), 0, 0, np.cos(np.radians(5) / 2)])
    est = delta @ T  # rotate by 5 deg about world x (camera centre moves too)
    est[:3, 3] = T[:3, 3] + [0.03, 0.04, 0.0]
    r, t = g.pose_errors(est, T)
    assert r == pytest.approx(5.0, abs=1e-9) and t == pytest.approx(0.05, abs=1e-12)
    # tiny angles are accurate; batched shapes work
    delta[:3, :3] = g.quat_to_rotmat([np.sin(np.radians(1e-5) / 2), 0, 0, np.cos(np.radians(1e-5) / 2)])
    r2 = g.rotation_error_deg(np.stack([delta @ T, T]), np.stack([T, T]))
    np.testing.assert_allclose(r2, [1e-5, 0.0], atol=1e-9)
    np.testing.assert_allclose(g.invert_pose(T) @ T, np.eye(4), atol=1e-12)


# ----------------------------------------------------------------------------------------------
# rigid fit (Kabsch / Umeyama without scale)


def test_rigid_fit_recovers_known_transform_exactly_and_under_noise():
    rng = np.random.default_rng()  # fresh inputs every run: the fit is exact for any of them
    for _ in range(5):
        T = random_pose(rng)
        src = rng.normal(size=(int(rng.integers(3, 50)), 3))
        dst = g.transform_points(T, src)
        est = g.rigid_fit(src, dst)
        np.testing.assert_allclose(est, T, atol=1e-9)
        assert np.isclose(np.linalg.det(est[:3, :3]), 1.0)
    # 1 mm noise on 500 points: the estimate is within a fraction of a mm / of a milli-degree
    T = random_pose(rng)
    src = rng.uniform(-2, 2, size=(500, 3))
    dst = g.transform_points(T, src) + rng.normal(scale=1e-3, size=(500, 3))
    r_err, t_err = g.pose_errors(g.rigid_fit(src, dst), T)
    assert t_err < 5e-4 and r_err < 0.01


def test_rigid_fit_weights_select_the_weighted_points():
    rng = np.random.default_rng()
    T1, T2 = random_pose(rng), random_pose(rng)
    src = rng.normal(size=(40, 3))
    dst = np.concatenate([g.transform_points(T1, src[:20]), g.transform_points(T2, src[20:])])
    w = np.r_[np.ones(20), np.zeros(20)]
    np.testing.assert_allclose(g.rigid_fit(src, dst, w), T1, atol=1e-9)  # zero weight: ignored
    np.testing.assert_allclose(g.rigid_fit(src, dst, 1 - w), T2, atol=1e-9)
    # integer weights are repetitions: weight 3 on a point == that point three times
    w = rng.integers(1, 4, size=40).astype(float)
    np.testing.assert_allclose(g.rigid_fit(src, dst, w), g.rigid_fit(np.repeat(src, w.astype(int), 0),
                                                                    np.repeat(dst, w.astype(int), 0)), atol=1e-9)


def test_rigid_fit_reflection_gives_the_best_proper_rotation():
    rng = np.random.default_rng()
    # planar points mirrored in x: a 180° turn about y maps them exactly, and that is what comes out
    src = np.c_[rng.normal(size=(10, 2)), np.zeros(10)]
    dst = src * [-1.0, 1.0, 1.0]
    T = g.rigid_fit(src, dst)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    np.testing.assert_allclose(g.transform_points(T, src), dst, atol=1e-9)
    # a mirrored 3-D cloud has no exact rotation: the fit is a rotation and no small turn improves it
    src = rng.normal(size=(30, 3)) * [3.0, 2.0, 1.0]
    dst = src * [1.0, 1.0, -1.0]
    T = g.rigid_fit(src, dst)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0) and g.orthonormality_error(T[:3, :3]) < 1e-12

    def cost(M):
        return float(((g.transform_points(M, src) - dst) ** 2).sum())

    for _ in range(20):  # turns of ~0.5° about random axes through the centroid
        d = np.eye(4)
        d[:3, :3] = g.quat_to_rotmat(np.r_[rng.normal(scale=0.005, size=3), 1.0])
        c = dst.mean(0)
        d[:3, 3] = c - d[:3, :3] @ c
        assert cost(d @ T) >= cost(T) - 1e-9


def test_rigid_fit_degenerate_and_bad_input():
    rng = np.random.default_rng()
    line = np.outer(rng.normal(size=6), rng.normal(size=3)) + rng.normal(size=3)  # collinear
    T = random_pose(rng)
    with pytest.raises(ValueError, match="degenerate"):
        g.rigid_fit(line, g.transform_points(T, line))
    with pytest.raises(ValueError, match="degenerate"):
        g.rigid_fit(np.ones((4, 3)), rng.normal(size=(4, 3)))  # coincident source points
    pts = rng.normal(size=(5, 3))
    with pytest.raises(ValueError, match="degenerate"):  # only two points carry weight
        g.rigid_fit(pts, pts, [1.0, 1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="at least 3"):
        g.rigid_fit(pts[:2], pts[:2])
    with pytest.raises(ValueError, match="src_N3"):
        g.rigid_fit(pts[:, :2], pts[:, :2])
    with pytest.raises(ValueError, match="dst_N3"):
        g.rigid_fit(pts, pts[:4])
    with pytest.raises(ValueError, match="NaN"):
        g.rigid_fit(np.where(np.eye(5, 3) > 0, np.nan, pts), pts)
    with pytest.raises(ValueError, match="weights"):
        g.rigid_fit(pts, pts, -np.ones(5))
    with pytest.raises(ValueError, match="weights"):
        g.rigid_fit(pts, pts, np.ones(4))


def test_rigid_fit_batched_matches_single_fits_and_flags_degenerate():
    rng = np.random.default_rng()
    src = rng.normal(size=(7, 3, 3))
    src[2] = np.outer([0.0, 1.0, 2.0], rng.normal(size=3))  # a collinear triplet
    Ts = np.stack([random_pose(rng) for _ in range(7)])
    dst = np.einsum("bij,bnj->bni", Ts[:, :3, :3], src) + Ts[:, None, :3, 3]
    T, ok = g.rigid_fit_batched(src, dst)
    assert T.shape == (7, 4, 4) and ok.shape == (7,)
    assert list(ok) == [True, True, False, True, True, True, True]
    np.testing.assert_allclose(T[ok], Ts[ok], atol=1e-9)


def _plane_and_pillar_depth(cx: float, Kp, hw, wall_z=2.0, pillar_z=1.85, pillar_x=(0.2, 0.4)):
    """z-depth of a camera at (cx, 0, 0) looking along world +z: a wall at ``wall_z`` and, in front of
    it, a pillar (a plane patch at ``pillar_z`` spanning ``pillar_x`` in world x)."""
    Hh, Ww = hw
    u = np.arange(Ww) + 0.5
    x_dir = (u - Kp[0, 2]) / Kp[0, 0]  # world-x offset per metre of depth
    xp = cx + x_dir * pillar_z
    row = np.where((xp >= pillar_x[0]) & (xp <= pillar_x[1]), pillar_z, wall_z)
    return np.tile(row, (Hh, 1)).astype(np.float32)


def _wall_and_pillar_pair():
    """Two cameras 0.6 m apart along world x, both looking along +z at the wall and pillar:
    ``(K, (H, W), c2w_a, c2w_b, depth_a, depth_b)``."""
    Kp = np.array([[120.0, 0.0, 64.0], [0.0, 120.0, 24.0], [0.0, 0.0, 1.0]])
    hw = (48, 128)
    A, B = np.eye(4), np.eye(4)
    B[0, 3] = 0.6
    return Kp, hw, A, B, _plane_and_pillar_depth(0.0, Kp, hw), _plane_and_pillar_depth(0.6, Kp, hw)


def test_depth_residuals_exact_views_agree_and_occlusions_are_left_out():
    Kp, hw, A, B, da, db = _wall_and_pillar_pair()
    r = g.depth_residuals(da, Kp, A, db, Kp, B)
    assert r.size > 0.5 * da.size  # most of A's wall is seen by B
    exact = np.abs(r) < 1e-6
    # all exact but the pixels that straddle the pillar's two vertical edges in B (nearest pixel:
    # the residual is the step, 15 cm): at most two per edge and image row
    assert (~exact).sum() <= 4 * hw[0]
    np.testing.assert_allclose(np.abs(r[~exact]), 0.15, atol=1e-6)
    # Without the forward-backward check, wall points of A hidden behind the pillar in B are
    # compared with the pillar: residuals of +15 cm (inside max_abs), a band of them.
    r_all = g.depth_residuals(da, Kp, A, db, Kp, B, max_px=np.inf)
    hidden = r_all.size - r.size
    assert hidden >= hw[0] and np.sum(np.isclose(r_all, 0.15, atol=1e-6)) >= hidden
    # ... and beyond max_abs they are dropped too (with the edge pixels).
    assert g.depth_residuals(da, Kp, A, db, Kp, B, max_px=np.inf, max_abs=0.1).size == exact.sum()


def test_depth_residuals_show_a_pose_error_along_the_optical_axis():
    Kp, hw, A, B, da, db = _wall_and_pillar_pair()
    B_wrong = B.copy()
    B_wrong[2, 3] = 0.03  # B believed 3 cm further forward than it was
    r = g.depth_residuals(da, Kp, A, db, Kp, B_wrong, max_px=3.0)
    assert r.size > 0.3 * da.size
    assert abs(np.median(r) + 0.03) < 1e-6  # A's surface is 3 cm closer to where B is believed to be
    with pytest.raises(Exception):
        g.depth_residuals(np.zeros(5), Kp, A, db, Kp, B)


def _wall_colour(depth, Kp, c2w):
    """[H, W, 3] float colour painted on the world points of ``depth``: smooth in world x, the pillar bluer."""
    X = g.backproject(depth, Kp, c2w)
    pillar = np.isclose(X[..., 2], 1.85, atol=1e-3)
    return np.stack([0.5 + 0.4 * np.sin(3.0 * X[..., 0]), np.full(depth.shape, 0.5), 0.3 + 0.4 * pillar],
                    -1).astype(np.float32)


def test_color_agreement_exact_colours_agree_where_seen_and_occlusions_are_not_seen():
    Kp, hw, A, B, da, db = _wall_and_pillar_pair()
    ca, cb = _wall_colour(da, Kp, A), _wall_colour(db, Kp, B)
    seen, agree = g.color_agreement(ca, da, Kp, A, [(cb, db, Kp, B)], tol=0.05, blur_px=0)
    assert seen.shape == hw and seen.mean() > 0.5
    assert not (agree & ~seen).any()
    assert (seen & ~agree).sum() <= 4 * hw[0]  # at most the pixels that straddle an edge
    # A's wall behind the pillar in B is not seen (B's depth there is the pillar's, 15 cm nearer):
    # a band of columns, checked against the geometry: their rays to B cross the pillar's x-range
    X = g.backproject(da, Kp, A)
    s = 1.0 - 1.85 / X[..., 2]  # the segment from the wall point to B (at x = 0.6) reaches z = 1.85 at s
    x_at_pillar = X[..., 0] + (0.6 - X[..., 0]) * s
    hidden = (da == 2.0) & (x_at_pillar > 0.21) & (x_at_pillar < 0.39)
    assert hidden.sum() >= hw[0] and not seen[hidden].any()
    # an exposure offset of the real frame changes nothing; a wrong patch of the view is caught
    _, agree_exp = g.color_agreement(ca, da, Kp, A, [(np.clip(cb + 0.1, 0, 1), db, Kp, B)], tol=0.05, blur_px=0)
    assert (agree_exp == agree).mean() > 0.99
    wrong = ca.copy()
    wrong[10:20, 80:100, 0] += 0.5
    _, agree_w = g.color_agreement(wrong, da, Kp, A, [(cb, db, Kp, B)], tol=0.05, blur_px=0)
    patch = np.zeros(hw, bool)
    patch[10:20, 80:100] = True
    assert seen[patch].all() and not agree_w[patch].any()
    np.testing.assert_array_equal(agree_w[~patch], agree[~patch])


def test_color_agreement_inputs():
    Kp, hw, A, B, da, db = _wall_and_pillar_pair()
    ca, cb = _wall_colour(da, Kp, A), _wall_colour(db, Kp, B)
    as_u8 = lambda c: np.round(c * 255).astype(np.uint8)  # noqa: E731
    _, agree_f = g.color_agreement(ca, da, Kp, A, [(cb, db, Kp, B)], tol=0.05, blur_px=0)
    _, agree_u = g.color_agreement(as_u8(ca), da, Kp, A, [(as_u8(cb), db, Kp, B)], tol=0.05, blur_px=0)
    assert (agree_f == agree_u).mean() > 0.99  # 8-bit input is read as 0..255
    seen, agree = g.color_agreement(ca, da, Kp, A, [], tol=0.05)
    assert not seen.any() and not agree.any()  # no frames: nothing verified
    no_depth = da.copy()
    no_depth[:, :30] = 0.0
    no_depth[:, 30:40] = np.nan
    seen, _ = g.color_agreement(ca, no_depth, Kp, A, [(cb, db, Kp, B)], tol=0.05, blur_px=0)
    assert not seen[:, :40].any()
