"""U-NeRF field and ray rendering: SH basis, pruning equivalence, inference fast path."""

import torch

from fastunc.kernels import OccupancyGrid
from fastunc.unerf import FieldConfig, MarchConfig, UNeRF, render_rays, sh_encode


def test_sh_basis_is_orthonormal_on_the_sphere():
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(400_000, 3, generator=g, dtype=torch.float64), dim=-1)
    Y = sh_encode(d, 4)
    gram = 4 * torch.pi * (Y.T @ Y) / d.shape[0]
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.03)


def small_setup():
    aabb = torch.tensor([-1.0, -1, -1, 1, 1, 1])
    cfg = FieldConfig(n_levels=6, log2_table_size=12, base_resolution=8, finest_resolution=64, hidden=32,
                      color_hidden=32)
    model = UNeRF(cfg, aabb, seed=1)
    with torch.no_grad():
        model.table.mul_(3e4)  # a non-trivial field: features of magnitude ~1
        model.density_mlp[-1].bias[0] = 2.0
    grid = OccupancyGrid(aabb, 16)
    grid.occupied[:] = 1
    g = torch.Generator().manual_seed(2)
    o = torch.zeros(500, 3)
    o[:, 2] = -0.9
    d = torch.nn.functional.normalize(torch.randn(500, 3, generator=g) * 0.3 + torch.tensor([0.0, 0, 1]), dim=-1)
    return model, grid, o, d.contiguous(), MarchConfig(step=0.01, max_samples=512)


def test_pruning_changes_outputs_by_less_than_the_threshold():
    model, grid, o, d, march = small_setup()
    with torch.no_grad():
        full = render_rays(model, grid, o, d, march, prune=False)
        pruned = render_rays(model, grid, o, d, march, prune=True)
    assert pruned.n_samples < full.n_samples
    assert torch.allclose(full.color, pruned.color, atol=2e-4)
    assert torch.allclose(full.opacity, pruned.opacity, atol=2e-4)


def test_inference_fast_path_equals_the_differentiable_path():
    model, grid, o, d, march = small_setup()
    with torch.no_grad():
        fast = render_rays(model, grid, o, d, march, prune=True)
    slow = render_rays(model, grid, o, d, march, prune=True)  # grad enabled: density pre-pass, then full field
    for a, b in [(fast.color, slow.color), (fast.depth, slow.depth), (fast.color_var, slow.color_var),
                 (fast.depth_var, slow.depth_var)]:
        assert torch.allclose(a, b.detach(), atol=1e-6)
    assert fast.n_samples == slow.n_samples
