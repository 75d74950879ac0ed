"""RANSAC-PnP, RANSAC-Kabsch (RGB-D), correspondence selection, error metrics and plots of
fastunc.localize; the ``--rgbd`` path end to end on a tiny demo run."""

import json

import cv2
import numpy as np
import pytest

from fastunc import cli
from fastunc import localize as loc
from fastunc import localizer as lzr
from fastunc.demo_scene import make_demo_scene
from fastunc.geometry import look_at, pose_errors, project, transform_points
from fastunc.localizer import LocalizeConfig, summarize_errors
from fastunc.pose_solvers import ransac_kabsch, ransac_pnp, select_correspondences
from fastunc.stages import PipelineConfig, stage_configs
from fastunc.scr_data import frame_targets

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
    import fastunc.pose_solvers as solvers

    drawn, real_fit = [], solvers.rigid_fit_batched

    def counting(c_B, w_B):
        if c_B.shape[1] == 3:  # a batch of 3-point hypotheses (the refits take all inliers)
            drawn.append(c_B.shape[0])
        return real_fit(c_B, w_B)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(solvers, "rigid_fit_batched", counting)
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
    net_pred = lzr.predict_frame
    frames = loc.query_frames(LocalizeConfig(run=str(run), scene=str(scene)), lzr.load_checkpoint(run)[1])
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

    monkeypatch.setattr(lzr, "predict_frame", oracle)
    for solver in ("kabsch", "pnp"):
        cfg = LocalizeConfig(run=str(run), scene=str(scene), out=str(tmp_path / solver), solver=solver, mode="all",
                             reproj_px=1.0, inlier_m=0.01, plots=False, threads=1, calibrate=False)
        rep = loc.run_localize(cfg, frames=frames)
        s = rep["summary"]
        assert s["n_failed"] == 0 and s["median_t_cm"] < 0.5 and s["median_r_deg"] < 0.5, (solver, s)
        n_valid = [int(np.isfinite(t[:, 2:]).all(-1).sum()) for t in truth.values()]  # 6x8 cells, 2 columns gone
        expected = np.mean(n_valid) if solver == "kabsch" else 48
        assert s["mean_correspondences"] == expected


# ----------------------------------------------------------------------------------------------
# image queries: no pose, no depth, any size; the API; bad queries


def _oracle_in_order(monkeypatch, frames):
    """Replace the net by the true scene coordinates of ``frames``' output cells, query after query."""
    truth = [frame_targets(fr, np.zeros(3)).coords[4::8, 4::8].astype(np.float32) for fr in frames]
    calls = iter(range(10 ** 6))
    from fastunc.scr_predict import predict_frame as net_pred

    def oracle(net, rgb, center):
        pred = net_pred(net, rgb, center)
        assert rgb.shape[:2] == (48, 64)  # scaled back to the net's focal length
        pred["coords"] = truth[next(calls) % len(truth)]
        return pred

    monkeypatch.setattr(lzr, "predict_frame", oracle)


def test_image_folder_without_pose_or_depth_localizes(demo_run, monkeypatch, tmp_path, capsys):
    """The test frames as bare 2x-size colour images (no pose, no depth, no intrinsics): localized by the CLI
    and the API to their hidden ground truth; errors appear only for the one image given a pose file."""
    scene, run = demo_run
    frames = loc.query_frames(LocalizeConfig(run=str(run), scene=str(scene)), lzr.load_checkpoint(run)[1])
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, fr in enumerate(frames):
        big = cv2.resize(fr.rgb, (128, 96), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(photos / f"shot{i}.jpg" if i % 2 else photos / f"shot{i}.png"), big[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 100])
    _oracle_in_order(monkeypatch, frames)
    out = tmp_path / "out"
    assert cli.main(["localize", str(run), str(photos), "--out", str(out), "--no-calibration", "--threads", "1",
                     "--reproj-px", "1"]) == 0
    qs = json.loads((out / "queries.json").read_text())
    assert [q["name"] for q in qs] == [f"shot{i}" for i in range(4)]
    for q, fr in zip(qs, frames):
        assert q["ok"] and 0.0 <= q["confidence"] <= 1.0 and q["t95_m"] >= q["t68_m"] > 0
        r_err, t_err = pose_errors(np.array(q["c2w"]), fr.c2w)
        assert t_err < 0.005 and r_err < 0.5, (q["name"], t_err, r_err)
        assert "t_err_m" not in q
    rep = json.loads((out / "report.json").read_text())
    assert "median_t_cm" not in rep["summary"] and rep["uncertainty"] is None and not (out / "errors.tsv").exists()
    assert (out / "queries.tsv").read_text().count("\n") == 5 and (out / "poses.txt").is_file()
    # the API, from a path and from an array; and a pose file beside one image makes it a ground-truth query
    lz = lzr.Localizer.load(run, calibrate=False, reproj_px=1.0, threads=1)
    from fastunc import Localizer

    assert Localizer is lzr.Localizer
    est = lz.localize(str(photos / "shot0.png"))
    assert est.ok and est.inliers >= 10 and pose_errors(est.c2w, frames[0].c2w)[1] < 0.005
    np.savetxt(photos / "shot1.pose.txt", frames[1].c2w)
    _oracle_in_order(monkeypatch, frames)
    assert cli.main(["localize", str(run), str(photos / "shot*"), "--out", str(tmp_path / "out2"),
                     "--no-calibration", "--threads", "1", "--reproj-px", "1", "--no-plots"]) == 0
    rep = json.loads((tmp_path / "out2" / "report.json").read_text())
    assert rep["summary"]["n_with_ground_truth"] == 1 and rep["summary"]["median_t_cm"] < 0.5


def test_bad_queries_give_one_line_errors_and_no_outputs(demo_run, tmp_path, capsys):
    scene, run = demo_run
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "broken.png").write_bytes(b"not a png at all")
    out = tmp_path / "out"
    args = ["--out", str(out), "--no-calibration", "--threads", "1"]
    assert cli.main(["localize", str(run), str(photos / "broken.png"), *args]) == 2
    assert "broken.png" in capsys.readouterr().err and not out.exists()
    good = photos / "grey.png"
    cv2.imwrite(str(good), np.full((48, 64, 3), 128, np.uint8))
    K = tmp_path / "K.txt"
    K.write_text("262.5 262.5 320 240\n")  # the intrinsics of a 640x480 image
    assert cli.main(["localize", str(run), str(good), "--intrinsics", str(K), *args]) == 2
    err = capsys.readouterr().err
    assert "outside the 64x48 image" in err and "grey.png" in err and not out.exists()
    K.write_text("262.5 262.5 32\n")
    assert cli.main(["localize", str(run), str(good), "--intrinsics", str(K), *args]) == 2
    assert "K.txt" in capsys.readouterr().err
    cv2.imwrite(str(photos / "grey.depth.png"), np.full((24, 32), 1500, np.uint16))
    assert cli.main(["localize", str(run), str(good), "--rgbd", *args]) == 2
    assert "depth is 32x24, the colour image 64x48" in capsys.readouterr().err
    assert cli.main(["localize", str(run), str(tmp_path / "nothing*.png"), *args]) == 2
    assert "no image matches" in capsys.readouterr().err
    lz = lzr.Localizer.load(run, calibrate=False, threads=1)
    with pytest.raises(ValueError, match="another aspect"):
        lz.localize(np.zeros((64, 64, 3), np.uint8))


def test_grey_image_is_not_trusted_and_calibration_never_sees_the_queries(demo_run, tmp_path):
    """A textureless image against a calibrated map: not localized, or localized with a confidence the
    calibration queries (held-out training frames, all failures for this 3-step net) keep low. The
    calibration queries are the training split's frames that `every` left out: none is a query."""
    scene, run = demo_run
    lz = lzr.Localizer.load(run, threads=1)
    cal = lz.calibration
    from fastunc.scene import split_names

    train, test = split_names(scene, "train"), split_names(scene, "test")
    assert cal.n_queries == 6 and set(cal.sources["real"]) == set(train) - set(train[::4])
    assert not set(cal.sources["real"]) & set(test) and (run / "calibration-pnp.json").is_file()
    # novelty: distance (m) + axis angle / 100 to the nearest camera the net trained on (every 4th train frame)
    from fastunc.scene import scene_poses

    poses = scene_poses(scene, train[::4])
    assert len(lz.train_poses) == len(poses) and lz.novelty(poses[1]) == pytest.approx(0.0, abs=1e-6)
    moved = poses[1].copy()
    moved[:3, 3] += [0.0, 0.1, 0.0]
    dist = np.linalg.norm(poses[:, :3, 3] - moved[:3, 3], axis=1)
    assert lz.novelty(moved) == pytest.approx(min(0.1, dist.min()), abs=1e-6)
    est = lz.localize(np.full((48, 64, 3), 128, np.uint8))
    assert (not est.ok and est.confidence == 0.0) or est.confidence < 0.2, est
    # the cache is reused (same step and settings) and refitted when a setting changes
    again = lzr.Localizer.load(run, threads=1)
    assert again.calibration.to_dict() == cal.to_dict()
    # a lever or bounds model is refitted from the cached records: no calibration query is localized again
    monkey = pytest.MonkeyPatch()
    monkey.setattr(lzr.Localizer, "_calibration_records", lambda self: pytest.fail("re-localized"))
    other = lzr.Localizer.load(run, threads=1, calib_lever="inliers", calib_bounds="regression")
    monkey.undo()
    assert other.calibration.lever == "inliers" and other.calibration_records == again.calibration_records
    rep = loc.run_localize(LocalizeConfig(run=str(run), scene=str(scene), out=str(tmp_path / "o"), threads=1))
    assert rep["calibration"]["queries_also_calibration"] == [] and rep["uncertainty"]["n_queries"] == 4
    assert (tmp_path / "o" / "reliability.png").is_file()
    # localizing the training split itself: its held-out frames were calibration queries, and the report says so
    rep = loc.run_localize(LocalizeConfig(run=str(run), scene=str(scene), split="train", out=str(tmp_path / "t"),
                                          threads=1, plots=False))
    assert rep["calibration"]["queries_also_calibration"] == sorted(set(train) - set(train[::4]))


def test_read_intrinsics_formats(tmp_path):
    p = tmp_path / "k.txt"
    p.write_text("# fx fy cx cy\n500 510 320 240\n")
    np.testing.assert_allclose(lzr.read_intrinsics(p), [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    p.write_text("500 0 320\n0 510 240\n0 0 1\n")
    np.testing.assert_allclose(lzr.read_intrinsics(p), [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    p.write_text("500 five 320 240\n")
    with pytest.raises(ValueError, match="k.txt:1"):
        lzr.read_intrinsics(p)


def test_calibration_subset():
    real = [{"source": "real", "ok": True}] * 30
    rendered = [{"source": "rendered", "ok": True}] * lzr.MIN_RENDERED
    assert lzr.calibration_subset(real + rendered, "auto") == rendered
    assert lzr.calibration_subset(real + rendered[:-1], "auto") == real + rendered[:-1]  # too few views: all
    assert lzr.calibration_subset(real + rendered, "real") == real
    assert len(lzr.calibration_subset(real + rendered, "all")) == 30 + lzr.MIN_RENDERED
    with pytest.raises(ValueError, match="calib_sources"):
        lzr.calibration_subset(real, "test")
    with pytest.raises(ValueError, match="calib_sources"):
        LocalizeConfig(run="r", calib_sources="test")
