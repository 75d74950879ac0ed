"""A truncated signed distance volume of the real depth frames, ray-cast at new poses.

Rendered views teach E-SCRNet through their scene coordinates, and U-NeRF's rendered depth has a
long tail (RedKitchen: median 2.4 cm, p95 39 cm; docs/RESULTS.md).  The real depth frames the
field was fitted to hold better geometry; fused into a TSDF (Curless & Levoy 1996; the
KinectFusion recipe: projective signed distance along the optical axis, truncated to ±``trunc``,
running weighted average) they give each rendered view a depth by ray casting, while U-NeRF gives
the colour and says, through its uncertainty, where that colour is to be trusted.

Conventions: poses camera-to-world 4×4, OpenCV camera axes (x right, y down, z forward), metres;
depth maps are z-depth (0 = invalid); pixel centres at ``(u + 0.5, v + 0.5)``.  The volume is a
dense grid of ``[X, Y, Z]`` voxels whose centres are ``origin + voxel · (i, j, k)``; values are the
signed distance divided by ``trunc`` in ``[-1, 1]`` (positive in front of the surface), with a
weight per voxel (0 = never observed).

Ray casting marches each pixel's ray in steps of ``trunc / 2`` and returns the first
front-to-back zero crossing (positive → negative) between two samples whose trilinear
neighbourhoods were all observed, refined by two secant steps; pixels with no crossing get depth
0.  Only PyTorch (CPU); a 125-frame RedKitchen volume at 2 cm fuses in seconds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import check_intrinsics, check_pose, pixel_rays

__all__ = ["TSDFVolume", "fuse_tsdf", "depth_agreement"]

log = logging.getLogger(__name__)

#: Most voxels a volume may have (a dense float32 grid plus its weights: 8 bytes a voxel).
MAX_VOXELS = 64_000_000


@dataclass
class TSDFVolume:
    """A fused TSDF. ``tsdf`` / ``weight``: [X, Y, Z] float32; ``origin`` [3]: centre of voxel (0, 0, 0)."""

    tsdf: torch.Tensor
    weight: torch.Tensor
    origin: np.ndarray
    voxel: float
    trunc: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.tsdf.shape)

    def integrate(self, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, max_depth: float = 0.0) -> None:
        """Fuse one depth map.

        Args:
            depth: [H, W] z-depth (m), 0 (or non-finite) = invalid.
            K: [3, 3] intrinsics of ``depth``.
            c2w: [4, 4] camera-to-world pose.
            max_depth: ignore depth beyond this (m); 0 = no limit.
        """
        K = check_intrinsics(K)
        c2w = check_pose(c2w)
        d = torch.from_numpy(np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0))
        if d.ndim != 2:
            raise ValueError(f"integrate: depth must be [H, W], got shape {tuple(d.shape)}")
        if max_depth > 0:
            d = torch.where(d <= max_depth, d, torch.zeros_like(d))
        H, W = d.shape
        w2c = np.linalg.inv(c2w)
        R = torch.from_numpy(w2c[:3, :3].astype(np.float32))
        t = torch.from_numpy(w2c[:3, 3].astype(np.float32))
        fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        X, Y, Z = self.shape
        tsdf, weight = self.tsdf.view(X, -1), self.weight.view(X, -1)
        # one x-slab at a time keeps the temporaries small
        jk = torch.stack(torch.meshgrid(torch.arange(Y), torch.arange(Z), indexing="ij"), -1).reshape(-1, 2)
        yz = torch.from_numpy(self.origin[1:].astype(np.float32)) + self.voxel * jk.float()
        for i in range(X):
            x = float(self.origin[0] + self.voxel * i)
            pc = yz[:, 0:1] * R[:, 1] + yz[:, 1:2] * R[:, 2] + (x * R[:, 0] + t)  # [YZ, 3] camera frame
            z = pc[:, 2]
            front = z > 1e-6
            if not bool(front.any()):
                continue
            zs = torch.where(front, z, torch.ones_like(z))
            u = torch.floor(fx * pc[:, 0] / zs + cx)
            v = torch.floor(fy * pc[:, 1] / zs + cy)
            inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            idx = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()
            dm = d.view(-1)[idx]
            sdf = dm - z
            upd = inside & (dm > 0) & (sdf >= -self.trunc)
            if not bool(upd.any()):
                continue
            val = torch.clamp(sdf / self.trunc, max=1.0)
            w_old = weight[i]
            w_new = w_old + upd.float()
            tsdf[i] = torch.where(upd, (tsdf[i] * w_old + val) / w_new.clamp(min=1.0), tsdf[i])
            weight[i] = w_new

    def _grid_volume(self) -> torch.Tensor:
        """[1, 2, Z, Y, X]: TSDF and observed (0/1) in grid_sample's layout (built once per ray cast)."""
        return torch.stack([self.tsdf, (self.weight > 0).float()]).permute(0, 3, 2, 1)[None].contiguous()

    def _sample(self, vol: torch.Tensor, pts_N3: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear TSDF and "all eight neighbours observed" (0/1, trilinearly mixed) at world points;
        ``vol`` from :meth:`_grid_volume`."""
        X, Y, Z = self.shape
        g = (pts_N3 - torch.from_numpy(self.origin.astype(np.float32))) / self.voxel  # voxel index coords
        size = torch.tensor([X - 1, Y - 1, Z - 1], dtype=torch.float32).clamp(min=1)
        grid = (2.0 * g / size - 1.0).view(1, 1, 1, -1, 3)
        # grid_sample reads the last grid dim as (x -> W, y -> H, z -> D): volume as [1, C, Z, Y, X]
        s = F.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        s = s.view(2, -1)
        return s[0], s[1]

    def raycast(self, K: np.ndarray, c2w: np.ndarray, H: int, W: int, *, near: float = 0.05,
                far: float = 0.0, chunk: int = 8192) -> np.ndarray:
        """Z-depth [H, W] float32 of the first surface each pixel's ray meets (0 = no surface).

        Args:
            K: [3, 3] intrinsics; c2w: [4, 4] camera-to-world; H, W: image size.
            near: start of the march along the ray (m).
            far: end of the march (m); 0 = the volume's diagonal.
            chunk: rays per batch (memory: ``chunk × steps × 3`` floats).
        """
        K = check_intrinsics(K)
        c2w = check_pose(c2w)
        origins, dirs, dz = pixel_rays(K, c2w, H, W)
        o = torch.from_numpy(np.asarray(origins, np.float32).reshape(-1, 3))
        dvec = torch.from_numpy(np.asarray(dirs, np.float32).reshape(-1, 3))
        ext = self.voxel * (np.asarray(self.shape) - 1)
        far = far if far > 0 else float(np.linalg.norm(ext)) + float(np.linalg.norm(
            np.asarray(c2w[:3, 3]) - (self.origin + ext / 2)))
        step = 0.5 * self.trunc
        ts = torch.arange(near, far + step, step, dtype=torch.float32)
        out = torch.zeros(o.shape[0])
        vol = self._grid_volume()
        for s in range(0, o.shape[0], chunk):
            oc, dc = o[s:s + chunk], dvec[s:s + chunk]
            n = oc.shape[0]
            f, obs = self._sample(vol, (oc[:, None, :] + dc[:, None, :] * ts[None, :, None]).reshape(-1, 3))
            f, ok = f.view(n, -1), obs.view(n, -1) > 0.999
            cross = ok[:, :-1] & ok[:, 1:] & (f[:, :-1] > 0) & (f[:, 1:] <= 0)
            hit = cross.any(1)
            if not bool(hit.any()):
                continue
            first = torch.argmax(cross.float(), 1)  # first crossing per ray
            rows = torch.nonzero(hit)[:, 0]
            i0 = first[rows]
            ta, tb = ts[i0], ts[i0 + 1]
            fa, fb = f[rows, i0], f[rows, i0 + 1]
            oh, dh = oc[rows], dc[rows]
            for _ in range(2):  # secant refinement inside the bracket
                tm = ta + (tb - ta) * fa / (fa - fb).clamp(min=1e-6)
                fm, _ = self._sample(vol, oh + dh * tm[:, None])
                pos = fm > 0
                ta, fa = torch.where(pos, tm, ta), torch.where(pos, fm, fa)
                tb, fb = torch.where(pos, tb, tm), torch.where(pos, fb, fm)
            t_hit = ta + (tb - ta) * fa / (fa - fb).clamp(min=1e-6)
            out[s + rows] = t_hit
        z = out.numpy().reshape(H, W) * np.asarray(dz, np.float32).reshape(H, W)
        return z.astype(np.float32)


def fuse_tsdf(frames, *, voxel: float = 0.0, trunc: float = 0.0, bounds=None, max_depth: float = 0.0,
              progress: bool = False) -> TSDFVolume:
    """Fuse the depth of ``frames`` (objects with ``depth`` [H, W] z-depth m, ``K``, ``c2w``).

    Args:
        voxel: voxel size (m); 0 = the longest side of ``bounds`` / 256, at least 1 cm.
        trunc: truncation distance (m); 0 = 4 voxels.
        bounds: ``(lo [3], hi [3])`` world box; ``None`` = :func:`fastunc.scene.scene_bounds` of the frames.
        max_depth: ignore depth beyond this (m); 0 = no limit.
        progress: show a progress bar.

    Raises:
        ValueError: no frames, a non-positive size, or a volume over :data:`MAX_VOXELS`.
    """
    from .progress import progress_bar
    from .scene import scene_bounds

    frames = list(frames)
    if not frames:
        raise ValueError("fuse_tsdf: no frames")
    lo, hi = (np.asarray(b, np.float64) for b in (bounds if bounds is not None else scene_bounds(frames)))
    if not np.all(hi > lo):
        raise ValueError(f"fuse_tsdf: empty bounds {lo.tolist()} .. {hi.tolist()}")
    if voxel < 0 or trunc < 0:
        raise ValueError(f"fuse_tsdf: voxel and trunc must be >= 0, got {voxel}, {trunc}")
    voxel = voxel or max(0.01, float((hi - lo).max()) / 256.0)
    trunc = trunc or 4.0 * voxel
    dims = np.maximum(np.ceil((hi - lo) / voxel).astype(int) + 1, 2)
    if int(np.prod(dims)) > MAX_VOXELS:
        raise ValueError(f"fuse_tsdf: {dims.tolist()} voxels of {voxel} m exceed {MAX_VOXELS}; use a larger voxel")
    vol = TSDFVolume(torch.ones(tuple(dims.tolist())), torch.zeros(tuple(dims.tolist())), lo.copy(), float(voxel),
                     float(trunc))
    it = progress_bar(frames, desc="tsdf fuse", unit="frame") if progress else frames
    for fr in it:
        vol.integrate(fr.depth, fr.K, fr.c2w, max_depth=max_depth)
    log.info("tsdf: %d frames into %s voxels of %.3f m (trunc %.3f m), %.1f %% observed", len(frames),
             dims.tolist(), voxel, trunc, 100.0 * float((vol.weight > 0).float().mean()))
    return vol


def depth_agreement(depth_a: np.ndarray, depth_b: np.ndarray, tol: float) -> np.ndarray:
    """[H, W] bool: both depths valid (> 0) and within ``tol`` metres of each other."""
    a, b = np.asarray(depth_a), np.asarray(depth_b)
    return (a > 0) & (b > 0) & (np.abs(a - b) <= tol)

