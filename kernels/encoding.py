"""Multiresolution hash encoding (Mueller et al. 2022), forward and hand-written backward.

Level ``l`` has resolution ``N_l = floor(N_min * b**l)`` with growth ``b = exp((ln N_max - ln N_min)
/ (L - 1))`` and ``N_l + 1`` grid vertices per axis. A level whose ``(N_l + 1)**3`` vertices fit in
its table is indexed densely (``x + y (N_l+1) + z (N_l+1)**2``); other levels use the XOR-prime
spatial hash ``(x * 1) ^ (y * 2654435761) ^ (z * 805459861) mod 2**T`` in uint32 arithmetic. All
levels share one parameter table ``[sum_l size_l, F]`` with per-level row offsets.

Positions are world coordinates; they are mapped to ``[0, 1]^3`` by the scene AABB and clamped
to it (points outside the box take the features of the nearest boundary point). Features of a
point are the trilinear interpolation of its cell's 8 vertex features, level after level:
output column ``l * F + f``.

Differentiable w.r.t. the table and, when ``x.requires_grad`` (camera refinement: samples moved by
a differentiable pose correction), w.r.t. the positions: the gradient of the trilinear weights
inside each cell, zero where a point is clamped to the box (a separate point-parallel kernel, run
only when asked for).

Half-precision gathers (``table_half=True``): the forward and the position gradient read a float16
copy of the table, rounded once per call (half the bytes per gathered row, as instant-NGP stores its
table); the arithmetic stays in the table's dtype, and the table gradient, which never reads the
table, is the same fp32 scatter-add into the full-precision master that the optimiser updates.

Why not Taichi autodiff: see :mod:`fastunc.kernels.composite`; the backward here is a plain
scatter-add written by hand (``ti.atomic_add``; on 2 CPU threads contention on the small, dense
coarse levels costs little) and checked against finite differences and :func:`hash_encode_torch`.
On the CPU, and on CUDA under torch's deterministic algorithms (:mod:`fastunc.determinism`), the
table gradient is the race-free walk per level instead, which adds in a fixed order.
"""

import functools  # no `from __future__ import annotations`: Taichi reads real annotations
import math
from dataclasses import dataclass

import torch

from .runtime import check_backend, check_tensor, init_taichi, kernel_device

__all__ = ["HashGridConfig", "hash_encode", "hash_encode_torch"]

PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class HashGridConfig:
    """Shape of a multiresolution hash grid."""

    n_levels: int = 16  # L
    n_features: int = 2  # F, features per level
    log2_table_size: int = 19  # T, at most 2**T rows per level
    base_resolution: int = 16  # N_min
    finest_resolution: int = 2048  # N_max

    def __post_init__(self):
        for name in ("n_levels", "n_features", "log2_table_size", "base_resolution", "finest_resolution"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"HashGridConfig.{name} must be a positive integer, got {v!r}")
        if self.finest_resolution < self.base_resolution:
            raise ValueError("HashGridConfig.finest_resolution must be >= base_resolution")
        if self.log2_table_size > 24:
            raise ValueError(f"HashGridConfig.log2_table_size must be <= 24, got {self.log2_table_size}")
        if self.finest_resolution > 2**20:
            raise ValueError("HashGridConfig.finest_resolution must be <= 2**20")

    @property
    def growth(self) -> float:
        if self.n_levels == 1:
            return 1.0
        return math.exp((math.log(self.finest_resolution) - math.log(self.base_resolution)) / (self.n_levels - 1))

    @property
    def resolutions(self) -> list[int]:
        return [int(math.floor(self.base_resolution * self.growth**l + 1e-6)) for l in range(self.n_levels)]

    @property
    def level_sizes(self) -> list[int]:
        return [min(2**self.log2_table_size, (r + 1) ** 3) for r in self.resolutions]

    @property
    def level_dense(self) -> list[bool]:
        return [(r + 1) ** 3 <= 2**self.log2_table_size for r in self.resolutions]

    @property
    def level_offsets(self) -> list[int]:
        out, acc = [], 0
        for s in self.level_sizes:
            out.append(acc)
            acc += s
        return out

    @property
    def n_params(self) -> int:
        """Rows of the shared table."""
        return sum(self.level_sizes)

    @property
    def out_dim(self) -> int:
        return self.n_levels * self.n_features

    def level_table(self, device=None) -> torch.Tensor:
        """[L, 4] int32: (resolution, size, offset, dense) per level, as the kernels read it."""
        rows = list(zip(self.resolutions, self.level_sizes, self.level_offsets, map(int, self.level_dense)))
        return torch.tensor(rows, dtype=torch.int32, device=device)

    def init_table(self, generator: torch.Generator | None = None, scale: float = 1e-4) -> torch.Tensor:
        """A fresh [n_params, F] float32 table, U(-scale, scale) (small, as instant-ngp; not U(0, 1))."""
        t = torch.rand((self.n_params, self.n_features), generator=generator, dtype=torch.float32)
        return (t * 2.0 - 1.0) * scale


def _check_inputs(x, table, aabb, cfg, table_half=False):
    if not isinstance(cfg, HashGridConfig):
        raise ValueError(f"cfg must be a HashGridConfig, got {type(cfg).__name__}")
    check_tensor("table", table, dtype=(torch.float32, torch.float64), shape=(cfg.n_params, cfg.n_features))
    check_tensor("x", x, dtype=table.dtype, shape=(None, 3), device=table.device)
    check_tensor("aabb", aabb, dtype=table.dtype, shape=(6,), device=table.device)
    if not bool((aabb[3:] > aabb[:3]).all()):
        raise ValueError(f"aabb must be (xmin, ymin, zmin, xmax, ymax, zmax) with max > min, got {aabb.tolist()}")
    if not isinstance(table_half, bool):
        raise ValueError(f"table_half must be True or False, got {table_half!r}")


def hash_encode(
    x: torch.Tensor,  # [N, 3]
    table: torch.Tensor,  # [n_params, F]
    aabb: torch.Tensor,  # [6]
    cfg: HashGridConfig,
    *,
    backend: str = "taichi",
    table_half: bool = False,
) -> torch.Tensor:
    """Encode world positions with a multiresolution hash grid.

    Args:
        x: [N, 3] world positions (metres), same dtype as ``table``; differentiated when it requires grad
            (gradients are piecewise: the weights' derivative inside each cell, 0 outside the box).
        table: [cfg.n_params, F] feature table (float32, or float64 for gradient checks).
        aabb: [6] ``(xmin, ymin, zmin, xmax, ymax, zmax)`` of the scene box.
        cfg: the grid's shape.
        backend: ``"taichi"`` or ``"torch"`` (:func:`hash_encode_torch`).
        table_half: gather from a float16 rounding of ``table`` (module docstring); the gradient still
            reaches ``table`` in its own dtype. Values beyond float16's range (65504) become inf.

    Returns:
        [N, L * F] features; column ``l * F + f`` is feature ``f`` of level ``l``.

    Example:
        >>> cfg = HashGridConfig(n_levels=4, log2_table_size=12, finest_resolution=64)
        >>> feats = hash_encode(torch.rand(10, 3), cfg.init_table(), torch.tensor([0., 0, 0, 1, 1, 1]), cfg)
    """
    check_backend(backend)
    _check_inputs(x, table, aabb, cfg, table_half)
    if backend == "torch":
        return hash_encode_torch(x, table, aabb, cfg, table_half=table_half)
    init_taichi()
    check_tensor("table", table, device=kernel_device())
    return _HashEncode.apply(x, table, aabb, cfg, table_half)


def _normalise(x, aabb):
    return ((x - aabb[:3]) / (aabb[3:] - aabb[:3])).clamp(0.0, 1.0)


def hash_encode_torch(
    x: torch.Tensor,  # [N, 3]
    table: torch.Tensor,  # [n_params, F]
    aabb: torch.Tensor,  # [6]
    cfg: HashGridConfig,
    *,
    table_half: bool = False,
) -> torch.Tensor:
    """Pure-PyTorch twin of :func:`hash_encode` (same signature and output; autograd backward)."""
    _check_inputs(x, table, aabb, cfg, table_half)
    if table_half:  # gather the rounded values, pass the gradient to the table unchanged
        table = table + (table.detach().half().to(table.dtype) - table.detach())
    u = _normalise(x, aabb)
    outs = []
    corners = torch.tensor(
        [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.long, device=x.device
    )  # [8, 3]
    for res, size, off, dense in zip(cfg.resolutions, cfg.level_sizes, cfg.level_offsets, cfg.level_dense):
        pos = u * res
        p0 = torch.clamp(torch.floor(pos), 0, res - 1)
        frac = pos - p0
        vert = p0.long()[:, None, :] + corners[None]  # [N, 8, 3]
        if dense:
            idx = vert[..., 0] + vert[..., 1] * (res + 1) + vert[..., 2] * (res + 1) ** 2
        else:
            h = (vert[..., 0] * PRIMES[0]) ^ (vert[..., 1] * PRIMES[1]) ^ (vert[..., 2] * PRIMES[2])
            idx = (h & 0xFFFFFFFF) % size
        wc = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(-1)  # [N, 8]
        feats = table[idx + off]  # [N, 8, F]
        outs.append((wc[..., None] * feats).sum(1))
    return torch.cat(outs, dim=1)


@functools.lru_cache(maxsize=None)
def _kernels(dtype: torch.dtype, n_features: int, table_half: bool = False):
    import taichi as ti

    real = ti.f32 if dtype == torch.float32 else ti.f64
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    tarr2 = ti.types.ndarray(dtype=ti.f16, ndim=2) if table_half else arr2  # the gathered table
    iarr2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    F = n_features

    @ti.func
    def corner_index(vx: ti.i32, vy: ti.i32, vz: ti.i32, res: ti.i32, size: ti.i32, dense: ti.i32) -> ti.i32:
        idx = 0
        if dense != 0:
            idx = vx + vy * (res + 1) + vz * (res + 1) * (res + 1)
        else:
            h = (ti.cast(vx, ti.u32) * ti.u32(PRIMES[0])) ^ (ti.cast(vy, ti.u32) * ti.u32(PRIMES[1])) ^ (
                ti.cast(vz, ti.u32) * ti.u32(PRIMES[2])
            )
            # hashed levels have size 2**T (a level is dense exactly when its grid fits in 2**T rows),
            # so the modulo is a mask: an integer division per corner cost ~1/3 of the encode
            idx = ti.cast(h & ti.cast(size - 1, ti.u32), ti.i32)
        return idx

    @ti.func
    def cell(u: arr2, i: ti.i32, res: ti.i32):
        # u: [N, 3] box coordinates already in [0, 1] (normalised once per point, not per level:
        # three divisions per level and point were ~15 % of the forward)
        p0 = ti.Vector([0, 0, 0])
        fr = ti.Vector([0.0, 0.0, 0.0], dt=real)
        for a in ti.static(range(3)):
            pos = u[i, a] * res
            f0 = ti.min(ti.floor(pos), ti.cast(res - 1, real))
            p0[a] = ti.cast(f0, ti.i32)
            fr[a] = pos - f0
        return p0, fr

    @ti.kernel
    def fwd(u: arr2, table: tarr2, levels: iarr2, out: arr2):
        # level-major order: a thread sweeps consecutive (ray-coherent) points within one level, so
        # that level's table rows stay in cache (point-major order measured ~1.9x slower on CPU)
        for l, i in ti.ndrange(levels.shape[0], u.shape[0]):
            res = levels[l, 0]
            size = levels[l, 1]
            off = levels[l, 2]
            dense = levels[l, 3]
            p0, fr = cell(u, i, res)
            acc = ti.Vector([0.0] * F, dt=real)
            for c in ti.static(range(8)):
                cx, cy, cz = c & 1, (c >> 1) & 1, (c >> 2) & 1
                w = (fr[0] if cx else 1.0 - fr[0]) * (fr[1] if cy else 1.0 - fr[1]) * (fr[2] if cz else 1.0 - fr[2])
                row = off + corner_index(p0[0] + cx, p0[1] + cy, p0[2] + cz, res, size, dense)
                for f in ti.static(range(F)):
                    acc[f] += w * ti.cast(table[row, f], real)
            for f in ti.static(range(F)):
                out[i, l * F + f] = acc[f]

    @ti.func
    def scatter(u: arr2, levels: iarr2, g_out: arr2, v_table: arr2, i: ti.i32, l: ti.i32,
                atomic: ti.template()):
        res = levels[l, 0]
        size = levels[l, 1]
        off = levels[l, 2]
        dense = levels[l, 3]
        p0, fr = cell(u, i, res)
        g = ti.Vector([0.0] * F, dt=real)
        for f in ti.static(range(F)):
            g[f] = g_out[i, l * F + f]
        for c in ti.static(range(8)):
            cx, cy, cz = c & 1, (c >> 1) & 1, (c >> 2) & 1
            w = (fr[0] if cx else 1.0 - fr[0]) * (fr[1] if cy else 1.0 - fr[1]) * (fr[2] if cz else 1.0 - fr[2])
            row = off + corner_index(p0[0] + cx, p0[1] + cy, p0[2] + cz, res, size, dense)
            for f in ti.static(range(F)):
                if ti.static(atomic):
                    ti.atomic_add(v_table[row, f], w * g[f])
                else:
                    v_table[row, f] = v_table[row, f] + w * g[f]

    @ti.kernel
    def bwd_atomic(u: arr2, levels: iarr2, g_out: arr2, v_table: arr2):
        # GPU form: one thread per (point, level), scatter-add with atomics.
        for i, l in ti.ndrange(u.shape[0], levels.shape[0]):
            scatter(u, levels, g_out, v_table, i, l, True)

    @ti.kernel
    def bwd_by_level(u: arr2, levels: iarr2, g_out: arr2, v_table: arr2):
        # CPU form: one thread per level walks all points. Levels own disjoint table rows, so the
        # plain read-modify-write is race-free and no CAS loop (float atomics on CPU) is paid.
        # Levels are handed out one at a time, finest (costliest: hashed, cache-missing) first, so
        # the two threads finish together instead of one taking all the fine levels.
        n_levels = levels.shape[0]
        ti.loop_config(block_dim=1)
        for k in range(n_levels):
            l = n_levels - 1 - k
            for i in range(u.shape[0]):
                scatter(u, levels, g_out, v_table, i, l, False)

    @ti.kernel
    def bwd_pos(u: arr2, table: tarr2, levels: iarr2, g_out: arr2, g_u: arr2):
        # d out / d u: per point (no races), every level's 8 corners; d w_c / d fr_a is the product
        # of the other two axes' factors with the sign of corner c along a, and d fr / d u = res
        for i in range(u.shape[0]):
            gu = ti.Vector([0.0, 0.0, 0.0], dt=real)
            for l in range(levels.shape[0]):
                res = levels[l, 0]
                size = levels[l, 1]
                off = levels[l, 2]
                dense = levels[l, 3]
                p0, fr = cell(u, i, res)
                for c in ti.static(range(8)):
                    cx, cy, cz = c & 1, (c >> 1) & 1, (c >> 2) & 1
                    wx = fr[0] if cx else 1.0 - fr[0]
                    wy = fr[1] if cy else 1.0 - fr[1]
                    wz = fr[2] if cz else 1.0 - fr[2]
                    row = off + corner_index(p0[0] + cx, p0[1] + cy, p0[2] + cz, res, size, dense)
                    dot = ti.cast(0.0, real)
                    for f in ti.static(range(F)):
                        dot += g_out[i, l * F + f] * ti.cast(table[row, f], real)
                    r = ti.cast(res, real) * dot
                    gu[0] += r * (1.0 if cx else -1.0) * wy * wz
                    gu[1] += r * (1.0 if cy else -1.0) * wx * wz
                    gu[2] += r * (1.0 if cz else -1.0) * wx * wy
            for a in ti.static(range(3)):
                g_u[i, a] = gu[a]

    return fwd, bwd_atomic, bwd_by_level, bwd_pos


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, aabb, cfg, table_half):
        fwd = _kernels(table.dtype, cfg.n_features, table_half)[0]
        levels = cfg.level_table(device=x.device)
        out = torch.empty((x.shape[0], cfg.out_dim), dtype=table.dtype, device=x.device)
        u = _normalise(x.detach(), aabb.detach()).contiguous()  # [N, 3] in [0, 1]
        gathered = table.detach().half() if table_half else table.detach()
        if x.shape[0] > 0:
            fwd(u, gathered, levels, out)
        # the position gradient gathers the same values (kept only when it will be asked for)
        ctx.save_for_backward(u, levels, gathered if x.requires_grad else None, x, aabb)
        ctx.cfg, ctx.table_half, ctx.table_shape = cfg, table_half, table.shape
        return out

    @staticmethod
    def backward(ctx, g_out):
        u, levels, gathered, x, aabb = ctx.saved_tensors
        _, bwd_atomic, bwd_by_level, bwd_pos = _kernels(g_out.dtype, ctx.cfg.n_features, ctx.table_half)
        g_out = g_out.contiguous()
        v_table = g_x = None
        if ctx.needs_input_grad[1]:
            # atomics only on the GPU and outside deterministic mode (their order, and so the rounding, varies)
            atomic = kernel_device().type == "cuda" and not torch.are_deterministic_algorithms_enabled()
            bwd = bwd_atomic if atomic else bwd_by_level
            v_table = torch.zeros(ctx.table_shape, dtype=g_out.dtype, device=g_out.device)  # fresh buffer
            if u.shape[0] > 0:
                bwd(u, levels, g_out, v_table)
        if ctx.needs_input_grad[0]:
            g_u = torch.zeros_like(u)
            if u.shape[0] > 0:
                bwd_pos(u, gathered.contiguous(), levels, g_out, g_u)
            lo, hi = aabb[:3], aabb[3:]
            inside = ((x >= lo) & (x <= hi)).to(g_u.dtype)  # the clamp to the box passes no gradient
            g_x = g_u * inside / (hi - lo)
        return g_x, v_table, None, None, None
