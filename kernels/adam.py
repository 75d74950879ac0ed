"""Fused Adam: one Taichi pass per parameter tensor (read p, g, m, v; write p, m, v).

torch's Adam makes about ten elementwise passes over every parameter; for a 12 M-entry hash
table on two CPU cores that costs more than the rest of a training step. This optimiser does
the same arithmetic as ``torch.optim.Adam`` (L2 ``weight_decay`` added to the gradient,
bias-corrected moments, ``eps`` added after the square root) in a single memory pass.
``torch.optim.Adam`` is its twin and test oracle.
"""

import functools  # no `from __future__ import annotations`: Taichi reads real annotations
import math

import torch

from .runtime import init_taichi

__all__ = ["FusedAdam"]


@functools.lru_cache(maxsize=None)
def _kernel():
    import taichi as ti

    arr = ti.types.ndarray(dtype=ti.f32, ndim=1)

    @ti.kernel
    def step(p: arr, g: arr, m: arr, v: arr, lr: ti.f32, b1: ti.f32, b2: ti.f32, eps: ti.f32, wd: ti.f32,
             bc1: ti.f32, bc2_sqrt: ti.f32):
        for i in p:
            gi = g[i] + wd * p[i]
            mi = b1 * m[i] + (1.0 - b1) * gi
            vi = b2 * v[i] + (1.0 - b2) * gi * gi
            m[i] = mi
            v[i] = vi
            p[i] -= lr / bc1 * mi / (ti.sqrt(vi) / bc2_sqrt + eps)

    return step


class FusedAdam(torch.optim.Optimizer):
    """Adam with the semantics of ``torch.optim.Adam`` (no amsgrad), float32 CPU parameters.

    Args:
        params: parameters or parameter groups.
        lr, betas, eps, weight_decay: as in ``torch.optim.Adam``.
    """

    def __init__(self, params, lr: float = 1e-3, betas=(0.9, 0.999), eps: float = 1e-8, weight_decay: float = 0.0):
        if lr < 0 or eps < 0 or not (0 <= betas[0] < 1 and 0 <= betas[1] < 1) or weight_decay < 0:
            raise ValueError(f"invalid FusedAdam settings lr={lr} betas={betas} eps={eps} weight_decay={weight_decay}")
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, weight_decay=weight_decay))

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        init_taichi()
        kern = _kernel()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.dtype != torch.float32 or p.device.type != "cpu" or not p.is_contiguous():
                    raise ValueError("FusedAdam takes contiguous float32 CPU parameters")
                st = self.state[p]
                if not st:
                    st["step"] = torch.tensor(0.0)
                    st["exp_avg"] = torch.zeros_like(p)
                    st["exp_avg_sq"] = torch.zeros_like(p)
                st["step"] += 1
                k = float(st["step"])
                g = p.grad.contiguous()
                kern(p.view(-1), g.view(-1), st["exp_avg"].view(-1), st["exp_avg_sq"].view(-1), group["lr"], b1, b2,
                     group["eps"], group["weight_decay"], 1.0 - b1**k, math.sqrt(1.0 - b2**k))
        return loss
