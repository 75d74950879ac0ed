"""``fastunc fit``: train U-NeRF on a posed RGB-D scene (paper Sec. III-A).

Loss per ray (rays drawn uniformly over all pixels of all training images)::

    V_c = color_var + color_var_floor,   V_z = depth_var + depth_var_floor
    L_color = sg(V_c ** zeta) * mean_rgb( (C - C_gt)^2 / V_c + log V_c )     (beta-NLL, zeta in [0, 1])
    L_depth = sg(V_z ** zeta_depth) * ( (t - t_gt)^2 / V_z + log V_z )   (valid-depth pixels; t along the ray)
    L = mean(L_color) + lambda_depth * mean_valid(L_depth) + distortion * mean(D)

(``lambda_depth`` may start higher and ramp down: :func:`depth_weight`.)

``D`` is the Mip-NeRF 360 distortion of each ray's weights (``kernels.composite``; metres, along the
ray): it pulls a ray's weight into one compact interval, against floaters and fog on walls.

With ``appearance = "affine"`` each training frame i has its own colour transform
``C_i = A_i C + b_i`` (``A_i`` [3, 3] from the identity, ``b_i`` [3] from 0, centred so that they
average to the identity over the frames; NeRF-W / nerfacto's per-image appearance, reduced to
exposure and white balance), applied to the rendered colour mean before the loss, with
``appearance_reg * mean_i(|A_i - I|^2 + |b_i|^2)`` added; the colour variance is left as rendered.  A novel
camera has no transform of its own: it renders either the neutral appearance (identity: the field
itself, with no frame's exposure; candidates by default) or the mean transform of its nearest training
cameras (:func:`fastunc.frame_corrections.nearest_appearance`; ``fastunc eval``'s default): auto-exposure follows what the camera
sees, so cameras that see the same part of the scene share their exposure (RedKitchen: +1.5 dB raw on
held-out frames, docs/RESULTS.md).

With ``pose_refine`` each training frame also gets a camera correction (:class:`fastunc.frame_corrections.FramePoseCorrection`:
rotation about the camera centre and translation, centred over the frames so the world frame does
not move), optimised with the field at ``pose_lr`` (rays are corrected before marching; the samples'
positions ``o + t d`` and view directions carry the gradient to the correction, through the hash
encoding's position gradient), with ``pose_reg * mean_i(|ω_i|^2 + |τ_i|^2)`` added.  The refined
training poses are written to ``poses_refined.txt`` (poses.txt format) and their movement to
``metrics.json``; candidates and the viewer take the refined cameras (:func:`fastunc.frame_corrections.run_train_poses`), while
E-SCRNet's scene coordinates and the TSDF still use the scene's own poses.

The occupancy grid starts from the back-projected training depth (dilated). With ``grid_update_every`` > 0
it is refreshed from the field's density during training (``max(0.9 * old, new)``, thresholded; never
outside the depth prior) — but the prior marks its cells at density 1e3, so a refresh prunes none of them
before ~72 refreshes (1e3 * 0.9^k > threshold): in fits of the default length it is a no-op that costs
time, and it is off by default (docs/BENCHMARKS.md). Training rays with measured depth use depth-guided
sampling around it.

Run folder (``--out``): ``config.json`` (resolved), ``checkpoint.pt`` (atomic; model, optimiser,
grid, iteration), ``metrics.json``, ``preview/*.png`` (held-out frame: RGB, depth, colour sigma,
depth sigma, error maps). ``--resume`` continues from ``checkpoint.pt``; all randomness is drawn
from generators seeded by ``(seed, iteration)``, so a resumed run ends where an uninterrupted
one would: bit for bit in deterministic mode (``deterministic = true``, ``--deterministic`` or
``FASTUNC_DETERMINISTIC=1``; :mod:`fastunc.determinism`), to rounding otherwise (on more than one thread
torch's index backward adds in a varying order: two straight 120-step demo fits ended 4.8e-3 apart in the
hash table's largest relative difference).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .config import from_dict
from .determinism import deterministic, resolve_deterministic
from .fit_data import RayData, depth_points, unseen_cells
from .frame_corrections import FrameColorAffine, FramePoseCorrection
from .io import (atomic_torch_save, atomic_write_json, atomic_write_png, make_dirs, read_json, read_torch,
                 remove_stale_temps)
from .kernels import OccupancyGrid
from .kernels.runtime import check_backend, init_taichi
from .poses import write_poses
from .progress import progress_bar
from .scene import Frame, load_scene, scene_bounds
from .threads import torch_threads
from .unerf import FieldConfig, MarchConfig, UNeRF, render_image, render_rays

log = logging.getLogger(__name__)

__all__ = ["FitConfig", "fit", "load_run", "TrainingDiverged", "preview_panel"]

CHECKPOINT = "checkpoint.pt"
APPEARANCES = ("none", "affine")
CONFIG = "config.json"
METRICS = "metrics.json"
REFINED_POSES = "poses_refined.txt"  # with pose_refine: the training frames' corrected c2w (poses.txt format)


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


@dataclass
class FitConfig:
    """Everything ``fastunc fit`` needs; saved resolved in the run folder."""

    scene: str = ""  # scene folder ("" = the built-in demo scene)
    out: str = "runs/fit"  # run folder
    split: str = "train"  # training split
    every: int = 1  # every k-th frame of the split (few-view setting)
    downscale: int = 1  # image downscale factor
    eval_split: str = "test"  # held-out split for previews and eval
    iters: int = 1200  # optimisation steps: the demo's 3-minute budget on two cores (1250 steps: 30.6 dB, 179 s)
    batch_rays: int = 4096  # rays per step
    seed: int = 0
    backend: str = "taichi"  # "taichi" kernels or their "torch" twins
    lr: float = 1e-2  # Adam learning rate (hash table and MLPs)
    lr_final_factor: float = 0.05  # learning rate at the last step, relative (cosine decay)
    warmup_iters: int = 50  # linear learning-rate warm-up
    adam_eps: float = 1e-15  # hash grids need a tiny epsilon (rare table rows)
    weight_decay_mlp: float = 1e-6
    zeta: float = 1.0  # beta-NLL exponent of the colour term (0 = plain NLL); 1 beat 0.5 on depth (docs/RESULTS.md)
    zeta_depth: float = 1.0  # the same stop-gradient variance weight on the depth term (0 = plain NLL)
    lambda_depth: float = 0.1  # weight of the depth NLL
    lambda_depth_start: float = 0.0  # depth weight at step 0, moving log-linearly to lambda_depth over the first
    # lambda_depth_ramp of the steps (0 = lambda_depth throughout, the default: on the demo a ramp 1 -> 0.1 lost to a
    # constant 0.1 on colour and depth, docs/BENCHMARKS.md)
    lambda_depth_ramp: float = 0.5
    color_var_floor: float = 1e-4  # added to the rendered color variance in the loss
    depth_var_floor: float = 1e-4  # added to the rendered depth variance in the loss (m^2)
    distortion: float = 0.0  # weight of the Mip-NeRF 360 distortion loss (0 = off; docs/BENCHMARKS.md)
    # Real captures (SLAM / KinectFusion poses off by cm, auto exposure) are the default: camera refinement and a
    # per-frame affine colour transform turn RedKitchen's ds2 views from losing to winning (every 4th from a
    # two-cycle base -2.7 -> +2.7 points under 5 cm/5°, 5 seeds; from the 3000-step base, seed 0, -5.2 -> -1.4;
    # every 16th +8.1; docs/RESULTS.md).  A synthetic scene with exact poses and one exposure is better plain (the
    # demo: -0.8 dB test PSNR, the views' median gain -0.27 -> -0.09 cm), so the demo preset turns both off
    # (fastunc.stages.DEMO_SETTINGS).
    appearance: str = "affine"  # "none" or "affine": a colour transform per training frame (module docstring)
    appearance_reg: float = 1e-2  # weight of the affine transforms' distance from the identity
    pose_refine: bool = True  # camera refinement: a centred SE(3) correction per training frame (FramePoseCorrection)
    pose_lr: float = 1e-3  # its peak Adam learning rate (radians and metres; same warm-up and decay as lr)
    pose_reg: float = 1e-2  # weight of the corrections' squared size
    pose_warmup: int = 200  # corrections frozen for the first steps (the young field's gradients only add noise)
    train_prune: bool = False  # density pre-pass dropping samples behind termination while training
    grid_resolution: int = 128  # occupancy cells per axis
    grid_dilate: int = 1  # dilation (cells) of the depth-derived occupancy
    grid_unknown_stride: int = 0  # seed cells invalid-depth pixels look at, every N-th pixel (0 = off; 8 measured
    # on RedKitchen: +0.6 dB but depth MAE 9.5 -> 24.7 cm, docs/RESULTS.md): unseen_cells
    grid_update_every: int = 0  # refresh period (steps); 0 = never (the default: every 200 steps pruned no cell in
    # 1200-step fits of the demo and RedKitchen, training bit-identical, 13-50 s slower; module docstring)
    grid_warmup: int = 400  # first refresh after this many steps
    grid_threshold: float = 0.5  # density (1/m) under which a cell is pruned
    bounds_percentile: float = 0.5  # scene AABB from depth percentiles ...
    bounds_margin: float = 0.15  # ... plus this margin (m)
    log_every: int = 50  # metrics history period
    ckpt_every: int = 500  # checkpoint period
    preview_every: int = 0  # preview period (0 = only at the end)
    deterministic: bool = False  # bit-identical runs and resumes for a fixed seed and thread count
    # (fastunc.determinism; $FASTUNC_DETERMINISTIC overrides)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    march: MarchConfig = dataclasses.field(default_factory=MarchConfig)

    def validate(self) -> "FitConfig":
        check_backend(self.backend)
        for name in ("zeta", "zeta_depth"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.grid_unknown_stride < 0:
            raise ValueError(f"grid_unknown_stride must be >= 0, got {self.grid_unknown_stride}")
        if self.pose_warmup < 0:
            raise ValueError(f"pose_warmup must be >= 0, got {self.pose_warmup}")
        for name in ("iters", "batch_rays", "every", "downscale", "grid_resolution"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.lambda_depth_ramp <= 1.0:
            raise ValueError(f"lambda_depth_ramp must be in (0, 1], got {self.lambda_depth_ramp}")
        if self.lambda_depth_start > 0 and self.lambda_depth <= 0:
            raise ValueError("lambda_depth_start needs lambda_depth > 0 (the ramp is log-linear)")
        for name in ("lambda_depth", "lambda_depth_start", "distortion"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.appearance not in APPEARANCES:
            raise ValueError(f"appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        for name in ("appearance_reg", "pose_lr", "pose_reg"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        self.field.use_bf16()  # validates the option string
        self.march.for_render()  # validates render_step
        if not isinstance(self.field.table_half, bool):
            raise ValueError(f"field.table_half must be true or false, got {self.field.table_half!r}")
        return self

    @classmethod
    def from_dict(cls, d: dict, where: str = "config", prefix: str = "") -> "FitConfig":
        """Build from a (possibly partial) dict, every value checked against its field's type (nested
        ``field`` / ``march`` tables too) by :func:`fastunc.config.check_fields`: an unknown key or a
        wrong type is a ValueError naming ``where`` and the key."""
        return from_dict(cls, d, where, prefix)


def read_config_file(path) -> dict:
    """Read a JSON or TOML config file into a dict (errors name the file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    if path.suffix == ".toml":
        import tomllib

        try:
            return tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: invalid TOML ({e})") from None
    return read_json(path)


# --------------------------------------------------------------------------------------------
# loss


def depth_weight(it: int, cfg: FitConfig) -> float:
    """The depth term's weight at step ``it``: ``lambda_depth``, or with ``lambda_depth_start`` > 0 a log-linear
    ramp from it to ``lambda_depth`` over the first ``lambda_depth_ramp * iters`` steps."""
    if cfg.lambda_depth_start <= 0:
        return cfg.lambda_depth
    p = min(1.0, it / max(1.0, cfg.lambda_depth_ramp * cfg.iters))
    return math.exp((1 - p) * math.log(cfg.lambda_depth_start) + p * math.log(cfg.lambda_depth))


def unerf_loss(out, rgb_gt: torch.Tensor, t_gt: torch.Tensor, cfg: FitConfig,
               color: torch.Tensor | None = None, lambda_depth: float | None = None) -> tuple[torch.Tensor, dict]:
    """beta-NLL color + lambda * depth NLL (+ the distortion term; module docstring). Returns the loss and
    float stats.

    ``color`` [R, 3]: the colour to compare with ``rgb_gt`` (default ``out.color``; the per-frame
    appearance passes the transformed one). ``lambda_depth``: the depth weight (default ``cfg.lambda_depth``;
    the fit passes :func:`depth_weight` of the step)."""
    lam = cfg.lambda_depth if lambda_depth is None else lambda_depth
    vc = out.color_var + cfg.color_var_floor
    se = ((out.color if color is None else color) - rgb_gt) ** 2  # [R, 3]
    nll_c = (se / vc[:, None] + torch.log(vc)[:, None]).mean(1)
    w = vc.detach() ** cfg.zeta if cfg.zeta > 0 else torch.ones_like(vc)
    l_color = (w * nll_c).mean()
    valid = t_gt > 0
    if bool(valid.any()) and lam > 0:
        vz = out.depth_var[valid] + cfg.depth_var_floor
        wz = vz.detach() ** cfg.zeta_depth if cfg.zeta_depth > 0 else torch.ones_like(vz)
        l_depth = (wz * ((out.depth[valid] - t_gt[valid]) ** 2 / vz + torch.log(vz))).mean()
    else:
        l_depth = torch.zeros((), dtype=l_color.dtype)
    loss = l_color + lam * l_depth
    l_dist = out.distortion.mean() if out.distortion.numel() else out.distortion.sum()
    if cfg.distortion > 0:
        loss = loss + cfg.distortion * l_dist
    mse = float(se.detach().mean())
    stats = {"loss": float(loss.detach()), "l_color": float(l_color.detach()), "l_depth": float(l_depth.detach()),
             "l_dist": float(l_dist.detach()),
             "psnr": -10.0 * math.log10(max(mse, 1e-12)),
             "depth_mae_m": float((out.depth.detach()[valid] - t_gt[valid]).abs().mean()) if bool(valid.any()) else float("nan")}
    return loss, stats


# --------------------------------------------------------------------------------------------
# run folder


def _lr_factor(it: int, cfg: FitConfig) -> float:
    if it < cfg.warmup_iters:
        return (it + 1) / cfg.warmup_iters
    p = (it - cfg.warmup_iters) / max(1, cfg.iters - cfg.warmup_iters)
    return cfg.lr_final_factor + (1 - cfg.lr_final_factor) * 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))


def make_optimizer(model: UNeRF, cfg: FitConfig, appearance: torch.nn.Module | None = None,
                   poses: torch.nn.Module | None = None) -> torch.optim.Optimizer:
    """Adam over the hash table (no weight decay) and the MLPs, both backends: torch's fused
    (single-pass, vectorised) Adam. On 11.5 M table entries it takes 5.7 ms on two cores against
    45 ms for a one-pass Taichi Adam (scalar sqrt and division per entry) and 16 ms for the
    multi-pass ``foreach`` form, which remains the fallback where ``fused`` is unsupported."""
    mlp = [p for n, p in model.named_parameters() if n != "table"]
    groups = [{"params": [model.table], "weight_decay": 0.0},
              {"params": mlp, "weight_decay": cfg.weight_decay_mlp}]
    if appearance is not None:  # regularised by FrameColorAffine.penalty, not by weight decay
        groups.append({"params": list(appearance.parameters()), "weight_decay": 0.0})
    if poses is not None:  # own learning rate (radians and metres), regularised by FramePoseCorrection.penalty
        groups.append({"params": list(poses.parameters()), "weight_decay": 0.0, "lr": cfg.pose_lr,
                       "base_lr": cfg.pose_lr, "name": "poses"})
    for g in groups:
        g.setdefault("base_lr", cfg.lr)
    kw = dict(lr=cfg.lr, betas=(0.9, 0.99), eps=cfg.adam_eps)
    try:
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError, ValueError):  # pragma: no cover - builds without the fused kernel
        return torch.optim.Adam(groups, foreach=True, **kw)


def _gen(seed: int, it: int, stream: int) -> torch.Generator:
    """Generator for iteration ``it`` of random stream ``stream`` (resume-exact randomness)."""
    return torch.Generator().manual_seed((seed * 1_000_003 + it) * 7 + stream)


# options added after runs were made whose new default changes what an existing field renders: a
# checkpoint written before the option existed keeps the behaviour it was trained with
_LEGACY_DEFAULTS = {"march": {"exit_sample": False}}


def _with_legacy_defaults(saved: dict) -> dict:
    d = dict(saved)
    for section, values in _LEGACY_DEFAULTS.items():
        if isinstance(d.get(section), dict):
            d[section] = {**values, **d[section]}
    return d


def load_run(run_dir, *, map_grid: bool = True) -> tuple[UNeRF, OccupancyGrid, FitConfig, dict]:
    """Load a fit run: ``(model, grid, config, checkpoint)``; clear errors for bad folders."""
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run folder")
    ck_path = run / CHECKPOINT
    if not ck_path.is_file():
        raise FileNotFoundError(f"{run}: not a fit run (no {CHECKPOINT}); run `fastunc fit` first")
    ck = read_torch(ck_path)
    for key in ("config", "model", "grid", "iteration"):
        if key not in ck:
            raise ValueError(f"{ck_path}: not a fastunc fit checkpoint (missing {key!r})")
    cfg = FitConfig.from_dict(_with_legacy_defaults(ck["config"]), where=str(ck_path))
    model = UNeRF(cfg.field, ck["model"]["aabb"], seed=cfg.seed)
    model.load_state_dict(ck["model"])
    grid = OccupancyGrid.from_state_dict(ck["grid"])
    return model, grid, cfg, ck


def _resolve_scene(cfg: FitConfig) -> Path:
    if cfg.scene:
        return Path(cfg.scene)
    from .demo_scene import default_demo_scene

    return Path(default_demo_scene())


def preview_panel(render: dict, frame: Frame, depth_range: tuple[float, float]) -> np.ndarray:
    """Side-by-side [H, 6W(ish), 3] uint8: GT, RGB, depth, colour sigma, depth sigma, error maps."""
    from .viz import colorize, hstack_panels

    rgb = (np.clip(render["rgb"], 0, 1) * 255).astype(np.uint8)
    valid = frame.valid
    err_c = np.sqrt(((render["rgb"] - frame.rgb / 255.0) ** 2).mean(-1))
    err_z = np.abs(render["depth"] - frame.depth)
    lo, hi = depth_range
    panels = [
        ("ground truth", frame.rgb), ("render", rgb),
        ("depth", colorize(render["depth"], "turbo", lo, hi)),
        ("gt depth", colorize(frame.depth, "turbo", lo, hi, invalid=~valid)),
        ("color sigma", colorize(np.sqrt(render["color_var"]), "inferno")),
        ("color |err|", colorize(err_c, "inferno")),
        ("depth sigma", colorize(np.sqrt(render["depth_var"]), "inferno")),
        ("depth |err|", colorize(err_z, "inferno", invalid=~valid)),
    ]
    return hstack_panels(panels, cols=4)


class _Preview:
    def __init__(self, cfg: FitConfig, scene_path: Path):
        self.frame = None
        try:
            held = load_scene(scene_path, downscale=cfg.downscale, split=cfg.eval_split)
            self.frame = held.frames[len(held.frames) // 2]
        except ValueError as e:
            log.warning("no preview frame (%s)", e)

    def write(self, path: Path, model, grid, cfg: FitConfig) -> None:
        if self.frame is None:
            return
        f = self.frame
        H, W = f.hw
        r = render_image(model, grid, cfg.march, f.K, f.c2w, H, W, backend=cfg.backend)
        d = f.depth[f.valid]
        rng = (float(d.min()), float(d.max())) if d.size else (0.0, 5.0)
        atomic_write_png(path, preview_panel(r, f, rng))


# --------------------------------------------------------------------------------------------
# training


def fit(cfg: FitConfig, *, resume: bool = False, progress: bool = True, on_step=None) -> dict:
    """Train U-NeRF per ``cfg``; returns the summary written to ``metrics.json``.

    With ``cfg.deterministic`` (or ``$FASTUNC_DETERMINISTIC=1``; a resumed run takes its saved config's)
    the run repeats bit for bit for the same seed and thread count (:mod:`fastunc.determinism`).

    ``on_step(iteration, stats)``, if given, is called after every optimisation step (progress
    reporting; raising from it stops training with the last checkpoint kept).

    Raises:
        TrainingDiverged: the loss became NaN/inf (the last good checkpoint is kept).
        FileNotFoundError / ValueError: bad scene or run folder.
    """
    with contextlib.ExitStack() as stack:
        return _fit(cfg, resume, progress, on_step, stack)


def _fit(cfg: FitConfig, resume: bool, progress: bool, on_step, stack: contextlib.ExitStack) -> dict:
    cfg.validate()
    init_taichi()
    torch_threads()  # the MLPs on as many threads as the kernels, whatever ran before (a fixed count repeats)
    out = Path(cfg.out)
    ck_path = out / CHECKPOINT
    start_it = 0
    history: list[dict] = []
    train_seconds = 0.0
    if resume:
        if not ck_path.is_file() and not (out / CONFIG).is_file():
            raise FileNotFoundError(f"{out}: --resume given but this is no fit run (no {CONFIG}, no {CHECKPOINT})")
        remove_stale_temps(out)  # a write the kill interrupted (a checkpoint it replaced is intact)
        if not ck_path.is_file():  # stopped before its first checkpoint (a full disk, a kill): continuing is starting
            log.warning("%s: no %s yet (the run stopped before its first): starting from step 0", out, CHECKPOINT)
            resume = False
    if resume:
        model, grid, saved_cfg, ck = load_run(out)
        if saved_cfg.iters != cfg.iters:
            log.info("resuming with iters=%d (was %d)", cfg.iters, saved_cfg.iters)
        cfg = dataclasses.replace(saved_cfg, iters=cfg.iters, out=cfg.out)
        start_it = int(ck["iteration"])
        history = list(ck.get("history", []))
        train_seconds = float(ck.get("train_seconds", 0.0))
    stack.enter_context(deterministic(resolve_deterministic(cfg.deterministic)))
    scene_path = _resolve_scene(cfg)
    t_load = time.perf_counter()
    scene = load_scene(scene_path, downscale=cfg.downscale, split=cfg.split, every=cfg.every)
    frames = scene.frames_of(cfg.split) if cfg.split in scene.splits else scene.frames
    data = RayData(frames)
    log.info("training on %d frames (%dx%d) of %s, load %.1fs", len(frames), data.W, data.H, scene_path,
             time.perf_counter() - t_load)
    if not resume:
        lo, hi = scene_bounds(frames, percentile=cfg.bounds_percentile, margin=cfg.bounds_margin)
        cams = np.stack([f.c2w[:3, 3] for f in frames])
        lo, hi = np.minimum(lo, cams.min(0) - 0.05), np.maximum(hi, cams.max(0) + 0.05)
        aabb = torch.tensor(np.concatenate([lo, hi]), dtype=torch.float32)
        model = UNeRF(cfg.field, aabb, seed=cfg.seed)
        grid = OccupancyGrid(aabb, cfg.grid_resolution)
        grid.mark_points(depth_points(frames), dilate=cfg.grid_dilate)
        if cfg.grid_unknown_stride:
            t_u = time.perf_counter()
            unseen = unseen_cells(frames, grid, stride=cfg.grid_unknown_stride)
            grid.mark_cells(unseen)
            log.info("occupancy prior: %.1f %% of cells from valid depth + %.1f %% along invalid-depth rays "
                     "(%.1f s)", 100 * (grid.occupied_fraction - unseen.float().mean().item()),
                     100 * unseen.float().mean().item(), time.perf_counter() - t_u)
        make_dirs(out)
        atomic_write_json(out / CONFIG, {**asdict(cfg), "scene": str(scene_path)})
    prior = grid.occupied.clone() if not resume else ck["grid"].get("prior", grid.occupied).clone()
    appearance = FrameColorAffine(len(frames)) if cfg.appearance == "affine" else None
    if appearance is not None and resume:
        appearance.load_state_dict(ck["appearance"])
    poses = FramePoseCorrection(len(frames)) if cfg.pose_refine else None
    if poses is not None and resume:
        poses.load_state_dict(ck["poses"])
    opt = make_optimizer(model, cfg, appearance, poses)
    if resume:
        opt.load_state_dict(ck["optimizer"])
    preview = _Preview(cfg, scene_path)

    def save(it: int):
        atomic_torch_save(ck_path, {
            "version": 1, "iteration": it, "config": {**asdict(cfg), "scene": str(scene_path)},
            "model": model.state_dict(), "optimizer": opt.state_dict(),
            "grid": {**grid.state_dict(), "prior": prior}, "history": history, "train_seconds": train_seconds,
            "train_frames": data.names, "image_hw": [data.H, data.W], "K": data.K[0].tolist(),
            **({"appearance": appearance.state_dict()} if appearance is not None else {}),
            **({"poses": poses.state_dict()} if poses is not None else {}),
        })
        if poses is not None:  # the training frames' refined poses, readable by read_poses
            write_poses(out / REFINED_POSES, poses.refined(data.c2w.double()).numpy(), data.names)

    bar = progress_bar(total=cfg.iters, initial=start_it, desc="fit", unit="it", disable=not progress)
    stack.callback(bar.close)  # also on an error: its message then starts on a line of its own
    stats = {}
    rays_done, t_window = 0, time.perf_counter()
    t0 = time.perf_counter()
    for it in range(start_it, cfg.iters):
        if cfg.grid_update_every and it >= cfg.grid_warmup and (it - cfg.grid_warmup) % cfg.grid_update_every == 0:
            g = _gen(cfg.seed, it, 2)
            grid.update(lambda x: model.density(x, cfg.backend), decay=0.9, threshold=cfg.grid_threshold, generator=g)
            grid.occupied &= prior  # never march where the depth prior saw nothing
        gen = _gen(cfg.seed, it, 1)
        o, d, rgb_gt, t_gt, img = data.batch(cfg.batch_rays, gen)
        jitter = torch.rand(cfg.batch_rays, generator=gen) * 0.999
        f = _lr_factor(it, cfg)
        for pg in opt.param_groups:  # checkpoints before pose_refine lack base_lr; poses frozen in their warm-up
            frozen = pg.get("name") == "poses" and it < cfg.pose_warmup
            pg["lr"] = 0.0 if frozen else pg.get("base_lr", cfg.lr) * f
        if poses is not None:
            o, d = poses(o, d, img)
        out_r = render_rays(model, grid, o, d, cfg.march, jitter=jitter, guide_t=t_gt, prune=cfg.train_prune,
                            backend=cfg.backend)
        lam = depth_weight(it, cfg)
        if appearance is None:
            loss, stats = unerf_loss(out_r, rgb_gt, t_gt, cfg, lambda_depth=lam)
        else:
            loss, stats = unerf_loss(out_r, rgb_gt, t_gt, cfg, color=appearance(out_r.color, img), lambda_depth=lam)
            loss = loss + cfg.appearance_reg * appearance.penalty()
        if poses is not None:
            loss = loss + cfg.pose_reg * poses.penalty()
        if not math.isfinite(stats["loss"]):
            bar.close()
            raise TrainingDiverged(
                f"loss became {stats['loss']} at iteration {it}; kept the last good checkpoint {ck_path}"
                if ck_path.is_file() else f"loss became {stats['loss']} at iteration {it} (no checkpoint yet)")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        rays_done += cfg.batch_rays
        bar.update(1)
        if on_step is not None:
            on_step(it + 1, stats)
        if (it + 1) % 10 == 0 or it + 1 == cfg.iters:
            now = time.perf_counter()
            rps = rays_done / max(now - t_window, 1e-9)
            rays_done, t_window = 0, now
            bar.set_postfix(loss=f"{stats['loss']:.3f}", psnr=f"{stats['psnr']:.2f}", rays_s=f"{rps/1e3:.1f}k",
                            spr=f"{out_r.n_samples / cfg.batch_rays:.0f}")
            stats["rays_per_s"] = rps
        if (it + 1) % cfg.log_every == 0 or it + 1 == cfg.iters:
            history.append({"iter": it + 1, **stats, "samples_per_ray": out_r.n_samples / cfg.batch_rays,
                            "occupied": grid.occupied_fraction, "lr": cfg.lr * f,
                            "seconds": train_seconds + time.perf_counter() - t0})
        if (it + 1) % cfg.ckpt_every == 0 or it + 1 == cfg.iters:
            train_seconds += time.perf_counter() - t0
            t0 = time.perf_counter()
            save(it + 1)
        if cfg.preview_every and (it + 1) % cfg.preview_every == 0:
            preview.write(out / "preview" / f"iter-{it + 1:06d}.png", model, grid, cfg)
    bar.close()
    train_seconds += time.perf_counter() - t0
    if start_it < cfg.iters:
        save(cfg.iters)
    preview.write(out / "preview" / "final.png", model, grid, cfg)
    summary = {"iters": cfg.iters, "train_seconds": train_seconds, "final": stats, "history": history,
               "train_frames": len(frames), "image_hw": [data.H, data.W], "scene": str(scene_path),
               "occupied_fraction": grid.occupied_fraction,
               **({"pose_refinement": poses.moved()} if poses is not None else {})}
    atomic_write_json(out / METRICS, summary)
    return summary


# --------------------------------------------------------------------------------------------
# CLI


def _fit_cli(args) -> int:
    base = read_config_file(args.config) if args.config else {}
    cfg = FitConfig.from_dict(base, where=args.config or "config")
    for k in ("out", "iters", "downscale", "split", "every", "seed", "backend", "appearance", "pose_refine",
              "distortion", "deterministic"):
        v = getattr(args, k)
        if v is not None:
            setattr(cfg, k, v)
    if args.scene is not None:
        cfg.scene = args.scene
    summary = fit(cfg, resume=args.resume)
    fin = summary["final"]
    print(f"fit done: {summary['iters']} iters in {summary['train_seconds']:.0f}s, train PSNR {fin.get('psnr', 0):.2f} dB, "
          f"train depth MAE {100 * fin.get('depth_mae_m', float('nan')):.2f} cm -> {cfg.out}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("fit", help="train U-NeRF on a posed RGB-D scene")
    p.add_argument("scene", nargs="?", default=None, help="scene folder (default: the built-in demo scene)")
    p.add_argument("--out", help="run folder (default runs/fit)")
    p.add_argument("--iters", type=int, help=f"optimisation steps (default {FitConfig.iters})")
    p.add_argument("--downscale", type=int, help="image downscale factor")
    p.add_argument("--split", help="training split (default train)")
    p.add_argument("--every", type=int, help="use every k-th frame of the split")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--seed", type=int)
    p.add_argument("--backend", choices=["taichi", "torch"])
    p.add_argument("--appearance", choices=APPEARANCES,
                   help=f"per-frame colour transform (default {FitConfig.appearance}; module docstring)")
    p.add_argument("--pose-refine", action=argparse.BooleanOptionalAction, default=None,
                   help=f"optimise a camera correction per training frame (default {'on' if FitConfig.pose_refine else 'off'}; "
                        "--no-pose-refine for exact poses, e.g. synthetic scenes; module docstring)")
    p.add_argument("--distortion", type=float,
                   help=f"weight of the distortion loss (default {FitConfig.distortion}; module docstring)")
    p.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=None,
                   help="bit-identical runs and resumes for a fixed seed and thread count (default "
                        f"{'on' if FitConfig.deterministic else 'off'}; $FASTUNC_DETERMINISTIC overrides)")
    p.add_argument("--config", help="JSON or TOML file of FitConfig fields (CLI flags override)")
    p.set_defaults(func=_fit_cli)
