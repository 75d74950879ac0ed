"""scripts/depth_consistency.py: pairs by gap and pooled cross-view residuals on exact and perturbed frames."""

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from fastunc.demo_scene import demo_intrinsics, demo_trajectories, make_demo_room, render_view

_SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
_SPEC = importlib.util.spec_from_file_location("depth_consistency", _SCRIPTS / "depth_consistency.py")
dc = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(dc)


def test_gap_pairs_are_evenly_spaced_and_in_range():
    p = dc.gap_pairs(10, (1, 4, 9, 10), 3)
    assert set(p) == {1, 4, 9}  # no pair 10 apart in 10 frames
    assert p[1] == [(0, 1), (4, 5), (8, 9)]
    assert p[9] == [(0, 9)]
    assert all(j - i == g and 0 <= i < j < 10 for g, pairs in p.items() for i, j in pairs)


def _demo_frames(n=8, H=48, W=64):
    room, K = make_demo_room(0), demo_intrinsics(W, H)
    train, _ = demo_trajectories(40, 0)
    return [SimpleNamespace(depth=render_view(room, K, c2w, H, W, supersample=1)[1], K=K, c2w=c2w)
            for c2w in train[:n]]


def test_consistency_of_exact_frames_is_the_pixel_floor_and_a_pose_error_shows():
    frames = _demo_frames()
    rows = dc.consistency(frames, gaps=(1, 2), per_gap=4)
    assert [r["gap"] for r in rows] == [1, 2] and all(r["pairs"] > 0 for r in rows)
    exact = {r["gap"]: r for r in rows}
    for r in rows:  # rendered depth, exact poses: agreement up to the nearest-pixel lookup
        assert abs(r["signed_median_cm"]) < 0.2 and r["abs_median_cm"] < 1.0
    # every other frame's pose believed 3 cm off (along world x): the spread grows by about that much
    moved = []
    for k, f in enumerate(frames):
        c2w = f.c2w.copy()
        if k % 2:
            c2w[0, 3] += 0.03
        moved.append(SimpleNamespace(depth=f.depth, K=f.K, c2w=c2w))
    bad = {r["gap"]: r for r in dc.consistency(moved, gaps=(1, 2), per_gap=4)}
    assert bad[1]["abs_median_cm"] > exact[1]["abs_median_cm"] + 0.5  # gap 1: always one moved frame per pair
    assert abs(bad[2]["abs_median_cm"] - exact[2]["abs_median_cm"]) < 0.05  # gap 2: both or neither moved
    assert "| 1 |" in dc.table(rows)


def test_edge_alignment_finds_a_known_shift_between_depth_and_colour():
    H, W = 60, 80
    rgb = np.full((H, W, 3), 40, np.uint8)
    rgb[20:40, 30:55] = 220  # a bright box in colour ...
    depth = np.full((H, W), 3.0, np.float32)
    depth[20 - 1:40 - 1, 30 - 2:55 - 2] = 1.5  # ... and in depth, 2 px left and 1 px up of it
    depth[:, :3] = 0.0  # an invalid border: no edge there
    r = dc.edge_alignment(rgb, depth, max_shift=4)
    assert r["shift"] == [2, 1] and r["edges"] > 0
    assert r["dist_px"] < r["dist0_px"]
    aligned = dc.edge_alignment(rgb, np.roll(np.roll(depth, 1, 0), 2, 1), max_shift=4)
    assert aligned["shift"] == [0, 0]
    flat = dc.edge_alignment(rgb, np.full((H, W), 2.0, np.float32))
    assert flat["edges"] == 0 and np.isnan(flat["dist_px"])
    s = dc.alignment_summary([r, aligned, flat])
    assert s["frames"] == 2 and s["shift_median_px"] == [1.0, 0.5]
