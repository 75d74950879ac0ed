"""fastunc.scene_view / fastunc.viewer on a tiny pipeline run: which folder is which, the point cloud's
geometry and cache, candidates and queries read from the stage files, the PLY round trip (plyfile
as the independent reader), the camera panels, and the viewer page in headless Chromium."""

import importlib.util
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fastunc.cli import main
from fastunc.fit import load_run
from fastunc.geometry import project
from fastunc.io import read_json
from fastunc.localizer import summarize_errors
from fastunc.poses import read_pose_matrix
from fastunc.scene import load_scene
from fastunc import scene_view as sv

_SPEC = importlib.util.spec_from_file_location("viewer_screenshot",
                                               Path(__file__).parents[1] / "scripts" / "viewer_screenshot.py")
shot = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(shot)

CLOUD = sv.CloudConfig(max_views=3, max_side=32)


@pytest.fixture
def run(pipe_run):
    return pipe_run  # conftest.py's straight TINY pipeline run


def test_locate_run_kinds(run, tmp_path):
    assert sv.locate_run(run)["kind"] == "pipeline"
    fit = sv.locate_run(run / "fit")
    assert fit["kind"] == "fit" and fit["render"] is None
    rnd = sv.locate_run(run / "render")
    assert rnd["kind"] == "render" and Path(rnd["fit"]) == (run / "fit").resolve() and rnd["selection"] is None
    for where in (run / "select", run / "select" / "selection.json"):
        sel = sv.locate_run(where)
        assert sel["kind"] == "select" and sel["render"] == (run / "render").resolve()
    with pytest.raises(FileNotFoundError, match="not a fit, render, select or pipeline folder"):
        sv.locate_run(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        sv.locate_run(tmp_path / "nope")
    with pytest.raises(ValueError, match="not a fastunc fit checkpoint"):  # an E-SCRNet run is no fit
        sv.training_views(run / "scr", CLOUD, progress=False)


def test_cloud_points_lie_on_the_rendered_depth_and_are_cached(run, monkeypatch):
    tv = sv.training_views(run / "fit", CLOUD, progress=False)
    V, h, w = tv.depth.shape
    assert V == 3 and max(h, w) == 32 and tv.rgb.shape == (V, h, w, 3) and tv.gt_rgb.shape == (V, h, w, 3)
    assert len(tv.points) > 0.2 * V * h * w
    train_frames = load_run(run / "fit")[3]["train_frames"]  # 4 frames: the first, two evenly spaced, the last
    assert tv.names == [train_frames[i] for i in (0, 2, 3)]
    scene = load_scene(read_json(run / "fit" / "config.json")["scene"], names=tv.names)
    assert np.allclose(tv.c2w, np.stack([f.c2w for f in scene.frames]))
    for v in range(V):  # each point projects into its own view at that pixel's rendered z-depth
        sel = tv.point_view == v
        uv, z = project(tv.points[sel], tv.K, tv.c2w[v])
        px = np.floor(uv).astype(int)
        assert ((px >= 0) & (px < [w, h])).all()
        assert np.allclose(z, tv.depth[v][px[:, 1], px[:, 0]], rtol=1e-4, atol=1e-4)
        assert np.allclose(tv.depth_sigma[sel] ** 2, tv.depth_var[v][px[:, 1], px[:, 0]], rtol=1e-4, atol=1e-7)
        assert (tv.opacity[v][px[:, 1], px[:, 0]] >= CLOUD.min_opacity).all()
    # the second call reads FIT/cloud.npz (renders nothing); another setting renders again
    import fastunc.unerf as unerf

    monkeypatch.setattr(unerf, "render_image", lambda *a, **k: pytest.fail("rendered despite the cache"))
    import fastunc.fit as fit

    real_load_run = fit.load_run
    monkeypatch.setattr(fit, "load_run", lambda *a, **k: pytest.fail("loaded the fit despite the cache"))
    again = sv.training_views(run / "fit", CLOUD, progress=False)  # neither loads nor renders the fit
    assert np.array_equal(again.points, tv.points) and again.names == tv.names
    assert np.array_equal(again.aabb, np.asarray(real_load_run(run / "fit")[1].aabb, np.float64).reshape(6))
    assert again.downscale == read_json(run / "fit" / "config.json")["downscale"]
    monkeypatch.setattr(fit, "load_run", real_load_run)
    ck = run / "fit" / "checkpoint.pt"  # a refit (or resumed fit) rewrites the checkpoint: rendered again
    st = ck.stat()
    os.utime(ck, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    try:
        with pytest.raises(pytest.fail.Exception, match="rendered despite the cache"):
            sv.training_views(run / "fit", CLOUD, progress=False)
    finally:
        os.utime(ck, ns=(st.st_atime_ns, st.st_mtime_ns))
    with pytest.raises(pytest.fail.Exception, match="rendered despite the cache"):
        sv.training_views(run / "fit", sv.CloudConfig(max_views=2, max_side=32), progress=False)
    with pytest.raises(ValueError, match="max_side"):
        sv.CloudConfig(max_side=0).validate()


def test_candidates_and_queries_come_from_the_stage_files(run):
    c = sv.load_candidates(run / "render", run / "select" / "selection.json")
    sel = read_json(run / "select" / "selection.json")
    by_name = {v["frame"]: v for v in sel["views"]}
    assert c.names == [v["frame"] for v in read_json(run / "render" / "summary.json")["views"]]
    assert [n for n, s in zip(c.names, c.status) if s == "selected"] == sorted(sel["selected_frames"])
    assert c.status == [by_name[n]["status"] for n in c.names] and c.rank == [by_name[n]["rank"] for n in c.names]
    assert np.allclose(c.c2w[1], read_pose_matrix(run / "render" / "frames" / f"{c.names[1]}.pose.txt"))
    assert all(p.is_file() for p in c.view_files(0))
    assert set(sv.load_candidates(run / "render").status) == {"rendered"}

    q = sv.load_queries(run)
    rep = read_json(run / "localize" / "finetuned" / "report.json")
    assert q.names == [f["name"] for f in rep["frames"]] and set(q.nets) == {"real", "control", "finetuned"}
    scene = load_scene(rep["config"]["scene"], names=q.names)
    assert np.allclose(q.c2w_gt, np.stack([f.c2w for f in scene.frames]))
    for net, est in q.nets.items():  # an estimate exactly where the report says the query was localized
        frames = read_json(run / "localize" / net / "report.json")["frames"]
        assert est.ok.tolist() == [bool(f["ok"]) for f in frames]
        assert np.isfinite(est.c2w[est.ok]).all() and np.isnan(est.c2w[~est.ok]).all()
        s = summarize_errors(est.t_err_m, est.r_err_deg)  # the report's summary is that of these errors
        np.testing.assert_equal({k: est.summary[k] for k in s}, s)


def test_export_ply_round_trip(run, tmp_path, capsys):
    plyfile = pytest.importorskip("plyfile")
    out = tmp_path / "cloud.ply"
    assert main(["export", str(run), "--ply", str(out), "--max-views", "3", "--max-side", "32"]) == 0
    assert "points from 3 rendered training views" in capsys.readouterr().out
    tv = sv.training_views(run / "fit", CLOUD, progress=False)
    v = plyfile.PlyData.read(str(out))["vertex"]
    assert v.count == len(tv.points)
    assert np.array_equal(np.stack([v["x"], v["y"], v["z"]], 1), tv.points)
    assert np.array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), tv.point_rgb)
    assert np.array_equal(v["color_sigma"], tv.color_sigma) and np.array_equal(v["depth_sigma"], tv.depth_sigma)
    assert np.array_equal(v["view"], tv.point_view)
    assert any(line.startswith("comment run:") for line in sv.read_ply_header(out))
    assert main(["export", str(tmp_path / "none"), "--ply", str(out)]) == 2
    assert "none: no such run folder" in capsys.readouterr().err


def test_camera_panels_and_colours(run):
    from fastunc import viewer

    contents = sv.load_run_contents(run, CLOUD, progress=False)
    assert contents.kind == "pipeline" and contents.candidates is not None and contents.queries is not None
    assert np.isclose(np.linalg.norm(contents.up), 1.0)
    text, img = viewer.camera_panel(contents, "train", 1)
    h, w = contents.train.hw
    assert contents.train.names[1] in text  # real | render over colour sigma | depth sigma
    assert img.shape == (2 * round(h * viewer.PANEL_WIDTH / w), 2 * viewer.PANEL_WIDTH, 3)
    i = contents.candidates.status.index("selected")
    text, img = viewer.camera_panel(contents, "candidate", i)
    assert "**selected**" in text and "rank" in text and img.shape[1] == 2 * viewer.PANEL_WIDTH
    text, img = viewer.camera_panel(contents, "query", 0)
    assert contents.queries.names[0] in text and "E-SCRNet finetuned" in text and img.shape[1] == viewer.PANEL_WIDTH
    with pytest.raises(ValueError, match="camera kind"):
        viewer.camera_panel(contents, "light", 0)
    for mode in viewer.COLOR_MODES:
        cols, legend = viewer.point_colors(contents.train, mode)
        assert cols.shape == contents.train.points.shape and cols.dtype == np.uint8 and legend
    # depth sigma colours are ordered like the sigmas (inferno gets brighter)
    cols, _ = viewer.point_colors(contents.train, "depth σ")
    lo, hi = np.argmin(contents.train.depth_sigma), np.argmax(contents.train.depth_sigma)
    assert cols[hi].astype(int).sum() > cols[lo].astype(int).sum()
    assert viewer.error_color(0.01, 1.0) == viewer.ERROR_CLASSES[0][2]
    assert viewer.error_color(0.07, 1.0) == viewer.ERROR_CLASSES[1][2]
    assert viewer.error_color(float("inf"), 1.0) == viewer.FAIL_COLOR
    assert viewer.confidence_color(0.0) == viewer.FAIL_COLOR and viewer.confidence_color(1.0) == viewer.ERROR_CLASSES[0][2]
    assert viewer.confidence_color(0.5) == viewer.ERROR_CLASSES[1][2] and viewer.confidence_color(float("nan")) == viewer.FAIL_COLOR
    est = contents.queries.nets["finetuned"]
    assert np.all((est.confidence >= 0) & (est.confidence <= 1)) and np.all(est.confidence[~est.ok] == 0)
    assert np.isfinite(est.t95_m[est.ok]).all()


def test_build_scene_objects_and_layers(run):
    viser = pytest.importorskip("viser", reason="the viewer extra is not installed")
    from fastunc import viewer

    contents = sv.load_run_contents(run, CLOUD, progress=False)
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        h = viewer.build_scene(server, contents)
        c, q = contents.candidates, contents.queries
        assert len(h["train"]) == len(contents.train.names) and len(h["candidates"]) == len(c.names)
        assert len(h["queries_gt"]) == len(q.names) and set(h["queries_est"]) == set(q.nets)
        for net, est in q.nets.items():
            assert len(h["queries_est"][net]) == int(est.ok.sum())
            # one sphere of the predicted 95 % bound per localized query, coloured by its confidence
            ok = np.flatnonzero(est.ok & np.isfinite(est.t95_m))
            assert len(h["spheres"][net]) == len(ok) == int(est.ok.sum())
            assert [tuple(s.color) for s in h["spheres"][net]] == [viewer.confidence_color(est.confidence[i]) for i in ok]
        h["recolour"]("confidence")
        est = q.nets["finetuned"]
        assert [tuple(f.color) for f in h["queries_est"]["finetuned"]] == \
            [viewer.confidence_color(est.confidence[i]) for i in np.flatnonzero(est.ok)]
        h["recolour"]("error")
        i = c.status.index("selected")
        assert tuple(h["candidates"][i].color) == viewer.STATUS_COLORS["selected"]
        failed = [f for f, ok in zip(h["queries_gt"], q.nets["finetuned"].ok) if not ok]
        assert all(tuple(f.color) == viewer.FAIL_COLOR for f in failed)
        h["layers"]["candidates"](False)
        assert not any(f.visible for f in h["candidates"]) and all(f.visible for f in h["train"])
        h["layers"]["queries"](False)
        assert not any(f.visible for f in h["queries_gt"])
        h["show"]("candidate", i)  # what a click does; must not raise
        # the cut-away: by default points above the highest camera (+10 % of the height span) are hidden
        heights = viewer.point_heights(contents.train.points, contents.up)
        lo, hi, default = viewer.cut_height(contents)
        cams = viewer.point_heights(contents.train.c2w[:, :3, 3], contents.up)
        assert lo == pytest.approx(heights.min()) and hi == pytest.approx(heights.max())
        assert default == pytest.approx(min(hi, cams.max() + 0.1 * (hi - lo))) and default >= cams.max() - 1e-9
        assert len(h["cloud"].points) == int((heights <= h["cut"].value).sum())
        assert h["cloud"].points[:, 0].size == len(h["cloud"].colors)
        mid = float(np.median(heights))
        h["cut"].value = mid  # as a user sliding it: the cloud is rebuilt
        _wait_for(lambda: len(h["cloud"].points) == int((heights <= mid).sum()))
        # viser keeps the points in float16: compare at that precision
        tol = 4 * float(np.finfo(np.float16).eps) * float(np.abs(contents.train.points).max())
        assert (viewer.point_heights(h["cloud"].points, contents.up) <= mid + tol).all()
        h["cut"].value = h["cut"].max
        _wait_for(lambda: len(h["cloud"].points) == len(heights))
    finally:
        server.stop()


def _wait_for(cond, seconds: float = 10.0) -> None:
    """GUI callbacks run in viser's thread pool: wait until ``cond()`` holds (or fail)."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < seconds, "the GUI callback did not update the scene"
        time.sleep(0.02)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_page_in_headless_chromium(run, tmp_path):
    """``fastunc view`` as a user starts it; the page loads offline in headless Chromium, the canvas
    shows the scene, and the page asks nothing of any other host."""
    pytest.importorskip("viser", reason="the viewer extra (pip install 'fastunc[viewer]') is not installed")
    pytest.importorskip("websockets")
    if shot.find_chromium() is None:
        pytest.skip("no Chromium (Debian: apt-get install chromium)")
    sv.training_views(run / "fit", sv.CloudConfig(), progress=False)  # the CLI's default cloud, cached
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "fastunc.cli", "view", str(run), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url, lines, deadline = None, [], time.monotonic() + 300
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            lines.append(line)
            if line.startswith("fastunc view:"):
                url = line.split(" at ")[1].split()[0]
        assert url == f"http://127.0.0.1:{port}", "".join(lines)[-3000:]
        png, external = shot.chromium_screenshot(url, tmp_path / "viewer.png", size=(1200, 800))
    finally:
        proc.terminate()
        proc.wait(30)
    assert external == []
    stats = shot.canvas_stats(png)
    assert stats["shape"][:2] == (800, 1200)
    assert stats["foreground_fraction"] > shot.BLANK_FOREGROUND and stats["colors"] > 30, stats  # not blank
