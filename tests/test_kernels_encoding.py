"""Hash-encoding kernel: finite differences (float64), the PyTorch twin, indexing, bad input."""

import pytest
import torch

from fastunc.kernels import HashGridConfig, hash_encode, hash_encode_torch
from fastunc.kernels.encoding import PRIMES

RTOL_F32 = 1e-4
RTOL_F64 = 1e-9

# resolutions 4, 5, 8, 11, 16, 24: two dense levels ((res+1)^3 <= 2^9) and four hashed ones
SMALL = HashGridConfig(n_levels=6, n_features=2, log2_table_size=9, base_resolution=4, finest_resolution=24)


def rel_err(a, b):
    return (a - b).abs().max().item() / max(b.abs().max().item(), 1e-30)


def points(n, dtype, seed, aabb):
    g = torch.Generator().manual_seed(seed)
    lo, hi = aabb[:3], aabb[3:]
    ext = hi - lo
    x = lo - 0.1 * ext + torch.rand(n, 3, generator=g, dtype=dtype) * 1.2 * ext  # some outside: clamped
    x[0] = lo  # corners of the box, exactly
    x[1] = hi
    return x.contiguous()


def test_config_levels():
    assert SMALL.resolutions == [4, 5, 8, 11, 16, 24]  # floor(4 * 6^(l/5))
    assert SMALL.level_dense == [True, True, False, False, False, False]
    assert SMALL.n_params == sum(min(2**9, (r + 1) ** 3) for r in SMALL.resolutions)
    assert HashGridConfig().out_dim == 32
    with pytest.raises(ValueError, match="n_levels"):
        HashGridConfig(n_levels=0)


def test_gradcheck_table_float64():
    aabb = torch.tensor([-1.0, -0.5, 0.0, 1.0, 1.5, 3.0], dtype=torch.float64)
    x = points(40, torch.float64, 0, aabb)
    table = torch.randn(SMALL.n_params, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda tb: hash_encode(x, tb, aabb, SMALL), [table], eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("dtype,rtol", [(torch.float32, RTOL_F32), (torch.float64, RTOL_F64)])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_matches_twin(dtype, rtol, seed):
    cfg = HashGridConfig(n_levels=8, n_features=4, log2_table_size=12, base_resolution=8, finest_resolution=256)
    aabb = torch.tensor([0.5, -2.0, -1.0, 3.5, 1.0, 0.5], dtype=dtype)
    x = points(5000, dtype, seed, aabb)
    g = torch.Generator().manual_seed(seed)
    table0 = torch.randn(cfg.n_params, cfg.n_features, generator=g, dtype=dtype)
    cot = torch.randn(x.shape[0], cfg.out_dim, generator=g, dtype=dtype)
    res = []
    for fn in (hash_encode, hash_encode_torch):
        table = table0.clone().requires_grad_()
        out = fn(x, table, aabb, cfg)
        (grad,) = torch.autograd.grad((out * cot).sum(), table)
        res.append((out, grad))
    assert rel_err(res[0][0], res[1][0]) < rtol
    assert rel_err(res[0][1], res[1][1]) < rtol


@pytest.mark.parametrize("table_half,seed", [(False, 3), (True, 4)])
def test_gradcheck_positions_float64(table_half, seed):
    # position gradients (camera refinement): finite differences on random points strictly inside
    # the box, away from the box faces (the clamp kinks there); the table's gradient is checked above.
    # table_half: the same check through the float16-rounded gathers
    aabb = torch.tensor([-1.0, -0.5, 0.0, 1.0, 1.5, 3.0], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    x = (aabb[:3] + (0.02 + 0.96 * torch.rand(30, 3, generator=g, dtype=torch.float64)) * (aabb[3:] - aabb[:3]))
    x.requires_grad_()
    table = torch.randn(SMALL.n_params, 2, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda xx: hash_encode(xx, table, aabb, SMALL, table_half=table_half), [x],
                                    eps=1e-7, atol=1e-6)


@pytest.mark.parametrize("dtype,rtol", [(torch.float32, RTOL_F32), (torch.float64, RTOL_F64)])
@pytest.mark.parametrize("seed", [0, 1])
def test_position_gradient_matches_twin(dtype, rtol, seed):
    # includes points outside the box (clamped: zero gradient) and the box's corners exactly
    cfg = HashGridConfig(n_levels=8, n_features=4, log2_table_size=12, base_resolution=8, finest_resolution=256)
    aabb = torch.tensor([0.5, -2.0, -1.0, 3.5, 1.0, 0.5], dtype=dtype)
    x0 = points(3000, dtype, seed, aabb)
    g = torch.Generator().manual_seed(seed + 10)
    table = torch.randn(cfg.n_params, cfg.n_features, generator=g, dtype=dtype)
    cot = torch.randn(x0.shape[0], cfg.out_dim, generator=g, dtype=dtype)
    grads = []
    for fn in (hash_encode, hash_encode_torch):
        x = x0.clone().requires_grad_()
        (gx,) = torch.autograd.grad((fn(x, table, aabb, cfg) * cot).sum(), x)
        grads.append(gx)
    assert rel_err(grads[0], grads[1]) < rtol
    outside = (x0 < aabb[:3]) | (x0 > aabb[3:])  # [N, 3]: clamped coordinates
    assert outside.any() and (grads[0][outside] == 0).all()
    assert (grads[0][~outside] != 0).float().mean() > 0.99


@pytest.mark.parametrize("dtype,rtol", [(torch.float32, RTOL_F32), (torch.float64, RTOL_F64)])
@pytest.mark.parametrize("seed", [0, 1])
def test_half_table_gathers_the_rounded_table_and_keeps_the_full_gradient(dtype, rtol, seed):
    # table_half: the features are those of the table rounded to float16 (the full-precision kernel on a
    # pre-rounded table, and the twin), the table gradient is the full-precision one (it never reads the
    # table), and the position gradient is that of the rounded table; points outside the box included
    cfg = HashGridConfig(n_levels=8, n_features=4, log2_table_size=12, base_resolution=8, finest_resolution=256)
    aabb = torch.tensor([0.5, -2.0, -1.0, 3.5, 1.0, 0.5], dtype=dtype)
    x0 = points(4000, dtype, seed, aabb)
    g = torch.Generator().manual_seed(seed + 20)
    table0 = torch.randn(cfg.n_params, cfg.n_features, generator=g, dtype=dtype) * 1e-2
    table0[:7, 0] = torch.tensor([0.0, 1e-7, -3e-5, 6.1e-5, 1.0, -2.0**-24, 65504.0], dtype=dtype)  # subnormal, max
    rounded = table0.half().to(dtype)
    assert (rounded != table0).float().mean() > 0.9  # the rounding is real for these values
    cot = torch.randn(x0.shape[0], cfg.out_dim, generator=g, dtype=dtype)

    def run(fn, table_in, half):
        x = x0.clone().requires_grad_()
        table = table_in.clone().requires_grad_()
        out = fn(x, table, aabb, cfg, table_half=half)
        gx, gt = torch.autograd.grad((out * cot).sum(), (x, table))
        return out.detach(), gx, gt

    half_k = run(hash_encode, table0, True)
    half_twin = run(hash_encode_torch, table0, True)
    full_on_rounded = run(hash_encode, rounded, False)
    full = run(hash_encode, table0, False)
    for a, b in zip(half_k, half_twin):
        assert rel_err(a, b) < rtol
    for a, b in zip(half_k, full_on_rounded):
        assert torch.equal(a, b)  # same kernel arithmetic on the same gathered values
    assert torch.equal(half_k[2], full[2])  # the table gradient does not depend on the table
    assert not torch.equal(half_k[0], full[0])


def test_table_only_backward_skips_positions():
    aabb = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    x = torch.rand(50, 3)
    table = SMALL.init_table().requires_grad_()
    hash_encode(x, table, aabb, SMALL).sum().backward()
    assert x.grad is None and table.grad is not None


def test_vertices_read_their_rows():
    # at a grid vertex the trilinear weights are one-hot: the feature is that vertex's row
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1], dtype=torch.float64)
    table = torch.randn(SMALL.n_params, 2, dtype=torch.float64)
    ijk = torch.tensor([[1, 2, 3]])
    for l, (res, size, off, dense) in enumerate(zip(SMALL.resolutions, SMALL.level_sizes,
                                                    SMALL.level_offsets, SMALL.level_dense)):
        x = (ijk.double() / res).contiguous()
        feat = hash_encode(x, table, aabb, SMALL)[0, 2 * l : 2 * l + 2]
        vx, vy, vz = ijk[0].tolist()
        if dense:
            row = vx + vy * (res + 1) + vz * (res + 1) ** 2
        else:
            row = ((vx * PRIMES[0]) ^ (vy * PRIMES[1]) ^ (vz * PRIMES[2])) % 2**32 % size
        assert torch.allclose(feat, table[off + row], atol=1e-12), l


def test_outside_points_are_clamped_to_the_box():
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1])
    table = SMALL.init_table(scale=1.0)
    x = torch.tensor([[1.7, 0.5, -3.0], [1.0, 0.5, 0.0]])
    out = hash_encode(x, table, aabb, SMALL)
    assert torch.allclose(out[0], out[1])


def test_backward_twice_accumulates_exactly_twice():
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1])
    table = SMALL.init_table(scale=1.0).requires_grad_()
    x = points(300, torch.float32, 3, aabb)
    out = hash_encode(x, table, aabb, SMALL)
    loss = (out * torch.linspace(-1, 1, out.shape[1])).sum()
    loss.backward(retain_graph=True)
    once = table.grad.clone()
    loss.backward()
    assert torch.equal(table.grad, 2 * once)


def test_empty_batch():
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1])
    table = SMALL.init_table().requires_grad_()
    out = hash_encode(torch.zeros(0, 3), table, aabb, SMALL)
    assert out.shape == (0, SMALL.out_dim)
    out.sum().backward()
    assert torch.equal(table.grad, torch.zeros_like(table))


def test_bad_input_names_the_argument():
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1])
    table = SMALL.init_table()
    x = torch.rand(10, 3)
    with pytest.raises(ValueError, match="x must have dtype"):
        hash_encode(x.double(), table, aabb, SMALL)
    with pytest.raises(ValueError, match="x must have shape"):
        hash_encode(torch.rand(10, 2), table, aabb, SMALL)
    with pytest.raises(ValueError, match="x must be contiguous"):
        hash_encode(torch.rand(3, 10).t(), table, aabb, SMALL)
    with pytest.raises(ValueError, match="table must have shape"):
        hash_encode(x, table[:-1], aabb, SMALL)
    with pytest.raises(ValueError, match="x must be on device"):
        hash_encode(x.to("meta"), table, aabb, SMALL)
    with pytest.raises(ValueError, match="aabb"):
        hash_encode(x, table, torch.tensor([0.0, 0, 0, 1, -1, 1]), SMALL)
    with pytest.raises(ValueError, match="cfg"):
        hash_encode(x, table, aabb, {"n_levels": 6})
    with pytest.raises(ValueError, match="backend"):
        hash_encode(x, table, aabb, SMALL, backend="numpy")
    with pytest.raises(ValueError, match="table_half"):
        hash_encode(x, table, aabb, SMALL, table_half="yes")
