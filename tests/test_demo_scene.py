"""Tests for fastunc.demo_scene: exact ray casting, determinism, multi-view depth consistency,
trajectories, the cached default scene and the CLI."""

import argparse
import json

import numpy as np
import pytest

import fastunc.demo_scene as ds
from fastunc.geometry import backproject, look_at, pose_errors, project
from fastunc.scene import load_scene

TINY = dict(width=40, height=30, n_train=24, n_test=3)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return ds.make_demo_scene(tmp_path_factory.mktemp("demo") / "scene", **TINY)


def test_layout_and_loading(tiny_scene):
    meta = json.loads((tiny_scene / "scene.json").read_text())
    assert meta["version"] == ds.DEMO_VERSION and meta["width"] == 40 and meta["seed"] == 0
    scene = load_scene(tiny_scene)
    assert scene.layout == "frames" and len(scene) == 27
    assert scene.splits["train"] == [f"frame-{i:06d}" for i in range(24)]
    assert scene.splits["test"] == [f"frame-{i:06d}" for i in range(24, 27)]
    f = scene.frames[0]
    assert f.hw == (30, 40) and f.valid.all()
    np.testing.assert_allclose(f.K, ds.demo_intrinsics(40, 30))  # never "registered"
    d = np.concatenate([fr.depth.ravel() for fr in scene.frames])
    assert 0.5 < d.min() and d.max() < 5.0
    assert np.std(f.rgb.astype(float)) > 15  # textured, not flat


def test_deterministic_and_seeded(tmp_path, tiny_scene):
    again = ds.make_demo_scene(tmp_path / "again", **TINY)
    files = sorted(p.relative_to(tiny_scene) for p in tiny_scene.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (tiny_scene / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = ds.make_demo_scene(tmp_path / "other", seed=1, **TINY)
    a = (tiny_scene / "frames" / "frame-000000.color.png").read_bytes()
    assert (other / "frames" / "frame-000000.color.png").read_bytes() != a


def test_depth_consistent_across_frames(tiny_scene):
    """Points back-projected from one frame's saved depth lie on the surface another frame sees."""
    scene = load_scene(tiny_scene)
    room = ds.make_demo_room(0)
    fa, fb = scene.frames[0], scene.frames[2]
    P = backproject(fa.depth, fa.K, fa.c2w).reshape(-1, 3)
    uv, z = project(P, fb.K, fb.c2w)
    H, W = fb.hw
    ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    # nearest-pixel lookup in frame b's saved depth (a pixel spans ~8 cm at 3 m at 40x30)
    u, v = np.floor(uv[ok]).astype(int).T
    assert ok.mean() > 0.5 and np.median(np.abs(z[ok] - fb.depth[v, u])) < 0.03
    # exact: cast rays from b's centre through the points; visible points are hit where they are
    o = fb.c2w[:3, 3]
    dist = np.linalg.norm(P[ok] - o, axis=1)
    _, t = ds.cast_rays(room, np.broadcast_to(o, (ok.sum(), 3)), (P[ok] - o) / dist[:, None])
    err = np.abs(t - dist)
    assert (err < 0.005).mean() > 0.75 and np.median(err) < 0.002  # the rest is occluded in b


def test_ray_casting_is_exact():
    room = ds.make_demo_room(0)
    empty = {**room, "objects": []}
    # looking straight down from 1.3 m at the floor: z-depth is exactly 1.3 everywhere
    c2w = np.eye(4)
    c2w[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z = world -z
    c2w[:3, 3] = [2.5, 2.0, 1.3]
    K = ds.demo_intrinsics(16, 12)
    _, depth = ds.render_view(empty, K, c2w, 12, 16)
    np.testing.assert_allclose(depth, 1.3, atol=1e-6)
    # a sphere straight ahead: centre-pixel depth = distance - radius
    ball = {**empty, "objects": [ds.Primitive("sphere", (2.5, 3.0, 1.0), (0.4,), (1, 0, 0), (0, 0, 1), "stripes", 2.0)]}
    c2w = look_at([2.5, 0.5, 1.0], [2.5, 3.0, 1.0])
    _, depth = ds.render_view(ball, ds.demo_intrinsics(15, 11), c2w, 11, 15)
    assert depth[5, 7] == pytest.approx(2.5 - 0.4, abs=1e-6)
    for kind, size in (("box", (0.3, 0.2, 0.25)), ("cylinder", (0.3, 0.5))):
        obj = ds.Primitive(kind, (2.5, 3.0, 1.0 if kind == "box" else 0.7), size, (1, 0, 0), (0, 0, 1), "bands", 2.0)
        _, depth = ds.render_view({**empty, "objects": [obj]}, ds.demo_intrinsics(15, 11), c2w, 11, 15)
        front = 3.0 - (0.2 if kind == "box" else 0.3)
        assert depth[5, 7] == pytest.approx(front - 0.5, abs=1e-6)


def test_trajectories_test_near_but_not_on_train():
    train, test = ds.demo_trajectories(120, 40)
    assert train.shape == (120, 4, 4) and test.shape == (40, 4, 4)
    for T in test:
        r, t = pose_errors(np.broadcast_to(T, train.shape), train)
        assert t.min() > 0.02 and t.min() < 0.3 and r.min() < 10.0
    lo, hi = np.zeros(3), np.asarray(ds.ROOM_SIZE)
    assert np.all(train[:, :3, 3] > lo + 0.3) and np.all(train[:, :3, 3] < hi - 0.3)


def test_refuses_to_clobber(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        ds.make_demo_scene(tmp_path, **TINY)
    with pytest.raises(ValueError, match="bad size"):
        ds.make_demo_scene(tmp_path / "x", width=2, height=2)
    with pytest.raises(ValueError, match="supersample"):
        ds.render_view(ds.make_demo_room(0), ds.demo_intrinsics(8, 8), np.eye(4), 8, 8, supersample=0)


def test_default_demo_scene_is_cached(tmp_path, monkeypatch):
    calls = []
    real = ds.make_demo_scene

    def tiny(out, **kw):
        calls.append(out)
        return real(out, **TINY)

    monkeypatch.setenv("FASTUNC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(ds, "make_demo_scene", tiny)
    p1 = ds.default_demo_scene()
    p2 = ds.default_demo_scene()
    assert p1 == p2 == tmp_path / "cache" / f"demo-scene-v{ds.DEMO_VERSION}"
    assert len(calls) == 1 and (p1 / "scene.json").is_file()
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [p1.name]  # no temporaries left


def test_cli(tmp_path):
    parser = argparse.ArgumentParser()
    ds.register_cli(parser.add_subparsers())
    args = parser.parse_args(["demo-scene", str(tmp_path / "out"), "--width", "16", "--height", "12",
                              "--n-train", "2", "--n-test", "1", "--seed", "3"])
    assert args.func(args) == 0
    assert json.loads((tmp_path / "out" / "scene.json").read_text())["seed"] == 3
    assert len(load_scene(tmp_path / "out", split="test").frames) == 1
