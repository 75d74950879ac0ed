"""U-NeRF field and ray rendering: SH basis, pruning equivalence, inference fast path."""

import dataclasses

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
    V_z = (1-O)^2 D^2/3 (z-depth: times dz^2); with unobserved=False the bare composited values.
    Checked on the bare compositor (no exit sample), where an empty pixel's values are known exactly;
    with the exit sample the field's opacity, and so the flag, is the same."""
    model, grid, _, _, march = small_setup()
    march = dataclasses.replace(march, exit_sample=False)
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
    # the exit sample colours those pixels but keeps the field's opacity: the same flag on top
    ex = dataclasses.replace(march, exit_sample=True)
    bare_ex = render_image(model, grid, ex, K, c2w, 24, 32, unobserved=False)
    full_ex = render_image(model, grid, ex, K, c2w, 24, 32)
    assert torch.allclose(torch.from_numpy(bare_ex["opacity"]), O)
    assert torch.allclose(torch.from_numpy(full_ex["color_var"] - bare_ex["color_var"]), ec, atol=1e-6)
    assert (full_ex["color_var"][empty.numpy()] >= 1.0 / 3.0).all()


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


def _append_one_sample(sig, rgb, sv, t, dl, info, s_new, c_new, v_new, t_new):
    """Packed samples with one more sample at the end of every ray (the reference's input)."""
    starts, counts = info[:, 0].long(), info[:, 1].long()
    n_rays = info.shape[0]
    new_counts = counts + 1
    new_starts = torch.cumsum(new_counts, 0) - new_counts
    ray_of = torch.repeat_interleave(torch.arange(n_rays), counts)
    pos_old = new_starts[ray_of] + (torch.arange(sig.shape[0]) - starts[ray_of])
    pos_new = new_starts + counts
    n = int(new_counts.sum())

    def put(old, new):
        out = torch.zeros((n,) + old.shape[1:], dtype=old.dtype)
        out[pos_old], out[pos_new] = old, new
        return out

    info2 = torch.stack([new_starts, new_counts], 1).to(info.dtype)
    return (put(sig, s_new), put(rgb, c_new), put(sv, v_new), put(t, t_new),
            put(dl, torch.ones_like(t_new)), info2)


def test_exit_sample_is_the_compositor_with_an_opaque_sample_appended():
    """append_exit_sample's closed form against kernels.composite_torch run on the samples plus one
    opaque sample (sigma * delta = 1e3) per ray, in float64, on rays from empty to opaque."""
    from fastunc.kernels import composite_torch
    from fastunc.unerf import RayBundleOutput, append_exit_sample

    g = torch.Generator().manual_seed(11)
    n_rays = 300
    counts = torch.randint(0, 12, (n_rays,), generator=g)
    counts[:5] = 0  # empty rays: the exit sample is everything
    info = torch.stack([torch.cumsum(counts, 0) - counts, counts], 1).int()
    S = int(counts.sum())
    # densities spread from none to opaque across rays (per-ray scale), sorted distances per ray
    scale = 10.0 ** torch.empty(n_rays, dtype=torch.float64).uniform_(-2, 3, generator=g)
    ray_of = torch.repeat_interleave(torch.arange(n_rays), counts)
    sig = torch.rand(S, generator=g, dtype=torch.float64) * scale[ray_of]
    rgb = torch.rand(S, 3, generator=g, dtype=torch.float64)
    sv = torch.rand(S, generator=g, dtype=torch.float64) * 0.01
    dl = torch.full((S,), 0.05, dtype=torch.float64)
    t = torch.zeros(S, dtype=torch.float64)
    for r in range(n_rays):  # increasing distances within each ray
        s, c = int(info[r, 0]), int(info[r, 1])
        t[s:s + c] = 0.1 + 0.05 * torch.arange(c, dtype=torch.float64)
    t_e = 0.1 + 0.05 * counts.double() + torch.rand(n_rays, generator=g, dtype=torch.float64)
    c_e = torch.rand(n_rays, 3, generator=g, dtype=torch.float64)
    s_e = torch.rand(n_rays, generator=g, dtype=torch.float64) * 0.01
    thresh = 0.0  # no early termination: the reference reaches every appended sample
    c = composite_torch(sig, rgb, sv, t, dl, info, t_thresh=thresh)
    base = RayBundleOutput(c.color, c.color_var, c.depth, c.depth_var, c.opacity, c.distortion, c.depth_median, S)
    ref = composite_torch(*_append_one_sample(sig, rgb, sv, t, dl, info, torch.full((n_rays,), 1e3, dtype=torch.float64),
                                              c_e, s_e, t_e), t_thresh=thresh)
    out = append_exit_sample(base, c_e, s_e, t_e)
    O = base.opacity
    assert (O < 1e-3).sum() >= 5 and (O > 0.999).sum() >= 20 and ((O > 0.2) & (O < 0.8)).sum() >= 20
    for a, b in [(out.color, ref.color), (out.color_var, ref.color_var), (out.depth, ref.depth),
                 (out.depth_var, ref.depth_var)]:
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)
    assert torch.allclose(ref.opacity, torch.ones_like(ref.opacity))
    assert torch.equal(out.opacity, O)  # the field's own opacity is kept (unobserved_variance reads it)
    # the median: the appended sample's distance where it holds more than half the weight
    low = O < 0.5
    assert torch.equal(out.depth_median[low], t_e[low]) and torch.equal(out.depth_median[~low], base.depth_median[~low])
    # masked rays are left as they are
    mask = torch.arange(n_rays) % 2 == 0
    part = append_exit_sample(base, c_e, s_e, t_e, mask)
    assert torch.equal(part.color[~mask], base.color[~mask]) and torch.equal(part.depth[~mask], base.depth[~mask])
    assert torch.equal(part.depth_var[~mask], base.depth_var[~mask])
    assert torch.allclose(part.color[mask], out.color[mask], rtol=1e-12)
    # float32, a sharp surface far away: rays without an exit sample keep their small depth variance exactly
    # (recomputing it from sum w t^2 = V_z + z^2 (2 - O) cancels ~z^2 and loses it)
    sharp = RayBundleOutput(torch.full((4, 3), 0.5), torch.full((4,), 1e-3), torch.full((4,), 3.0),
                            torch.tensor([1e-7, 1e-6, 1e-5, 1e-4]), torch.ones(4), torch.zeros(4), torch.full((4,), 3.0), 0)
    kept = append_exit_sample(sharp, torch.rand(4, 3), torch.rand(4), torch.full((4,), 4.0))
    assert torch.equal(kept.depth_var, sharp.depth_var) and torch.equal(kept.depth, sharp.depth)


def test_exit_sample_colours_rays_through_empty_space_with_the_field_at_the_box_exit():
    """render_rays with MarchConfig.exit_sample: a ray through an empty grid takes the field's colour at
    its box exit and the exit distance as depth; rays that meet an opaque field are nearly unchanged;
    rays with a measured depth (guide_t > 0, training) get no exit sample; the loss reaches the field
    through the exit sample."""
    from fastunc.unerf import box_exit, sh_encode

    model, grid, o, d, march = small_setup()
    march = dataclasses.replace(march, exit_sample=False)
    ex = dataclasses.replace(march, exit_sample=True)
    empty = OccupancyGrid(grid.aabb, 16)  # nothing occupied
    with torch.no_grad():
        plain = render_rays(model, empty, o, d, march)
        out = render_rays(model, empty, o, d, ex)
    assert torch.equal(plain.opacity, torch.zeros_like(plain.opacity)) and torch.equal(plain.color, torch.zeros_like(plain.color))
    t_e = box_exit(o, d, grid.aabb)
    x_e = o + (t_e - 1e-4)[:, None] * d
    assert ((x_e >= grid.aabb[:3] - 1e-5) & (x_e <= grid.aabb[3:] + 1e-5)).all()
    assert torch.allclose(x_e.abs().amax(1), torch.ones(len(o)), atol=1e-3)  # on a face of the [-1, 1]^3 box
    with torch.no_grad():
        _, c_e, _ = model(x_e, sh_encode(d, model.cfg.sh_degree))
    assert torch.allclose(out.color, c_e, atol=1e-6)
    assert torch.allclose(out.depth, t_e, atol=1e-6) and torch.allclose(out.depth_median, t_e)
    assert (out.depth_var.abs() < 1e-6).all()
    # through the (dense, fully occupied) field: the rays are nearly opaque, so little changes
    with torch.no_grad():
        a, b = render_rays(model, grid, o, d, march), render_rays(model, grid, o, d, ex)
    opaque = a.opacity > 0.999
    assert opaque.float().mean() > 0.5
    assert torch.allclose(a.color[opaque], b.color[opaque], atol=2e-3)
    # every ray gets exactly the closed form with the field at its exit (opaque ones a negligible share)
    from fastunc.unerf import append_exit_sample

    with torch.no_grad():
        t_d = box_exit(o, d, grid.aabb)
        _, c_d, s_d = model(o + (t_d - 1e-4)[:, None] * d, sh_encode(d, model.cfg.sh_degree))
    ref = append_exit_sample(a, c_d, s_d, t_d)
    for u, v in [(b.color, ref.color), (b.color_var, ref.color_var), (b.depth, ref.depth),
                 (b.depth_var, ref.depth_var)]:
        assert torch.allclose(u, v, atol=1e-6)
    # training rays with a measured depth end behind it and take no exit sample; those without do
    guide = torch.where(torch.arange(len(o)) % 2 == 0, torch.full((len(o),), 0.8), torch.zeros(len(o)))
    with torch.no_grad():
        ga = render_rays(model, empty, o, d, march, guide_t=guide)
        gb = render_rays(model, empty, o, d, ex, guide_t=guide)
    has = guide > 0
    assert torch.equal(ga.color[has], gb.color[has]) and torch.allclose(gb.color[~has], c_e[~has], atol=1e-6)
    # the gradient reaches the field's colour head through the exit sample
    model.zero_grad()
    render_rays(model, empty, o, d, ex).color.sum().backward()
    assert model.color_mlp[-1].weight.grad.abs().sum() > 0


def test_box_exit_distance():
    from fastunc.unerf import box_exit

    aabb = torch.tensor([0.0, 0, 0, 2, 1, 1])
    o = torch.tensor([[1.0, 0.5, 0.5], [1.0, 0.5, 0.5], [-1.0, 0.5, 0.5], [3.0, 0.5, 0.5], [0.5, 0.5, 0.5]])
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [1.0, 0, 0], [1.0, 0, 0],
                                                    [1.0, 1.0, 0]]), dim=-1)
    t = box_exit(o, d, aabb)
    # +x from the centre: 1; -z: 0.5; from outside through the box: its far face (3); past it: 0;
    # diagonal in x-y from (0.5, 0.5): leaves through y = 1 after 0.5 * sqrt(2)
    assert torch.allclose(t, torch.tensor([1.0, 0.5, 3.0, 0.0, 0.5 * 2**0.5]), atol=1e-6)
