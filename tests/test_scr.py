"""E-SCRNet: network, dataset/augmentation, rendered-view reader, training, checkpoints, predict,
localization end to end, CLI. Runs on a tiny demo scene (64×48) with a narrow net."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from fastunc import cli
import fastunc.scr_train as st
from fastunc.demo_scene import make_demo_scene
from fastunc.evidential import kappa_from_variance
from fastunc.localize import run_localize
from fastunc.localizer import LocalizeConfig, learning_curve_point
from fastunc.scene import load_scene
from fastunc.scr_net import NetConfig, SCRNet, count_macs, count_params
from fastunc.clock import TickClock, use_clock
from fastunc.scr_data import SCRDataset, ViewTargets, frame_targets, load_render_views
from fastunc.scr_predict import PredictConfig, load_checkpoint, predict_frame, run_predict, save_checkpoint
from fastunc.scr_train import TrainConfig

TINY = dict(downscale=1, every=1, width=16, head_width=32, batch_size=4, lr=5e-3, ckpt_every=1000, log_every=10,
            restart=0.0, restarts=1,  # one LR cycle unless a test asks for the warm restart(s)
            stop="cap")  # the fixed schedule unless a test asks for the plateau rule (tests/test_scr_schedule.py)


def run_train(cfg, curve_point=learning_curve_point):
    """As the CLI and the pipeline train: the learning curve scored by localizing the eval split."""
    return st.run_train(cfg, curve_point)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo") / "scene"
    return make_demo_scene(root, width=64, height=48, n_train=24, n_test=6, supersample=1)


@pytest.fixture(scope="module")
def trained(demo, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "ev"
    # 4 frames, no augmentation: a tiny net starts fitting them within 300 steps (150 were too few for the NIG loss)
    cfg = TrainConfig(scene=str(demo), out=str(run), steps=300, seed=0, aug_rotation_deg=0, aug_scale=1.0, aug_shift=0,
                      aug_brightness=0, aug_contrast=0, **{**TINY, "every": 6})
    run_train(cfg)
    return run, cfg


def _median_train_error(net, ckpt, frames):
    errs = []
    for fr in frames:
        pred = predict_frame(net, fr.rgb, ckpt["center"])
        gt = frame_targets(fr, np.zeros(3)).coords[4::8, 4::8]
        ok = np.isfinite(gt).all(-1)
        errs.append(np.linalg.norm(pred["coords"] - gt, axis=-1)[ok])
    return float(np.median(np.concatenate(errs)))


# ----------------------------------------------------------------------------------------------
# network


def test_net_shapes_and_documented_size():
    net = SCRNet()
    assert count_params(net) == 674_828  # documented in the scr_net docstring
    assert abs(count_macs(net) / 1e9 - 1.023) < 0.001
    x = torch.zeros(2, 3, 240, 320)
    assert net(x).shape == (2, 12, 30, 40)
    out = net.eval().predict(x)
    assert set(out) == {"coords", "epistemic", "aleatoric"}
    assert (out["epistemic"] > 0).all() and (out["aleatoric"] > 0).all()
    l1 = SCRNet(NetConfig(head="l1", width=8, head_width=16))
    assert set(l1.eval().predict(torch.zeros(1, 3, 16, 16))) == {"coords"}
    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.zeros(1, 3, 20, 24))
    with pytest.raises(ValueError, match="head"):
        NetConfig(head="l2")
    c = SCRNet.cell_centers(2, 3)
    assert c.shape == (2, 3, 2) and tuple(c[1, 2]) == (20.5, 12.5)


# ----------------------------------------------------------------------------------------------
# dataset


def _pixel_view(H=48, W=64):
    """A view whose coordinates are its own pixel indices (u, v, 0) and whose colours encode them."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    rgb = np.stack([u * 2, v * 2, np.zeros_like(u)], -1).astype(np.uint8)
    return ViewTargets("px", rgb, np.stack([u, v, np.zeros_like(u)], -1), np.ones((H, W), np.float32))


@pytest.mark.parametrize("shift, crop, hw", [(0.0, 1.0, (48, 64)), (0.25, 1.0, (48, 64)), (0.25, 0.5, (24, 32)),
                                              (0.0, 0.7, (32, 40))])
def test_augmentation_keeps_targets_consistent(shift, crop, hw):
    cfg = TrainConfig(scene="", aug_rotation_deg=15, aug_scale=1.3, aug_shift=shift, aug_brightness=0, aug_contrast=0,
                      crop=crop)
    ds = SCRDataset([_pixel_view()], cfg)
    rng = np.random.default_rng(0)
    h, w = hw[0] // 8, hw[1] // 8
    checked = 0
    for _ in range(5):
        img, coords, mask, weight = ds.item(0, rng)
        assert img.shape == (3, *hw) and coords.shape == (3, h, w) and mask.shape == (h, w)
        ys, xs = np.nonzero(mask)
        checked += len(ys)
        # the augmented image at a cell centre shows the pixel whose coordinates are the target
        seen_u = img[0, ys * 8 + 4, xs * 8 + 4] / 2
        seen_v = img[1, ys * 8 + 4, xs * 8 + 4] / 2
        assert np.abs(seen_u - coords[0, ys, xs]).max() <= 1.0
        assert np.abs(seen_v - coords[1, ys, xs]).max() <= 1.0
        assert (weight[~mask] == 0).all() and (coords[:, ~mask] == 0).all()
    assert checked >= 5 * h * w // 3  # most cells of the samples were compared


def test_crops_are_random_windows_of_the_image():
    cfg = TrainConfig(scene="", aug_rotation_deg=0, aug_scale=1.0, aug_shift=0.0, aug_brightness=0, aug_contrast=0,
                      crop=0.5)
    ds = SCRDataset([_pixel_view()], cfg)
    rng = np.random.default_rng(2)
    corners = set()
    for _ in range(12):
        img, coords, mask, _ = ds.item(0, rng)
        assert img.shape == (3, 24, 32) and mask.all()  # a window inside the image: every cell has its target
        ys, xs = np.mgrid[0:3, 0:4]
        du, dv = coords[0] - (xs * 8 + 4), coords[1] - (ys * 8 + 4)
        assert np.ptp(du) == 0 and np.ptp(dv) == 0  # one common offset: the window's corner
        assert 0 <= du.min() <= 64 - 32 and 0 <= dv.min() <= 48 - 24
        corners.add((int(du[0, 0]), int(dv[0, 0])))
    assert len(corners) >= 10  # drawn per sample
    batch = ds.sample([0, 0, 0], rng)
    assert batch["image_B3HW"].shape == (3, 3, 24, 32) and batch["coords_B3hw"].shape == (3, 3, 3, 4)
    full = ds.item(0, None)  # no augmentation, no crop: the learning curve and prediction see whole images
    assert full[0].shape == (3, 48, 64)
    tiny = SCRDataset([_pixel_view()], TrainConfig(scene="", crop=0.05)).item(0, rng)
    assert tiny[0].shape == (3, 8, 8)  # at least one output cell
    for bad in (1.5, -0.5):
        with pytest.raises(ValueError, match="crop"):
            TrainConfig(scene="", crop=bad)


def test_auto_crop_and_batch_follow_the_image_width():
    from fastunc.scr_train import resolve_batch

    auto = TrainConfig(scene="")
    assert (auto.crop, auto.batch_size) == (0.0, 0)
    got = {w: (c.crop, c.batch_size) for w in (640, 320, 160, 64) for c in [resolve_batch(auto, w)]}
    assert got == {640: (0.25, 128), 320: (0.5, 32), 160: (1.0, 8), 64: (1.0, 8)}  # 8 whole images' pixels
    def resolved(**given):
        c = resolve_batch(replace(auto, **given), 320)
        return c.crop, c.batch_size

    assert resolved(crop=1.0) == (1.0, 8)
    assert resolved(batch_size=5) == (0.5, 5)
    assert resolved(crop=0.7, batch_size=3) == (0.7, 3)
    assert resolved(batch_images=4) == (0.5, 16)  # half the pixels: 16 crops of half the side
    assert resolved(batch_images=4, batch_size=5) == (0.5, 5)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(scene="", batch_size=-1)
    with pytest.raises(ValueError, match="batch_images"):
        TrainConfig(scene="", batch_images=0)


def test_shift_augmentation_translates_the_image():
    cfg = TrainConfig(scene="", aug_rotation_deg=0, aug_scale=1.0, aug_shift=0.25, aug_brightness=0, aug_contrast=0)
    ds = SCRDataset([_pixel_view()], cfg)
    rng = np.random.default_rng(1)
    offsets = set()
    for _ in range(8):
        img, coords, mask, _ = ds.item(0, rng)
        ys, xs = np.nonzero(mask)
        # pure translation: every valid cell's target is its own pixel moved by one common offset
        du, dv = coords[0, ys, xs] - (xs * 8 + 4), coords[1, ys, xs] - (ys * 8 + 4)
        assert np.ptp(du) <= 1 and np.ptp(dv) <= 1
        assert np.abs(du).max() <= 0.25 * 64 + 1 and np.abs(dv).max() <= 0.25 * 48 + 1
        offsets.add((int(np.rint(du.mean())), int(np.rint(dv.mean()))))
        # cells whose source lies outside the image are masked out, the others kept
        assert mask.sum() >= (6 - np.ceil(abs(dv.mean()) / 8) - 1) * (8 - np.ceil(abs(du.mean()) / 8) - 1)
    assert len(offsets) >= 6  # the shift is drawn per sample
    with pytest.raises(ValueError, match="aug_shift"):
        TrainConfig(scene="", aug_shift=1.5)


def test_dataset_without_augmentation_matches_backprojection(demo):
    fr = load_scene(demo, split="train", every=8).frames[0]
    center = np.array([1.0, 2.0, 0.5])
    ds = SCRDataset([frame_targets(fr, center)], TrainConfig(scene=""))
    batch = ds.sample([0], None)
    assert batch["image_B3HW"].shape == (1, 3, 48, 64)
    from fastunc.geometry import backproject

    pts = backproject(fr.depth, fr.K, fr.c2w)[4::8, 4::8] - center
    np.testing.assert_allclose(batch["coords_B3hw"][0].permute(1, 2, 0).numpy(), pts, atol=1e-5)
    assert batch["mask_Bhw"].all()


def _write_render_dir(demo, out, H=48, W=64):
    """A render-stage folder: frames layout + .unc.npz, with a noisy left half."""
    out.mkdir()
    sc = load_scene(demo, split="train", every=12)
    (out / "camera-intrinsics.txt").write_text("\n".join(" ".join(map(str, r)) for r in sc.frames[0].K) + "\n")
    for fr in sc.frames:
        cv2.imwrite(str(out / f"{fr.name}.color.png"), fr.rgb[..., ::-1])
        cv2.imwrite(str(out / f"{fr.name}.depth.png"), (fr.depth * 1000).round().astype(np.uint16))
        np.savetxt(out / f"{fr.name}.pose.txt", fr.c2w)
        cvar = np.full((H, W), 0.01, np.float32)
        cvar[:, : W // 2] = 0.5  # over max_color_var → ignored
        np.savez(out / f"{fr.name}.unc.npz", depth=fr.depth.astype(np.float32), color_var=cvar,
                 depth_var=np.full((H, W), 0.02, np.float32), opacity=np.ones((H, W), np.float32))
    return sc


def test_render_views_masks_and_kappa(demo, tmp_path):
    sc = _write_render_dir(demo, tmp_path / "render")
    cfg = TrainConfig(scene="", downscale=1)
    views = load_render_views(tmp_path / "render", np.zeros(3), cfg)
    assert len(views) == len(sc.frames)
    w = views[0].weight
    assert (w[:, :32] == 0).all()
    np.testing.assert_allclose(w[:, 32:], kappa_from_variance(0.01, 0.02), rtol=1e-6)
    # renders at twice the training resolution are brought down to it
    big = tmp_path / "render2x"
    big.mkdir()
    for f in (tmp_path / "render").iterdir():
        if f.name.endswith(".npz"):
            with np.load(f) as z:
                np.savez(big / f.name, **{k: cv2.resize(z[k], (128, 96), interpolation=cv2.INTER_NEAREST) for k in z})
        elif f.name.endswith(".png"):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(big / f.name), cv2.resize(img, (128, 96), interpolation=cv2.INTER_NEAREST))
        elif f.name == "camera-intrinsics.txt":
            K = np.loadtxt(f)
            K[:2] *= 2
            np.savetxt(big / f.name, K)
        else:
            (big / f.name).write_bytes(f.read_bytes())
    views2 = load_render_views(big, np.zeros(3), cfg, hw=(48, 64))
    assert views2[0].weight.shape == (48, 64)
    np.testing.assert_allclose(views2[0].weight, w, rtol=1e-5)
    ok = np.isfinite(views2[0].coords).all(-1) & np.isfinite(views[0].coords).all(-1)
    assert np.median(np.abs(views2[0].coords - views[0].coords)[ok]) < 0.02
    with pytest.raises(ValueError, match="integer"):
        load_render_views(big, np.zeros(3), cfg, hw=(40, 64))
    # missing uncertainty file → error naming it
    (tmp_path / "render" / f"{sc.frames[0].name}.unc.npz").unlink()
    with pytest.raises(FileNotFoundError, match="unc.npz"):
        load_render_views(tmp_path / "render", np.zeros(3), cfg)
    with pytest.raises(FileNotFoundError, match="render folder"):
        load_render_views(tmp_path / "nope", np.zeros(3), cfg)


def test_bad_unc_file_named(demo, tmp_path):
    sc = _write_render_dir(demo, tmp_path / "render")
    bad = tmp_path / "render" / f"{sc.frames[0].name}.unc.npz"
    np.savez(bad, depth=np.zeros((48, 64), np.float32))
    with pytest.raises(ValueError, match="color_var"):
        load_render_views(tmp_path / "render", np.zeros(3), TrainConfig(scene="", downscale=1))


# ----------------------------------------------------------------------------------------------
# training, checkpoints


def test_tiny_training_lowers_coordinate_error(trained, demo):
    run, cfg = trained
    net, ckpt = load_checkpoint(run)
    frames = load_scene(demo, split="train", every=6).frames
    untrained = SCRNet(NetConfig(width=16, head_width=32, coord_scale=net.cfg.coord_scale)).eval()
    before = _median_train_error(untrained, ckpt, frames)
    after = _median_train_error(net, ckpt, frames)
    assert after < 0.9 * before, (before, after)  # 300 tiny steps: 2.08 m → 1.37 m measured
    assert ckpt["step"] == 300 and ckpt["final"]
    assert json.loads((run / "config.json").read_text())["steps"] == 300
    hist = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    assert hist[-1]["step"] == 300


def test_resume_and_finetune(trained, tmp_path):
    run, cfg = trained
    # resume: copy the run, ask for more steps
    import shutil

    run2 = tmp_path / "resumed"
    shutil.copytree(run, run2)
    run_train(replace(cfg, out=str(run2), steps=305, resume=True))
    _, ck2 = load_checkpoint(run2)
    assert ck2["step"] == 305
    # finetune: new run initialised from the trained weights, same scene centre
    run_train(replace(cfg, out=str(tmp_path / "ft"), steps=3, init=str(run)))
    _, ck3 = load_checkpoint(tmp_path / "ft")
    _, ck1 = load_checkpoint(run)
    assert ck3["step"] == 3 and ck3["center"] == ck1["center"]
    with pytest.raises(ValueError, match="head"):
        run_train(replace(cfg, out=str(tmp_path / "ft2"), steps=1, init=str(run), loss="l1"))
    with pytest.raises(FileNotFoundError, match="resume"):
        run_train(replace(cfg, out=str(tmp_path / "none"), resume=True))


def test_bad_checkpoints_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="garbage.pt"):
        load_checkpoint(garbage)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ValueError, match="other.pt.*not a fastunc SCR checkpoint"):
        load_checkpoint(other)
    wrong = tmp_path / "wrong.pt"
    save_checkpoint(wrong, {"format": "fastunc.scr", "version": 1, "net_config": {"width": 8},
                            "state_dict": {"bogus": torch.zeros(1)}})
    with pytest.raises(ValueError, match="wrong.pt.*architecture"):
        load_checkpoint(wrong)


def test_bad_scenes_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_scene"):
        run_train(TrainConfig(scene=str(tmp_path / "no_such_scene"), out=str(tmp_path / "r")))
    empty = tmp_path / "empty_scene"
    empty.mkdir()
    with pytest.raises((ValueError, FileNotFoundError), match="empty_scene"):
        run_train(TrainConfig(scene=str(empty), out=str(tmp_path / "r")))
    with pytest.raises(ValueError, match="loss"):
        TrainConfig(scene="x", loss="l2")


# ----------------------------------------------------------------------------------------------
# predict, localize, CLI


def test_predict_writes_maps_and_previews(trained, demo, tmp_path):
    run, _ = trained
    out = run_predict(PredictConfig(run=str(run), scene=str(demo), out=str(tmp_path / "pred")))
    files = sorted(out.glob("*.scr.npz"))
    assert len(files) == 6
    with np.load(files[0]) as z:
        assert z["coords"].shape == (6, 8, 3) and z["epistemic"].shape == (6, 8, 3)
        assert z["aleatoric"].shape == (6, 8, 3) and z["pixels"].shape == (6, 8, 2)
        assert (z["epistemic"] > 0).all()
    assert len(list(out.glob("*.epistemic.png"))) == 6


def test_localize_end_to_end(trained, demo, tmp_path):
    run, _ = trained
    rep = run_localize(LocalizeConfig(run=str(run), scene=str(demo), out=str(tmp_path / "loc"), reproj_px=3.0))
    s = rep["summary"]
    assert s["n_queries"] == 6 and s["mean_correspondences"] == 29  # ceil(0.6 · 48)
    for f in ("report.md", "report.json", "errors.tsv", "cdf.png", "trajectory.png"):
        assert (tmp_path / "loc" / f).is_file(), f
    assert json.loads((tmp_path / "loc" / "report.json").read_text())["summary"]["n_queries"] == 6
    rep_u = run_localize(LocalizeConfig(run=str(run), scene=str(demo), out=str(tmp_path / "loc_u"),
                                        mode="uncertain", plots=False))
    assert rep_u["summary"]["mean_correspondences"] == 19


def test_cli_l1_baseline_and_localize_all(demo, tmp_path, capsys):
    run = tmp_path / "l1"
    rc = cli.main(["scr", "train", str(demo), "--out", str(run), "--loss", "l1", "--steps", "3", "--every", "4",
                   "--downscale", "1", "--width", "8", "--batch-size", "2", "--stop", "cap"])
    assert rc == 0
    net, ckpt = load_checkpoint(run)
    assert not net.evidential and ckpt["train_config"]["loss"] == "l1"
    # from scratch the CLI trains the default cycles: 6 real frames are sparse, so two warm restarts (3 + 2 + 2
    # steps: resolve_restarts); with --init one cycle, unless told
    tc = ckpt["train_config"]
    assert (tc["restart"], tc["restarts"], ckpt["step"]) == (TrainConfig(scene="").restart, st.SPARSE_RESTARTS, 3 + 2 * 2)
    # the CLI hands the trainer the localizer's scorer: a curve point at step 0 and every step (7 // 10 -> 1)
    assert [p["step"] for p in st.read_curve(run)] == list(range(8))
    small = ["--loss", "l1", "--steps", "2", "--every", "4", "--downscale", "1", "--batch-size", "2"]
    assert cli.main(["scr", "train", str(demo), "--out", str(tmp_path / "ft"), "--init", str(run), *small]) == 0
    assert load_checkpoint(tmp_path / "ft")[1]["step"] == 2
    assert cli.main(["scr", "train", str(demo), "--out", str(tmp_path / "ft2"), "--init", str(run), *small,
                     "--restart", "1", "--restarts", "1"]) == 0
    assert load_checkpoint(tmp_path / "ft2")[1]["step"] == 4
    rc = cli.main(["localize", str(run), str(demo), "--mode", "confident", "--out", str(tmp_path / "x")])
    assert rc == 2 and "evidential" in capsys.readouterr().err
    rc = cli.main(["localize", str(run), str(demo), "--mode", "all", "--out", str(tmp_path / "loc"), "--no-plots"])
    assert rc == 0 and (tmp_path / "loc" / "report.md").is_file()


# ----------------------------------------------------------------------------------------------
# batches of real and rendered views, learning curve, precision, default resolution, TSDF geometry


def test_batch_order_keeps_a_real_share_and_cycles_each_source():
    from fastunc.scr_data import BatchOrder

    rng = np.random.default_rng(0)
    bo = BatchOrder(n_real=5, n_extra=20, batch_size=8, real_fraction=0.5)
    batches = [bo.next(rng) for _ in range(10)]
    for b in batches:
        assert len(b) == 8 and (b < 5).sum() == 4 and ((b >= 5) & (b < 25)).sum() == 4
    real = np.concatenate([b[b < 5] for b in batches])
    np.testing.assert_array_equal(np.bincount(real, minlength=5), [8] * 5)  # 8 epochs of the 5 real frames
    rendered = np.concatenate([b[b >= 5] for b in batches])
    np.testing.assert_array_equal(np.bincount(rendered - 5, minlength=20), [2] * 20)
    # no rendered views, or real_fraction 0: one pool, every index once per epoch
    for bo in (BatchOrder(12, 0, 4, 0.5), BatchOrder(6, 6, 4, 0.0)):
        idx = np.concatenate([bo.next(rng) for _ in range(3)])
        np.testing.assert_array_equal(np.sort(idx), np.arange(12))


def test_learning_curve_is_logged(trained):
    run, cfg = trained
    pts = [json.loads(line) for line in (run / "curve.jsonl").read_text().splitlines()]
    assert [p["step"] for p in pts] == list(range(0, 301, 30))  # eval_every = steps / 10, plus step 0
    for p in pts:
        assert set(p) >= {"step", "seconds", "median_t_cm", "median_r_deg", "acc_5cm_5deg", "coord_l1_m"}
        assert np.isfinite(p["coord_l1_m"]) and p["median_t_cm"] > 0
    assert pts[-1]["coord_l1_m"] < pts[0]["coord_l1_m"]  # the test-split coordinates improve with training
    assert all(b["seconds"] >= a["seconds"] for a, b in zip(pts, pts[1:]))


def test_no_learning_curve_without_a_scorer(demo, tmp_path):
    run = tmp_path / "plain"
    st.run_train(TrainConfig(scene=str(demo), out=str(run), steps=2, seed=0, **TINY))  # eval_split "test", no scorer
    assert (run / "checkpoint.pt").is_file() and not (run / "curve.jsonl").exists()


def test_time_budget_stops_early_and_compresses_the_schedule(demo, tmp_path):
    # the budget is read on an injected clock that ticks 0.05 s per reading (one per step): 1.8 s are
    # ~36 steps on any host, however loaded
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "budget"), steps=100_000, minutes=0.03, seed=0,
                      **{**TINY, "log_every": 1, "crop": 0.5, "batch_size": 0})  # and on crops, batch auto
    with use_clock(TickClock(0.05)):
        run_train(cfg)
    ran = json.loads((tmp_path / "budget" / "config.json").read_text())
    assert (ran["crop"], ran["batch_size"]) == (0.5, 32)  # the run records what it resolved
    hist = [json.loads(line) for line in (tmp_path / "budget" / "history.jsonl").read_text().splitlines()]
    ckpt = torch.load(tmp_path / "budget" / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == pytest.approx(1.8 / 0.05, abs=2) and not ckpt["final"]
    assert ckpt["train_seconds"] == pytest.approx(1.8, abs=0.15)  # the budget, to the last curve point's and save's ticks
    # the 1-cycle schedule follows the clock, not the step count: the LR is near its floor at the end
    assert max(h["lr"] for h in hist) > 0.5 * cfg.lr and hist[-1]["lr"] < 0.1 * cfg.lr
    pts = [json.loads(line) for line in (tmp_path / "budget" / "curve.jsonl").read_text().splitlines()]
    assert [p["step"] for p in pts] == [0, ckpt["step"]]  # the curve ends where the net stopped


def test_resume_before_the_first_checkpoint_starts_the_run_over(demo, tmp_path):
    # a run stopped before its first checkpoint (a full disk, a kill) has only config.json: --resume, as the
    # error message advises, trains it from step 0, to the weights a straight run ends with; a folder that is no
    # run at all is still refused
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "s"), steps=4, seed=0, eval_split="", **TINY)
    run_train(cfg)
    run = tmp_path / "r"
    with pytest.raises(FileNotFoundError, match="not an SCR run"):
        run_train(replace(cfg, out=str(run), resume=True))
    run.mkdir()
    (run / "config.json").write_text("{}")
    run_train(replace(cfg, out=str(run), resume=True))
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False) for d in (tmp_path / "s", run))
    assert a["step"] == b["step"] == 4
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])


def test_resume_keeps_the_batch_the_run_started_with(demo, tmp_path):
    run = tmp_path / "r"
    cfg = TrainConfig(scene=str(demo), out=str(run), steps=4, seed=0, eval_split="",
                      **{**TINY, "crop": 0.5, "batch_size": 3})
    run_train(cfg)
    run_train(replace(cfg, steps=6, crop=0.0, batch_size=0, resume=True))  # resumed with the options left on auto
    ran = json.loads((run / "config.json").read_text())
    assert (ran["crop"], ran["batch_size"]) == (0.5, 3)  # the run's own, not auto's (1.0, 8) at 64 px
    # an older run: its checkpoint records no crop (it trained on whole images)
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    del ck["train_config"]["crop"]
    torch.save(ck, run / "checkpoint.pt")
    run_train(replace(cfg, steps=8, crop=0.0, batch_size=0, resume=True))
    ran = json.loads((run / "config.json").read_text())
    assert (ran["crop"], ran["batch_size"]) == (1.0, 3)


def test_l1_warmup_loss_is_the_l1_loss_on_gamma():
    from fastunc.evidential import evidential_loss, l1_loss
    from fastunc.scr_train import _loss_and_error

    torch.manual_seed(0)
    net = SCRNet(NetConfig(width=8, head_width=16, coord_scale=2.0))
    batch = {"image_B3HW": torch.rand(2, 3, 32, 48) * 255, "coords_B3hw": torch.randn(2, 3, 4, 6),
             "mask_Bhw": torch.rand(2, 4, 6) > 0.3, "weight_Bhw": torch.rand(2, 4, 6)}
    raw = net(batch["image_B3HW"])
    args = (batch["coords_B3hw"], batch["mask_Bhw"], batch["weight_Bhw"])
    l1, _ = _loss_and_error(net, batch, 0.01, evidential=True, l1=True)
    ev, _ = _loss_and_error(net, batch, 0.01, evidential=True, l1=False)
    torch.testing.assert_close(l1, l1_loss(raw[:, :3], *args))
    torch.testing.assert_close(ev, evidential_loss(raw, *args, lam=0.01))


def test_precision_and_default_resolution(demo, caplog):
    from fastunc.scr_train import auto_downscale, resolve_precision

    assert resolve_precision("fp32") == "fp32"
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    assert resolve_precision("auto") == ("bf16" if native else "fp32")
    with caplog.at_level("WARNING"):
        assert resolve_precision("bf16") == "bf16"
    assert ("emulated" in caplog.text) == (not native)
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(scene="", precision="fp16")
    # the 64-px demo frames: ~320 px wide is downscale 1; the rule rounds width / target
    assert auto_downscale(demo, "train") == 1
    assert auto_downscale(demo, "train", width=32) == 2
    assert auto_downscale(demo, "train", width=20) == 3


def test_rendered_views_take_their_coordinates_from_the_tsdf(demo, tmp_path):
    from fastunc.tsdf import fuse_tsdf

    sc = _write_render_dir(demo, tmp_path / "render")
    # the render's depth is wrong by 0.5 m in a block: its colour there belongs to another surface
    for fr in sc.frames:
        p = tmp_path / "render" / f"{fr.name}.unc.npz"
        with np.load(p) as z:
            arrs = dict(z)
        arrs["depth"][10:30, 36:56] += 0.5
        np.savez(p, **arrs)
    cfg = TrainConfig(scene="", downscale=1, tsdf_agree_m=0.05)
    real = load_scene(demo, split="train").frames
    vol = fuse_tsdf(real)
    plain = load_render_views(tmp_path / "render", np.zeros(3), cfg)
    fused = load_render_views(tmp_path / "render", np.zeros(3), cfg, tsdf=vol)
    for fr, vp, vt in zip(sc.frames, plain, fused):
        assert (vp.weight[10:30, 36:56] > 0).all()  # the render alone trusts the wrong depth
        assert (vt.weight[10:30, 36:56] == 0).all()  # the TSDF disagrees by 0.5 m: ignored
        gt = frame_targets(fr, np.zeros(3)).coords
        ok = vt.weight > 0
        assert ok[:, 32:].mean() > 0.5
        assert np.median(np.linalg.norm(vt.coords[ok] - gt[ok], axis=-1)) < 0.01


def test_rendered_views_colour_is_checked_against_the_nearest_real_frames(demo, tmp_path):
    from fastunc.geometry import color_agreement
    from fastunc.scr_data import nearest_frames

    sc = _write_render_dir(demo, tmp_path / "render")
    names = {fr.name for fr in sc.frames}
    real = [fr for fr in load_scene(demo, split="train").frames if fr.name not in names]  # other viewpoints only
    for fr in sc.frames:  # a wrong patch of colour in every view (a floater, a smear)
        p = tmp_path / "render" / f"{fr.name}.color.png"
        img = cv2.imread(str(p))
        img[10:30, 36:56] ^= 0x80  # every channel off by half the range
        cv2.imwrite(str(p), img)
    off = load_render_views(tmp_path / "render", np.zeros(3), TrainConfig(scene="", downscale=1))
    cfg = TrainConfig(scene="", downscale=1, view_color_tol=0.1, view_color_frames=3)
    on = load_render_views(tmp_path / "render", np.zeros(3), cfg, real=real)
    right = np.ones((48, 64), bool)  # the views' pixels the variance mask keeps, but the wrong patch
    right[:, :32] = False
    right[10:30, 36:56] = False
    for fr, vo, vc in zip(sc.frames, off, on):
        assert (vo.weight[10:30, 36:56] > 0).all()  # without the check the wrong colours are trained on
        assert (vc.weight[10:30, 36:56] == 0).all()
        seen, _ = color_agreement(fr.rgb, fr.depth, fr.K, fr.c2w,
                                  [(o.rgb, o.depth, o.K, o.c2w) for o in nearest_frames(real, fr.c2w, 3)])
        assert seen[right].mean() > 0.7
        assert (vc.weight[right & seen] > 0).mean() > 0.95  # consistent colours stay where the frames see them
        assert not (vc.weight[~seen] > 0).any()  # and what no real frame sees is not trusted
        assert not (vc.weight[vo.weight == 0] > 0).any()  # the check only ever removes pixels
    with pytest.raises(ValueError, match="real frames"):
        load_render_views(tmp_path / "render", np.zeros(3), cfg)
    with pytest.raises(ValueError, match="view_color_tol"):
        TrainConfig(scene="", view_color_tol=-0.1)


def _train_killed_at_first_checkpoint(cfg: TrainConfig, monkeypatch) -> None:
    """Train ``cfg`` until its first mid-run checkpoint is written, then die (as a killed job would)."""
    real_save = st.save_checkpoint

    def save_then_die(path, payload):
        real_save(path, payload)
        if not payload["final"]:
            raise KeyboardInterrupt("killed after the first checkpoint")

    monkeypatch.setattr(st, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run_train(cfg)
    monkeypatch.setattr(st, "save_checkpoint", real_save)


def _assert_same_weights(run_a, run_b) -> None:
    a, b = load_checkpoint(run_a)[0].state_dict(), load_checkpoint(run_b)[0].state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_interrupted_run_resumes_to_the_same_weights(demo, tmp_path, monkeypatch):
    """A run killed after its mid-run checkpoint and resumed ends bit-identical to an uninterrupted one
    (the RNG and the batch queues of real and rendered views are checkpointed)."""
    sc = _write_render_dir(demo, tmp_path / "render")
    assert sc.frames
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "full"), steps=10, seed=3, eval_split="",
                      extra=[str(tmp_path / "render")], view_geometry="render",
                      **{**TINY, "every": 5, "batch_size": 3, "ckpt_every": 4})
    run_train(cfg)
    cut = replace(cfg, out=str(tmp_path / "cut"))
    _train_killed_at_first_checkpoint(cut, monkeypatch)
    assert load_checkpoint(tmp_path / "cut")[1]["step"] == 4
    stale = tmp_path / "cut" / ".checkpoint.pt.x1y2z3.tmp"  # a kill during the next checkpoint's write leaves this
    stale.write_bytes(b"partial")
    run_train(replace(cut, resume=True))
    _assert_same_weights(tmp_path / "full", tmp_path / "cut")
    assert not stale.exists()


def test_eval_frames_reads_only_the_evenly_spaced_frames(demo, monkeypatch):
    from fastunc import scene, scr_train
    from fastunc.scene import split_names

    names = split_names(demo, "test")
    read = []
    real_load = scene.load_scene  # every frame read goes through it (scene.load_spaced calls it)
    monkeypatch.setattr(scene, "load_scene", lambda *a, **k: read.append(k.get("names")) or real_load(*a, **k))
    frames = scr_train._eval_frames(TrainConfig(scene=str(demo), eval_frames=3, downscale=1))
    assert len(names) == 6
    want = [names[0], names[2], names[5]]  # linspace(0, 5, 3) = 0, 2.5, 5, rounded half to even
    assert [f.name for f in frames] == want and read == [want]  # one read, of exactly those frames
    assert scr_train._eval_frames(TrainConfig(scene=str(demo), eval_split="")) == []
    assert scr_train._eval_frames(TrainConfig(scene=str(demo), eval_split="nope")) == []  # logged, no curve


def _lrs(run) -> list[float]:
    return [json.loads(line)["lr"] for line in (run / "history.jsonl").read_text().splitlines()]


def _record_l1_flags(monkeypatch) -> tuple[list[bool], object]:
    """Patch the training loss to record, per step, whether it ran the L1 phase; returns (the flags list,
    the real loss function, to restore)."""
    flags = []
    real_loss = st._loss_and_error

    def loss_recording(*a, **kw):
        flags.append(kw["l1"])
        return real_loss(*a, **kw)

    monkeypatch.setattr(st, "_loss_and_error", loss_recording)
    return flags, real_loss


def test_warm_restart_is_a_second_cycle_as_finetuning_the_net_again_would_run(demo, tmp_path, monkeypatch):
    """steps + restart: after the first cycle a fresh Adam and a new 1-cycle schedule, without the L1
    phase: the same LR and loss sequence as training one cycle and then finetuning it (restart 0,
    l1_warmup 0) for restart × steps; resumable inside the second cycle."""
    flags, real_loss = _record_l1_flags(monkeypatch)
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "two"), steps=8, seed=1, eval_split="",
                      **{**TINY, "every": 5, "log_every": 1, "restart": 0.5, "l1_warmup": 0.5})
    assert st.cycles(cfg) == [8, 4] and st.cycles(replace(cfg, restart=0.0)) == [8]
    run_train(cfg)
    _, ck = load_checkpoint(tmp_path / "two")
    assert ck["step"] == 12 and ck["final"] and (ck["cycle"], ck["cycle_start"]) == (1, 8)
    assert {float(s["step"]) for s in ck["optimizer"]["state"].values()} == {4.0}  # Adam restarted at step 8
    assert flags == [True] * 4 + [False] * 8  # the L1 phase is the first cycle's only
    # the two-stage version: one cycle, then a finetuning of it
    flags.clear()
    one = replace(cfg, out=str(tmp_path / "one"), restart=0.0)
    run_train(one)
    run_train(replace(one, out=str(tmp_path / "ft"), init=str(tmp_path / "one"), steps=4, l1_warmup=0.0))
    assert flags == [True] * 4 + [False] * 8
    assert _lrs(tmp_path / "two") == pytest.approx(_lrs(tmp_path / "one") + _lrs(tmp_path / "ft"), rel=1e-12)
    assert max(_lrs(tmp_path / "two")[8:]) > 0.5 * cfg.lr > 0.1 * cfg.lr > _lrs(tmp_path / "two")[7]
    # killed at the second cycle's checkpoint (step 10) and resumed: bit-identical to the whole run
    monkeypatch.setattr(st, "_loss_and_error", real_loss)
    cut = replace(cfg, out=str(tmp_path / "cut"), ckpt_every=10)
    _train_killed_at_first_checkpoint(cut, monkeypatch)
    assert (load_checkpoint(tmp_path / "cut")[1]["step"], load_checkpoint(tmp_path / "cut")[1]["cycle"]) == (10, 1)
    run_train(replace(cut, resume=True))
    _assert_same_weights(tmp_path / "two", tmp_path / "cut")
    # a checkpoint in the second cycle cannot be resumed as a one-cycle run
    with pytest.raises(ValueError, match="cycle 2.*restart=0.0"):
        run_train(replace(cut, restart=0.0, resume=True))
    with pytest.raises(ValueError, match="restart"):
        replace(cfg, restart=-0.5)
    with pytest.raises(ValueError, match="restarts"):
        replace(cfg, restarts=-1)


def test_auto_restarts_add_a_cycle_below_the_sparse_frame_count():
    """restarts = None resolves by the real frame count: 1 warm restart from SPARSE_FRAMES frames up,
    SPARSE_RESTARTS below; a set value is kept; cycles() refuses an unresolved config."""
    cfg = TrainConfig(scene="", steps=10, restart=0.5)
    assert cfg.restarts is None
    with pytest.raises(ValueError, match="resolve"):
        st.cycles(cfg)
    assert st.cycles(st.resolve_restarts(cfg, st.SPARSE_FRAMES)) == [10, 5]
    assert st.cycles(st.resolve_restarts(cfg, st.SPARSE_FRAMES - 1)) == [10] + [5] * st.SPARSE_RESTARTS
    assert st.SPARSE_RESTARTS > 1
    assert st.resolve_restarts(replace(cfg, restarts=0), 3).restarts == 0
    assert st.cycles(st.resolve_restarts(replace(cfg, restart=0.0), 3)) == [10]  # no restart: one cycle


def test_auto_restarts_resume_with_the_count_the_run_started_with(demo, tmp_path, monkeypatch):
    """restarts auto on 5 sparse frames: resolved once and saved; a resumed run keeps it, and a checkpoint
    from before the field (no ``restarts`` in its config) resumes as the one restart it was trained with."""
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "auto"), steps=4, seed=3, eval_split="",
                      **{**TINY, "every": 5, "restart": 0.5, "restarts": None, "ckpt_every": 5})
    _train_killed_at_first_checkpoint(cfg, monkeypatch)
    ck_file = tmp_path / "auto" / "checkpoint.pt"
    ck = torch.load(ck_file, weights_only=False)
    assert (ck["step"], ck["n_real"], ck["train_config"]["restarts"]) == (5, 5, st.SPARSE_RESTARTS)
    old = {**ck, "train_config": {k: v for k, v in ck["train_config"].items() if k != "restarts"}}
    (tmp_path / "old").mkdir()
    st.save_checkpoint(tmp_path / "old" / "checkpoint.pt", old)
    run_train(replace(cfg, resume=True))
    assert load_checkpoint(tmp_path / "auto")[1]["step"] == 4 + 2 * st.SPARSE_RESTARTS
    run_train(replace(cfg, out=str(tmp_path / "old"), resume=True))
    _, ck = load_checkpoint(tmp_path / "old")
    assert (ck["step"], ck["train_config"]["restarts"]) == (4 + 2, 1)


def test_more_warm_restarts_are_more_cycles_each_as_a_finetuning(demo, tmp_path, monkeypatch):
    """restarts = 2: the first cycle, then two cycles of restart × steps, each with a fresh Adam, its own
    schedule and no L1 phase; the LR sequence of training once and finetuning twice; restarts = 0 is one cycle."""
    flags, _ = _record_l1_flags(monkeypatch)
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "three"), steps=6, seed=2, eval_split="",
                      **{**TINY, "every": 5, "log_every": 1, "restart": 0.5, "restarts": 2, "l1_warmup": 0.5})
    assert st.cycles(cfg) == [6, 3, 3] and st.cycles(replace(cfg, restarts=0)) == [6]
    run_train(cfg)
    _, ck = load_checkpoint(tmp_path / "three")
    assert ck["step"] == 12 and ck["final"] and (ck["cycle"], ck["cycle_start"]) == (2, 9)
    assert {float(s["step"]) for s in ck["optimizer"]["state"].values()} == {3.0}  # Adam restarted at step 9
    assert flags == [True] * 3 + [False] * 9
    lrs = _lrs(tmp_path / "three")
    one = replace(cfg, out=str(tmp_path / "one"), restarts=0)
    run_train(one)
    ft = replace(one, out=str(tmp_path / "ft"), init=str(tmp_path / "one"), steps=3, l1_warmup=0.0)
    run_train(ft)
    assert lrs == pytest.approx(_lrs(tmp_path / "one") + 2 * _lrs(tmp_path / "ft"), rel=1e-12)
    assert lrs[9:] == lrs[6:9] and lrs[9] == pytest.approx(0.1 * cfg.lr)  # the third cycle warms up from its start again


def test_time_budget_splits_between_the_two_cycles(demo, tmp_path):
    # 2.4 s: the first cycle's window is 1.6 s, the second's 0.8 s; each warms up and decays in its own
    cfg = TrainConfig(scene=str(demo), out=str(tmp_path / "budget"), steps=100_000, minutes=0.04, seed=0,
                      **{**TINY, "log_every": 1, "restart": 0.5, "eval_split": ""})
    with use_clock(TickClock(0.05)):  # one tick per step: 2.4 s are ~48 steps, the first cycle ~32
        run_train(cfg)
    ck = torch.load(tmp_path / "budget" / "checkpoint.pt", weights_only=False)
    assert ck["cycle"] == 1 and not ck["final"]
    assert ck["cycle_start"] == pytest.approx(1.6 / 0.05, abs=2) and ck["step"] == pytest.approx(2.4 / 0.05, abs=2)
    lrs = _lrs(tmp_path / "budget")
    first, second = lrs[:ck["cycle_start"]], lrs[ck["cycle_start"]:]
    assert first[-1] < 0.1 * cfg.lr and max(second) > 0.5 * cfg.lr and second[-1] < 0.1 * cfg.lr


def test_freeze_keeps_the_first_convolutions_and_resumes_to_the_same_weights(trained, tmp_path, monkeypatch):
    """``freeze = 2``: a finetuning from the trained net leaves its first two convolutions bit-identical, moves
    every other layer, gives the frozen weights no gradient, and a kill + --resume ends where a straight run does."""
    run, cfg = trained
    ft = replace(cfg, out=str(tmp_path / "ft"), steps=8, init=str(run), restart=0.0, l1_warmup=0.0, freeze=2,
                 ckpt_every=4, eval_split="")
    run_train(ft)
    before, after = load_checkpoint(run)[0], load_checkpoint(tmp_path / "ft")[0]
    convs = [(b, a) for b, a in zip(before.features, after.features) if isinstance(b, torch.nn.Conv2d)]
    for i, (b, a) in enumerate(convs):
        same = torch.equal(b.weight, a.weight) and torch.equal(b.bias, a.bias)
        assert same == (i < 2), f"convolution {i}: {'unchanged' if same else 'changed'}"
    assert not torch.equal(before.head.weight, after.head.weight)
    cut = replace(ft, out=str(tmp_path / "cut"))
    _train_killed_at_first_checkpoint(cut, monkeypatch)
    run_train(replace(cut, resume=True))
    _assert_same_weights(tmp_path / "ft", tmp_path / "cut")
    net = load_checkpoint(run)[0]
    net.freeze(2)
    net(torch.zeros(1, 3, 48, 64)).sum().backward()
    grads = [m.weight.grad for m in net.features if isinstance(m, torch.nn.Conv2d)]
    assert grads[0] is None and grads[1] is None and grads[2] is not None
    with pytest.raises(ValueError, match="freeze"):
        net.freeze(99)
    with pytest.raises(ValueError, match="freeze"):
        TrainConfig(scene="x", freeze=-1)
