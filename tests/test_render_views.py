"""``fastunc render``: training-pose fidelity, file round trips, Scene loading, resuming, bad input.

All tests share one tiny fit (module scope): a 40x30 demo scene with 4 training frames, 60 steps.
"""

import csv
import json
import shutil

import numpy as np
import pytest
import torch

from fastunc.candidates import CandidateConfig, run_candidates
from fastunc.cli import main
from fastunc.demo_scene import make_demo_scene
from fastunc.fit import FitConfig, fit, load_run
from fastunc.metrics import psnr
from fastunc.poses import read_pose_matrix, read_poses, write_poses
from fastunc.render_views import (SUMMARY_COLUMNS, UNC_KEYS, RenderConfig, _base_camera, depth_to_png_mm,
                                  render_views)
from fastunc.scene import load_scene, read_depth, read_rgb
from fastunc.unerf import FieldConfig, MarchConfig, render_image

# Bounds for rendering the training poses of the tiny fit (measured: PSNR 19.6-20.0 dB, median
# |depth error| 4-8 cm at median depths 1.9-3.5 m; rendering a *neighbouring* training pose instead
# gives 70-85 cm, so the depth bound is what proves pose, intrinsics, pixel centres and z-depth are
# right). Sixty steps on two cores only learn this 40x30 scene's low frequencies: predicting each
# image's mean colour scores 19.4-20.1 dB, so the colour bound checks brightness, channel order and
# alignment at the coarse scale, not detail.
MIN_TRAIN_PSNR_DB = 18.5
MAX_TRAIN_MEDIAN_DEPTH_ERR_M = 0.15


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    scene = make_demo_scene(root / "demo", width=40, height=30, n_train=4, n_test=1, supersample=1)
    field = FieldConfig(n_levels=8, log2_table_size=14, base_resolution=8, finest_resolution=128, hidden=32,
                        color_hidden=32)
    march = MarchConfig(step=0.02, guide_step=0.01, max_samples=128)
    cfg = FitConfig(scene=str(scene), out=str(root / "run"), iters=60, batch_rays=1024, grid_resolution=48,
                    grid_warmup=30, grid_update_every=20, ckpt_every=1000, log_every=20, lr=3e-2, warmup_iters=5,
                    lambda_depth=1.0, field=field, march=march)
    fit(cfg, progress=False)
    return root / "run", scene


@pytest.fixture(scope="module")
def rendered(tiny_run, tmp_path_factory):
    """The training poses plus one pose outside the AABB, rendered from a poses file."""
    run, scene = tiny_run
    frames = load_scene(scene, split="train").frames
    oob = frames[0].c2w.copy()
    oob[:3, 3] += [50.0, 0.0, 0.0]
    poses = np.stack([f.c2w for f in frames] + [oob])
    names = [f"train-{f.name}" for f in frames] + ["far-away"]
    out = tmp_path_factory.mktemp("out") / "views"
    pfile = write_poses(out.parent / "poses.txt", poses, names)
    summary = render_views(RenderConfig(run=str(run), candidates=str(pfile), out=str(out)), progress=False)
    return out, pfile, frames, summary


def test_training_pose_render_reproduces_the_training_image(rendered, tiny_run):
    out, _, frames, summary = rendered
    model, grid, cfg, _ = load_run(tiny_run[0])
    for i, f in enumerate(frames):
        rgb = read_rgb(out / "frames" / f"frame-{i:06d}.color.png")
        p = psnr(rgb / 255.0, f.rgb / 255.0)
        with np.load(out / "frames" / f"frame-{i:06d}.unc.npz") as z:
            depth = z["depth"]
        err = float(np.median(np.abs(depth - f.depth)[f.valid]))
        assert p >= MIN_TRAIN_PSNR_DB, (i, p)
        assert err <= MAX_TRAIN_MEDIAN_DEPTH_ERR_M, (i, err)
        # the written image is the model's render, up to 8-bit rounding
        ref = render_image(model, grid, cfg.march, f.K, f.c2w, *f.hw)["rgb"]
        assert np.abs(rgb / 255.0 - np.clip(ref, 0, 1)).max() <= 0.5 / 255 + 1e-6
    assert [r["pose_id"] for r in summary["views"]] == [f"train-{f.name}" for f in frames] + ["far-away"]


def test_written_files_round_trip(rendered):
    out, pfile, frames, _ = rendered
    names, poses = read_poses(pfile)
    K = np.loadtxt(out / "camera-intrinsics.txt")
    np.testing.assert_allclose(K, frames[0].K, atol=1e-12)
    for i, T in enumerate(poses):
        stem = out / "frames" / f"frame-{i:06d}"
        with np.load(f"{stem}.unc.npz") as z:
            assert sorted(z.files) == sorted(UNC_KEYS)
            unc = {k: z[k] for k in UNC_KEYS}
        for k, a in unc.items():
            assert a.dtype == np.float32 and a.shape == (30, 40), k
        png = read_depth(f"{stem}.depth.png", 1e-3)
        opaque = unc["opacity"] >= 0.5
        assert np.array_equal(png > 0, opaque & (unc["depth"] >= 0.0005)), i
        assert np.abs(png - unc["depth"])[png > 0].max(initial=0.0) <= 0.0005 + 1e-6  # mm rounding: within 1 mm
        assert (png > 0).mean() > (0.9 if i < len(frames) else -1)  # the far-away pose sees nothing
        np.testing.assert_allclose(read_pose_matrix(f"{stem}.pose.txt"), T, atol=1e-12)  # re-orthonormalised on read
        assert (out / "previews" / f"frame-{i:06d}.png").is_file()


def test_output_folder_loads_as_a_scene(rendered):
    out, _, frames, _ = rendered
    sc = load_scene(out)  # the far-away view has no valid depth: load_scene skips it (with a warning)
    assert sc.layout == "frames" and sc.splits["all"] == [f"frame-{i:06d}" for i in range(len(frames))]
    for i, f in enumerate(frames):
        g = sc.frame(f"frame-{i:06d}")
        np.testing.assert_allclose(g.c2w, f.c2w, atol=1e-12)
        np.testing.assert_allclose(g.K, f.K, atol=1e-12)
        assert g.rgb.shape == f.rgb.shape and g.valid.mean() > 0.9


def test_summary_flags_out_of_bounds_and_matches_csv(rendered):
    out, _, frames, summary = rendered
    rows = summary["views"]
    assert [r["out_of_bounds"] for r in rows] == [False] * len(frames) + [True]
    agg = summary["aggregate"]
    assert agg["n_views"] == len(frames) + 1 and agg["n_rendered"] == len(frames) + 1 and agg["n_out_of_bounds"] == 1
    with open(out / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == SUMMARY_COLUMNS and len(table) == len(rows)
    for r, t in zip(rows, table):
        assert t["pose_id"] == r["pose_id"] and t["out_of_bounds"] == str(r["out_of_bounds"])
        np.testing.assert_allclose(float(t["depth_median"]), r["depth_median"], rtol=1e-5)
    r0 = rows[0]
    assert r0["opaque_fraction"] > 0.9 and 0 < r0["depth_min"] <= r0["depth_median"]
    assert 0 < r0["color_var_mean"] <= r0["color_var_p90"] * 10 and r0["depth_var_p90"] >= 0
    assert json.loads((out / "summary.json").read_text())["views"] == json.loads(json.dumps(rows))


def test_rerun_skips_complete_views_and_refuses_other_settings(rendered, tiny_run, tmp_path):
    out, pfile, frames, first = rendered
    work = tmp_path / "views"
    shutil.copytree(out, work)
    cfg = RenderConfig(run=str(tiny_run[0]), candidates=str(pfile), out=str(work))
    again = render_views(cfg, progress=False)
    assert again["aggregate"]["n_rendered"] == 0 and again["aggregate"]["n_skipped"] == len(frames) + 1
    assert again["views"] == first["views"]
    (work / "frames" / "frame-000001.color.png").unlink()  # an interrupted view: re-rendered alone
    mtime = (work / "frames" / "frame-000000.unc.npz").stat().st_mtime_ns
    assert render_views(cfg, progress=False)["aggregate"]["n_rendered"] == 1
    assert (work / "frames" / "frame-000000.unc.npz").stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="different opacity_threshold"):
        render_views(RenderConfig(run=str(tiny_run[0]), candidates=str(pfile), out=str(work),
                                  opacity_threshold=0.9), progress=False)
    # --force with fewer poses re-renders and removes the views beyond the new list
    short = write_poses(tmp_path / "short.txt", read_poses(pfile)[1][:2])
    s = render_views(RenderConfig(run=str(tiny_run[0]), candidates=str(short), out=str(work), force=True),
                     progress=False)
    assert s["aggregate"]["n_rendered"] == 2
    assert sorted(p.name for p in (work / "frames").glob("*.color.png")) == ["frame-000000.color.png",
                                                                            "frame-000001.color.png"]
    assert len(load_scene(work)) == 2


def test_bad_poses_file_gives_the_line_and_writes_nothing(tiny_run, tmp_path):
    run, _ = tiny_run
    bad = tmp_path / "poses.txt"
    good = " ".join(map(str, np.eye(4).reshape(-1)))
    bad.write_text(f"# header\n{good}\n1 2 3 oops\n")
    out = tmp_path / "never"
    with pytest.raises(ValueError, match=r"poses.txt:3: malformed pose line"):
        render_views(RenderConfig(run=str(run), candidates=str(bad), out=str(out)), progress=False)
    assert not out.exists()
    assert main(["render", str(run), "--candidates", str(bad), "--out", str(out)]) == 2
    assert not out.exists()


def test_missing_or_incompatible_run_folder(tiny_run, tmp_path):
    _, scene = tiny_run
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        render_views(RenderConfig(run=str(tmp_path / "nope"), split="test"), progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a fit run"):
        render_views(RenderConfig(run=str(tmp_path / "empty"), split="test"), progress=False)
    old = tmp_path / "old"
    old.mkdir()
    ck = torch.load(tiny_run[0] / "checkpoint.pt", weights_only=False)
    del ck["K"]
    torch.save(ck, old / "checkpoint.pt")
    pfile = write_poses(tmp_path / "p.txt", np.eye(4))
    with pytest.raises(ValueError, match="checkpoint lacks 'K'"):
        render_views(RenderConfig(run=str(old), candidates=str(pfile)), progress=False)
    with pytest.raises(ValueError, match="exactly one of"):
        RenderConfig(run="x").validate()
    with pytest.raises(ValueError, match="together"):
        RenderConfig(run="x", candidates="p", width=10).validate()


def test_camera_options():
    ck = {"K": [[30.0, 0, 20.0], [0, 30.0, 15.0], [0, 0, 1]], "image_hw": [30, 40]}
    K, hw = _base_camera(RenderConfig(run="r", candidates="p", width=80, height=45), ck, "r")
    np.testing.assert_allclose(K, [[60, 0, 40], [0, 45, 22.5], [0, 0, 1]])  # same field of view
    assert hw == (45, 80)
    K, hw = _base_camera(RenderConfig(run="r", candidates="p", downscale=2), ck, "r")
    np.testing.assert_allclose(K, [[15, 0, 10], [0, 15, 7.5], [0, 0, 1]])
    assert hw == (15, 20)
    mm = depth_to_png_mm(np.array([[1.0004, 70.0], [np.nan, 2.0]]), np.array([[1.0, 1.0], [1.0, 0.2]]), 0.5)
    assert mm.tolist() == [[1000, 65534], [0, 0]]


def test_split_mode_and_cli(tiny_run, tmp_path, capsys):
    run, scene = tiny_run
    out = tmp_path / "test_views"
    assert main(["render", str(run), "--split", "test", "--out", str(out), "--intrinsics", "k.txt"]) == 2
    assert "--candidates only" in capsys.readouterr().err
    assert main(["render", str(run), "--split", "test", "--out", str(out), "--no-previews"]) == 0
    assert "1 rendered, 0 skipped of 1 views" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["views"][0]["pose_id"] == load_scene(scene, split="test").names[0]
    assert np.isfinite(s["views"][0]["psnr"]) and np.isfinite(s["aggregate"]["mean_depth_mae"])
    assert not (out / "previews").exists()


def test_candidates_cli_on_a_run(tiny_run, tmp_path, capsys):
    run, _ = tiny_run
    out = tmp_path / "poses.txt"
    assert main(["candidates", str(run), "-n", "6", "--seed", "1", "--out", str(out)]) == 0
    assert "candidates: 6 poses" in capsys.readouterr().out
    names, c2w = read_poses(out)
    assert names == [f"cand-{i:06d}" for i in range(6)]
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["n"] == 6 and meta["config"]["seed"] == 1 and len(meta["poses"]) == 6
    cands, _ = run_candidates(run, CandidateConfig(n=6, seed=1), tmp_path / "again.txt")
    np.testing.assert_allclose(cands.c2w, c2w, atol=1e-12)  # same seed, same poses
    assert main(["candidates", str(tmp_path / "nope")]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_views_of_a_field_with_refined_cameras_are_posed_in_the_scenes_world(tiny_run, tmp_path):
    """A fit that moved its cameras renders candidates in its own world; pose.txt is the scene's."""
    from fastunc.frame_corrections import FramePoseCorrection, run_train_poses

    run, scene = tiny_run
    moved = tmp_path / "run"
    shutil.copytree(run, moved)
    ck = torch.load(moved / "checkpoint.pt", weights_only=False)
    pc = FramePoseCorrection(len(ck["train_frames"]))
    with torch.no_grad():
        pc.tau[:, 0] = torch.tensor([0.03, -0.01, -0.01, -0.01])  # centred: frame 0 moved 3 cm along x
        pc.omega[:, 1] = torch.tensor([0.02, 0.0, -0.01, -0.01])
    ck["poses"] = pc.state_dict()
    torch.save(ck, moved / "checkpoint.pt")
    frames = load_scene(scene, names=list(ck["train_frames"])).frames
    own = np.stack([f.c2w for f in frames])
    refined = run_train_poses(ck, [f.name for f in frames], own)
    assert np.abs(refined[0, :3, 3] - own[0, :3, 3]).max() > 0.02
    pfile = write_poses(tmp_path / "poses.txt", refined[:2], ["a", "b"])  # cameras of the field's world
    summary = render_views(RenderConfig(run=str(moved), candidates=str(pfile), out=str(tmp_path / "v")), progress=False)
    for i in range(2):  # written in the scene's world: the training cameras' own poses
        np.testing.assert_allclose(read_pose_matrix(tmp_path / "v" / "frames" / f"frame-{i:06d}.pose.txt"), own[i],
                                   atol=1e-9)
    assert json.loads((tmp_path / "v" / "render.json").read_text())["poses_to_scene_world"] is True
    # ... rendered where the field has them: the same image as the unmoved run's render at its own pose
    plain = render_views(RenderConfig(run=str(run), candidates=str(pfile), out=str(tmp_path / "p")), progress=False)
    assert summary["views"][0]["color_var_mean"] == pytest.approx(plain["views"][0]["color_var_mean"])
    np.testing.assert_array_equal(read_rgb(tmp_path / "v" / "frames" / "frame-000000.color.png"),
                                  read_rgb(tmp_path / "p" / "frames" / "frame-000000.color.png"))
    # a re-run resumes (the written poses are what it compares with), nothing re-rendered
    again = render_views(RenderConfig(run=str(moved), candidates=str(pfile), out=str(tmp_path / "v")), progress=False)
    assert again["aggregate"]["n_rendered"] == 0
    # the scene's own frames (--split) go the other way: rendered where the field has them, written as they are
    split = render_views(RenderConfig(run=str(moved), split="train", out=str(tmp_path / "s")), progress=False)
    assert [r["pose_id"] for r in split["views"]][:1] == [frames[0].name]
    np.testing.assert_allclose(read_pose_matrix(tmp_path / "s" / "frames" / "frame-000000.pose.txt"), own[0], atol=1e-9)
    np.testing.assert_array_equal(read_rgb(tmp_path / "s" / "frames" / "frame-000000.color.png"),
                                  read_rgb(tmp_path / "p" / "frames" / "frame-000000.color.png"))
    # and `fastunc eval` scores held-out frames where the field has them too
    from fastunc.nerf_eval import EvalConfig, evaluate

    res = evaluate(EvalConfig(run=str(moved), split="train", max_frames=0, appearance="neutral"), progress=False)
    model, grid, fcfg, _ = load_run(moved)
    f0 = load_scene(scene, split="train").frames[0]
    r = render_image(model, grid, fcfg.march, f0.K, refined[0], *f0.hw, backend=fcfg.backend)
    assert res["poses_to_field_world"] is True and res["frames"][0] == f0.name
    assert res["per_frame_psnr"][0] == pytest.approx(psnr(np.clip(r["rgb"], 0, 1), f0.rgb.astype(np.float32) / 255.0),
                                                     abs=1e-6)


def test_nearest_appearance_colours_each_view_like_its_nearest_training_frames(rendered, tiny_run, tmp_path, monkeypatch):
    """A run with per-frame colour transforms (set by hand): ``appearance="nearest"`` writes each view's
    colour as the neutral render under the mean transform of its nearest training frames (at a training
    pose with n = 1 neighbour that is the frame's own); the uncertainty files are unchanged; a folder
    rendered with one appearance refuses the other; a folder from before the field existed is neutral."""
    from fastunc.frame_corrections import FrameColorAffine

    run, scene = tiny_run
    out, pfile, frames, _ = rendered
    coloured = tmp_path / "run"
    shutil.copytree(run, coloured)
    ck = torch.load(coloured / "checkpoint.pt", weights_only=False)
    app = FrameColorAffine(len(ck["train_frames"]))
    with torch.no_grad():  # frame gains 0.6 .. 1.3 (centred to mean 1 by the class) and a blue offset
        app.A += torch.diag_embed(torch.linspace(-0.4, 0.3, len(ck["train_frames"]))[:, None].expand(-1, 3))
        app.b[:, 2] = torch.linspace(0.0, 0.1, len(ck["train_frames"]))
    ck["appearance"] = app.state_dict()
    torch.save(ck, coloured / "checkpoint.pt")
    A, b = (t.detach().numpy() for t in app.transforms())
    training = write_poses(tmp_path / "train.txt", np.stack([f.c2w for f in frames]), [f.name for f in frames])
    neutral = render_views(RenderConfig(run=str(coloured), candidates=str(training), out=str(tmp_path / "n")),
                           progress=False)
    monkeypatch.setattr("fastunc.frame_corrections.APPEARANCE_NEIGHBOURS", 1)  # one neighbour: a training pose gets its own frame's
    near = render_views(RenderConfig(run=str(coloured), candidates=str(training), out=str(tmp_path / "c"),
                                     appearance="nearest"), progress=False)
    assert json.loads((tmp_path / "c" / "render.json").read_text())["appearance"] == "nearest"
    index = {n: i for i, n in enumerate(ck["train_frames"])}
    model, grid, fcfg, _ = load_run(coloured)
    for i, f in enumerate(frames):
        r = render_image(model, grid, fcfg.march, f.K, f.c2w, *f.hw, backend=fcfg.backend)
        j = index[f.name]
        want = np.rint(np.clip(r["rgb"] @ A[j].T + b[j], 0, 1) * 255).astype(np.uint8)
        got = read_rgb(tmp_path / "c" / "frames" / f"frame-{i:06d}.color.png")
        assert np.abs(got.astype(int) - want.astype(int)).max() <= 1
        assert np.abs(got.astype(int) - read_rgb(tmp_path / "n" / "frames" / f"frame-{i:06d}.color.png")).mean() > 3
    assert near["views"][0]["color_var_mean"] == pytest.approx(neutral["views"][0]["color_var_mean"])
    with pytest.raises(ValueError, match="different appearance"):
        render_views(RenderConfig(run=str(coloured), candidates=str(training), out=str(tmp_path / "c")), progress=False)
    old = tmp_path / "old"  # a folder whose render.json predates the field: read as neutral, resumes
    shutil.copytree(out, old)
    manifest = json.loads((old / "render.json").read_text())
    del manifest["appearance"]
    (old / "render.json").write_text(json.dumps(manifest))
    again = render_views(RenderConfig(run=str(run), candidates=str(pfile), out=str(old)), progress=False)
    assert again["aggregate"]["n_rendered"] == 0
    with pytest.raises(ValueError, match="appearance must be one of"):
        RenderConfig(run=str(run), candidates=str(pfile), appearance="mean").validate()
