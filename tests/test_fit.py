"""U-NeRF fitting on a tiny demo scene: learning, exact resume, divergence, eval, bad run folders."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from fastunc.demo_scene import make_demo_scene
from fastunc.fit import FitConfig, TrainingDiverged, depth_weight, fit, load_run, read_config_file
from fastunc.metrics import psnr
from fastunc.nerf_eval import EvalConfig, evaluate
from fastunc.scene import load_scene
from fastunc.unerf import FieldConfig, MarchConfig, render_image


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return make_demo_scene(tmp_path_factory.mktemp("scene") / "demo", width=40, height=30, n_train=16, n_test=3,
                           supersample=1)


def tiny_march(**kw):
    return MarchConfig(step=0.02, guide_step=0.01, max_samples=128, **kw)


def tiny_cfg(scene, out, **kw):
    field = FieldConfig(n_levels=8, log2_table_size=14, base_resolution=8, finest_resolution=128, hidden=32,
                        color_hidden=32)
    march = tiny_march()
    base = dict(scene=str(scene), out=str(out), iters=60, batch_rays=1024, grid_resolution=48, grid_warmup=30,
                grid_update_every=20, ckpt_every=20, log_every=10, field=field, march=march)
    base.update(kw)
    return FitConfig(**base)


def frame_psnr(run, scene):
    model, grid, cfg, _ = load_run(run)
    f = load_scene(scene, split="train").frames[0]
    r = render_image(model, grid, cfg.march, f.K, f.c2w, *f.hw)
    return psnr(np.clip(r["rgb"], 0, 1), f.rgb / 255.0)


def test_tiny_fit_learns_and_writes_a_run_folder(tiny_scene, tmp_path):
    # without the exit sample: an untrained field then renders black (10 dB here), while with it the field's
    # initial grey on the box faces already scores 18.7 dB, so "before" would not measure an untrained fit
    # (after 120 steps both reach 19.07 dB; test_exit_sample_trains_the_pixels_without_depth fits with it)
    out = tmp_path / "run"
    march = tiny_march(exit_sample=False)
    fit(tiny_cfg(tiny_scene, out, iters=1, march=march), progress=False)
    before = frame_psnr(out, tiny_scene)
    summary = fit(tiny_cfg(tiny_scene, out, iters=120, march=march), progress=False)
    after = frame_psnr(out, tiny_scene)
    assert after > before + 6.0, (before, after)
    for name in ("config.json", "checkpoint.pt", "metrics.json", "preview/final.png"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["iters"] == 120 and len(m["history"]) == 12 and summary["train_seconds"] > 0
    res = evaluate(EvalConfig(run=str(out), split="test"), progress=False)
    for k in ("psnr", "depth_mae_m", "median_depth_mae_m", "median_depth_p95_m", "ause_color", "ause_color_random", "ause_depth", "ause_depth_random",
              "train_seconds"):
        assert np.isfinite(res[k]), k
    assert res["depth_median_m"] <= res["depth_p95_m"] and res["depth_median_m"] <= 2 * res["depth_mae_m"]
    assert (out / "eval" / "sparsification_test.png").is_file()
    assert json.loads((out / "eval" / "eval_test.json").read_text())["n_frames"] == 3
    assert res["sparsification_png"] == str(out / "eval" / "sparsification_test.png")
    # an evaluation written elsewhere puts its pictures beside its JSON and leaves the run's alone
    own = {p.name: p.stat().st_mtime_ns for p in (out / "eval").iterdir()}
    other = tmp_path / "elsewhere" / "ev.json"
    res2 = evaluate(EvalConfig(run=str(out), split="train", max_frames=2, json=str(other)), progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "eval").iterdir()} == own
    assert sorted(p.name for p in other.parent.iterdir()) == ["ev.json", "ev_first_frame.png", "ev_sparsification.pdf",
                                                             "ev_sparsification.png"]
    assert res2["first_frame_png"] == str(other.parent / "ev_first_frame.png") and res2["n_frames"] == 2
    with pytest.raises(ValueError, match="ending in .json"):
        evaluate(EvalConfig(run=str(out), json=str(tmp_path / "ev.txt")), progress=False)


def test_resume_ends_where_an_uninterrupted_run_ends(tiny_scene, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    fit(tiny_cfg(tiny_scene, a, iters=50), progress=False)

    def interrupt(it, stats):
        if it == 25:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(tiny_cfg(tiny_scene, b, iters=50), progress=False, on_step=interrupt)
    assert torch.load(b / "checkpoint.pt", weights_only=False)["iteration"] == 20
    fit(tiny_cfg(tiny_scene, b, iters=50), resume=True, progress=False)
    ma, _, _, ca = load_run(a)
    mb, _, _, cb = load_run(b)
    assert ca["iteration"] == cb["iteration"] == 50
    for (n, p), (_, q) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(p, q), n
    assert torch.equal(ca["grid"]["occupied"], cb["grid"]["occupied"])


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny_scene, tmp_path, monkeypatch):
    import fastunc.fit as fitmod

    real = fitmod.unerf_loss
    calls = {"n": 0}

    def poisoned(out, rgb, t, cfg, **kw):
        calls["n"] += 1
        loss, stats = real(out, rgb, t, cfg, **kw)
        if calls["n"] > 30:
            stats["loss"] = float("nan")
            loss = loss * float("nan")
        return loss, stats

    monkeypatch.setattr(fitmod, "unerf_loss", poisoned)
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match="iteration 30"):
        fit(tiny_cfg(tiny_scene, out, iters=60), progress=False)
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == 20
    assert all(torch.isfinite(v).all() for v in ck["model"].values())


def test_distortion_loss_concentrates_the_weights(tiny_scene, tmp_path):
    """Same seed and steps with and without the distortion term: with it the training rays end with a
    smaller distortion (compact weights) and the loss is the NLL plus the weighted term."""
    ends = {}
    for w in (0.0, 1.0):
        out = tmp_path / f"d{w}"
        summary = fit(tiny_cfg(tiny_scene, out, iters=80, distortion=w), progress=False)
        last = summary["history"][-1]
        ends[w] = float(np.mean([h["l_dist"] for h in summary["history"][-3:]]))
        assert np.isfinite(last["l_dist"]) and last["l_dist"] > 0
    assert ends[1.0] < 0.8 * ends[0.0], ends


def test_bad_run_folders_and_configs(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run folder"):
        load_run(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a fit run"):
        evaluate(EvalConfig(run=str(tmp_path / "empty")), progress=False)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="unreadable checkpoint"):
        load_run(tmp_path / "broken")
    with pytest.raises(ValueError, match="unknown option 'itres'"):
        FitConfig.from_dict({"itres": 3})
    with pytest.raises(ValueError, match="unknown option"):
        FitConfig.from_dict({"march": {"stepp": 0.1}})
    with pytest.raises(ValueError, match="zeta"):
        FitConfig(zeta=2.0).validate()
    with pytest.raises(ValueError, match="distortion"):
        FitConfig(distortion=-0.1).validate()
    with pytest.raises(ValueError, match="table_half"):
        FitConfig.from_dict({"field": {"table_half": "yes"}}).validate()
    with pytest.raises(ValueError, match="lambda_depth_ramp"):
        FitConfig(lambda_depth_start=1.0, lambda_depth_ramp=0.0).validate()
    with pytest.raises(ValueError, match="lambda_depth_start needs"):
        FitConfig(lambda_depth_start=1.0, lambda_depth=0.0).validate()
    bad = tmp_path / "c.json"
    bad.write_text("{\n  \"iters\": 3,\n}")
    with pytest.raises(ValueError, match="c.json:3"):
        read_config_file(bad)
    toml = tmp_path / "c.toml"
    toml.write_text("iters = 7\n[march]\nstep = 0.02\n")
    cfg = FitConfig.from_dict(read_config_file(toml))
    assert cfg.iters == 7 and cfg.march.step == 0.02


def _wall_frame(invalid: slice, H=32, W=32):
    """A camera at (0.5, 0.5, 0.05) looking +z at a wall at z = 0.8; the pixels in rows/cols ``invalid``
    have no depth."""
    from fastunc.scene import Frame

    K = np.array([[16.0, 0, 16.0], [0, 16.0, 16.0], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [0.5, 0.5, 0.05]
    depth = np.full((H, W), 0.75, np.float32)
    depth[invalid, invalid] = 0.0
    return Frame(name="f", rgb=np.zeros((H, W, 3), np.uint8), depth=depth, K=K, c2w=c2w)


def _cell_of(grid, p):
    return int(grid.cell_index(torch.tensor([p], dtype=torch.float32))[0])


def test_depth_weight_ramps_log_linearly_then_holds():
    const = FitConfig(lambda_depth=0.1)
    assert [depth_weight(it, const) for it in (0, 500, 5000)] == [0.1, 0.1, 0.1]
    cfg = FitConfig(iters=1000, lambda_depth=0.1, lambda_depth_start=1.0, lambda_depth_ramp=0.4)
    w = np.array([depth_weight(it, cfg) for it in range(1000)])
    assert w[0] == pytest.approx(1.0)
    assert depth_weight(200, cfg) == pytest.approx(0.1 ** 0.5)  # halfway in log space
    assert np.all(w[400:] == pytest.approx(0.1)) and np.all(np.diff(w[:401]) < 0)
    steps = np.diff(np.log(w[:401]))  # equal ratios from step to step
    assert np.allclose(steps, steps[0])


def test_unseen_cells_seed_what_invalid_pixels_look_at():
    from fastunc.fit_data import depth_points, unseen_cells
    from fastunc.kernels import OccupancyGrid

    frame = _wall_frame(slice(12, 20))
    grid = OccupancyGrid(torch.tensor([0.0, 0, 0, 1, 1, 1]), 16)
    grid.mark_points(depth_points([frame]), dilate=0)
    before = grid.occupied.clone()
    unseen = unseen_cells([frame], grid, stride=1, dilate=0)
    assert unseen.any()
    assert not (unseen & before.bool()).any()  # never a cell the depth already occupies
    centers = grid.cell_centers()[unseen]
    # only inside the hole's frustum (half-width 4/16 of z at most, plus a cell), never behind the wall elsewhere
    rel = (centers[:, :2] - 0.5).abs().amax(1)
    assert (rel <= 0.25 * (centers[:, 2] - 0.05) + 1.5 / 16).all()
    # the hole's central ray is collected up to the box exit, past the wall's depth (near the camera
    # the frustum is narrower than a cell and valid rays carve the cells it crosses)
    assert not unseen[_cell_of(grid, [0.5, 0.5, 0.2])]
    for z in (0.5, 0.9):
        assert unseen[_cell_of(grid, [0.5, 0.5, z])], z
    # free space in front of valid pixels is carved; behind the valid wall stays unknown (hidden)
    assert not unseen[_cell_of(grid, [0.1, 0.1, 0.5])]
    assert not unseen[_cell_of(grid, [0.1, 0.1, 0.95])]
    # no invalid pixels: nothing to seed
    assert not unseen_cells([_wall_frame(slice(0, 0))], grid, stride=1).any()


def test_unseen_cells_stop_at_the_first_occupied_cell():
    from fastunc.fit_data import unseen_cells
    from fastunc.kernels import OccupancyGrid

    frame = _wall_frame(slice(0, 32))  # no valid depth at all
    grid = OccupancyGrid(torch.tensor([0.0, 0, 0, 1, 1, 1]), 16)
    blocker = _cell_of(grid, [0.5, 0.5, 0.5])
    cells = torch.zeros(16 ** 3, dtype=torch.bool)
    cells[blocker] = True
    grid.mark_cells(cells)
    unseen = unseen_cells([frame], grid, stride=1, dilate=0)
    assert unseen[_cell_of(grid, [0.5, 0.5, 0.3])] and not unseen[blocker]
    assert not unseen[_cell_of(grid, [0.5, 0.5, 0.8])]  # behind the blocker on the central rays
    with pytest.raises(ValueError, match="cells"):
        grid.mark_cells(cells.float())


def test_frame_colour_affine_starts_neutral_and_fits_an_exposure():
    """The transform starts at the identity (penalty 0), stays centred (mean identity over frames)
    and, optimised alone, recovers known per-frame gains/offsets that average to the identity."""
    from fastunc.frame_corrections import FrameColorAffine

    g = torch.Generator().manual_seed(0)
    app = FrameColorAffine(3)
    c = torch.rand(600, 3, generator=g)
    img = torch.randint(0, 3, (600,), generator=g)
    assert torch.equal(app(c, img).detach(), c) and float(app.penalty().detach()) == 0.0
    gain = torch.tensor([[1.0, 1.0, 1.0], [0.7, 0.8, 0.9], [1.3, 1.2, 1.1]])  # mean 1
    off = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, -0.02], [-0.05, 0.0, 0.02]])  # mean 0
    target = c * gain[img] + off[img]
    opt = torch.optim.Adam(app.parameters(), lr=0.02)
    for _ in range(800):
        opt.zero_grad()
        ((app(c, img) - target) ** 2).mean().backward()
        opt.step()
    A, b = (t.detach() for t in app.transforms())
    assert torch.allclose(torch.diagonal(A, dim1=1, dim2=2), gain, atol=0.02)
    assert torch.allclose(b, off, atol=0.02)
    assert torch.allclose(A.mean(0), torch.eye(3), atol=1e-6) and torch.allclose(b.mean(0), torch.zeros(3), atol=1e-6)


def test_affine_psnr_ignores_exposure_not_structure():
    from fastunc.metrics import affine_psnr

    rng = np.random.default_rng(1)
    gt = rng.uniform(0.1, 0.8, (20, 24, 3))
    exposed = np.clip(gt * np.array([0.8, 0.9, 1.1]) + 0.05, 0, 1)
    assert psnr(exposed, gt) < 25 and affine_psnr(exposed, gt) > 60  # exposure alone: recovered
    noisy = np.clip(gt + rng.normal(0, 0.05, gt.shape), 0, 1)
    assert abs(affine_psnr(noisy, gt) - psnr(noisy, gt)) < 0.3  # noise: the fit cannot help much


def test_fit_with_per_frame_appearance_resumes_and_renders_neutral(tiny_scene, tmp_path):
    """appearance = affine: transforms in the checkpoint (one per frame), exact resume, eval works
    and reports the affine-fit PSNR at least as high as the raw one."""
    a, b = tmp_path / "a", tmp_path / "b"
    fit(tiny_cfg(tiny_scene, a, iters=40, appearance="affine"), progress=False)
    fit(tiny_cfg(tiny_scene, b, iters=20, appearance="affine"), progress=False)
    fit(tiny_cfg(tiny_scene, b, iters=40, appearance="affine"), resume=True, progress=False)
    ca, cb = load_run(a)[3], load_run(b)[3]
    assert ca["appearance"]["A"].shape == (16, 3, 3)
    assert not torch.equal(ca["appearance"]["A"], torch.eye(3).repeat(16, 1, 1))  # it was trained
    for k in ("A", "b"):
        assert torch.allclose(ca["appearance"][k], cb["appearance"][k], atol=1e-6)
    assert torch.allclose(ca["model"]["table"], cb["model"]["table"], atol=1e-6)
    res = evaluate(EvalConfig(run=str(a), split="test"), progress=False)
    assert res["psnr_affine"] >= res["psnr"] - 1e-6
    with pytest.raises(ValueError, match="appearance"):
        tiny_cfg(tiny_scene, a, appearance="nerfw").validate()


def test_nearest_appearance_is_the_mean_transform_of_the_nearest_training_cameras(tiny_scene, tmp_path):
    """Known per-frame transforms put in a run's checkpoint: a camera at a training pose gets that frame's
    (centred) transform with n = 1, the mean of its n nearest by centre distance + axis angle / 100 (m per
    degree, brute force here) otherwise; a fit without appearance gives None; bad arguments are errors."""
    from fastunc.frame_corrections import FrameColorAffine, nearest_appearance, train_cameras

    out = tmp_path / "run"
    fit(tiny_cfg(tiny_scene, out, iters=2, appearance="affine"), progress=False)
    _, _, fcfg, ck = load_run(out)
    g = torch.Generator().manual_seed(5)
    app = FrameColorAffine(16)
    with torch.no_grad():
        app.A += 0.2 * torch.randn(16, 3, 3, generator=g)
        app.b += 0.1 * torch.randn(16, 3, generator=g)
    ck["appearance"] = app.state_dict()
    A, b = (t.detach().numpy() for t in app.transforms())
    _, own, _ = train_cameras(fcfg, ck)
    A1, b1 = nearest_appearance(fcfg, ck, own, "scene", n=1)
    assert A1.shape == (16, 3, 3) and b1.shape == (16, 3)
    assert np.allclose(A1, A, atol=1e-6) and np.allclose(b1, b, atol=1e-6)
    rng = np.random.default_rng(0)
    cams = own[rng.integers(0, 16, 4)].copy()
    cams[:, :3, 3] += rng.normal(0, 0.3, (4, 3))  # novel cameras near the trajectory
    A3, b3 = nearest_appearance(fcfg, ck, cams, "scene", n=3)
    for c, Ac, bc in zip(cams, A3, b3):
        score = [np.linalg.norm(T[:3, 3] - c[:3, 3]) + np.degrees(np.arccos(np.clip(T[:3, 2] @ c[:3, 2], -1, 1))) / 100
                 for T in own]
        near = np.argsort(score)[:3]
        assert np.allclose(Ac, A[near].mean(0), atol=1e-6) and np.allclose(bc, b[near].mean(0), atol=1e-6)
    del ck["appearance"]
    assert nearest_appearance(fcfg, ck, own, "scene") is None
    with pytest.raises(ValueError, match="world"):
        nearest_appearance(fcfg, ck, own, "camera")
    with pytest.raises(ValueError, match="n must be"):
        nearest_appearance(fcfg, ck, own, "field", n=0)
    with pytest.raises(ValueError, match="appearance must be one of"):
        EvalConfig(run=str(out), appearance="mean")


def test_eval_colours_held_out_frames_by_their_nearest_training_cameras(tmp_path):
    """A capture whose exposure follows the camera (a gain from 0.6 to 1.2 along the trajectory, as
    auto-exposure does): the fit learns per-frame transforms, and held-out frames coloured by their
    nearest training cameras' transforms score higher than the neutral colour; ``neutral`` makes the
    neutral PSNR the headline, and a fit without appearance reports the two as one."""
    import shutil

    import imageio.v3 as iio

    scene = make_demo_scene(tmp_path / "demo", width=40, height=30, n_train=24, n_test=4, supersample=1)
    frames = load_scene(scene).frames
    x = np.array([f.c2w[0, 3] for f in frames])
    for f, xi in zip(frames, x):
        gain = 0.6 + 0.6 * (xi - x.min()) / (x.max() - x.min())
        path = scene / "frames" / f"{f.name}.color.png"
        iio.imwrite(path, np.clip(iio.imread(path) * gain, 0, 255).astype(np.uint8))
    out = tmp_path / "run"
    fit(tiny_cfg(scene, out, iters=150, appearance="affine"), progress=False)
    near = evaluate(EvalConfig(run=str(out), split="test"), progress=False)
    neutral = evaluate(EvalConfig(run=str(out), split="test", appearance="neutral", json=str(tmp_path / "n.json")),
                       progress=False)
    assert near["appearance"] == "nearest" and neutral["appearance"] == "neutral"
    assert near["psnr_neutral"] == pytest.approx(neutral["psnr"]) == pytest.approx(neutral["psnr_neutral"])
    assert near["psnr_affine"] == pytest.approx(neutral["psnr_affine"])
    assert near["psnr"] > near["psnr_neutral"] + 1.0, (near["psnr"], near["psnr_neutral"])
    plain = tmp_path / "plain"
    shutil.copytree(scene, tmp_path / "plain_scene")
    fit(tiny_cfg(tmp_path / "plain_scene", plain, iters=2, appearance="none"), progress=False)
    res = evaluate(EvalConfig(run=str(plain), split="test"), progress=False)
    assert res["appearance"] == "neutral" and res["psnr"] == res["psnr_neutral"]


def test_so3_exp_matches_rodrigues_and_is_smooth_at_zero():
    import cv2

    from fastunc.frame_corrections import so3_exp

    g = torch.Generator().manual_seed(0)
    w = torch.cat([torch.randn(20, 3, generator=g, dtype=torch.float64),
                   1e-6 * torch.randn(5, 3, generator=g, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64)])
    R = so3_exp(w)
    for wi, Ri in zip(w, R):
        assert np.allclose(Ri.numpy(), cv2.Rodrigues(wi.numpy())[0], atol=1e-12)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(26, 3, 3), atol=1e-12)
    # exact derivative at and near zero (the series branch) and away from it
    for w0 in (torch.zeros(1, 3), 1e-5 * torch.ones(1, 3), torch.tensor([[0.3, -0.2, 0.5]])):
        assert torch.autograd.gradcheck(so3_exp, [w0.double().requires_grad_()], eps=1e-7, atol=1e-7)


def test_pose_correction_is_centred_and_matches_its_refined_poses(tiny_scene):
    from fastunc.fit_data import RayData
    from fastunc.frame_corrections import FramePoseCorrection

    data = RayData(load_scene(tiny_scene, split="train").frames)
    pc = FramePoseCorrection(len(data.names))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        pc.omega.copy_(0.05 * torch.randn(pc.omega.shape, generator=g))
        pc.tau.copy_(0.03 * torch.randn(pc.tau.shape, generator=g))
    w, t = pc.corrections()
    assert torch.allclose(w.mean(0), torch.zeros(3), atol=1e-7) and torch.allclose(t.mean(0), torch.zeros(3), atol=1e-7)
    o, d, _, _, img = data.batch(300, torch.Generator().manual_seed(2))
    o2, d2 = pc(o, d, img)
    # the same pixels' rays, built from the refined poses, are the corrected rays
    refined = pc.refined(data.c2w)
    flat = torch.randint(0, data.n_pixels, (300,), generator=torch.Generator().manual_seed(2))
    pix = flat % (data.H * data.W)
    from fastunc.unerf import camera_rays

    o3, d3, _ = camera_rays(data.K[img], refined[img], pix % data.W, pix // data.W)
    assert torch.allclose(o2, o3, atol=1e-6) and torch.allclose(d2, d3, atol=1e-6)
    assert torch.allclose(d2.norm(dim=1), torch.ones(300), atol=1e-6)
    moved = pc.moved()
    assert 0 < moved["mean_cm"] <= moved["max_cm"] and 0 < moved["mean_deg"] <= moved["max_deg"]
    assert float(FramePoseCorrection(4).penalty().detach()) == 0.0


def test_fit_with_pose_refinement_resumes_and_writes_refined_poses(tiny_scene, tmp_path):
    from fastunc.poses import read_poses

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    summary = fit(tiny_cfg(tiny_scene, a, iters=40, pose_refine=True, pose_warmup=10), progress=False)
    fit(tiny_cfg(tiny_scene, b, iters=20, pose_refine=True, pose_warmup=10), progress=False)
    fit(tiny_cfg(tiny_scene, b, iters=40, pose_refine=True, pose_warmup=10), resume=True, progress=False)
    ca, cb = load_run(a)[3], load_run(b)[3]
    assert ca["poses"]["tau"].shape == (16, 3) and ca["poses"]["tau"].abs().max() > 0  # it was trained
    # bit for bit in deterministic mode (tests/conftest.py): the rounding differences once seen here (4e-9 m
    # in the poses, 1e-6 in the table) were torch's parallel atomic index backward, not the resume
    for grp in ("poses", "model", "appearance"):
        for k in ca[grp]:
            assert torch.equal(ca[grp][k], cb[grp][k]), (grp, k)
    names, c2w = read_poses(a / "poses_refined.txt")
    assert names == ca["train_frames"] and c2w.shape == (16, 4, 4)
    # what candidates and the viewer use: the refined cameras of any subset, in the order asked
    from fastunc.frame_corrections import run_train_poses

    frames = {f.name: f.c2w for f in load_scene(tiny_scene, split="train").frames}
    sub = [names[7], names[2], names[11]]
    got = run_train_poses(ca, sub, np.stack([frames[n] for n in sub]))
    assert np.allclose(got, c2w[[7, 2, 11]], atol=1e-6) and not np.allclose(got, np.stack([frames[n] for n in sub]))
    plain = {k: v for k, v in ca.items() if k != "poses"}
    assert np.array_equal(run_train_poses(plain, sub, np.stack([frames[n] for n in sub])),
                          np.stack([frames[n] for n in sub]))
    with pytest.raises(ValueError, match="not training frames"):
        run_train_poses(ca, ["nope"], np.eye(4)[None])
    assert summary["pose_refinement"]["max_cm"] > 0
    # frozen during the warm-up: all 40 steps inside it leave the poses where they were
    fit(tiny_cfg(tiny_scene, c, iters=40, pose_refine=True, pose_warmup=40), progress=False)
    assert load_run(c)[3]["poses"]["tau"].abs().max() == 0
    orig = np.stack([f.c2w for f in load_scene(tiny_scene, split="train").frames])
    assert np.allclose(read_poses(c / "poses_refined.txt")[1], orig, atol=1e-6)
    with pytest.raises(ValueError, match="pose_lr"):
        tiny_cfg(tiny_scene, a, pose_lr=-1.0).validate()


def test_a_checkpoint_from_before_the_exit_sample_renders_as_it_was_trained(tiny_scene, tmp_path):
    # MarchConfig.exit_sample changes what a field renders: a run saved before the option existed (its
    # config has no such key) loads with it off, whatever the current default; a run that has it keeps it
    out = tmp_path / "run"
    fit(tiny_cfg(tiny_scene, out, iters=2, march=tiny_march(exit_sample=True)), progress=False)
    assert load_run(out)[2].march.exit_sample is True
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    del ck["config"]["march"]["exit_sample"]
    torch.save(ck, out / "checkpoint.pt")
    assert load_run(out)[2].march.exit_sample is False
    # a config file written by a user gets the current defaults, not the legacy ones
    assert FitConfig.from_dict({"march": {"step": 0.02}}).march.exit_sample == MarchConfig().exit_sample


def test_renders_march_at_render_step_and_old_runs_at_their_step(tiny_scene, tmp_path):
    out = tmp_path / "run"
    fit(tiny_cfg(tiny_scene, out, iters=20, march=tiny_march(render_step=0.005)), progress=False)
    model, grid, cfg, ck = load_run(out)
    f = load_scene(tiny_scene, split="test").frames[0]
    H, W = f.hw

    def render(**kw):
        return render_image(model, grid, dataclasses.replace(cfg.march, **kw), f.K, f.c2w, H, W)

    fine, coarse = render(), render(render_step=0.0)  # 0: the training's `step` (0.02)
    assert np.array_equal(fine["rgb"], render(step=0.005, render_step=0.0)["rgb"])  # the same marching
    assert np.array_equal(coarse["depth"], render(step=0.02, render_step=0.0)["depth"])
    assert np.abs(fine["depth"] - coarse["depth"]).max() > 1e-3  # and a different one from `step`
    with pytest.raises(ValueError, match="render_step"):
        render(render_step=-0.01)
    # a run saved before render_step existed renders at its `step`, as it did (and as the default does)
    del ck["config"]["march"]["render_step"]
    torch.save(ck, out / "checkpoint.pt")
    assert load_run(out)[2].march.render_step == MarchConfig().render_step == 0.0


def test_exit_sample_trains_the_pixels_without_depth(tiny_scene, tmp_path):
    """Training frames whose upper half has no valid depth (a depth camera that misses it) and whose grid
    is seeded from depth alone: without the exit sample those rays find few occupied cells and render
    dark; with it the field's colour where they leave the box explains them, so the training frames'
    invalid-depth pixels fit better, at the same seed and steps."""
    import shutil

    import cv2

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    for p in sorted((scene / "frames").glob("*.depth.png")):  # 7-Scenes depth: uint16 mm, 0 = invalid
        z = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        z[: z.shape[0] // 2] = 0
        cv2.imwrite(str(p), z)
    got = {}
    for ex in (False, True):
        out = tmp_path / f"ex{int(ex)}"
        fit(tiny_cfg(scene, out, iters=120, march=tiny_march(exit_sample=ex)), progress=False)
        model, grid, cfg, _ = load_run(out)
        errs = []
        for f in load_scene(scene, split="train").frames[:4]:
            r = render_image(model, grid, cfg.march, f.K, f.c2w, *f.hw)
            top = slice(0, f.hw[0] // 2)
            errs.append(float(((np.clip(r["rgb"][top], 0, 1) - f.rgb[top] / 255.0) ** 2).mean()))
        got[ex] = float(np.mean(errs))
    assert got[True] < 0.2 * got[False], got  # measured: 0.0096 vs 0.222


def test_align_poses_moves_held_out_cameras_back_onto_a_consistent_field(tiny_scene, tmp_path):
    """Held-out images rendered by the field itself at known poses (with an exposure of their own), the
    cameras started 1.5° and 3 cm off: the test-time alignment brings them back much closer, leaves the
    field as it was, and ``fastunc eval --align-steps`` reports the aligned scores beside the plain ones."""
    from fastunc.frame_corrections import so3_exp
    from fastunc.nerf_eval import align_poses

    out = tmp_path / "run"
    fit(tiny_cfg(tiny_scene, out, iters=60, appearance="none", pose_refine=False), progress=False)
    model, grid, fcfg, _ = load_run(out)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    frames = load_scene(tiny_scene, split="test").frames
    true = np.stack([f.c2w for f in frames])
    gains = (0.8, 1.0, 1.15)
    own = [dataclasses.replace(f, rgb=np.clip(255 * g * render_image(model, grid, fcfg.march, f.K, f.c2w, *f.hw)["rgb"],
                                              0, 255).round().astype(np.uint8)) for f, g in zip(frames, gains)]
    rng = np.random.default_rng(3)
    w = rng.normal(size=(len(frames), 3))
    w *= np.deg2rad(1.5) / np.linalg.norm(w, axis=1, keepdims=True)
    tau = rng.normal(size=(len(frames), 3))
    tau *= 0.03 / np.linalg.norm(tau, axis=1, keepdims=True)
    start = true.copy()
    start[:, :3, :3] = so3_exp(torch.from_numpy(w)).numpy() @ true[:, :3, :3]
    start[:, :3, 3] += tau

    def reprojection_px(P):
        """Mean pixel distance between where each frame's surface points land at poses P and at the true poses."""
        out = []
        for f, c2w in zip(frames, P):
            v, u = np.nonzero(f.valid)
            z = f.depth[v, u]
            x_cam = np.stack([(u + 0.5 - f.K[0, 2]) / f.K[0, 0] * z, (v + 0.5 - f.K[1, 2]) / f.K[1, 1] * z, z], 1)
            x_w = x_cam @ f.c2w[:3, :3].T + f.c2w[:3, 3]
            w2c = np.linalg.inv(c2w)
            x_c = x_w @ w2c[:3, :3].T + w2c[:3, 3]
            uv = x_c[:, :2] / x_c[:, 2:] * np.diag(f.K)[:2] + f.K[:2, 2] - 0.5
            out.append(np.linalg.norm(uv - np.stack([u, v], 1), axis=1).mean())
        return np.array(out)

    aligned, moved = align_poses(model, grid, fcfg, own, start, steps=150, rays=1024, lr=2e-3, progress=False)
    px0, px = reprojection_px(start), reprojection_px(aligned)
    dR = aligned[:, :3, :3] @ true[:, :3, :3].transpose(0, 2, 1)
    deg = np.rad2deg(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # the image fixes the rotation and where the surface lands; 2 cm along the view of a 40 x 30 image barely
    # moves a pixel, so the translation alone is not asked for
    assert np.all(px < 0.35 * px0) and deg.mean() < 0.25 * 1.5, (px0, px, deg)
    assert moved["loss_last"] < moved["loss_first"] and moved["mean_deg"] > 0.5
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())
    with pytest.raises(ValueError, match="align_steps"):
        EvalConfig(run=str(out), align_steps=-1)
    res = evaluate(EvalConfig(run=str(out), split="test", align_steps=3, align_rays=256, coverage=True), progress=False)
    a = res["aligned"]
    assert a["steps"] == 3 and len(a["per_frame_psnr"]) == res["n_frames"] and np.isfinite(a["psnr_affine"])
    assert np.isfinite(a["depth_mae_m"]) and a["moved"]["max_cm"] >= a["moved"]["mean_cm"] >= 0
    # each held-out frame's nearest training camera, centre cm + axis degrees (10° weigh as 10 cm) minimal
    train_c2w = np.stack([f.c2w for f in load_scene(tiny_scene, split="train").frames])
    for i, f in enumerate(frames):
        score = 100 * np.linalg.norm(train_c2w[:, :3, 3] - f.c2w[:3, 3], axis=1) + np.degrees(
            np.arccos(np.clip(train_c2w[:, :3, 2] @ f.c2w[:3, 2], -1, 1)))
        assert res["per_frame_nearest_train_cm"][i] + res["per_frame_nearest_train_deg"][i] == pytest.approx(score.min())
    for cov in (res["coverage"], a["coverage"]):
        assert sum(v["share"] for v in cov.values()) == pytest.approx(1.0)
        assert cov["seen"]["share"] > 0.5 and np.isfinite(cov["seen"]["psnr"])


def test_coverage_masks_split_held_out_pixels_by_what_training_frames_saw(tiny_scene):
    """A held-out frame that is a training frame is seen wherever it has depth; with no training frame nothing
    is; a far-off depth (a surface no training frame measured) is unseen; pixels without depth are their own
    class; the three always partition the image.  The pooled PSNR weighs pixels, not frames."""
    from fastunc.nerf_eval import _Pooled, coverage_masks

    train = load_scene(tiny_scene, split="train").frames
    test = load_scene(tiny_scene, split="test").frames
    f = dataclasses.replace(train[0], depth=train[0].depth.copy())
    f.depth[:5] = 0.0  # a band without depth
    f.depth[10:15] *= 3.0  # a surface beyond the room: no training frame measured it
    m = coverage_masks([f, test[0]], train)[0]
    assert np.array_equal(m["no_depth"], ~f.valid) and m["no_depth"][:5].all()
    assert not m["seen"][10:15].any() and m["unseen"][10:15].all()
    rest = np.ones(f.hw, bool)
    rest[:5] = rest[10:15] = False
    assert m["seen"][rest & f.valid].mean() > 0.99
    assert np.array_equal(m["seen"] ^ m["unseen"] ^ m["no_depth"], np.ones(f.hw, bool))
    none = coverage_masks([f], [])[0]
    assert not none["seen"].any() and np.array_equal(none["unseen"], f.valid)
    pooled = _Pooled()
    gt = np.zeros(f.hw + (3,))
    pred = gt + np.where(m["no_depth"], 0.1, 0.01)[..., None]
    depth = f.depth + np.where(m["unseen"], 0.5, 0.02)
    pooled.add(pred, gt, m, depth, f.depth)
    r = pooled.result()
    assert r["no_depth"]["psnr"] == pytest.approx(20.0) and r["seen"]["psnr"] == pytest.approx(40.0)
    assert r["seen"]["depth_mae_m"] == pytest.approx(0.02) and r["unseen"]["depth_p95_m"] == pytest.approx(0.5)
    assert "depth_mae_m" not in r["no_depth"]
    assert r["no_depth"]["share"] == pytest.approx(m["no_depth"].mean())
