"""What a U-NeRF fit trains on: the training frames' pixels as ray batches (:class:`RayData`) and the
occupancy prior seeded from their depth (:func:`depth_points`, :func:`unseen_cells`). :mod:`fastunc.fit` runs the
loop; :mod:`fastunc.nerf_eval` scores held-out frames with the same rays.

Conventions: cameras are OpenCV (x right, y down, z forward), ``c2w`` camera-to-world, ``K`` pixel intrinsics with
pixel centres at ``u + 0.5``; depth is z-depth in metres (0 = invalid).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .kernels import OccupancyGrid
from .scene import Frame
from .unerf import camera_rays

__all__ = ["RayData", "depth_points", "unseen_cells"]


class RayData:
    """All training pixels, kept as images; rays are built per batch.

    Tensors: ``rgb`` [N, H, W, 3] uint8, ``depth`` [N, H, W] float32 z-depth (0 invalid),
    ``K`` [N, 3, 3], ``c2w`` [N, 4, 4] (float32).
    """

    def __init__(self, frames: list[Frame]):
        if not frames:
            raise ValueError("no training frames")
        hw = {f.hw for f in frames}
        if len(hw) != 1:
            raise ValueError(f"training frames differ in size: {sorted(hw)}")
        self.H, self.W = frames[0].hw
        self.rgb = torch.from_numpy(np.stack([f.rgb for f in frames]))
        self.depth = torch.from_numpy(np.stack([f.depth for f in frames]).astype(np.float32))
        self.K = torch.from_numpy(np.stack([f.K for f in frames])).float()
        self.c2w = torch.from_numpy(np.stack([f.c2w for f in frames])).float()
        self.names = [f.name for f in frames]

    @property
    def n_pixels(self) -> int:
        return self.rgb.shape[0] * self.H * self.W

    def batch(self, n: int, gen: torch.Generator):
        """Random rays: origins [n, 3], dirs [n, 3], rgb [n, 3] in [0, 1], guide t [n] (<= 0: none) and
        the index of each ray's frame [n] (int64)."""
        flat = torch.randint(0, self.n_pixels, (n,), generator=gen)
        img = flat // (self.H * self.W)
        pix = flat % (self.H * self.W)
        v, u = pix // self.W, pix % self.W
        o, d, dz = camera_rays(self.K[img], self.c2w[img], u, v)
        rgb = self.rgb[img, v, u].float() / 255.0
        z = self.depth[img, v, u]
        t_gt = torch.where(z > 0, z / dz, torch.full_like(z, -1.0))
        return o, d, rgb, t_gt, img


def depth_points(frames: list[Frame], max_per_frame: int = 40000) -> torch.Tensor:
    """[P, 3] world points back-projected from the frames' valid depth (subsampled)."""
    from .geometry import backproject

    pts = []
    for f in frames:
        p = backproject(f.depth, f.K, f.c2w)[f.valid]
        pts.append(p[:: max(1, math.ceil(len(p) / max_per_frame))])
    return torch.from_numpy(np.concatenate(pts).astype(np.float32))


def unseen_cells(frames: list[Frame], grid: OccupancyGrid, stride: int = 8, near: float = 0.05,
                 margin_cells: float = 2.0, dilate: int = 1, chunk: int = 1 << 21) -> torch.Tensor:
    """[res**3] bool: cells that invalid-depth pixels look at and no valid-depth ray saw empty.

    Depth sensors miss dark, shiny, distant and (after registration to a wider colour camera) border
    pixels; seeding the grid only from valid depth leaves what those pixels see unmarched, untrained
    and rendered as holes.  Every ``stride``-th pixel (in u and v) of each frame casts a ray from
    ``near``: a valid pixel's ray carves the cells in front of its surface (up to ``margin_cells``
    cells before it) as known free space; an invalid pixel's ray collects the cells it crosses until
    it enters a cell the grid already occupies (what lies behind is hidden) or leaves the box.  The
    collected cells are dilated by ``dilate`` cells (the rays are ``stride`` pixels apart); the
    result (collected minus carved, minus already occupied) is what :func:`fit` adds to the
    occupancy prior; the density refresh during training prunes what the field finds empty there.
    Samples are taken every half cell, so no crossed cell is skipped.
    """
    res = grid.resolution
    cell = float(grid.cell_size.min())
    step = 0.5 * cell
    lo, hi = grid.aabb[:3], grid.aabb[3:]
    occupied = grid.occupied.bool()
    unknown = torch.zeros(res ** 3, dtype=torch.bool)
    free = torch.zeros(res ** 3, dtype=torch.bool)
    for f in frames:
        H, W = f.hw
        v, u = torch.meshgrid(torch.arange(stride // 2, H, stride), torch.arange(stride // 2, W, stride),
                              indexing="ij")
        u, v = u.reshape(-1), v.reshape(-1)
        o, d, dz = camera_rays(torch.from_numpy(f.K).float(), torch.from_numpy(f.c2w).float(), u, v)
        z = torch.from_numpy(f.depth)[v, u]
        inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t_exit = torch.maximum((lo - o) * inv, (hi - o) * inv).amin(1)  # where the ray leaves the box
        t_end = torch.where(z > 0, z / dz - margin_cells * cell, t_exit)
        for mask, target in ((z <= 0, unknown), (z > 0, free)):
            oo, dd, te = o[mask], d[mask], t_end[mask]
            if not te.numel() or float(te.max()) <= near:
                continue
            n = int(math.ceil(float(te.max() - near) / step)) + 1
            t = near + step * torch.arange(n, dtype=torch.float32)
            per = max(1, chunk // n)
            for i in range(0, len(oo), per):
                pts = oo[i:i + per, None, :] + t[None, :, None] * dd[i:i + per, None, :]  # [r, n, 3]
                keep = (t[None, :] <= te[i:i + per, None]) & ((pts >= lo) & (pts < hi)).all(-1)
                idx = grid.cell_index(pts.reshape(-1, 3)).view(keep.shape)
                if target is unknown:  # stop at the first occupied cell: what lies behind is hidden
                    keep &= torch.cumsum((occupied[idx] & keep).int(), 1) == 0
                target[idx[keep]] = True
    return grid.dilate(unknown, dilate) & ~free & ~occupied
