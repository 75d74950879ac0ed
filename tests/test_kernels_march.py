"""Occupancy grid and ray marching: invariants, dense-sampling comparison, twin, guide, bad input."""

import pytest
import torch

from fastunc.kernels import OccupancyGrid, march_rays, march_rays_torch

AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])


def random_grid(res=24, p=0.08, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = OccupancyGrid(AABB, res)
    grid.occupied = (torch.rand(res**3, generator=g) < p).to(torch.uint8)
    return grid


def random_rays(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g) * 0.4
    o[:, 2] -= 2.5  # outside the box, looking in
    o[: n // 4] = torch.rand(n // 4, 3, generator=g) * 1.6 - 0.8  # some start inside the box
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    d[0] = torch.tensor([0.0, 0.0, 1.0])  # axis-aligned directions (zero components)
    d[1] = torch.tensor([1.0, 0.0, 0.0])
    return o.contiguous(), d.contiguous()


def test_samples_lie_in_occupied_cells_within_near_far():
    grid = random_grid()
    o, d = random_rays(3000)
    near = torch.rand(3000) * 1.5
    s = march_rays(o, d, grid, near=near, far=near + 2.5, step=0.01, max_samples=500,
                   jitter=torch.rand(3000) * 0.999)
    assert s.n_samples > 1000
    assert bool(grid.occupied[grid.cell_index(s.positions)].all())
    r = s.ray_indices.long()
    assert bool((s.t >= near[r]).all() and (s.t < near[r] + 2.5).all())
    assert bool(((s.positions >= AABB[:3]) & (s.positions <= AABB[3:])).all())
    assert torch.allclose(s.positions, o[r] + s.t[:, None] * d[r], atol=1e-5)
    # packing: rays are contiguous, front to back
    starts, counts = s.packed_info[:, 0].long(), s.packed_info[:, 1].long()
    assert torch.equal(starts, torch.cumsum(counts, 0) - counts)
    assert torch.equal(r, torch.repeat_interleave(torch.arange(3000), counts))
    same_ray = r[1:] == r[:-1]
    assert bool((s.t[1:][same_ray] > s.t[:-1][same_ray]).all())


def test_no_occupied_stretch_is_skipped_compared_with_dense_sampling():
    grid = random_grid(res=16, p=0.1, seed=1)
    o, d = random_rays(400, seed=1)
    step = 0.004
    s = march_rays(o, d, grid, step=step, max_samples=10_000)
    # dense sampling at a quarter of the step: maximal occupied runs of >= 2 steps length
    dense_t = torch.arange(0, 6.0, step / 4)
    checked = 0
    for r in range(400):
        x = o[r] + dense_t[:, None] * d[r]
        inside = ((x >= AABB[:3]) & (x < AABB[3:])).all(1)
        occ = inside & (grid.occupied[grid.cell_index(x)] != 0)
        st, cnt = s.packed_info[r].tolist()
        ts = s.t[st : st + cnt]
        edges = torch.diff(torch.cat([torch.zeros(1), occ.float(), torch.zeros(1)]))
        run_starts = torch.nonzero(edges == 1).squeeze(1)
        run_ends = torch.nonzero(edges == -1).squeeze(1) - 1  # inclusive
        for i0, i1 in zip(run_starts.tolist(), run_ends.tolist()):
            a, b = float(dense_t[i0]), float(dense_t[i1])
            if b - a >= 2 * step:
                assert bool(((ts >= a - step) & (ts <= b + step)).any()), (r, a, b)
                checked += 1
    assert checked > 100


def test_sample_cap_is_respected():
    grid = OccupancyGrid(AABB, 8)
    grid.occupied[:] = 1
    o, d = random_rays(500, seed=2)
    s = march_rays(o, d, grid, step=0.001, max_samples=37)
    counts = s.packed_info[:, 1]
    assert int(counts.max()) == 37 and s.n_samples == int(counts.sum())


def test_taichi_matches_torch_twin():
    grid = random_grid(res=32, p=0.1, seed=3)
    o, d = random_rays(2000, seed=3)
    kw = dict(near=0.05, far=8.0, step=0.02, max_samples=64, jitter=torch.rand(2000) * 0.99,
              guide_t=torch.rand(2000) * 2 + 1.5, guide_std=0.03, guide_step=0.004)
    a, b = march_rays(o, d, grid, **kw), march_rays_torch(o, d, grid, **kw)
    same = (a.packed_info == b.packed_info).all(1)
    assert same.float().mean() > 0.995  # rounding may flip a boundary decision on a rare ray
    for r in torch.nonzero(same).squeeze(1)[:500].tolist():
        st, c = a.packed_info[r].tolist()
        assert torch.allclose(a.t[st : st + c], b.t[st : st + c], atol=1e-4)
        assert torch.allclose(a.deltas[st : st + c], b.deltas[st : st + c])


def test_depth_guided_sampling_concentrates_samples():
    grid = OccupancyGrid(AABB, 16)
    grid.occupied[:] = 1
    o = torch.tensor([[0.0, 0.0, -2.0]]).repeat(3, 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(3, 1)
    guide = torch.tensor([2.0, 2.5, -1.0])  # third ray: no guide
    s = march_rays(o, d, grid, step=0.05, max_samples=1000, guide_t=guide, guide_std=0.02, guide_k=3.0,
                   guide_step=0.002)
    for r in range(3):
        st, c = s.packed_info[r].tolist()
        t, dl = s.t[st : st + c], s.deltas[st : st + c]
        if guide[r] > 0:
            inner = (t >= guide[r] - 0.06) & (t < guide[r] + 0.06)
            assert int(inner.sum()) == pytest.approx(0.12 / 0.002, abs=2)
            assert torch.allclose(dl[inner], torch.full_like(dl[inner], 0.002))
            assert bool((t[~inner] >= 1.0).all())
        else:
            assert c == pytest.approx(2.0 / 0.05, abs=1)


def test_jitter_shifts_the_first_sample():
    grid = OccupancyGrid(AABB, 8)
    grid.occupied[:] = 1
    o = torch.tensor([[0.0, 0.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    a = march_rays(o, d, grid, step=0.1, jitter=torch.tensor([0.0]))
    b = march_rays(o, d, grid, step=0.1, jitter=torch.tensor([0.5]))
    assert a.t[0] == pytest.approx(2.0) and b.t[0] == pytest.approx(2.05)


def test_grid_update_threshold_mark_and_state():
    grid = OccupancyGrid(AABB, 16)
    pts = torch.tensor([[0.1, 0.1, 0.1], [5.0, 0.0, 0.0]])  # second is outside: ignored
    grid.mark_points(pts, dilate=1)
    assert int(grid.occupied.sum()) == 27
    assert bool(grid.occupied[grid.cell_index(pts[:1])] == 1)
    # density field: a ball of radius 0.5
    frac = grid.update(lambda x: (x.norm(dim=-1) < 0.5).float() * 10.0, decay=0.5, threshold=1.0)
    assert 0.03 < frac < 0.12  # (4/3 pi 0.5^3) / 8 = 0.065, plus the 27 marked cells
    again = OccupancyGrid.from_state_dict(grid.state_dict())
    assert torch.equal(again.occupied, grid.occupied) and torch.equal(again.density, grid.density)
    assert grid.threshold(1e9) == 0.0


def test_bad_input_names_the_argument():
    grid = random_grid()
    o, d = random_rays(10)
    with pytest.raises(ValueError, match="origins"):
        march_rays(o.double(), d, grid, step=0.1)
    with pytest.raises(ValueError, match="dirs"):
        march_rays(o, d[:5], grid, step=0.1)
    with pytest.raises(ValueError, match="dirs"):
        march_rays(o, torch.rand(3, 10).t(), grid, step=0.1)
    with pytest.raises(ValueError, match="step"):
        march_rays(o, d, grid, step=0.0)
    with pytest.raises(ValueError, match="max_samples"):
        march_rays(o, d, grid, step=0.1, max_samples=0)
    with pytest.raises(ValueError, match="jitter"):
        march_rays(o, d, grid, step=0.1, jitter=torch.ones(10))
    with pytest.raises(ValueError, match="near"):
        march_rays(o, d, grid, step=0.1, near=torch.zeros(9))
    with pytest.raises(ValueError, match="guide_step"):
        march_rays(o, d, grid, step=0.1, guide_t=torch.ones(10))
    with pytest.raises(ValueError, match="grid"):
        march_rays(o, d, "grid", step=0.1)
    with pytest.raises(ValueError, match="aabb"):
        OccupancyGrid(torch.tensor([0.0, 0, 0, 1, 1, float("nan")]))
    with pytest.raises(ValueError, match="resolution"):
        OccupancyGrid(AABB, 1)
