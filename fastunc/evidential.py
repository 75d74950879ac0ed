"""Evidential (Normal-Inverse-Gamma) regression for scene coordinates (paper, Sec. III-B).

Per pixel and per coordinate the network predicts the NIG hyper-parameters ``(γ, ν, α, β)``
(Amini et al. 2020). The prediction is ``E[μ] = γ``; the uncertainties are

* epistemic ``Var[μ]  = β / (ν (α − 1))``
* aleatoric ``E[σ²]   = β / (α − 1)``

The training loss per coordinate ``q`` (DESIGN.md, paper Eq. 5), with ``e = κ (q − γ)``:

    L = (α + ½) log(e² ν + 2β(1 + ν)) + ½ log(π / ν) − α log(2β(1 + ν))
        + log Γ(α) − log Γ(α + ½) + λ |e| (2ν + α)

``κ = exp(−2 (σ²_c + σ²_z))`` weighs pixels of rendered views by their U-NeRF colour and depth
variance (κ = 1 for real frames); pixels whose variance is over a threshold are masked out.

Shapes: ``B`` images, ``H×W`` the output grid, channels ``4·3`` ordered as four 3-channel blocks
``[γ_xyz, ν_xyz, α_xyz, β_xyz]``. Everything here is differentiable plain PyTorch.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "EPS",
    "nig_from_raw",
    "nig_nll",
    "evidential_loss",
    "l1_loss",
    "epistemic",
    "aleatoric",
    "kappa_from_variance",
]

#: Floor added to ν, β and α − 1 so the loss and the uncertainties stay finite.
EPS = 1e-6


def nig_from_raw(raw_b12HW: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Head activations: raw network output → NIG parameters.

    ``γ = raw``, ``ν = softplus(raw) + ε``, ``α = softplus(raw) + 1 + ε``, ``β = softplus(raw) + ε``.

    Args:
        raw_b12HW: ``[B, 12, H, W]`` raw head output, blocks ``[γ, ν, α, β]`` of 3 channels.

    Returns:
        ``(gamma, nu, alpha, beta)``, each ``[B, 3, H, W]``.
    """
    if raw_b12HW.ndim != 4 or raw_b12HW.shape[1] != 12:
        raise ValueError(f"raw_b12HW: expected [B, 12, H, W], got {tuple(raw_b12HW.shape)}")
    g, v, a, b = raw_b12HW.split(3, dim=1)
    return g, F.softplus(v) + EPS, F.softplus(a) + 1.0 + EPS, F.softplus(b) + EPS


def nig_nll(q: Tensor, gamma: Tensor, nu: Tensor, alpha: Tensor, beta: Tensor, *,
            kappa: Tensor | float = 1.0, lam: float = 0.01) -> Tensor:
    """Element-wise evidential loss (NIG negative log-likelihood + evidence regulariser).

    ``e = κ (q − γ)``;  ``L = (α+½) log(e²ν + 2β(1+ν)) + ½ log(π/ν) − α log(2β(1+ν))
    + log Γ(α) − log Γ(α+½) + λ |e| (2ν + α)``.  ``Ω = 2β(1+ν)``.

    Args:
        q: targets, any shape ``S`` (broadcasts with the parameters).
        gamma, nu, alpha, beta: NIG parameters, shape ``S`` (ν, β > 0, α > 1).
        kappa: per-element weight of the residual (broadcasts with ``S``), 1 for real frames.
        lam: weight λ of the evidence regulariser.

    Returns:
        ``S``-shaped loss (no reduction).
    """
    e = kappa * (q - gamma)
    omega = 2.0 * beta * (1.0 + nu)
    return ((alpha + 0.5) * torch.log(e * e * nu + omega)
            + 0.5 * (math.log(math.pi) - torch.log(nu))
            - alpha * torch.log(omega)
            + torch.lgamma(alpha) - torch.lgamma(alpha + 0.5)
            + lam * e.abs() * (2.0 * nu + alpha))


def _masked_mean(loss_b3HW: Tensor, mask_bHW: Tensor | None) -> Tensor:
    """Sum over coordinates, mean over the valid pixels (0 when none is valid)."""
    per_pixel_bHW = loss_b3HW.sum(dim=1)
    if mask_bHW is None:
        return per_pixel_bHW.mean()
    m = mask_bHW.to(per_pixel_bHW.dtype)
    return (per_pixel_bHW * m).sum() / m.sum().clamp_min(1.0)


def _check_target(raw: Tensor, target_b3HW: Tensor, channels: int) -> None:
    B, C, H, W = raw.shape
    if C != channels:
        raise ValueError(f"raw: expected {channels} channels, got {C}")
    if tuple(target_b3HW.shape) != (B, 3, H, W):
        raise ValueError(f"target_b3HW: expected {(B, 3, H, W)}, got {tuple(target_b3HW.shape)}")


def evidential_loss(raw_b12HW: Tensor, target_b3HW: Tensor, mask_bHW: Tensor | None = None,
                    kappa_bHW: Tensor | None = None, *, lam: float = 0.01) -> Tensor:
    """Mean evidential loss over valid pixels (summed over x, y, z).

    Args:
        raw_b12HW: ``[B, 12, H, W]`` raw head output (see :func:`nig_from_raw`).
        target_b3HW: ``[B, 3, H, W]`` target scene coordinates (relative to the scene centre, m).
        mask_bHW: ``[B, H, W]`` bool, pixels that count (valid depth, under the render
            uncertainty thresholds); ``None``: all.
        kappa_bHW: ``[B, H, W]`` residual weights κ; ``None``: 1.
        lam: evidence regulariser weight λ.

    Returns:
        scalar loss.
    """
    _check_target(raw_b12HW, target_b3HW, 12)
    g, v, a, b = nig_from_raw(raw_b12HW)
    kappa = 1.0 if kappa_bHW is None else kappa_bHW.unsqueeze(1)
    # Invalid pixels may hold garbage targets: zero their residual so no NaN leaks into the sum.
    q = target_b3HW if mask_bHW is None else torch.where(mask_bHW.unsqueeze(1), target_b3HW, g.detach())
    return _masked_mean(nig_nll(q, g, v, a, b, kappa=kappa, lam=lam), mask_bHW)


def l1_loss(raw_b3HW: Tensor, target_b3HW: Tensor, mask_bHW: Tensor | None = None,
            kappa_bHW: Tensor | None = None) -> Tensor:
    """Plain SCRNet baseline loss: mean over valid pixels of ``Σ_xyz κ |q − γ|`` (metres).

    Args and shapes as :func:`evidential_loss`, with a 3-channel head ``raw_b3HW = γ``.
    """
    _check_target(raw_b3HW, target_b3HW, 3)
    q = target_b3HW if mask_bHW is None else torch.where(mask_bHW.unsqueeze(1), target_b3HW, raw_b3HW.detach())
    kappa = 1.0 if kappa_bHW is None else kappa_bHW.unsqueeze(1)
    return _masked_mean((kappa * (q - raw_b3HW)).abs(), mask_bHW)


def epistemic(nu: Tensor, alpha: Tensor, beta: Tensor) -> Tensor:
    """Epistemic uncertainty ``Var[μ] = β / (ν (α − 1))`` (m², element-wise)."""
    return beta / (nu * (alpha - 1.0))


def aleatoric(alpha: Tensor, beta: Tensor) -> Tensor:
    """Aleatoric uncertainty ``E[σ²] = β / (α − 1)`` (m², element-wise)."""
    return beta / (alpha - 1.0)


def kappa_from_variance(color_var, depth_var):
    """Pixel weight of a rendered view, ``κ = exp(−2 (σ²_c + σ²_z))`` (numpy or torch)."""
    s = color_var + depth_var
    return torch.exp(-2.0 * s) if isinstance(s, Tensor) else np.exp(-2.0 * s)
