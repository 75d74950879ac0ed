"""Occupancy grid and ray marching that emits packed samples.

The grid is dense over the scene AABB: ``res**3`` cells, flat index ``ix + iy*res + iz*res*res``,
a float density per cell and a uint8 ``occupied`` bitfield (1 = march here). Updating and
thresholding the grid are cheap elementwise tensor ops done in torch; the marcher is Taichi.

Marching one ray (``t`` is distance along the unit direction)::

    [t_lo, t_hi] = [near, far] clipped to the AABB;  t = t_lo + jitter * step
    while t < t_hi and n < max_samples:
        dt = guide_step if t is inside the depth-guide interval else step
        if the cell containing o + t d is occupied:  emit (t, dt, o + t d, d);  t += dt
            (a coarse step that would cross into the guide interval stops at its start)
        else:  t = where the ray leaves that cell  (empty space is skipped cell by cell)

Depth-guided sampling: with ``guide_t`` (per-ray distance along the ray of a measured depth,
``<= 0`` for none) and ``guide_std``, the interval ``guide_t +- guide_k * guide_std`` is marched with
the finer ``guide_step``, concentrating samples around the surface as in the paper.

A sample therefore lies in an occupied cell, inside the AABB and in ``[near, far)``; no
occupied stretch of a ray longer than one step is skipped. Nothing here is differentiable.
"""

import functools  # no `from __future__ import annotations`: Taichi reads real annotations
from dataclasses import dataclass
from typing import Callable

import torch

from .runtime import check_backend, check_tensor, init_taichi, kernel_device

__all__ = ["OccupancyGrid", "PackedSamples", "march_rays", "march_rays_torch", "truncate_samples"]


@dataclass
class PackedSamples:
    """Samples of R rays packed ray after ray (nerfacc vocabulary)."""

    packed_info: torch.Tensor  # [R, 2] int32 (start, count)
    ray_indices: torch.Tensor  # [S] int32
    t: torch.Tensor  # [S] distance along the unit ray direction
    deltas: torch.Tensor  # [S] interval length
    positions: torch.Tensor  # [S, 3] world positions o + t d
    dirs: torch.Tensor  # [S, 3] unit directions

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])


class OccupancyGrid:
    """Dense density/bitfield grid over an AABB.

    Args:
        aabb: [6] ``(xmin, ymin, zmin, xmax, ymax, zmax)`` world box (metres).
        resolution: cells per axis.
    """

    def __init__(self, aabb: torch.Tensor, resolution: int = 128):
        aabb = torch.as_tensor(aabb, dtype=torch.float32).flatten().contiguous()
        if aabb.shape != (6,) or not bool((aabb[3:] > aabb[:3]).all()) or not bool(torch.isfinite(aabb).all()):
            raise ValueError(f"aabb must be 6 finite numbers (min xyz, max xyz) with max > min, got {aabb.tolist()}")
        if not isinstance(resolution, int) or not (2 <= resolution <= 1024):
            raise ValueError(f"resolution must be an integer in [2, 1024], got {resolution!r}")
        self.aabb = aabb
        self.resolution = resolution
        n = resolution**3
        self.density = torch.zeros(n, dtype=torch.float32)
        self.occupied = torch.zeros(n, dtype=torch.uint8)

    @property
    def cell_size(self) -> torch.Tensor:
        """[3] cell edge lengths (metres)."""
        return (self.aabb[3:] - self.aabb[:3]) / self.resolution

    def cell_index(self, points: torch.Tensor) -> torch.Tensor:
        """[P] flat cell index of world points [P, 3] (clamped to the grid)."""
        ijk = torch.floor((points - self.aabb[:3]) / self.cell_size).long().clamp(0, self.resolution - 1)
        r = self.resolution
        return ijk[:, 0] + ijk[:, 1] * r + ijk[:, 2] * r * r

    def cell_centers(self, jitter: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
        """[res**3, 3] world positions of cell centres (or uniform points in each cell)."""
        r = self.resolution
        ar = torch.arange(r, dtype=torch.float32)
        iz, iy, ix = torch.meshgrid(ar, ar, ar, indexing="ij")
        ijk = torch.stack([ix, iy, iz], -1).reshape(-1, 3)
        off = torch.rand(ijk.shape, generator=generator) if jitter else torch.full_like(ijk, 0.5)
        return self.aabb[:3] + (ijk + off) * self.cell_size

    def mark_points(self, points: torch.Tensor, value: float = 1e3, dilate: int = 0) -> None:
        """Raise the density of the cells holding ``points`` [P, 3] (outside the box ignored) to
        ``value``, optionally dilated by ``dilate`` cells, and re-threshold at 0.5 * value."""
        if points.numel() == 0:
            return
        inside = ((points >= self.aabb[:3]) & (points < self.aabb[3:])).all(1)
        hit = torch.zeros(self.density.shape, dtype=torch.bool)
        hit[self.cell_index(points[inside])] = True
        self.mark_cells(self.dilate(hit, dilate), value)

    def dilate(self, cells: torch.Tensor, k: int) -> torch.Tensor:
        """[res**3] bool ``cells`` grown by ``k`` cells along every axis (a (2k+1)^3 box); ``k <= 0``: as is."""
        if k <= 0:
            return cells
        r = self.resolution
        g = torch.nn.functional.max_pool3d(cells.view(1, 1, r, r, r).float(), 2 * k + 1, stride=1, padding=k)
        return g.view(-1) > 0

    def mark_cells(self, cells: torch.Tensor, value: float = 1e3) -> None:
        """Raise the density of the cells where ``cells`` [res**3] (bool) is set to ``value``; occupy them."""
        if cells.shape != self.density.shape or cells.dtype != torch.bool:
            raise ValueError(f"cells: expected a bool tensor of shape {tuple(self.density.shape)}, got "
                             f"{cells.dtype} {tuple(cells.shape)}")
        self.density[cells] = torch.maximum(self.density[cells], torch.tensor(value))
        self.occupied |= cells.to(torch.uint8)

    def update(
        self,
        density_fn: Callable[[torch.Tensor], torch.Tensor],
        *,
        decay: float = 0.95,
        threshold: float = 0.01,
        chunk: int = 1 << 18,
        generator: torch.Generator | None = None,
    ) -> float:
        """EMA update: ``density = max(decay * density, density_fn(jittered cell points))``, then
        :meth:`threshold`. ``density_fn`` maps [P, 3] world points to [P] densities (no grad).
        Returns the occupied fraction."""
        pts = self.cell_centers(jitter=True, generator=generator)
        new = torch.empty_like(self.density)
        with torch.no_grad():
            for s in range(0, pts.shape[0], chunk):
                new[s : s + chunk] = density_fn(pts[s : s + chunk]).float().reshape(-1)
        self.density = torch.maximum(self.density * decay, new)
        return self.threshold(threshold)

    def threshold(self, threshold: float) -> float:
        """Set ``occupied = density > threshold``; return the occupied fraction."""
        self.occupied = (self.density > threshold).to(torch.uint8)
        return self.occupied_fraction

    @property
    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())

    def state_dict(self) -> dict:
        return {"aabb": self.aabb.clone(), "resolution": self.resolution,
                "density": self.density.clone(), "occupied": self.occupied.clone()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "OccupancyGrid":
        g = cls(state["aabb"], int(state["resolution"]))
        g.density = state["density"].clone().float()
        g.occupied = state["occupied"].clone().to(torch.uint8)
        return g


def _prepare(origins, dirs, grid, near, far, step, max_samples, jitter, guide_t, guide_std, guide_k, guide_step):
    """Validate march arguments and expand per-ray scalars to [R] float32 tensors."""
    check_tensor("origins", origins, dtype=torch.float32, shape=(None, 3))
    n = origins.shape[0]
    check_tensor("dirs", dirs, dtype=torch.float32, shape=(n, 3), device=origins.device)
    if not isinstance(grid, OccupancyGrid):
        raise ValueError(f"grid must be an OccupancyGrid, got {type(grid).__name__}")
    if not (isinstance(step, (int, float)) and step > 0):
        raise ValueError(f"step must be a positive number, got {step!r}")
    if not (isinstance(max_samples, int) and max_samples >= 1):
        raise ValueError(f"max_samples must be a positive integer, got {max_samples!r}")

    def per_ray(name, v, default):
        if v is None:
            v = default
        if isinstance(v, (int, float)):
            return torch.full((n,), float(v), dtype=torch.float32, device=origins.device)
        return check_tensor(name, v, dtype=torch.float32, shape=(n,), device=origins.device)

    near_t = per_ray("near", near, 0.0)
    far_t = per_ray("far", far, 1e10)
    jit = per_ray("jitter", jitter, 0.0)
    if jitter is not None and not isinstance(jitter, (int, float)) and n and bool(((jit < 0) | (jit >= 1)).any()):
        raise ValueError("jitter must lie in [0, 1)")
    gt = per_ray("guide_t", guide_t, -1.0)
    gs = per_ray("guide_std", guide_std, 0.0)
    if guide_t is not None and guide_step is None:
        raise ValueError("guide_step is required with guide_t")
    gstep = float(guide_step) if guide_step is not None else float(step)
    if not gstep > 0:
        raise ValueError(f"guide_step must be positive, got {guide_step!r}")
    return near_t, far_t, jit, gt, gs, float(guide_k), gstep


def march_rays(
    origins: torch.Tensor,  # [R, 3]
    dirs: torch.Tensor,  # [R, 3] unit
    grid: OccupancyGrid,
    *,
    near: float | torch.Tensor = 0.0,  # scalar or [R]
    far: float | torch.Tensor = 1e10,  # scalar or [R]
    step: float,
    max_samples: int = 1024,
    jitter: torch.Tensor | None = None,  # [R] in [0, 1)
    guide_t: torch.Tensor | None = None,  # [R] distance along the ray of a measured depth, <= 0: none
    guide_std: float | torch.Tensor = 0.0,  # scalar or [R]
    guide_k: float = 2.0,
    guide_step: float | None = None,
    backend: str = "taichi",
) -> PackedSamples:
    """March rays through the occupancy grid, skipping empty cells, and pack the samples.

    Args:
        origins: [R, 3] float32 ray origins (world, metres).
        dirs: [R, 3] float32 unit directions.
        grid: the occupancy grid (its AABB bounds the march).
        near, far: per-ray (or scalar) limits on ``t``.
        step: marching step (metres) outside the guide interval.
        max_samples: cap on samples per ray.
        jitter: [R] per-ray offset of the first sample, in steps (for training); None: 0.
        guide_t, guide_std, guide_k, guide_step: depth-guided sampling (see module docstring).
        backend: ``"taichi"`` or ``"torch"`` (:func:`march_rays_torch`).

    Returns:
        :class:`PackedSamples` (start/count per ray; t, delta, position, direction per sample).
    """
    check_backend(backend)
    if backend == "torch":
        return march_rays_torch(origins, dirs, grid, near=near, far=far, step=step, max_samples=max_samples,
                                jitter=jitter, guide_t=guide_t, guide_std=guide_std, guide_k=guide_k,
                                guide_step=guide_step)
    near_t, far_t, jit, gt, gs, gk, gstep = _prepare(origins, dirs, grid, near, far, step, max_samples, jitter,
                                                     guide_t, guide_std, guide_k, guide_step)
    init_taichi()
    check_tensor("origins", origins, device=kernel_device())
    count_k, write_k = _kernels()
    n = origins.shape[0]
    dev = origins.device
    occ = grid.occupied.to(dev)
    aabb = grid.aabb.to(dev)
    counts = torch.zeros(n, dtype=torch.int32, device=dev)
    args = (origins, dirs, near_t, far_t, jit, gt, gs, aabb, occ, grid.resolution, float(step), max_samples, gk, gstep)
    if n:
        count_k(*args, counts)
    starts = (torch.cumsum(counts, 0, dtype=torch.int64) - counts).to(torch.int32)
    total = int(counts.sum()) if n else 0
    packed_info = torch.stack([starts, counts], 1).contiguous()
    t = torch.zeros(total, dtype=torch.float32, device=dev)
    deltas = torch.zeros_like(t)
    ray_indices = torch.zeros(total, dtype=torch.int32, device=dev)
    positions = torch.zeros((total, 3), dtype=torch.float32, device=dev)
    if total:
        write_k(*args, packed_info, ray_indices, t, deltas, positions)
    return PackedSamples(packed_info, ray_indices, t, deltas, positions, dirs[ray_indices.long()].contiguous())


@functools.lru_cache(maxsize=None)
def _kernels():
    import taichi as ti

    f1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
    f2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
    i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    u1 = ti.types.ndarray(dtype=ti.u8, ndim=1)

    @ti.func
    def march_one(r: ti.i32, origins: ti.template(), dirs: ti.template(), near: ti.template(),
                  far: ti.template(), jitter: ti.template(), guide_t: ti.template(), guide_std: ti.template(),
                  aabb: ti.template(), occ: ti.template(), res: ti.i32, step: ti.f32, max_samples: ti.i32,
                  guide_k: ti.f32, guide_step: ti.f32, packed_info: ti.template(), ray_indices: ti.template(),
                  t_out: ti.template(), d_out: ti.template(), x_out: ti.template(),
                  write: ti.template()) -> ti.i32:
        o = ti.Vector([origins[r, 0], origins[r, 1], origins[r, 2]])
        d = ti.Vector([dirs[r, 0], dirs[r, 1], dirs[r, 2]])
        lo = ti.Vector([aabb[0], aabb[1], aabb[2]])
        hi = ti.Vector([aabb[3], aabb[4], aabb[5]])
        cell = (hi - lo) / res
        inv = ti.Vector([0.0, 0.0, 0.0])
        t0 = near[r]
        t1 = far[r]
        for a in ti.static(range(3)):
            da = d[a]
            if ti.abs(da) < 1e-9:
                da = 1e-9 if da >= 0 else -1e-9
            inv[a] = 1.0 / da
            ta = (lo[a] - o[a]) * inv[a]
            tb = (hi[a] - o[a]) * inv[a]
            t0 = ti.max(t0, ti.min(ta, tb))
            t1 = ti.min(t1, ti.max(ta, tb))
        g_lo = 1e30
        g_hi = -1e30
        if guide_t[r] > 0:
            g_lo = guide_t[r] - guide_k * guide_std[r]
            g_hi = guide_t[r] + guide_k * guide_std[r]
        start = 0
        cap = max_samples
        if ti.static(write):
            start = packed_info[r, 0]
            cap = packed_info[r, 1]  # never write past the slots the count pass reserved
        n = 0
        t = t0 + jitter[r] * step
        eps = 1e-3 * ti.min(cell[0], ti.min(cell[1], cell[2]))
        while t < t1 and n < cap:
            x = o + t * d
            ijk = ti.Vector([0, 0, 0])
            for a in ti.static(range(3)):
                ijk[a] = ti.min(ti.max(ti.cast(ti.floor((x[a] - lo[a]) / cell[a]), ti.i32), 0), res - 1)
            if occ[ijk[0] + ijk[1] * res + ijk[2] * res * res] != 0:
                dt = step
                if t >= g_lo and t < g_hi:
                    dt = guide_step
                if ti.static(write):
                    ray_indices[start + n] = r
                    t_out[start + n] = t
                    d_out[start + n] = dt
                    for a in ti.static(range(3)):
                        x_out[start + n, a] = x[a]
                n += 1
                t_next = t + dt
                if t < g_lo and t_next > g_lo:
                    t_next = g_lo
                t = t_next
            else:
                t_exit = 1e30
                for a in ti.static(range(3)):
                    bound = lo[a] + (ijk[a] + (1 if d[a] >= 0 else 0)) * cell[a]
                    t_exit = ti.min(t_exit, (bound - o[a]) * inv[a])
                t = ti.max(t_exit, t) + eps
        return n

    @ti.kernel
    def count(origins: f2, dirs: f2, near: f1, far: f1, jitter: f1, guide_t: f1, guide_std: f1, aabb: f1,
              occ: u1, res: ti.i32, step: ti.f32, max_samples: ti.i32, guide_k: ti.f32, guide_step: ti.f32,
              counts: i1):
        for r in range(origins.shape[0]):
            counts[r] = march_one(r, origins, dirs, near, far, jitter, guide_t, guide_std, aabb, occ, res, step,
                                  max_samples, guide_k, guide_step, counts, counts, near, near, near, False)

    @ti.kernel
    def write(origins: f2, dirs: f2, near: f1, far: f1, jitter: f1, guide_t: f1, guide_std: f1, aabb: f1,
              occ: u1, res: ti.i32, step: ti.f32, max_samples: ti.i32, guide_k: ti.f32, guide_step: ti.f32,
              packed_info: i2, ray_indices: i1, t_out: f1, d_out: f1, x_out: f2):
        for r in range(origins.shape[0]):
            # the count pass and this pass compile separately; should rounding ever differ, a ray keeps
            # the samples written (slots left over stay zero and belong to no ray's range)
            packed_info[r, 1] = march_one(r, origins, dirs, near, far, jitter, guide_t, guide_std, aabb, occ, res,
                                          step, max_samples, guide_k, guide_step, packed_info, ray_indices, t_out,
                                          d_out, x_out, True)

    return count, write


def safe_reciprocal(dirs: torch.Tensor) -> torch.Tensor:
    """``1 / dirs`` with components under 1e-9 in magnitude taken as ±1e-9 (their sign kept): the
    slab test's inverse direction for rays parallel to a box face."""
    d = dirs.clone()
    tiny = d.abs() < 1e-9
    d[tiny] = torch.where(d[tiny] >= 0, torch.tensor(1e-9), torch.tensor(-1e-9))
    return 1.0 / d


def march_rays_torch(
    origins: torch.Tensor,  # [R, 3]
    dirs: torch.Tensor,  # [R, 3]
    grid: OccupancyGrid,
    *,
    near: float | torch.Tensor = 0.0,
    far: float | torch.Tensor = 1e10,
    step: float,
    max_samples: int = 1024,
    jitter: torch.Tensor | None = None,
    guide_t: torch.Tensor | None = None,
    guide_std: float | torch.Tensor = 0.0,
    guide_k: float = 2.0,
    guide_step: float | None = None,
) -> PackedSamples:
    """Pure-PyTorch twin of :func:`march_rays`: the same per-ray state machine, advanced for all
    live rays at once (one iteration per emitted sample or skipped cell)."""
    near_t, far_t, jit, gt, gs, gk, gstep = _prepare(origins, dirs, grid, near, far, step, max_samples, jitter,
                                                     guide_t, guide_std, guide_k, guide_step)
    n = origins.shape[0]
    dev = origins.device
    lo, hi = grid.aabb[:3].to(dev), grid.aabb[3:].to(dev)
    res = grid.resolution
    cell = (hi - lo) / res
    occ = grid.occupied.to(dev)
    inv = safe_reciprocal(dirs)
    ta = (lo - origins) * inv
    tb = (hi - origins) * inv
    t0 = torch.maximum(near_t, torch.minimum(ta, tb).max(1).values)
    t1 = torch.minimum(far_t, torch.maximum(ta, tb).min(1).values)
    has_g = gt > 0
    g_lo = torch.where(has_g, gt - gk * gs, torch.full_like(gt, 1e30))
    g_hi = torch.where(has_g, gt + gk * gs, torch.full_like(gt, -1e30))
    eps = 1e-3 * float(cell.min())
    t = t0 + jit * step
    cnt = torch.zeros(n, dtype=torch.int64, device=dev)
    rec_r, rec_t, rec_d, rec_n = [], [], [], []
    live = torch.nonzero((t < t1) & (cnt < max_samples)).squeeze(1)
    while live.numel():
        tl = t[live]
        x = origins[live] + tl[:, None] * dirs[live]
        ijk = torch.floor((x - lo) / cell).to(torch.int64).clamp(0, res - 1)
        o = occ[ijk[:, 0] + ijk[:, 1] * res + ijk[:, 2] * res * res] != 0
        in_g = (tl >= g_lo[live]) & (tl < g_hi[live])
        dt = torch.where(in_g, torch.full_like(tl, gstep), torch.full_like(tl, float(step)))
        rec_r.append(live[o]); rec_t.append(tl[o]); rec_d.append(dt[o]); rec_n.append(cnt[live[o]])
        t_next = tl + dt
        cross = (tl < g_lo[live]) & (t_next > g_lo[live])
        t_next = torch.where(cross, g_lo[live], t_next)
        bound = lo + (ijk + (dirs[live] >= 0).long()) * cell
        t_exit = ((bound - origins[live]) * inv[live]).min(1).values
        t_skip = torch.maximum(t_exit, tl) + eps
        t[live] = torch.where(o, t_next, t_skip)
        cnt[live] += o.long()
        live = live[(t[live] < t1[live]) & (cnt[live] < max_samples)]
    if rec_r:
        rr, tt, dd, nn = (torch.cat(v) for v in (rec_r, rec_t, rec_d, rec_n))
        order = torch.argsort(rr * (max_samples + 1) + nn)
        rr, tt, dd = rr[order], tt[order], dd[order]
    else:
        rr = torch.zeros(0, dtype=torch.int64, device=dev)
        tt = dd = torch.zeros(0, dtype=torch.float32, device=dev)
    counts = cnt.to(torch.int32)
    starts = (torch.cumsum(cnt, 0) - cnt).to(torch.int32)
    packed_info = torch.stack([starts, counts], 1).contiguous()
    positions = origins[rr] + tt[:, None] * dirs[rr]
    return PackedSamples(packed_info, rr.to(torch.int32), tt.contiguous(), dd.contiguous(), positions,
                         dirs[rr].contiguous())


def truncate_samples(samples: PackedSamples, keep: torch.Tensor, return_mask: bool = False):
    """Keep the first ``keep[r]`` samples of every ray r (clamped to its count) and repack.

    Args:
        samples: packed samples of R rays.
        keep: [R] integer counts.
        return_mask: also return the [S] bool mask of kept input samples.

    Returns:
        the repacked :class:`PackedSamples` (and the mask).
    """
    info = samples.packed_info.long()
    n_rays = info.shape[0]
    check_tensor("keep", keep, shape=(n_rays,))
    if samples.n_samples == 0:
        return (samples, torch.zeros(0, dtype=torch.bool)) if return_mask else samples
    count = torch.minimum(info[:, 1], keep.long().clamp(min=0))
    r = samples.ray_indices.long()
    local = torch.arange(samples.n_samples, device=r.device) - info[r, 0]
    mask = local < count[r]
    starts = torch.cumsum(count, 0) - count
    packed_info = torch.stack([starts, count], 1).to(torch.int32).contiguous()
    out = PackedSamples(packed_info, samples.ray_indices[mask].contiguous(), samples.t[mask].contiguous(),
                        samples.deltas[mask].contiguous(), samples.positions[mask].contiguous(),
                        samples.dirs[mask].contiguous())
    return (out, mask) if return_mask else out
