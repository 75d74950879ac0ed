"""Volume compositing of packed samples with color and depth uncertainty (U-NeRF).

Per ray, samples ``i = 1..N`` in front-to-back order::

    alpha_i = 1 - exp(-sigma_i * delta_i)
    T_i     = prod_{j<i} (1 - alpha_j)            (transmittance before sample i)
    w_i     = T_i * alpha_i
    O   = sum w_i                                 opacity
    C   = sum w_i c_i                             color mean            [3]
    V_c = sum w_i^2 s_i                           color variance (isotropic over RGB)
    z   = sum w_i t_i                             depth (distance along the unit ray)
    V_z = sum w_i (t_i - z)^2                     depth variance
    D   = sum_i sum_j w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 delta_i
                                                  distortion (Mip-NeRF 360, in t-space metres)
    z_med = t_m, m the first sample with sum_{i<=m} w_i >= O / 2
                                                  median depth (not differentiable; 0 where O = 0)

The median depth is the median of the ray's normalised weight distribution: at a depth edge it
picks the foreground or the background surface where ``z`` averages them into a depth in between.

The distortion is computed in O(N) with the running sums ``W_<i = sum_{j<i} w_j``,
``S_<i = sum_{j<i} w_j t_j`` (samples are sorted by ``t``)::

    D = sum_i 2 w_i (t_i W_<i - S_<i) + 1/3 w_i^2 delta_i
    dD/dw_i = 2 (2 t_i W_<i - 2 S_<i + z - t_i O) + 2/3 w_i delta_i     (z = sum w t, O = sum w)

A ray stops at the first sample whose incoming transmittance ``T_i`` is below ``t_thresh``
(that sample and all later ones contribute nothing); forward and backward stop at the same
sample because the backward reuses the forward's per-ray sample count.

Backward (hand-written), with ``g_i = dL/dw_i`` taking all ``w`` as independent::

    g_i = <dL/dC, c_i> + 2 w_i s_i dL/dV_c + t_i dL/dz + dL/dO
          + dL/dV_z * [ (t_i - z)^2 - 2 t_i z (1 - O) ] + dL/dD * dD/dw_i
    dL/dsigma_k = delta_k * ( T_{k+1} g_k - sum_{i>k} w_i g_i )
    dL/dc_i = w_i dL/dC,        dL/ds_i = w_i^2 dL/dV_c

The suffix sum runs in a reverse loop (a "total minus prefix" form cancels badly in fp32). The
forward stores each used sample's ``T_i`` and ``w_i``; the backward reads them (``T_{k+1} =
T_k - w_k``) instead of re-evaluating ``exp``. The backward sweeps each ray twice: front to back
(``g_i``, and the colour and variance gradients), then back to front for the suffix sum over data
the first sweep left in cache -- a single reverse sweep over the packed arrays ran 2-3x slower at
2^20 samples (the reverse streams miss the prefetcher).

Why not Taichi autodiff: ``kernel.grad`` gives silently wrong gradients or crashes on CPU for
loops that carry a local across a dynamic inner loop (taichi issues #8356, #8027) -- exactly
the shape of this compositing loop -- so the backward kernel is written by hand and proven by
float64 gradient checks against finite differences and against :func:`composite_torch`.

Differentiable w.r.t. ``sigmas``, ``rgbs`` and ``svars``; ``t`` and ``deltas`` are constants.
"""


import functools  # no `from __future__ import annotations`: Taichi reads real annotations

import math
from typing import NamedTuple

import torch

from .runtime import check_backend, check_packed_info, check_tensor, init_taichi, kernel_device

__all__ = ["Composited", "composite", "composite_torch", "transmittance_cutoff"]

DEFAULT_T_THRESH = 1e-4


class Composited(NamedTuple):
    """Per-ray outputs of :func:`composite` (R rays; distances along the unit ray, metres)."""

    color: torch.Tensor  # [R, 3]
    color_var: torch.Tensor  # [R]
    depth: torch.Tensor  # [R] mean depth z = sum w t
    depth_var: torch.Tensor  # [R]
    opacity: torch.Tensor  # [R]
    distortion: torch.Tensor  # [R]
    depth_median: torch.Tensor  # [R] no gradient


def _check_inputs(sigmas, rgbs, svars, t, deltas, packed_info, t_thresh):
    check_tensor("sigmas", sigmas, dtype=(torch.float32, torch.float64), ndim=1)
    dtype, dev = sigmas.dtype, sigmas.device
    n = sigmas.shape[0]
    check_tensor("rgbs", rgbs, dtype=dtype, shape=(n, 3), device=dev)
    check_tensor("svars", svars, dtype=dtype, shape=(n,), device=dev)
    check_tensor("t", t, dtype=dtype, shape=(n,), device=dev)
    check_tensor("deltas", deltas, dtype=dtype, shape=(n,), device=dev)
    check_tensor("packed_info", packed_info, dtype=torch.int32, shape=(None, 2), device=dev)
    check_packed_info(packed_info, n)
    if not (0.0 <= float(t_thresh) < 1.0):
        raise ValueError(f"t_thresh must be in [0, 1), got {t_thresh}")


def composite(
    sigmas: torch.Tensor,  # [S]
    rgbs: torch.Tensor,  # [S, 3]
    svars: torch.Tensor,  # [S]
    t: torch.Tensor,  # [S]
    deltas: torch.Tensor,  # [S]
    packed_info: torch.Tensor,  # [R, 2] int32
    *,
    t_thresh: float = DEFAULT_T_THRESH,
    backend: str = "taichi",
) -> Composited:
    """Composite packed samples into per-ray color, color variance, depth, depth variance, opacity,
    distortion and median depth.

    Args:
        sigmas: [S] densities (>= 0), float32 or float64.
        rgbs: [S, 3] per-sample color means.
        svars: [S] per-sample color variances (>= 0).
        t: [S] sample distances along the unit ray direction (metres), increasing within a ray.
        deltas: [S] sample interval lengths.
        packed_info: [R, 2] int32 ``(start, count)`` of each ray's samples in the packed arrays.
        t_thresh: early-termination threshold on the transmittance.
        backend: ``"taichi"`` (hand-written Taichi kernels) or ``"torch"`` (:func:`composite_torch`).

    Returns:
        A :class:`Composited` (a named tuple): color [R, 3], color_var [R], depth [R], depth_var [R],
        opacity [R], distortion [R] (m; the Mip-NeRF 360 regulariser of the ray's weights, a loss term
        when wanted) and depth_median [R] (no gradient).

    Example:
        >>> info = torch.tensor([[0, 2]], dtype=torch.int32)
        >>> s = torch.tensor([1.0, 2.0]); t = torch.tensor([1.0, 1.5]); d = torch.full((2,), 0.5)
        >>> out = composite(s, torch.rand(2, 3), torch.full((2,), 0.01), t, d, info)
        >>> out.depth, out.depth_median  # or unpack: C, Vc, z, Vz, O, D, z_med = out
    """
    check_backend(backend)
    _check_inputs(sigmas, rgbs, svars, t, deltas, packed_info, t_thresh)
    if backend == "torch":
        return composite_torch(sigmas, rgbs, svars, t, deltas, packed_info, t_thresh=t_thresh)
    init_taichi()
    check_tensor("sigmas", sigmas, device=kernel_device())
    return Composited(*_Composite.apply(sigmas, rgbs, svars, t, deltas, packed_info, float(t_thresh)))


def composite_torch(
    sigmas: torch.Tensor,  # [S]
    rgbs: torch.Tensor,  # [S, 3]
    svars: torch.Tensor,  # [S]
    t: torch.Tensor,  # [S]
    deltas: torch.Tensor,  # [S]
    packed_info: torch.Tensor,  # [R, 2] int32
    *,
    t_thresh: float = DEFAULT_T_THRESH,
) -> Composited:
    """Pure-PyTorch twin of :func:`composite` (same signature and outputs; autograd backward).

    Works on a padded ``[R, max_count]`` copy of the samples: the transmittance is an exclusive
    running product of ``exp(-sigma * delta)`` (the kernel's multiply order), early termination
    uses the same threshold; the distortion uses the running-sum form (exclusive cumulative sums).
    Used as the test oracle and the ``backend="torch"`` fallback.
    """
    _check_inputs(sigmas, rgbs, svars, t, deltas, packed_info, t_thresh)
    dev, dt = sigmas.device, sigmas.dtype
    n_rays = packed_info.shape[0]
    starts = packed_info[:, 0].long()
    counts = packed_info[:, 1].long()
    width = int(counts.max()) if n_rays > 0 else 0
    k = torch.arange(width, device=dev)
    mask = k[None, :] < counts[:, None]  # [R, N]
    idx = torch.where(mask, starts[:, None] + k[None, :], torch.zeros_like(mask, dtype=torch.long))

    def pad(x):  # [S, ...] -> [R, N, ...], zeros outside each ray
        g = x[idx]
        m = mask.view(mask.shape + (1,) * (g.dim() - 2))
        return torch.where(m, g, torch.zeros_like(g))

    sig, rgb, sv, tt, dl = pad(sigmas), pad(rgbs), pad(svars), pad(t), pad(deltas)
    e = torch.exp(-sig * dl)
    ones = torch.ones((n_rays, 1), dtype=dt, device=dev)
    trans = torch.cumprod(torch.cat([ones, e[:, :-1]], dim=1), dim=1)  # T_i, exclusive
    # a ray stops at its first sample with T < t_thresh: T is non-increasing, so a mask suffices
    alive = mask & (trans >= t_thresh)
    w = torch.where(alive, trans * (1.0 - e), torch.zeros_like(e))
    opacity = w.sum(1)
    color = (w[..., None] * rgb).sum(1)
    color_var = (w * w * sv).sum(1)
    depth = (w * tt).sum(1)
    depth_var = (w * (tt - depth[:, None]) ** 2).sum(1)
    w_upto = torch.cumsum(w, 1)  # W_<=i
    w_before = w_upto - w  # W_<i
    s_before = torch.cumsum(w * tt, 1) - w * tt  # S_<i
    distortion = (2.0 * w * (tt * w_before - s_before) + w * w * dl / 3.0).sum(1)
    depth_median = torch.zeros_like(opacity.detach())
    if width:  # the first used sample whose cumulative weight reaches O / 2
        with torch.no_grad():
            reached = alive & (w_upto >= 0.5 * opacity[:, None]) & (opacity[:, None] > 0)
            m = reached.int().argmax(1)
            depth_median = torch.where(reached.any(1), tt.gather(1, m[:, None])[:, 0], depth_median)
    return Composited(color, color_var, depth, depth_var, opacity, distortion, depth_median)


# --------------------------------------------------------------------------------------------
# Taichi kernels (built per float type; f64 exists for gradient checks)


@functools.lru_cache(maxsize=None)
def _kernels(dtype: torch.dtype):
    import taichi as ti

    real = ti.f32 if dtype == torch.float32 else ti.f64
    arr1 = ti.types.ndarray(dtype=real, ndim=1)
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    iarr2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

    @ti.kernel
    def fwd(
        sigmas: arr1, rgbs: arr2, svars: arr1, t: arr1, deltas: arr1, packed_info: iarr2,
        t_thresh: real,
        color: arr2, scalars: arr2, tw: arr2, n_used: iarr1,
    ):
        # scalars: [6, R] rows color_var, depth, depth_var, opacity, distortion, median depth;
        # tw: [2, S] rows T_i, w_i
        for r in range(packed_info.shape[0]):
            start = packed_info[r, 0]
            count = packed_info[r, 1]
            T = ti.cast(1.0, real)
            o = ti.cast(0.0, real)
            cr = ti.cast(0.0, real)
            cg = ti.cast(0.0, real)
            cb = ti.cast(0.0, real)
            vc = ti.cast(0.0, real)
            z = ti.cast(0.0, real)
            used = 0
            for k in range(count):
                if T < t_thresh:
                    break
                i = start + k
                e = ti.exp(-sigmas[i] * deltas[i])
                w = T * (1.0 - e)
                tw[0, i] = T
                tw[1, i] = w
                o += w
                cr += w * rgbs[i, 0]
                cg += w * rgbs[i, 1]
                cb += w * rgbs[i, 2]
                vc += w * w * svars[i]
                z += w * t[i]
                T *= e
                used += 1
            vz = ti.cast(0.0, real)
            dist = ti.cast(0.0, real)
            wb = ti.cast(0.0, real)  # W_<i
            sb = ti.cast(0.0, real)  # S_<i
            zmed = ti.cast(0.0, real)
            found = 0
            for k in range(used):  # second pass (cache-hot): centred sum avoids E[t^2] - z^2 cancellation
                i = start + k
                w = tw[1, i]
                vz += w * (t[i] - z) * (t[i] - z)
                dist += 2.0 * w * (t[i] * wb - sb) + w * w * deltas[i] / 3.0
                wb += w
                sb += w * t[i]
                if found == 0 and o > 0.0 and wb >= 0.5 * o:
                    zmed = t[i]
                    found = 1
            color[r, 0] = cr
            color[r, 1] = cg
            color[r, 2] = cb
            scalars[0, r] = vc
            scalars[1, r] = z
            scalars[2, r] = vz
            scalars[3, r] = o
            scalars[4, r] = dist
            scalars[5, r] = zmed
            n_used[r] = used

    @ti.kernel
    def bwd(
        rgbs: arr2, svars: arr1, t: arr1, deltas: arr1, packed_info: iarr2,
        scalars: arr2, tw: arr2, n_used: iarr1, g_color: arr2, g_scalars: arr2,
        v_sigmas: arr1, v_rgbs: arr2, v_svars: arr1,
    ):
        # g_scalars: [5, R] rows dL/dV_c, dL/dz, dL/dV_z, dL/dO, dL/dD (the layout of the forward's scalars)
        for r in range(packed_info.shape[0]):
            start = packed_info[r, 0]
            count = packed_info[r, 1]
            used = n_used[r]
            z = scalars[1, r]
            o = scalars[3, r]
            gcr = g_color[r, 0]
            gcg = g_color[r, 1]
            gcb = g_color[r, 2]
            gvc = g_scalars[0, r]
            gz = g_scalars[1, r]
            gvz = g_scalars[2, r]
            go = g_scalars[3, r]
            gd = g_scalars[4, r]
            wb = ti.cast(0.0, real)  # W_<i
            sb = ti.cast(0.0, real)  # S_<i
            # sweep 1, front to back (streams the inputs): g_i (kept in v_sigmas), dL/dc, dL/ds
            for k in range(used):
                i = start + k
                w = tw[1, i]
                ti_ = t[i]
                v_sigmas[i] = (
                    gcr * rgbs[i, 0] + gcg * rgbs[i, 1] + gcb * rgbs[i, 2]
                    + 2.0 * w * svars[i] * gvc
                    + ti_ * gz
                    + go
                    + gvz * ((ti_ - z) * (ti_ - z) - 2.0 * ti_ * z * (1.0 - o))
                    + gd * (2.0 * (2.0 * (ti_ * wb - sb) + z - ti_ * o) + 2.0 * w * deltas[i] / 3.0)  # 2/3 as one literal would be f32
                )
                wb += w
                sb += w * ti_
                v_rgbs[i, 0] = w * gcr
                v_rgbs[i, 1] = w * gcg
                v_rgbs[i, 2] = w * gcb
                v_svars[i] = w * w * gvc
            # sweep 2, back to front over what sweep 1 left in cache: the suffix sum
            suffix = ti.cast(0.0, real)  # sum_{i>k} w_i g_i
            for kk in range(used):
                i = start + used - 1 - kk
                T = tw[0, i]
                w = tw[1, i]
                g = v_sigmas[i]
                v_sigmas[i] = deltas[i] * ((T - w) * g - suffix)  # T_{k+1} = T_k (1 - alpha_k) = T_k - w_k
                suffix += w * g
            for k in range(used, count):  # terminated samples: zero gradient
                i = start + k
                v_sigmas[i] = 0.0
                v_rgbs[i, 0] = 0.0
                v_rgbs[i, 1] = 0.0
                v_rgbs[i, 2] = 0.0
                v_svars[i] = 0.0

    return fwd, bwd


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigmas, rgbs, svars, t, deltas, packed_info, t_thresh):
        fwd, _ = _kernels(sigmas.dtype)
        n_rays = packed_info.shape[0]
        kw = dict(dtype=sigmas.dtype, device=sigmas.device)
        color = torch.zeros((n_rays, 3), **kw)
        scalars = torch.zeros((6, n_rays), **kw)  # color_var, depth, depth_var, opacity, distortion, median: rows
        tw = torch.empty((2, sigmas.shape[0]), **kw)  # T_i, w_i; only the used samples are written and read
        n_used = torch.zeros(n_rays, dtype=torch.int32, device=sigmas.device)
        c, v = rgbs.detach(), svars.detach()
        if n_rays > 0:
            fwd(sigmas.detach(), c, v, t, deltas, packed_info, t_thresh, color, scalars, tw, n_used)
        ctx.save_for_backward(c, v, t, deltas, packed_info, scalars, tw, n_used)
        color_var, depth, depth_var, opacity, distortion, depth_median = scalars
        ctx.mark_non_differentiable(depth_median)
        return color, color_var, depth, depth_var, opacity, distortion, depth_median

    @staticmethod
    def backward(ctx, g_color, g_color_var, g_depth, g_depth_var, g_opacity, g_distortion, g_median):
        c, v, t, deltas, packed_info, scalars, tw, n_used = ctx.saved_tensors
        _, bwd = _kernels(c.dtype)
        n_rays = packed_info.shape[0]
        g_color = c.new_zeros((n_rays, 3)) if g_color is None else g_color.contiguous()
        g_scalars = torch.stack([c.new_zeros(n_rays) if gi is None else gi
                                 for gi in (g_color_var, g_depth, g_depth_var, g_opacity, g_distortion)])  # [5, R]
        # fresh gradient buffers every call (never a parameter's own .grad). The kernel writes every
        # sample of every ray, so when the rays tile the packed arrays (what the marcher emits) the
        # buffers need no zero fill; otherwise samples outside every ray must read zero.
        alloc = torch.empty_like if _tiles(packed_info, deltas.shape[0]) else torch.zeros_like
        v_sigmas = alloc(deltas)
        v_rgbs = alloc(c)
        v_svars = alloc(v)
        if n_rays > 0:
            bwd(c, v, t, deltas, packed_info, scalars, tw, n_used, g_color, g_scalars, v_sigmas, v_rgbs, v_svars)
        return v_sigmas, v_rgbs, v_svars, None, None, None, None


def _tiles(packed_info: torch.Tensor, n_samples: int) -> bool:
    """True when the rays' sample ranges cover ``[0, n_samples)`` back to back, in ray order."""
    count = packed_info[:, 1].long()
    if int(count.sum()) != n_samples:
        return False
    return bool((packed_info[:, 0].long() == torch.cumsum(count, 0) - count).all())


@torch.no_grad()
def transmittance_cutoff(
    sigmas: torch.Tensor,  # [S]
    deltas: torch.Tensor,  # [S]
    packed_info: torch.Tensor,  # [R, 2] int32
    *,
    t_thresh: float = DEFAULT_T_THRESH,
) -> torch.Tensor:
    """[R] number of leading samples of each ray whose incoming transmittance is >= ``t_thresh``:
    the samples :func:`composite` would use (in float64, so a sample right at the threshold may
    differ from the float32 kernel's choice; its weight is below ``t_thresh``). Not differentiable.
    Use it to drop the samples behind a ray's termination before evaluating colour."""
    check_tensor("sigmas", sigmas, dtype=(torch.float32, torch.float64), ndim=1)
    check_tensor("deltas", deltas, dtype=sigmas.dtype, shape=sigmas.shape)
    check_tensor("packed_info", packed_info, dtype=torch.int32, shape=(None, 2))
    check_packed_info(packed_info, sigmas.shape[0])
    info = packed_info.long()
    n = sigmas.shape[0]
    if n == 0:
        return torch.zeros(info.shape[0], dtype=torch.int64)
    tau = sigmas.double() * deltas.double()
    cum = torch.cumsum(tau, 0)
    excl = cum - tau  # sum over all earlier packed samples
    ray = torch.repeat_interleave(torch.arange(info.shape[0]), info[:, 1])
    starts = info[:, 0]
    # samples are packed ray after ray: subtract each ray's base at its start
    base = torch.where(info[:, 1] > 0, excl[starts.clamp(max=n - 1)], torch.zeros_like(starts, dtype=excl.dtype))
    max_tau = -math.log(max(t_thresh, 1e-300))
    alive = (excl[_packed_positions(info)] - base[ray]) <= max_tau
    return torch.zeros(info.shape[0], dtype=torch.int64).index_add_(0, ray, alive.long())


def _packed_positions(info: torch.Tensor) -> torch.Tensor:
    """Packed index of every sample that belongs to a ray, ray after ray, in order."""
    counts = info[:, 1]
    total = int(counts.sum())
    first = torch.repeat_interleave(info[:, 0] - (torch.cumsum(counts, 0) - counts), counts)
    return first + torch.arange(total)
