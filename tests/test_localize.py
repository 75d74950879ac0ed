"""RANSAC-PnP, correspondence selection, error metrics and plots of fastunc.localize."""

import cv2
import numpy as np
import pytest

from fastunc.geometry import look_at, pose_errors, project
from fastunc.localize import (
    LocalizeConfig,
    plot_cdf,
    plot_trajectory,
    ransac_pnp,
    select_correspondences,
    summarize_errors,
)

K = np.array([[262.5, 0, 160.0], [0, 262.5, 120.0], [0, 0, 1]])


def _synthetic_correspondences(rng, n=600, outlier_frac=0.5):
    c2w = look_at([0.3, -0.2, -0.5], [0.1, 0.2, 3.0], up=(0, -1, 0))
    # points in front of the camera: random pixels at random depths
    uv = rng.uniform([0, 0], [320, 240], size=(n, 2))
    z = rng.uniform(1.0, 4.0, size=n)
    cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    n_out = int(outlier_frac * n)
    bad = rng.permutation(n)[:n_out]
    world[bad] += rng.normal(scale=1.0, size=(n_out, 3))  # metres off: gross outliers
    return uv, world, c2w, bad


def test_ransac_pnp_recovers_pose_with_half_outliers():
    rng = np.random.default_rng(0)
    uv, world, c2w, bad = _synthetic_correspondences(rng)
    res = ransac_pnp(uv, world, K, reproj_px=2.0, seed=0)
    assert res.ok
    r_err, t_err = pose_errors(res.c2w, c2w)
    assert t_err <= 1e-3 and r_err <= 0.01
    # the inliers are (almost exactly) the clean points
    clean = np.ones(len(uv), bool)
    clean[bad] = False
    assert (res.inliers & ~clean).sum() <= 5 and (res.inliers & clean).sum() >= 0.99 * clean.sum()
    assert res.seconds > 0


def test_ransac_pnp_pixel_convention():
    # the 2D points are continuous pixel coordinates of the same convention as K (centres at u + 0.5)
    rng = np.random.default_rng(1)
    c2w = look_at([0, 0, 0], [0, 0, 1], up=(0, -1, 0))
    world = rng.uniform([-1, -1, 2], [1, 1, 4], size=(100, 3))
    uv, _ = project(world, K, c2w)
    res = ransac_pnp(uv, world, K, reproj_px=1.0)
    r_err, t_err = pose_errors(res.c2w, c2w)
    assert t_err < 1e-6 and r_err < 1e-5


def test_ransac_pnp_failure_modes():
    rng = np.random.default_rng(2)
    res = ransac_pnp(rng.uniform(0, 100, (5, 2)), np.full((5, 3), np.nan), K)
    assert not res.ok and np.array_equal(res.c2w, np.eye(4))
    res = ransac_pnp(rng.uniform(0, 320, (200, 2)), rng.normal(size=(200, 3)) + [0, 0, 3], K, reproj_px=0.5)
    assert not res.ok  # pure noise: too few inliers
    with pytest.raises(ValueError, match="pixels"):
        ransac_pnp(np.zeros((4, 2)), np.zeros((5, 3)), K)


def test_select_correspondences():
    unc = np.array([5.0, 1.0, 3.0, 2.0, 4.0])
    assert list(select_correspondences(unc, 0.6, "confident")) == [1, 3, 2]
    assert list(select_correspondences(unc, 0.6, "uncertain")) == [4, 0]
    assert list(select_correspondences(unc, 0.6, "all")) == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="evidential"):
        select_correspondences(None, 0.6, "confident")
    with pytest.raises(ValueError, match="mode"):
        select_correspondences(unc, 0.6, "best")


def test_summarize_errors_known_values():
    t = np.array([0.01, 0.03, 0.06, 0.2, np.inf])  # metres
    r = np.array([1.0, 4.0, 1.0, 20.0, np.inf])
    s = summarize_errors(t, r)
    assert s["n_queries"] == 5 and s["n_failed"] == 1
    assert np.isclose(s["median_t_cm"], 6.0) and np.isclose(s["median_r_deg"], 4.0)
    assert np.isclose(s["mean_t_cm"], 7.5) and np.isclose(s["mean_r_deg"], 6.5)
    assert np.isclose(s["acc_2cm_2deg"], 20.0)
    assert np.isclose(s["acc_5cm_5deg"], 40.0)
    assert np.isclose(s["acc_10cm_10deg"], 60.0)


def test_pose_error_metrics_on_known_poses():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0]
    b[:3, 3] = [0.03, 0.04, 0.0]
    r_err, t_err = pose_errors(b, a)
    assert np.isclose(r_err, 3.0) and np.isclose(t_err, 0.05)


def test_config_validation():
    with pytest.raises(ValueError, match="mode"):
        LocalizeConfig(run="r", scene="s", mode="best")
    with pytest.raises(ValueError, match="keep"):
        LocalizeConfig(run="r", scene="s", keep=0.0)


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(3)
    t, r = rng.exponential(0.05, 30), rng.exponential(2.0, 30)
    t[0] = r[0] = np.inf
    p = plot_cdf(tmp_path / "cdf.png", {"a": (t, r), "b": (t * 2, r * 2)})
    img = cv2.imread(str(p))
    assert img is not None and img.shape[2] == 3 and img.std() > 0
    gt = np.stack([look_at([np.cos(a), np.sin(a), 0.0], [0, 0, 0.5]) for a in np.linspace(0, 3, 30)])
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.02, size=(30, 3))
    ok = np.ones(30, bool)
    ok[5] = False
    img = cv2.imread(str(plot_trajectory(tmp_path / "traj.png", gt, est, ok)))
    assert img is not None and img.shape == (640, 640, 3)
