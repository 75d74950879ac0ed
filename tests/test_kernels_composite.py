"""Compositing kernel: finite differences (float64), the PyTorch twin, edge cases, bad input."""

import math

import pytest
import torch

from fastunc.kernels import composite, composite_torch

# Relative error = max |kernel - twin| / max |twin|, per output and per gradient.
RTOL_F32 = 1e-4
RTOL_F64 = 1e-9


def make_batch(counts, dtype, seed, terminate_ray=None):
    """Random packed batch; ``terminate_ray``: index of a ray given huge densities early on."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.tensor(counts, dtype=torch.int32)
    starts = torch.cumsum(counts, 0, dtype=torch.int32) - counts
    info = torch.stack([starts, counts], 1).contiguous()
    n = int(counts.sum())
    sig = torch.rand(n, generator=g, dtype=dtype) * 4.0
    rgb = torch.rand(n, 3, generator=g, dtype=dtype)
    sv = torch.rand(n, generator=g, dtype=dtype) * 0.05 + 1e-3
    t = torch.cat([torch.sort(torch.rand(int(c), generator=g, dtype=dtype) * 4.0 + 0.5)[0] for c in counts]) \
        if n else torch.zeros(0, dtype=dtype)
    dl = torch.rand(n, generator=g, dtype=dtype) * 0.2 + 0.01
    if terminate_ray is not None:
        s, c = int(starts[terminate_ray]), int(counts[terminate_ray])
        assert c >= 4
        sig[s + 1 : s + 3] = 60.0  # tau = 60 * delta >= 0.6 ... plus delta forced below
        dl[s + 1 : s + 3] = 0.5  # T after two such samples: exp(-60) << threshold
    return sig, rgb, sv, t, dl, info


def rel_err(a, b):
    scale = b.abs().max().item()
    return (a - b).abs().max().item() / max(scale, 1e-30)


def test_three_samples_by_hand():
    # sigma*delta = [ln 2, ln 2, ln 4] -> alpha = [1/2, 1/2, 3/4]; T = [1, 1/2, 1/4]
    # w = [1/2, 1/4, 3/16]; O = 15/16
    d = torch.ones(3, dtype=torch.float64)
    sig = torch.tensor([math.log(2), math.log(2), math.log(4)], dtype=torch.float64)
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], dtype=torch.float64)
    sv = torch.tensor([0.1, 0.2, 0.4], dtype=torch.float64)
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    info = torch.tensor([[0, 3]], dtype=torch.int32)
    for backend in ("taichi", "torch"):
        C, Vc, z, Vz, O, D, zm = composite(sig, rgb, sv, t, d, info, backend=backend)
        w = torch.tensor([1 / 2, 1 / 4, 3 / 16], dtype=torch.float64)
        assert torch.allclose(O, torch.tensor([15 / 16], dtype=torch.float64))
        assert torch.allclose(C[0], w)  # one-hot colors pick each weight
        assert torch.allclose(Vc, (w * w * sv).sum().reshape(1))  # 0.025 + 0.0125 + 0.0140625
        zz = 1 / 2 + 2 / 4 + 9 / 16
        assert torch.allclose(z, torch.tensor([zz], dtype=torch.float64))
        assert torch.allclose(Vz, (w * (t - zz) ** 2).sum().reshape(1))
        # 2 (w1 w2 * 1 + w1 w3 * 2 + w2 w3 * 1) + (w1^2 + w2^2 + w3^2) / 3 = 23/32 + 89/768
        assert torch.allclose(D, torch.tensor([641 / 768], dtype=torch.float64))
        assert torch.equal(zm, torch.tensor([1.0], dtype=torch.float64))  # w1 = 1/2 >= O/2 = 15/32


def ray_weights_loop(sigmas, t, deltas, packed_info, t_thresh=1e-4):
    """Independent float64 reference of the weights: per ray, in a plain Python loop over the samples
    the ray uses (it stops at the first one with T < t_thresh), yields ``(w, t, delta)`` lists."""
    for start, count in packed_info.tolist():
        T, w, ts, ds = 1.0, [], [], []
        for i in range(start, start + count):
            if T < t_thresh:
                break
            a = 1.0 - math.exp(-float(sigmas[i]) * float(deltas[i]))
            w.append(T * a)
            ts.append(float(t[i]))
            ds.append(float(deltas[i]))
            T *= 1.0 - a
        yield w, ts, ds


def median_depth_loop(sigmas, t, deltas, packed_info, t_thresh=1e-4):
    """Independent float64 reference of the median depth: per ray, the weights of :func:`ray_weights_loop`,
    then the first sample whose cumulative weight reaches half the opacity; also returns, per ray, how far
    that cumulative weight is from O/2 at the nearest sample (ties closer than float32 can tell)."""
    out, margin = [], []
    for w, ts, _ in ray_weights_loop(sigmas, t, deltas, packed_info, t_thresh):
        o = sum(w)
        cum = [sum(w[: k + 1]) for k in range(len(w))]
        pick = next((ts[k] for k in range(len(w)) if o > 0 and cum[k] >= 0.5 * o), 0.0)
        out.append(pick)
        margin.append(min((abs(c - 0.5 * o) for c in cum), default=1.0))
    return torch.tensor(out, dtype=torch.float64), torch.tensor(margin, dtype=torch.float64)


@pytest.mark.parametrize("seed", [0, 1])
def test_median_depth_matches_a_loop_reference(seed):
    g = torch.Generator().manual_seed(300 + seed)
    counts = torch.randint(0, 60, (41,), generator=g).tolist()
    counts[:3] = [0, 1, 30]
    sig, rgb, sv, t, dl, info = make_batch(counts, torch.float64, seed=seed, terminate_ray=2)
    sig[info[5, 0]:info[5, 0] + info[5, 1]] = 0.0  # an empty ray: median depth 0 like the mean
    ref, margin = median_depth_loop(sig, t, dl, info)
    for backend in ("taichi", "torch"):
        zm = composite(sig, rgb, sv, t, dl, info, backend=backend).depth_median
        assert torch.equal(zm, ref), backend
        zm32 = composite(sig.float(), rgb.float(), sv.float(), t.float(), dl.float(), info,
                         backend=backend).depth_median.double()
        clear = margin > 1e-5  # rays whose half-opacity crossing float32 resolves
        assert clear.float().mean() > 0.9 and torch.allclose(zm32[clear], ref[clear], rtol=1e-6), backend
    # it lies on the ray's used samples, inside the samples' range; the terminated ray's before termination
    s2, c2 = info[2].tolist()
    assert t[s2] <= ref[2] <= t[s2 + 2]


def test_median_depth_picks_a_surface_where_the_mean_averages_two():
    """Half the weight on a surface at 1 m, half on one at 3 m (a depth edge): the mean says 2 m, the
    median one of the surfaces; no gradient flows from it."""
    t = torch.tensor([1.0, 3.0], dtype=torch.float64)
    d = torch.ones(2, dtype=torch.float64)
    sig = torch.tensor([math.log(2), 40.0], dtype=torch.float64, requires_grad=True)  # w = [1/2, ~1/2]
    info = torch.tensor([[0, 2]], dtype=torch.int32)
    rgb, sv = torch.rand(2, 3, dtype=torch.float64), torch.full((2,), 0.01, dtype=torch.float64)
    for backend in ("taichi", "torch"):
        out = composite(sig, rgb, sv, t, d, info, backend=backend)
        assert abs(float(out.depth.detach()) - 2.0) < 1e-9 and float(out.depth_median) == 1.0
        assert not out.depth_median.requires_grad


def distortion_pairwise(sigmas, t, deltas, packed_info, t_thresh=1e-4):
    """Independent float64 reference: the Mip-NeRF 360 double sum over the weights of
    :func:`ray_weights_loop`, ray by ray."""
    out = []
    for w, ts, ds in ray_weights_loop(sigmas, t, deltas, packed_info, t_thresh):
        d = sum(wi * wj * abs(ti - tj) for wi, ti in zip(w, ts) for wj, tj in zip(w, ts))
        out.append(d + sum(wi * wi * di for wi, di in zip(w, ds)) / 3.0)
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("seed", [0, 1])
def test_distortion_matches_the_pairwise_double_sum(seed):
    g = torch.Generator().manual_seed(200 + seed)
    counts = torch.randint(0, 40, (23,), generator=g).tolist()
    counts[:3] = [0, 1, 30]
    sig, rgb, sv, t, dl, info = make_batch(counts, torch.float64, seed=seed, terminate_ray=2)
    ref = distortion_pairwise(sig, t, dl, info)
    for backend in ("taichi", "torch"):
        D = composite(sig, rgb, sv, t, dl, info, backend=backend)[5]
        assert rel_err(D, ref) < RTOL_F64, backend
    D32 = composite(sig.float(), rgb.float(), sv.float(), t.float(), dl.float(), info)[5]
    assert rel_err(D32.double(), ref) < RTOL_F32


def test_distortion_gradient_alone_float64_and_its_descent():
    """The distortion's own gradient (the other outputs unused, their gradients None) against finite
    differences; a step against it concentrates the weights (D falls)."""
    sig, rgb, sv, t, dl, info = make_batch([0, 1, 5, 40, 7], torch.float64, seed=7, terminate_ray=2)
    s = sig.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: composite(x, rgb, sv, t, dl, info)[5], [s], eps=1e-6, atol=1e-8,
                                    rtol=1e-6)
    D = composite(s, rgb, sv, t, dl, info)[5]
    (g,) = torch.autograd.grad(D.sum(), s)
    D2 = composite((sig - 1e-3 * g).clamp(min=0), rgb, sv, t, dl, info)[5]
    assert float(D2.detach().sum()) < float(D.detach().sum())


def test_gradcheck_finite_differences_float64():
    # rays with 0, 1, a few and >= 64 samples, one terminating early, in one packed batch
    sig, rgb, sv, t, dl, info = make_batch([0, 1, 3, 70, 0, 8, 2], torch.float64, seed=1, terminate_ray=5)
    inputs = [x.clone().requires_grad_() for x in (sig, rgb, sv)]

    def f(s, c, v):
        return composite(s, c, v, t, dl, info, backend="taichi")

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("dtype,rtol", [(torch.float32, RTOL_F32), (torch.float64, RTOL_F64)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_twin(dtype, rtol, seed):
    g = torch.Generator().manual_seed(100 + seed)
    counts = torch.randint(0, 120, (257,), generator=g).tolist()
    counts[:4] = [0, 1, 64, 200]
    sig, rgb, sv, t, dl, info = make_batch(counts, dtype, seed=seed, terminate_ray=2)
    cot = None
    results = []
    for fn in (lambda *a: composite(*a, backend="taichi"), composite_torch):
        xs = [x.clone().requires_grad_() for x in (sig, rgb, sv)]
        outs = fn(*xs, t, dl, info)
        if cot is None:
            cot = [torch.randn(o.shape, generator=g, dtype=dtype) for o in outs]
        loss = sum((o * c).sum() for o, c in zip(outs, cot) if o.requires_grad)
        grads = torch.autograd.grad(loss, xs)
        results.append((outs, grads))
    (ko, kg), (ro, rg) = results
    names = ["color", "color_var", "depth", "depth_var", "opacity", "distortion", "depth_median"]
    for name, a, b in zip(names, ko, ro):
        assert rel_err(a, b) < rtol, name
    for name, a, b in zip(["sigmas", "rgbs", "svars"], kg, rg):
        assert rel_err(a, b) < rtol, name


def test_early_termination_ignores_later_samples():
    sig, rgb, sv, t, dl, info = make_batch([10], torch.float64, seed=3, terminate_ray=0)
    for backend in ("taichi", "torch"):
        xs = [x.clone().requires_grad_() for x in (sig, rgb, sv)]
        out = composite(*xs, t, dl, info, backend=backend)
        sum(o.sum() for o in out).backward()
        # the ray stops at sample 3 (T < 1e-4 after samples 1 and 2): later ones get no gradient
        assert (xs[0].grad[3:] == 0).all() and (xs[1].grad[3:] == 0).all() and (xs[2].grad[3:] == 0).all()
        rgb2 = rgb.clone()
        rgb2[3:] = 123.0  # changing terminated samples changes nothing
        out2 = composite(sig, rgb2, sv, t, dl, info, backend=backend)
        for a, b in zip(out, out2):
            assert torch.equal(a.detach(), b)


def test_empty_density_and_empty_batch():
    sig, rgb, sv, t, dl, info = make_batch([5, 0, 3], torch.float64, seed=4)
    sig = torch.zeros_like(sig).requires_grad_()
    C, Vc, z, Vz, O, D, zm = composite(sig, rgb, sv, t, dl, info)
    assert torch.equal(D, torch.zeros(3, dtype=torch.float64)) and torch.equal(zm, D)
    assert torch.equal(O, torch.zeros(3, dtype=torch.float64)) and torch.equal(C, torch.zeros(3, 3, dtype=torch.float64))
    (C.sum() + O.sum()).backward()
    assert torch.isfinite(sig.grad).all() and (sig.grad[:5] > 0).all()  # adding density adds opacity
    e = torch.zeros(0, dtype=torch.float32)
    outs = composite(e, torch.zeros(0, 3), e, e, e, torch.zeros(0, 2, dtype=torch.int32))
    assert [o.shape[0] for o in outs] == [0] * 7


def test_backward_twice_accumulates_exactly_twice():
    sig, rgb, sv, t, dl, info = make_batch([6, 70, 1], torch.float32, seed=5)
    xs = [x.clone().requires_grad_() for x in (sig, rgb, sv)]
    out = composite(*xs, t, dl, info)
    loss = sum((o * (i + 1)).sum() for i, o in enumerate(out))
    loss.backward(retain_graph=True)
    once = [x.grad.clone() for x in xs]
    loss.backward()
    for x, g1 in zip(xs, once):
        assert torch.equal(x.grad, 2 * g1)


def test_bad_input_names_the_argument():
    sig, rgb, sv, t, dl, info = make_batch([3, 2], torch.float32, seed=6)
    with pytest.raises(ValueError, match="sigmas"):
        composite(sig.half(), rgb, sv, t, dl, info)
    with pytest.raises(ValueError, match="rgbs"):
        composite(sig, rgb.double(), sv, t, dl, info)  # dtype mismatch
    with pytest.raises(ValueError, match="svars"):
        composite(sig, rgb, sv[:-1], t, dl, info)  # shape
    with pytest.raises(ValueError, match="rgbs"):
        composite(sig, rgb.t().contiguous().t(), sv, t, dl, info)  # non-contiguous
    with pytest.raises(ValueError, match="packed_info"):
        composite(sig, rgb, sv, t, dl, info.long())
    with pytest.raises(ValueError, match="deltas"):
        composite(sig, rgb, sv, t, dl.to("meta"), info)  # device
    with pytest.raises(ValueError, match="backend"):
        composite(sig, rgb, sv, t, dl, info, backend="cuda")
    with pytest.raises(ValueError, match="t_thresh"):
        composite(sig, rgb, sv, t, dl, info, t_thresh=1.5)
    with pytest.raises(ValueError, match="packed_info"):
        composite(sig, rgb, sv, t, dl, torch.tensor([[0, 3], [3, 9]], dtype=torch.int32))  # out of range
    with pytest.raises(ValueError, match="t must"):
        composite(sig, rgb, sv, [0.0] * 5, dl, info)


def test_samples_outside_every_ray_get_zero_gradient():
    """Rays that do not tile the packed arrays (a gap, and a ray listed out of order): the gap's
    gradients are exactly zero, the rest equal the twin's."""
    sig, rgb, sv, t, dl, _ = make_batch([5, 7, 9], torch.float64, seed=3)
    info = torch.tensor([[12, 9], [0, 5]], dtype=torch.int32)  # samples 5..11 belong to no ray
    grads = []
    for fn in (composite, composite_torch):
        leaves = [x.clone().requires_grad_() for x in (sig, rgb, sv)]
        out = fn(*leaves, t, dl, info)
        sum((o * (k + 1)).sum() for k, o in enumerate(out)).backward()
        grads.append([x.grad for x in leaves])
    for gk, gt in zip(*grads):
        assert torch.equal(gk[5:12], torch.zeros_like(gk[5:12]))
        assert rel_err(gk, gt) < RTOL_F64
