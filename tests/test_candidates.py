"""Candidate poses: valid rotations inside the bounds, rejection reasons, determinism, CLI."""

import numpy as np
import pytest
import torch

from fastunc.candidates import CandidateConfig, in_bounds, make_candidates, reject_reasons
from fastunc.geometry import look_at, scene_up
from fastunc.kernels import OccupancyGrid

K = np.array([[30.0, 0.0, 20.0], [0.0, 30.0, 15.0], [0.0, 0.0, 1.0]])
HW = (30, 40)


@pytest.fixture(scope="module")
def room():
    """A 4 m cube room whose walls, floor and ceiling (one 0.125 m cell thick) are occupied;
    training cameras on a circle at mid-height looking outwards."""
    res = 32
    grid = OccupancyGrid(torch.tensor([0.0, 0.0, 0.0, 4.0, 4.0, 4.0]), res)
    occ = torch.zeros(res, res, res, dtype=torch.uint8)  # [z, y, x]
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = 1, 1, 1, 1, 1, 1
    grid.occupied = occ.reshape(-1).contiguous()
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    c = np.array([2.0, 2.0, 2.0])
    train = np.stack([look_at(c + 0.5 * np.array([np.cos(a), np.sin(a), 0]),
                              c + 2.0 * np.array([np.cos(a), np.sin(a), 0])) for a in ang])
    return grid, train


def test_in_bounds_and_scene_up(room):
    grid, train = room
    assert in_bounds(np.array([[1, 1, 1], [4.5, 1, 1]]), grid.aabb.numpy()).tolist() == [True, False]
    assert in_bounds(np.array([[0.05, 1, 1]]), grid.aabb.numpy(), margin=0.1).tolist() == [False]
    np.testing.assert_allclose(scene_up(train), [0, 0, 1], atol=1e-9)  # look_at's default up


def test_reject_reasons_by_hand(room):
    grid, _ = room
    cfg = CandidateConfig(max_depth=8.0, bounds_margin=0.0)
    poses = [
        look_at([2, 2, 2], [3, 2, 2]),  # centre of the room facing a wall 2 m away: fine
        look_at([5, 2, 2], [3, 2, 2]),  # outside the box
        look_at([0.05, 2, 2], [3, 2, 2]),  # inside the wall
        look_at([3.6, 2, 2], [4, 2, 2]),  # 0.3 m in front of the wall (first hit 0.275 m): too close
    ]
    assert reject_reasons(grid, np.stack(poses), K, HW, cfg) == [None, "out_of_bounds", "inside_geometry", "too_close"]
    # the same centre facing the wall with max_depth 1.5 m sees nothing within reach
    far = CandidateConfig(max_depth=1.5, min_depth=0.3)
    assert reject_reasons(grid, poses[0], K, HW, far) == ["looks_at_nothing"]
    # an empty grid: nothing to look at anywhere
    empty = OccupancyGrid(grid.aabb, 8)
    assert reject_reasons(empty, poses[0], K, HW, cfg) == ["looks_at_nothing"]


def _is_rotation(R):
    return np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("free_fraction", [0.0, 0.5, 1.0])
def test_candidates_are_valid_rotations_inside_bounds_and_pass_the_checks(room, free_fraction):
    grid, train = room
    cfg = CandidateConfig(n=24, seed=3, free_fraction=free_fraction)
    cands = make_candidates(grid, train, K, HW, cfg, backend="torch")
    assert cands.c2w.shape == (24, 4, 4) and len(set(cands.names)) == 24
    assert all(_is_rotation(T[:3, :3]) for T in cands.c2w)
    np.testing.assert_array_equal(cands.c2w[:, 3], np.tile([0, 0, 0, 1.0], (24, 1)))
    assert in_bounds(cands.c2w[:, :3, 3], grid.aabb.numpy(), cfg.bounds_margin).all()
    assert reject_reasons(grid, cands.c2w, K, HW, cfg, backend="torch") == [None] * 24
    n_free = sum(s == "free" for s in cands.sources)
    assert n_free == {0.0: 0, 1.0: 24}.get(free_fraction, n_free) and (free_fraction != 0.5 or 0 < n_free < 24)
    if free_fraction == 0.0:  # jitter stays within the configured ranges of its source pose
        src = [int(s.split(":train-")[1]) for s in cands.sources]
        d = np.linalg.norm(cands.c2w[:, :3, 3] - train[src, :3, 3], axis=1)
        assert d.max() <= cfg.jitter_translation + 1e-9
        rel = np.einsum("nji,njk->nik", train[src, :3, :3], cands.c2w[:, :3, :3])
        ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert ang.max() <= cfg.jitter_rotation_deg + 1e-6
    assert sum(cands.rejected.values()) + 24 <= cands.proposals


def test_deterministic_by_seed_and_backend_independent(room):
    grid, train = room
    a = make_candidates(grid, train, K, HW, CandidateConfig(n=10, seed=7), backend="torch")
    b = make_candidates(grid, train, K, HW, CandidateConfig(n=10, seed=7), backend="taichi")
    c = make_candidates(grid, train, K, HW, CandidateConfig(n=10, seed=8), backend="torch")
    np.testing.assert_array_equal(a.c2w, b.c2w)
    assert a.sources == b.sources
    assert not np.allclose(a.c2w, c.c2w)


def test_impossible_settings_fail_clearly(room):
    grid, train = room
    with pytest.raises(ValueError, match="only 0 of 5 candidate poses accepted"):
        make_candidates(grid, train, K, HW, CandidateConfig(n=5, min_depth=7.0, max_proposals_factor=2),
                        backend="torch")
    with pytest.raises(ValueError, match="free_fraction"):
        make_candidates(grid, train, K, HW, CandidateConfig(free_fraction=1.5))
    with pytest.raises(ValueError, match="train_c2w"):
        make_candidates(grid, train[:0], K, HW, CandidateConfig())
