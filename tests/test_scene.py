"""Tests for fastunc.scene: every layout reader on tiny fixtures, splits, subsets, downscaling,
7-Scenes depth registration, scene bounds, and bad input."""

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from fastunc.demo_scene import demo_intrinsics, demo_trajectories, make_demo_room, render_view
from fastunc.geometry import backproject, opencv_to_opengl, project, rotmat_to_quat
from fastunc.scene import (SEVEN_SCENES_COLOR_K, Frame, downscale_frame, load_scene,
                           register_depth_to_color, scene_bounds, split_names)
from fastunc.scene_layouts import SEVEN_SCENES_DEPTH_K, detect_layout

REDKITCHEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"
W, H = 32, 24


# ----------------------------------------------------------------------------------------------
# fixtures: a few tiny views of the demo room, written in each layout


@pytest.fixture(scope="module")
def views():
    """Six tiny (32x24) views of the demo room: K, [(rgb, depth, c2w)]."""
    room = make_demo_room(0)
    K = demo_intrinsics(W, H)
    train, _ = demo_trajectories(60, 0)
    out = []
    for c2w in train[:6]:
        rgb, depth = render_view(room, K, c2w, H, W, supersample=1)
        out.append((rgb, depth, c2w))
    return K, out


def write_png_rgb(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_png_depth(path, depth, per_m):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.round(depth * per_m).astype(np.uint16))


def write_frames_layout(root, K, views, *, names=None, ext="png"):
    fdir = root / "frames"
    names = names or [f"frame-{i:06d}" for i in range(len(views))]
    for name, (rgb, depth, c2w) in zip(names, views):
        write_png_rgb(fdir / f"{name}.color.{ext}", rgb)
        write_png_depth(fdir / f"{name}.depth.png", depth, 1000)
        np.savetxt(fdir / f"{name}.pose.txt", c2w)
    np.savetxt(root / "camera-intrinsics.txt", K)
    return names


def write_tum(root, K, views):
    lines = {"rgb": [], "depth": [], "gt": []}
    for i, (rgb, depth, c2w) in enumerate(views):
        t = 100.0 + i / 30
        write_png_rgb(root / "rgb" / f"{t:.6f}.png", rgb)
        write_png_depth(root / "depth" / f"{t + 0.01:.6f}.png", depth, 5000)
        lines["rgb"].append(f"{t:.6f} rgb/{t:.6f}.png")
        lines["depth"].append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")
        q = rotmat_to_quat(c2w[:3, :3])
        lines["gt"].append(f"{t - 0.005:.4f} " + " ".join(repr(float(v)) for v in (*c2w[:3, 3], *q)))
    # one rgb image with no depth close enough in time: dropped by the association
    write_png_rgb(root / "rgb" / "200.000000.png", views[0][0])
    lines["rgb"].append("200.000000 rgb/200.000000.png")
    (root / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(lines["rgb"]) + "\n")
    (root / "depth.txt").write_text("# timestamp filename\n" + "\n".join(lines["depth"]) + "\n")
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines["gt"]) + "\n")
    np.savetxt(root / "camera-intrinsics.txt", K)


def write_nerfstudio(root, K, views, *, per_frame_intrinsics=False):
    frames = []
    for i, (rgb, depth, c2w) in enumerate(views):
        write_png_rgb(root / "images" / f"frame_{i:05d}.png", rgb)
        write_png_depth(root / "depth" / f"frame_{i:05d}.png", depth, 1000)
        fr = {"file_path": f"images/frame_{i:05d}.png", "depth_file_path": f"depth/frame_{i:05d}.png",
              "transform_matrix": opencv_to_opengl(c2w).tolist()}
        frames.append(fr)
    intr = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": W, "h": H}
    meta = {"camera_model": "OPENCV", "frames": frames}
    if per_frame_intrinsics:
        for fr in frames:
            fr.update(intr)
    else:
        meta.update(intr)
    meta["train_filenames"] = [f["file_path"] for f in frames[:4]]
    meta["test_filenames"] = [f["file_path"] for f in frames[4:]]
    (root / "transforms.json").write_text(json.dumps(meta))


def check_against_views(scene, K, views, depth_tol):
    assert len(scene.frames) == len(views)
    for f, (rgb, depth, c2w) in zip(scene.frames, views):
        assert isinstance(f, Frame) and f.hw == (H, W)
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
        assert f.depth.dtype == np.float32 and f.valid.all()
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_allclose(f.depth, depth, atol=depth_tol)
        np.testing.assert_allclose(f.K, K)
        np.testing.assert_allclose(f.c2w, c2w, atol=1e-9)


def reprojection_consistency(fa, fb):
    """Median |z_pred - z_b| of frame a's depth points projected into frame b (metres)."""
    P = backproject(fa.depth, fa.K, fa.c2w).reshape(-1, 3)
    uv, z = project(P, fb.K, fb.c2w)
    ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    u, v = np.floor(uv[ok]).astype(int).T
    return np.median(np.abs(z[ok] - fb.depth[v, u])), ok.sum()


# ----------------------------------------------------------------------------------------------
# readers


def test_frames_layout(tmp_path, views):
    K, vs = views
    write_frames_layout(tmp_path, K, vs)
    (tmp_path / "split_train.txt").write_text("frame-000000\nframe-000002\n# c\nframe-000004\n")
    (tmp_path / "split_test.txt").write_text("frame-000001\n")
    assert detect_layout(tmp_path) == ("frames", tmp_path)
    scene = load_scene(tmp_path)
    assert scene.layout == "frames" and scene.names == [f"frame-{i:06d}" for i in range(6)]
    check_against_views(scene, K, vs, depth_tol=5e-4)
    assert scene.splits["train"] == ["frame-000000", "frame-000002", "frame-000004"]
    assert scene.splits["all"] == scene.names
    assert [f.name for f in scene.frames_of("train", every=2)] == ["frame-000000", "frame-000004"]
    with pytest.raises(ValueError, match="available.*test"):
        scene.frames_of("val")
    assert "6 frames" in repr(scene) and "frame-000000" in repr(scene.frames[0])


def test_frames_layout_jpg_in_root(tmp_path, views):
    K, vs = views
    write_frames_layout(tmp_path, K, vs[:2], ext="jpg")
    for p in (tmp_path / "frames").iterdir():
        p.rename(tmp_path / p.name)
    (tmp_path / "frames").rmdir()
    scene = load_scene(tmp_path)
    err = np.abs(scene.frames[0].rgb.astype(int) - vs[0][0]).mean()  # JPEG on a 32x24 image: lossy
    assert len(scene) == 2 and err < 15


def test_original_7scenes_layout(tmp_path, views):
    K, vs = views
    write_frames_layout(tmp_path / "tmp1", K, vs[:3])
    write_frames_layout(tmp_path / "tmp2", K, vs[3:])
    (tmp_path / "tmp1" / "frames").rename(tmp_path / "seq-01")
    (tmp_path / "tmp2" / "frames").rename(tmp_path / "seq-02")
    np.savetxt(tmp_path / "camera-intrinsics.txt", K)  # not 585: no registration
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")
    (tmp_path / "TestSplit.txt").write_text("Sequence2\n")
    scene = load_scene(tmp_path)
    assert scene.layout == "7scenes"
    assert scene.names[:3] == ["seq-01/frame-000000", "seq-01/frame-000001", "seq-01/frame-000002"]
    assert scene.splits["train"] == scene.splits["seq-01"] == scene.names[:3]
    assert scene.splits["test"] == scene.names[3:]
    check_against_views(scene, K, vs, depth_tol=5e-4)
    only = load_scene(tmp_path, split="test", every=2)
    assert only.names == ["seq-02/frame-000000", "seq-02/frame-000002"]


def test_tum_layout(tmp_path, views):
    K, vs = views
    write_tum(tmp_path, K, vs)
    scene = load_scene(tmp_path)
    assert scene.layout == "tum" and scene.names[0] == "100.000000"
    check_against_views(scene, K, vs, depth_tol=1.5e-4)  # depth / 5000, dropped unmatched rgb


def test_tum_without_intrinsics_warns_default(tmp_path, views, caplog):
    K, vs = views
    write_tum(tmp_path, K, vs[:1])
    (tmp_path / "camera-intrinsics.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="fastunc.scene"):
        scene = load_scene(tmp_path)
    assert "default" in caplog.text and scene.frames[0].K[0, 0] == 525.0


@pytest.mark.parametrize("per_frame", [False, True])
def test_nerfstudio_layout_opengl_to_opencv(tmp_path, views, per_frame):
    K, vs = views
    write_nerfstudio(tmp_path, K, vs, per_frame_intrinsics=per_frame)
    scene = load_scene(tmp_path)
    assert scene.layout == "nerfstudio" and scene.names[0] == "frame_00000"
    check_against_views(scene, K, vs, depth_tol=5e-4)
    assert scene.splits["train"] == scene.names[:4] and scene.splits["test"] == scene.names[4:]
    assert load_scene(tmp_path / "transforms.json").names == scene.names  # the JSON path itself works


def test_opengl_conversion_is_geometrically_right(tmp_path, views):
    """A point back-projected from one frame's depth lands on the surface seen by another frame."""
    K, vs = views
    write_nerfstudio(tmp_path, K, vs)
    scene = load_scene(tmp_path)
    fa, fb = scene.frames[0], scene.frames[2]
    err, n = reprojection_consistency(fa, fb)
    assert n > 0.5 * W * H and err < 0.05  # nearest-pixel lookup at 32x24: a pixel spans ~10 cm at 3 m
    # negative control: reading the OpenGL matrices as if they were OpenCV breaks the geometry
    wrong = [Frame(f.name, f.rgb, f.depth, f.K, opencv_to_opengl(f.c2w)) for f in (fa, fb)]
    err_wrong, n_wrong = reprojection_consistency(*wrong)
    assert n_wrong < 0.1 * W * H or err_wrong > 0.1


def test_detect_layout_unknown_and_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        detect_layout(tmp_path / "nope")
    (tmp_path / "readme.txt").write_text("hi")
    with pytest.raises(FileNotFoundError, match="unrecognised scene layout"):
        load_scene(tmp_path)
    with pytest.raises(FileNotFoundError, match="not a scene folder"):
        detect_layout(tmp_path / "readme.txt")


# ----------------------------------------------------------------------------------------------
# splits and subsets


def test_split_aliases(tmp_path, views, caplog):
    K, vs = views
    names = write_frames_layout(tmp_path, K, vs)
    (tmp_path / "split_train_blocks.txt").write_text("\n".join(names[:3]))
    (tmp_path / "split_train_every10.txt").write_text("\n".join(names[1:]))
    (tmp_path / "split_test_blocks.txt").write_text("\n".join(names[3:]))
    scene = load_scene(tmp_path)
    assert scene.splits["train"] == names[:3] and scene.splits["test"] == names[3:]
    assert scene.splits["train_every10"] == names[1:]
    # two candidates and no _blocks: no alias, and a warning
    (tmp_path / "split_train_blocks.txt").rename(tmp_path / "split_train_other.txt")
    with caplog.at_level(logging.WARNING, logger="fastunc.scene"):
        scene = load_scene(tmp_path)
    assert "train" not in scene.splits and "several candidate" in caplog.text
    # a single candidate becomes the alias
    (tmp_path / "split_train_other.txt").unlink()
    assert load_scene(tmp_path).splits["train"] == names[1:]


def test_subset_reads_only_the_split(tmp_path, views):
    K, vs = views
    names = write_frames_layout(tmp_path, K, vs)
    (tmp_path / "split_train.txt").write_text("\n".join(names[::2]))
    (tmp_path / "split_test.txt").write_text("\n".join(names[1::2]))
    for n in names[1::2]:  # corrupt every test image: loading the train split must not read them
        (tmp_path / "frames" / f"{n}.color.png").write_bytes(b"not a png")
    scene = load_scene(tmp_path, split="train", every=2)
    assert scene.names == [names[0], names[4]]
    assert set(scene.splits) == {"train", "all"} and scene.splits["all"] == scene.names
    with pytest.raises(ValueError, match="unreadable colour image.*frame-000001.color.png"):
        load_scene(tmp_path, split="test")
    with pytest.raises(ValueError, match="no split 'val'.*available"):
        load_scene(tmp_path, split="val")
    # the split's names without reading an image (the corrupt test images are not touched)
    assert split_names(tmp_path, "test") == names[1::2] and split_names(tmp_path, "train") == names[::2]
    with pytest.raises(ValueError, match="no split 'val'.*available"):
        split_names(tmp_path, "val")


# ----------------------------------------------------------------------------------------------
# downscale


def test_downscale_rules():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[:2, :2] = 200  # one coarse pixel fully 200, the next 0
    depth = np.array([[1.0, 0.0, 2.0, 2.0, 0, 0],
                      [0.0, 0.0, 2.0, 3.0, 0, 0],
                      [1.0, 2.0, 5.0, 5.0, 7, 7],
                      [3.0, 4.0, 5.0, 9.0, 7, 0]], np.float32)
    K = np.array([[10.0, 0, 3.0], [0, 10.0, 2.0], [0, 0, 1]])
    r2, d2, K2 = downscale_frame(rgb, depth, K, 2)
    assert r2.shape == (2, 3, 3) and r2[0, 0, 0] == 200 and r2[0, 1, 0] == 0
    # valid-aware lower median: {1} -> 1, {2,2,3} -> 2, {} -> 0, {1,2,3,4} -> 2, {5,5,5,9} -> 5, {7,7,7} -> 7
    np.testing.assert_array_equal(d2, [[1, 2, 0], [2, 5, 7]])
    np.testing.assert_allclose(K2, [[5, 0, 1.5], [0, 5, 1.0], [0, 0, 1]])
    r3, d3, K3 = downscale_frame(rgb, depth, K, 3)  # 4x6 -> crop 3x6 -> 1x2
    assert d3.shape == (1, 2) and r3.shape == (1, 2, 3) and K3[0, 2] == 1.0
    with pytest.raises(ValueError, match="too large"):
        downscale_frame(rgb, depth, K, 5)


def test_load_with_downscale(tmp_path, views):
    K, vs = views
    write_frames_layout(tmp_path, K, vs[:2])
    scene = load_scene(tmp_path, downscale=2)
    f = scene.frames[0]
    assert f.hw == (H // 2, W // 2)
    np.testing.assert_allclose(f.K[:2], K[:2] / 2)
    # back-projected geometry is unchanged by downscaling (same surface, coarser sampling)
    full = load_scene(tmp_path).frames[0]
    err, _ = reprojection_consistency(f, Frame(full.name, full.rgb, full.depth, full.K, full.c2w))
    assert err < 0.02


# ----------------------------------------------------------------------------------------------
# 7-Scenes depth -> colour registration


def test_register_plane_translation_and_scale():
    z = 2.0
    depth = np.full((480, 640), z, np.float32)
    T = np.eye(4)
    T[0, 3] = -0.025  # colour camera 2.5 cm to the +x of the depth camera: points move -x
    reg = register_depth_to_color(depth, SEVEN_SCENES_DEPTH_K, SEVEN_SCENES_COLOR_K, T, (480, 640))
    valid = reg > 0
    np.testing.assert_allclose(reg[valid], z, atol=1e-6)
    cols = np.flatnonzero(valid[240])
    # the depth image spans +-320 px at f=585 -> +-320*525/585 = 287.2 px at f=525, shifted by f*tx/z
    shift = 525 * -0.025 / z
    assert abs(cols[0] - (320 - 320 * 525 / 585 + shift)) <= 1.0
    assert abs(cols[-1] + 1 - (320 + 320 * 525 / 585 + shift)) <= 1.0
    assert valid[240, cols[0]:cols[-1] + 1].all()  # f_depth > f_colour: no holes on a plane


def test_register_zbuffer_keeps_nearest():
    depth = np.full((480, 640), 3.0, np.float32)
    depth[200:240, 300:340] = 1.0  # a near patch in front of a far wall
    depth[0, 0] = 0.0  # invalid stays out
    reg = register_depth_to_color(depth, SEVEN_SCENES_DEPTH_K, SEVEN_SCENES_COLOR_K, np.eye(4), (480, 640))
    # pixels where both the patch edge and the wall could land: the patch (nearer) must win
    patch = reg[np.abs(reg - 1.0) < 1e-6]
    assert len(patch) > 0.7 * 40 * 40 * (525 / 585) ** 2
    assert set(np.unique(reg[reg > 0]).round(4)) <= {1.0, 3.0}


def test_auto_registration_only_for_7scenes_like_data(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    depth = np.full((480, 640), 2.0, np.float32)
    write_frames_layout(tmp_path, SEVEN_SCENES_DEPTH_K, [(rgb, depth, np.eye(4))])
    f = load_scene(tmp_path).frames[0]
    np.testing.assert_allclose(f.K, SEVEN_SCENES_COLOR_K)
    assert 0.7 < f.valid.mean() < 0.85  # the colour border outside the depth field of view is empty
    f_off = load_scene(tmp_path, register_depth=False).frames[0]
    np.testing.assert_allclose(f_off.K, SEVEN_SCENES_DEPTH_K)
    assert f_off.valid.all()
    f_half = load_scene(tmp_path, downscale=2).frames[0]  # registration at full size, then downscale
    np.testing.assert_allclose(f_half.K[0], [262.5, 0, 160])
    with pytest.raises(ValueError, match="register_depth"):
        load_scene(tmp_path, register_depth="yes")


@pytest.mark.redkitchen
def test_redkitchen_loads_and_registration_helps():
    if not REDKITCHEN.is_dir():
        pytest.skip(f"{REDKITCHEN} not present")
    scene = load_scene(REDKITCHEN, split="train", every=250, downscale=2)
    assert scene.names == ["frame-000000", "frame-000450"]  # train_blocks: 0-99, 200-299, 400-499, ...
    f = scene.frames[0]
    assert f.hw == (240, 320)
    np.testing.assert_allclose(f.K, [[262.5, 0, 160], [0, 262.5, 120], [0, 0, 1]])
    R = f.c2w[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert 0.5 < f.valid.mean() < 0.95 and 0.7 < np.median(f.depth[f.valid]) < 4.0

    # photometric consistency (mean |grey difference|) of frame i+10 warped into frame i through frame
    # i's depth, registered vs not, full resolution; measured 6.8 vs 12.0 (i=100), 5.9 vs 10.3 (i=300)
    def grey_err(register, i=0, j=5):
        a, b = load_scene(REDKITCHEN, names=[f"frame-{i:06d}", f"frame-{j:06d}"], register_depth=register).frames
        P = backproject(a.depth, a.K, a.c2w)[a.valid]
        uv, _ = project(P, b.K, b.c2w)
        ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0.5) & (uv[:, 0] < 639.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] < 479.5)
        ga = cv2.cvtColor(a.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)[a.valid][ok]
        gb = cv2.cvtColor(b.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        n = len(ga) // 500 * 500  # cv2.remap wants maps under 32767 on a side
        m = (uv[ok][:n] - 0.5).astype(np.float32).reshape(-1, 500, 2)
        sb = cv2.remap(gb, m[..., 0], m[..., 1], cv2.INTER_LINEAR).reshape(-1)
        return np.abs(sb - ga[:n]).mean()

    for i in (100, 300):
        assert grey_err(True, i, i + 10) < grey_err(False, i, i + 10) - 2.0


# ----------------------------------------------------------------------------------------------
# scene bounds


def test_scene_bounds(views):
    K, vs = views
    frames = [Frame(str(i), rgb, depth, K, c2w) for i, (rgb, depth, c2w) in enumerate(vs)]
    lo, hi = scene_bounds(frames, percentile=0.0, margin=0.0)
    P = np.concatenate([backproject(f.depth, f.K, f.c2w)[f.valid] for f in frames])
    np.testing.assert_allclose(lo, P.min(0), atol=1e-6)
    np.testing.assert_allclose(hi, P.max(0), atol=1e-6)
    lo2, hi2 = scene_bounds(frames)  # robust percentiles + 10 cm
    assert np.all(lo2 >= lo - 0.1 - 1e-9) and np.all(hi2 <= hi + 0.1 + 1e-9)
    assert np.all(lo2 > -0.2) and np.all(hi2 < np.array([5.0, 4.0, 2.6]) + 0.2)  # inside the room
    with pytest.raises(ValueError, match="no frames"):
        scene_bounds([])
    with pytest.raises(ValueError, match="percentile"):
        scene_bounds(frames, percentile=60)


# ----------------------------------------------------------------------------------------------
# bad input


@pytest.fixture
def small(tmp_path, views):
    K, vs = views
    names = write_frames_layout(tmp_path, K, vs[:3])
    return tmp_path, names


def test_missing_files(small):
    root, names = small
    (root / "frames" / f"{names[1]}.depth.png").unlink()
    with pytest.raises(FileNotFoundError, match=f"depth image not found.*{names[1]}.depth.png"):
        load_scene(root)
    (root / "camera-intrinsics.txt").unlink()
    with pytest.raises(FileNotFoundError, match="camera-intrinsics.txt"):
        load_scene(root)


def test_missing_pose_file(small):
    root, names = small
    (root / "frames" / f"{names[2]}.pose.txt").unlink()
    with pytest.raises(FileNotFoundError, match=f"{names[2]}.pose.txt"):
        load_scene(root)


def test_unreadable_and_mismatched_images(small):
    root, names = small
    (root / "frames" / f"{names[0]}.depth.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match=f"unreadable depth image.*{names[0]}"):
        load_scene(root)
    cv2.imwrite(str(root / "frames" / f"{names[0]}.depth.png"), np.ones((10, 10), np.uint16))
    with pytest.raises(ValueError, match=f"size mismatch.*{names[0]}.*32x24.*10x10"):
        load_scene(root)
    cv2.imwrite(str(root / "frames" / f"{names[0]}.depth.png"), np.ones((H, W), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        load_scene(root)


@pytest.mark.parametrize("edit, match", [
    (lambda T: T * np.diag([1.5, 1.5, 1.5, 1.0]), "not a rotation"),
    (lambda T: np.where(np.eye(4) > 0, np.nan, T), "NaN or inf"),
])
def test_bad_poses_name_the_file(small, edit, match):
    root, names = small
    p = root / "frames" / f"{names[1]}.pose.txt"
    np.savetxt(p, edit(np.loadtxt(p)))
    with pytest.raises(ValueError, match=match) as e:
        load_scene(root)
    assert str(p) in str(e.value)


def test_malformed_pose_and_intrinsics_lines(small):
    root, names = small
    p = root / "frames" / f"{names[0]}.pose.txt"
    p.write_text("1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match=f"{p}:3: malformed pose"):
        load_scene(root)
    k = root / "camera-intrinsics.txt"
    k.write_text("30 0 16\n0 30 nan\n0 0 1\n")
    with pytest.raises(ValueError, match=f"{k}:2.*NaN or inf"):
        load_scene(root)
    k.write_text("-30 0 16\n0 30 12\n0 0 1\n")
    with pytest.raises(ValueError, match="positive"):
        load_scene(root)


def test_bad_split_files(small):
    root, names = small
    (root / "split_train.txt").write_text("# nothing here\n\n")
    with pytest.raises(ValueError, match="split_train.txt: split file is empty"):
        load_scene(root)
    (root / "split_train.txt").write_text(f"{names[0]}\nframe-999999\n")
    with pytest.raises(ValueError, match="split_train.txt:2: split names unknown frame 'frame-999999'"):
        load_scene(root)


def test_all_invalid_depth_is_skipped_with_warning(small, caplog):
    root, names = small
    (root / "split_train.txt").write_text(f"{names[0]}\n{names[1]}\n")
    (root / "split_test.txt").write_text(f"{names[2]}\n")
    cv2.imwrite(str(root / "frames" / f"{names[2]}.depth.png"), np.zeros((H, W), np.uint16))
    cv2.imwrite(str(root / "frames" / f"{names[1]}.depth.png"), np.full((H, W), 65535, np.uint16))
    with caplog.at_level(logging.WARNING, logger="fastunc.scene"):
        scene = load_scene(root)
    assert scene.names == [names[0]] and "no valid depth" in caplog.text
    assert scene.splits["train"] == [names[0]] and "test" not in scene.splits
    with pytest.raises(ValueError, match="no frame with valid depth in split 'test'"):
        load_scene(root, split="test")


def test_bad_options(small):
    root, _ = small
    with pytest.raises(ValueError, match="every"):
        load_scene(root, every=0)
    with pytest.raises(ValueError, match="downscale"):
        load_scene(root, downscale=1.5)
    with pytest.raises(ValueError, match="unknown frame"):
        load_scene(root, names=["frame-000000", "frame-123456"])
    assert load_scene(root, names=["frame-000002", "frame-000000"]).names == ["frame-000002", "frame-000000"]


def test_register_true_refused_for_tum(tmp_path, views):
    K, vs = views
    write_tum(tmp_path, K, vs[:1])
    with pytest.raises(ValueError, match="7-Scenes data only"):
        load_scene(tmp_path, register_depth=True)


def test_tum_bad_input(tmp_path, views):
    K, vs = views
    write_tum(tmp_path, K, vs[:2])
    (tmp_path / "depth.txt").write_text("500.0 depth/x.png\n")
    with pytest.raises(ValueError, match="within 0.02 s"):
        load_scene(tmp_path)
    (tmp_path / "rgb.txt").write_text("100.0\n")
    with pytest.raises(ValueError, match=r"rgb.txt:1: expected 'timestamp filename'"):
        load_scene(tmp_path)
    (tmp_path / "rgb.txt").write_text("100.0 rgb/100.000000.png\n")
    (tmp_path / "depth.txt").unlink()
    with pytest.raises(FileNotFoundError, match="depth.txt"):
        load_scene(tmp_path)


def test_nerfstudio_bad_input(tmp_path, views):
    K, vs = views
    write_nerfstudio(tmp_path, K, vs[:2])
    meta = json.loads((tmp_path / "transforms.json").read_text())
    del meta["frames"][1]["depth_file_path"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"frames\[1\]: missing 'depth_file_path'"):
        load_scene(tmp_path)
    meta["frames"] = meta["frames"][:1]
    meta["train_filenames"] = meta["test_filenames"] = [meta["frames"][0]["file_path"]]
    meta["w"] = 64
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="transforms.json says w=64"):
        load_scene(tmp_path)
    del meta["fl_x"]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="missing intrinsics key"):
        load_scene(tmp_path)
    (tmp_path / "transforms.json").write_text('{"frames": [\n  oops]}')
    with pytest.raises(ValueError, match="transforms.json:2: invalid JSON"):
        load_scene(tmp_path)


def test_evenly_spaced_indices():
    from fastunc.scene import evenly_spaced

    assert evenly_spaced(6, 3) == [0, 2, 5] and evenly_spaced(10, 2) == [0, 9]
    assert evenly_spaced(4, 10) == [0, 1, 2, 3] and evenly_spaced(5, 0) == list(range(5))
    assert evenly_spaced(0, 3) == [] and evenly_spaced(7, 1) == [0]


def test_scene_poses_reads_the_named_poses_without_any_image(tmp_path):
    from fastunc.demo_scene import make_demo_scene
    from fastunc.scene import scene_poses

    scene = make_demo_scene(tmp_path / "demo", width=16, height=12, n_train=4, n_test=1, supersample=1)
    frames = load_scene(scene).frames
    names = [frames[2].name, frames[0].name]
    for f in frames:  # no image is decoded (these would fail to): the index and the pose files alone
        (scene / "frames" / f"{f.name}.color.png").write_bytes(b"not a png")
        (scene / "frames" / f"{f.name}.depth.png").write_bytes(b"not a png")
    np.testing.assert_array_equal(scene_poses(scene, names), np.stack([frames[2].c2w, frames[0].c2w]))
    with pytest.raises(ValueError, match="unknown frame names"):
        scene_poses(scene, ["frame-999999"])
