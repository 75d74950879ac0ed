"""RANSAC-PnP, RANSAC-Kabsch (RGB-D), correspondence selection, error metrics and plots of
fastunc.localize; the ``--rgbd`` path end to end on a tiny demo run."""

import json

import cv2
import numpy as np
import pytest

from fastunc import cli
from fastunc import localize as loc
from fastunc.demo_scene import make_demo_scene
from fastunc.geometry import look_at, pose_errors, project, transform_points
from fastunc.localize import (
    LocalizeConfig,
    ransac_kabsch,
    ransac_pnp,
    select_correspondences,
    summarize_errors,
)
from fastunc.pipeline import PipelineConfig, stage_configs
from fastunc.scr_train import frame_targets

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


def _synthetic_3d3d(rng, n=1000, outlier_frac=0.5, noise_m=0.005):
    c2w = look_at(rng.normal(size=3), rng.normal(size=3) + [0, 0, 3], up=(0, -1, 0))
    cam = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(0.8, 4.0, n)]
    world = transform_points(c2w, cam) + rng.normal(scale=noise_m, size=(n, 3))
    bad = rng.permutation(n)[: int(outlier_frac * n)]
    world[bad] += rng.normal(scale=1.0, size=(len(bad), 3))  # metres off: gross outliers
    return cam, world, c2w, bad


def test_ransac_kabsch_recovers_pose_with_half_outliers():
    rng = np.random.default_rng()  # fresh inputs each run
    cam, world, c2w, bad = _synthetic_3d3d(rng)
    res = ransac_kabsch(cam, world, inlier_m=0.03, seed=int(rng.integers(1 << 30)))
    assert res.ok and np.isclose(np.linalg.det(res.c2w[:3, :3]), 1.0)
    r_err, t_err = pose_errors(res.c2w, c2w)
    assert t_err < 3e-3 and r_err < 0.2  # 5 mm noise on 500 inliers
    clean = np.ones(len(cam), bool)
    clean[bad] = False
    far = np.linalg.norm(world - transform_points(c2w, cam), axis=1) > 0.05
    assert not (res.inliers & far).any() and (res.inliers & clean).sum() >= 0.99 * clean.sum()
    # fast: the early stop needs ~52 hypotheses at 50 % inliers (log 0.001 / log(1 - 0.5^3)), so one batch of
    # 64 of the 1000 allowed is drawn; counted, not timed (a loaded host slows the clock, not the count)
    import fastunc.localize as loc

    drawn, real_fit = [], loc.rigid_fit_batched

    def counting(c_B, w_B):
        if c_B.shape[1] == 3:  # a batch of 3-point hypotheses (the refits take all inliers)
            drawn.append(c_B.shape[0])
        return real_fit(c_B, w_B)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(loc, "rigid_fit_batched", counting)
        again = ransac_kabsch(cam, world, inlier_m=0.03, iterations=1000, batch=64)
    assert again.ok and drawn == [64]


def test_ransac_kabsch_skips_invalid_depth_and_is_seeded():
    rng = np.random.default_rng()
    cam, world, c2w, _ = _synthetic_3d3d(rng, n=400, outlier_frac=0.3, noise_m=0.0)
    cam[::4] = np.nan  # invalid query depth
    a = ransac_kabsch(cam, world, inlier_m=0.01, seed=3)
    b = ransac_kabsch(cam, world, inlier_m=0.01, seed=3)
    assert a.ok and np.array_equal(a.c2w, b.c2w) and np.array_equal(a.inliers, b.inliers)
    assert not a.inliers[::4].any()
    r_err, t_err = pose_errors(a.c2w, c2w)
    assert t_err < 1e-6 and r_err < 1e-5


def test_ransac_kabsch_failure_modes():
    rng = np.random.default_rng(5)
    res = ransac_kabsch(np.full((50, 3), np.nan), rng.normal(size=(50, 3)))
    assert not res.ok and np.array_equal(res.c2w, np.eye(4)) and res.inliers.shape == (50,)
    res = ransac_kabsch(rng.normal(size=(300, 3)) * 3, rng.normal(size=(300, 3)) * 3, inlier_m=0.01)
    assert not res.ok  # unrelated point sets: too few inliers
    line = np.outer(np.arange(30.0), [1.0, 2.0, 3.0])
    assert not ransac_kabsch(line, line + 1.0, inlier_m=0.01).ok  # collinear: no rotation to find
    with pytest.raises(ValueError, match="world_N3"):
        ransac_kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="inlier_m"):
        ransac_kabsch(np.zeros((4, 3)), np.zeros((4, 3)), inlier_m=0.0)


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
    with pytest.raises(ValueError, match="solver"):
        LocalizeConfig(run="r", scene="s", solver="icp")
    with pytest.raises(ValueError, match="inlier_m"):
        LocalizeConfig(run="r", scene="s", inlier_m=-0.05)


def test_pipeline_localize_table_sets_the_solver():
    cfgs = stage_configs(PipelineConfig(scene="s", out="o", localize={"solver": "kabsch", "inlier_m": 0.05}))
    assert {c.solver for c in cfgs["localize"].values()} == {"kabsch"}
    assert {c.inlier_m for c in cfgs["localize"].values()} == {0.05}
    assert {c.solver for c in stage_configs(PipelineConfig(scene="s", out="o"))["localize"].values()} == {"pnp"}


# ----------------------------------------------------------------------------------------------
# RGB-D queries end to end


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """A demo scene (64x48: 8x6 output cells) and a 3-step E-SCRNet run on it."""
    root = tmp_path_factory.mktemp("rgbd")
    scene = make_demo_scene(root / "scene", width=64, height=48, n_train=8, n_test=4, supersample=1)
    run = root / "run"
    assert cli.main(["scr", "train", str(scene), "--out", str(run), "--steps", "3", "--every", "4",
                     "--downscale", "1", "--width", "8", "--batch-size", "2", "--threads", "1"]) == 0
    return scene, run


def test_cli_rgbd_end_to_end(demo_run, capsys):
    scene, run = demo_run
    assert cli.main(["localize", str(run), str(scene), "--rgbd", "--inlier-m", "0.08", "--no-plots",
                     "--threads", "1"]) == 0
    out = run / "localize-test-confident-rgbd"  # its own default folder: the RGB report stays
    rep = json.loads((out / "report.json").read_text())
    assert rep["solver"] == "kabsch" and rep["config"]["inlier_m"] == 0.08
    assert rep["summary"]["n_queries"] == 4 and rep["summary"]["mean_correspondences"] <= 29  # ceil(0.6 · 48)
    assert "kabsch" in (out / "report.md").read_text() and (out / "errors.tsv").is_file()
    assert cli.main(["localize", str(run), str(scene), "--no-plots", "--threads", "1"]) == 0
    rgb = json.loads((run / "localize-test-confident" / "report.json").read_text())
    assert rgb["solver"] == "pnp"


def test_rgbd_localizes_exactly_with_true_coordinates(demo_run, monkeypatch, tmp_path):
    """With the net replaced by the ground-truth scene coordinates of its output cells, both solvers
    find the query poses (so depth cells, prediction cells and pixels line up), and cells whose
    query depth is invalid are left out of the RGB-D correspondences."""
    scene, run = demo_run
    net_pred = loc.predict_frame
    frames = loc.query_frames(LocalizeConfig(run=str(run), scene=str(scene)), loc.load_checkpoint(run)[1])
    truth = {}  # id of the query's image -> [6, 8, 3] true world coordinates of its output cells
    for fr in frames:
        truth[id(fr.rgb)] = frame_targets(fr, np.zeros(3)).coords[4::8, 4::8]
        fr.depth = fr.depth.copy()
        fr.depth[:, :16] = 0.0  # the two left cell columns lose their depth
    rng = np.random.default_rng(0)

    def oracle(net, rgb, center):
        pred = net_pred(net, rgb, center)
        pred["coords"] = truth[id(rgb)].astype(np.float32)
        pred["epistemic"] = rng.uniform(0.1, 1.0, pred["epistemic"].shape).astype(np.float32)
        return pred

    monkeypatch.setattr(loc, "predict_frame", oracle)
    for solver in ("kabsch", "pnp"):
        cfg = LocalizeConfig(run=str(run), scene=str(scene), out=str(tmp_path / solver), solver=solver, mode="all",
                             reproj_px=1.0, inlier_m=0.01, plots=False, threads=1)
        rep = loc.run_localize(cfg, frames=frames)
        s = rep["summary"]
        assert s["n_failed"] == 0 and s["median_t_cm"] < 0.5 and s["median_r_deg"] < 0.5, (solver, s)
        n_valid = [int(np.isfinite(t[:, 2:]).all(-1).sum()) for t in truth.values()]  # 6x8 cells, 2 columns gone
        expected = np.mean(n_valid) if solver == "kabsch" else 48
        assert s["mean_correspondences"] == expected
