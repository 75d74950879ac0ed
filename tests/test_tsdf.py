"""TSDF fusion and ray casting (fastunc.tsdf) against independent references: a per-voxel loop of
the projective TSDF update, and the analytic depth of planes seen from new poses."""

from types import SimpleNamespace

import numpy as np
import pytest

from fastunc.geometry import look_at
from fastunc.tsdf import MAX_VOXELS, depth_agreement, fuse_tsdf

K = np.array([[60.0, 0, 32.0], [0, 60.0, 24.0], [0, 0, 1]])
H, W = 48, 64


def _plane_depth(c2w, n, d, K=K, H=H, W=W):
    """Z-depth [H, W] of the plane {x : n·x = d} seen from c2w (0 where the ray misses / faces away)."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    dcam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    dw = dcam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    s = (d - n @ o) / (dw @ n)  # point = o + s * dw, and dw has camera z = 1, so s is the z-depth
    return np.where(s > 0, s, 0.0)


def _frame(c2w, depth):
    return SimpleNamespace(depth=depth.astype(np.float32), K=K, c2w=c2w)


def _reference_integrate(tsdf, weight, origin, voxel, trunc, depth, K, c2w):
    """Plain per-voxel loop of the projective TSDF update (Curless & Levoy / KinectFusion)."""
    w2c = np.linalg.inv(c2w)
    Hd, Wd = depth.shape
    for i, j, k in np.ndindex(*tsdf.shape):
        p = origin + voxel * np.array([i, j, k])
        pc = w2c[:3, :3] @ p + w2c[:3, 3]
        if pc[2] <= 1e-6:
            continue
        u = int(np.floor(K[0, 0] * pc[0] / pc[2] + K[0, 2]))
        v = int(np.floor(K[1, 1] * pc[1] / pc[2] + K[1, 2]))
        if not (0 <= u < Wd and 0 <= v < Hd) or depth[v, u] <= 0:
            continue
        sdf = depth[v, u] - pc[2]
        if sdf < -trunc:
            continue
        val = min(1.0, sdf / trunc)
        tsdf[i, j, k] = (tsdf[i, j, k] * weight[i, j, k] + val) / (weight[i, j, k] + 1)
        weight[i, j, k] += 1


def test_integrate_matches_per_voxel_reference():
    rng = np.random.default_rng(1)
    frames = []
    for _ in range(3):
        eye = np.array([0.5, 0.4, -1.0]) + rng.uniform(-0.2, 0.2, 3)
        c2w = look_at(eye, np.array([0.5, 0.4, 0.6]) + rng.uniform(-0.1, 0.1, 3), up=(0, -1, 0))
        depth = rng.uniform(1.0, 2.2, (12, 16))
        depth[rng.random((12, 16)) < 0.2] = 0.0  # invalid pixels
        frames.append(SimpleNamespace(depth=depth.astype(np.float32), K=K / 4 * np.array([[1], [1], [4]]), c2w=c2w))
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.8, 1.2])
    vol = fuse_tsdf(frames, voxel=0.2, trunc=0.3, bounds=(lo, hi))
    ref_t, ref_w = np.ones(vol.shape), np.zeros(vol.shape)
    for f in frames:
        _reference_integrate(ref_t, ref_w, lo, 0.2, 0.3, f.depth.astype(np.float64), f.K, f.c2w)
    assert ref_w.sum() > 20  # the test looks at something
    np.testing.assert_array_equal(vol.weight.numpy(), ref_w)
    np.testing.assert_allclose(vol.tsdf.numpy(), ref_t, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_raycast_recovers_a_plane_from_new_poses(seed):
    rng = np.random.default_rng(seed)
    # a tilted wall n·x = d, seen by three cameras in front of it
    n = np.array([0.1, -0.05, 1.0]) + rng.uniform(-0.05, 0.05, 3)
    n /= np.linalg.norm(n)
    d = 2.0
    poses = [look_at(np.array([x, y, 0.0]), np.array([x, y, 2.0]), up=(0, -1, 0))
             for x, y in ((0.0, 0.0), (0.3, 0.1), (-0.3, -0.1))]
    frames = [_frame(c, _plane_depth(c, n, d)) for c in poses]
    vol = fuse_tsdf(frames, voxel=0.03, bounds=(np.array([-1.5, -1.2, 0.5]), np.array([1.5, 1.2, 2.8])))
    for _ in range(3):  # new poses: moved and rotated
        eye = rng.uniform(-0.2, 0.2, 3) + np.array([0, 0, 0.3])
        c2w = look_at(eye, np.array([0.0, 0.0, 2.0]) + rng.uniform(-0.3, 0.3, 3), up=(0, -1, 0))
        z = vol.raycast(K, c2w, H, W)
        ref = _plane_depth(c2w, n, d)
        hit = z > 0
        assert hit.mean() > 0.8
        err = np.abs(z[hit] - ref[hit])
        # sub-millimetre in the bulk (measured 0.3-0.5 mm median, 1.3-2.2 mm p99); the rare worst pixel
        # sits at the edge of the observed region, where the fused band is one frame thin (measured <= 11 mm)
        assert np.median(err) < 1e-3 and np.percentile(err, 99) < 5e-3 and err.max() < vol.voxel, \
            (np.median(err), np.percentile(err, 99), err.max())


def test_raycast_misses_unobserved_space_and_stops_at_the_first_surface():
    # a wall at z = 2 seen only through the left half of the image; a box face at z = 1.2 in front of part of it
    c2w = np.eye(4)
    depth = _plane_depth(c2w, np.array([0, 0, 1.0]), 2.0)
    depth[:, W // 2:] = 0.0  # never observed
    vol = fuse_tsdf([_frame(c2w, depth)], voxel=0.03, bounds=(np.array([-1.2, -1.0, 0.5]), np.array([1.2, 1.0, 2.5])))
    z = vol.raycast(K, c2w, H, W)
    assert (z[:, W // 2 + 2:] == 0).all()  # no surface where nothing was seen (a margin for the trilinear stencil)
    np.testing.assert_allclose(z[2:-2, 2: W // 2 - 2], 2.0, atol=3e-3)  # (the frustum's edge pixels: stencil)
    near = depth.copy()
    near[10:30, 5:20] = 1.2
    vol2 = fuse_tsdf([_frame(c2w, near)], voxel=0.03, bounds=(np.array([-1.2, -1.0, 0.5]), np.array([1.2, 1.0, 2.5])))
    z2 = vol2.raycast(K, c2w, H, W)
    np.testing.assert_allclose(z2[14:26, 9:16], 1.2, atol=3e-3)  # the nearer surface, not the wall behind
    # looking away from everything: no hits at all
    away = look_at(np.zeros(3), np.array([0.0, 0.0, -1.0]), up=(0, -1, 0))
    assert (vol.raycast(K, away, H, W) == 0).all()


def test_depth_agreement_and_bad_input():
    a = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 2.0]])
    b = np.array([[1.04, 1.2, 1.0], [0.0, 1.96, 2.06]])
    np.testing.assert_array_equal(depth_agreement(a, b, 0.05), [[True, False, False], [False, True, False]])
    with pytest.raises(ValueError, match="no frames"):
        fuse_tsdf([])
    f = _frame(np.eye(4), np.ones((H, W)))
    with pytest.raises(ValueError, match="exceed"):
        fuse_tsdf([f], voxel=0.001, bounds=(np.zeros(3), np.full(3, 10.0)))
    assert MAX_VOXELS > 0
    with pytest.raises(ValueError, match="empty bounds"):
        fuse_tsdf([f], bounds=(np.zeros(3), np.zeros(3)))
    vol = fuse_tsdf([f], voxel=0.1, bounds=(np.array([-1.0, -1, 0]), np.array([1.0, 1, 2])))
    with pytest.raises(ValueError, match="depth"):
        vol.integrate(np.ones(5), K, np.eye(4))
