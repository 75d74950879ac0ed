"""U-NeRF: a hash-grid radiance field with per-sample color variance (paper Sec. III-A).

Field, per sample at world position ``x`` seen from unit direction ``d``::

    h        = hash_encode(x)                                  [L*F]
    raw, g   = density_mlp(h)                                  (1, geo_dim)
    sigma    = trunc_exp(raw)                                  safe exponential
    c, s~    = color_mlp(g, SH(d))                             (3, 1)
    rgb      = sigmoid(c);  svar = softplus(s~) + svar_floor   per-sample color mean, variance

Rendering a ray composites (see :mod:`fastunc.kernels.composite`) the color mean
``C = sum w c``, color variance ``V_c = sum w^2 s``, depth ``z = sum w t`` and depth variance
``V_z = sum w (t - z)^2``. Depths here are distances ``t`` along the unit ray; multiply by the
ray's camera-frame ``dz`` for z-depth (variances by ``dz**2``).

The MLPs are torch (optionally bf16 autocast where the CPU has AMX/AVX512-BF16); encoding,
marching and compositing are the Taichi kernels (``backend="taichi"``) or their twins.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from .kernels import (HashGridConfig, OccupancyGrid, composite, hash_encode, march_rays, transmittance_cutoff,
                      truncate_samples)
from .kernels.march import safe_reciprocal

log = logging.getLogger(__name__)

__all__ = ["FieldConfig", "MarchConfig", "UNeRF", "RayBundleOutput", "render_rays", "render_image", "camera_rays",
           "unobserved_variance", "sh_encode"]


@dataclass
class FieldConfig:
    """Shape of the U-NeRF field."""

    n_levels: int = 16  # hash-grid levels L
    n_features: int = 2  # features per level F
    log2_table_size: int = 19  # rows per level (at most 2**T)
    base_resolution: int = 16  # coarsest grid resolution over the AABB
    finest_resolution: int = 1024  # finest grid resolution over the AABB
    hidden: int = 32  # density MLP width (64 cost ~1.5x per step for no measured gain on the demo)
    geo_dim: int = 15  # geometry features passed to the color MLP
    color_hidden: int = 32  # color MLP width
    sh_degree: int = 2  # spherical-harmonics degree of the view-direction encoding (deg**2 dims); 2 beat 4:
    # demo +1.0 dB, RedKitchen level (docs/BENCHMARKS.md)
    svar_floor: float = 1e-4  # floor of the per-sample color variance
    bf16: str = "off"  # "auto" | "on" | "off": bf16 autocast of the MLPs (auto: CPUs with AMX)
    table_half: bool = False  # gather the hash table from a float16 copy (fp32 master and gradient; docs/BENCHMARKS.md)

    @property
    def grid(self) -> HashGridConfig:
        return HashGridConfig(self.n_levels, self.n_features, self.log2_table_size, self.base_resolution,
                              self.finest_resolution)

    def use_bf16(self) -> bool:
        if self.bf16 not in ("auto", "on", "off"):
            raise ValueError(f"FieldConfig.bf16 must be 'auto', 'on' or 'off', got {self.bf16!r}")
        if self.bf16 == "auto":
            try:
                return bool(torch.cpu._is_amx_tile_supported())
            except Exception:  # pragma: no cover - older torch
                return False
        return self.bf16 == "on"


@dataclass
class MarchConfig:
    """How rays are sampled (distances in metres along the unit ray)."""

    near: float = 0.05  # closest sample
    far: float = 20.0  # farthest sample (the AABB clips further)
    step: float = 0.02  # marching step outside the depth-guide interval
    max_samples: int = 256  # cap per ray
    guide_k: float = 2.5  # depth-guided interval: measured depth +- k * std
    guide_std: float = 0.015  # std of the measured depth (m)
    guide_step: float = 0.01  # marching step inside the guide interval
    t_thresh: float = 1e-4  # early-termination transmittance
    exit_sample: bool = True  # end unstopped rays on an opaque sample where they leave the box (render_rays)
    render_step: float = 0.0  # marching step of full renders (render_image: eval, views, viewer), which have no
    # depth guide; 0 = `step` (the default). 0.01, the guide step the surfaces trained at, renders the demo +1.5 dB
    # and -0.1 cm depth MAE sharper but shrank its views' gain over the control; RedKitchen gains nothing at 36 %
    # fewer rays/s (docs/BENCHMARKS.md, docs/RESULTS.md)

    def for_render(self) -> "MarchConfig":
        """This config as :func:`render_image` marches: ``step`` = ``render_step`` (unless 0)."""
        if self.render_step < 0:
            raise ValueError(f"march.render_step must be >= 0, got {self.render_step}")
        return replace(self, step=self.render_step) if self.render_step > 0 else self


class _TruncExp(torch.autograd.Function):
    """exp(x) with the backward's exp clamped at x <= 15 (keeps early density gradients finite)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-15.0, 15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


def sh_encode(d: torch.Tensor, degree: int) -> torch.Tensor:
    """Real spherical harmonics of unit directions [N, 3] up to ``degree`` (1..4) -> [N, degree**2]."""
    if degree not in (1, 2, 3, 4):
        raise ValueError(f"sh_degree must be 1..4, got {degree}")
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.94617469575755997 * zz - 0.31539156525251999,
                -1.0925484305920792 * x * z, 0.54627421529603959 * (xx - yy)]
    if degree > 3:
        out += [0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
                0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
                0.59004358992664352 * x * (-xx + 3.0 * yy)]
    return torch.stack(out, -1)


class UNeRF(nn.Module):
    """The U-NeRF field over a scene AABB.

    Args:
        cfg: field shape.
        aabb: [6] world box ``(min xyz, max xyz)`` (metres).
        seed: seeds the table and MLP initialisation.
    """

    def __init__(self, cfg: FieldConfig, aabb: torch.Tensor, seed: int = 0):
        super().__init__()
        self.cfg = cfg
        gen = torch.Generator().manual_seed(seed)
        grid = cfg.grid
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(6).clone())
        self.table = nn.Parameter(grid.init_table(gen))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.density_mlp = nn.Sequential(nn.Linear(grid.out_dim, cfg.hidden), nn.ReLU(),
                                             nn.Linear(cfg.hidden, 1 + cfg.geo_dim))
            self.color_mlp = nn.Sequential(nn.Linear(cfg.geo_dim + cfg.sh_degree**2, cfg.color_hidden), nn.ReLU(),
                                           nn.Linear(cfg.color_hidden, cfg.color_hidden), nn.ReLU(),
                                           nn.Linear(cfg.color_hidden, 4))
        self._bf16 = cfg.use_bf16()

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self._bf16)

    def encode(self, x: torch.Tensor, backend: str = "taichi") -> torch.Tensor:
        """[S, 3] world positions -> [S, L*F] hash features."""
        return hash_encode(x.contiguous(), self.table, self.aabb, self.cfg.grid, backend=backend,
                           table_half=self.cfg.table_half)

    def density(self, x: torch.Tensor, backend: str = "taichi") -> torch.Tensor:
        """[S, 3] world positions -> [S] densities (1/m)."""
        return self.density_and_geo(x, backend)[0]

    def density_and_geo(self, x: torch.Tensor, backend: str = "taichi") -> tuple[torch.Tensor, torch.Tensor]:
        """[S, 3] world positions -> densities [S] and geometry features [S, geo_dim]."""
        h = self.encode(x, backend)
        with self._autocast():
            out = self.density_mlp(h)
        return trunc_exp(out[:, 0].float()), out[:, 1:]

    def color(self, geo: torch.Tensor, dir_feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Geometry features [S, geo_dim] + SH direction features [S, sh_degree**2] ->
        rgb [S, 3] in (0, 1) and per-sample colour variance [S] (> svar_floor)."""
        with self._autocast():
            c = self.color_mlp(torch.cat([geo, dir_feat.to(geo.dtype)], dim=-1)).float()
        return torch.sigmoid(c[:, :3]), F.softplus(c[:, 3]) + self.cfg.svar_floor

    def forward(self, x: torch.Tensor, dir_feat: torch.Tensor, backend: str = "taichi"):
        """Evaluate the field.

        Args:
            x: [S, 3] world positions.
            dir_feat: [S, sh_degree**2] SH encoding of the sample directions (see :func:`sh_encode`).

        Returns:
            sigma [S], rgb [S, 3] in (0, 1), svar [S] (> svar_floor).
        """
        sigma, geo = self.density_and_geo(x, backend)
        rgb, svar = self.color(geo, dir_feat)
        return sigma, rgb, svar

    def config_dict(self) -> dict:
        return asdict(self.cfg)


@dataclass
class RayBundleOutput:
    """Per-ray renders (depths are distances along the unit ray)."""

    color: torch.Tensor  # [R, 3]
    color_var: torch.Tensor  # [R]
    depth: torch.Tensor  # [R]
    depth_var: torch.Tensor  # [R]
    opacity: torch.Tensor  # [R]
    distortion: torch.Tensor  # [R] Mip-NeRF 360 distortion of the ray's weights (m; see kernels.composite)
    depth_median: torch.Tensor  # [R] median of the ray's weights along the ray (no gradient)
    n_samples: int = 0
    extras: dict = field(default_factory=dict)


def render_rays(
    model: UNeRF,
    grid: OccupancyGrid,
    origins: torch.Tensor,  # [R, 3]
    dirs: torch.Tensor,  # [R, 3]
    march: MarchConfig,
    *,
    jitter: torch.Tensor | None = None,  # [R]
    guide_t: torch.Tensor | None = None,  # [R], <= 0 where no measured depth
    prune: bool = True,
    backend: str = "taichi",
) -> RayBundleOutput:
    """March, evaluate the field and composite a batch of rays.

    Differentiable w.r.t. the model parameters (the marcher is not) and, when ``origins`` or ``dirs``
    require grad (camera refinement), w.r.t. the rays: the samples' positions are rebuilt as
    ``o + t d`` with the marcher's ``t`` held fixed, and the view directions feed the colour head.
    ``guide_t`` enables
    depth-guided sampling (training with measured depth) and ends those rays just behind the
    measured surface. ``prune`` evaluates density first (no gradient) and drops the samples behind
    each ray's early termination, so colour and gradients are computed only where they matter.
    """
    far = march.far
    if guide_t is not None:
        # nothing behind a measured surface is observed: stop there (plus the guide interval)
        far = torch.where(guide_t > 0, guide_t + 2.0 * march.guide_k * march.guide_std, torch.full_like(guide_t, far))
        far = far.clamp(max=march.far).contiguous()
    ray_grad = origins.requires_grad or dirs.requires_grad
    samples = march_rays(
        origins.detach(), dirs.detach(), grid, near=march.near, far=far, step=march.step, max_samples=march.max_samples,
        jitter=jitter, guide_t=guide_t, guide_std=march.guide_std, guide_k=march.guide_k,
        guide_step=march.guide_step if guide_t is not None else None, backend=backend,
    )
    ray_sh = sh_encode(dirs, model.cfg.sh_degree)  # per ray, gathered per sample
    if prune and samples.n_samples and not torch.is_grad_enabled():
        # inference: one density pass over all samples, colour only for those before termination
        sigma, geo = model.density_and_geo(samples.positions, backend)
        keep = transmittance_cutoff(sigma.contiguous(), samples.deltas, samples.packed_info, t_thresh=march.t_thresh)
        samples, kept = truncate_samples(samples, keep, return_mask=True)
        sigma, geo = sigma[kept], geo[kept]
        rgb, svar = model.color(geo, ray_sh[samples.ray_indices.long()])
    else:
        if prune and samples.n_samples:
            # density-only pass without gradients: drop samples behind each ray's termination
            with torch.no_grad():
                sig = model.density(samples.positions, backend)
            keep = transmittance_cutoff(sig.contiguous(), samples.deltas, samples.packed_info,
                                        t_thresh=march.t_thresh)
            samples = truncate_samples(samples, keep)
        ri = samples.ray_indices.long()
        x = origins[ri] + samples.t[:, None] * dirs[ri] if ray_grad else samples.positions
        sigma, rgb, svar = model(x, ray_sh[ri], backend=backend)
    c = composite(sigma.contiguous(), rgb.contiguous(), svar.contiguous(), samples.t, samples.deltas,
                  samples.packed_info, t_thresh=march.t_thresh, backend=backend)
    out = RayBundleOutput(c.color, c.color_var, c.depth, c.depth_var, c.opacity, c.distortion, c.depth_median,
                          samples.n_samples)
    if march.exit_sample:
        # rays with a measured depth end behind it (see far above): they take no exit sample
        out = with_exit_sample(out, model, grid.aabb, origins, dirs, ray_sh, march.far,
                               None if guide_t is None else guide_t <= 0, backend)
    return out


def box_exit(origins: torch.Tensor, dirs: torch.Tensor, aabb: torch.Tensor) -> torch.Tensor:
    """[R] distance along unit rays ``origins`` [R, 3] + t ``dirs`` [R, 3] to where they leave the box
    ``aabb`` [6] (0 for a ray that starts outside and misses it, or is already past it)."""
    o, inv = origins.detach(), safe_reciprocal(dirs.detach())
    t_exit = torch.maximum((aabb[:3] - o) * inv, (aabb[3:] - o) * inv).amin(1)
    return t_exit.clamp(min=0.0)


def with_exit_sample(out: RayBundleOutput, model: "UNeRF", aabb: torch.Tensor, origins: torch.Tensor,
                     dirs: torch.Tensor, ray_sh: torch.Tensor, far: float, mask: torch.Tensor | None = None,
                     backend: str = "taichi") -> RayBundleOutput:
    """Composite one opaque sample behind each ray's last one: where the ray leaves the scene box.

    Unexplained mass ``1 - O`` (a ray through cells no depth ever marked: a surface only the colour
    cameras saw, or a held-out view of a region no training view covered) otherwise renders black at
    depth 0. Indoors the box is fitted to the depth, so its faces lie near the walls; the exit point
    ``x_e = o + t_e d`` (``t_e`` = :func:`box_exit`, at most ``far``) takes that mass with the field's
    own colour ``c_e`` and variance ``s_e`` there (its density is ignored: alpha = 1), trained by the
    training rays that reach the box. ``mask`` [R] bool: the rays that get one (None: all); the field is
    evaluated at those rays' exits only (in training, the rays without measured depth). Not thresholded on
    the rays' transmittance: a cut at the compositor's ``t_thresh`` saves most evaluations when rendering
    but makes the ray gradients jump where ``1 - O`` crosses it (the taichi and torch backends then
    disagree by ~1e-3 on the camera gradients; tests/test_unerf.py).
    The compositing is :func:`append_exit_sample`.
    """
    t_e = box_exit(origins, dirs, aabb).clamp(max=far)
    idx = slice(None) if mask is None else mask.nonzero().squeeze(1)
    x_e = origins[idx] + (t_e[idx] - 1e-4).clamp(min=0.0)[:, None] * dirs[idx]  # just inside the box
    if x_e.shape[0]:
        _, c_e, s_e = model(x_e, ray_sh[idx], backend=backend)
    else:  # no ray takes one (e.g. a training batch where every ray has depth)
        c_e, s_e = x_e, x_e[:, 0]
    if mask is not None:  # back to [R] rows, zero where no sample is appended
        c_e = out.color.new_zeros(out.color.shape).index_copy(0, idx, c_e.to(out.color.dtype))
        s_e = out.color_var.new_zeros(out.color_var.shape).index_copy(0, idx, s_e.to(out.color_var.dtype))
    return append_exit_sample(out, c_e, s_e, t_e, mask)


def append_exit_sample(out: RayBundleOutput, c_e: torch.Tensor, s_e: torch.Tensor, t_e: torch.Tensor,
                       mask: torch.Tensor | None = None) -> RayBundleOutput:
    """The composited rays ``out`` with one more, opaque sample appended: colour ``c_e`` [R, 3], colour
    variance ``s_e`` [R], distance ``t_e`` [R] (beyond the ray's samples); only where ``mask`` [R] (bool).

    With ``T = 1 - O`` (0 where not ``mask``)::

        C' = C + T c_e      V_c' = V_c + T^2 s_e      z' = z + T t_e
        V_z' = sum w (t - z')^2 + T (t_e - z')^2 = V_z + T (O t_e^2 - 2 z t_e + z^2)

    i.e. :mod:`fastunc.kernels.composite`'s formulas over the samples plus this one (tests/test_unerf.py).
    The median depth becomes ``t_e`` where ``O < 1/2`` (the appended sample holds the median); elsewhere
    it stays the field's (the median of its own weights; with the sample appended it would be the first
    sample whose cumulative weight reaches 1/2 instead of O/2: the same surface for O near 1).
    ``opacity`` stays the field's own ``O``, so :func:`unobserved_variance` and the rendered views'
    opacity masks still flag these pixels. ``distortion`` is the field samples' own. Differentiable
    w.r.t. ``c_e``, ``s_e`` and, through ``T``, the field's weights.
    """
    O, z = out.opacity, out.depth
    T = (1.0 - O).clamp(min=0.0)
    if mask is not None:
        T = torch.where(mask, T, torch.zeros_like(T))
    z2 = z + T * t_e
    # sum w (t - z')^2 + T (t_e - z')^2 expanded around V_z = sum w (t - z)^2 (sum w t = z, sum w = O = 1 - T):
    # V_z + T (O t_e^2 - 2 z t_e + z^2) -- exactly V_z where T = 0 (recomputing it from sum w t^2 would
    # cancel ~z^2 against z^2 in float32 and lose V_z's small values on sharp surfaces)
    var_z = (out.depth_var + T * (O * t_e * t_e - 2.0 * z * t_e + z * z)).clamp(min=0.0)
    med = torch.where((O < 0.5) & (T > 0), t_e.to(out.depth_median.dtype), out.depth_median)
    return RayBundleOutput(out.color + T[:, None] * c_e, out.color_var + T * T * s_e, z2, var_z, O,
                           out.distortion, med.detach(), out.n_samples, out.extras)


def camera_rays(K: torch.Tensor, c2w: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """Rays through pixels ``(u, v)`` (integer pixel indices; centres at +0.5) of posed cameras.

    Args:
        K: [B, 3, 3] or [3, 3] intrinsics; c2w: [B, 4, 4] or [4, 4] camera-to-world (OpenCV axes).
        u, v: [B] column and row indices.

    Returns:
        origins [B, 3], unit dirs [B, 3] (world), dz [B] (camera-frame z of the unit direction:
        z-depth = t * dz).
    """
    K = K.expand(u.shape[0], 3, 3) if K.dim() == 2 else K
    c2w = c2w.expand(u.shape[0], 4, 4) if c2w.dim() == 2 else c2w
    x = (u.float() + 0.5 - K[:, 0, 2]) / K[:, 0, 0]
    y = (v.float() + 0.5 - K[:, 1, 2]) / K[:, 1, 1]
    d_cam = torch.stack([x, y, torch.ones_like(x)], -1)
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    dirs = torch.einsum("bij,bj->bi", c2w[:, :3, :3], d_cam)
    return c2w[:, :3, 3].contiguous(), dirs.contiguous(), d_cam[:, 2].contiguous()


# Expected squared value of what a ray's unexplained mass (1 - O) hides: a colour uniform in
# [0, 1] per channel (E[c^2] = 1/3) and a depth uniform along the scene box's diagonal D
# (E[t^2] = D^2 / 3). See unobserved_variance.
UNOBSERVED_COLOR_SQ = 1.0 / 3.0


def unobserved_variance(opacity: torch.Tensor, diag: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Variance that the composited variances miss on rays the field does not explain.

    The compositor renders the missing mass ``1 - O`` of a ray as black at depth 0: a ray that
    leaves the occupied space (a hole, a region no training view saw) gets a large error but
    ``V_c = sum w^2 s`` and ``V_z = sum w (t - z)^2`` near 0, i.e. confident nonsense. Treating that
    mass as one more sample of unknown content gives the squared error it hides::

        V_c += (1 - O)^2 / 3           (colour uniform in [0, 1])
        V_z += (1 - O)^2 * D^2 / 3     (depth uniform in [0, D], D = scene-box diagonal)

    Args:
        opacity: [R] accumulated opacity O.
        diag: D, the scene box diagonal (metres).

    Returns:
        extra colour variance [R], extra depth variance [R] (m^2, along the unit ray).
    """
    miss = (1.0 - opacity).clamp(min=0.0) ** 2
    return miss * UNOBSERVED_COLOR_SQ, miss * (diag * diag / 3.0)


@torch.no_grad()
def render_image(model: UNeRF, grid: OccupancyGrid, march: MarchConfig, K, c2w, H: int, W: int, *,
                 chunk: int = 1 << 15, backend: str = "taichi", unobserved: bool = True) -> dict:
    """Render a full view.

    With ``unobserved`` (the default) the variances include :func:`unobserved_variance`, so
    pixels the field leaves empty are flagged as uncertain (what eval, previews and the
    rendered-view pruning want); ``False`` gives the bare composited variances.

    Rays march at ``march.render_step`` (:meth:`MarchConfig.for_render`): there is no depth guide here.

    Args:
        K: [3, 3] intrinsics; c2w: [4, 4] camera-to-world (numpy or torch).
        H, W: image size.

    Returns:
        numpy float32 arrays: ``rgb`` [H, W, 3], ``color_var`` [H, W], ``depth`` [H, W] (z-depth, m),
        ``depth_var`` [H, W] (m^2, of the z-depth), ``opacity`` [H, W], ``depth_median`` [H, W] (z-depth of
        the median of each ray's weights: sharp at depth edges where ``depth`` averages; 0 where empty).
    """
    march = march.for_render()
    K = torch.as_tensor(K, dtype=torch.float32)
    c2w = torch.as_tensor(c2w, dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    outs = {k: [] for k in ("rgb", "color_var", "depth", "depth_var", "opacity", "depth_median")}
    diag = float((grid.aabb[3:] - grid.aabb[:3]).norm())
    for s in range(0, u.shape[0], chunk):
        o, d, dz = camera_rays(K, c2w, u[s : s + chunk], v[s : s + chunk])
        r = render_rays(model, grid, o, d, march, backend=backend)
        vc, vz = r.color_var, r.depth_var
        if unobserved:
            ec, ez = unobserved_variance(r.opacity, diag)
            vc, vz = vc + ec, vz + ez
        outs["rgb"].append(r.color)
        outs["color_var"].append(vc)
        outs["depth"].append(r.depth * dz)
        outs["depth_var"].append(vz * dz * dz)
        outs["opacity"].append(r.opacity)
        outs["depth_median"].append(r.depth_median * dz)
    shapes = {"rgb": (H, W, 3)}
    return {k: torch.cat(vs).reshape(shapes.get(k, (H, W))).float().numpy() for k, vs in outs.items()}
