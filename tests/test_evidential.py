"""Evidential (NIG) loss and uncertainties against a direct transcription of the formulas."""

import math

import numpy as np
import pytest
import torch

from fastunc.evidential import (
    EPS,
    aleatoric,
    epistemic,
    evidential_loss,
    kappa_from_variance,
    l1_loss,
    nig_from_raw,
    nig_nll,
)


def nll_reference(q, g, v, a, b, kappa=1.0, lam=0.01):
    """Paper Eq. 5 / DESIGN.md, one scalar at a time in float64 math."""
    e = kappa * (q - g)
    om = 2 * b * (1 + v)
    return ((a + 0.5) * math.log(e * e * v + om) + 0.5 * math.log(math.pi / v) - a * math.log(om)
            + math.lgamma(a) - math.lgamma(a + 0.5) + lam * abs(e) * (2 * v + a))


def test_nig_nll_matches_transcription():
    gen = torch.Generator().manual_seed(0)
    n = 64
    q, g = torch.randn(n, generator=gen, dtype=torch.float64), torch.randn(n, generator=gen, dtype=torch.float64)
    v = torch.rand(n, generator=gen, dtype=torch.float64) * 3 + 1e-3
    a = torch.rand(n, generator=gen, dtype=torch.float64) * 5 + 1.001
    b = torch.rand(n, generator=gen, dtype=torch.float64) * 2 + 1e-3
    k = torch.rand(n, generator=gen, dtype=torch.float64)
    got = nig_nll(q, g, v, a, b, kappa=k, lam=0.3)
    ref = [nll_reference(*(t[i].item() for t in (q, g, v, a, b, k)), lam=0.3) for i in range(n)]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-12)


def test_kappa_zero_removes_residual():
    # κ = 0 → the loss no longer depends on the target
    g, v, a, b = (torch.tensor([x], dtype=torch.float64) for x in (0.2, 0.5, 2.0, 0.3))
    l0 = nig_nll(torch.tensor([5.0], dtype=torch.float64), g, v, a, b, kappa=0.0)
    l1 = nig_nll(torch.tensor([-3.0], dtype=torch.float64), g, v, a, b, kappa=0.0)
    assert torch.allclose(l0, l1)


def test_head_activations_and_bounds():
    raw = torch.linspace(-50, 50, 12 * 4).view(1, 12, 2, 2)
    g, v, a, b = nig_from_raw(raw)
    assert torch.equal(g, raw[:, :3])
    assert (v >= EPS).all() and (b >= EPS).all() and (a >= 1 + EPS).all()
    with pytest.raises(ValueError, match="raw_b12HW"):
        nig_from_raw(torch.zeros(1, 3, 2, 2))


def test_gradients_finite_at_edges():
    # raw −40 → ν, β ≈ ε and α ≈ 1 + ε: the edges of the NIG parameter space
    raw = torch.full((2, 12, 3, 3), -40.0, dtype=torch.float64, requires_grad=True)
    target = torch.randn(2, 3, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 5
    loss = evidential_loss(raw, target, lam=0.01)
    (grad,) = torch.autograd.grad(loss, raw)
    assert torch.isfinite(loss) and torch.isfinite(grad).all()
    # and directly at tiny ν, β and α → 1 in float32
    v = torch.tensor([1e-8, 1e-6], requires_grad=True)
    a = torch.tensor([1 + 1e-7, 1 + 1e-6], requires_grad=True)
    b = torch.tensor([1e-8, 1e-6], requires_grad=True)
    g = torch.zeros(2, requires_grad=True)
    out = nig_nll(torch.tensor([3.0, -2.0]), g, v, a, b).sum()
    grads = torch.autograd.grad(out, (g, v, a, b))
    assert torch.isfinite(out) and all(torch.isfinite(x).all() for x in grads)


def test_masked_mean_and_invalid_targets():
    raw = torch.randn(1, 12, 2, 2, requires_grad=True)
    target = torch.randn(1, 3, 2, 2)
    target[0, :, 1, 1] = float("nan")  # invalid depth → NaN coordinate, masked out
    mask = torch.ones(1, 2, 2, dtype=torch.bool)
    mask[0, 1, 1] = False
    loss = evidential_loss(raw, target, mask)
    (grad,) = torch.autograd.grad(loss, raw)
    assert torch.isfinite(loss) and torch.isfinite(grad).all()
    assert grad[0, :, 1, 1].abs().max() == 0  # masked pixel gets no gradient
    g, v, a, b = nig_from_raw(raw.detach())
    per_px = nig_nll(target, g, v, a, b).sum(1)[0]
    assert torch.isclose(loss, per_px[mask[0]].mean())


def test_l1_loss():
    raw = torch.zeros(1, 3, 1, 2)
    target = torch.tensor([[1.0, 2.0], [0.5, 0.0], [-1.0, 1.0]]).view(1, 3, 1, 2)
    assert torch.isclose(l1_loss(raw, target), torch.tensor((2.5 + 3.0) / 2))
    kappa = torch.tensor([[[0.0, 1.0]]])
    assert torch.isclose(l1_loss(raw, target, kappa_bHW=kappa), torch.tensor(3.0 / 2))
    with pytest.raises(ValueError, match="target_b3HW"):
        l1_loss(raw, torch.zeros(1, 3, 2, 2))


def test_uncertainty_formulas():
    v, a, b = torch.tensor([0.5, 2.0]), torch.tensor([3.0, 1.5]), torch.tensor([1.0, 0.2])
    torch.testing.assert_close(epistemic(v, a, b), torch.tensor([1.0 / (0.5 * 2.0), 0.2 / (2.0 * 0.5)]))
    torch.testing.assert_close(aleatoric(a, b), torch.tensor([1.0 / 2.0, 0.2 / 0.5]))


def test_kappa_from_variance():
    assert np.isclose(kappa_from_variance(np.float32(0.1), np.float32(0.2)), math.exp(-0.6))
    assert torch.isclose(kappa_from_variance(torch.tensor(0.0), torch.tensor(0.5)), torch.tensor(math.exp(-1.0)))
