"""U-NeRF field and ray rendering: SH basis, pruning equivalence, inference fast path."""

import torch

from fastunc.kernels import OccupancyGrid
from fastunc.unerf import (FieldConfig, MarchConfig, UNeRF, camera_rays, render_image, render_rays, sh_encode,
                          unobserved_variance)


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


def test_unobserved_mass_is_flagged_as_uncertain():
    """A view half of whose pixels leave the occupied space: those get V_c = (1-O)^2/3 and
    V_z = (1-O)^2 D^2/3 (z-depth: times dz^2); with unobserved=False the bare composited values."""
    model, grid, _, _, march = small_setup()
    grid.occupied.view(16, 16, 16)[:, :8] = 0  # empty half-space y < 0 (flat index x + y r + z r^2: view is [z, y, x])
    K = torch.tensor([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    c2w = torch.eye(4)
    c2w[2, 3] = -0.9  # at z = -0.9 looking along +z
    bare = render_image(model, grid, march, K, c2w, 24, 32, unobserved=False)
    full = render_image(model, grid, march, K, c2w, 24, 32)
    O = torch.from_numpy(bare["opacity"])
    assert (O < 0.5).any() and (O > 0.99).any()  # both kinds of pixel are in the view
    ec, ez = unobserved_variance(O, 2.0 * 3.0**0.5)  # box [-1, 1]^3: diagonal 2 sqrt(3)
    assert torch.allclose(torch.from_numpy(full["color_var"] - bare["color_var"]), ec, atol=1e-6)
    v, u = torch.meshgrid(torch.arange(24), torch.arange(32), indexing="ij")
    _, _, dz = camera_rays(K, c2w, u.reshape(-1), v.reshape(-1))
    extra_z = torch.from_numpy(full["depth_var"] - bare["depth_var"])
    assert torch.allclose(extra_z, (ez.reshape(-1) * dz * dz).reshape(24, 32), rtol=1e-5, atol=1e-6)
    # an empty pixel: colour variance exactly 1/3, depth variance D^2/3 * dz^2 (D = 2*sqrt(3) here)
    empty = O < 1e-6
    assert empty.any()
    assert torch.allclose(torch.from_numpy(full["color_var"])[empty], torch.tensor(1.0 / 3.0))
    assert (full["color_var"] >= bare["color_var"]).all() and (full["depth_var"] >= bare["depth_var"]).all()


def test_ray_gradients_match_the_torch_twin_and_finite_differences():
    """Camera refinement's path: render_rays differentiates w.r.t. origins and dirs (positions o + t d
    with the marcher's t fixed, the hash encoding's position gradient, the SH view directions)."""
    model, grid, o, d, march = small_setup()
    o, d = o[:200].clone(), d[:200].clone()
    g = torch.Generator().manual_seed(5)
    w_c, w_z = torch.randn(200, 3, generator=g), torch.randn(200, generator=g)

    def loss(oo, dd, backend):
        out = render_rays(model, grid, oo, dd, march, prune=False, backend=backend)
        return (out.color * w_c).sum() + (out.depth * w_z).sum()

    grads = {}
    for backend in ("taichi", "torch"):
        oo, dd = o.clone().requires_grad_(), d.clone().requires_grad_()
        grads[backend] = torch.autograd.grad(loss(oo, dd, backend), [oo, dd])
    for a, b in zip(grads["taichi"], grads["torch"]):
        assert a.abs().max() > 0
        assert (a - b).abs().max() <= 1e-3 * b.abs().max()
    # a step against the gradient lowers the loss by about the predicted amount (the marcher's
    # samples move with the rays, so finite differences are only first-order close: float64
    # finite differences of the position gradient itself are in test_kernels_encoding)
    go, gd = grads["taichi"]
    sq = float((go ** 2).sum() + (gd ** 2).sum())
    with torch.no_grad():
        l0 = float(loss(o, d, "taichi"))
        for eta in (1e-3 / sq ** 0.5, 3e-3 / sq ** 0.5):
            drop = l0 - float(loss(o - eta * go, d - eta * gd, "taichi"))
            assert 0.5 * eta * sq < drop < 1.5 * eta * sq, (eta, drop, eta * sq)
    # the marcher never sees the graph: no gradient requested, nothing changes
    with torch.no_grad():
        ref = render_rays(model, grid, o, d, march, prune=False)
    out = render_rays(model, grid, o.clone().requires_grad_(), d, march, prune=False)
    assert torch.allclose(out.color.detach(), ref.color, atol=1e-6)


def test_half_table_field_renders_its_table_rounded_to_float16():
    # FieldConfig.table_half: the same field renders as the full-precision field whose table is rounded to
    # float16 (colour, depth and both variances), and the loss still reaches the fp32 master table
    model, grid, o, d, march = small_setup()
    half = UNeRF(FieldConfig(**{**model.cfg.__dict__, "table_half": True}), model.aabb, seed=1)
    half.load_state_dict(model.state_dict())
    with torch.no_grad():
        model.table.copy_(model.table.half().float())
    full_out = render_rays(model, grid, o, d, march, prune=False)
    half_out = render_rays(half, grid, o, d, march, prune=False)
    for a, b in [(full_out.color, half_out.color), (full_out.depth, half_out.depth),
                 (full_out.color_var, half_out.color_var), (full_out.depth_var, half_out.depth_var)]:
        assert torch.equal(a, b)
    (full_out.color.sum() + full_out.depth.sum()).backward()
    (half_out.color.sum() + half_out.depth.sum()).backward()
    assert half.table.grad.dtype == torch.float32 and half.table.grad.abs().sum() > 0
    assert torch.equal(half.table.grad, model.table.grad)
